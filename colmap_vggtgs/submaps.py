"""Submap windows of S new keyframes + O = 1 overlap (paper, "Submaps and Initialization").

Rule (S = ``settings.size``, O = ``settings.overlap`` = 1, T = ``settings.min_tail``):

* every window has S + O keyframes; window 0 takes keyframes ``[0, S + O)``; window
  k > 0 starts with the last keyframe of window k - 1 (the overlap) followed by S new
  keyframes, so consecutive windows share exactly one keyframe;
* the last window holds whatever new keyframes remain (1 overlap + r new, r < S);
  when r < T (a tail too short to form a useful submap) those r keyframes are appended
  to the previous window instead, which then has up to S + O + T - 1 keyframes;
* inputs of at most S + O + T - 1 keyframes form one window (a single keyframe gives a
  one-frame window: the caller decides whether that can be mapped).
"""

from __future__ import annotations

import logging
from typing import Sequence

from .config import WindowSettings
from .errors import InputError

logger = logging.getLogger(__name__)


def make_windows(keyframes: Sequence[int], settings: WindowSettings) -> list[list[int]]:
    """Group keyframes into overlapping submap windows.

    Args:
        keyframes: keyframe indices in sequence order (strictly increasing).
        settings: window size S, overlap O (= 1) and the tail-merging limit.

    Returns:
        One list of keyframe indices per window; ``windows[k][0] == windows[k-1][-1]``.
    """
    kf = [int(k) for k in keyframes]
    if not kf:
        raise InputError("no keyframes to group into windows")
    if any(b <= a for a, b in zip(kf, kf[1:])):
        raise InputError("keyframe indices must be strictly increasing")
    S, O, T = settings.size, settings.overlap, settings.min_tail
    windows = [kf[: S + O]]
    pos = S + O  # first keyframe not yet in a window
    while pos < len(kf):
        remaining = len(kf) - pos
        if remaining < T:
            windows[-1] = windows[-1] + kf[pos:]
            logger.info("windows: merged a tail of %d keyframe(s) into window %d (now %d keyframes)",
                        remaining, len(windows) - 1, len(windows[-1]))
            break
        new = kf[pos: pos + S]
        windows.append(windows[-1][-O:] + new)
        pos += len(new)
    logger.info("windows: %d keyframes -> %d window(s) of sizes %s", len(kf), len(windows),
                [len(w) for w in windows])
    return windows
