"""A check without ground truth: do independent feature matches fit a model's poses and camera?

SIFT (OpenCV, not COLMAP's) is matched between each image and its next ``neighbours`` images in
name order, with Lowe's ratio test and no geometric filter. Every match is undistorted through
the model's camera, and its Sampson distance to the epipolar geometry of the model's two poses
is measured in pixels. A model whose poses and camera are right leaves most of the true matches
within a pixel; the median is robust to the wrong matches the ratio test lets through. Two
models of the same images are compared on the same matches (:func:`match_sequence` once, then
:func:`sampson_errors` per model).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..camera import Camera

log = logging.getLogger(__name__)


@dataclass
class PairMatches:
    a: str  # image name
    b: str
    xy_a: np.ndarray  # [M, 2] pixels (OpenCV convention) at the matching size
    xy_b: np.ndarray  # [M, 2]
    size: tuple[int, int]  # (W, H) the pixels refer to


def match_sequence(image_dir: Path, names: Sequence[str], neighbours: int = 3, ratio: float = 0.8,
                   max_features: int = 4000, max_side: int = 1600) -> list[PairMatches]:
    """Ratio-test SIFT matches of each image with its next ``neighbours`` in ``names`` order.
    Images larger than ``max_side`` are matched downscaled (pixels are given at the full size)."""
    import cv2

    sift = cv2.SIFT_create(nfeatures=int(max_features))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    feats: dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]] = {}

    def features(name: str):
        if name not in feats:
            img = cv2.imread(str(Path(image_dir) / name), cv2.IMREAD_GRAYSCALE)
            if img is None:
                feats[name] = (np.zeros((0, 2)), np.zeros((0, 128), np.float32), (0, 0))
                return feats[name]
            H, W = img.shape
            s = min(1.0, max_side / max(H, W))
            small = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else img
            kps, desc = sift.detectAndCompute(small, None)
            xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
            xy = (xy + 0.5) / s - 0.5  # back to full-size pixels (pixel-area convention)
            feats[name] = (xy, desc if desc is not None else np.zeros((0, 128), np.float32), (W, H))
        return feats[name]

    out = []
    names = list(names)
    for i, a in enumerate(names):
        xa, da, size = features(a)
        for b in names[i + 1:i + 1 + neighbours]:
            xb, db, _ = features(b)
            if len(da) < 2 or len(db) < 2:
                continue
            knn = matcher.knnMatch(da, db, k=2)
            good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
            if not good:
                continue
            ia = np.array([m.queryIdx for m in good])
            ib = np.array([m.trainIdx for m in good])
            out.append(PairMatches(a, b, xa[ia], xb[ib], size))
        # features of images no later pair needs are dropped
        for old in [n for n in feats if names.index(n) < i - neighbours]:
            del feats[old]
    return out


def _undistort(xy: np.ndarray, camera: Camera) -> np.ndarray:
    """Distorted pixels [M, 2] -> undistorted pixels of the same pinhole K (NaN where the
    distortion cannot be inverted)."""
    if not len(xy):
        return xy
    uv = camera.unproject(np.asarray(xy, np.float64))
    return np.stack([camera.fx * uv[:, 0] + camera.cx, camera.fy * uv[:, 1] + camera.cy], 1)


def sampson_errors(matches: Sequence[PairMatches], poses: dict[str, np.ndarray], camera: Camera) -> np.ndarray:
    """Sampson distances (px) of every match whose two images have a pose in ``poses``
    ({name: cam_from_world [4, 4]}); ``camera`` is rescaled to the matches' image size."""
    out = []
    for pm in matches:
        if pm.a not in poses or pm.b not in poses or not len(pm.xy_a):
            continue
        cam = camera if (camera.width, camera.height) == pm.size else camera.scaled(*pm.size)
        Ta, Tb = poses[pm.a], poses[pm.b]
        T = Tb @ np.linalg.inv(Ta)  # b_from_a
        R, t = T[:3, :3], T[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        K = cam.K()
        Kinv = np.linalg.inv(K)
        F = Kinv.T @ tx @ R @ Kinv
        x1 = np.c_[_undistort(pm.xy_a, cam), np.ones(len(pm.xy_a))]
        x2 = np.c_[_undistort(pm.xy_b, cam), np.ones(len(pm.xy_b))]
        Fx1 = x1 @ F.T
        Ftx2 = x2 @ F
        num = np.sum(x2 * Fx1, axis=1) ** 2
        den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
        d = np.sqrt(num / np.maximum(den, 1e-30))
        out.append(d[np.isfinite(d)])
    return np.concatenate(out) if out else np.zeros(0)


def summarize(errors: np.ndarray) -> dict:
    """``{"matches", "median_px", "within_1px"}`` of Sampson distances."""
    if not len(errors):
        return {"matches": 0, "median_px": float("nan"), "within_1px": float("nan")}
    return {"matches": int(len(errors)), "median_px": float(np.median(errors)),
            "within_1px": float(np.mean(errors <= 1.0))}


def epipolar_check(rec, image_dir: Path, neighbours: int = 3, matches: Optional[list[PairMatches]] = None) -> dict:
    """:func:`summarize` of ``rec``'s (a pycolmap Reconstruction) fit to independent matches."""
    poses, camera = model_poses_and_camera(rec)
    if matches is None:
        matches = match_sequence(image_dir, sorted(poses), neighbours)
    return summarize(sampson_errors(matches, poses, camera))


def model_poses_and_camera(rec) -> tuple[dict[str, np.ndarray], Camera]:
    """{image name: cam_from_world [4, 4]} of a reconstruction's posed images, and its first camera."""
    poses = {}
    for im in rec.images.values():
        if im.has_pose:
            T = np.eye(4)
            T[:3, :4] = im.cam_from_world().matrix()
            poses[im.name] = T
    cam = next(iter(rec.cameras.values()))
    return poses, Camera.from_colmap(cam.model.name, int(cam.width), int(cam.height), list(cam.params))
