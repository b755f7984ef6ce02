#!/usr/bin/env python
"""End-to-end benchmark: the default command on real data, next to pycolmap's own SfM of the same
images measured in the same run, on the same machine.

For each data set it runs ``colmap-vggtgs reconstruct`` (through
:func:`colmap_vggtgs.pipeline.reconstruct`, the CLI's code path, default settings unless
``--preset``/``--set``), then pycolmap's incremental SfM on the same images at their input
resolution with one shared camera (``--baseline-models``: COLMAP camera models; OPENCV is what
the issues compare against, SIMPLE_RADIAL is COLMAP's own default), and scores both against the
ground truth:

* ATE: RMSE of the camera centres after a Sim(3) alignment (as ``evo_ape -as``), over every
  image with a pose (ours: every frame of ``trajectory.tum``; pycolmap: its registered images)
  and, for ours, over the keyframes;
* registered images, points3D;
* the camera against the reference one: relative focal error and the projection error over a
  41 x 31 grid (:func:`colmap_vggtgs.eval.calibration.calibration_errors`);
* wall time and the device.

Data sets (``--data``, repeatable; names or folders): ``fountain`` and ``herzjesu`` (Strecha,
``cameras_gt.json``), ``temple`` (Middlebury ring, ``templeR_par.txt``), ``fr3`` (TUM fr3
office, 17 frames, factory PINHOLE camera), ``fr1`` (TUM fr1/rpy, 723 frames, factory OPENCV
camera; ``--frames 300`` for its first 300). Default: fountain herzjesu temple fr3.

``--write-docs docs/benchmarks.md`` replaces this run's rows in that page's table (one row per
data set, preset and device; rows of other devices or data are kept).

Examples::

    python examples/benchmark.py                                   # the photo sets and fr3, CPU
    python examples/benchmark.py --data fr1 --frames 300 --write-docs docs/benchmarks.md
    python examples/benchmark.py --data fr1 --device cuda          # on the GPU machine
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("COLMAP_VGGTGS_DATA", ROOT.parent / "shared" / "data"))  # or --data-root

log = logging.getLogger("benchmark")


@dataclass
class DataSet:
    name: str
    images: Path  # what the user passes to reconstruct
    gt: Path  # ground-truth poses (Strecha JSON, Middlebury par, TUM trajectory)
    camera: Optional[object] = None  # reference Camera, None: from the GT file


def data_sets(root: Path = DATA) -> dict[str, DataSet]:
    from colmap_vggtgs.camera import Camera
    from colmap_vggtgs.io.tum import TUM_FR1_FACTORY

    d = Path(root)
    fr3 = Camera(640, 480, 535.4, 539.2, 320.1, 247.6)  # TUM fr3: pre-rectified (data README)
    return {
        "fountain": DataSet("fountain", d / "strecha_fountain_p11" / "images",
                            d / "strecha_fountain_p11" / "cameras_gt.json"),
        "herzjesu": DataSet("herzjesu", d / "strecha_herz_jesus_p8" / "images",
                            d / "strecha_herz_jesus_p8" / "cameras_gt.json"),
        "temple": DataSet("temple", d / "middlebury_templering", d / "middlebury_templering" / "templeR_par.txt"),
        "fr3": DataSet("fr3", d / "tum_fr3_office_17", d / "tum_fr3_office_17" / "groundtruth.txt", fr3),
        "fr1": DataSet("fr1", d / "tum_fr1_rpy", d / "tum_fr1_rpy" / "groundtruth.txt", TUM_FR1_FACTORY),
    }


def device_name(device: str) -> str:
    import torch

    if device.startswith("cuda") or (device == "auto" and torch.cuda.is_available()):
        return f"{torch.cuda.get_device_name(0)} ({os.cpu_count()} CPU cores)"
    cpu = platform.processor() or "CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu} ({os.cpu_count()} cores)"


def first_frames(ds: DataSet, n: Optional[int], work: Path) -> Path:
    """The data set's input, or a TUM-style copy (links) of its first ``n`` frames."""
    if n is None:
        return ds.images
    rgb_txt = ds.images / "rgb.txt"
    sub = work / f"{ds.name}_first{n}"
    if sub.exists():
        shutil.rmtree(sub)
    (sub / "rgb").mkdir(parents=True)
    if rgb_txt.is_file():
        rows = [ln for ln in rgb_txt.read_text().splitlines() if ln.strip() and not ln.startswith("#")][:n]
        for ln in rows:
            rel = ln.split()[1]
            os.symlink((ds.images / rel).resolve(), sub / rel)
        (sub / "rgb.txt").write_text("\n".join(rows) + "\n")
        return sub
    names = sorted(p.name for p in ds.images.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))[:n]
    for nm in names:
        os.symlink((ds.images / nm).resolve(), sub / "rgb" / nm)
    return sub / "rgb"


