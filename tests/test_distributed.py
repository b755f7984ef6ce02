"""Submap bundle adjustment in local worker processes and on Ray: the same model as in
process, worker deaths retried (Ray) or reported (local), finished submaps kept through a
failure and a resume, a clear error without Ray, and the on-disk submap handles the driver
keeps instead of full maps."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _pipeline_runner as runner  # noqa: E402

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (pip install colmap-vggtgs[distributed])")

# Four submaps of 64x48 frames; a few BA iterations with two densification rounds.
SEQUENCE = dict(runner.SEQUENCE, num_frames=16, width=64, height=48)
OVERRIDES = {"windows": {"size": 2},
             "ba": {"iterations": 8, "densify_from": 4, "densify_until": 6, "densify_every": 2},
             "tracking": {"iterations": 2}}


def _settings():
    return runner.settings().merged(OVERRIDES)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(**SEQUENCE)
    return seq, seq.write(tmp_path_factory.mktemp("seq") / "images")


def _reconstruct(sequence, out, settings=None, **kw):
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend
    from colmap_vggtgs.pipeline import reconstruct

    seq, images = sequence
    return reconstruct(images, out, settings or _settings(), progress=False,
                       frontend=GroundTruthFrontend(seq, runner.PERTURB), **kw)


@pytest.fixture(scope="module")
def reference(sequence, tmp_path_factory):
    """The in-process run (workers=1, no Ray), with one torch thread like each worker of the
    other runs here (two cores): float32 sums split over two threads round differently, and
    eight BA iterations carry that to 2e-6 of the calibration."""
    import torch

    threads = torch.get_num_threads()
    out = tmp_path_factory.mktemp("ref") / "out"
    torch.set_num_threads(1)
    try:
        _reconstruct(sequence, out)
    finally:
        torch.set_num_threads(threads)
    return out


@pytest.fixture(scope="module")
def ray_cluster():
    """One local two-CPU cluster for the module (starting Ray takes seconds); the executor
    reuses it instead of starting its own."""
    if not HAVE_RAY:
        pytest.skip("ray is not installed (pip install colmap-vggtgs[distributed])")
    import logging

    import ray

    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 * 2**20, logging_level=logging.WARNING)
    yield ray
    ray.shutdown()


def _model(out: Path) -> dict:
    """Every keyframe and frame pose, the exported calibration and each submap's size."""
    from colmap_vggtgs.mapping.store import load_submap

    rows = [ln.split() for ln in (out / "trajectory.tum").read_text().splitlines() if ln and ln[0] != "#"]
    subs = [load_submap(f) for f in sorted((out / "submaps").iterdir()) if not f.name.startswith(".")]
    calib = json.loads((out / "calibration.json").read_text())
    return {"trajectory": np.array(rows, np.float64)[:, 1:],
            "calibration": calib,
            "num_gaussians": [len(s.gaussians) for s in subs],
            "submap_poses": [s.cam_from_world for s in subs],
            "submap_cameras": [s.camera.params() for s in subs]}


def _assert_same_model(a: Path, b: Path) -> None:
    ma, mb = _model(a), _model(b)
    assert len(ma["num_gaussians"]) >= 3, "the sequence must make several submaps"
    assert ma["num_gaussians"] == mb["num_gaussians"]
    for Ta, Tb in zip(ma["submap_poses"], mb["submap_poses"]):
        np.testing.assert_allclose(Ta, Tb, atol=1e-5)
    for ca, cb in zip(ma["submap_cameras"], mb["submap_cameras"]):
        np.testing.assert_allclose(ca, cb, rtol=1e-6, atol=1e-7)
    ta, tb = ma["trajectory"], mb["trajectory"]
    assert ta.shape == tb.shape
    np.testing.assert_allclose(ta[:, :3], tb[:, :3], atol=1e-4)  # camera centres (world units)
    assert np.abs(np.abs((ta[:, 3:] * tb[:, 3:]).sum(1)) - 1).max() < 1e-6  # quaternions, up to sign
    ka, kb = ma["calibration"]["working"], mb["calibration"]["working"]
    for k in ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2"):
        assert ka[k] == pytest.approx(kb[k], rel=1e-6, abs=1e-7), k


def _marking_task(marker_dir: Path, crash_window: int = -1, crashes: int = 0):
    """A BA task for Ray workers that leaves a file per call and kills its worker process on
    the first ``crashes`` calls for ``crash_window`` (a worker failure, as a segfault or the
    out-of-memory killer would cause). A nested function, so Ray ships it by value."""
    marker_dir = str(marker_dir)

    def task(job, progress=None):
        import os
        import uuid
        from pathlib import Path

        from colmap_vggtgs.runtime.jobs import run_ba_job  # in the worker: the real one

        d = Path(marker_dir)
        (d / f"ran-{job.index:03d}-{uuid.uuid4().hex[:8]}").touch()
        if job.index == crash_window and len(list(d.glob(f"crash-{job.index:03d}-*"))) < crashes:
            (d / f"crash-{job.index:03d}-{uuid.uuid4().hex[:8]}").touch()
            os._exit(1)
        return run_ba_job(job, progress=progress)

    return task


