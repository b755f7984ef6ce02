"""VGGT (facebookresearch/vggt, VGGT-1B) re-implemented in PyTorch.

Public API:

* :class:`VGGT`, :class:`VGGTConfig` -- the network (``model.py``);
* :func:`load_vggt`, :func:`resolve_weights`, :func:`random_vggt` -- checkpoints
  (``weights.py``);
* :func:`pose_encoding_to_extri_intri`, :func:`extri_intri_to_pose_encoding` -- camera
  codec (``pose_encoding.py``);
* :func:`load_images`, :func:`load_and_preprocess_images`,
  :func:`load_and_preprocess_images_square`, :func:`rescale_intrinsics`,
  :func:`resample_maps_to_working`, :class:`PreprocessInfo` -- input preprocessing and
  the mapping back to a working resolution (``preprocess.py``).
"""

from .model import VGGT, VGGTConfig
from .pose_encoding import depth_to_world_points, extri_intri_to_pose_encoding, pose_encoding_to_extri_intri
from .preprocess import (
    PreprocessInfo,
    load_and_preprocess_images,
    load_and_preprocess_images_square,
    load_images,
    rescale_intrinsics,
    resample_maps_to_working,
    working_valid_mask,
)
from .weights import ENV_VAR, load_vggt, random_vggt, resolve_weights

__all__ = [
    "VGGT",
    "VGGTConfig",
    "ENV_VAR",
    "PreprocessInfo",
    "depth_to_world_points",
    "extri_intri_to_pose_encoding",
    "pose_encoding_to_extri_intri",
    "load_images",
    "load_and_preprocess_images",
    "load_and_preprocess_images_square",
    "rescale_intrinsics",
    "resample_maps_to_working",
    "working_valid_mask",
    "load_vggt",
    "random_vggt",
    "resolve_weights",
]
