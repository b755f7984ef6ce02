"""Time the export stage (``export.export_run``) on a finished run folder, per writer.

Rebuilds what the pipeline hands to ``export_run`` from the run folder RUN:

* frames: the project's frame source on the run's input (``run.json``) with the run's
  ``config.yaml`` input settings;
* submaps: ``RUN/submaps/NNN``, as the pipeline holds them (``mapping.store.StoredSubmap``:
  Gaussians and depth read back from the folder when used, through its small cache);
* ``cam_from_world`` of every frame: ``RUN/sparse/0`` (image id = frame position + 1);
* ``world_from_submap``: ``RUN/summary.json`` (``alignment.world_from_submap``, since 887838b);
  for older runs, which do not store it, recovered per submap from the
  submap's keyframe poses and the world ones of the keyframes it posed (the
  overlap keyframe keeps its earlier submap's pose, so only keyframes owned by the submap
  count); the keyframe poses are exactly ``world_from_submap`` applied to the submap's poses,
  so the fit is exact to rounding (its residual is printed);
* loops, alignment, warnings and timings: ``RUN/summary.json`` (for the report).

Then runs ``export_run`` into OUT (never into RUN) ``--repeat`` times and prints the wall time
of each writer (the writers are wrapped where ``export_run`` looks them up; writers that run
concurrently overlap, so their sum can exceed the total), of the visibility step inside the
COLMAP writer and, where the undistortion runs in the background (``UndistortedWriter``), of
its two passes.

Usage::

    python examples/bench_export.py /work/exp/s8/gap20c /tmp/export_out [--repeat 3]

OUT is overwritten. Compare two exports with ``examples/compare_exports.py``. To time an
older commit's export on the same inputs, unpack it and put it first on the path (the
editable install maps ``colmap_vggtgs.exporters`` to ``exporters/``, so link it in)::

    git archive REV | tar -x -C /tmp/old
    ln -s ../exporters /tmp/old/colmap_vggtgs/exporters; ln -s ../cli /tmp/old/colmap_vggtgs/cli
    PYTHONPATH=/tmp/old python examples/bench_export.py RUN /tmp/x
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np


def load_inputs(run: Path) -> dict:
    """export_run's keyword arguments (less ``out_dir``) rebuilt from the run folder ``run``."""
    import pycolmap

    from colmap_vggtgs.mapping import store
    from colmap_vggtgs.config import Settings
    from colmap_vggtgs.geometry import Sim3
    from colmap_vggtgs.io import read_frames
    from colmap_vggtgs.mapping.store import load_submap

    state = json.loads((run / "run.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    settings = Settings.from_yaml(run / "config.yaml")
    input_path = Path(state["input"])
    source = read_frames(input_path, settings.input)
    frames = source.frames
    folders = [p for p in sorted((run / "submaps").iterdir()) if (p / "result.json").exists()]
    cache = store.SubmapCache()
    submaps = [cache.stored(load_submap(p), p) for p in folders]

    rec = pycolmap.Reconstruction(str(run / "sparse" / "0"))
    cam_from_world = np.stack([rec.images[i + 1].cam_from_world().matrix() for i in range(len(frames))])
    cam_from_world = np.concatenate([cam_from_world, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(frames), 1, 1))], 1)

    def centres(T: np.ndarray) -> np.ndarray:
        return -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])

    stored = (summary.get("alignment") or {}).get("world_from_submap")
    world_from_submap, owned, worst = [], set(), 0.0
    for s in submaps if not stored else []:
        rows = [j for j, fi in enumerate(s.frame_indices) if int(fi) not in owned]
        fi = [int(s.frame_indices[j]) for j in rows]
        owned.update(int(f) for f in s.frame_indices)
        c_sub, c_world = centres(np.asarray(s.cam_from_world)[rows]), centres(cam_from_world[fi])
        # the rotation from the poses themselves (the centres of a near pure rotation pin it
        # poorly), then the scale and translation from the centres
        R = [cam_from_world[f][:3, :3].T @ np.asarray(s.cam_from_world)[j][:3, :3] for f, j in zip(fi, rows)]
        U, _, Vt = np.linalg.svd(np.mean(R, 0))
        Rm = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        s_fit = float(np.sum((c_world - c_world.mean(0)) * ((c_sub - c_sub.mean(0)) @ Rm.T)) /
                      np.sum((c_sub - c_sub.mean(0)) ** 2))
        G = Sim3(s_fit, Rm, c_world.mean(0) - s_fit * Rm @ c_sub.mean(0))
        T = G.transform_cam_from_world(np.asarray(s.cam_from_world)[rows])
        worst = max(worst, float(np.abs(T - cam_from_world[fi]).max()))
        world_from_submap.append(G)
    if stored:
        by_index = {int(e["submap"]): e for e in stored}
        world_from_submap = [Sim3(float(by_index[s.index]["s"]), np.array(by_index[s.index]["R"]),
                                  np.array(by_index[s.index]["t"])) for s in submaps]
        print(f"world_from_submap of {len(submaps)} submaps from summary.json")
    else:
        print(f"world_from_submap recovered for {len(submaps)} submaps; largest keyframe pose residual {worst:.2e}")

    kf = sorted({int(f) for s in submaps for f in s.frame_indices})
    loops = summary.get("loops", {})
    cands = [{"query_submap": c.get("query"), "matched_submap": c.get("match"), "accepted": c.get("accepted"),
              "loss": c.get("loss"), "delta_s": c.get("log_scale"), "reason": c.get("reason")}
             for c in loops.get("candidates", [])]
    align_report = {"loops": cands, "loops_accepted": loops.get("accepted", 0),
                    "loops_rejected": loops.get("rejected", 0), **summary.get("alignment", {})}
    events = []
    for w in summary.get("warnings", []):
        kind, _, msg = w.partition(": ")
        if kind not in ("frontend_failure", "ba_failure"):  # those come back from the degenerate list
            events.append({"kind": kind, "message": msg})
    for d in summary.get("degenerate", []):
        if d.get("status") == "failed" and not d.get("frames"):
            events.append({"kind": "frontend_failure", "window": d.get("submap"), "message": d.get("message", "")})
    timings = {k: v for k, v in state.get("timings", {}).items() if k != "total"}
    return dict(input_path=input_path, frames=frames, load_image=source.load_original, submaps=submaps,
                world_from_submap=world_from_submap, cam_from_world=cam_from_world, keyframe_indices=kf,
                settings=settings, events=events, align_report=align_report, timings=timings,
                elapsed=float(state.get("timings", {}).get("total", 0.0)), device=state.get("device", "cpu"),
                original_size=tuple(source.original_size), frontend=state.get("frontend", ""))


