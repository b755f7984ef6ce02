"""Synthetic scenes with exact ground truth, ray-cast analytically.

A scene is a set of boxes: the room (seen from the inside) plus furniture boxes
seen from the outside. Every face carries a deterministic procedural albedo
(coarse and fine checkerboards, smooth colour gradients, random colour blobs);
there is no lighting, so the same surface point has the same colour in every
view (exact photometric consistency).

Images are rendered *through the OPENCV model*: every sample's ray is obtained
by unprojecting its (distorted) pixel position with
:func:`colmap_vggtgs.camera.unproject_pixels`, so the rendered image is exactly
what a camera with that distortion sees. Each pixel averages ``supersample^2``
samples spread uniformly over its area (box-filter antialiasing); depth is the
z-depth of the ray through the pixel centre.

World frame: metres, y points down (gravity), so a level camera has the
identity-like orientation of OpenCV axes (x right, y down, z forward).

Typical use::

    seq = make_sequence(40, 160, 120, trajectory="orbit")
    seq.images          # [N, H, W, 3] float32 in [0, 1]
    seq.cam_from_world  # [N, 4, 4] float64
    seq.write("data/synth")   # PNGs + groundtruth.txt + calibration.json
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..camera import Camera, pixel_grid, undistort_pixels_np
from ..geometry import se3_inverse
from ..io.tum import write_tum
from ..types import Frame

logger = logging.getLogger(__name__)

TRAJECTORIES = ("orbit", "loop", "line", "rotation")
SCENES = ("room", "other")
# "rich": checkers + gradients + blobs (default); "checker": the coarse checker
# alone in grey (clean X-junctions, used to verify the geometry exactly).
TEXTURES = ("rich", "checker")

# Ray parameters below this are treated as self-intersections / behind the camera.
_T_EPS = 1e-6
# Sampling step (m) of the smooth part of the textures (blobs have sigma >= 3 cm).
_TEXEL = 0.01


def default_camera(width: int = 160, height: int = 120) -> Camera:
    """The default synthetic OPENCV camera: clearly distorted (k1 = -0.25).

    Intrinsics scale with the image size (Camera.scaled convention), so the same
    scene looks identical at any resolution: fx = fy = 0.85 W, principal point
    slightly off-centre.
    """
    return Camera(
        int(width), int(height),
        fx=0.85 * width, fy=0.85 * width,
        cx=0.51 * width - 0.5, cy=0.49 * height - 0.5,
        k1=-0.25, k2=0.08, k3=0.0, p1=0.001, p2=-0.0005,
    )


# ---------------------------------------------------------------------------
# Scene description
# ---------------------------------------------------------------------------
@dataclass
class _Face:
    """One textured rectangle: a face of a box, in box-local coordinates."""

    box: int  # owning box
    axis: int  # the local axis the face is normal to
    sign: int  # +1 / -1: which side of the box
    # Texture parameters (face coordinates (a, b) in metres along the two other axes).
    cell: float  # coarse checker cell size (m)
    angle: float  # rotation of the checker lattice (rad)
    offset: np.ndarray  # [2] lattice origin in face coordinates
    colors: np.ndarray  # [3, 3] three base colours mixed by the gradients
    grad: np.ndarray  # [2, 2] two gradient directions (per metre)
    phase: np.ndarray  # [2]
    blobs: np.ndarray  # [K, 7] (a, b, sigma, r, g, b, alpha)
    fine_ratio: int  # fine checker = cell / fine_ratio
    stripes: float  # amplitude of diagonal stripes (scene "other")


@dataclass
class _Box:
    center: np.ndarray  # [3] world
    R: np.ndarray  # [3, 3] world_from_box rotation
    half: np.ndarray  # [3] half extents (m)
    inside: bool  # True: the room, seen from inside


class Scene:
    """A ray-castable textured box scene.

    ``name`` is "room" (a richly textured room with boxes) or "other" (a
    different room, layout and texture family, for negative loop tests).
    """

    def __init__(self, name: str = "room", seed: int = 0, texture: str = "rich"):
        if name not in SCENES:
            raise ValueError(f"unknown synthetic scene {name!r}; choose one of {SCENES}")
        if texture not in TEXTURES:
            raise ValueError(f"unknown texture {texture!r}; choose one of {TEXTURES}")
        self.texture = texture
        self.name = name
        self.seed = int(seed)
        rng = np.random.default_rng(1000 * SCENES.index(name) + self.seed)
        self.boxes: list[_Box] = []
        if name == "room":
            self.boxes.append(_Box(np.zeros(3), np.eye(3), np.array([3.0, 1.5, 3.0]), True))
            for c, h, yaw in [((1.3, 1.0, 1.8), (0.45, 0.5, 0.4), 0.3),
                              ((-1.2, 0.9, 1.5), (0.5, 0.6, 0.35), -0.5),
                              ((0.1, 1.15, 2.3), (0.35, 0.35, 0.3), 0.8),
                              ((-1.9, 0.8, -1.2), (0.4, 0.7, 0.6), 0.2),
                              ((1.8, 1.1, -1.6), (0.5, 0.4, 0.5), -0.9),
                              ((0.3, -0.9, 2.6), (0.6, 0.25, 0.25), 0.0)]:
                self.boxes.append(_Box(np.array(c, float), _yaw(yaw), np.array(h, float), False))
        else:
            self.boxes.append(_Box(np.array([0.0, 0.0, 0.5]), _yaw(0.1), np.array([2.2, 1.3, 3.5]), True))
            for c, h, yaw in [((0.0, 0.7, 2.0), (0.25, 0.6, 0.25), 0.7),
                              ((-1.3, 1.0, 1.0), (0.3, 0.3, 0.9), 0.0),
                              ((1.2, 0.5, 2.6), (0.3, 0.8, 0.3), 0.4),
                              ((-0.8, -0.6, 3.2), (0.5, 0.15, 0.4), -0.3)]:
                self.boxes.append(_Box(np.array(c, float), _yaw(yaw), np.array(h, float), False))
        self.faces: list[_Face] = []
        self._base_maps: dict[int, np.ndarray] = {}
        for bi, box in enumerate(self.boxes):
            for axis in range(3):
                for sign in (-1, 1):
                    self.faces.append(self._make_face(rng, bi, axis, sign))

    # -- construction --------------------------------------------------------
    def _make_face(self, rng, bi: int, axis: int, sign: int) -> _Face:
        box = self.boxes[bi]
        a_ax, b_ax = _face_axes(axis)
        ea, eb = 2 * box.half[a_ax], 2 * box.half[b_ax]
        other = self.name == "other"
        cell = float(rng.uniform(0.28, 0.40) if other else rng.uniform(0.18, 0.30))
        cell = min(cell, 0.5 * min(ea, eb))
        # Colour blobs make every neighbourhood distinctive (the checkers alone repeat).
        n_blobs = int(np.clip(round(25 * ea * eb), 6, 400))
        blobs = np.concatenate([
            rng.uniform([0, 0], [ea, eb], size=(n_blobs, 2)),
            rng.uniform(0.03, 0.12, size=(n_blobs, 1)) * (1.6 if other else 1.0),
            rng.uniform(0.0, 1.0, size=(n_blobs, 3)),
            rng.uniform(0.5, 0.85, size=(n_blobs, 1)),
        ], axis=1)
        if other:  # a cooler, more saturated palette
            colors = rng.uniform(0.1, 0.9, size=(3, 3)) * np.array([0.6, 0.9, 1.2])
        else:
            colors = rng.uniform(0.35, 1.0, size=(3, 3))
        return _Face(
            box=bi, axis=axis, sign=sign, cell=cell,
            angle=float(rng.uniform(0, np.pi / 2)) if not other else float(rng.uniform(-0.3, 0.3)),
            offset=rng.uniform(0, cell, size=2),
            colors=np.clip(colors, 0.05, 1.0),
            grad=rng.normal(size=(2, 2)) * 1.2,
            phase=rng.uniform(0, 2 * np.pi, size=2),
            blobs=blobs,
            fine_ratio=3 if other else 4,
            stripes=0.12 if other else 0.0,
        )

    # -- ray casting ---------------------------------------------------------
    def intersect(self, origin: np.ndarray, dirs: np.ndarray):
        """Nearest hit of rays ``origin + t d`` (t > 0) from one common origin.

        origin: [3] world; dirs: [M, 3] world (need not be unit; float32 or
        float64). Returns ``t`` [M] (inf where nothing is hit), ``face`` [M] int
        (-1: none) and ``ab`` [M, 2] face coordinates (metres) of the hit point.
        """
        return self._intersect_soa(origin, np.ascontiguousarray(np.asarray(dirs).T))

    def _intersect_soa(self, origin: np.ndarray, dirs_t: np.ndarray):
        """:meth:`intersect` with directions as [3, M] (components in rows, fast)."""
        M = dirs_t.shape[1]
        dt = dirs_t.dtype
        best_t = np.full(M, np.inf, dtype=dt)
        best_face = np.full(M, -1, dtype=np.int64)
        best_ab = np.zeros((2, M), dtype=dt)
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        tiny = 1e-12 if dt == np.float64 else 1e-20
        dn2 = None
        for bi, box in enumerate(self.boxes):
            o = (origin - box.center) @ box.R  # box-local: R^T (o - c)
            rows = None
            if not box.inside:
                # Cull rays that miss the bounding sphere (most of them, for furniture).
                w = box.center - origin
                r2 = float(box.half @ box.half)
                w2 = float(w @ w)
                if w2 > r2:
                    if dn2 is None:
                        dn2 = dirs_t[0] * dirs_t[0] + dirs_t[1] * dirs_t[1] + dirs_t[2] * dirs_t[2]
                    proj = (w.astype(dt) @ dirs_t)
                    cand = (proj > 0) & (w2 - proj * proj / dn2 < r2)
                    rows = np.nonzero(cand)[0]
                    if len(rows) == 0:
                        continue
            dsub = dirs_t if rows is None else dirs_t[:, rows]
            d = box.R.T.astype(dt) @ dsub  # [3, Mi] box-local directions
            Mi = d.shape[1]
            d[np.abs(d) < tiny] = tiny
            inv = np.reciprocal(d)
            h = box.half
            t1 = [(-h[k] - o[k]) * inv[k] for k in range(3)]
            t2 = [(h[k] - o[k]) * inv[k] for k in range(3)]
            bt = best_t if rows is None else best_t[rows]
            if box.inside:
                ext = [np.maximum(t1[k], t2[k]) for k in range(3)]  # exit distance per slab
                t = np.minimum(np.minimum(ext[0], ext[1]), ext[2])
                axis = np.where(ext[0] == t, 0, np.where(ext[1] == t, 1, 2))
                ok = (t > _T_EPS) & (t < bt)
            else:
                ent = [np.minimum(t1[k], t2[k]) for k in range(3)]
                t = np.maximum(np.maximum(ent[0], ent[1]), ent[2])
                axis = np.where(ent[0] == t, 0, np.where(ent[1] == t, 1, 2))
                tfar = np.minimum(np.minimum(np.maximum(t1[0], t2[0]), np.maximum(t1[1], t2[1])),
                                  np.maximum(t1[2], t2[2]))
                ok = (t > _T_EPS) & (t < bt) & (t <= tfar)
            loc = np.nonzero(ok)[0]
            if len(loc) == 0:
                continue
            idx = loc if rows is None else rows[loc]
            ti, ai = t[loc], axis[loc]
            p = o[:, None].astype(dt) + ti[None] * d[:, loc]  # [3, n] box-local hit points
            sign = (p[ai, np.arange(len(loc))] > 0).astype(np.int64)
            best_t[idx] = ti
            best_face[idx] = bi * 6 + ai * 2 + sign
            for axis_k in range(3):
                sel = ai == axis_k
                if sel.any():
                    a_ax, b_ax = _face_axes(axis_k)
                    best_ab[0, idx[sel]] = p[a_ax, sel] + h[a_ax]
                    best_ab[1, idx[sel]] = p[b_ax, sel] + h[b_ax]
        return best_t, best_face, best_ab.T

    def albedo(self, face_ids: np.ndarray, ab: np.ndarray) -> np.ndarray:
        """Colour [M, 3] (float32, [0, 1]) at face coordinates ``ab`` [M, 2] of faces [M]."""
        out = np.zeros((len(face_ids), 3), dtype=np.float32)
        order = np.argsort(face_ids, kind="stable")
        fsorted = face_ids[order]
        bounds = np.searchsorted(fsorted, np.arange(len(self.faces) + 1))
        for fi in range(len(self.faces)):
            lo, hi = bounds[fi], bounds[fi + 1]
            if hi > lo:
                sel = order[lo:hi]
                out[sel] = self._face_albedo(fi, ab[sel])
        return out

    def _base_map(self, fi: int) -> np.ndarray:
        """The smooth part of a face's albedo (gradients and blobs) as a texture
        [Hb, Wb, 3] float32 sampled every _TEXEL metres (bilinear lookup later)."""
        if fi in self._base_maps:
            return self._base_maps[fi]
        f = self.faces[fi]
        box = self.boxes[f.box]
        a_ax, b_ax = _face_axes(f.axis)
        ea, eb = 2 * box.half[a_ax], 2 * box.half[b_ax]
        na, nb = int(np.ceil(ea / _TEXEL)) + 2, int(np.ceil(eb / _TEXEL)) + 2
        a = (np.arange(na) * _TEXEL)[None, :].repeat(nb, 0)  # [nb, na]: rows = b, cols = a
        b = (np.arange(nb) * _TEXEL)[:, None].repeat(na, 1)
        g1 = 0.5 + 0.5 * np.sin(f.grad[0, 0] * a + f.grad[0, 1] * b + f.phase[0])
        g2 = 0.5 + 0.5 * np.sin(f.grad[1, 0] * a + f.grad[1, 1] * b + f.phase[1])
        col = f.colors[0] * (1 - g1)[..., None] + f.colors[1] * g1[..., None]
        col = col * (1 - 0.5 * g2)[..., None] + f.colors[2] * (0.5 * g2)[..., None]
        for bx, by, sig, r, g, bl, alpha in f.blobs:
            # Only the blob's 4-sigma neighbourhood changes (exp(-8) ~ 3e-4).
            i0, i1 = max(int((bx - 4 * sig) / _TEXEL), 0), min(int((bx + 4 * sig) / _TEXEL) + 2, na)
            j0, j1 = max(int((by - 4 * sig) / _TEXEL), 0), min(int((by + 4 * sig) / _TEXEL) + 2, nb)
            if i1 <= i0 or j1 <= j0:
                continue
            aa, bb = a[j0:j1, i0:i1], b[j0:j1, i0:i1]
            w = alpha * np.exp(-0.5 * ((aa - bx) ** 2 + (bb - by) ** 2) / sig ** 2)
            col[j0:j1, i0:i1] = col[j0:j1, i0:i1] * (1 - w)[..., None] + np.array([r, g, bl]) * w[..., None]
        m = np.ascontiguousarray(col, dtype=np.float32)
        self._base_maps[fi] = m
        return m

    def _face_albedo(self, fi: int, ab: np.ndarray) -> np.ndarray:
        import cv2

        f = self.faces[fi]
        a, b = ab[:, 0], ab[:, 1]
        ca, sa = np.cos(f.angle), np.sin(f.angle)
        la = ca * (a - f.offset[0]) + sa * (b - f.offset[1])
        lb = -sa * (a - f.offset[0]) + ca * (b - f.offset[1])
        coarse = _checker(la / f.cell, lb / f.cell)
        if self.texture == "checker":
            return np.repeat((0.5 + 0.4 * coarse)[:, None], 3, axis=1).astype(np.float32)
        fine = _checker(la * f.fine_ratio / f.cell, lb * f.fine_ratio / f.cell)
        lum = 0.6 + 0.3 * coarse + 0.08 * fine
        if f.stripes:
            lum = lum + f.stripes * np.sign(np.sin(2 * np.pi * (la + lb) / (0.5 * f.cell)))
        base = self._base_map(fi)
        # cv2.remap wants maps shorter than 32767 on each side: lay them out 4096 wide.
        n = len(a)
        rows = -(-n // 4096)
        mx = np.zeros(rows * 4096, np.float32)
        my = np.zeros(rows * 4096, np.float32)
        mx[:n] = a / _TEXEL
        my[:n] = b / _TEXEL
        col = cv2.remap(base, mx.reshape(rows, 4096), my.reshape(rows, 4096), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)[:n]
        return np.clip(col * lum[:, None].astype(np.float32), 0.0, 1.0).astype(np.float32)

    def corner_points(self, margin: float = 0.05) -> np.ndarray:
        """World positions [M, 3] of every coarse-checker corner at least ``margin``
        metres inside its face (where the rendered image has an X-junction)."""
        pts = []
        for f in self.faces:
            box = self.boxes[f.box]
            a_ax, b_ax = _face_axes(f.axis)
            ea, eb = 2 * box.half[a_ax], 2 * box.half[b_ax]
            ca, sa = np.cos(f.angle), np.sin(f.angle)
            n = int(np.ceil(np.hypot(ea, eb) / f.cell)) + 2
            i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
            la, lb = (i * f.cell).ravel(), (j * f.cell).ravel()
            a = ca * la - sa * lb + f.offset[0]
            b = sa * la + ca * lb + f.offset[1]
            keep = (a > margin) & (a < ea - margin) & (b > margin) & (b < eb - margin)
            p = np.zeros((int(keep.sum()), 3))
            p[:, a_ax] = a[keep] - box.half[a_ax]
            p[:, b_ax] = b[keep] - box.half[b_ax]
            p[:, f.axis] = f.sign * box.half[f.axis]
            pts.append(p @ box.R.T + box.center)
        return np.concatenate(pts, axis=0)

    # -- rendering -------------------------------------------------------------
    def render(self, cam_from_world: np.ndarray, camera: Camera, supersample: int = 2,
               _rays: Optional[tuple[np.ndarray, np.ndarray]] = None) -> tuple[np.ndarray, np.ndarray]:
        """Render one view through the OPENCV model.

        cam_from_world: [4, 4]. Returns image [H, W, 3] float32 in [0, 1] and
        z-depth [H, W] float32 (metres, along the camera z axis).
        """
        H, W = camera.height, camera.width
        dirs_ss, dirs_c = _rays if _rays is not None else camera_rays(camera, supersample)
        T = np.asarray(cam_from_world, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        centre = -R.T @ t
        # Rays are (x/z, y/z, 1) in the camera, so the ray parameter is the z-depth.
        # dirs_* are [3, M] camera-frame rays; world directions R^T d.
        _, face, ab = self._intersect_soa(centre, R.T.astype(dirs_ss.dtype) @ dirs_ss)
        col = self.albedo(face, ab)
        s2 = supersample * supersample
        image = col.reshape(H, W, s2, 3).mean(axis=2)
        td, _, _ = self._intersect_soa(centre, R.T @ dirs_c)
        depth = np.where(np.isfinite(td), td, 0.0).reshape(H, W).astype(np.float32)
        return image.astype(np.float32), depth


_SCENE_CACHE: dict = {}


def get_scene(name: str = "room", seed: int = 0, texture: str = "rich") -> Scene:
    """A cached :class:`Scene` (scenes are immutable once built; textures are lazy)."""
    key = (name, int(seed), texture)
    if key not in _SCENE_CACHE:
        _SCENE_CACHE[key] = Scene(name, seed, texture)
    return _SCENE_CACHE[key]


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _face_axes(axis: int) -> tuple[int, int]:
    return [(1, 2), (0, 2), (0, 1)][axis]


def _checker(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """+1 / -1 checkerboard with unit cells, corners at integer lattice points."""
    return np.where((np.floor(x) + np.floor(y)) % 2 == 0, 1.0, -1.0)


def undistort_pixels_exact(camera: Camera, pixels: np.ndarray, tol: float = 1e-13,
                           max_iterations: int = 50) -> np.ndarray:
    """Normalised undistorted coordinates [M, 2] of pixels [M, 2] (float64).

    Newton iterations on the camera module's own distortion map
    (:func:`colmap_vggtgs.camera.distort_normalized` and its Jacobian), run until
    the re-distorted point matches to ``tol``: the same result as
    :func:`colmap_vggtgs.camera.unproject_pixels`, iterated to convergence.
    """
    xy, ok = undistort_pixels_np(camera, pixels, tol, max_iterations)
    if not ok.all():
        logger.warning("undistortion did not converge to %.1e for %d pixels", tol, int((~ok).sum()))
    return xy


_RAY_CACHE: dict = {}


def camera_rays(camera: Camera, supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame rays (x/z, y/z, 1) through the OPENCV model.

    Returns ``(samples [3, H*W*S*S] float32, centres [3, H*W] float64)``
    (components in rows):
    samples ordered pixel by pixel (row-major), S*S sub-pixel samples each,
    uniformly covering the pixel's area [x-0.5, x+0.5] x [y-0.5, y+0.5].
    Cached per camera.
    """
    n = int(supersample)
    if n < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    key = (camera, n)
    if key in _RAY_CACHE:
        return _RAY_CACHE[key]
    grid = pixel_grid(camera.width, camera.height).reshape(-1, 2).numpy()  # [HW, 2] float64
    off = (np.arange(n) + 0.5) / n - 0.5
    oy, ox = np.meshgrid(off, off, indexing="ij")
    offs = np.stack([ox.ravel(), oy.ravel()], -1)  # [S2, 2]
    px = (grid[:, None, :] + offs[None]).reshape(-1, 2)
    xy_s = undistort_pixels_exact(camera, px)
    xy_c = undistort_pixels_exact(camera, grid)
    rays = (np.ascontiguousarray(np.concatenate([xy_s, np.ones((len(xy_s), 1))], 1).T, dtype=np.float32),
            np.ascontiguousarray(np.concatenate([xy_c, np.ones((len(xy_c), 1))], 1).T))
    if len(_RAY_CACHE) > 8:
        _RAY_CACHE.clear()
    _RAY_CACHE[key] = rays
    return rays