# -- scoring ---------------------------------------------------------------------------------
def gt_poses(ds: DataSet, name_stamps: dict[str, float]) -> tuple[dict[str, np.ndarray], object]:
    """({image name: GT cam_from_world}, reference camera) for the names of a model."""
    from colmap_vggtgs.eval.photo_gt import is_photo_gt, read_photo_gt
    from colmap_vggtgs.eval.compare import load_gt_poses

    if is_photo_gt(ds.gt):
        gt = read_photo_gt(ds.gt)
        return {n: gt.pose(n) for n in gt.matched(name_stamps)}, (ds.camera or gt.shared_camera())
    return load_gt_poses(ds.gt, name_stamps), ds.camera


def score(poses: dict[str, np.ndarray], camera, ds: DataSet, name_stamps: dict[str, float],
          keyframes: Optional[set] = None) -> dict:
    """ATE (all posed images, keyframes), focal and calibration error of one model."""
    from colmap_vggtgs.eval.calibration import calibration_errors
    from colmap_vggtgs.eval.trajectory import ate
    from colmap_vggtgs.geometry import se3_inverse

    ref, ref_cam = gt_poses(ds, name_stamps)
    names = [n for n in poses if n in ref]
    out: dict = {"posed": len(poses), "gt_matched": len(names)}
    if len(names) >= 3:
        est = np.stack([se3_inverse(poses[n]) for n in names])
        gt = np.stack([se3_inverse(ref[n]) for n in names])
        out["ate_m"] = ate(est, gt)[0]
        if keyframes:
            kf = [k for k, n in enumerate(names) if n in keyframes]
            if len(kf) >= 3:
                out["ate_keyframes_m"] = ate(est[kf], gt[kf])[0]
    if camera is not None and ref_cam is not None:
        ce = calibration_errors(ref_cam, camera)
        out["focal_err_pct"] = 100 * ce.focal_rel_err
        out["calib_err_px"] = ce.proj_err_px
    return out


def model_poses(rec):
    from colmap_vggtgs.eval.epipolar import model_poses_and_camera

    return model_poses_and_camera(rec)


def input_stamps(images: Path) -> dict[str, float]:
    """Frame name -> timestamp as the run reads them (TUM rgb.txt, else the file order)."""
    from colmap_vggtgs.config import InputSettings
    from colmap_vggtgs.io import read_frames

    src = read_frames(images, InputSettings(max_size=64))
    return {f.name: f.timestamp for f in src.frames}


# -- runs ------------------------------------------------------------------------------------
def sampson(rec_dir: Path, matches) -> dict:
    """The GT-free check of a model: independent SIFT matches' Sampson distances (px)."""
    import pycolmap

    from colmap_vggtgs.eval.epipolar import epipolar_check

    return epipolar_check(pycolmap.Reconstruction(str(rec_dir)), None, matches=matches)


