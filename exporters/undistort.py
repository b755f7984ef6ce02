"""``OUT/undistorted/{images,sparse/0}``: a PINHOLE dataset for the original 3DGS code.

``pycolmap.undistort_images`` writes ``images/`` and ``sparse/`` (model files directly in
it, as COLMAP's image_undistorter does) plus stereo scaffolding; 3DGS expects
``sparse/0``, so the model files are moved there. Built under a temporary name and renamed.

Two ways to write it, with the same files as the result:

* :func:`write_undistorted`: one call once ``OUT/sparse/0`` exists.
* :class:`UndistortedWriter`: in two passes on background threads, so that the image warping
  (most of the time: COLMAP's own threads, with the interpreter lock released) runs while the
  COLMAP model is still being built. The undistorted images depend on the cameras alone, so
  the first pass undistorts every image of a points-free model (the cameras and images of
  :func:`~colmap_vggtgs.exporters.colmap_model.colmap_frames_model`); once ``OUT/sparse/0`` is
  written, the second pass (alongside the first if that still runs) undistorts the full model
  and only one image (COLMAP writes the whole undistorted reconstruction whatever images it is
  asked for; one image takes a fraction of the time of all: docs/benchmarks.md), and its
  model replaces the first pass's.

Image names: the original 3DGS reader opens ``images/<basename of the name>`` and keys each
image by its basename up to the first dot, so names in sub-folders (``rgb/x.jpg``) are not
found and dotted names (TUM's ``1341847981.726650.jpg``) collide. When the model's names are
not flat and unique up to their first dot, the undistorted images are renamed (dots and
slashes of the stem become ``_``; an index prefix where that still collides), in the model
and on disk, and ``undistorted/image_names.json`` maps each name of ``OUT/sparse/0`` to its
undistorted name (:func:`trainer_names`).

Before COLMAP reads ``OUT/images``, every image's stored size is checked against its camera
(COLMAP aborts the process on a mismatch).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
import threading
import time
from concurrent.futures import Future
from pathlib import Path, PurePosixPath
from typing import Iterable, Optional

from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.io.atomic import staging
from colmap_vggtgs.sfm.workspace import quiet_colmap

log = logging.getLogger(__name__)

UNDISTORT_NICE = 10  # niceness added to the background undistortion (0 normal, 19 lowest): see _lower_priority
NAMES_FILE = "image_names.json"  # OUT/undistorted/: model name -> undistorted name, when they differ


def trainer_key(name: str) -> str:
    """What the original 3DGS reader keys an image by: its basename up to the first dot."""
    return PurePosixPath(name).name.split(".")[0]


def trainer_names(names: Iterable[str]) -> dict[str, str]:
    """Undistorted image names for the model's ``names``: each name itself when every name is
    flat (no folder) and unique up to its first dot (:func:`trainer_key`); otherwise every name
    with the dots and slashes of its stem made ``_`` (``rgb/1341847981.726650.jpg`` ->
    ``rgb_1341847981_726650.jpg``), with a ``NNNNNN_`` prefix (its position in sorted order) if
    that still collides."""
    names = list(names)

    def fine(mapping: dict[str, str]) -> bool:
        new = list(mapping.values())
        keys = [trainer_key(n).lower() for n in new]  # lower: a case-insensitive filesystem
        return all("/" not in n and trainer_key(n) for n in new) and len(set(keys)) == len(keys)

    same = {n: n for n in names}
    if fine(same):
        return same
    flat = {}
    for n in names:
        p = PurePosixPath(n)
        flat[n] = str(p.with_suffix("")).replace("/", "_").replace(".", "_") + p.suffix
    if fine(flat):
        return flat
    return {n: f"{i:06d}_{flat[n]}" for i, n in enumerate(sorted(names))}


def _rename_for_trainers(tmp: Path) -> dict[str, str]:
    """Rename the undistorted images in ``tmp/images`` and ``tmp/sparse/0`` to
    :func:`trainer_names`; write the mapping into ``tmp/image_names.json``. Returns the renames."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(tmp / "sparse" / "0"))
    mapping = trainer_names(im.name for im in rec.images.values())
    renamed = {a: b for a, b in mapping.items() if a != b}
    if not renamed:
        return {}
    images = tmp / "images"
    for im in rec.images.values():
        new = renamed.get(im.name)
        if new is not None:
            os.replace(images / im.name, images / new)
            im.name = new
    for d in sorted((p for p in images.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        with contextlib.suppress(OSError):
            d.rmdir()  # the emptied sub-folders
    rec.write_binary(str(tmp / "sparse" / "0"))
    (tmp / NAMES_FILE).write_text(json.dumps({
        "why": "the original 3DGS reader opens images/<basename> and keys images by the basename up to "
               "its first dot: these images are renamed from their names in OUT/sparse/0",
        "undistorted_from_model": renamed}, indent=1) + "\n")
    log.info("renamed %d undistorted images for the original 3DGS reader (flat, unique up to the first dot; "
             "%s)", len(renamed), NAMES_FILE)
    return renamed


def check_image_sizes(rec, image_dir: Path) -> None:
    """ExportError unless every image of the pycolmap Reconstruction ``rec`` is a file in
    ``image_dir`` whose stored size (EXIF ignored, as COLMAP reads it) is its camera's:
    COLMAP's undistorter aborts the process on a mismatch."""
    from PIL import Image

    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        path = Path(image_dir) / im.name
        try:
            with Image.open(path) as f:
                size = f.size
        except OSError as e:
            raise ExportError(f"cannot undistort {path}: {e}") from e
        if tuple(size) != (cam.width, cam.height):
            raise ExportError(f"cannot undistort {path}: it is {size[0]}x{size[1]} but its camera is "
                              f"{cam.width}x{cam.height}")


def _undistort(output: Path, model_dir: Path, image_dir: Path, final: Path, max_image_size: int,
               image_names: Optional[list[str]] = None, cancel=None) -> None:
    """One ``pycolmap.undistort_images`` call; I/O failures become ExportError naming ``final``."""
    import pycolmap

    opts = pycolmap.UndistortCameraOptions()
    if max_image_size > 0:
        opts.max_image_size = int(max_image_size)
    extra = {"cancellation_token": cancel} if cancel is not None else {}
    try:
        pycolmap.undistort_images(output_path=str(output), input_path=str(model_dir), image_path=str(image_dir),
                                  image_names=image_names or [], undistort_options=opts, **extra)
    except (RuntimeError, ValueError) as e:  # pycolmap reports I/O failures as RuntimeError
        raise ExportError(f"cannot write the undistorted dataset to {final}: {e}") from e


def _model_files(sparse: Path, final: Path) -> list[Path]:
    files = [p for p in sparse.iterdir() if p.is_file()] if sparse.is_dir() else []
    if not files:
        raise ExportError(f"pycolmap.undistort_images wrote no model into {sparse} (for {final})")
    return files


def _check_inputs(model_dir: Path, image_dir: Path) -> None:
    if not (model_dir / "cameras.bin").exists() and not (model_dir / "cameras.txt").exists():
        raise ExportError(f"no COLMAP model in {model_dir} to undistort")
    if not image_dir.is_dir():
        raise ExportError(f"no image folder {image_dir} to undistort")


def _finish_folder(tmp: Path, final: Path, keep_stereo: bool, num_images: Optional[int] = None,
                   num_points3D: Optional[int] = None) -> None:
    _verify_undistorted(tmp, final, num_images, num_points3D)
    # (kept with the stereo/ scaffolding, whose configuration names the images as the model does)
    if not keep_stereo and _rename_for_trainers(tmp):
        _verify_undistorted(tmp, final, num_images, num_points3D)
    if not keep_stereo:
        shutil.rmtree(tmp / "stereo", ignore_errors=True)
        for p in tmp.glob("run-colmap-*.sh"):
            p.unlink()


def write_undistorted(out_dir: str | os.PathLike, *, model_dir: str | os.PathLike | None = None,
                      image_dir: str | os.PathLike | None = None, max_image_size: int = -1,
                      keep_stereo: bool = False) -> Path:
    """Undistort ``OUT/sparse/0`` with ``OUT/images`` into ``OUT/undistorted``. Returns that path.

    ``max_image_size`` > 0 caps the undistorted images' longest side (COLMAP option).
    ``keep_stereo`` keeps COLMAP's ``stereo/`` folder and scripts (PatchMatch scaffolding).
    """
    out_dir = Path(out_dir)
    model_dir = Path(model_dir) if model_dir else out_dir / "sparse" / "0"
    image_dir = Path(image_dir) if image_dir else out_dir / "images"
    _check_inputs(model_dir, image_dir)
    import pycolmap

    check_image_sizes(pycolmap.Reconstruction(str(model_dir)), image_dir)
    final = out_dir / "undistorted"
    with staging(final, directory=True) as tmp:
        with quiet_colmap():
            _undistort(tmp, model_dir, image_dir, final, max_image_size)
        sparse = tmp / "sparse"
        files = _model_files(sparse, final)
        (sparse / "0").mkdir()
        for p in files:
            os.replace(p, sparse / "0" / p.name)
        _finish_folder(tmp, final, keep_stereo)
    log.info("undistorted PINHOLE dataset -> %s", final)
    return final


class UndistortedWriter:
    """``OUT/undistorted`` on a background thread, started before ``OUT/sparse/0`` exists.

    ``frames_model``: a pycolmap.Reconstruction with the exported cameras and every image
    registered (:func:`~colmap_vggtgs.exporters.colmap_model.colmap_frames_model`), the same
    cameras that ``OUT/sparse/0`` will have; ``OUT/images`` must exist. The images are
    undistorted at once; call :meth:`model_written` when ``OUT/sparse/0`` is in place, then
    :meth:`result` for the path (or the ExportError). :meth:`close` (also on leaving a ``with``
    block) cancels an unfinished writer, waits for its threads and leaves no temporary behind.
    Writes what :func:`write_undistorted` would for the final model. Its threads run at a lower
    priority (see ``_lower_priority``).
    """

    def __init__(self, out_dir: str | os.PathLike, frames_model, *, image_dir: str | os.PathLike | None = None,
                 max_image_size: int = -1, keep_stereo: bool = False) -> None:
        import pycolmap

        self.out_dir = Path(out_dir)
        self.final = self.out_dir / "undistorted"
        self._image_dir = Path(image_dir) if image_dir else self.out_dir / "images"
        if not self._image_dir.is_dir():
            raise ExportError(f"no image folder {self._image_dir} to undistort")
        check_image_sizes(frames_model, self._image_dir)
        self._max_image_size = int(max_image_size)
        self._keep_stereo = keep_stereo
        self._first_image = frames_model.images[min(frames_model.reg_image_ids())].name
        self._model: Optional[tuple] = None  # (model folder, images, points3D) once written
        self._go = threading.Event()  # set by model_written or close
        self._cancelled = False
        self._cancel = pycolmap.CancellationToken()
        self._future: Future = Future()
        self.seconds: dict[str, float] = {}  # wall time of each pass ("images", "model")
        self._thread = threading.Thread(target=self._run, args=(frames_model,), name="export-undistort", daemon=True)
        self._thread.start()

    def model_written(self, model_dir: str | os.PathLike | None = None, *, num_images: Optional[int] = None,
                      num_points3D: Optional[int] = None) -> None:
        """``OUT/sparse/0`` (or ``model_dir``) is complete: finish from it. ``num_images`` and
        ``num_points3D``, if given, are checked against the undistorted model (the second pass
        relies on COLMAP writing the whole reconstruction)."""
        model_dir = Path(model_dir) if model_dir else self.out_dir / "sparse" / "0"
        self._model = (model_dir, num_images, num_points3D)
        self._go.set()

    def result(self, timeout: Optional[float] = None) -> Path:
        """``OUT/undistorted`` once written; raises what the writer raised (ExportError)."""
        return self._future.result(timeout)

    def close(self) -> None:
        """Cancel an unfinished writer and wait for its thread (nothing of it is left on disk)."""
        if not self._future.done():
            self._cancelled = True
            self._cancel.cancel()
            self._go.set()
        self._thread.join()

    def __enter__(self) -> "UndistortedWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self, frames_model) -> None:
        _lower_priority()
        try:
            path = self._write(frames_model)
        except BaseException as e:  # handed to the caller through result()
            self._future.set_exception(e)
        else:
            self._future.set_result(path)

    def _write(self, frames_model) -> Path:
        final = self.final
        with staging(final, directory=True) as tmp, quiet_colmap():
            cameras_dir = tmp / ".frames-model"
            cameras_dir.mkdir()
            try:
                frames_model.write(cameras_dir)
            except (RuntimeError, ValueError) as e:
                raise ExportError(f"cannot write the undistorted dataset to {final}: {e}") from e
            # pass 1 on its own thread: every image, from the cameras (its points-free sparse/ is replaced)
            images: Future = Future()
            thread = threading.Thread(target=self._images_pass, args=(images, tmp, cameras_dir),
                                      name="export-undistort-images", daemon=True)
            thread.start()
            try:
                self._go.wait()
                if images.done() and images.exception() is not None:
                    raise images.exception()
                if self._model is None or self._cancelled:
                    raise ExportError(f"writing {final} was cancelled")
                model_dir, num_images, num_points3D = self._model
                _check_inputs(model_dir, self._image_dir)
                # pass 2, here and while pass 1 may still run (its reading and writing of the model
                # use one core): the undistorted full reconstruction, and one image warped again
                t0 = time.perf_counter()
                model_pass = tmp / ".model-pass"
                _undistort(model_pass, model_dir, self._image_dir, final, self._max_image_size,
                           image_names=[self._first_image], cancel=self._cancel)
                self.seconds["model"] = time.perf_counter() - t0
            except BaseException:
                self._cancel.cancel()  # pass 1 too
                raise
            finally:
                thread.join()
            images.result()
            shutil.rmtree(cameras_dir)
            sparse = tmp / "sparse"
            for p in _model_files(sparse, final):
                p.unlink()
            (sparse / "0").mkdir()
            for p in _model_files(model_pass / "sparse", final):
                os.replace(p, sparse / "0" / p.name)
            shutil.rmtree(model_pass)
            _finish_folder(tmp, final, self._keep_stereo, num_images, num_points3D)
        log.info("undistorted PINHOLE dataset -> %s (images %.1f s; model %.1f s, from the model's arrival)",
                 final, self.seconds["images"], self.seconds["model"])
        return final

    def _images_pass(self, done: Future, tmp: Path, cameras_dir: Path) -> None:
        _lower_priority()
        try:
            t0 = time.perf_counter()
            _undistort(tmp, cameras_dir, self._image_dir, self.final, self._max_image_size, cancel=self._cancel)
            self.seconds["images"] = time.perf_counter() - t0
        except BaseException as e:
            done.set_exception(e)
            self._go.set()  # the model pass need not wait: the writer has failed
        else:
            done.set_result(None)


def _lower_priority() -> None:
    """Lower this thread's scheduling priority (Linux: the threads COLMAP starts from it inherit
    it). The undistortion then takes the cores the export's main thread leaves idle instead of
    slowing it down: that thread is the export's critical path, and the undistortion has until
    the model is written to warp the images."""
    if not sys.platform.startswith("linux"):  # elsewhere the priority is the whole process's
        return
    tid = threading.get_native_id()
    try:
        nice = min(os.getpriority(os.PRIO_PROCESS, os.getpid()) + UNDISTORT_NICE, 19)  # the main thread's + 10
        if os.getpriority(os.PRIO_PROCESS, tid) < nice:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
    except OSError as e:  # e.g. a sandbox that forbids it: only slower
        log.debug("could not lower the undistortion's priority: %s", e)


def _verify_undistorted(tmp: Path, final: Path, num_images: Optional[int] = None,
                        num_points3D: Optional[int] = None) -> None:
    """COLMAP does not report failed writes (full disk): read the model back, check every image
    (and the numbers of images and points3D when given)."""
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(tmp / "sparse" / "0"))
        names = [img.name for img in rec.images.values()]
    except Exception as e:  # truncated files raise anything from IndexError to RuntimeError
        raise ExportError(f"writing the undistorted dataset to {final} failed: its model does not read back "
                          f"({shutil.disk_usage(tmp).free / 2**20:.1f} MiB free on that disk)") from e
    for what, got, want in (("images", len(names), num_images), ("points3D", rec.num_points3D(), num_points3D)):
        if want is not None and got != want:
            raise ExportError(f"the undistorted model in {final} has {got} {what}, its source {want}")
    bad = [n for n in names if not (tmp / "images" / n).is_file() or (tmp / "images" / n).stat().st_size == 0]
    if bad:
        raise ExportError(f"writing the undistorted dataset to {final} failed for {len(bad)} images, e.g. {bad[0]} "
                          f"({shutil.disk_usage(tmp).free / 2**20:.1f} MiB free on that disk)")