# ---------------------------------------------------------------------------
# Trajectories
# ---------------------------------------------------------------------------
def look_at(eye: np.ndarray, target: np.ndarray, down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """cam_from_world [4, 4] of a camera at ``eye`` looking at ``target`` (world y down)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(down, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 0)  # rows: camera axes in world = cam_from_world rotation
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def make_trajectory(kind: str, num_frames: int, scene: str = "room") -> np.ndarray:
    """cam_from_world [N, 4, 4] for a named trajectory (independent of resolution).

    orbit: 0.8 m arc in front of the boxes with a wandering look-at point;
    loop: a full 360 degree turn on a 0.6 m circle that ends exactly at its start;
    line: 1 m sideways translation; rotation: pure rotation (yaw +-35, pitch +-10 deg).
    """
    if kind not in TRAJECTORIES:
        raise ValueError(f"unknown trajectory {kind!r}; choose one of {TRAJECTORIES}")
    if num_frames < 1:
        raise ValueError("num_frames must be >= 1")
    s = np.linspace(0.0, 1.0, num_frames)
    poses = []
    for u in s:
        if kind == "orbit":
            phi = np.radians(-30 + 60 * u)
            eye = np.array([0.8 * np.sin(phi), 0.1 * np.sin(2 * np.pi * u), -0.8 * np.cos(phi) + 0.3])
            target = np.array([0.6 * np.sin(1.3 * np.pi * u), 0.5 + 0.15 * np.cos(2 * np.pi * u), 2.2])
        elif kind == "loop":
            th = 2 * np.pi * u
            eye = np.array([0.6 * np.cos(th), 0.05 * np.sin(2 * th), 0.6 * np.sin(th)])
            look = th + np.radians(70)  # look outward-ahead so views sweep every wall
            target = eye + np.array([np.cos(look), 0.2, np.sin(look)])
        elif kind == "line":
            eye = np.array([-0.5 + 1.0 * u, 0.05 * np.sin(np.pi * u), 0.0])
            target = np.array([0.3 * np.sin(np.pi * u), 0.5, 2.5])
        else:  # rotation
            yaw = np.radians(35 * np.sin(2 * np.pi * u))
            pitch = np.radians(10 * np.sin(4 * np.pi * u) + 8)
            eye = np.zeros(3)
            target = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
        poses.append(look_at(eye, target))
    return np.stack(poses, 0)


# ---------------------------------------------------------------------------
# Sequence
# ---------------------------------------------------------------------------
@dataclass
class SyntheticSequence:
    """Rendered frames with exact ground truth (see module docstring)."""

    images: np.ndarray  # [N, H, W, 3] float32 in [0, 1]
    depth: np.ndarray  # [N, H, W] float32 z-depth (m)
    cam_from_world: np.ndarray  # [N, 4, 4] float64
    camera: Camera  # OPENCV camera at W x H (OpenCV pixel convention)
    timestamps: np.ndarray  # [N] float64 seconds (= frame index, matching the file stems)
    names: list[str]  # ["000000.png", ...]
    scene: Scene = field(repr=False)
    trajectory: str = "orbit"
    supersample: int = 2
    path: Optional[Path] = None  # folder after write()

    def __len__(self) -> int:
        return len(self.names)

    @property
    def K(self) -> np.ndarray:
        return self.camera.K()

    def render(self, cam_from_world: np.ndarray, camera: Optional[Camera] = None) -> tuple[np.ndarray, np.ndarray]:
        """Render the same scene from another pose / camera: (image [H,W,3], depth [H,W])."""
        return self.scene.render(cam_from_world, camera or self.camera, self.supersample)

    def frames(self) -> list[Frame]:
        """Frame records (``path`` set once the sequence has been written)."""
        return [Frame(index=i, name=n, path=(self.path / n) if self.path else None,
                      timestamp=float(self.timestamps[i])) for i, n in enumerate(self.names)]

    def world_from_cam(self) -> np.ndarray:
        """[N, 4, 4] camera-to-world poses."""
        return se3_inverse(self.cam_from_world)

    def corner_points(self) -> np.ndarray:
        """GT world points [M, 3] of the coarse checker corners of the scene."""
        return self.scene.corner_points()

    def write(self, folder) -> Path:
        """Write ``NNNNNN.png`` images, ``groundtruth.txt`` (TUM, camera-to-world,
        ``t tx ty tz qx qy qz qw``) and ``calibration.json``. Returns the folder."""
        import cv2

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for name, img in zip(self.names, self.images):
            u8 = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
            if not cv2.imwrite(str(folder / name), cv2.cvtColor(u8, cv2.COLOR_RGB2BGR)):
                raise OSError(f"cannot write {folder / name}")
        write_tum(folder / "groundtruth.txt", self.timestamps, self.world_from_cam())
        model, params = self.camera.to_colmap("FULL_OPENCV")
        # "opencv" convention: principal point with the top-left pixel centre at (0, 0).
        params[2], params[3] = self.camera.cx, self.camera.cy
        (folder / "calibration.json").write_text(json.dumps({
            "model": model, "width": self.camera.width, "height": self.camera.height,
            "params": [float(p) for p in params], "convention": "opencv"}, indent=2))
        self.path = folder
        return folder


def make_sequence(num_frames: int = 40, width: int = 160, height: int = 120, trajectory: str = "orbit",
                  camera: Optional[Camera] = None, seed: int = 0, scene: str = "room",
                  supersample: int = 2, texture: str = "rich") -> SyntheticSequence:
    """Render a deterministic synthetic sequence.

    ``camera`` defaults to :func:`default_camera` (width, height); when given,
    its size overrides ``width``/``height``. ``seed`` changes the textures (not
    the geometry or trajectory). ``texture="checker"`` draws only the grey coarse
    checkerboard (for exactness tests). Results are cached (copies are returned);
    40 frames at 160x120 take a few seconds of CPU.
    """
    cam = camera or default_camera(width, height)
    key = (int(num_frames), trajectory, cam, int(seed), scene, int(supersample), texture)
    cached = _SEQ_CACHE.get(key)
    if cached is None:
        sc = get_scene(scene, seed, texture)
        poses = make_trajectory(trajectory, num_frames, scene)
        rays = camera_rays(cam, supersample)
        imgs = np.zeros((num_frames, cam.height, cam.width, 3), np.float32)
        depth = np.zeros((num_frames, cam.height, cam.width), np.float32)
        for i, T in enumerate(poses):
            imgs[i], depth[i] = sc.render(T, cam, supersample, _rays=rays)
        cached = (imgs, depth, poses)
        if imgs.nbytes <= _SEQ_CACHE_MAX_BYTES:  # keep small (test-sized) sequences only
            if len(_SEQ_CACHE) >= 6:
                _SEQ_CACHE.pop(next(iter(_SEQ_CACHE)))
            _SEQ_CACHE[key] = cached
    imgs, depth, poses = cached
    # Copies: callers may modify their sequence without touching the cache.
    return SyntheticSequence(
        images=imgs.copy(), depth=depth.copy(), cam_from_world=poses.copy(), camera=cam,
        timestamps=np.arange(num_frames, dtype=np.float64),
        names=[f"{i:06d}.png" for i in range(num_frames)], scene=get_scene(scene, seed, texture),
        trajectory=trajectory, supersample=supersample)


_SEQ_CACHE: dict = {}
_SEQ_CACHE_MAX_BYTES = 32 * 2 ** 20
