"""Ground truth of photo collections: per-image poses (and cameras) keyed by image name.

Two benchmark formats are read, chosen by the file:

* Strecha / EPFL ``cameras_gt.json``: ``{"cameras": {name: {"K", "R_world_from_cam",
  "center_world", "width", "height"}}, "distortion": [...]}`` (K in OpenCV pixels);
* Middlebury multi-view ``*_par.txt``: a count line, then ``name k11..k33 r11..r33 t1 t2 t3``
  with ``P = K [R | t]`` (world to camera). The Middlebury README puts the image origin at the
  top-left with no half-pixel offset, which we read as the OpenCV convention. When the images
  beside the file are the transpose of the parameter file's frame (its principal point lies
  near the centre of a W x H image but the files are H x W), the images were rotated; the
  cameras are turned into the frame of the files, taking the rotation as 90 degrees
  counter-clockwise (as in the copy under ``../shared/data``, checked against an SfM model's
  relative rotations in the tests).

Both give ``cam_from_world`` [4, 4] per image (x_cam = R x_world + t) and a pinhole
:class:`~colmap_vggtgs.camera.Camera` per image; :func:`shared_camera` averages them when a
single reference camera is wanted (the benchmarks' cameras are nearly identical).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..camera import Camera
from ..errors import EvaluationError


@dataclass
class PhotoGroundTruth:
    """Reference poses and cameras of a photo collection."""

    cam_from_world: dict[str, np.ndarray]  # image name -> [4, 4], world = the benchmark's frame
    cameras: dict[str, Camera]  # image name -> camera (OpenCV pixel convention)
    source: str  # "strecha" | "middlebury"

    def shared_camera(self) -> Camera:
        return shared_camera(list(self.cameras.values()))

    def matched(self, names) -> list[str]:
        """The names of ``names`` that the ground truth has, matched on the file name alone
        when the full relative path is not found (``images/0000.jpg`` -> ``0000.jpg``)."""
        out = []
        for n in names:
            if n in self.cam_from_world or Path(n).name in self.cam_from_world:
                out.append(n)
        return out

    def pose(self, name: str) -> np.ndarray:
        return self.cam_from_world[name] if name in self.cam_from_world else self.cam_from_world[Path(name).name]


def is_photo_gt(path) -> bool:
    """Whether ``path`` looks like one of the photo-collection formats read here."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return False
        return isinstance(d, dict) and isinstance(d.get("cameras"), dict)
    return path.name.lower().endswith("_par.txt")


