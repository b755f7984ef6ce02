"""Is the input a photo collection or a video? (``input.kind``)

A video's consecutive frames overlap: most of them are not keyframes, and the SLAM path
(keyframes, windows, submaps chained in time, tracking) makes a long one fast. A photo
collection is registered by one global SfM instead (:mod:`colmap_vggtgs.sfm.photos`): every
photo posed by its features, none interpolated. ``auto`` decides, in this order:

1. a video file is a video;
2. when capture times are known (EXIF DateTimeOriginal of every photo, or a TUM ``rgb.txt``),
   frames at least ``PHOTO_INTERVAL_S`` apart (median) are photos, closer ones a video;
3. otherwise (a folder without capture times) the input is photos when it holds at most
   ``PHOTOS_UP_TO`` images (the global SfM costs minutes there, and registers every one), or
   when at least half of up to ``MAX_PAIRS`` consecutive pairs, spread over the input, would
   start a new keyframe (every frame a keyframe in effect); else a video (extracted frames).

Consecutive motion alone cannot tell a slow turntable ring of photos from a hand-held clip
(both move some 10-15 px between neighbours at 640 px), hence the size rule.
"""

from __future__ import annotations

import logging
from typing import Literal, Optional

import numpy as np

from .config import KeyframeSettings

log = logging.getLogger(__name__)

InputKind = Literal["photos", "video"]

PHOTO_INTERVAL_S = 1.0  # capture times this far apart are separate shots, not a clip
MAX_PAIRS = 24  # consecutive pairs sampled by the overlap test
PHOTOS_UP_TO = 200  # a folder of at most this many images without capture times is photos


def exif_capture_times(paths) -> Optional[np.ndarray]:
    """Seconds of each photo's EXIF DateTimeOriginal (with sub-seconds), or None when any is missing."""
    from datetime import datetime

    from PIL import Image

    out = []
    for p in paths:
        if p is None:
            return None
        try:
            with Image.open(p) as im:
                exif = im.getexif()
                sub = exif.get_ifd(0x8769)  # the Exif IFD holds DateTimeOriginal
                stamp = sub.get(0x9003) or exif.get(0x0132)
                frac = str(sub.get(0x9291) or "").strip("\x00 ")  # SubSecTimeOriginal: digits
        except Exception:  # unreadable EXIF: PIL raises assorted errors
            return None
        if not stamp:
            return None
        try:
            t = datetime.strptime(str(stamp).strip("\x00 "), "%Y:%m:%d %H:%M:%S").timestamp()
            out.append(t + (float("0." + frac) if frac.isdigit() else 0.0))
        except ValueError:
            return None
    return np.asarray(out, np.float64)


def detect_input_kind(source, settings: KeyframeSettings) -> tuple[InputKind, str]:
    """``("photos" | "video", reason)`` for a :class:`~colmap_vggtgs.io.FrameSource`."""
    from .keyframes import frame_motion

    frames = source.frames
    if source.kind == "video":
        return "video", "a video file"
    times = (np.array([f.timestamp for f in frames], np.float64) if source.kind == "tum"
             else exif_capture_times([f.path for f in frames]))
    n = len(frames)
    if times is not None and n > 1:
        gap = float(np.median(np.abs(np.diff(times))))
        what = "rgb.txt" if source.kind == "tum" else "EXIF"
        return ("photos" if gap >= PHOTO_INTERVAL_S else "video"), f"{what} capture times {gap:.3g} s apart (median)"
    if n <= PHOTOS_UP_TO:
        return "photos", f"{n} images without capture times (at most {PHOTOS_UP_TO})"
    starts = np.unique(np.round(np.linspace(0, n - 2, min(MAX_PAIRS, n - 1))).astype(int))
    new_keyframe = 0
    for i in starts:
        tracks, disp = frame_motion(source.load(frames[i]), source.load(frames[i + 1]), settings)
        new_keyframe += int(disp > settings.tau_disp or tracks < settings.min_tracks)
    reason = (f"{n} images without capture times; {new_keyframe} of {len(starts)} consecutive pairs move "
              f"more than a keyframe apart (tau_disp {settings.tau_disp:g} px)")
    return ("photos" if new_keyframe >= 0.5 * len(starts) else "video"), reason
