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


def _rgb_txt_not_utf8(t):
    seq = t / "seq"
    _frames(seq / "rgb", 3)
    (seq / "rgb.txt").write_bytes(b"\xff\xfe 1.0 rgb/000.png\n")
    return seq, []


def _config_not_utf8(t):
    (t / "c.yaml").write_bytes(b"\xff\xfe ba: {iterations: 3}")
    return _frames(t / "in", 3), ["--config", t / "c.yaml"]


def _config_not_a_mapping(t):
    (t / "c.yaml").write_text("- 1\n- 2\n")
    return _frames(t / "in", 3), ["--config", t / "c.yaml"]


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
    "two identical images": (_two_identical, "photos"),  # a folder of a few images is a photo set
    "unreadable images": (_unreadable, "could be read"),
    "all-black frames": (_all_black, "photos"),
    "identical frames": (_identical, "photos"),
    "fake video": (_fake_video, "video"),
    "truncated video": (_truncated_video, "video"),
    "mixed sizes": (_mixed_sizes, "different sizes"),
    "bad rgb.txt": (_bad_rgb_txt, "rgb.txt"),
    "rgb.txt not UTF-8": (_rgb_txt_not_utf8, "not a text file"),
    "--config not UTF-8": (_config_not_utf8, "not a text file"),
    "--config not a mapping": (_config_not_a_mapping, "mapping"),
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
    (["--max-frames", "-1"], "max_frames"),
    (["--stride", "0"], "stride"),
    (["--video-fps", "nan"], "finite"),
    (["--video-fps", "inf"], "finite"),
    (["--set", "ba=5"], "section"),
    (["--set", "ba.iterations"], "section.key=value"),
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


# ---- --resume checks the saved run against the new request --------------------------------------
def _saved_run(tmp_path, frames=3, extra=()):
    """A run folder as a run interrupted after its keyframes leaves it, made by the CLI's own
    settings resolution (``reconstruct IN OUT --device cpu`` + ``extra``)."""
    from colmap_vggtgs import runfolder
    from colmap_vggtgs.cli.main import _settings_from_args, _setup_console_logging, build_parser
    from colmap_vggtgs.config import settings_for_device
    from colmap_vggtgs.io import read_frames

    _setup_console_logging(False)  # onto this test's streams (an earlier main() bound the handlers to its own)

    src = _frames(tmp_path / "in", frames)
    out = tmp_path / "out"
    args = build_parser().parse_args(["reconstruct", str(src), str(out), "--device", "cpu", *extra])
    settings, user_keys = _settings_from_args(args)
    settings = settings_for_device(settings, "cpu", user_keys)
    source = read_frames(src, settings.input)
    with runfolder.open_run(out, src, overwrite=False, resume=False, fingerprint=source.fingerprint(),
                            settings_dict=settings.to_dict()):
        runfolder.write_config(out, settings.to_yaml())
        runfolder.write_keyframes(out, len(source.frames), [0, frames - 1], [[0, frames - 1]])
    return src, out, settings, source


def test_resume_refuses_changed_settings_of_the_saved_submaps(tmp_path, capsys):
    src, out, _, _ = _saved_run(tmp_path)
    before = _content(out)
    code, _, err = _run(["reconstruct", src, out, "--resume", "--device", "cpu", "-q", "--max-size", "160"], capsys)
    line = _one_line_error(code, err, "other settings")
    assert "input.max_size 320 -> 160" in line and "--overwrite" in line
    code, _, err = _run(["reconstruct", src, out, "--resume", "--device", "cpu", "-q", "--set", "ba.iterations=7"],
                        capsys)
    assert "ba.iterations 160 -> 7" in _one_line_error(code, err, "other settings")
    assert _content(out) == before, "a refused resume must not touch the run"


def test_resume_refuses_a_changed_input(tmp_path, capsys):
    src, out, _, _ = _saved_run(tmp_path)
    _png(src / "003.png", seed=9)  # a frame added since
    code, _, err = _run(["reconstruct", src, out, "--resume", "--device", "cpu", "-q"], capsys)
    assert "3 frames then, 4 now" in _one_line_error(code, err, "not the one the run")
    (src / "003.png").unlink()
    _png(src / "001.png", w=96, h=72, seed=5, value=7)  # same names, another file
    code, _, err = _run(["reconstruct", src, out, "--resume", "--device", "cpu", "-q"], capsys)
    assert "other files" in _one_line_error(code, err, "not the one the run")


