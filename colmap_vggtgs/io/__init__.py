"""Input/output of frames and trajectories.

``read_frames(path, settings) -> FrameSource`` reads image folders, videos and TUM
sequences; ``colmap_vggtgs.io.tum`` reads and writes TUM trajectories.
"""

from .frames import FrameSource, VIDEO_EXTS, natural_key, natural_sort, read_frames
from .images import IMAGE_EXTS, exif_orientation, image_size, load_image, read_image_rgb8, working_size
from .tum import read_rgb_txt, read_tum, write_tum

__all__ = [
    "FrameSource", "VIDEO_EXTS", "IMAGE_EXTS", "read_frames", "natural_key", "natural_sort",
    "exif_orientation", "image_size", "load_image", "read_image_rgb8", "working_size", "read_tum", "write_tum", "read_rgb_txt",
]
