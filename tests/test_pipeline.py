"""End to end on synthetic sequences: outputs, accuracy, kill-and-resume, determinism."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

RUNNER = Path(__file__).with_name("_pipeline_runner.py")
sys.path.insert(0, str(RUNNER.parent))
import _pipeline_runner as runner  # noqa: E402
from colmap_vggtgs.frontend import Frontend  # noqa: E402


@pytest.fixture(scope="module")
def sequence_folder(tmp_path_factory):
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(**runner.SEQUENCE)
    folder = seq.write(tmp_path_factory.mktemp("seq") / "images")
    return seq, folder


def _run(images, out, *extra, kill_when=None, timeout=600):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, str(RUNNER), str(images), str(out), *extra], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    if kill_when is None:
        so, se = p.communicate(timeout=timeout)
        assert p.returncode == 0, se[-3000:]
        return
    t0 = time.time()
    while p.poll() is None and time.time() - t0 < timeout:
        if kill_when():
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            return
        time.sleep(0.02)
    raise AssertionError("the run finished before it could be killed")


def _traj(out: Path) -> np.ndarray:
    rows = [ln.split() for ln in (out / "trajectory.tum").read_text().splitlines() if ln and ln[0] != "#"]
    return np.array(rows, dtype=np.float64)


@pytest.fixture(scope="module")
def full_run(sequence_folder, tmp_path_factory):
    _, images = sequence_folder
    out = tmp_path_factory.mktemp("full") / "out"
    _run(images, out)
    return out


@pytest.mark.slow
def test_run_folder_is_complete_and_loads_in_pycolmap(full_run, sequence_folder):
    import pycolmap

    seq, _ = sequence_folder
    out = full_run
    for name in ("COMPLETE", "run.json", "config.yaml", "run.log", "gaussians.ply", "trajectory.tum",
                 "keyframes.tum", "calibration.json", "report.html", "sparse/0/cameras.bin",
                 "sparse/0/images.bin", "sparse/0/points3D.bin"):
        assert (out / name).exists(), name
    state = json.loads((out / "run.json").read_text())
    assert state["complete"] is True
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == len(seq.names) and len(rec.cameras) == 1
    assert {im.name for im in rec.images.values()} == set(seq.names)
    assert rec.num_points3D() > 100
    cam = next(iter(rec.cameras.values()))
    assert cam.model.name == "OPENCV" and (cam.width, cam.height) == (96, 72)
    # every image is a link to its input frame
    assert all((out / "images" / n).exists() for n in seq.names)


@pytest.mark.slow
def test_summary_gives_each_submaps_world_transform(full_run):
    """summary.json's world_from_submap takes every OUT/submaps/NNN map onto the exported
    merged map (gaussians.ply is the concatenation of the transformed submaps)."""
    from colmap_vggtgs.exporters.ply import read_gaussians_ply
    from colmap_vggtgs.geometry import Sim3
    from colmap_vggtgs.mapping.store import load_submap

    entries = json.loads((full_run / "summary.json").read_text())["alignment"]["world_from_submap"]
    folders = sorted(f for f in (full_run / "submaps").iterdir() if not f.name.startswith("."))
    assert [e["submap"] for e in entries] == [int(f.name) for f in folders] and len(entries) >= 2
    merged = np.asarray(read_gaussians_ply(full_run / "gaussians.ply").means, np.float64)
    mapped = np.concatenate([Sim3(e["s"], np.array(e["R"]), np.array(e["t"])).apply(
        np.asarray(load_submap(f).gaussians.means, np.float64)) for e, f in zip(entries, folders)])
    assert mapped.shape == merged.shape
    extent = np.ptp(merged, axis=0).max()
    assert np.abs(mapped - merged).max() < 1e-5 * extent


@pytest.mark.slow
def test_accuracy_against_ground_truth(full_run, sequence_folder):
    from colmap_vggtgs.eval.evaluate import evaluate

    _, images = sequence_folder
    m = evaluate(full_run, images / "groundtruth.txt", gt_calib=images / "calibration.json", echo=False)
    assert m["num_frames_matched"] == runner.SEQUENCE["num_frames"]
    # Within 3 % of the trajectory's extent, and a calibration better than the prior's.
    assert m["ate_rmse_m"] < 0.03 * m["gt_extent_m"], m
    from colmap_vggtgs.camera import Camera
    from colmap_vggtgs.eval.calibration import calibration_errors
    from colmap_vggtgs.synthetic import default_camera

    gt = default_camera(96, 72)
    p = runner.PERTURB
    prior = Camera(96, 72, gt.fx * p.focal_scale, gt.fy * p.focal_scale, gt.cx + p.pp_offset_frac * 96,
                   gt.cy + p.pp_offset_frac * 72)
    prior_err = calibration_errors(gt, prior).proj_err_px
    assert m["calib_proj_err_px"] < prior_err, (m["calib_proj_err_px"], prior_err)


@pytest.mark.slow
def test_kill_after_first_submap_then_resume_matches(full_run, sequence_folder, tmp_path):
    _, images = sequence_folder
    out = tmp_path / "out"
    first = out / "submaps" / "000"
    _run(images, out, kill_when=lambda: first.is_dir())
    assert not (out / "COMPLETE").exists() and not (out / "sparse").exists()
    assert not (out / "submaps" / "003").exists(), "killed too late to test resume"
    # Without --resume the folder is refused; with it the run finishes.
    r = subprocess.run([sys.executable, "-m", "colmap_vggtgs.cli.main", "reconstruct", str(images), str(out),
                        "--device", "cpu"], capture_output=True, text=True)
    assert r.returncode == 2 and "--resume" in r.stderr
    _run(images, out, "--resume")
    assert (out / "COMPLETE").exists()
    log = (out / "run.log").read_text()
    assert "resume: submap 0 loaded" in log
    a, b = _traj(full_run), _traj(out)
    assert a.shape == b.shape
    assert np.abs(a[:, 1:4] - b[:, 1:4]).max() < 1e-4
    assert np.abs(np.abs((a[:, 4:] * b[:, 4:]).sum(1)) - 1).max() < 1e-6


def test_out_of_memory_is_retried_with_smaller_chunks(caplog):
    from colmap_vggtgs.config import BASettings
    from colmap_vggtgs.runtime.oom import retry_on_oom as _retry_on_oom, shrink_ba as _shrink_ba

    holder = [BASettings(views_per_iter=0)]
    seen = []

    def fn():
        seen.append(holder[0].views_per_iter)
        if len(seen) < 3:
            raise RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return "ok"

    assert _retry_on_oom(fn, _shrink_ba(holder), "test") == "ok"
    assert seen == [0, 4, 2]
    assert "ran out of GPU memory" in caplog.text
    with pytest.raises(RuntimeError, match="unrelated"):
        _retry_on_oom(lambda: (_ for _ in ()).throw(RuntimeError("unrelated")), _shrink_ba(holder), "test")


def test_loop_bridges_reuse_the_frontend_the_run_was_given(monkeypatch, tmp_path):
    """A VGGT frontend handed to reconstruct() (e.g. random weights) also builds the loop bridges.

    Regression: the bridges rebuilt the frontend from settings, which has no weights to
    resolve, and the run stopped at the first loop candidate with a WeightsError.
    """
    import colmap_vggtgs.pipeline as globalmap  # where align_submaps looks align_sequence up
    from colmap_vggtgs.config import Settings
    from colmap_vggtgs.errors import WeightsError
    from colmap_vggtgs.pipeline import align_submaps as _align_submaps

    monkeypatch.delenv("COLMAP_VGGTGS_VGGT_WEIGHTS", raising=False)
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE", "HF_HOME"):
        monkeypatch.setenv(var, str(tmp_path / "no-cache"))
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.cache/huggingface either
    captured = {}

    def fake_align(submaps, source, settings, device, frontend_factory=None, prefetch=None):
        captured["factory"] = frontend_factory
        return [], {}

    monkeypatch.setattr(globalmap, "align_sequence", fake_align)
    given = object()
    settings = Settings().merged({"frontend": {"kind": "vggt"}})
    _align_submaps([], None, settings, "cpu", "vggt", frontend=given)
    assert captured["factory"]() is given
    _align_submaps([], None, settings, "cpu", "colmap", frontend=given)
    assert captured["factory"]() is None, "COLMAP loop bridges use matching, not a frontend"
    _align_submaps([], None, settings, "cpu", "vggt")
    with pytest.raises(WeightsError):
        captured["factory"]()


@pytest.mark.slow
def test_failed_window_is_reported_and_the_run_goes_on(sequence_folder, tmp_path):
    from colmap_vggtgs.errors import FrontendError
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend
    from colmap_vggtgs.pipeline import reconstruct

    seq, images = sequence_folder
    gt = GroundTruthFrontend(seq, runner.PERTURB)
    calls = []

    class FailSecondWindow(Frontend):
        name = "synthetic"

        def infer(self, frames, imgs):
            calls.append(len(calls))
            if len(calls) == 2:
                raise FrontendError("textureless window (injected)")
            return gt.infer(frames, imgs)

    out = tmp_path / "out"
    cheap = runner.settings().merged({"ba": {"iterations": 8, "densify_from": 100}, "tracking": {"iterations": 2}})
    reconstruct(images, out, cheap, progress=False, frontend=FailSecondWindow())
    assert len(calls) >= 2, "the sequence must have at least two windows for this test"
    assert (out / "COMPLETE").exists()
    summary = json.loads((out / "summary.json").read_text())
    failed = [d for d in summary["degenerate"] if d["status"] == "failed"]
    assert failed and failed[0]["submap"] == 1 and "injected" in failed[0]["message"]
    if len(calls) >= 3:
        assert summary["alignment"]["breaks"], "windows 0 and 2 share no keyframe: the chain must say so"
    assert len(_traj(out)) == runner.SEQUENCE["num_frames"]
    assert "frontend failed" in (out / "run.log").read_text()


def _small_windows():
    """Cheap settings with windows of 2 new keyframes (tail 1): several windows on the sequence."""
    return runner.settings().merged({"windows": {"size": 2, "min_tail": 1}, "ba": {"iterations": 8, "densify_from": 100},
                                     "tracking": {"iterations": 2}})


class _ThreadedFrontend(Frontend):
    """A concurrent frontend (priors computed ahead on ``workers`` threads, as the COLMAP
    frontend does) that gives ``gt``'s priors; ``on_submit()`` runs at each submission and
    ``before_prior(k)`` on the pool thread before the k-th submitted window's prior."""

    name = "synthetic"
    concurrent = True

    def __init__(self, gt, workers: int, on_submit=None, before_prior=None) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.gt, self.workers = gt, workers
        self.on_submit, self.before_prior = on_submit, before_prior
        self.pool = ThreadPoolExecutor(workers)
        self.submitted = 0

    def infer(self, frames, imgs):
        return self.gt.infer(frames, imgs)

    def submit(self, frames, imgs):
        k, self.submitted = self.submitted, self.submitted + 1
        if self.on_submit is not None:
            self.on_submit()

        def prior():
            if self.before_prior is not None:
                self.before_prior(k)
            return self.gt.infer(frames, imgs)

        return self.pool.submit(prior)

    @property
    def capacity(self) -> int:
        return self.workers

    def close(self) -> None:
        self.pool.shutdown(wait=True)


