"""Keyframe selection by Lucas-Kanade tracking (paper, "Other Implementation Details").

Shi-Tomasi corners are detected on the latest keyframe and tracked with pyramidal
Lucas-Kanade *directly* from that keyframe to each later frame (no frame-to-frame
chaining, so the displacement is the true keyframe-to-frame motion and does not drift).
A track is valid when the forward and the backward (frame -> keyframe) passes both
succeed, the backward pass returns within ``fb_max_error`` px of the start, and the
tracked point lies inside the image. A frame becomes the next keyframe when

* the mean image-plane l1 displacement ``mean(|dx| + |dy|)`` of the valid tracks,
  measured at an image width of ``reference_width`` (640 px), exceeds ``tau_disp``, or
* fewer than ``min_tracks`` valid tracks remain.

Corners are re-detected on every new keyframe. Tracking runs at ``track_width`` px
(half of 640 by default) for speed; displacements are rescaled to the reference width.

Rules at the ends of the sequence:

* the first frame is always a keyframe;
* the last frame is added as a keyframe when its displacement from the last keyframe
  is at least ``last_frame_fraction * tau_disp`` (or its tracks were lost), so the end
  of the trajectory is mapped when the camera moved noticeably after the last
  keyframe, without adding a near-duplicate frame;
* a keyframe with fewer than ``min_tracks`` detectable corners (a blank or blurred
  frame) cannot be tracked from; the next frame with enough corners replaces it as
  the next keyframe, rather than every frame becoming a keyframe.
"""

from __future__ import annotations

import logging
import time
from typing import Callable, Iterator, Optional, Sequence

import cv2
import numpy as np

from .config import KeyframeSettings
from .errors import InputError
from .types import Frame

logger = logging.getLogger(__name__)

ProgressFn = Callable[[int, int], None]  # progress(done, total)


