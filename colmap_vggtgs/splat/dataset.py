"""Views and initial points of a COLMAP model, for training and evaluating 3D Gaussian Splatting.

:func:`load_colmap_views` reads a COLMAP model (``cameras``, ``images``, ``points3D``) and its
images, downscales every image so that its long side is at most ``max_side`` (intrinsics
scaled with it, :meth:`Camera.scaled`), and splits the views into training and held-out
test views by name.

The split (:func:`split_names`) is the one of gsplat's and 3DGS's COLMAP loaders: the
registered image names sorted (plain string order), every ``test_every``-th one from the
first (index % K == 0) held out. When several models of the same images are compared, the
split is made once on the reference model's names and passed to the others as
``test_names``, so that every model holds out the same images.

Cameras keep their COLMAP model's distortion (a PINHOLE undistorted dataset has none); the
pixel convention is OpenCV's (top-left pixel centre at (0, 0)), as everywhere in the package.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence

import numpy as np
import torch

from ..camera import Camera
from ..errors import InputError

log = logging.getLogger(__name__)


@dataclass
class SplatView:
    """One posed image."""

    name: str  # COLMAP image name (path relative to the image folder)
    image: torch.Tensor  # [H, W, 3] float32 RGB in [0, 1], CPU
    cam_from_world: np.ndarray  # [4, 4] float64, world -> camera (OpenCV axes)
    camera: Camera  # at W x H, OpenCV pixel convention (distortion as in the model)

    @property
    def size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height


@dataclass
class SplatScene:
    """The views of one model, split, and its 3D points (world frame of the poses)."""

    train: list[SplatView]
    test: list[SplatView]
    points: np.ndarray  # [P, 3] float64 world
    colors: np.ndarray  # [P, 3] float32 RGB in [0, 1]
    model_dir: Path
    image_dir: Path
    missing_test: list[str] = field(default_factory=list)  # requested test names this model lacks

    def camera_extent(self) -> float:
        """3DGS's scene scale: 1.1 x the largest distance of a training camera centre from their
        mean (``getNerfppNorm``); 1 when the centres coincide."""
        return camera_extent([v.cam_from_world for v in self.train])


def camera_extent(cam_from_world: Sequence[np.ndarray]) -> float:
    """1.1 x max |c_i - mean(c)| over camera centres c_i (world units), as 3DGS; 1.0 if degenerate."""
    T = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 4, 4)
    centres = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
    r = float(np.linalg.norm(centres - centres.mean(0), axis=1).max()) * 1.1 if len(T) else 0.0
    return r if r > 1e-9 else 1.0


def split_names(names: Iterable[str], test_every: int) -> tuple[list[str], list[str]]:
    """(train, test) names: sorted, index % test_every == 0 held out (gsplat's / 3DGS's rule)."""
    if test_every < 2:
        raise InputError(f"test_every must be >= 2 (one held-out image in every K), got {test_every}")
    ordered = sorted(names)
    test = [n for i, n in enumerate(ordered) if i % test_every == 0]
    train = [n for i, n in enumerate(ordered) if i % test_every != 0]
    return train, test


def scaled_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """Size with the long side at most ``max_side`` (0: unchanged), aspect kept, never upscaled."""
    if max_side <= 0 or max(width, height) <= max_side:
        return int(width), int(height)
    s = max_side / max(width, height)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def load_image_at(path: Path, size: tuple[int, int]) -> torch.Tensor:
    """[H, W, 3] float32 in [0, 1] at ``size = (W, H)`` (cv2.INTER_AREA when shrinking)."""
    from ..io.images import read_image_rgb8, resize_image, to_float_rgb

    rgb = read_image_rgb8(path)
    return torch.from_numpy(np.ascontiguousarray(resize_image(to_float_rgb(rgb), size)))


def read_model(model_dir: str | os.PathLike):
    """A pycolmap.Reconstruction; InputError when the folder holds none."""
    import pycolmap

    model_dir = Path(model_dir)
    if not any((model_dir / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
        raise InputError(f"no COLMAP model in {model_dir} (expected cameras.bin / images.bin / points3D.bin)")
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError) as e:
        raise InputError(f"cannot read the COLMAP model in {model_dir}: {e}") from e


def registered_names(rec) -> list[str]:
    return sorted(img.name for img in rec.images.values() if img.has_pose)


def load_colmap_views(model_dir: str | os.PathLike, image_dir: str | os.PathLike, *, test_every: int = 8,
                      test_names: Optional[Sequence[str]] = None, max_side: int = 1000,
                      require_pinhole: bool = False, rec=None) -> SplatScene:
    """Read a COLMAP model and its images into a :class:`SplatScene`.

    Args:
        model_dir: folder with the COLMAP model files.
        image_dir: folder the model's image names are relative to.
        test_every: hold out every K-th registered image (sorted by name) when ``test_names`` is None.
        test_names: the held-out images (names this model lacks are listed in ``missing_test``).
        max_side: long side of the loaded images in pixels (0: full size); intrinsics follow.
        require_pinhole: raise InputError if a camera has distortion (gsplat's pinhole path).
        rec: an already loaded pycolmap.Reconstruction of ``model_dir``.

    Raises:
        InputError: no model, missing images, or a split that leaves no training or no test view.
    """
    model_dir, image_dir = Path(model_dir), Path(image_dir)
    rec = rec if rec is not None else read_model(model_dir)
    names = registered_names(rec)
    if test_names is None:
        train_names, test_list = split_names(names, test_every)
    else:
        have = set(names)
        test_list = [n for n in test_names if n in have]
        train_names = [n for n in names if n not in set(test_names)]
    missing_test = [] if test_names is None else [n for n in test_names if n not in set(names)]
    if test_names is not None and not test_list:
        raise InputError(f"none of the {len(test_names)} held-out images is registered in the model in {model_dir}")
    if not train_names or not test_list:
        raise InputError(f"the model in {model_dir} has {len(names)} registered images: too few to hold out every "
                         f"{test_every}-th as a test view and train on the rest (need at least 2)")
    by_name = {img.name: img for img in rec.images.values() if img.has_pose}
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise InputError(f"{len(missing)} images of the model in {model_dir} are missing in {image_dir}, "
                         f"e.g. {missing[0]}")

    def view(name: str) -> SplatView:
        img = by_name[name]
        c = rec.cameras[img.camera_id]
        cam = Camera.from_colmap(c.model.name, int(c.width), int(c.height), list(c.params))
        if require_pinhole and np.any(cam.dist() != 0):
            raise InputError(f"camera {img.camera_id} of {model_dir} is {c.model.name} with distortion; "
                             "train on an undistorted (PINHOLE) model")
        size = scaled_size(cam.width, cam.height, max_side)
        cam = cam.scaled(*size)
        T = np.eye(4)
        T[:3] = img.cam_from_world().matrix()
        return SplatView(name=name, image=load_image_at(image_dir / name, size), cam_from_world=T, camera=cam)

    pts, cols = [], []
    for p in rec.points3D.values():
        pts.append(p.xyz)
        cols.append(p.color)
    points = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    colors = (np.asarray(cols, dtype=np.float32).reshape(-1, 3) / 255.0)
    scene = SplatScene(train=[view(n) for n in train_names], test=[view(n) for n in test_list], points=points,
                       colors=colors, model_dir=model_dir, image_dir=image_dir, missing_test=missing_test)
    log.info("%s: %d training and %d test views at %dx%d, %d points3D", model_dir, len(scene.train),
             len(scene.test), *scene.train[0].size, len(points))
    return scene
