"""Frame readers: image folders, video files and TUM RGB-D sequences.

:func:`read_frames` is the entry point: it inspects the input, validates it
(readable files, one resolution) and returns a :class:`FrameSource` that lists
the frames and loads them lazily at the working resolution.

Frame names (the COLMAP image names) are paths relative to the input folder;
video frames are named ``frame_000123.png`` after their frame number in the
container (the exporter writes them under that name).

Timestamps (seconds, used by ``trajectory.tum``):

* image folders: the numeric filename stem when every stem parses as a number,
  else the frame's index in the naturally sorted file list;
* TUM folders: the timestamps of ``rgb.txt``;
* videos: the container's presentation time (``CAP_PROP_POS_MSEC`` / 1000).
"""

from __future__ import annotations

import logging
import math
import re
from collections import OrderedDict, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Optional, Sequence

import numpy as np

from ..config import InputSettings
from ..errors import InputError
from ..types import Frame
from .images import (IMAGE_EXTS, is_image_file, load_image, read_image_rgb8, resize_image, to_float_rgb,
                     verify_image, working_size)
from .tum import read_rgb_txt

logger = logging.getLogger(__name__)

VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv")

# Frames a video reader may decode forward instead of seeking.
_MAX_FORWARD_GRAB = 120


def natural_key(name: str):
    """Sort key: digit runs compare as numbers ("img2" < "img10"), case-insensitive."""
    return [(0, int(tok), "") if tok.isdigit() else (1, 0, tok.lower())
            for tok in re.split(r"(\d+)", str(name)) if tok != ""]


def natural_sort(names: Iterable[str]) -> list[str]:
    return sorted(names, key=natural_key)


def _numeric_stems(names: Sequence[str]) -> Optional[list[float]]:
    out = []
    for n in names:
        try:
            v = float(Path(n).stem)
        except ValueError:
            return None
        if not math.isfinite(v):
            return None
        out.append(v)
    return out


# ---------------------------------------------------------------------------
# The frame source
# ---------------------------------------------------------------------------
@dataclass
class FrameSource:
    """The frames of one input and how to load them.

    ``size`` is the working resolution (W, H) every :meth:`load` returns;
    ``original_size`` is the input's resolution (W, H) (of the first frame).
    """

    kind: str  # "images" | "video" | "tum"
    root: Path  # the input folder, or the video file
    frames: list[Frame]
    original_size: tuple[int, int]  # (W, H) of the input frames
    size: tuple[int, int]  # (W, H) working resolution
    settings: InputSettings = field(default_factory=InputSettings)
    _video: Optional["_VideoReader"] = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def random_access(self) -> bool:
        """Whether frames can be read in any order, by several readers at once (image files);
        a video is read in order by its one decoder."""
        return self.kind != "video"

    @property
    def scale(self) -> float:
        """working / original width."""
        return self.size[0] / self.original_size[0]

    def fingerprint(self) -> dict:
        """What identifies this input for ``--resume``: the kind, the number of frames, the
        input size and a digest of every frame's name, timestamp and file size (of the video
        file for a video). Reads no pixels."""
        import hashlib
        import json

        def size(p: Optional[Path]) -> int:
            try:
                return int(p.stat().st_size) if p is not None else -1
            except OSError:
                return -1

        items = [[fr.name, round(float(fr.timestamp), 6), size(fr.path), fr.video_index] for fr in self.frames]
        extra = size(self.root) if self.kind == "video" else None
        blob = json.dumps([self.kind, list(self.original_size), extra, items]).encode()
        return {"kind": self.kind, "num_frames": len(self.frames), "size": list(self.original_size),
                "digest": hashlib.sha1(blob).hexdigest()}

    def load(self, frame: Frame | int) -> np.ndarray:
        """Float32 RGB [H, W, 3] in [0, 1] at the working resolution ``size``."""
        fr = self.frames[frame] if isinstance(frame, (int, np.integer)) else frame
        if self.kind == "video":
            return resize_image(to_float_rgb(self._video.read(fr.video_index)), self.size)
        if fr.path is None:
            raise InputError(f"frame {fr.name!r} has no file to load")
        return load_image(fr.path, size=self.size)

    def load_original(self, frame: Frame | int) -> np.ndarray:
        """Uint8 RGB [H, W, 3] at the input resolution ``original_size`` (EXIF orientation
        applied; a frame of another size, ``allow_mixed_sizes``, resized to it as :meth:`load`
        does), the pixels the exported camera describes."""
        fr = self.frames[frame] if isinstance(frame, (int, np.integer)) else frame
        if self.kind == "video":
            return self._video.read(fr.video_index)
        return resize_image(read_image_rgb8(fr.path), self.original_size)

    def iter_images(self, frames: Optional[Sequence[Frame]] = None) -> Iterator[tuple[Frame, np.ndarray]]:
        """Lazily yield ``(frame, image)`` for ``frames`` (default: all), in order."""
        for fr in (self.frames if frames is None else frames):
            yield fr, self.load(fr)

    def sequential_loader(self, frames: Sequence[Frame], ahead: int = 8) -> "_ReadAhead":
        """A :meth:`load` for a caller that reads ``frames`` once each, in this order (keyframe
        selection): image files are decoded ``ahead`` frames in advance on threads (OpenCV
        releases the interpreter lock). Video frames, and any call out of that order, are
        read on the spot. Call ``.close()`` on the result when done."""
        return _ReadAhead(self, frames, ahead if self.random_access else 0)

    def load_many(self, frames: Sequence[Frame | int], threads: int = 4) -> np.ndarray:
        """[S, H, W, 3] float32 stack of the given frames; image files are decoded on up to
        ``threads`` threads (OpenCV releases the interpreter lock), video frames one by one."""
        if not len(frames):
            return np.zeros((0, self.size[1], self.size[0], 3), np.float32)
        if not self.random_access or threads <= 1 or len(frames) == 1:
            return np.stack([self.load(f) for f in frames])
        with ThreadPoolExecutor(min(int(threads), len(frames)), thread_name_prefix="colmap-vggtgs-read") as pool:
            return np.stack(list(pool.map(self.load, frames)))