@pytest.mark.slow
def test_a_late_prior_holds_up_only_its_own_window(sequence_folder, tmp_path, monkeypatch):
    """With priors computed ahead (a frontend with ``submit``), each window's BA starts when its
    prior is ready: window 1's prior, held back until window 2's BA has started, delays no other
    window. The model is the one of priors taken in window order (frame for frame, bit for bit)."""
    import threading

    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend
    from colmap_vggtgs.pipeline import reconstruct
    from colmap_vggtgs.runtime import jobs as distributed

    seq, images = sequence_folder
    gt = GroundTruthFrontend(seq, runner.PERTURB)
    started: list[int] = []
    window_2_started = threading.Event()
    real_job = distributed.run_ba_job

    def recording_job(job, progress=None):
        started.append(job.index)
        if job.index == 2:
            window_2_started.set()
        return real_job(job, progress=progress)

    monkeypatch.setattr(distributed, "run_ba_job", recording_job)

    def hold_window_1(k: int) -> None:
        if k == 1:  # in window order this wait would time out: window 2 waits for window 1
            window_2_started.wait(timeout=20)

    cheap = _small_windows()
    late, in_order = tmp_path / "late", tmp_path / "in_order"
    reconstruct(images, late, cheap, progress=False, frontend=_ThreadedFrontend(gt, 3, before_prior=hold_window_1))
    assert len(started) >= 3, "the sequence must have at least three windows for this test"
    assert started.index(2) < started.index(1), f"BA start order {started}"
    started.clear()
    reconstruct(images, in_order, cheap, progress=False, frontend=gt)  # infer only: window order
    assert started == sorted(started)
    np.testing.assert_array_equal(_traj(late), _traj(in_order))
    assert (late / "keyframes.tum").read_text() == (in_order / "keyframes.tum").read_text()


