"""Keyframe selection (LK displacement rule) and S+O windowing."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from colmap_vggtgs.config import KeyframeSettings, WindowSettings
from colmap_vggtgs.errors import InputError
from colmap_vggtgs.keyframes import select_keyframes, select_keyframes_from_images
from colmap_vggtgs.submaps import WindowFeed, make_windows, stream_windows


def _texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """Smooth random texture [H, W, 3] float32 with plenty of Shi-Tomasi corners."""
    rng = np.random.default_rng(seed)
    noise = rng.random((height // 4, width // 4, 3)).astype(np.float32)
    return cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _panning(num: int, step: float, width: int = 640, height: int = 480, seed: int = 0) -> np.ndarray:
    """Frames of a camera panning right by ``step`` px per frame over a large texture
    (content moves left by ``step`` px: mean l1 displacement = step * k after k frames)."""
    big = _texture(height, width + int(np.ceil(step * num)) + 8, seed)
    frames = []
    for i in range(num):
        M = np.float32([[1, 0, -step * i], [0, 1, 0]])
        frames.append(cv2.warpAffine(big, M, (big.shape[1], height), flags=cv2.INTER_LINEAR)[:, :width])
    return np.stack(frames)


def test_static_frames_give_one_keyframe():
    img = _texture(480, 640)
    assert select_keyframes_from_images(np.stack([img] * 12), KeyframeSettings()) == [0]


def test_displacement_rule_triggers_at_threshold():
    # 4 px per frame at 640 width: displacement 28 px after 7 frames (below tau = 30),
    # 32 px after 8 (above), so every 8th frame is a keyframe.
    frames = _panning(33, 4.0)
    kf = select_keyframes_from_images(frames, KeyframeSettings(last_frame_fraction=2.0))
    assert kf == [0, 8, 16, 24, 32]
    # A smaller threshold triggers proportionally earlier: 4k > 14 at k = 4.
    kf = select_keyframes_from_images(frames[:13], KeyframeSettings(tau_disp=14.0, last_frame_fraction=2.0))
    assert kf == [0, 4, 8, 12]


def test_displacement_is_measured_at_reference_width():
    # The same motion at half resolution (2 px per frame at 320 width) is 4 px at 640.
    frames = _panning(17, 2.0, width=320, height=240)
    kf = select_keyframes_from_images(frames, KeyframeSettings(last_frame_fraction=2.0))
    assert kf == [0, 8, 16]


def test_lost_tracks_trigger_a_keyframe():
    a = _panning(4, 1.0, seed=0)  # tiny motion: no displacement keyframe
    b = _panning(4, 1.0, seed=1)  # a different texture: all tracks lost
    kf = select_keyframes_from_images(np.concatenate([a, b]), KeyframeSettings(last_frame_fraction=2.0))
    assert kf == [0, 4]


def test_last_frame_rule():
    frames = _panning(13, 4.0)  # keyframes 0, 8; the last frame (12) moved 16 px
    assert select_keyframes_from_images(frames, KeyframeSettings(last_frame_fraction=0.5))[-1] == 12
    assert select_keyframes_from_images(frames, KeyframeSettings(last_frame_fraction=0.6)) == [0, 8]


def test_blank_keyframe_is_replaced_by_the_next_textured_frame():
    blank = np.full((3, 480, 640, 3), 0.5, np.float32)
    textured = np.stack([_texture(480, 640)] * 3)
    kf = select_keyframes_from_images(np.concatenate([blank, textured]), KeyframeSettings())
    assert kf == [0, 3]


def test_moving_synthetic_sequence_gives_several_keyframes():
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(num_frames=30, width=160, height=120, trajectory="orbit", supersample=1)
    kf = select_keyframes(seq.frames(), lambda f: seq.images[f.index], KeyframeSettings())
    assert kf[0] == 0 and len(kf) >= 4 and kf == sorted(set(kf))
    assert all(0 <= k < 30 for k in kf)


def test_select_keyframes_rejects_empty_and_mixed_sizes():
    with pytest.raises(InputError):
        select_keyframes_from_images(np.zeros((0, 10, 10, 3), np.float32), KeyframeSettings())
    imgs = [_texture(480, 640), _texture(240, 320)]
    from colmap_vggtgs.types import Frame

    frames = [Frame(i, str(i), None, float(i)) for i in range(2)]
    with pytest.raises(InputError, match="size"):
        select_keyframes(frames, lambda f: imgs[f.index], KeyframeSettings())


@pytest.mark.slow
def test_keyframes_on_tum_fr1_rpy(shared_data):
    from pathlib import Path

    from colmap_vggtgs.types import Frame

    paths = sorted((shared_data / "tum_fr1_rpy" / "rgb").glob("*.jpg"))
    if len(paths) < 700:
        pytest.skip("tum_fr1_rpy/rgb incomplete")
    frames = [Frame(i, p.name, Path(p), float(i)) for i, p in enumerate(paths)]
    load = lambda f: cv2.cvtColor(cv2.imread(str(f.path)), cv2.COLOR_BGR2RGB)  # noqa: E731
    t = time.perf_counter()
    kf = select_keyframes(frames, load, KeyframeSettings())
    elapsed = time.perf_counter() - t
    # fr1/rpy rotates fast (tens of px per frame): many, but not all, frames are keyframes.
    assert 100 <= len(kf) <= 450, len(kf)
    assert elapsed < 60.0, elapsed


# --------------------------------------------------------------------------- windows
def _check_overlaps(windows):
    for a, b in zip(windows, windows[1:]):
        assert b[0] == a[-1]
        assert not set(a[:-1]) & set(b)


def test_windows_full_and_tail():
    kf = list(range(0, 200, 2))  # 100 keyframes
    w = make_windows(kf, WindowSettings())
    # 25 + 24 + 24 + 24 = 97 keyframes, then 3 new ones (= min_tail) form a last window.
    assert [len(x) for x in w] == [25, 25, 25, 25, 4]
    _check_overlaps(w)
    assert sorted(set(k for x in w for k in x)) == kf


def test_windows_tiny_tail_is_merged():
    kf = list(range(51))  # 25 + 24 = 49, tail of 2 new keyframes < 3
    w = make_windows(kf, WindowSettings())
    assert [len(x) for x in w] == [25, 27]
    _check_overlaps(w)
    assert w[-1][-1] == 50


def test_windows_exact_multiple_and_short_inputs():
    assert [len(x) for x in make_windows(list(range(49)), WindowSettings())] == [25, 25]
    assert make_windows([3, 7, 9], WindowSettings()) == [[3, 7, 9]]
    assert make_windows([5], WindowSettings()) == [[5]]
    assert [len(x) for x in make_windows(list(range(27)), WindowSettings())] == [27]
    assert [len(x) for x in make_windows(list(range(28)), WindowSettings())] == [25, 4]


def test_windows_with_several_overlap_keyframes():
    kf = list(range(60))
    w = make_windows(kf, WindowSettings(size=20, overlap=3))
    assert [len(x) for x in w] == [23, 23, 20]  # 23 + 20 + 17 new keyframes
    assert w[-1][-3:] == [57, 58, 59]
    for a, b in zip(w, w[1:]):
        assert b[:3] == a[-3:]  # each window starts with the previous one's last 3
        assert not set(a[:-3]) & set(b)
    assert sorted(set(k for x in w for k in x)) == kf
    assert list(stream_windows(iter(kf), WindowSettings(size=20, overlap=3))) == w


def test_windows_other_size_and_errors():
    w = make_windows(list(range(10)), WindowSettings(size=4, min_tail=2))
    assert w == [[0, 1, 2, 3, 4], [4, 5, 6, 7, 8, 9]]
    with pytest.raises(InputError):
        make_windows([], WindowSettings())
    with pytest.raises(InputError):
        make_windows([3, 2], WindowSettings())


@pytest.mark.parametrize("size,tail", [(24, 3), (4, 2), (5, 1), (2, 1), (3, 3)])
def test_streamed_windows_are_make_windows_and_come_as_soon_as_final(size, tail):
    """stream_windows gives make_windows' windows for any keyframe count, each one once no
    later keyframe can change it: window k (ending at position e_k = S + O + k S) after
    e_k + T keyframes were read, not at the end of the sequence."""
    st = WindowSettings(size=size, min_tail=tail)
    rng = np.random.default_rng(size * 10 + tail)
    for count in range(1, 90):
        kf = sorted(int(x) for x in rng.choice(500, count, replace=False))
        read = []

        def source():
            for k in kf:
                read.append(k)
                yield k

        got, read_when = [], []
        for w in stream_windows(source(), st):
            got.append(w)
            read_when.append(len(read))
        full = make_windows(kf, st)
        assert got == full, count
        for k, n in enumerate(read_when):
            final_at = st.size + st.overlap + k * st.size + st.min_tail
            assert n == (final_at if final_at <= count else count), (count, k, n)
    with pytest.raises(InputError):
        list(stream_windows([3, 2], WindowSettings()))


def test_window_feed_hands_out_windows_while_the_selection_runs():
    """A WindowFeed gives window 0 while its keyframe source is still held, then the rest;
    on_done sees every keyframe; an error of the source reaches the consumer after the
    windows found before it."""
    import threading

    st = WindowSettings(size=2, min_tail=1)
    release = threading.Event()

    def keyframes():
        yield from range(4)  # window 0 ([0, 1, 2]) is final after 4 keyframes
        assert release.wait(10)
        yield from range(4, 9)

    seen = {}
    feed = WindowFeed.start(keyframes, st, on_done=lambda kf, w: seen.update(kf=kf, windows=w))
    assert feed.get(0) == [0, 1, 2]
    assert not feed.done and feed.total is None and not feed.ready(1)
    wake = feed.changed(1)
    assert not wake.done()
    release.set()
    wake.result(timeout=10)
    assert feed.get(1) == [2, 3, 4]
    assert feed.get(4) is None
    feed.join()
    assert feed.total == 4 and feed.keyframes == list(range(9))
    assert seen["windows"] == make_windows(list(range(9)), st) == [feed.get(i) for i in range(4)]
    assert feed.changed(9).done()

    def failing():
        yield from range(5)
        raise InputError("frame 5 has another size")

    bad = WindowFeed.start(failing, st)
    assert bad.get(0) == [0, 1, 2]
    with pytest.raises(InputError, match="another size"):
        bad.get(1)
    with pytest.raises(InputError):
        bad.join()
    def reject(kf, windows):
        raise InputError(f"fewer than two usable keyframes ({len(kf)})")

    short = WindowFeed.start(lambda: iter([0]), st, on_done=reject)  # its one window comes at the end
    with pytest.raises(InputError, match="fewer than two"):
        short.get(0)
    assert short.done and short.total is None
    known = WindowFeed([[0, 1, 2], [2, 3]])
    assert known.done and known.total == 2 and known.get(2) is None