class _ReadAhead:
    """``FrameSource.load`` with the next ``ahead`` frames of ``frames`` decoded on threads."""

    def __init__(self, source: FrameSource, frames: Sequence[Frame], ahead: int) -> None:
        self.source, self.ahead = source, int(ahead)
        self._order = iter(list(frames))
        self._pending: deque = deque()  # (frame index, Future of its image), in order
        self._pool = ThreadPoolExecutor(max_workers=min(4, self.ahead),
                                        thread_name_prefix="colmap-vggtgs-read") if self.ahead > 0 else None

    def _top_up(self) -> None:
        while self._pool is not None and len(self._pending) < self.ahead:
            fr = next(self._order, None)
            if fr is None:
                return
            self._pending.append((fr.index, self._pool.submit(self.source.load, fr)))

    def __call__(self, frame: Frame) -> np.ndarray:
        self._top_up()
        if self._pending and self._pending[0][0] == frame.index:
            img = self._pending.popleft()[1].result()
            self._top_up()
            return img
        return self.source.load(frame)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._pending.clear()


def read_frames(input_path, settings: Optional[InputSettings] = None) -> FrameSource:
    """Inspect ``input_path`` and return its frames.

    ``input_path``: an image folder, a video file (mp4, mov, avi, mkv), a TUM
    sequence folder (with ``rgb.txt``) or the ``rgb/`` folder of one.
    Raises :class:`InputError` with a one-line explanation when the input is
    missing, empty, unreadable, of mixed resolutions (unless
    ``settings.allow_mixed_sizes``) or has fewer than two frames.
    """
    settings = settings or InputSettings()
    settings.validate()
    path = Path(input_path)
    if not path.exists():
        raise InputError(f"input {path} does not exist")
    if path.is_file():
        if path.suffix.lower() in VIDEO_EXTS:
            return _read_video(path, settings)
        if is_image_file(path):
            raise InputError(f"input {path} is a single image; pass the folder that holds the frames")
        raise InputError(f"input {path} is neither a folder of images nor a video "
                         f"({', '.join(VIDEO_EXTS)})")
    if (path / "rgb.txt").is_file():
        return _read_tum(path, path, settings)
    if path.name == "rgb" and (path.parent / "rgb.txt").is_file():
        return _read_tum(path.parent, path, settings)
    return _read_folder(path, settings)