def run_ours(images: Path, out: Path, args) -> dict:
    import pycolmap

    from colmap_vggtgs.config import Settings, parse_set_items
    from colmap_vggtgs.pipeline import reconstruct

    overrides: dict = {"device": args.device}
    if args.frontend != "auto":
        overrides["frontend"] = {"kind": args.frontend}
    for section, values in parse_set_items(args.set).items():
        overrides.setdefault(section, {}).update(values)
    settings = Settings.from_preset(args.preset).merged(overrides)
    user_keys = {(sec, k) for sec, v in overrides.items() if isinstance(v, dict) for k in v}
    t0 = time.perf_counter()
    result = reconstruct(images, out, settings, overwrite=True, progress=False, user_keys=user_keys)
    wall = time.perf_counter() - t0
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    poses, cam = model_poses(rec)
    summ = result.summary
    from colmap_vggtgs.eval.epipolar import match_sequence

    matches = match_sequence(out / "images", sorted(input_stamps(images)))
    return {"wall_s": wall, "poses": poses, "camera": cam, "points3D": int(rec.num_points3D()),
            "keyframes": keyframe_names(out, input_stamps(images)), "summary": summ,
            "timings": summ.get("timings", {}), "matches": matches,
            "sampson": sampson(out / "sparse" / "0", matches)}


def keyframe_names(out: Path, stamps: dict[str, float]) -> set[str]:
    """The frames of ``OUT/keyframes.tum`` (by timestamp)."""
    from colmap_vggtgs.io.tum import read_tum

    path = out / "keyframes.tum"
    if not path.is_file():
        return set()
    t, _ = read_tum(path)
    names = list(stamps)
    st = np.array([stamps[n] for n in names])
    return {names[int(np.argmin(np.abs(st - x)))] for x in t}


def run_pycolmap(images: Path, names: list[str], work: Path, model: str, matches=None) -> dict:
    from colmap_vggtgs.eval.compare import run_colmap_sfm

    t0 = time.perf_counter()
    rec, timings, matcher = run_colmap_sfm(images, names, work, camera_model=model)
    wall = time.perf_counter() - t0
    if rec is None:
        return {"wall_s": wall, "poses": {}, "camera": None, "points3D": 0, "matcher": matcher, "sampson": {}}
    poses, cam = model_poses(rec)
    from colmap_vggtgs.eval.epipolar import epipolar_check

    check = epipolar_check(rec, None, matches=matches) if matches is not None else {}
    return {"wall_s": wall, "poses": poses, "camera": cam, "points3D": int(rec.num_points3D()), "matcher": matcher,
            "sampson": check}


def fmt(v, f="{:.4f}") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f.format(v)


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"


DOC_HEADER = ("| data | frames | device | command | ours: ATE all / keyframes (m) | ours: focal err, calib err "
              "| ours: points3D | ours: Sampson median, within 1 px | ours: time | pycolmap: model, registered, ATE (m) "
              "| pycolmap: focal err, calib err | pycolmap: points3D | pycolmap: Sampson median, within 1 px "
              "| pycolmap: time | date, commit |")


def _sampson_cell(sp: dict) -> str:
    if not sp or not sp.get("matches"):
        return "-"
    return f"{sp['median_px']:.3f} px, {100 * sp['within_1px']:.1f} %"


def doc_rows(results: list[dict]) -> list[tuple[str, str]]:
    """(key, markdown row) per data set and baseline model: the key (data, preset, device) names
    the row that a later run replaces."""
    rows = []
    for r in results:
        o = r["ours"]
        for b in r["baselines"]:
            key = f"{r['data']}|{r['command']}|{r['device']}|{b['model']}"
            rows.append((key, "| " + " | ".join([
                r["data"], str(r["frames"]), r["device"], f"`{r['command']}`",
                f"{fmt(o.get('ate_m'))} / {fmt(o.get('ate_keyframes_m'))}",
                f"{fmt(o.get('focal_err_pct'), '{:.3f}')} %, {fmt(o.get('calib_err_px'), '{:.2f}')} px",
                str(o["points3D"]), _sampson_cell(o.get("sampson")), f"{o['wall_s']:.0f} s",
                f"{b['model']}, {b['posed']}/{r['frames']}, {fmt(b.get('ate_m'))}",
                f"{fmt(b.get('focal_err_pct'), '{:.3f}')} %, {fmt(b.get('calib_err_px'), '{:.2f}')} px",
                str(b["points3D"]), _sampson_cell(b.get("sampson")), f"{b['wall_s']:.0f} s",
                f"{r['date']}, {r['commit']}"]) + " |"))
    return rows


