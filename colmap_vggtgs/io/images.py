"""Image file loading: EXIF orientation, colour conversion, working resolution.

Every loader returns RGB. ``load_image`` gives float32 in [0, 1] at a working
resolution whose longest side is ``max_size`` (aspect kept, never upscaled,
``cv2.INTER_AREA``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError

logger = logging.getLogger(__name__)

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")

# EXIF orientations 5..8 swap width and height (transpose / 90 degree rotations).
_EXIF_ORIENTATION = 0x0112
_SWAPPING_ORIENTATIONS = (5, 6, 7, 8)


def is_image_file(path) -> bool:
    return Path(path).suffix.lower() in IMAGE_EXTS


def working_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """(W, H) with the longest side at most ``max_size`` (0: unchanged), aspect kept."""
    if max_size <= 0 or max(width, height) <= max_size:
        return int(width), int(height)
    s = max_size / max(width, height)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def image_size(path) -> tuple[int, int]:
    """(width, height) of an image file as displayed (after EXIF orientation).

    Reads only the header. Raises :class:`InputError` when the file is not a
    readable image.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            w, h = im.size
            try:
                orientation = im.getexif().get(_EXIF_ORIENTATION, 1)
            except Exception:  # malformed EXIF: PIL raises various errors; treat as upright
                orientation = 1
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise InputError(f"cannot read image {path}: {e}") from e
    return (h, w) if orientation in _SWAPPING_ORIENTATIONS else (w, h)


def exif_orientation(path) -> int:
    """The EXIF orientation tag of an image file (1 = upright / absent).

    Files with another value are displayed rotated or mirrored: tools that ignore
    EXIF (COLMAP, most 3DGS trainers) see different pixels than this reader, so an
    exporter should write the oriented pixels instead of linking such files."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.getexif().get(_EXIF_ORIENTATION, 1) or 1)
    except Exception:  # unreadable file or malformed EXIF (PIL raises assorted errors): upright
        return 1


def verify_image(path) -> tuple[int, int]:
    """Decode ``path`` cheaply (JPEG draft mode) to check it is readable; returns
    its displayed (width, height). Raises :class:`InputError` if it is not."""
    from PIL import Image, UnidentifiedImageError

    size = image_size(path)
    try:
        with Image.open(path) as im:
            if im.format == "JPEG":
                im.draft("RGB", (max(1, im.size[0] // 8), max(1, im.size[1] // 8)))
            im.load()
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as e:
        raise InputError(f"cannot decode image {path}: {e}") from e
    return size


def read_image_rgb8(path) -> np.ndarray:
    """Full-resolution RGB uint8 [H, W, 3] with EXIF orientation applied.

    Grayscale, palette, RGBA/LA (alpha dropped) and 16-bit images become RGB.
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im = ImageOps.exif_transpose(im)
            if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                a = np.asarray(im, dtype=np.float64)
                hi = 65535.0 if im.mode.startswith("I;16") or a.max() > 255 else 255.0
                g = np.clip(np.round(a / hi * 255.0), 0, 255).astype(np.uint8)
                return np.repeat(g[..., None], 3, axis=2)
            if im.mode == "F":
                g = np.clip(np.round(np.asarray(im) * 255.0), 0, 255).astype(np.uint8)
                return np.repeat(g[..., None], 3, axis=2)
            if im.mode != "RGB":
                im = im.convert("RGB")
            return np.array(im, dtype=np.uint8)
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as e:
        raise InputError(f"cannot decode image {path}: {e}") from e


def to_float_rgb(image: np.ndarray) -> np.ndarray:
    """uint8 / float RGB [H, W, 3] -> float32 in [0, 1]."""
    a = np.asarray(image)
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    return np.clip(a.astype(np.float32), 0.0, 1.0)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize [H, W, C] to ``size = (W, H)`` with cv2.INTER_AREA (INTER_LINEAR
    when enlarging); returns the input unchanged when the size already matches."""
    import cv2

    W, H = int(size[0]), int(size[1])
    if image.shape[1] == W and image.shape[0] == H:
        return image
    interp = cv2.INTER_AREA if (W <= image.shape[1] and H <= image.shape[0]) else cv2.INTER_LINEAR
    return cv2.resize(image, (W, H), interpolation=interp)


def load_image(path, max_size: int = 0, size: Optional[tuple[int, int]] = None) -> np.ndarray:
    """Load an image as float32 RGB [H, W, 3] in [0, 1].

    ``size = (W, H)`` forces that output size; otherwise the longest side is
    limited to ``max_size`` (0: full resolution).
    """
    rgb = read_image_rgb8(path)
    if size is None:
        size = working_size(rgb.shape[1], rgb.shape[0], max_size)
    return resize_image(to_float_rgb(rgb), size)
