#!/usr/bin/env python
"""End-to-end benchmark: the whole ``reconstruct`` pipeline, per stage, next to COLMAP's SfM.

Runs ``colmap_vggtgs.pipeline.reconstruct`` on a TUM sequence (default
``../shared/data/tum_fr1_rpy``, 723 frames) or any image folder, then prints one table:
per stage the wall time, its share of the total and the peak GPU memory allocated while it
ran; the full FPS (input frames / wall time of the whole run, frame reading included) and
the backend FPS (input frames / wall time without the frontend's prior inference, with the
overlapping COLMAP frontend: without the time spent waiting for priors); the ATE
over keyframes and over all frames against ``groundtruth.txt`` (Sim(3)-aligned, as
``evo_ape -as``) and, for TUM freiburg1 data, the calibration error against the factory
calibration. With ``--colmap-baseline`` (the default) pycolmap's own SfM runs on the same
frames in the same process (``colmap-vggtgs compare``), and its wall time, registered frames
and ATE go into the same table.

Frontends (``--frontend``):

* ``colmap``: pycolmap SfM per window (weights-free; real priors, real accuracy);
* ``vggt-random``: the VGGT-1B architecture with random weights. Its timing and memory are
  those of the real network (they do not depend on the weights) but its priors are noise,
  so downstream accuracy is meaningless; the table says so;
* ``vggt``: the real checkpoint (``--vggt-weights`` or the usual lookup).

Examples::

    # GPU machine, the issue-9 setting (640x480)
    python examples/benchmark.py --device cuda --frontend colmap --out /tmp/bench_fr1
    python examples/benchmark.py --device cuda --frontend vggt-random --no-colmap-baseline
    # the 2-core CPU, default settings chosen by --device auto
    python examples/benchmark.py --data ../shared/data/tum_fr3_office_17
    python examples/benchmark.py --frames 300

Needs the package installed (``pip install -e .``: ``cli/`` and ``exporters/`` are mapped into
``colmap_vggtgs`` at install time). Writes ``OUT/benchmark.json`` next to the run folder's own
files.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "tum_fr1_rpy"

# Stages whose time is the frontend's prior inference (excluded from the backend FPS).
FRONTEND_STAGES = ("frontend", "frontend_init")


def device_name(device: str) -> str:
    import torch

    if device.startswith("cuda") or (device == "auto" and torch.cuda.is_available()):
        return torch.cuda.get_device_name(0)
    cpu = platform.processor() or "CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu} ({os.cpu_count()} cores, torch threads {torch.get_num_threads()})"


class DeviceMemorySampler:
    """Peak GPU memory in use on the whole device while it runs (``cudaMemGetInfo`` every
    50 ms): every process (the BA workers too) and their CUDA contexts included."""

    def __init__(self, enabled: bool, period: float = 0.05) -> None:
        import threading

        self.enabled, self.period = enabled, period
        self.before_mib = self.peak_mib = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gpu-memory-sampler", daemon=True)

    def _used(self) -> float:
        import torch

        free, total = torch.cuda.mem_get_info()
        return (total - free) / 2**20

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.peak_mib = max(self.peak_mib, self._used())

    def __enter__(self):
        if self.enabled:
            self.before_mib = self.peak_mib = self._used()
            self._thread.start()
        return self

    def __exit__(self, *exc):
        if self.enabled:
            self._stop.set()
            self._thread.join()


def prepare_input(data: Path, frames: int | None, work: Path) -> tuple[Path, Path | None]:
    """(image folder, groundtruth.txt or None). With ``frames``, a folder of links to the first N."""
    rgb = data / "rgb" if (data / "rgb").is_dir() else data
    gt = data / "groundtruth.txt"
    gt = gt if gt.is_file() else None
    if not rgb.is_dir():
        sys.exit(f"error: {rgb} is not a folder of images")
    if frames is None:
        return rgb, gt
    names = sorted(p.name for p in rgb.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if len(names) < frames:
        sys.exit(f"error: --frames {frames} but {rgb} holds only {len(names)} images")
    sub = work / f"input_first{frames}" / "rgb"
    if sub.exists():
        shutil.rmtree(sub)
    sub.mkdir(parents=True)
    for n in names[:frames]:
        os.symlink((rgb / n).resolve(), sub / n)
    return sub, gt


def build_frontend(kind: str, settings, device):
    """None (the pipeline builds it from settings) or a VGGT frontend with random weights."""
    if kind != "vggt-random":
        return None
    import numpy as np
    import torch

    from colmap_vggtgs.frontend.vggt.weights import random_vggt
    from colmap_vggtgs.frontend.vggt_frontend import VGGTFrontend

    class RandomWeightsVGGT(VGGTFrontend):
        """The network runs in full (its time and memory do not depend on the weights), but
        random weights decode to non-finite or absurd cameras. So that the stages after it
        run and can be timed, every window gets a usable stand-in: a pinhole camera with
        COLMAP's default focal (1.2 max(W, H)), a camera sliding sideways by 1 % of the
        median depth per frame, and the decoded depth normalised to median 1 and clipped to
        [0.2, 5]. The downstream work (Gaussians, renders, iterations) is then that of a
        real window; accuracy is meaningless."""

        def _build(self, frames, images, T, K, depth, conf, valid):
            S, H, W = np.asarray(images).shape[:3]
            f = 1.2 * max(W, H)
            K = np.tile(np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]]), (S, 1, 1))
            T = np.tile(np.eye(4), (S, 1, 1))
            T[:, 0, 3] = -0.01 * np.arange(S)
            d = np.where(np.isfinite(depth), np.abs(depth), 0.0)
            med = float(np.median(d[d > 0])) if (d > 0).any() else 1.0
            depth = np.clip(d / med, 0.2, 5.0).astype(np.float32)  # median 1, no zeros or outliers
            conf = np.where(np.isfinite(conf), np.abs(conf), 1.0).astype(np.float32) + 1e-3
            return super()._build(frames, images, T, K, depth, conf, np.ones_like(depth, bool))

    dev = torch.device(device if device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu"))
    model = random_vggt(dev, aggregator_dtype=torch.bfloat16 if dev.type == "cuda" else None)
    return RandomWeightsVGGT(settings.frontend, dev, model=model)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="TUM sequence folder or image folder")
    ap.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary folder)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    ap.add_argument("--frontend", default="colmap", choices=("colmap", "vggt-random", "vggt"))
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--colmap-baseline", action=argparse.BooleanOptionalAction, default=True,
                    help="also run pycolmap's SfM on the same frames (default: on)")
    ap.add_argument("--gt-calib", choices=("auto", "tum-fr1", "none"), default="auto",
                    help="reference calibration (auto: TUM fr1 factory calibration for rgbd_dataset_freiburg1 / fr1 folders)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("colmap_vggtgs").setLevel(logging.INFO)

    import torch

    from colmap_vggtgs.config import Settings, parse_set_items
    from colmap_vggtgs.errors import ConfigError
    from colmap_vggtgs.eval.evaluate import evaluate
    from colmap_vggtgs.io.tum import TUM_FR1_FACTORY
    from colmap_vggtgs.pipeline import reconstruct

    work = Path(tempfile.mkdtemp(prefix="cvgs_bench_")) if args.out is None else args.out.parent
    out = args.out or work / "run"
    images, gt = prepare_input(args.data, args.frames, work)
    n_frames = sum(1 for p in images.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    overrides: dict = {"device": args.device,
                       "frontend": {"kind": "vggt" if args.frontend.startswith("vggt") else "colmap"}}
    try:
        for section, values in parse_set_items(args.set).items():
            overrides.setdefault(section, {}).update(values)
    except ConfigError as e:
        sys.exit(f"error: {e}")
    settings = Settings.from_preset(args.preset).merged(overrides)
    user_keys = {(sec, k) for sec, v in overrides.items() if isinstance(v, dict) for k in v}
    dev_name = device_name(args.device)

    t0 = time.perf_counter()
    frontend = build_frontend(args.frontend, settings, args.device)
    t_model = time.perf_counter() - t0
    t0 = time.perf_counter()
    cuda = args.device.startswith("cuda") or (args.device == "auto" and torch.cuda.is_available())
    with DeviceMemorySampler(cuda) as device_mem:
        result = reconstruct(images, out, settings, overwrite=True, progress=sys.stderr.isatty(),
                             user_keys=user_keys, frontend=frontend)
    wall = time.perf_counter() - t0
    state = json.loads((out / "run.json").read_text())
    timings = dict(state.get("timings") or result.summary.get("timings") or {})
    timings.pop("total", None)
    # work done on other threads or workers, overlapped with the stages (not part of the wall time)
    busy = {k: timings.pop(k) for k in list(timings) if k.endswith("_task_total")}
    peaks = state.get("gpu_peak_mib") or {}

    gt_calib = None
    if args.gt_calib == "tum-fr1" or (args.gt_calib == "auto" and "fr1" in str(args.data).lower()):
        gt_calib = TUM_FR1_FACTORY
    metrics = {}
    if gt is not None:
        metrics = evaluate(out, gt, gt_calib=gt_calib, write=True, echo=False)

    frontend_s = sum(timings.get(k, 0.0) for k in FRONTEND_STAGES)
    rows = [(k, v, 100.0 * v / wall, peaks.get(k)) for k, v in timings.items()]
    lines = [f"colmap-vggtgs benchmark on {dev_name}",
             f"data {args.data} ({n_frames} frames{'' if args.frames is None else ', first ' + str(args.frames)}), "
             f"frontend {args.frontend}, preset {args.preset}, working size from input.max_size "
             f"{settings.input.max_size if args.device != 'auto' or torch.cuda.is_available() else 'CPU auto'}"]
    if args.frontend == "vggt-random":
        lines.append("NOTE: VGGT runs with RANDOM weights (timing and memory only; its priors are noise, "
                     "accuracy figures below are meaningless)")
    lines.append(f"{'stage':<16}{'wall s':>10}{'share':>9}{'peak GPU MiB':>15}")
    for k, v, share, pk in rows:
        lines.append(f"{k:<16}{v:>10.2f}{share:>8.1f}%{(f'{pk:.0f}' if pk is not None else '-'):>15}")
    other = wall - sum(timings.values())
    pk_export = f"{peaks['export']:.0f}" if "export" in peaks else "-"
    lines.append(f"{'export+other':<16}{other:>10.2f}{100 * other / wall:>8.1f}%{pk_export:>15}")
    # the driver's peak, plus what the BA worker processes held (upper bound: summed)
    driver = [v for k, v in peaks.items() if k != "ba_workers"]
    peak_all = (max(driver) if driver else 0.0) + peaks.get("ba_workers", 0.0) if peaks else None
    lines.append(f"{'total':<16}{wall:>10.2f}{100.0:>8.1f}%{(f'{peak_all:.0f}' if peak_all else '-'):>15}")
    if "ba_workers" in peaks:
        lines.append(f"(BA worker processes: {peaks['ba_workers']:.0f} MiB allocated at most, summed over the "
                     "processes; the driver's per-stage peaks above exclude them)")
    if cuda:
        lines.append(f"GPU memory in use on the device, all processes and CUDA contexts included: peak "
                     f"{device_mem.peak_mib:.0f} MiB ({device_mem.before_mib:.0f} MiB before the run)")
    for k, v in busy.items():
        what = {"frontend_task_total": "frontend threads", "ba_task_total": "BA workers",
                "alignment_prefetch_task_total": "alignment thread",
                "tracking_ahead_task_total": "tracking ahead (GPU)",
                "keyframes_task_total": "keyframe selection, beside the first windows"}.get(k, k)
        lines.append(f"({what}: {v:.1f} s of work, overlapped with the stages above)")
    lines.append(f"full FPS {n_frames / wall:.3f} ({n_frames} frames / {wall:.1f} s, frame reading included)   "
                 f"backend FPS {n_frames / max(wall - frontend_s, 1e-9):.3f} (without {frontend_s:.1f} s of prior inference"
                 f"{' left after the overlap' if 'frontend_task_total' in busy else ''})")
    if t_model > 0.5:
        lines.append(f"(building the random-weight model took {t_model:.1f} s, not counted)")
    summ = result.summary
    lines.append(f"keyframes {state.get('num_keyframes')}, windows {state.get('num_windows')}, "
                 f"submaps {summ.get('submaps', '?')}, loops accepted {(summ.get('loops') or {}).get('accepted', '?')} / "
                 f"rejected {(summ.get('loops') or {}).get('rejected', '?')}")
    if metrics:
        lines.append(f"ours:   ATE all frames {metrics.get('ate_rmse_m', float('nan')):.4f} m "
                     f"({metrics.get('num_frames_matched')} matched), keyframes "
                     f"{metrics.get('keyframes_ate_rmse_m', float('nan')):.4f} m")
        if "calib_proj_err_px" in metrics:
            lines.append(f"        calibration vs factory: projection {metrics['calib_proj_err_px']:.3f} px, "
                         f"ray {metrics['calib_ray_err_deg']:.4f} deg")
    def write(colmap):
        table = "\n".join(lines)
        (out / "benchmark.json").write_text(json.dumps({
            "device": dev_name, "frames": n_frames, "wall_s": wall, "timings": timings, "overlapped": busy,
            "gpu_peak_mib": peaks, "device_used_peak_mib": device_mem.peak_mib if cuda else None,
            "device_used_before_mib": device_mem.before_mib if cuda else None,
            "full_fps": n_frames / wall, "backend_fps": n_frames / max(wall - frontend_s, 1e-9),
            "frontend": args.frontend, "metrics": metrics,
            "colmap": None if colmap is None else {k: v for k, v in colmap.items() if k != "table"},
            "table": table}, indent=2, default=str))

    # ours first: the baseline can take long on big inputs
    print("\n".join(lines), flush=True)
    write(None)
    n_ours = len(lines)
    colmap = None
    if args.colmap_baseline:
        from colmap_vggtgs.exporters.compare import compare_with_colmap

        t0 = time.perf_counter()
        try:
            ref = None
            if gt_calib is not None:
                ref = out / "gt_calibration.json"
                ref.write_text(json.dumps(gt_calib.to_dict()))
            colmap = compare_with_colmap(out, images_dir=images, gt=gt, gt_calib=ref, write=True)
        except Exception as e:  # the baseline failing is a result, not a crash of the benchmark
            colmap = {"error": str(e)}
        colmap["wall_s_measured"] = time.perf_counter() - t0

    if colmap is not None:
        if "error" in colmap:
            lines.append(f"COLMAP: failed ({colmap['error']}) after {colmap['wall_s_measured']:.1f} s")
        else:
            cm = (colmap.get("poses_vs_gt") or {}).get("colmap") or {}
            ate_c = cm.get("ate_rmse")
            lines.append(f"COLMAP: {colmap['wall_s_measured']:.1f} s (SfM {colmap['colmap'].get('timings')}), registered "
                         f"{colmap['colmap'].get('registered', 0)}/{n_frames}, "
                         f"ATE {'n/a' if ate_c is None else f'{ate_c:.4f} m'} over registered frames")
            cal = (colmap.get("calibration_vs_gt") or {}).get("colmap")
            if cal:
                lines.append(f"        calibration vs factory: projection {cal['projection_px_mean']:.3f} px, "
                             f"ray {cal['ray_deg_mean']:.4f} deg")
    if colmap is not None:
        print("\n".join(lines[n_ours:]), flush=True)
        write(colmap)
    return 0


if __name__ == "__main__":
    sys.exit(main())
