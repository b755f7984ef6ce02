"""Submap windows of S new keyframes + O overlap (paper, "Submaps and Initialization": O = 1).

Rule (S = ``settings.size``, O = ``settings.overlap``, default 1, T = ``settings.min_tail``):

* every window has S + O keyframes; window 0 takes keyframes ``[0, S + O)``; window
  k > 0 starts with the last O keyframes of window k - 1 (the overlap) followed by S new
  keyframes, so consecutive windows share exactly O keyframes;
* the last window holds whatever new keyframes remain (O overlap + r new, r < S);
  when r < T (a tail too short to form a useful submap) those r keyframes are appended
  to the previous window instead, which then has up to S + O + T - 1 keyframes;
* inputs of at most S + O + T - 1 keyframes form one window (a single keyframe gives a
  one-frame window: the caller decides whether that can be mapped).

The alignment ties consecutive submaps through all their shared keyframes
(:func:`align.camera_tied.camera_tied_init`)."""

from __future__ import annotations

import logging
import threading
from concurrent.futures import Future
from typing import Callable, Iterable, Iterator, Optional, Sequence

from .background import TimedWorker
from .config import WindowSettings
from .errors import InputError

logger = logging.getLogger(__name__)


def make_windows(keyframes: Sequence[int], settings: WindowSettings) -> list[list[int]]:
    """Group keyframes into overlapping submap windows.

    Args:
        keyframes: keyframe indices in sequence order (strictly increasing).
        settings: window size S, overlap O and the tail-merging limit.

    Returns:
        One list of keyframe indices per window; ``windows[k][:O] == windows[k-1][-O:]``.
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


def stream_windows(keyframes: Iterable[int], settings: WindowSettings) -> Iterator[list[int]]:
    """The windows of :func:`make_windows`, each yielded as soon as later keyframes cannot
    change it, while ``keyframes`` (e.g. :func:`keyframes.iter_keyframes`) is still read.

    Window k ends at keyframe position e_k = S + O + k S and is final once e_k + T keyframes
    exist: then it is full and a later window takes any short tail. The windows left at the
    end of the stream are :func:`make_windows`'s, which also checks the ones already given.
    """
    S, O, T = settings.size, settings.overlap, settings.min_tail
    kf: list[int] = []
    sent: list[list[int]] = []
    for k in keyframes:
        k = int(k)
        if kf and k <= kf[-1]:
            raise InputError("keyframe indices must be strictly increasing")
        kf.append(k)
        end = S + O + len(sent) * S
        if len(kf) >= end + T:
            sent.append(kf[end - S - O: end])
            yield sent[-1]
    windows = make_windows(kf, settings)
    if windows[:len(sent)] != sent:  # a rule above out of step with make_windows
        raise RuntimeError("stream_windows gave other windows than make_windows")
    yield from windows[len(sent):]


class WindowFeed:
    """Submap windows for the submap stage, known in advance (``WindowFeed(windows)``) or
    found while keyframe selection reads the sequence on a thread (:meth:`start`), so that
    the first windows' priors start before the last frames are read.

    Consumers ask for window ``i`` with :meth:`get` (waits; None when there are fewer), test
    with :meth:`ready`, and wait for the next window alongside other work with
    :meth:`changed`. An error of the selection (or of ``on_done``) is raised to the consumer
    from :meth:`get` once the windows found before it are used up, and from :meth:`join`.
    """

    def __init__(self, windows: Optional[Sequence[Sequence[int]]] = None) -> None:
        self._cond = threading.Condition()
        self._windows: list[list[int]] = [list(w) for w in windows or []]
        self._done = windows is not None
        self._error: Optional[BaseException] = None
        self._next: Future = Future()  # completes when the next window comes or the feed ends
        self._stop = False
        self._worker: Optional[TimedWorker] = None  # the selection's thread (start)
        self._task: Optional[Future] = None
        self.keyframes: Optional[list[int]] = None  # every keyframe, once the feed has ended
        if self._done:
            self._next.set_result(None)

    @classmethod
    def start(cls, keyframes: Callable[[], Iterable[int]], settings: WindowSettings,
              on_done: Optional[Callable[[list[int], list[list[int]]], None]] = None) -> "WindowFeed":
        """Run ``keyframes()`` on a thread and hand out its windows as they become final;
        ``on_done(keyframes, windows)`` runs on that thread once the sequence is read, before
        the windows settled only by its end are given out (an error it raises ends the feed)."""
        feed = cls()
        feed._worker = TimedWorker("colmap-vggtgs-keyframes")
        feed._task = feed._worker.submit(feed._run, keyframes, settings, on_done)
        return feed

    @property
    def busy_seconds(self) -> float:
        """The selection thread's time (0 for windows known in advance)."""
        return self._worker.busy_seconds if self._worker is not None else 0.0

    def _run(self, keyframes, settings, on_done) -> None:
        found: list[int] = []
        read_all = []  # set once the selection has read every frame

        def record():
            for k in keyframes():
                if self._stop:
                    raise InputError("keyframe selection stopped")
                found.append(int(k))
                yield k
            read_all.append(True)

        try:
            last: list[list[int]] = []  # the windows settled by the end of the sequence
            for window in stream_windows(record(), settings):
                if read_all:
                    last.append(window)
                else:
                    self._publish(window)
            self.keyframes = found
            if on_done is not None:  # it may reject the sequence: then no more windows are given
                on_done(found, self._windows + last)
            for window in last:
                self._publish(window)
        except BaseException as e:  # handed to the consumer
            self._error = e
        finally:
            self._publish(None)

    def _publish(self, window: Optional[list[int]]) -> None:
        with self._cond:
            if window is None:
                self._done = True
            else:
                self._windows.append(window)
            fired, self._next = self._next, Future()
            if self._done:
                self._next.set_result(None)
            self._cond.notify_all()
        fired.set_result(None)

    @property
    def done(self) -> bool:
        return self._done

    @property
    def total(self) -> Optional[int]:
        """The number of windows, once the feed has ended without an error."""
        with self._cond:
            return len(self._windows) if self._done and self._error is None else None

    def ready(self, i: int) -> bool:
        """Whether :meth:`get` ``(i)`` returns at once."""
        with self._cond:
            return i < len(self._windows) or self._done

    def get(self, i: int) -> Optional[list[int]]:
        """Window ``i`` (waits until it is final), or None when the feed ended with fewer."""
        with self._cond:
            while i >= len(self._windows) and not self._done:
                self._cond.wait()
            if i < len(self._windows):
                return self._windows[i]
            if self._error is not None:
                raise self._error
            return None

    def changed(self, i: int) -> Future:
        """A future that completes once :meth:`ready` ``(i)`` holds."""
        with self._cond:
            if i < len(self._windows) or self._done:
                f: Future = Future()
                f.set_result(None)
                return f
            return self._next

    def join(self) -> None:
        """Wait for the selection thread; raise its error, if any."""
        if self._task is not None:
            self._task.result()
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        """Stop the selection thread (at its next keyframe) and wait for it."""
        self._stop = True
        if self._worker is not None:
            self._worker.close()
