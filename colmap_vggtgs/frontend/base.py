"""The prior-provider interface shared by every frontend, and helpers to build priors.

A frontend turns one window of keyframes into a :class:`~colmap_vggtgs.types.WindowPrior`
at the working resolution: per frame ``cam_from_world`` (window-local: the first frame of
the prior is the identity), K, z-depth, confidence and a validity mask, plus the shared
initial camera (K averaged over the window, distortion zero, paper "VGGT initialization").
Failures raise :class:`~colmap_vggtgs.errors.FrontendError` with the reason.

A frontend may drop frames it cannot place (the COLMAP frontend drops unregistered
frames); ``prior.frame_indices`` / ``prior.names`` then list the frames that remain, in
window order, and the pipeline treats dropped frames as non-keyframes.

To add a frontend, subclass :class:`Frontend` and implement :meth:`Frontend.infer`; the
other hooks have do-nothing defaults (see ``examples/custom_frontend.py``).
"""

from __future__ import annotations

from concurrent.futures import Future
from typing import Optional, Sequence

import numpy as np

from ..camera import Camera
from ..errors import FrontendError
from ..types import Frame, WindowPrior


class Frontend:
    """One window of frames in, one :class:`WindowPrior` out.

    Subclasses implement :meth:`infer`. The optional hooks below default to doing nothing,
    so the pipeline calls them on every frontend:

    * :meth:`submit` computes a prior on the frontend's own threads (default: :meth:`infer`
      at once, as a completed future); a frontend whose ``submit`` returns before the prior is
      ready sets ``concurrent = True``, and the pipeline then submits up to ``capacity``
      windows ahead of the bundle adjustment (``frontend.overlap``);
    * :meth:`shrink` makes the next call use less GPU memory after an out-of-memory error
      (default: nothing to shrink);
    * :meth:`close` releases threads or models once the submap stage ends.
    """

    name: str = "custom"  # recorded in OUT/run.json; "vggt" also builds the loop bridges
    concurrent: bool = False  # submit() returns before the prior is ready (threads of its own)
    reserved_cores: int = 0  # CPU cores kept busy elsewhere (BA worker processes); set by the pipeline

    def infer(self, frames: list[Frame], images: np.ndarray) -> WindowPrior:
        """``frames``: the window's S frames; ``images``: [S, H, W, 3] float32 RGB in [0, 1]
        at the working resolution. Raises FrontendError when no prior can be made."""
        raise NotImplementedError(f"{type(self).__name__} must implement infer(frames, images)")

    def submit(self, frames: list[Frame], images: np.ndarray) -> "Future[WindowPrior]":
        """The prior of :meth:`infer` as a future (here: computed at once)."""
        fut: Future[WindowPrior] = Future()
        try:
            fut.set_result(self.infer(frames, images))
        except Exception as e:  # delivered by fut.result(), as a thread pool would
            fut.set_exception(e)
        return fut

    @property
    def capacity(self) -> int:
        """Windows :meth:`submit` computes at the same time."""
        return 1

    @property
    def busy_seconds(self) -> float:
        """Summed wall time spent computing priors on the frontend's own threads."""
        return 0.0

    def shrink(self) -> bool:
        """Use less GPU memory from the next call on; False when there is nothing left to shrink."""
        return False

    def close(self) -> None:
        """Stop the frontend's threads (windows not started are cancelled)."""


def check_window(frames: Sequence[Frame], images: np.ndarray, min_frames: int = 1) -> tuple[int, int, int]:
    """Validate a window's inputs; returns (S, H, W)."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise FrontendError(f"expected window images [S, H, W, 3], got shape {images.shape}")
    S, H, W = images.shape[:3]
    if S != len(frames):
        raise FrontendError(f"window has {len(frames)} frames but {S} images")
    if S < min_frames:
        raise FrontendError(f"a window needs at least {min_frames} frames, got {S}")
    return S, H, W


def shared_camera_from_K(K: np.ndarray, width: int, height: int) -> Camera:
    """Shared initial camera: fx, fy, cx, cy averaged over the frames' K [S, 3, 3]
    (OpenCV pixel convention, working resolution), all distortion coefficients zero."""
    K = np.asarray(K, dtype=np.float64).reshape(-1, 3, 3)
    if not np.all(np.isfinite(K)):
        raise FrontendError("frontend produced non-finite intrinsics; cannot initialise the camera")
    fx, fy = K[:, 0, 0].mean(), K[:, 1, 1].mean()
    if fx <= 0 or fy <= 0:
        raise FrontendError(f"frontend produced non-positive focal lengths (fx={fx:.3g}, fy={fy:.3g})")
    return Camera(int(width), int(height), float(fx), float(fy), float(K[:, 0, 2].mean()),
                  float(K[:, 1, 2].mean()))


def make_window_local(cam_from_world: np.ndarray, anchor: int = 0) -> np.ndarray:
    """Re-express poses [S, 4, 4] in the frame of camera ``anchor``: T_i inv(T_anchor),
    so that frame ``anchor`` becomes exactly the identity."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    A = T[anchor]
    A_inv = np.eye(4)
    A_inv[:3, :3] = A[:3, :3].T
    A_inv[:3, 3] = -A[:3, :3].T @ A[:3, 3]
    out = T @ A_inv
    out[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    out[anchor] = np.eye(4)
    return out


def build_prior(frames: Sequence[Frame], images: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray,
                depth: np.ndarray, confidence: Optional[np.ndarray], valid: Optional[np.ndarray],
                source: str) -> WindowPrior:
    """Assemble and check a :class:`WindowPrior` (poses are made window-local here).

    Shapes: images [S, H, W, 3], cam_from_world [S, 4, 4], K [S, 3, 3], depth [S, H, W],
    confidence [S, H, W] or None, valid [S, H, W] bool or None (None: depth > 1e-8).
    """
    S, H, W = check_window(frames, images)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float32)
    for name, arr, shape in (("cam_from_world", cam_from_world, (S, 4, 4)), ("K", K, (S, 3, 3)),
                             ("depth", depth, (S, H, W))):
        if arr.shape != shape:
            raise FrontendError(f"{source} prior: {name} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(cam_from_world)):
        raise FrontendError(f"{source} prior: non-finite camera poses")
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    if valid is None:
        valid = depth > 1e-8
    valid = np.asarray(valid, dtype=bool) & (depth > 1e-8)
    if confidence is not None:
        confidence = np.asarray(confidence, dtype=np.float32)
        if confidence.shape != (S, H, W):
            raise FrontendError(f"{source} prior: confidence has shape {confidence.shape}, expected {(S, H, W)}")
        confidence = np.where(np.isfinite(confidence) & (confidence > 0), confidence, 1e-6).astype(np.float32)
    return WindowPrior(
        frame_indices=[f.index for f in frames], names=[f.name for f in frames],
        images=np.asarray(images, dtype=np.float32), cam_from_world=make_window_local(cam_from_world),
        K=K, depth=depth, confidence=confidence, valid=valid,
        camera=shared_camera_from_K(K, W, H), source=source,
    )
