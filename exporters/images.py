"""``OUT/images``: the input frames under their COLMAP image names.

With it ``OUT`` is directly a gsplat / nerfstudio data folder (``sparse/0`` + ``images``).
Frames with a file are linked (one absolute symlink per file, relative names preserved, so
the folder holds exactly the model's images: gsplat pairs model names with the sorted file
list) or copied (``copy=True``). Video frames (``Frame.path is None``) are written as PNG from
``load_image(frame)``. The folder is built under a temporary name and renamed at the end.

A file whose stored pixels are not the ones the model describes is written from
``load_image(frame)`` instead, under its own name and format (JPEG at quality 95): one with an
EXIF orientation other than upright (COLMAP, its undistorter and most trainers read the
stored pixels and ignore the tag; the model's camera is the upright size), and one of another
size than the input's (``allow_mixed_sizes``: ``load_image`` gives it resized).
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.io.atomic import staging
from colmap_vggtgs.types import Frame

log = logging.getLogger(__name__)


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[:, :, ::-1]  # RGB -> BGR for cv2
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise ExportError(f"cannot write image {path}")


def _write_as_named(path: Path, image: np.ndarray) -> None:
    """Write RGB ``image`` in the format of ``path``'s extension (no EXIF: upright as stored)."""
    from PIL import Image

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    ext = path.suffix.lower()
    options = {"quality": 95, "subsampling": 0} if ext in (".jpg", ".jpeg") else (
        {"quality": 95} if ext == ".webp" else {})
    try:
        Image.fromarray(np.ascontiguousarray(img)).save(path, **options)
    except (OSError, ValueError, KeyError) as e:  # KeyError: PIL knows no format for the extension
        raise ExportError(f"cannot write image {path}: {e}") from e


def _stored_as_displayed(path: Path, size: Optional[tuple[int, int]]) -> bool:
    """Whether the file's stored pixels are upright (no EXIF rotation) and of ``size`` (W, H)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            try:
                orientation = int(im.getexif().get(0x0112, 1) or 1)
            except Exception:  # malformed EXIF (PIL raises assorted errors): read as upright
                orientation = 1
            stored = im.size
    except OSError as e:
        raise ExportError(f"cannot read image {path}: {e}") from e
    return orientation == 1 and (size is None or tuple(stored) == tuple(size))


def link_images(out_dir: str | os.PathLike, frames: Sequence[Frame], *, copy: bool = False,
                load_image: Optional[Callable[[Frame], np.ndarray]] = None,
                size: Optional[tuple[int, int]] = None) -> Path:
    """Create ``OUT/images`` with one entry per frame named ``frame.name``. Returns its path.

    ``load_image(frame) -> [H, W, 3]`` RGB (float in [0, 1] or uint8) at the input resolution is
    required for frames without a file (their names must end in ``.png``: the writer keeps the
    name as given) and for files whose stored pixels are not upright or not of ``size``
    (W, H; default: the first frame's displayed size, the input resolution).
    """
    final = Path(out_dir) / "images"
    if size is None and frames and frames[0].path is not None:
        from colmap_vggtgs.io.images import image_size

        size = image_size(frames[0].path)
    rewritten = 0
    with staging(final, directory=True) as tmp:
        for fr in frames:
            rel = Path(fr.name)
            if rel.is_absolute() or ".." in rel.parts:
                raise ExportError(f"frame name {fr.name!r} must be a relative path inside the input")
            dst = tmp / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if fr.path is None:
                if load_image is None:
                    raise ExportError(f"frame {fr.name!r} has no file; pass load_image to write it")
                _write_png(dst, load_image(fr))
            else:
                src = Path(fr.path).resolve()
                if not src.is_file():
                    raise ExportError(f"input frame {src} no longer exists")
                if not _stored_as_displayed(src, size):
                    if load_image is None:
                        raise ExportError(f"frame {fr.name!r} is EXIF-rotated or of another size; "
                                          "pass load_image to write it upright at the input size")
                    _write_as_named(dst, load_image(fr))
                    rewritten += 1
                elif copy:
                    shutil.copy2(src, dst)
                else:
                    os.symlink(src, dst)
    log.info("%s %d frames into %s%s", "copied" if copy else "linked", len(frames) - rewritten, final,
             f" ({rewritten} written upright at {size[0]}x{size[1]}: EXIF-rotated or of another size)"
             if rewritten else "")
    return final


def image_size_of(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file (reads the header through cv2)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ExportError(f"cannot read image {path}")
    return int(img.shape[1]), int(img.shape[0])
