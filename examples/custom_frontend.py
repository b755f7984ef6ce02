"""Plug your own prior into the pipeline: a frontend for a depth sensor with its own poses.

    python examples/custom_frontend.py IMAGES DEPTH TRAJECTORY CALIBRATION OUT

A frontend turns one window of keyframes into a ``WindowPrior`` (per frame ``cam_from_world``,
K, z-depth, confidence) at the working resolution. Subclass
:class:`colmap_vggtgs.frontend.Frontend` and implement ``infer``; every other hook (``submit``,
``shrink``, ``close``, ...) has a do-nothing default. This one reads what an RGB-D camera with
visual-inertial odometry records (a phone's LiDAR and AR poses, a TUM RGB-D sequence):

* ``DEPTH/<image stem>.npy``: z-depth in metres, [H0, W0] float at the input resolution (0: none);
* ``TRAJECTORY``: camera-to-world poses in TUM format, one per image timestamp;
* ``CALIBRATION``: the sensor's intrinsics as JSON (``{"model", "width", "height", "params",
  "convention"}``, as ``examples/make_synthetic_sequence.py`` writes them).

The pipeline then refines the poses, the calibration (distortion included) and the Gaussians
in each window's bundle adjustment, aligns the submaps and exports as usual.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.config import Settings, parse_set_items
from colmap_vggtgs.errors import FrontendError
from colmap_vggtgs.eval.calibration import read_calibration_json
from colmap_vggtgs.frontend import Frontend
from colmap_vggtgs.frontend.base import build_prior, check_window
from colmap_vggtgs.geometry import se3_inverse
from colmap_vggtgs.io.tum import read_tum
from colmap_vggtgs.pipeline import RunResult, reconstruct
from colmap_vggtgs.types import Frame, WindowPrior


class DepthSensorFrontend(Frontend):
    """Priors from recorded depth maps, poses and intrinsics (see the module docstring)."""

    name = "depth-sensor"

    def __init__(self, depth_dir: Path, trajectory: Path, camera: Camera) -> None:
        self.depth_dir = Path(depth_dir)
        self.camera = camera  # at the input resolution, OpenCV pixel convention
        stamps, world_from_cam = read_tum(trajectory)
        self.cam_from_world = {round(float(t), 6): T for t, T in zip(stamps, se3_inverse(world_from_cam))}

    def infer(self, frames: list[Frame], images: np.ndarray) -> WindowPrior:
        """``images``: [S, H, W, 3] float32 in [0, 1] at the working resolution."""
        S, H, W = check_window(frames, images)
        K = self.camera.scaled(W, H).K()  # the sensor's intrinsics at the working resolution
        poses, depths = [], []
        for f in frames:
            T = self.cam_from_world.get(round(f.timestamp, 6))
            if T is None:
                raise FrontendError(f"{self.name}: no pose for {f.name} (timestamp {f.timestamp})")
            depth_file = self.depth_dir / (Path(f.name).stem + ".npy")
            if not depth_file.is_file():
                raise FrontendError(f"{self.name}: no depth map {depth_file}")
            depth = np.load(depth_file).astype(np.float32)
            depths.append(cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST))  # no mixed edges
            poses.append(T)
        # build_prior makes the poses window-local and the shared camera from K (distortion zero)
        return build_prior(frames, images, np.stack(poses), np.repeat(K[None], S, axis=0), np.stack(depths),
                           confidence=None, valid=None, source=self.name)


def main(images: Path, depth: Path, trajectory: Path, calibration: Path, out: Path, *,
         overrides: Optional[dict[str, Any]] = None, overwrite: bool = False, progress: bool = True) -> RunResult:
    """Reconstruct ``images`` into the run folder ``out`` with :class:`DepthSensorFrontend`.

    ``overrides``: nested settings, e.g. ``{"ba": {"iterations": 100}}`` (kept as given on the CPU).
    """
    overrides = overrides or {}
    settings = Settings.from_preset("default").merged(overrides)
    user_keys = {(section, key) for section, values in overrides.items() if isinstance(values, dict)
                 for key in values}
    frontend = DepthSensorFrontend(depth, trajectory, read_calibration_json(calibration))
    return reconstruct(images, out, settings, overwrite=overwrite, progress=progress, user_keys=user_keys,
                       frontend=frontend)


if __name__ == "__main__":  # the guard that spawned BA worker processes need
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", type=Path, help="image folder")
    p.add_argument("depth", type=Path, help="folder of <image stem>.npy depth maps (metres)")
    p.add_argument("trajectory", type=Path, help="camera-to-world poses, TUM format")
    p.add_argument("calibration", type=Path, help="intrinsics JSON")
    p.add_argument("out", type=Path, help="output run folder")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args()
    result = main(a.images, a.depth, a.trajectory, a.calibration, a.out, overrides=parse_set_items(a.set),
                  overwrite=a.overwrite)
    print(f"wrote {result.out_dir}: {result.summary['frames']} frames, {result.summary['submaps']} submaps")