def _dying_job(job, progress=None):
    """A BA job whose process dies on window 2 (module level: a local worker imports it)."""
    import os

    from colmap_vggtgs.runtime.jobs import run_ba_job  # the real one (the driver's is patched)

    if job.index == 2:
        os._exit(1)
    return run_ba_job(job, progress=progress)


def _sleeping_job(job, progress=None):
    """A job that would run for a minute (module level: a local worker imports it)."""
    import time

    time.sleep(60)


def _process_gone(pid: int) -> bool:
    """Whether the process has exited (reaped, or a zombie waiting to be)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return True
    return state in ("Z", "X")


def _calls(marker_dir: Path, kind: str = "ran") -> list[int]:
    return sorted(int(p.name.split("-")[1]) for p in marker_dir.glob(f"{kind}-*"))


# ---------------------------------------------------------------------------------------------
def test_local_worker_processes_give_the_same_model_as_in_process(sequence, reference, tmp_path):
    out = tmp_path / "out"
    _reconstruct(sequence, out, _settings().merged({"ba": {"processes": 2}}))
    assert (out / "COMPLETE").exists()
    _assert_same_model(reference, out)
    log = (out / "run.log").read_text()
    assert "bundle adjustment on 2 worker processes on this machine" in log
    workers = {ln.rsplit(" on ", 1)[1].split()[0] for ln in log.splitlines() if "bundle adjustment finished on" in ln}
    assert len(workers) == 2, f"both processes should have run jobs: {workers}"
    assert "colmap_vggtgs.mapping.ba: submap 1" in log, "the workers' log lines belong in run.log"
    # re-exporting the finished run (--resume) starts no worker process: there is no BA left
    _reconstruct(sequence, out, _settings().merged({"ba": {"processes": 2}}), resume=True)
    assert (out / "COMPLETE").exists()
    assert (out / "run.log").read_text().count("bundle adjustment on 2 worker processes") == 1
    _assert_same_model(reference, out)


def test_a_dead_local_worker_stops_the_run_with_finished_submaps_kept(sequence, reference, tmp_path,
                                                                      monkeypatch):
    """A worker process killed mid-job (as the out-of-memory killer would) ends the run with one
    clear error; the submaps that finished stay on disk and --resume completes the same model."""
    from colmap_vggtgs.errors import ColmapVggtgsError
    from colmap_vggtgs.runtime import jobs

    out = tmp_path / "out"
    settings = _settings().merged({"ba": {"processes": 2}})
    monkeypatch.setattr(jobs, "run_ba_job", _dying_job)  # pickled by reference: the workers see it
    with pytest.raises(ColmapVggtgsError, match="worker process died.*--resume"):
        _reconstruct(sequence, out, settings)
    assert not (out / "COMPLETE").exists()
    saved = {f.name for f in (out / "submaps").iterdir() if not f.name.startswith(".")}
    assert "002" not in saved
    monkeypatch.undo()
    _reconstruct(sequence, out, settings, resume=True)
    assert (out / "COMPLETE").exists()
    _assert_same_model(reference, out)


def test_aborting_local_workers_stops_running_jobs_at_once():
    """Ctrl-C in the pipeline aborts the executor: running jobs must not be waited for (a
    worker turns a KeyboardInterrupt into its job's result and goes on)."""
    import time

    from colmap_vggtgs.config import BASettings
    from colmap_vggtgs.runtime.executors import LocalProcessExecutor
    from colmap_vggtgs.runtime.jobs import BAJob

    ex = LocalProcessExecutor(2, "cpu")
    for wi in range(3):
        ex.submit(_sleeping_job, BAJob(index=wi, prior=None, settings=BASettings(), seed=0, folder="", device="cpu"))
    time.sleep(3)  # the workers have started and picked jobs up
    procs = list(ex._pool._processes.values())
    assert len(procs) == 2 and all(p.is_alive() for p in procs)
    t0 = time.perf_counter()
    ex.abort()
    ex.close()
    # by pid, not Process.is_alive: the pool's own thread reaps the workers too, and the thread
    # that loses that race reads "alive" from os.waitpid's ECHILD
    pids = [p.pid for p in procs]
    deadline = time.perf_counter() + 10
    while not all(_process_gone(pid) for pid in pids) and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert all(_process_gone(pid) for pid in pids)
    assert time.perf_counter() - t0 < 10, "abort waited for the running jobs"
    assert ex.pending() == 0


@needs_ray
def test_two_ray_workers_give_the_same_model_as_one(sequence, reference, ray_cluster, tmp_path):
    out = tmp_path / "out"
    _reconstruct(sequence, out, workers=2)
    assert (out / "COMPLETE").exists()
    _assert_same_model(reference, out)
    log = (out / "run.log").read_text()
    assert "bundle adjustment on a local Ray cluster" not in log  # the fixture's cluster was reused
    assert "bundle adjustment finished on" in log
    assert "colmap_vggtgs.mapping.ba: submap 1" in log, "the workers' log lines belong in run.log"


@needs_ray
def test_worker_deaths_are_retried_and_finished_submaps_are_not_recomputed_on_resume(
        sequence, reference, ray_cluster, tmp_path, monkeypatch):
    """A window whose worker always dies stops the run after the retries, with the submaps that
    finished saved; the resumed run loads them, and a worker that dies once is retried."""
    from colmap_vggtgs.errors import ColmapVggtgsError
    from colmap_vggtgs.runtime import executors, jobs

    monkeypatch.setattr(executors, "MAX_RETRIES", 1)
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    second.mkdir()
    monkeypatch.setattr(jobs, "run_ba_job", _marking_task(first, crash_window=2, crashes=99))
    out = tmp_path / "out"
    with pytest.raises(ColmapVggtgsError, match="failed 2 times.*--resume"):
        _reconstruct(sequence, out, workers=2)
    assert _calls(first, "crash") == [2, 2]
    saved = sorted(f.name for f in (out / "submaps").iterdir() if not f.name.startswith("."))
    assert {"000", "001"} <= set(saved) and "002" not in saved
    stamps = {n: (out / "submaps" / n / "state.safetensors").stat().st_mtime_ns for n in saved}

    monkeypatch.setattr(jobs, "run_ba_job", _marking_task(second, crash_window=2, crashes=1))
    _reconstruct(sequence, out, workers=2, resume=True)
    assert (out / "COMPLETE").exists()
    assert _calls(second, "crash") == [2]
    recomputed = _calls(second)
    assert recomputed.count(2) == 2, "window 2 ran, its worker died once, Ray ran it again"
    assert not set(recomputed) & {int(n) for n in saved}
    for n, t in stamps.items():
        assert (out / "submaps" / n / "state.safetensors").stat().st_mtime_ns == t, n
    assert "resume: submap 0 loaded" in (out / "run.log").read_text()
    _assert_same_model(reference, out)


def test_missing_ray_is_one_clear_error(sequence, tmp_path, monkeypatch):
    from colmap_vggtgs.runtime.executors import make_executor
    from colmap_vggtgs.errors import InputError

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    for kw in ({"workers": 2}, {"ray_address": "ray://head:10001"}):
        with pytest.raises(InputError, match=r"pip install colmap-vggtgs\[distributed\]") as e:
            make_executor(**kw)
        assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="distributed"):
        _reconstruct(sequence, tmp_path / "out", workers=2)
    make_executor(workers=1)  # in process: Ray is never imported
    with pytest.raises(InputError, match="at least 1"):
        make_executor(workers=0)