def read_photo_gt(path) -> PhotoGroundTruth:
    """Read a Strecha ``cameras_gt.json`` or a Middlebury ``*_par.txt``. Raises EvaluationError."""
    path = Path(path)
    if not path.is_file():
        raise EvaluationError(f"ground truth {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise EvaluationError(f"ground truth {path} is not UTF-8 text ({e.reason} at byte {e.start})") from e
    if path.suffix.lower() == ".json":
        return _read_strecha(text, path)
    return _read_middlebury(text, path)


def _matrix(value, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise EvaluationError(f"{what} is not numeric") from e
    if a.shape != shape or not np.isfinite(a).all():
        raise EvaluationError(f"{what} must be a finite {shape} array, got shape {a.shape}")
    return a


def _read_strecha(text: str, path: Path) -> PhotoGroundTruth:
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise EvaluationError(f"ground truth {path} is not valid JSON: {e}") from e
    cams = d.get("cameras") if isinstance(d, dict) else None
    if not isinstance(cams, dict) or not cams:
        raise EvaluationError(f"ground truth {path}: expected a 'cameras' object keyed by image name")
    dist = d.get("distortion") or [0.0] * 5
    dist = _matrix(dist, (5,), f"{path}: distortion") if len(dist) == 5 else np.zeros(5)
    poses, cameras = {}, {}
    for name, c in cams.items():
        if not isinstance(c, dict):
            raise EvaluationError(f"ground truth {path}: camera {name!r} is not an object")
        try:
            K = _matrix(c["K"], (3, 3), f"{path}: {name} K")
            R_wc = _matrix(c["R_world_from_cam"], (3, 3), f"{path}: {name} R_world_from_cam")
            centre = _matrix(c["center_world"], (3,), f"{path}: {name} center_world")
            w, h = int(c["width"]), int(c["height"])
        except KeyError as e:
            raise EvaluationError(f"ground truth {path}: camera {name!r} lacks {e}") from e
        T = np.eye(4)
        T[:3, :3] = R_wc.T
        T[:3, 3] = -R_wc.T @ centre
        poses[name] = T
        # Strecha's distortion vector is (k1, k2, p1, p2, k3) as OpenCV orders it
        cameras[name] = Camera(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], k1=dist[0], k2=dist[1], p1=dist[2],
                               p2=dist[3], k3=dist[4])
    return PhotoGroundTruth(poses, cameras, "strecha")


def _read_middlebury(text: str, path: Path) -> PhotoGroundTruth:
    lines = [ln.split() for ln in text.splitlines() if ln.strip()]
    if lines and len(lines[0]) == 1:
        lines = lines[1:]  # the count line
    poses, cameras = {}, {}
    size = _middlebury_size(path)
    for k, parts in enumerate(lines, start=1):
        if len(parts) != 22:
            raise EvaluationError(f"{path}: line {k} has {len(parts)} fields; expected "
                                  "'name k11..k33 r11..r33 t1 t2 t3' (22)")
        try:
            vals = np.array([float(v) for v in parts[1:]])
        except ValueError as e:
            raise EvaluationError(f"{path}: line {k} is not numeric: {e}") from e
        if not np.isfinite(vals).all():
            raise EvaluationError(f"{path}: line {k} holds a non-finite value")
        K, R, t = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:]
        w, h = size or (int(round(2 * K[0, 2])), int(round(2 * K[1, 2])))
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        if _transposed(cx, cy, w, h):
            # the file's frame is h x w; in the files' frame u' = v, v' = (h - 1) - u, so the
            # camera axes turn by M = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]
            M = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
            R, t = M @ R, M @ t
            fx, fy, cx, cy = fy, fx, cy, (h - 1) - cx
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        poses[parts[0]] = T
        cameras[parts[0]] = Camera(w, h, fx, fy, cx, cy)
    if not poses:
        raise EvaluationError(f"{path}: no camera lines")
    return PhotoGroundTruth(poses, cameras, "middlebury")


def _transposed(cx: float, cy: float, w: int, h: int) -> bool:
    """Whether the principal point (cx, cy) sits far nearer the centre of an h x w image than
    of the w x h one: the parameters were written for the images' transpose."""
    here = abs(cx - (w - 1) / 2) + abs(cy - (h - 1) / 2)
    there = abs(cx - (h - 1) / 2) + abs(cy - (w - 1) / 2)
    return w != h and there < 0.5 * here


def _middlebury_size(path: Path) -> Optional[tuple[int, int]]:
    """The image size from one of the images next to the parameter file (Middlebury files
    do not state it)."""
    for p in sorted(path.parent.iterdir()):
        if p.suffix.lower() in (".png", ".jpg", ".jpeg"):
            import cv2

            im = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if im is not None:
                return int(im.shape[1]), int(im.shape[0])
    return None


def shared_camera(cameras: list[Camera]) -> Camera:
    """The mean of cameras of one size (the benchmarks' per-image cameras differ by < 0.1 %)."""
    if not cameras:
        raise EvaluationError("no reference camera")
    w, h = cameras[0].width, cameras[0].height
    same = [c for c in cameras if (c.width, c.height) == (w, h)]
    p = np.mean([[c.fx, c.fy, c.cx, c.cy, c.k1, c.k2, c.k3, c.p1, c.p2] for c in same], axis=0)
    return Camera(w, h, *[float(v) for v in p])