def write_docs(path: Path, results: list[dict]) -> None:
    """Replace this run's rows in the table of ``path`` (created with a header if missing)."""
    begin, end = "<!-- benchmark:begin -->", "<!-- benchmark:end -->"
    text = path.read_text() if path.exists() else ""
    if begin not in text:
        text = (text.rstrip() + "\n\n" if text else "# Benchmarks\n\n") + f"{begin}\n{end}\n"
    head, rest = text.split(begin, 1)
    table, tail = rest.split(end, 1)
    lines = [ln for ln in table.strip().splitlines() if ln.strip()]
    sep = "|" + "---|" * (DOC_HEADER.count(" | ") + 1)
    body = lines[2:] if len(lines) >= 2 else []
    new = dict(doc_rows(results))

    def key(row: str) -> str:
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        model = cells[9].split(",")[0].strip() if len(cells) > 9 else ""
        return f"{cells[0]}|{cells[3].strip('`')}|{cells[2]}|{model}"

    rows = [new.pop(key(ln), ln) for ln in body]  # a row measured again is replaced where it stands
    out = [DOC_HEADER, sep] + rows + list(new.values())
    path.write_text(head + begin + "\n" + "\n".join(out) + "\n" + end + tail)


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", action="append", default=None,
                    help="data set name (fountain, herzjesu, temple, fr3, fr1) or image folder; repeatable")
    ap.add_argument("--gt", type=Path, help="ground truth for a --data folder (Strecha JSON, Middlebury par, TUM)")
    ap.add_argument("--data-root", type=Path, default=DATA, help="where the named data sets are (../shared/data)")
    ap.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--frontend", default="auto", choices=("auto", "colmap", "vggt"))
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--baseline-models", default="OPENCV",
                    help="comma-separated COLMAP camera models of the pycolmap baseline ('' for none)")
    ap.add_argument("--write-docs", type=Path, help="replace this run's rows in this markdown page")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    logging.getLogger("colmap_vggtgs").setLevel(logging.INFO if args.verbose else logging.WARNING)

    known = data_sets(args.data_root)
    chosen = []
    for d in args.data or ["fountain", "herzjesu", "temple", "fr3"]:
        if d in known:
            chosen.append(known[d])
        else:
            if args.gt is None:
                sys.exit(f"error: --data {d} is not a known data set; pass its ground truth with --gt")
            chosen.append(DataSet(Path(d).name, Path(d), args.gt))
    missing = [ds.name for ds in chosen if not ds.images.exists()]
    if missing:
        sys.exit(f"error: data not found for {', '.join(missing)} (expected under {args.data_root})")
    work = args.out or Path(tempfile.mkdtemp(prefix="cvgs_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    dev = device_name(args.device)
    models = [m for m in args.baseline_models.split(",") if m]
    command = "colmap-vggtgs reconstruct IMAGES OUT" + ("" if args.preset == "default" else f" --preset {args.preset}") \
        + "".join(f" --set {s}" for s in args.set) + (f" (first {args.frames} frames)" if args.frames else "")
    results = []
    for ds in chosen:
        images = first_frames(ds, args.frames, work)
        stamps = input_stamps(images)
        print(f"== {ds.name}: {len(stamps)} frames from {images} on {dev}", flush=True)
        ours = run_ours(images, work / f"{ds.name}_ours", args)
        o = {**score(ours["poses"], ours["camera"], ds, stamps, ours["keyframes"]), "wall_s": ours["wall_s"],
             "points3D": ours["points3D"], "sampson": ours["sampson"]}
        r = {"data": ds.name, "frames": len(stamps), "device": dev, "command": command, "ours": o,
             "baselines": [], "date": datetime.date.today().isoformat(), "commit": git_commit(),
             "input_kind": ours["summary"].get("input_kind")}
        print(f"   ours: {fmt(o.get('ate_m'))} m ATE over {o['gt_matched']} posed, keyframes "
              f"{fmt(o.get('ate_keyframes_m'))} m, focal {fmt(o.get('focal_err_pct'), '{:.3f}')} %, calib "
              f"{fmt(o.get('calib_err_px'), '{:.2f}')} px, {o['points3D']} points3D, {o['wall_s']:.1f} s", flush=True)
        sp = o["sampson"]
        print(f"   ours, GT-free: independent SIFT matches (each frame with its next 3, {sp.get('matches', 0)}): "
              f"Sampson median {fmt(sp.get('median_px'), '{:.3f}')} px, {fmt(100 * sp.get('within_1px', float('nan')), '{:.1f}')} % "
              f"within 1 px", flush=True)
        stages = {k: v for k, v in (ours["timings"] or {}).items() if not k.endswith("_task_total") and k != "total"}
        print("   stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items()), flush=True)
        for m in models:
            b = run_pycolmap(images, list(stamps), work / f"{ds.name}_pycolmap_{m}", m, ours["matches"])
            sb = {**score(b["poses"], b["camera"], ds, stamps), "wall_s": b["wall_s"], "points3D": b["points3D"],
                  "model": m, "posed": len(b["poses"]), "sampson": b["sampson"]}
            r["baselines"].append(sb)
            print(f"   pycolmap {m}: {fmt(sb.get('ate_m'))} m ATE over {sb['posed']}/{len(stamps)} registered, "
                  f"focal {fmt(sb.get('focal_err_pct'), '{:.3f}')} %, calib {fmt(sb.get('calib_err_px'), '{:.2f}')} px, "
                  f"{sb['points3D']} points3D, {sb['wall_s']:.1f} s; Sampson median "
                  f"{fmt(sb['sampson'].get('median_px'), '{:.3f}')} px, "
                  f"{fmt(100 * sb['sampson'].get('within_1px', float('nan')), '{:.1f}')} % within 1 px", flush=True)
        results.append(r)
    print()
    print(f"device: {dev}; command: {command}")
    print(f"{'data':<10}{'frames':>7} | {'ours ATE':>9}{'kf ATE':>9}{'focal%':>8}{'calib px':>9}{'pts':>7}{'s':>6} |"
          f" {'pycolmap':<14}{'reg':>5}{'ATE':>9}{'focal%':>8}{'calib px':>9}{'pts':>7}{'s':>6}")
    for r in results:
        o = r["ours"]
        for k, b in enumerate(r["baselines"] or [{}]):
            left = (f"{r['data']:<10}{r['frames']:>7} | {fmt(o.get('ate_m')):>9}{fmt(o.get('ate_keyframes_m')):>9}"
                    f"{fmt(o.get('focal_err_pct'), '{:.3f}'):>8}{fmt(o.get('calib_err_px'), '{:.2f}'):>9}"
                    f"{o['points3D']:>7}{o['wall_s']:>6.0f}") if k == 0 else " " * 65
            right = "" if not b else (f" {b['model']:<14}{b['posed']:>5}{fmt(b.get('ate_m')):>9}"
                                      f"{fmt(b.get('focal_err_pct'), '{:.3f}'):>8}{fmt(b.get('calib_err_px'), '{:.2f}'):>9}"
                                      f"{b['points3D']:>7}{b['wall_s']:>6.0f}")
            print(left + " |" + right)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=str))
    if args.write_docs:
        write_docs(args.write_docs, results)
        print(f"rows replaced in {args.write_docs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