# ---------------------------------------------------------------------------
# Image folders and TUM sequences
# ---------------------------------------------------------------------------
def _read_folder(folder: Path, settings: InputSettings) -> FrameSource:
    try:
        entries = sorted(folder.iterdir(), key=lambda p: natural_key(p.name))
    except OSError as e:
        raise InputError(f"cannot read the input folder {folder}: {e.strerror}") from e
    files = [p for p in entries if p.is_file() and not p.name.startswith(".")]
    images = [p for p in files if is_image_file(p)]
    others = [p for p in files if not is_image_file(p)]
    if not entries:
        raise InputError(f"input folder {folder} is empty")
    if not images:
        subdirs = [p.name for p in entries if p.is_dir()]
        hint = f"; it has sub-folders ({', '.join(subdirs[:3])}): pass the one holding the images" if subdirs else ""
        raise InputError(f"no images ({', '.join(IMAGE_EXTS)}) in {folder}{hint}")
    if others:
        logger.warning("ignoring %d non-image file(s) in %s (e.g. %s)", len(others), folder,
                       ", ".join(p.name for p in others[:3]))
    names = [p.name for p in images]
    stamps = _numeric_stems(names)
    timestamps = stamps if stamps is not None else [float(i) for i in range(len(names))]
    return _build_image_source("images", folder, images, names, timestamps, settings)


def _read_tum(seq_dir: Path, input_dir: Path, settings: InputSettings) -> FrameSource:
    entries = read_rgb_txt(seq_dir / "rgb.txt")
    paths, names, stamps, missing = [], [], [], []
    for t, rel in entries:
        p = seq_dir / rel
        try:
            name = p.relative_to(input_dir).as_posix()
        except ValueError:
            continue  # listed outside the given rgb/ folder
        if not p.is_file():
            missing.append(rel)
            continue
        paths.append(p)
        names.append(name)
        stamps.append(t)
    if missing:
        logger.warning("%d image(s) listed in %s are missing, skipped: %s", len(missing),
                       seq_dir / "rgb.txt", ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""))
    if not paths:
        raise InputError(f"none of the images listed in {seq_dir / 'rgb.txt'} exist")
    return _build_image_source("tum", input_dir, paths, names, stamps, settings)


def _build_image_source(kind: str, root: Path, paths: list[Path], names: list[str], stamps: list[float],
                        settings: InputSettings) -> FrameSource:
    keep = list(range(0, len(paths), settings.stride))
    sizes: dict[int, tuple[int, int]] = {}
    bad: list[str] = []
    selected: list[int] = []
    for i in keep:
        if settings.max_frames and len(selected) >= settings.max_frames:
            break
        try:
            sizes[i] = verify_image(paths[i])
            selected.append(i)
        except InputError as e:
            bad.append(names[i])
            logger.debug("%s", e)
    if bad:
        if not selected:
            raise InputError(f"none of the {len(bad)} image(s) in {root} could be read "
                             f"(e.g. {bad[0]}); check the files")
        logger.warning("skipping %d unreadable image(s): %s", len(bad),
                       ", ".join(bad[:10]) + (" ..." if len(bad) > 10 else ""))
    if len(selected) < 2:
        raise InputError(f"found {len(selected)} usable frame(s) in {root}; at least 2 are needed")
    first = sizes[selected[0]]
    odd = [names[i] for i in selected if sizes[i] != first]
    if odd:
        if not settings.allow_mixed_sizes:
            s = sizes[next(i for i in selected if sizes[i] != first)]
            raise InputError(
                f"images have different sizes: {names[selected[0]]} is {first[0]}x{first[1]} but "
                f"{odd[0]} is {s[0]}x{s[1]} ({len(odd)} differ); one camera is assumed - pass only "
                "same-size frames, or set input.allow_mixed_sizes: true to resize them to the first")
        logger.warning("%d image(s) differ in size from %dx%d and are resized to it (allow_mixed_sizes)",
                       len(odd), *first)
    frames = [Frame(index=k, name=names[i], path=paths[i], timestamp=float(stamps[i]))
              for k, i in enumerate(selected)]
    return FrameSource(kind=kind, root=root, frames=frames, original_size=first,
                       size=working_size(*first, settings.max_size), settings=settings)


