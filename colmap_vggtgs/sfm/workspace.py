"""A COLMAP workspace for one run's images: image folder, database, features and matches.

The images COLMAP sees are the run's frames at (or near) their input resolution, named by
their frame names (the COLMAP image names of the exported model). Files that COLMAP reads
exactly as our reader does (upright, the right size) are linked; others (EXIF-rotated, video
frames, a size cap) are written as PNG from the decoded pixels, so every tool sees the same
image.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..camera import Camera
from ..types import Frame

log = logging.getLogger(__name__)

# COLMAP's two-view RANSAC draws a new seed every run by default (-1); fixed, the same images
# give the same matches.
RANSAC_SEED = 0


@dataclass
class Workspace:
    """Where COLMAP works for one run: ``image_dir`` holds one file per frame, named
    ``names[frame index]``; ``db_path`` is the COLMAP database."""

    root: Path
    image_dir: Path
    db_path: Path
    names: dict[int, str]  # frame index -> image name (relative to image_dir)
    size: tuple[int, int]  # (W, H) of the images COLMAP sees

    @property
    def frame_of(self) -> dict[str, int]:
        return {n: fi for fi, n in self.names.items()}


def make_workspace(root: Path, frames: Sequence[Frame], source, max_image_size: int = 0,
                   threads: int = 4) -> Workspace:
    """Lay out ``root/images`` with the frames COLMAP will read: a file stored upright at the
    input size is linked, any other (EXIF-rotated, another size, a video frame) written as PNG.

    ``source``: a :class:`~colmap_vggtgs.io.FrameSource` (``load_original``, ``original_size``).
    ``max_image_size``: longest side of the images (0: the input resolution).
    """
    from ..io.images import exif_orientation, image_size, resize_image, working_size

    root = Path(root)
    image_dir = root / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    W0, H0 = (int(v) for v in source.original_size)
    W, H = working_size(W0, H0, max_image_size)
    names = {int(f.index): _safe_name(f.name) for f in frames}

    def place(f: Frame) -> None:
        dst = image_dir / names[int(f.index)]
        dst.parent.mkdir(parents=True, exist_ok=True)
        if (f.path is not None and (W, H) == (W0, H0) and exif_orientation(f.path) == 1
                and Path(f.path).suffix.lower() in (".jpg", ".jpeg", ".png") and image_size(f.path) == (W0, H0)):
            if dst.is_symlink() or dst.exists():
                dst.unlink()
            os.symlink(Path(f.path).resolve(), dst)
            return
        import cv2

        rgb = np.ascontiguousarray(resize_image(source.load_original(f), (W, H)))
        png = dst.with_suffix(dst.suffix + ".png") if dst.suffix.lower() != ".png" else dst
        if not cv2.imwrite(str(png), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {png}")
        names[int(f.index)] = str(png.relative_to(image_dir))

    with ThreadPoolExecutor(max_workers=max(1, min(threads, len(frames)))) as pool:
        list(pool.map(place, frames))
    return Workspace(root, image_dir, root / "database.db", names, (W, H))


def _safe_name(name: str) -> str:
    """A frame name usable as a relative path inside the workspace (no '..', no absolute)."""
    parts = [p for p in Path(name).parts if p not in ("", ".", "..", "/")]
    return str(Path(*parts)) if parts else "image"


def init_database(ws: Workspace, order: Sequence[int], camera: Optional[Camera] = None,
                  model: str = "SIMPLE_RADIAL", prior_focal: bool = False) -> None:
    """A database holding one shared camera and the images of ``order`` (frame indices), with
    image ids in that order (COLMAP's threaded extraction otherwise numbers images as they finish).

    ``camera``: its parameters in ``model`` (COLMAP's pixel convention is applied here); None:
    COLMAP's guess without EXIF, focal ``1.2 * max(W, H)`` at the image centre.
    ``prior_focal``: mark the focal as known (COLMAP then trusts it when initialising)."""
    import pycolmap

    W, H = ws.size
    if camera is not None:
        params = camera_params(camera.scaled(W, H), model)
    else:
        params = default_params(model, W, H)
    db = pycolmap.Database.open(str(ws.db_path))
    try:
        cam = pycolmap.Camera(model=model, width=W, height=H, params=list(params), camera_id=1)
        cam.has_prior_focal_length = bool(prior_focal)
        db.write_camera(cam, use_camera_id=True)
        rig = pycolmap.Rig(rig_id=1)
        rig.add_ref_sensor(cam.sensor_id)
        db.write_rig(rig, use_rig_id=True)
        for k, fi in enumerate(order, start=1):
            image = pycolmap.Image(name=ws.names[int(fi)], camera_id=1, image_id=k)
            db.write_image(image, use_image_id=True)
            frame = pycolmap.Frame(frame_id=k, rig_id=1)
            frame.add_data_id(image.data_id)
            db.write_frame(frame, use_frame_id=True)
    finally:
        db.close()


def sync_database_cameras(ws: Workspace, rec) -> None:
    """Write ``rec``'s cameras into the database (COLMAP's triangulator refuses a database whose
    camera model differs from the reconstruction's)."""
    import pycolmap

    db = pycolmap.Database.open(str(ws.db_path))
    try:
        for cam in rec.cameras.values():
            db.update_camera(cam)
    finally:
        db.close()


def default_params(model: str, width: int, height: int) -> list[float]:
    """COLMAP's initial parameters of ``model`` without EXIF (focal 1.2 * max side, centred)."""
    f = 1.2 * max(width, height)
    cx, cy = width / 2.0, height / 2.0
    return {"SIMPLE_PINHOLE": [f, cx, cy], "PINHOLE": [f, f, cx, cy], "SIMPLE_RADIAL": [f, cx, cy, 0.0],
            "RADIAL": [f, cx, cy, 0.0, 0.0], "OPENCV": [f, f, cx, cy, 0.0, 0.0, 0.0, 0.0]}[model]


def camera_params(camera: Camera, model: str) -> list[float]:
    """``camera`` as ``model``'s COLMAP parameters (COLMAP pixel convention). Models with one
    focal take the mean of fx and fy; models without a term drop it."""
    f = 0.5 * (camera.fx + camera.fy)
    cx, cy = camera.cx + 0.5, camera.cy + 0.5
    if model == "SIMPLE_PINHOLE":
        return [f, cx, cy]
    if model == "SIMPLE_RADIAL":
        return [f, cx, cy, camera.k1]
    if model == "RADIAL":
        return [f, cx, cy, camera.k1, camera.k2]
    return camera.to_colmap(model)[1]


def extract_features(ws: Workspace, order: Sequence[int], max_features: int, threads: int) -> None:
    """SIFT on the images of ``order`` into the database that :func:`init_database` made."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.existing_camera_id = 1
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = int(threads)
    extraction.use_gpu = False
    extraction.max_image_size = max(ws.size)
    extraction.sift.max_num_features = int(max_features)
    pycolmap.extract_features(ws.db_path, ws.image_dir, image_names=[ws.names[int(fi)] for fi in order],
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)


def match_pairs(ws: Workspace, pairs: Sequence[tuple[int, int]], threads: int) -> int:
    """Match and geometrically verify the frame pairs ``pairs``; returns the number of pairs."""
    import pycolmap

    path = ws.root / "pairs.txt"
    path.write_text("".join(f"{ws.names[int(a)]} {ws.names[int(b)]}\n" for a, b in pairs))
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = int(threads)
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = RANSAC_SEED
    pycolmap.match_image_pairs(ws.db_path, matching_options=matching,
                               pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(path)),
                               verification_options=verification, device=pycolmap.Device.cpu)
    return len(pairs)


def verified_pair_counts(ws: Workspace) -> dict[tuple[int, int], int]:
    """Verified inlier matches of every pair in the database, by (frame, frame) index pair."""
    import pycolmap

    frame_of = ws.frame_of
    db = pycolmap.Database.open(str(ws.db_path))
    try:
        by_id = {im.image_id: frame_of[im.name] for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
    finally:
        db.close()
    out = {}
    for pid, g in zip(pair_ids, geoms):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        n = len(g.inlier_matches)
        if n and a in by_id and b in by_id:
            out[tuple(sorted((by_id[a], by_id[b])))] = n
    return out


_LOG_LOCK = threading.Lock()
_LOG_STATE = {"users": 0, "saved": 0}


@contextmanager
def quiet_colmap():
    """COLMAP's log lines at errors only while any such block runs (unless COLMAP_VGGTGS_COLMAP_LOG
    is set). The level is the process's: the blocks are reference-counted, as COLMAP work runs on
    several threads at once (the frontend's windows, the undistortion)."""
    import pycolmap

    if os.environ.get("COLMAP_VGGTGS_COLMAP_LOG"):
        yield
        return
    with _LOG_LOCK:
        if _LOG_STATE["users"] == 0:
            _LOG_STATE["saved"] = pycolmap.logging.minloglevel
            pycolmap.logging.minloglevel = 2
        _LOG_STATE["users"] += 1
    try:
        yield
    finally:
        with _LOG_LOCK:
            _LOG_STATE["users"] -= 1
            if _LOG_STATE["users"] == 0:
                pycolmap.logging.minloglevel = _LOG_STATE["saved"]


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_GLOG_LINE = re.compile(r"^[IWEF]\d{8} ")


@contextmanager
def colmap_output_to(path: Path):
    """Send this process's stderr (file descriptor 2) to ``path`` while COLMAP works.

    COLMAP's mapper, triangulator and bundle adjuster print INFO lines through a glog that
    ``pycolmap.logging.minloglevel`` does not reach. Afterwards COLMAP's error lines are logged
    (INFO: the caller turns what matters into its own error or warning), and anything else
    written meanwhile (a Python warning) goes to stderr again.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    start = Path(path).stat().st_size if Path(path).exists() else 0  # read back this block's lines only
    try:
        with open(path, "ab") as f:
            os.dup2(f.fileno(), 2)
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        try:
            with open(path, "rb") as f:
                f.seek(start)
                lines = [_ANSI.sub("", ln) for ln in f.read().decode(errors="replace").splitlines()]
        except OSError:
            lines = []
        for ln in [ln for ln in lines if ln.startswith(("E", "F")) and _GLOG_LINE.match(ln)][:5]:
            log.info("COLMAP: %s", ln.split("] ", 1)[-1])
        other = [ln for ln in lines if ln.strip() and not _GLOG_LINE.match(ln)]
        if other:
            sys.stderr.write("\n".join(other) + "\n")


def triangulation_options(threads: int, seed: int = 0, tolerance: float = 1.0):
    """COLMAP's triangulation options for posed images; ``tolerance`` > 1 widens the track
    thresholds (a first pass over poses a few pixels off, so that tracks are not cut)."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = int(threads)
    opts.random_seed = opts.mapper.random_seed = opts.triangulation.random_seed = int(seed)
    # COLMAP skips cameras with a distortion coefficient beyond 1 as bogus; real lenses reach it
    # (TUM fr1's factory k3 is 1.16)
    opts.max_extra_param = opts.mapper.max_extra_param = opts.triangulation.max_extra_param = 1e3
    if tolerance != 1.0:
        t = opts.triangulation
        f = float(tolerance)
        t.create_max_angle_error *= f
        t.continue_max_angle_error *= f
        t.merge_max_reproj_error *= f
        t.complete_max_reproj_error *= f
        t.max_transitivity = 3
        t.complete_max_transitivity = 10
    return opts


def cpu_threads() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)