@pytest.mark.slow
def test_the_first_windows_start_while_keyframes_are_still_selected(sequence_folder, tmp_path, monkeypatch):
    """On an image folder, window 0's prior is submitted while keyframe selection still reads
    the sequence (it is held until then), and the run is the one with the windows computed
    after the selection (frame for frame, bit for bit)."""
    import threading

    from colmap_vggtgs import keyframes as keyframes_module
    from colmap_vggtgs import pipeline
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend

    seq, images = sequence_folder
    gt = GroundTruthFrontend(seq, runner.PERTURB)
    cheap = _small_windows()
    first_submitted = threading.Event()
    held: list[bool] = []  # per run: whether window 0 was submitted while the selection was held
    real_iter = keyframes_module.iter_keyframes

    def held_selection(frames, load, settings, progress=None):
        for n, k in enumerate(real_iter(frames, load, settings, progress), 1):
            yield k
            if n == 4:  # window 0 (2 + 1 keyframes, tail 1) is final now; hold until it is submitted
                held.append(first_submitted.wait(timeout=10))

    monkeypatch.setattr(pipeline, "iter_keyframes", held_selection)  # where the pipeline looks it up

    streamed, after = tmp_path / "streamed", tmp_path / "after"
    pipeline.reconstruct(images, streamed, cheap, progress=False, frontend=_ThreadedFrontend(gt, 2, on_submit=first_submitted.set))
    assert held == [True]
    kf_state = json.loads((streamed / "keyframes.json").read_text())
    assert len(kf_state["windows"]) >= 3, "the sequence must have at least three windows for this test"
    assert json.loads((streamed / "run.json").read_text())["num_windows"] == len(kf_state["windows"])

    first_submitted.clear()
    real_select = pipeline.select_keyframes
    monkeypatch.setattr(pipeline, "select_keyframes", lambda *a, stream: real_select(*a, stream=False))
    pipeline.reconstruct(images, after, cheap, progress=False, frontend=_ThreadedFrontend(gt, 2, on_submit=first_submitted.set))
    assert held == [True, False]  # this run selected every keyframe first (held 10 s)
    assert json.loads((after / "keyframes.json").read_text()) == kf_state
    np.testing.assert_array_equal(_traj(streamed), _traj(after))
    assert (streamed / "keyframes.tum").read_text() == (after / "keyframes.tum").read_text()