# ---------------------------------------------------------------------------
# Videos
# ---------------------------------------------------------------------------
class _VideoReader:
    """Sequential-access decoder with seeking and a small cache (frames are
    mostly requested in increasing order)."""

    def __init__(self, path: Path, timestamps_ms: dict[int, float], cache_size: int = 32):
        self.path = path
        self.timestamps_ms = timestamps_ms  # container index -> time of every scanned frame
        self._cap = None
        self._next = 0  # container index the next grab() returns
        self._cache: "OrderedDict[int, np.ndarray]" = OrderedDict()
        self._cache_size = cache_size

    def _open(self):
        import cv2

        if self._cap is not None:
            self._cap.release()
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise InputError(f"cannot reopen video {self.path}")
        self._next = 0

    def read(self, index: int) -> np.ndarray:
        """RGB uint8 [H, W, 3] of container frame ``index``."""
        import cv2

        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        if self._cap is None or index < self._next or index - self._next > _MAX_FORWARD_GRAB:
            self._seek(index)
        while self._next < index:
            if not self._cap.grab():
                raise InputError(f"video {self.path} ended before frame {index}")
            self._next += 1
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            raise InputError(f"cannot decode frame {index} of video {self.path}")
        self._next += 1
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        self._cache[index] = rgb
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return rgb

    def _seek(self, index: int) -> None:
        import cv2

        self._open()
        if index == 0:
            return
        # Try a container seek; trust it only when the position lands where the scan saw it.
        if self._cap.set(cv2.CAP_PROP_POS_FRAMES, index):
            pos = int(round(self._cap.get(cv2.CAP_PROP_POS_FRAMES)))
            if pos == index:
                self._next = index
                return
        self._open()  # fall back to decoding from the start

    def __getstate__(self):
        # cv2.VideoCapture cannot be pickled (process pools, Ray): reopen lazily after.
        d = self.__dict__.copy()
        d["_cap"], d["_next"], d["_cache"] = None, 0, OrderedDict()
        return d

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def _read_video(path: Path, settings: InputSettings) -> FrameSource:
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path}: the file is damaged or its codec is not supported by OpenCV")
    declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    W, H = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    # One pass over the container: timestamps of every frame, and proof that it decodes.
    times: list[float] = []
    first = None
    while True:
        if not cap.grab():
            break
        t = float(cap.get(cv2.CAP_PROP_POS_MSEC))
        if not math.isfinite(t) or (times and t <= times[-1]):
            t = (len(times) * 1000.0 / fps) if fps > 0 else float(len(times))
        times.append(t)
        if first is None:
            ok, img = cap.retrieve()
            if not ok or img is None:
                break
            first = img
    cap.release()
    n = len(times)
    if n == 0 or first is None:
        raise InputError(f"cannot decode any frame of video {path}: the file is damaged or truncated")
    if declared > 0 and n < declared - max(2, int(0.01 * declared)):
        raise InputError(f"video {path} is truncated or damaged: decoding stopped after {n} of the "
                         f"{declared} frames its header declares; re-encode or re-download it")
    H, W = first.shape[:2]
    # Select frames: at most video_fps per second of container time, then every stride-th.
    picked: list[int] = []
    if settings.video_fps:
        period = 1000.0 / settings.video_fps
        next_t = times[0]
        for i, t in enumerate(times):
            if t + 1e-6 >= next_t:
                picked.append(i)
                while next_t <= t + 1e-6:
                    next_t += period
    else:
        picked = list(range(n))
    picked = picked[::settings.stride]
    if settings.max_frames:
        picked = picked[:settings.max_frames]
    if len(picked) < 2:
        raise InputError(f"video {path} gives {len(picked)} frame(s) with the chosen video_fps/stride; "
                         "at least 2 are needed")
    frames = [Frame(index=k, name=f"frame_{i:06d}.png", path=None, timestamp=times[i] / 1000.0, video_index=i)
              for k, i in enumerate(picked)]
    logger.info("video %s: %d frames (%.3g fps, %dx%d), %d selected", path, n, fps, W, H, len(frames))
    return FrameSource(kind="video", root=path, frames=frames, original_size=(W, H),
                       size=working_size(W, H, settings.max_size), settings=settings,
                       _video=_VideoReader(path, dict(enumerate(times))))
