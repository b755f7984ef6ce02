"""The command line: instant help, and bad input gets one line on stderr, exit 2, no model."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from colmap_vggtgs.cli.main import main

MODEL_FILES = ("COMPLETE", "sparse", "gaussians.ply", "trajectory.tum")


def _run(args, capsys):
    code = main([str(a) for a in args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _assert_clean_failure(code, err, out_dir: Path, *, expect: str):
    assert code == 2, f"exit code {code}, stderr: {err!r}"
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {lines}"
    assert lines[0].startswith("error: ") and expect in lines[0].lower(), lines[0]
    for name in MODEL_FILES:
        assert not (out_dir / name).exists(), f"{name} written despite the error"


def _write_png(path: Path, w=64, h=48, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), (rng.random((h, w, 3)) * 255).astype(np.uint8))


def test_help_is_instant_and_lists_subcommands():
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "colmap_vggtgs.cli.main", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    assert time.perf_counter() - t0 < 5.0
    for cmd in ("reconstruct", "evaluate", "compare"):
        assert cmd in r.stdout
    r = subprocess.run([sys.executable, "-c", "import colmap_vggtgs.cli.main, sys; "
                        "print(any(m in sys.modules for m in ('torch', 'pycolmap', 'gsplat', 'open3d')))"],
                       capture_output=True, text=True)
    assert r.stdout.strip() == "False", "--help must not import heavy modules"


def test_missing_input(tmp_path, capsys):
    code, _, err = _run(["reconstruct", tmp_path / "nope", tmp_path / "out"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="does not exist")


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--device", "cpu"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="empty")


def test_folder_without_images(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "notes.txt").write_text("hello")
    (tmp_path / "in" / "data.csv").write_text("1,2")
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--device", "cpu"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="no images")


def test_single_image(tmp_path, capsys):
    _write_png(tmp_path / "in" / "a.png")
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--device", "cpu"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="frame")


def test_all_images_unreadable(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    for i in range(3):
        (tmp_path / "in" / f"{i}.jpg").write_bytes(b"not a jpeg at all")
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--device", "cpu"], capsys)
    assert code == 2
    assert "error: " in err and "unreadable" in err.lower()
    assert not (tmp_path / "out" / "COMPLETE").exists()


def test_mixed_resolutions(tmp_path, capsys):
    _write_png(tmp_path / "in" / "a.png", 64, 48)
    _write_png(tmp_path / "in" / "b.png", 80, 48)
    _write_png(tmp_path / "in" / "c.png", 64, 48)
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--device", "cpu"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="size")


def test_static_frames_give_fewer_than_two_keyframes(tmp_path, capsys):
    for i in range(4):
        _write_png(tmp_path / "in" / f"{i}.png", 96, 72, seed=0)  # identical frames: no motion
    # as a video: the keyframe rule refuses them (as photos the SfM does: tests/test_hostile.py)
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--device", "cpu",
                         "--input-kind", "video"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="keyframe")


def test_truncated_video(tmp_path, capsys):
    import cv2

    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(10):
        vw.write((rng.random((48, 64, 3)) * 255).astype(np.uint8))
    vw.release()
    data = path.read_bytes()
    path.write_bytes(data[: 200])  # header only
    code, _, err = _run(["reconstruct", path, tmp_path / "out", "--device", "cpu"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="video")


def test_existing_run_is_refused_without_overwrite_or_resume(tmp_path, capsys):
    _write_png(tmp_path / "in" / "a.png")
    _write_png(tmp_path / "in" / "b.png", seed=1)
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.json").write_text("{}")
    (out / "COMPLETE").write_text("x")
    code, _, err = _run(["reconstruct", tmp_path / "in", out, "--device", "cpu"], capsys)
    assert code == 2 and err.count("\n") == 1 and "--overwrite" in err and "--resume" in err
    assert (out / "COMPLETE").exists(), "a refused run must not touch the existing one"


def test_foreign_folder_is_never_overwritten(tmp_path, capsys):
    _write_png(tmp_path / "in" / "a.png")
    _write_png(tmp_path / "in" / "b.png", seed=1)  # a valid input: the folder is checked after it
    out = tmp_path / "out"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    code, _, err = _run(["reconstruct", tmp_path / "in", out, "--overwrite", "--device", "cpu"], capsys)
    assert code == 2 and "refusing" in err and (out / "thesis.tex").read_text() == "precious"


def test_missing_weights_file(tmp_path, capsys):
    _write_png(tmp_path / "in" / "a.png")
    _write_png(tmp_path / "in" / "b.png", seed=1)
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--frontend", "vggt",
                         "--vggt-weights", tmp_path / "missing.pt", "--device", "cpu"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="weights")


def test_corrupt_weights_file(tmp_path, capsys):
    _write_png(tmp_path / "in" / "a.png")
    _write_png(tmp_path / "in" / "b.png", seed=1)
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"\x00garbage" * 10)
    # VGGT makes a video's window priors (a photo set goes through the SfM)
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--frontend", "vggt",
                         "--vggt-weights", bad, "--device", "cpu", "--input-kind", "video"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="weights")


def test_bad_setting(tmp_path, capsys):
    _write_png(tmp_path / "in" / "a.png")
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--set", "ba.iterationz=3"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="unknown setting")


def test_full_disk_is_one_line_and_leaves_no_model(tmp_path, capsys, monkeypatch):
    import colmap_vggtgs.runfolder as rf

    def full(*a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "out" / "config.yaml"))

    monkeypatch.setattr(rf, "atomic_write_text", full)
    _write_png(tmp_path / "in" / "a.png")
    _write_png(tmp_path / "in" / "b.png", seed=1)
    code, _, err = _run(["reconstruct", tmp_path / "in", tmp_path / "out", "--device", "cpu"], capsys)
    _assert_clean_failure(code, err, tmp_path / "out", expect="no space")


def test_evaluate_without_a_run(tmp_path, capsys):
    gt = tmp_path / "gt.txt"
    gt.write_text("0 0 0 0 0 0 0 1\n")
    code, _, err = _run(["evaluate", tmp_path / "nothing", "--gt", gt], capsys)
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1
