"""Hostile use of the command line (issue 33): every case exits 2 with one line on stderr (or
behaves correctly), and nothing that looks like a run is left behind.

* bad input, options and settings are refused before the output folder is created;
* ``--overwrite`` keeps the finished run when the new request fails on its input;
* a second run into a folder that a run holds is refused (the lock);
* ``--resume`` checks the saved run against the new input and settings;
* full disks and output paths under a file become the one-line messages.

Each case is small: tiny frames, nothing that reaches a bundle adjustment.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from colmap_vggtgs.cli.main import main


def _run(args, capsys):
    code = main([str(a) for a in args])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_line_error(code, err, expect: str) -> str:
    assert code == 2, f"exit code {code}, stderr: {err!r}"
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {lines}"
    assert lines[0].startswith("error: ") and expect in lines[0].lower(), lines[0]
    return lines[0]


def _png(path: Path, w=96, h=72, seed=0, value=None):
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    img = (np.full((h, w, 3), value, np.uint8) if value is not None
           else (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8))
    cv2.imwrite(str(path), img)


def _frames(folder: Path, n=4, **kw) -> Path:
    for i in range(n):
        _png(folder / f"{i:03d}.png", seed=i, **kw)
    return folder


def _video(path: Path, frames=10, truncate: int = 0) -> Path:
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(frames):
        vw.write((rng.random((48, 64, 3)) * 255).astype(np.uint8))
    vw.release()
    if truncate:
        path.write_bytes(path.read_bytes()[:truncate])
    return path


# ---- the cases: (name, make(tmp) -> (input, extra args), expected words in the error line) ----
def _empty(t):
    (t / "in").mkdir()
    return t / "in", []


def _not_images(t):
    (t / "in").mkdir()
    (t / "in" / "notes.txt").write_text("hello")
    return t / "in", []


def _one_image(t):
    _png(t / "in" / "a.png")
    return t / "in", []


def _two_identical(t):
    _png(t / "in" / "a.png")
    _png(t / "in" / "b.png")
    return t / "in", []


def _unreadable(t):
    (t / "in").mkdir()
    for i in range(3):
        (t / "in" / f"{i}.jpg").write_bytes(b"not a jpeg")
    return t / "in", []


def _all_black(t):
    return _frames(t / "in", 5, value=0), []


def _identical(t):
    for i in range(5):
        _png(t / "in" / f"{i}.png", seed=0)
    return t / "in", []


def _fake_video(t):
    (t / "clip.mp4").write_text("this is not a video")
    return t / "clip.mp4", []


def _truncated_video(t):
    return _video(t / "clip.avi", truncate=200), []


def _mixed_sizes(t):
    _png(t / "in" / "a.png", 96, 72)
    _png(t / "in" / "b.png", 80, 72, seed=1)
    _png(t / "in" / "c.png", 96, 72, seed=2)
    return t / "in", []


def _bad_rgb_txt(t):
    seq = t / "seq"
    _frames(seq / "rgb", 3)
    (seq / "rgb.txt").write_text("# timestamp filename\nnot-a-number rgb/000.png\n")
    return seq, []


def _stride_too_large(t):
    return _frames(t / "in", 4), ["--stride", "10"]


def _cuda_without_cuda(t):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    return _frames(t / "in", 3), ["--device", "cuda"]


def _missing_weights(t):
    return _frames(t / "in", 3), ["--frontend", "vggt", "--vggt-weights", t / "missing.pt"]


def _vggt_without_weights(t, monkeypatch=None):
    return _frames(t / "in", 3), ["--frontend", "vggt"]


def _workers_zero(t):
    return _frames(t / "in", 3), ["--workers", "0"]


def _overwrite_and_resume(t):
    return _frames(t / "in", 3), ["--resume", "--overwrite"]


BAD_INPUTS = {
    "empty folder": (_empty, "empty"),
    "no images": (_not_images, "no images"),
    "one image": (_one_image, "at least 2"),
    "two identical images": (_two_identical, "keyframe"),
    "unreadable images": (_unreadable, "could be read"),
    "all-black frames": (_all_black, "keyframe"),
    "identical frames": (_identical, "keyframe"),
    "fake video": (_fake_video, "video"),
    "truncated video": (_truncated_video, "video"),
    "mixed sizes": (_mixed_sizes, "different sizes"),
    "bad rgb.txt": (_bad_rgb_txt, "rgb.txt"),
    "too large --stride": (_stride_too_large, "at least 2"),
    "--device cuda without CUDA": (_cuda_without_cuda, "cuda"),
    "missing VGGT weights file": (_missing_weights, "weights"),
    "VGGT without weights": (_vggt_without_weights, "weights"),
    "--workers 0": (_workers_zero, "--workers"),
    "--resume with --overwrite": (_overwrite_and_resume, "exclude"),
}


@pytest.fixture
def no_vggt_weights(monkeypatch, tmp_path):
    monkeypatch.delenv("COLMAP_VGGTGS_VGGT_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "no-hf-home"))
    monkeypatch.setenv("HOME", str(tmp_path / "no-home"))


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_refused_before_the_output_folder_exists(case, tmp_path, capsys, no_vggt_weights):
    make, expect = BAD_INPUTS[case]
    src, extra = make(tmp_path)
    out = tmp_path / "out"
    code, _, err = _run(["reconstruct", src, out, "--device", "cpu", "-q", *extra], capsys)
    _one_line_error(code, err, expect)
    assert not out.exists(), f"{case}: {sorted(p.name for p in out.iterdir())} left in OUT"


def _finished_run(out: Path) -> dict[str, bytes]:
    """A folder that holds a finished run (what the run folder logic looks at), and its content."""
    files = {"run.json": json.dumps({"complete": True, "input": "/elsewhere"}).encode(), "COMPLETE": b"x\n",
             "config.yaml": b"seed: 0\n", "sparse/0/cameras.bin": b"\x01" * 16, "gaussians.ply": b"ply\n",
             "submaps/000/result.json": b"{}", "undistorted/images/a.png": b"png"}
    for rel, data in files.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(data)
    return files


def _content(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*")
            if p.is_file() and p.name != ".lock"}


@pytest.mark.parametrize("case", ["empty folder", "mixed sizes", "identical frames", "all-black frames",
                                  "fake video", "--device cuda without CUDA", "missing VGGT weights file"])
def test_overwrite_keeps_the_finished_run_when_the_new_input_fails(case, tmp_path, capsys, no_vggt_weights):
    make, expect = BAD_INPUTS[case]
    src, extra = make(tmp_path)
    out = tmp_path / "out"
    before = _finished_run(out)
    code, _, err = _run(["reconstruct", src, out, "--overwrite", "--device", "cpu", "-q", *extra], capsys)
    _one_line_error(code, err, expect)
    assert _content(out) == before
    assert not [p.name for p in out.iterdir() if p.name.startswith(".previous-run-") or p.name.startswith(".tmp-")]


@pytest.mark.parametrize("setting, expect", [
    (["--set", "ba.iterations=.nan"], "integer"),
    (["--set", "ba.iterations=.inf"], "integer"),
    (["--set", "ba.lr_means=.nan"], "finite"),
    (["--set", "ba.lr_focal=-5"], "learning rate"),
    (["--set", "tracking.lr_pose=.inf"], "finite"),
    (["--set", "gna.tau_schedule=[0.3, .nan]"], "finite"),
    (["--set", "input.video_fps=-2"], "video_fps"),
    (["--set", "export.min_point_opacity=2"], "min_point_opacity"),
    (["--set", "ba.seed=-3"], "seed"),
    (["--seed", "-1"], "seed"),
    (["--seed", "99999999999"], "seed"),
    (["--max-size", "-1"], "max_size"),
])
def test_bad_numeric_settings_are_one_line(setting, expect, tmp_path, capsys):
    src = _frames(tmp_path / "in", 3)
    out = tmp_path / "out"
    code, _, err = _run(["reconstruct", src, out, "-q", *setting], capsys)
    _one_line_error(code, err, expect)
    assert not out.exists()


def test_output_path_under_a_file(tmp_path, capsys):
    src = _frames(tmp_path / "in", 3)
    (tmp_path / "file").write_text("a file")
    code, _, err = _run(["reconstruct", src, tmp_path / "file" / "out", "--device", "cpu", "-q"], capsys)
    _one_line_error(code, err, "is a file")
    code, _, err = _run(["reconstruct", src, tmp_path / "file", "--device", "cpu", "-q"], capsys)
    _one_line_error(code, err, "not a folder")


def test_a_run_folder_held_by_another_run_is_refused(tmp_path, capsys):
    from colmap_vggtgs.runfolder import RunLock

    src = _frames(tmp_path / "in", 3)
    out = tmp_path / "out"
    out.mkdir()
    lock = RunLock(out)  # another run holding OUT (a separate open file: flock conflicts in one process too)
    try:
        for extra in ([], ["--resume"], ["--overwrite"]):
            code, _, err = _run(["reconstruct", src, out, "--device", "cpu", "-q", *extra], capsys)
            line = _one_line_error(code, err, "another colmap-vggtgs run")
            assert f"pid {os.getpid()}" in line
        assert [p.name for p in out.iterdir()] == [".lock"]
    finally:
        lock.release()
    RunLock(out).release()  # free again once released


def test_the_lock_dies_with_its_process(tmp_path):
    import subprocess
    import sys

    from colmap_vggtgs.runfolder import RunLock

    out = tmp_path / "out"
    out.mkdir()
    code = ("import sys, time; from colmap_vggtgs.runfolder import RunLock; l = RunLock(sys.argv[1]); "
            "print('locked', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        from colmap_vggtgs.errors import InputError

        with pytest.raises(InputError, match="another colmap-vggtgs run"):
            RunLock(out)
    finally:
        p.kill()
        p.wait()
    RunLock(out).release()  # SIGKILL left no stale lock


def test_full_disk_while_saving_a_submap_is_the_resume_line(tmp_path, monkeypatch):
    """safetensors reports ENOSPC as a SafetensorError: one ExportError line, no temporary."""
    import safetensors.torch
    from safetensors import SafetensorError

    from colmap_vggtgs.errors import ExportError
    from colmap_vggtgs.mapping.store import save_submap

    def full(*a, **k):
        raise SafetensorError('Error while serializing: IoError(Os { code: 28, kind: StorageFull, '
                              'message: "No space left on device" })')

    monkeypatch.setattr(safetensors.torch, "save_file", full)
    with pytest.raises(ExportError, match="no space left on the device .* --resume"):
        save_submap(_tiny_submap(), tmp_path / "submaps" / "000")
    assert not list((tmp_path / "submaps").iterdir()), "a temporary was left"


def _tiny_submap():
    import torch

    from colmap_vggtgs.camera import Camera
    from colmap_vggtgs.types import Gaussians, SubmapResult

    cam = Camera(8, 6, 5.0, 5.0, 3.5, 2.5)
    z = torch.zeros(2, 3)
    g = Gaussians(z, torch.tensor([[1.0, 0, 0, 0]] * 2), z, torch.zeros(2), z, torch.zeros(2, 0, 3))
    return SubmapResult(index=0, frame_indices=[0, 1], names=["a", "b"], cam_from_world=np.eye(4)[None].repeat(2, 0),
                        camera=cam, gaussians=g, exposure=np.zeros((2, 2)), depth=np.zeros((2, 6, 8), np.float32),
                        prior_camera=cam)


def test_cli_maps_raw_enospc_and_enotdir_to_one_line(tmp_path, capsys, monkeypatch):
    import colmap_vggtgs.pipeline as pipeline

    src = _frames(tmp_path / "in", 3)
    for err_no, expect in ((errno.ENOSPC, "no space left"), (errno.ENOTDIR, "not a directory")):
        def boom(*a, **k):
            raise OSError(err_no, os.strerror(err_no), str(tmp_path / "out" / "x"))

        monkeypatch.setattr(pipeline, "reconstruct", boom)
        code, _, err = _run(["reconstruct", src, tmp_path / "out", "--device", "cpu", "-q"], capsys)
        _one_line_error(code, err, expect)