@pytest.mark.gpu
@pytest.mark.slow
def test_a_gpu_run_tracks_ahead_and_starts_its_export_early(sequence_folder, tmp_path):
    """On CUDA (BA worker processes) the driver tracks each finished submap's interior frames
    while the others are mapped and starts the undistortion before the alignment; the run is
    complete and as accurate as the CPU one's bound (3 % of the extent)."""
    import re

    from colmap_vggtgs.eval.evaluate import evaluate
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend
    from colmap_vggtgs.pipeline import reconstruct

    seq, images = sequence_folder
    out = tmp_path / "out"
    settings = runner.settings().merged({"device": "cuda", "ba": {"processes": 2}, "export": {"undistorted": True}})
    reconstruct(images, out, settings, progress=False, frontend=GroundTruthFrontend(seq, runner.PERTURB))
    assert (out / "COMPLETE").exists() and (out / "undistorted" / "sparse" / "0" / "cameras.bin").exists()
    log = (out / "run.log").read_text()
    m = re.search(r"tracked (\d+) non-keyframes in [\d.]+ s \((\d+) of them ahead", log)
    assert m and int(m.group(2)) > 0, "no frame was tracked ahead"
    state = json.loads((out / "run.json").read_text())
    assert "export_start" in state["timings"]
    metrics = evaluate(out, images / "groundtruth.txt", echo=False)
    assert metrics["ate_rmse_m"] < 0.03 * metrics["gt_extent_m"], metrics


