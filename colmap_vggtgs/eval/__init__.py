"""Evaluation against ground truth: ATE/RPE (evo-compatible) and calibration error.

``evaluate(out_dir, gt_path, gt_calib=None, gt_timestamps="stamp", delta=1, align="sim3")``
is the entry function behind ``colmap-vggtgs evaluate``.
"""

from .calibration import (CalibrationErrors, calibration_errors, grid_pixels, read_calibration_json,
                          read_estimated_camera)
from .evaluate import evaluate
from .trajectory import TrajectoryMetrics, associate, ate, evaluate_trajectory, rpe

__all__ = [
    "evaluate", "evaluate_trajectory", "associate", "ate", "rpe", "TrajectoryMetrics",
    "calibration_errors", "CalibrationErrors", "grid_pixels", "read_calibration_json", "read_estimated_camera",
]
