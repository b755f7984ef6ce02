"""Synthetic data with exact ground truth, for tests, examples and benchmarks.

:mod:`.scene` renders box scenes through the OPENCV model along a trajectory
(``make_sequence``); :mod:`.reference_run` writes a run folder from known poses,
calibration and depth (``write_reference_run``; imported on its own: it loads the
exporters and torch).
"""

from .scene import (SCENES, TEXTURES, TRAJECTORIES, Scene, SyntheticSequence, camera_rays, default_camera,
                    get_scene, look_at, make_sequence, make_trajectory, undistort_pixels_exact)

__all__ = [
    "SCENES", "TEXTURES", "TRAJECTORIES", "Scene", "SyntheticSequence", "camera_rays", "default_camera",
    "get_scene", "look_at", "make_sequence", "make_trajectory", "undistort_pixels_exact",
]
