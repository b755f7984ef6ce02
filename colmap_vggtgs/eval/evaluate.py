"""``colmap-vggtgs evaluate OUT --gt GT.tum [--gt-calib CALIB.json]``: the entry function.

Reads ``OUT/trajectory.tum`` (every frame) and ``OUT/keyframes.tum`` (when
present), the estimated calibration (``OUT/sparse/0`` or ``OUT/calibration.json``),
prints a table and writes ``OUT/metrics.json``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import EvaluationError, InputError
from ..io.atomic import atomic_write_json
from ..io.tum import read_tum
from .calibration import calibration_errors, read_calibration_json, read_estimated_camera
from .trajectory import ALIGNMENTS, evaluate_trajectory

logger = logging.getLogger(__name__)

GT_TIMESTAMPS = ("stamp", "index")


def _read_traj(path: Path, what: str):
    try:
        return read_tum(path)
    except InputError as e:
        raise EvaluationError(f"{what}: {e}") from e


def evaluate(out_dir, gt_path, gt_calib=None, gt_timestamps: str = "stamp", delta: int = 1,
             align: str = "sim3", max_dt: float = 0.02, write: bool = True, echo: bool = True) -> dict:
    """Evaluate a run folder against ground truth.

    ``gt_path``: TUM trajectory (camera-to-world). ``gt_timestamps``: "stamp"
    (associate by nearest timestamp within ``max_dt`` s) or "index" (the GT's
    row number is its timestamp, for runs whose frames are timestamped by
    index). ``gt_calib``: optional CALIB.json path (or a :class:`Camera`). ``delta``: RPE step in frames.
    ``align``: "sim3" (default, as ``evo_ape -as``), "se3" or "none".

    Returns the metrics dict (also written to ``OUT/metrics.json``): at least
    ate_rmse_m, scale, num_frames_matched, gt_extent_m, rpe_trans_m, rpe_rot_deg
    and, with ``gt_calib``, calib_proj_err_px, calib_ray_err_deg,
    calib_focal_rel_err; keyframe ATE under ``keyframes_*`` keys.
    """
    out_dir = Path(out_dir)
    if gt_timestamps not in GT_TIMESTAMPS:
        raise EvaluationError(f"--gt-timestamps must be stamp or index, got {gt_timestamps!r}")
    if align not in ALIGNMENTS:
        raise EvaluationError(f"alignment must be one of {', '.join(ALIGNMENTS)}, got {align!r}")
    if not out_dir.is_dir():
        raise EvaluationError(f"run folder {out_dir} does not exist")
    traj = out_dir / "trajectory.tum"
    if not traj.is_file():
        raise EvaluationError(f"{traj} not found: is {out_dir} a finished colmap-vggtgs run?")
    gt_path = Path(gt_path)
    if not gt_path.is_file():
        raise EvaluationError(f"ground-truth trajectory {gt_path} does not exist")
    gt_t, gt_T = _read_traj(gt_path, "ground truth")
    if gt_timestamps == "index":
        gt_t = np.arange(len(gt_t), dtype=np.float64)
    est_t, est_T = _read_traj(traj, "estimate")

    m = evaluate_trajectory(est_t, est_T, gt_t, gt_T, alignment=align, delta=delta, max_dt=max_dt)
    _check_alignment(m.gt_extent_m, m.scale, gt_path)
    metrics: dict = {"run": str(out_dir), "gt": str(gt_path), "gt_timestamps": gt_timestamps,
                     "num_frames_estimated": int(len(est_t)), "num_frames_gt": int(len(gt_t)), **m.to_dict()}

    kf = out_dir / "keyframes.tum"
    if kf.is_file():
        kt, kT = _read_traj(kf, "keyframes")
        try:
            mk = evaluate_trajectory(kt, kT, gt_t, gt_T, alignment=align, delta=1, max_dt=max_dt)
            metrics.update({"keyframes_ate_rmse_m": mk.ate_rmse_m, "keyframes_scale": mk.scale,
                            "keyframes_num_matched": mk.num_matched, "keyframes_rpe_trans_m": mk.rpe_trans_m,
                            "keyframes_rpe_rot_deg": mk.rpe_rot_deg})
        except EvaluationError as e:
            logger.warning("keyframe ATE skipped: %s", e)

    if gt_calib is not None:
        ref = gt_calib if isinstance(gt_calib, Camera) else _read_gt_calibration(Path(gt_calib))
        try:
            est_cam, where = read_estimated_camera(out_dir)
        except (ValueError, TypeError, KeyError, IndexError, RuntimeError, OSError) as e:
            raise EvaluationError(f"cannot read the estimated camera of {out_dir} ({e}): is its model damaged?") from e
        ce = calibration_errors(ref, est_cam)
        metrics.update(ce.to_dict())
        metrics["calib_estimate_source"] = where
        metrics["calib_gt"] = str(gt_calib)

    metrics["table"] = format_table(metrics)
    if echo:
        print(metrics["table"])
    if write:
        atomic_write_json(out_dir / "metrics.json", {k: v for k, v in metrics.items() if k != "table"})
        logger.info("metrics written to %s", out_dir / "metrics.json")
    return metrics


def _read_gt_calibration(path: Path) -> Camera:
    """The reference camera of ``--gt-calib``: EvaluationError for a file that is not one
    (not UTF-8 JSON, parameters that are not numbers)."""
    try:
        return read_calibration_json(path)
    except (ValueError, TypeError, KeyError, IndexError, OSError) as e:  # UnicodeDecodeError is a ValueError
        raise EvaluationError(f"calibration file {path} is not a valid calibration "
                              f"({type(e).__name__}: {e}); expected JSON "
                              '{"model", "width", "height", "params": [numbers], "convention"}') from e


def _check_alignment(gt_extent: float, scale: float, gt_path) -> None:
    """EvaluationError when the matched ground truth cannot fix an alignment: its positions all
    equal (no scale, no rotation: any estimate would score 0), or a scale that is no number."""
    if not np.isfinite(gt_extent) or gt_extent <= 1e-9:
        raise EvaluationError(f"the ground-truth positions in {gt_path} matched to the run are all the same "
                              "point: no alignment (and no ATE) is defined; check the file")
    if not np.isfinite(scale) or scale <= 0:
        raise EvaluationError(f"the alignment onto {gt_path} is degenerate (scale {scale}): the estimated "
                              "positions are all the same point")


def format_table(m: dict) -> str:
    """A plain-text table of the headline metrics."""
    rows = [
        ("ATE RMSE", f"{m['ate_rmse_m']:.4f} m", f"{m['alignment']} alignment, {m['num_frames_matched']} poses"),
        ("ATE mean / max", f"{m['ate_mean_m']:.4f} / {m['ate_max_m']:.4f} m", ""),
        ("scale (gt/est)", f"{m['scale']:.5g}", ""),
        ("GT extent", f"{m['gt_extent_m']:.3f} m", "largest side of the GT bounding box"),
        (f"RPE trans (d={m['rpe_delta']})", f"{m['rpe_trans_m']:.4f} m", f"RMSE over {m['num_rpe_pairs']} pairs"),
        (f"RPE rot (d={m['rpe_delta']})", f"{m['rpe_rot_deg']:.3f} deg", ""),
    ]
    if "keyframes_ate_rmse_m" in m:
        rows.append(("keyframe ATE RMSE", f"{m['keyframes_ate_rmse_m']:.4f} m",
                     f"{m['keyframes_num_matched']} keyframes"))
    if "calib_proj_err_px" in m:
        failed = max(m["calib_failed_proj"], m["calib_failed_ray"])
        note = f"41x31 grid at {m['calib_reference']['width']}x{m['calib_reference']['height']}"
        if failed:
            note += f", {failed} points outside the FoV excluded"
        rows += [("calib projection err", f"{m['calib_proj_err_px']:.3f} px", note),
                 ("calib ray err", f"{m['calib_ray_err_deg']:.4f} deg", ""),
                 ("calib focal rel err", f"{100 * m['calib_focal_rel_err']:.3f} %", "")]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = [f"{'metric':<{w0}}  {'value':>{w1}}  note", "-" * (w0 + w1 + 8)]
    lines += [f"{a:<{w0}}  {b:>{w1}}  {c}".rstrip() for a, b, c in rows]
    return "\n".join(lines)