def test_ray_init_arguments():
    from colmap_vggtgs.runtime.executors import ray_init_kwargs

    local = ray_init_kwargs(3, None, gpus=0)
    assert local["num_cpus"] == 3 and "num_gpus" not in local and local["include_dashboard"] is False
    assert ray_init_kwargs(4, None, gpus=2)["num_gpus"] == 2
    remote = ray_init_kwargs(1, "ray://head:10001", gpus=0)
    assert remote["address"] == "ray://head:10001" and "num_cpus" not in remote


def test_stored_submaps_read_their_maps_back_through_a_small_cache(reference):
    from colmap_vggtgs.mapping.store import StoredSubmap, SubmapCache
    from colmap_vggtgs.mapping.store import load_submap
    from colmap_vggtgs.types import SubmapResult

    folders = sorted(f for f in (reference / "submaps").iterdir() if not f.name.startswith("."))
    full = [load_submap(f) for f in folders]
    cache = SubmapCache(capacity=2)
    handles = [cache.stored(r, f) for r, f in zip(full, folders)]
    assert cache.loads == 0 and all(isinstance(h, SubmapResult) for h in handles)
    for h, r in zip(handles, full):
        assert isinstance(h, StoredSubmap) and h.frame_indices == r.frame_indices
        np.testing.assert_array_equal(h.cam_from_world, r.cam_from_world)
        assert h.camera == r.camera and h.status == r.status
        assert len(h.gaussians) == len(r.gaussians)
        assert np.array_equal(h.gaussians.means.numpy(), r.gaussians.means.numpy())
        np.testing.assert_array_equal(h.depth, r.depth)
    assert cache.loads == len(folders)  # each folder read once while walking in order
    assert len(cache._items) == 2  # no more than the capacity stays resident
    with pytest.raises(AttributeError):
        handles[0].gaussians = full[0].gaussians
    assert "folder=" in repr(handles[0])


def test_job_seeding_is_per_window_and_leaves_the_driver_generators_alone():
    import torch

    from colmap_vggtgs.runtime.jobs import job_seed, seeded as _seeded

    assert job_seed(0, 1) == job_seed(0, 1) != job_seed(0, 2)
    before = (np.random.get_state()[1].copy(), torch.get_rng_state().clone())
    draws = []
    for _ in range(2):
        with _seeded(job_seed(0, 1), "cpu"):
            draws.append((np.random.rand(), float(torch.rand(()))))
    assert draws[0] == draws[1]
    assert np.array_equal(np.random.get_state()[1], before[0]) and torch.equal(torch.get_rng_state(), before[1])
