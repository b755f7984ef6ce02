"""``OUT/undistorted/{images,sparse/0}``: a PINHOLE dataset for the original 3DGS code.

``pycolmap.undistort_images`` writes ``images/`` and ``sparse/`` (model files directly in
it, as COLMAP's image_undistorter does) plus stereo scaffolding; 3DGS expects
``sparse/0``, so the model files are moved there. Built under a temporary name and renamed.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

from colmap_vggtgs.errors import ExportError

from .atomic import staging

log = logging.getLogger(__name__)


def write_undistorted(out_dir: str | os.PathLike, *, model_dir: str | os.PathLike | None = None,
                      image_dir: str | os.PathLike | None = None, max_image_size: int = -1,
                      keep_stereo: bool = False) -> Path:
    """Undistort ``OUT/sparse/0`` with ``OUT/images`` into ``OUT/undistorted``. Returns that path.

    ``max_image_size`` > 0 caps the undistorted images' longest side (COLMAP option).
    ``keep_stereo`` keeps COLMAP's ``stereo/`` folder and scripts (PatchMatch scaffolding).
    """
    import pycolmap

    out_dir = Path(out_dir)
    model_dir = Path(model_dir) if model_dir else out_dir / "sparse" / "0"
    image_dir = Path(image_dir) if image_dir else out_dir / "images"
    if not (model_dir / "cameras.bin").exists() and not (model_dir / "cameras.txt").exists():
        raise ExportError(f"no COLMAP model in {model_dir} to undistort")
    if not image_dir.is_dir():
        raise ExportError(f"no image folder {image_dir} to undistort")
    final = out_dir / "undistorted"
    with staging(final, directory=True) as tmp:
        opts = pycolmap.UndistortCameraOptions()
        if max_image_size > 0:
            opts.max_image_size = int(max_image_size)
        old_level = pycolmap.logging.minloglevel
        if not os.environ.get("COLMAP_VGGTGS_COLMAP_LOG"):
            pycolmap.logging.minloglevel = 2  # COLMAP's per-image lines: errors only
        try:
            pycolmap.undistort_images(output_path=str(tmp), input_path=str(model_dir),
                                      image_path=str(image_dir), undistort_options=opts)
        except (RuntimeError, ValueError) as e:  # pycolmap reports I/O failures as RuntimeError
            raise ExportError(f"cannot write the undistorted dataset to {final}: {e}") from e
        finally:
            pycolmap.logging.minloglevel = old_level
        sparse = tmp / "sparse"
        files = [p for p in sparse.iterdir() if p.is_file()] if sparse.is_dir() else []
        if not files:
            raise ExportError(f"pycolmap.undistort_images wrote no model into {sparse}")
        (sparse / "0").mkdir()
        for p in files:
            os.replace(p, sparse / "0" / p.name)
        _verify_undistorted(tmp, final)
        if not keep_stereo:
            shutil.rmtree(tmp / "stereo", ignore_errors=True)
            for p in tmp.glob("run-colmap-*.sh"):
                p.unlink()
    log.info("undistorted PINHOLE dataset -> %s", final)
    return final


def _verify_undistorted(tmp: Path, final: Path) -> None:
    """COLMAP does not report failed writes (full disk): read the model back, check every image."""
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(tmp / "sparse" / "0"))
        names = [img.name for img in rec.images.values()]
    except Exception as e:  # truncated files raise anything from IndexError to RuntimeError
        raise ExportError(f"writing the undistorted dataset to {final} failed: its model does not read back "
                          f"({shutil.disk_usage(tmp).free / 2**20:.1f} MiB free on that disk)") from e
    bad = [n for n in names if not (tmp / "images" / n).is_file() or (tmp / "images" / n).stat().st_size == 0]
    if bad:
        raise ExportError(f"writing the undistorted dataset to {final} failed for {len(bad)} images, e.g. {bad[0]} "
                          f"({shutil.disk_usage(tmp).free / 2**20:.1f} MiB free on that disk)")