@pytest.mark.slow
def test_global_ba_end_to_end_with_a_failed_window(tmp_path):
    """The global BA in a run whose second window fails: the submaps' keyframes are adjusted,
    the failed window's keyframes registered into the adjustment, every frame is posed (the
    failed window's frames tracked in a neighbouring submap, then following the adjusted
    keyframes), and the trajectory is more accurate than without the stage."""
    from colmap_vggtgs.errors import FrontendError
    from colmap_vggtgs.eval.trajectory import ate
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend
    from colmap_vggtgs.geometry import se3_inverse
    from colmap_vggtgs.io.tum import read_tum
    from colmap_vggtgs.pipeline import reconstruct
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(num_frames=24, width=320, height=240, trajectory="orbit", supersample=1)
    images = seq.write(tmp_path / "images")
    gt = GroundTruthFrontend(seq, runner.PERTURB)

    class FailSecondWindow(Frontend):
        name = "synthetic"

        def __init__(self):
            self.calls = 0

        def infer(self, frames, imgs):
            self.calls += 1
            if self.calls == 2:
                raise FrontendError("textureless window (injected)")
            return gt.infer(frames, imgs)

    cheap = runner.settings().merged({"ba": {"iterations": 8, "densify_from": 100}, "tracking": {"iterations": 5}})
    world_from_cam = se3_inverse(seq.cam_from_world)
    extent = np.ptp(world_from_cam[:, :3, 3], axis=0).max()
    errors = {}
    for name, gba in (("off", {"enabled": False}), ("on", {"enabled": True}),
                      ("register", {"enabled": True, "register_unheld_keyframes": True})):
        out = tmp_path / f"out_{name}"
        reconstruct(images, out, cheap.merged({"global_ba": gba}), progress=False, frontend=FailSecondWindow())
        stamps, est = read_tum(out / "trajectory.tum")
        assert len(stamps) == 24
        errors[name] = ate(est, world_from_cam)[0]
    summary = json.loads((out / "summary.json").read_text())
    report = summary["alignment"]["global_ba"]
    assert report["ran"], report
    failed = [d for d in summary["degenerate"] if d["status"] == "failed"]
    assert failed and failed[0]["submap"] == 1
    held = len([ln for ln in (out / "keyframes.tum").read_text().splitlines() if ln and ln[0] != "#"])
    assert report["keyframes_adjusted"] == held and report["submaps_refit"] == 2, report
    # global_ba.register_unheld_keyframes: the failed window's keyframes (held by no submap) were
    # registered into the adjustment
    assert report["extra_frames"] > 0 and report["extra_registered"] == report["extra_frames"], report
    # measured on an extent of 0.8 (deterministic): 0.0262 without the stage, 0.0225 with it (the failed
    # window's frames following the adjusted keyframes at its ends; 0.0231 one end), 0.0146 with its
    # keyframes registered
    assert errors["on"] < 0.95 * errors["off"] and errors["on"] < 0.03 * extent, (errors, extent)
    assert errors["register"] < 0.75 * errors["on"] and errors["register"] < 0.02 * extent, (errors, extent)
