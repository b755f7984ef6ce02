"""Frame readers (image folders, videos, TUM) and TUM trajectory files."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from PIL import Image

from colmap_vggtgs.config import InputSettings
from colmap_vggtgs.errors import InputError
from colmap_vggtgs.io import natural_sort, read_frames, read_tum, write_tum
from colmap_vggtgs.io.images import exif_orientation, load_image, working_size


def _img(i, w=48, h=32):
    """A distinctive RGB uint8 image: a bright column at x = i (mod w)."""
    a = np.zeros((h, w, 3), np.uint8)
    a[..., 0] = 40 + 3 * i
    a[:, i % w, :] = 255
    a[: h // 4, : w // 4, 2] = 200  # a marker in the top-left corner (orientation checks)
    return a


def _save(path, arr, **kw):
    Image.fromarray(arr).save(path, **kw)


def test_natural_sort():
    assert natural_sort(["img10.png", "img2.png", "IMG1.png", "img2b.png"]) == \
        ["IMG1.png", "img2.png", "img2b.png", "img10.png"]


def test_folder_natural_sort_timestamps_and_names(tmp_path):
    for i in [1, 2, 10, 3]:
        _save(tmp_path / f"frame{i}.png", _img(i))
    src = read_frames(tmp_path, InputSettings(max_size=0))
    assert [f.name for f in src.frames] == ["frame1.png", "frame2.png", "frame3.png", "frame10.png"]
    # Stems are not numbers: timestamps are the index in sorted order.
    assert [f.timestamp for f in src.frames] == [0.0, 1.0, 2.0, 3.0]
    assert src.size == (48, 32) and src.original_size == (48, 32)
    img = src.load(src.frames[3])
    assert img.dtype == np.float32 and img.shape == (32, 48, 3)
    assert np.argmax(img[20, :, 1]) == 10  # frame10's column


def test_sequential_loader_reads_ahead_and_returns_every_frame(tmp_path):
    for i in range(12):
        _save(tmp_path / f"{i:02d}.png", _img(i))
    src = read_frames(tmp_path, InputSettings(max_size=0))
    loader = src.sequential_loader(src.frames, ahead=3)
    try:
        got = [loader(f) for f in src.frames[:6]]  # in order: from the read-ahead
        assert np.array_equal(loader(src.frames[9]), src.load(9))  # out of order: read on the spot
        got += [loader(f) for f in src.frames[6:]]
    finally:
        loader.close()
    for i, img in enumerate(got):
        assert np.array_equal(img, src.load(i)), i
        assert np.argmax(img[20, :, 1]) == i


def test_numeric_stems_give_timestamps_and_stride(tmp_path):
    for t in ["0.5", "1.25", "2.0", "10.0", "3.5"]:
        _save(tmp_path / f"{t}.png", _img(1))
    src = read_frames(tmp_path, InputSettings(stride=2))
    assert [f.timestamp for f in src.frames] == [0.5, 2.0, 10.0]
    assert [f.index for f in src.frames] == [0, 1, 2]


def test_working_resolution(tmp_path):
    for i in range(3):
        _save(tmp_path / f"{i}.jpg", np.full((300, 400, 3), 100, np.uint8))
    src = read_frames(tmp_path, InputSettings(max_size=100))
    assert src.size == (100, 75) and src.original_size == (400, 300)
    img = src.load(0)
    assert img.shape == (75, 100, 3)
    np.testing.assert_allclose(img, 100 / 255, atol=2 / 255)
    assert working_size(640, 480, 0) == (640, 480)
    assert working_size(300, 200, 640) == (300, 200)  # never upscaled


def test_exif_orientation_applied(tmp_path):
    a = _img(5, w=40, h=20)  # marker top-left
    for i in range(2):
        im = Image.fromarray(a)
        exif = im.getexif()
        exif[0x0112] = 6  # rotate 90 CW for display
        im.save(tmp_path / f"{i}.jpg", exif=exif, quality=98)
    src = read_frames(tmp_path, InputSettings(max_size=0))
    assert exif_orientation(tmp_path / "0.jpg") == 6
    assert src.original_size == (20, 40)  # displayed size: width and height swapped
    img = src.load(0)
    assert img.shape == (40, 20, 3)
    # Orientation 6 means the stored image is displayed rotated 90 degrees clockwise:
    # the stored top-left marker ends up top-right.
    expected = np.rot90(a, k=-1) / 255.0
    assert np.abs(img - expected).mean() < 0.03  # JPEG chroma blur only
    h, w = img.shape[:2]
    assert img[: h // 8, -w // 8:, 2].mean() > 0.6 and img[: h // 8, : w // 8, 2].mean() < 0.2


def test_grayscale_rgba_and_16bit_to_rgb(tmp_path):
    g = np.tile(np.arange(32, dtype=np.uint8)[None] * 8, (24, 1))
    _save(tmp_path / "a.png", g)  # L
    rgba = np.zeros((24, 32, 4), np.uint8)
    rgba[..., 1] = 200
    rgba[..., 3] = 50
    _save(tmp_path / "b.png", rgba)  # RGBA
    Image.fromarray((g.astype(np.uint16) * 257)).save(tmp_path / "c.png")  # 16-bit gray
    src = read_frames(tmp_path)
    a, b, c = (src.load(i) for i in range(3))
    assert a.shape == b.shape == c.shape == (24, 32, 3)
    np.testing.assert_allclose(a[..., 0], g / 255.0, atol=1e-6)
    np.testing.assert_allclose(a[..., 0], a[..., 2])
    np.testing.assert_allclose(b[0, 0], [0, 200 / 255, 0], atol=1e-6)
    np.testing.assert_allclose(c[..., 1], g / 255.0, atol=1 / 255)


def test_non_image_files_one_warning(tmp_path, caplog):
    for i in range(3):
        _save(tmp_path / f"{i}.png", _img(i))
    for n in ["notes.txt", "calib.json", "poses.csv"]:
        (tmp_path / n).write_text("x")
    with caplog.at_level(logging.WARNING, logger="colmap_vggtgs.io"):
        src = read_frames(tmp_path)
    assert len(src) == 3
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "3 non-image" in warnings[0].getMessage()


def test_corrupt_image_skipped_with_warning(tmp_path, caplog):
    for i in range(4):
        _save(tmp_path / f"{i}.jpg", _img(i, 64, 48), quality=95)
    (tmp_path / "1.jpg").write_bytes(b"not a jpeg at all")
    data = (tmp_path / "2.jpg").read_bytes()
    (tmp_path / "2.jpg").write_bytes(data[: len(data) // 3])  # truncated JPEG
    with caplog.at_level(logging.WARNING, logger="colmap_vggtgs.io"):
        src = read_frames(tmp_path)
    assert [f.name for f in src.frames] == ["0.jpg", "3.jpg"]
    # Timestamps keep each file's place in the sorted listing.
    assert [f.timestamp for f in src.frames] == [0.0, 3.0]
    msg = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert "1.jpg" in msg and "2.jpg" in msg


def test_mixed_sizes_rejected_unless_allowed(tmp_path):
    _save(tmp_path / "0.png", _img(0, 48, 32))
    _save(tmp_path / "1.png", _img(1, 48, 32))
    _save(tmp_path / "2.png", _img(2, 64, 32))
    with pytest.raises(InputError, match="different sizes.*2.png.*64x32"):
        read_frames(tmp_path)
    src = read_frames(tmp_path, InputSettings(allow_mixed_sizes=True))
    assert src.load(2).shape == (32, 48, 3)


@pytest.mark.parametrize("case", ["missing", "empty", "no_images", "all_bad", "one_frame", "single_file"])
def test_input_errors(tmp_path, case):
    p = tmp_path / "in"
    if case != "missing":
        p.mkdir()
    if case == "no_images":
        (p / "a.txt").write_text("x")
    if case == "all_bad":
        (p / "a.png").write_bytes(b"garbage")
        (p / "b.jpg").write_bytes(b"garbage")
    if case == "one_frame":
        _save(p / "a.png", _img(0))
    if case == "single_file":
        _save(p / "a.png", _img(0))
        p = p / "a.png"
    with pytest.raises(InputError) as e:
        read_frames(p)
    assert "\n" not in str(e.value)


def _write_video(path, n=12, w=64, h=48, fps=10.0):
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert wr.isOpened()
    frames = []
    for i in range(n):
        img = np.zeros((h, w, 3), np.uint8)
        img[:, 4 * i: 4 * i + 4] = 255  # a bright bar moving right
        img[..., 2] = (20 * i) % 256  # some colour variation
        wr.write(img)
        frames.append(img)
    wr.release()
    return frames


def _bar_position(rgb):
    return int(np.argmax(rgb[..., 1].mean(0)) // 4)


def test_video_frames_names_timestamps_and_random_access(tmp_path):
    path = tmp_path / "clip.avi"
    _write_video(path, n=12, fps=10.0)
    src = read_frames(path, InputSettings(max_size=0))
    assert src.kind == "video" and len(src) == 12 and src.size == (64, 48)
    assert not src.random_access  # one decoder, read in order
    assert src.frames[3].name == "frame_000003.png" and src.frames[3].path is None
    np.testing.assert_allclose([f.timestamp for f in src.frames], np.arange(12) / 10.0, atol=1e-6)
    # Out-of-order access (seeks backwards) returns the right frames.
    for i in [5, 2, 11, 0, 7]:
        assert _bar_position(src.load(i)) == i
    sub = read_frames(path, InputSettings(video_fps=5.0, stride=1))
    assert [f.video_index for f in sub.frames] == [0, 2, 4, 6, 8, 10]
    assert [f.index for f in sub.frames] == list(range(6))
    assert _bar_position(sub.load(sub.frames[4])) == 8
    import pickle

    again = pickle.loads(pickle.dumps(src))  # e.g. sent to a worker process
    assert _bar_position(again.load(6)) == 6
    st = read_frames(path, InputSettings(stride=4, max_frames=2))
    assert [f.name for f in st.frames] == ["frame_000000.png", "frame_000004.png"]


def test_truncated_and_garbage_video(tmp_path):
    path = tmp_path / "clip.avi"
    _write_video(path, n=30)
    data = path.read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated|damaged"):
        read_frames(tmp_path / "cut.avi")
    (tmp_path / "junk.mp4").write_bytes(b"\x00junk" * 100)
    with pytest.raises(InputError, match="video"):
        read_frames(tmp_path / "junk.mp4")


def test_tum_folder_and_rgb_subfolder(tmp_path):
    seq = tmp_path / "tum"
    (seq / "rgb").mkdir(parents=True)
    stamps = [1305031102.175304, 1305031102.211214, 1305031102.243211]
    lines = ["# color images", "# file: 'rgbd_dataset_freiburg1_xyz.bag'", "# timestamp filename"]
    for i, t in enumerate(stamps):
        _save(seq / "rgb" / f"{t:.6f}.png", _img(i))
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    lines.append("1305031102.275326 rgb/1305031102.275326.png")  # listed but missing
    (seq / "rgb.txt").write_text("\n".join(lines) + "\n")
    (seq / "depth").mkdir()
    src = read_frames(seq)
    assert src.kind == "tum" and len(src) == 3 and src.random_access
    assert src.frames[0].name == f"rgb/{stamps[0]:.6f}.png"
    np.testing.assert_allclose([f.timestamp for f in src.frames], stamps)
    sub = read_frames(seq / "rgb")
    assert sub.frames[1].name == f"{stamps[1]:.6f}.png"
    np.testing.assert_allclose([f.timestamp for f in sub.frames], stamps)
    assert _bar_position(np.repeat(sub.load(2)[..., :1], 3, 2)) >= 0


def test_real_tum_sequence(shared_data):
    src = read_frames(shared_data / "tum_fr1_rpy", InputSettings(max_size=320, max_frames=5))
    assert len(src) == 5 and src.size == (320, 240) and src.original_size == (640, 480)
    assert src.frames[0].name.startswith("rgb/")
    assert abs(src.frames[1].timestamp - src.frames[0].timestamp - 1 / 30) < 0.02
    assert src.load(0).shape == (240, 320, 3)


def test_tum_trajectory_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    from colmap_vggtgs.geometry import so3_exp

    import torch

    R = so3_exp(torch.as_tensor(rng.normal(size=(7, 3)))).numpy()
    T = np.tile(np.eye(4), (7, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = rng.normal(size=(7, 3))
    ts = 1305031102.0 + np.arange(7) / 30
    write_tum(tmp_path / "t.tum", ts, T)
    ts2, T2 = read_tum(tmp_path / "t.tum")
    np.testing.assert_allclose(ts2, ts, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-8)
    (tmp_path / "bad.tum").write_text("0 1 2 3\n")
    with pytest.raises(InputError, match="bad.tum:1"):
        read_tum(tmp_path / "bad.tum")


def test_load_image_function(tmp_path):
    _save(tmp_path / "x.png", _img(3, 40, 30))
    a = load_image(tmp_path / "x.png", max_size=20)
    assert a.shape == (15, 20, 3) and a.dtype == np.float32
    b = load_image(tmp_path / "x.png", size=(10, 10))
    assert b.shape == (10, 10, 3)