def to_tracking_gray(image: np.ndarray, track_width: int) -> tuple[np.ndarray, float]:
    """Grayscale uint8 image at the tracking resolution.

    ``image``: [H, W, 3] or [H, W] (float in [0, 1] or uint8). Returns the gray image
    [h, w] uint8 with ``w = min(track_width, W)`` (0: keep W), and the factor
    ``W / w`` that converts tracking pixels back to input pixels.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise InputError(f"expected an image [H, W, 3] or [H, W], got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(np.asarray(img, dtype=np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    W = gray.shape[1]
    if track_width and W > track_width:
        h = max(1, int(round(gray.shape[0] * track_width / W)))
        gray = cv2.resize(gray, (track_width, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(gray), W / gray.shape[1]


class _Tracker:
    """LK tracking from one keyframe; all coordinates at the tracking resolution."""

    def __init__(self, settings: KeyframeSettings):
        self.s = settings
        self.lk = dict(winSize=(21, 21), maxLevel=3,
                       criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        self.key_gray: Optional[np.ndarray] = None
        self.key_pts: Optional[np.ndarray] = None  # [M, 1, 2] float32

    def detect(self, gray: np.ndarray) -> np.ndarray:
        # Corner spacing scales with the image so that the track count does not depend
        # on the tracking resolution.
        min_dist = max(3.0, 7.0 * gray.shape[1] / 640.0)
        pts = cv2.goodFeaturesToTrack(gray, maxCorners=self.s.max_corners, qualityLevel=0.01,
                                      minDistance=min_dist, blockSize=7)
        return np.zeros((0, 1, 2), np.float32) if pts is None else pts.astype(np.float32)

    def set_keyframe(self, gray: np.ndarray, pts: Optional[np.ndarray] = None) -> int:
        self.key_gray = gray
        self.key_pts = self.detect(gray) if pts is None else pts
        return len(self.key_pts)

    def track(self, gray: np.ndarray) -> tuple[int, float]:
        """Valid track count and mean l1 displacement (tracking px) from the keyframe."""
        p0 = self.key_pts
        if p0 is None or len(p0) == 0:
            return 0, 0.0
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self.key_gray, gray, p0, None, **self.lk)
        p0b, st0, _ = cv2.calcOpticalFlowPyrLK(gray, self.key_gray, p1, None, **self.lk)
        fb = np.abs(p0b - p0).reshape(-1, 2).max(axis=1)
        q = p1.reshape(-1, 2)
        h, w = gray.shape
        inside = (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        valid = (st1.ravel() == 1) & (st0.ravel() == 1) & (fb < self.s.fb_max_error) & inside
        n = int(valid.sum())
        if n == 0:
            return 0, 0.0
        d = np.abs(q[valid] - p0.reshape(-1, 2)[valid]).sum(axis=1)
        return n, float(d.mean())


def select_keyframes(frames: Sequence[Frame], load_image: Callable[[Frame], np.ndarray],
                     settings: KeyframeSettings, progress: Optional[ProgressFn] = None) -> list[int]:
    """Select keyframes by LK displacement (see the module docstring for the rules).

    Args:
        frames: the input frames in sequence order.
        load_image: ``load_image(frame) -> [H, W, 3]`` RGB (float32 in [0, 1] or uint8);
            called once per frame, in order.
        settings: thresholds (``tau_disp`` px at ``reference_width``, ``min_tracks``, ...).
        progress: optional ``progress(done, total)`` callback, called after each frame.

    Returns:
        Sorted positions into ``frames`` of the keyframes (the first is always 0).
    """
    return list(iter_keyframes(frames, load_image, settings, progress))


def iter_keyframes(frames: Sequence[Frame], load_image: Callable[[Frame], np.ndarray],
                   settings: KeyframeSettings, progress: Optional[ProgressFn] = None) -> Iterator[int]:
    """:func:`select_keyframes`, each keyframe yielded as soon as it is chosen (the last-frame
    rule's keyframe, if any, once every frame is read), so that the windows it completes can
    start while the rest of the sequence is read."""
    n_frames = len(frames)
    if n_frames == 0:
        raise InputError("keyframe selection needs at least one frame, got none")
    t0 = time.perf_counter()
    s = settings
    tracker = _Tracker(s)
    gray, back = to_tracking_gray(load_image(frames[0]), s.track_width)
    ref_scale = s.reference_width / (gray.shape[1] * back)  # tracking px -> reference px
    to_ref = back * ref_scale
    n_key_corners = tracker.set_keyframe(gray)
    keyframes = [0]
    yield 0
    last_disp, last_n = 0.0, n_key_corners
    for i in range(1, n_frames):
        gray, b = to_tracking_gray(load_image(frames[i]), s.track_width)
        if abs(b - back) > 1e-6 or gray.shape != tracker.key_gray.shape:
            raise InputError(f"frame {frames[i].name!r} has another size than the first frame; "
                             "keyframe selection needs one image size")
        if n_key_corners < s.min_tracks:
            # Untrackable keyframe: the next textured frame takes over.
            pts = tracker.detect(gray)
            if len(pts) >= s.min_tracks:
                keyframes.append(i)
                yield i
                n_key_corners = tracker.set_keyframe(gray, pts)
                last_disp, last_n = 0.0, n_key_corners
            else:
                last_disp, last_n = 0.0, len(pts)
        else:
            n, disp = tracker.track(gray)
            disp *= to_ref
            last_disp, last_n = disp, n
            if disp > s.tau_disp or n < s.min_tracks:
                logger.debug("frame %d: keyframe (%d valid tracks, mean l1 displacement %.1f px)",
                             i, n, disp)
                keyframes.append(i)
                yield i
                n_key_corners = tracker.set_keyframe(gray)
                last_disp, last_n = 0.0, n_key_corners
        if progress is not None:
            progress(i + 1, n_frames)
    last = n_frames - 1
    if (keyframes[-1] != last and n_key_corners >= s.min_tracks
            and (last_disp >= s.last_frame_fraction * s.tau_disp or last_n < s.min_tracks)):
        keyframes.append(last)
        yield last
    logger.info("keyframes: %d of %d frames (tau_disp=%.1f px at width %d) in %.1f s",
                len(keyframes), n_frames, s.tau_disp, s.reference_width, time.perf_counter() - t0)


def select_keyframes_from_images(images: np.ndarray, settings: KeyframeSettings,
                                 progress: Optional[ProgressFn] = None) -> list[int]:
    """:func:`select_keyframes` on an in-memory stack ``images`` [N, H, W, 3]."""
    frames = [Frame(index=i, name=f"{i:06d}", path=None, timestamp=float(i)) for i in range(len(images))]
    return select_keyframes(frames, lambda f: images[f.index], settings, progress)


def frame_motion(image_a: np.ndarray, image_b: np.ndarray, settings: KeyframeSettings) -> tuple[int, float]:
    """LK tracks from ``image_a`` to ``image_b`` as the keyframe rule counts them: the number of
    valid tracks and their mean l1 displacement in px at ``settings.reference_width``."""
    tracker = _Tracker(settings)
    gray_a, back = to_tracking_gray(image_a, settings.track_width)
    gray_b, _ = to_tracking_gray(image_b, settings.track_width)
    if gray_a.shape != gray_b.shape:
        return 0, 0.0
    if tracker.set_keyframe(gray_a) < settings.min_tracks:
        return 0, 0.0
    n, disp = tracker.track(gray_b)
    return n, disp * back * settings.reference_width / (gray_a.shape[1] * back)