# (module, function) pairs that export_run looks up at call time
WRITERS = [
    ("colmap_vggtgs.exporters.trajectory", "write_trajectories"),
    ("colmap_vggtgs.exporters.images", "link_images"),
    ("colmap_vggtgs.exporters.colmap_model", "write_colmap_model"),
    ("colmap_vggtgs.exporters.colmap_model", "select_points"),
    ("colmap_vggtgs.exporters.ply", "write_gaussians_ply"),
    ("colmap_vggtgs.exporters.calibration", "write_calibration"),
    ("colmap_vggtgs.exporters.undistort", "write_undistorted"),
    ("colmap_vggtgs.exporters.report", "report_figures"),
    ("colmap_vggtgs.exporters.report", "write_report"),
]


@contextlib.contextmanager
def timed_writers(times: dict):
    """Wrap every writer in WRITERS so that its wall time lands in ``times[name]``."""
    import importlib

    saved, lock = [], threading.Lock()
    for mod_name, fn_name in WRITERS:
        mod = importlib.import_module(mod_name)
        fn = getattr(mod, fn_name, None)
        if fn is None:  # an older export
            continue

        def wrapper(*a, __fn=fn, __name=fn_name, **k):
            t0 = time.perf_counter()
            try:
                return __fn(*a, **k)
            finally:
                with lock:
                    times[__name] = times.get(__name, 0.0) + time.perf_counter() - t0

        saved.append((mod, fn_name, fn))
        setattr(mod, fn_name, wrapper)
    und = importlib.import_module("colmap_vggtgs.exporters.undistort")
    writer = getattr(und, "UndistortedWriter", None)
    if writer is not None:  # the background undistortion: the wall time of its two passes
        class Timed(writer):
            def result(self, timeout=None):
                try:
                    return super().result(timeout)
                finally:
                    for k, v in self.seconds.items():
                        times[f"undistorted ({k})"] = v

        saved.append((und, "UndistortedWriter", writer))
        und.UndistortedWriter = Timed
    try:
        yield
    finally:
        for mod, fn_name, fn in saved:
            setattr(mod, fn_name, fn)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a finished run folder (read only)")
    ap.add_argument("out", type=Path, help="where to export (overwritten)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path, help="also write the timings here")
    args = ap.parse_args(argv)
    if args.out.resolve() == args.run.resolve():
        print("OUT must not be the run folder", file=sys.stderr)
        return 2

    import torch

    from colmap_vggtgs.mapping import store
    from colmap_vggtgs.export import export_run

    t0 = time.perf_counter()
    inputs = load_inputs(args.run)
    print(f"inputs rebuilt in {time.perf_counter() - t0:.1f} s: {len(inputs['frames'])} frames, "
          f"{len(inputs['submaps'])} submaps, {len(inputs['keyframe_indices'])} keyframes")
    runs = []
    for r in range(args.repeat):
        if args.out.exists():
            shutil.rmtree(args.out)
        args.out.mkdir(parents=True)
        cache = store.SubmapCache()  # every run reads the submaps from disk, as after tracking
        inputs["submaps"] = [cache.stored(s, s.folder) for s in inputs["submaps"]]
        times: dict = {}
        with timed_writers(times):
            t0 = time.perf_counter()
            export_run(out_dir=args.out, **inputs)
            times["export_run"] = time.perf_counter() - t0
        runs.append(times)
        print(f"run {r + 1}: export_run {times['export_run']:.2f} s")
    names = [n for _, n in WRITERS] + ["undistorted (images)", "undistorted (model)", "export_run"]
    print(f"\nexport_run on {args.run} ({torch.get_num_threads()} torch threads), seconds "
          f"(median of {len(runs)}; select_points is inside write_colmap_model)")
    print(f"{'writer':<24}{'median':>9}{'min':>9}{'max':>9}")
    for n in names:
        v = [t[n] for t in runs if n in t]
        if v:
            print(f"{n:<24}{statistics.median(v):9.2f}{min(v):9.2f}{max(v):9.2f}")
    if args.json:
        args.json.write_text(json.dumps(runs, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