def test_resume_recomputes_the_later_stages_with_changed_settings(tmp_path, caplog):
    import logging

    from colmap_vggtgs import runfolder

    src, out, settings, source = _saved_run(tmp_path)
    changed = settings.merged({"tracking": {"iterations": 5}, "ba": {"processes": 3}})
    from colmap_vggtgs.io import read_frames

    moved = tmp_path / "moved"
    before = source.fingerprint()
    src.rename(moved)  # the same frames at another path are the same input
    fingerprint = read_frames(moved, settings.input).fingerprint()
    assert fingerprint == before
    with caplog.at_level(logging.INFO, logger="colmap_vggtgs"):
        with runfolder.open_run(out, moved, overwrite=False, resume=True, fingerprint=fingerprint,
                                settings_dict=changed.to_dict()) as state:
            assert state["input_fingerprint"] == fingerprint
    text = caplog.text
    assert "recomputed with the changed settings: tracking.iterations 30 -> 5" in text
    assert "ba.processes" not in text  # where the BA runs does not change its result


def test_resume_removes_what_interrupted_writers_left(tmp_path):
    from colmap_vggtgs import runfolder

    src, out, settings, source = _saved_run(tmp_path)
    stale = [out / ".tmp-undistorted-1a2b3c4d", out / ".tmp-gaussians.ply-5e6f7a8b", out / "sparse" / ".tmp-0-9c0d1e2f",
             out / "submaps" / ".001.tmp-0a1b2c3d", out / "submaps" / ".000.old-4e5f6a7b", out / ".staging"]
    for p in stale:
        (p / "inner").mkdir(parents=True) if "ply" not in p.name else p.write_bytes(b"half")
    (out / "submaps" / "000").mkdir()  # a finished submap stays
    with runfolder.open_run(out, src, overwrite=False, resume=True, fingerprint=source.fingerprint(),
                            settings_dict=settings.to_dict()):
        pass
    assert not [p for p in stale if p.exists()]
    assert (out / "submaps" / "000").is_dir() and (out / "sparse").is_dir()


def test_an_interrupted_overwrite_is_settled_by_the_next_run(tmp_path):
    """SIGKILL during an --overwrite run: the previous run comes back while the new one had no
    submap; once the new one has a submap, the previous is deleted."""
    from colmap_vggtgs import runfolder

    src = _frames(tmp_path / "in", 3)
    for saved_submap in (False, True):
        out = tmp_path / f"out{int(saved_submap)}"
        before = _finished_run(out)
        aside = runfolder._put_aside(out)  # what a killed --overwrite run leaves
        (out / "run.json").write_text("{}")
        if saved_submap:
            (out / "submaps" / "000").mkdir(parents=True)
        with pytest.raises(Exception, match="already holds a colmap-vggtgs run"):
            with runfolder.open_run(out, src, overwrite=False, resume=False):
                pass
        assert not aside.exists()
        if saved_submap:
            assert (out / "submaps" / "000").is_dir() and not (out / "COMPLETE").exists()
        else:
            assert _content(out) == before


# ---- signals --------------------------------------------------------------------------------
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_sigterm_and_sigint_end_with_the_resume_line(sig, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from colmap_vggtgs.synthetic import make_sequence

    images = make_sequence(num_frames=12, width=96, height=72, trajectory="orbit", seed=3).write(tmp_path / "images")
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "colmap_vggtgs.cli.main", "reconstruct", str(images), str(out),
                          "--device", "cpu", "-q", "--frontend", "colmap"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    t0 = time.time()
    while time.time() - t0 < 300 and p.poll() is None:
        state = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else {}
        if state.get("stage") == "submaps":
            break
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it could be signalled"
    p.send_signal(getattr(signal, sig))
    _, err = p.communicate(timeout=120)
    assert p.returncode == (143 if sig == "SIGTERM" else 130), err[-2000:]
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("warning: ")]
    assert len(lines) == 1 and "rerun with --resume" in lines[0], lines
    assert "stack trace" not in err and "***" not in err
    assert not (out / "COMPLETE").exists() and not list(out.glob(".tmp-*"))
