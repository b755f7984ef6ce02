"""Structure from motion over the run's images with COLMAP: workspace, photo-collection mapping
and the final adjustment that defines the exported camera, poses and points3D."""

from .calibrate import AdjustReport, AdjustSettings, adjust_model, opencv_camera
from .model import SparseModel
from .photos import map_photos, photo_pairs

__all__ = ["AdjustReport", "AdjustSettings", "adjust_model", "opencv_camera", "SparseModel",
           "map_photos", "photo_pairs"]
