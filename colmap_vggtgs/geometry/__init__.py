"""Rigid and similarity transforms.

Naming: ``b_from_a`` maps coordinates of frame a to frame b, e.g. ``cam_from_world``
(x_cam = R x_world + t). Quaternions carry their order in the name
(``quat_wxyz`` here; pycolmap's Python API uses xyzw). Twists ``xi`` are
``[..., 6] = (v, w)``: translation part first, then rotation.
"""

from .lie import (
    se3_exp,
    se3_inverse,
    skew,
    so3_exp,
    so3_log,
    quat_wxyz_to_rotmat,
    rotmat_to_quat_wxyz,
    make_pose,
    rotation_angle_deg,
    rotation_between,
)
from .sim3 import Sim3, umeyama

__all__ = [
    "se3_exp", "se3_inverse", "skew", "so3_exp", "so3_log", "quat_wxyz_to_rotmat",
    "rotmat_to_quat_wxyz", "make_pose", "rotation_angle_deg", "rotation_between", "Sim3",
    "umeyama",
]
