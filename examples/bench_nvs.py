"""Novel-view benchmark: splats trained on our model, on pycolmap's SfM and on the ground truth.

For each scene it runs ``colmap-vggtgs reconstruct`` (the default preset; skipped when
``--out SCENE=OUT`` names an existing run), then ``colmap-vggtgs nvs OUT --colmap --gt ...``
(3DGS on each model's undistorted images, 1 in 8 images held out, the same names, iterations and
seed for all three) and ``colmap-vggtgs nvs OUT --ply`` (the run's own gaussians.ply at the
held-out views, then jointly refined with poses and camera), and prints one table:
ours / pycolmap / GT poses / gaussians.ply as exported / refined: PSNR, SSIM, Gaussians, training
time, device. Everything also goes to ``--json`` (default ``WORK/bench_nvs.json``).

Scenes (``--scenes``, from ``--data``, default ``../shared/data``):

* ``fountain``: Strecha fountain-P11, 11 images 1536x1024, GT ``cameras_gt.json`` (K and poses);
* ``fr3_office``: TUM fr3 long_office_household, 17 frames 640x480, ``groundtruth.txt`` with the
  fr3 factory camera (pre-rectified: PINHOLE 535.4 539.2 320.1 247.6);
* ``fr1_rpy``: TUM fr1/rpy, the first ``--rpy-frames`` frames (default 200), ``groundtruth.txt``
  with the fr1 factory OPENCV calibration (k1 0.2624, k2 -0.9531, p1 -0.0054, p2 0.0026,
  k3 1.1633).

On the GPU machine, one command per scene keeps each under ten minutes (the issue's
targets are measured at 1000 px and 7000 iterations, the defaults)::

    python examples/bench_nvs.py --scenes fountain   --work /tmp/bench_nvs
    python examples/bench_nvs.py --scenes fr3_office --work /tmp/bench_nvs
    python examples/bench_nvs.py --scenes fr1_rpy    --work /tmp/bench_nvs

(``--scenes fountain fr3_office fr1_rpy`` runs all three in one go.) A CPU-sized run::

    python examples/bench_nvs.py --scenes fountain --device cpu --max-side 400 --iters 1000 \\
        --refine-iters 300

Targets of issue 34 (one H100, 1000 px, 7000 iterations): ours >= pycolmap on every scene and
within 0.3 dB of the GT poses on Strecha; the refined gaussians.ply on fr1/rpy >= 24.5 dB.
LPIPS is not measured (it needs network weights that cannot be downloaded here).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# factory cameras in the format colmap_vggtgs/eval/calibration.py reads (OpenCV pixel convention)
TUM_FR3 = {"model": "PINHOLE", "width": 640, "height": 480, "params": [535.4, 539.2, 320.1, 247.6],
           "convention": "opencv"}
TUM_FR1 = {"model": "FULL_OPENCV", "width": 640, "height": 480,
           "params": [517.3, 516.5, 318.6, 255.3, 0.2624, -0.9531, -0.0054, 0.0026, 1.1633, 0.0, 0.0, 0.0],
           "convention": "opencv"}


def scene_spec(name: str, data: Path, rpy_frames: int) -> dict:
    """Input, ground truth and reconstruct arguments of a scene."""
    if name == "fountain":
        d = data / "strecha_fountain_p11"
        return {"input": d / "images", "gt": d / "cameras_gt.json", "gt_calib": None, "reconstruct": []}
    if name == "fr3_office":
        d = data / "tum_fr3_office_17"
        return {"input": d, "gt": d / "groundtruth.txt", "gt_calib": TUM_FR3, "reconstruct": []}
    if name == "fr1_rpy":
        d = data / "tum_fr1_rpy"
        return {"input": d, "gt": d / "groundtruth.txt", "gt_calib": TUM_FR1,
                "reconstruct": ["--max-frames", str(rpy_frames)]}
    raise SystemExit(f"unknown scene {name!r} (fountain, fr3_office, fr1_rpy)")


def cli(*args, log: Path) -> float:
    """Run ``colmap-vggtgs ARGS`` (this interpreter), output appended to ``log``; returns seconds."""
    cmd = [sys.executable, "-m", "colmap_vggtgs.cli.main", *map(str, args)]
    print("$ colmap-vggtgs " + " ".join(map(str, args)), flush=True)
    t0 = time.perf_counter()
    with open(log, "a") as fh:
        fh.write("$ " + " ".join(cmd) + "\n")
        fh.flush()
        r = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"command failed ({r.returncode}): see {log}")
    return time.perf_counter() - t0


def run_scene(name: str, args, work: Path) -> dict:
    spec = scene_spec(name, args.data, args.rpy_frames)
    out = Path(args.out[name]) if name in args.out else work / name
    log = work / f"{name}.log"
    res: dict = {"scene": name, "out": str(out), "log": str(log)}
    if name not in args.out:
        res["reconstruct_seconds"] = cli("reconstruct", spec["input"], out, "--overwrite", "--device", args.device,
                                         *spec["reconstruct"], "-q", log=log)
    gt_args = ["--gt", spec["gt"]]
    if spec["gt_calib"] is not None:
        calib = work / f"{name}_calibration.json"
        calib.write_text(json.dumps(spec["gt_calib"], indent=2))
        gt_args += ["--gt-calib", calib]
    common = ["--max-side", args.max_side, "--device", args.device, "--test-every", args.test_every,
              "--seed", args.seed, "-q"]
    res["nvs_seconds"] = cli("nvs", out, "--iters", args.iters, "--colmap", *gt_args, *common, log=log)
    res["nvs"] = json.loads((out / "nvs.json").read_text())
    if args.refine_iters >= 0:
        res["ply_seconds"] = cli("nvs", out, "--ply", "--refine-iters", args.refine_iters, *common, log=log)
        res["ply"] = json.loads((out / "nvs_ply.json").read_text())
    return res


def _f(v, fmt: str) -> str:
    return "-" if v is None else fmt.format(v)


def table(results: list[dict]) -> str:
    lines = [f"{'scene':<12}{'model':<20}{'PSNR':>8}{'SSIM':>8}{'common':>8}{'Gaussians':>11}{'train s':>9}  device"]
    for r in results:
        n = r["nvs"]
        rows = [("ours", n), ("pycolmap", n.get("colmap")), ("GT poses", n.get("gt"))]
        for label, m in rows:
            if m is None:
                continue
            lines.append(f"{r['scene']:<12}{label:<20}{_f(m['psnr'], '{:.2f}'):>8}{_f(m['ssim'], '{:.4f}'):>8}"
                         f"{_f(m.get('common_psnr'), '{:.2f}'):>8}{m['num_gaussians']:>11}"
                         f"{_f(m['train_seconds'], '{:.1f}'):>9}  {m['device']} ({m['renderer']}), "
                         f"{m['num_test_views']} test views")
        p = r.get("ply")
        if p:
            b = p["before"]
            lines.append(f"{r['scene']:<12}{'gaussians.ply':<20}{b['psnr']:>8.2f}{b['ssim']:>8.4f}{'':>8}"
                         f"{b['num_gaussians']:>11}{'':>9}  {p['device']}, {p['num_test_views']} test views")
            if "after" in p:
                a = p["after"]
                lines.append(f"{r['scene']:<12}{'gaussians_refined':<20}{a['psnr']:>8.2f}{a['ssim']:>8.4f}{'':>8}"
                             f"{a['num_gaussians']:>11}{p['train_seconds']:>9.1f}  {p['device']}, {p['iters']} its")
    dev = next((r["nvs"].get("device_name") for r in results), "")
    lines.append(f"device: {dev}; 'common': PSNR over the held-out views every model has (when they differ)")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=["fountain", "fr3_office", "fr1_rpy"])
    p.add_argument("--data", type=Path, default=next((d for d in (ROOT.parent / "shared" / "data", ROOT / "shared" / "data")
                                                      if d.is_dir()), ROOT.parent / "shared" / "data"),
                   help="the shared data folder (default ../shared/data, else ./shared/data)")
    p.add_argument("--work", type=Path, default=Path("/tmp/bench_nvs"), help="run folders and logs")
    p.add_argument("--out", action="append", default=[], metavar="SCENE=OUT",
                   help="use an existing run folder for a scene instead of reconstructing (repeatable)")
    p.add_argument("--iters", type=int, default=7000)
    p.add_argument("--max-side", type=int, default=1000)
    p.add_argument("--test-every", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--rpy-frames", type=int, default=200, help="frames of fr1/rpy used (from the first)")
    p.add_argument("--refine-iters", type=int, default=3000,
                   help="joint refinement of gaussians.ply (-1: skip the --ply measurement)")
    p.add_argument("--json", type=Path, help="results file (default WORK/bench_nvs.json)")
    args = p.parse_args(argv)
    args.out = dict(s.split("=", 1) for s in args.out)
    args.work.mkdir(parents=True, exist_ok=True)
    results = []
    for name in args.scenes:
        results.append(run_scene(name, args, args.work))
        print(table(results[-1:]), flush=True)
    text = table(results)
    print("\n" + text)
    path = args.json or args.work / "bench_nvs.json"
    path.write_text(json.dumps({"results": results, "table": text, "argv": sys.argv[1:]}, indent=2))
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
