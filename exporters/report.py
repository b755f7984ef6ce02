"""Run summary: the terminal table and ``OUT/report.html``.

``OUT/report.html`` is self-contained (matplotlib PNGs embedded as base64, inline CSS, no
scripts or external links), so it opens offline. Figures use matplotlib's object API on the
Agg canvas: no pyplot, no global backend switch.

The ``summary`` dict (what the pipeline produces; :func:`make_summary` builds it)
---------------------------------------------------------------------------------
Every key is optional unless marked *required*; missing parts are left out of the report.

``frames`` (int, *required*)
    number of input frames.
``keyframes`` (int, *required*)
    number of keyframes.
``submaps`` (int, *required*)
    number of submap windows.
``loops`` (dict)
    ``{"accepted": int, "rejected": int, "candidates": [{"query": int, "match": int,
    "accepted": bool, "loss": float | None, "log_scale": float | None, "reason": str}, ...]}``
    (submap indices; ``candidates`` optional).
``calibration`` (dict)
    the exported camera: ``{"model": "OPENCV" | "FULL_OPENCV", "width", "height", "fx", "fy",
    "cx", "cy", "k1", "k2", "k3", "p1", "p2"}`` (OpenCV pixel convention, working resolution
    unless ``width``/``height`` say otherwise).
``submap_calibrations`` (list)
    per submap ``{"index": int, "status": str, "prior": <camera dict>, "refined": <camera dict>}``
    (camera dicts as ``Camera.to_dict``).
``loss_curves`` (dict)
    ``{name: [float, ...]}``, e.g. ``{"submap 000": SubmapResult.loss_history, ...,
    "final calibration": [...]}``: loss per iteration.
``timings`` (dict)
    ``{stage: seconds}`` in pipeline order (e.g. read_frames, keyframes, frontend, ba, align,
    loops, pose_graph, tracking, export); ``total`` if given is shown, not plotted.
``degenerate`` (list)
    ``[{"submap": int | None, "frames": str, "status": "degenerate" | "failed", "message": str}]``
    windows reported degenerate (textureless, pure rotation, frontend failure).
``trajectory`` (dict)
    ``{"centers": [[x, y, z], ...] (world, every frame), "keyframe_indices": [...]}``; when
    absent the report reads ``OUT/trajectory.tum`` and ``OUT/keyframes.tum``.
``model`` (dict)
    ``ColmapModelInfo.to_dict()``: points3D, mean track length, reprojection error.
``input``, ``output``, ``device``, ``frontend``, ``preset`` (str)
    shown in the header.
``elapsed`` (float)
    wall time of the run in seconds.
``warnings`` (list of str)
    shown in a list.
"""

from __future__ import annotations

import base64
import html
import io
import logging
import os
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from colmap_vggtgs.io.atomic import atomic_write_text
from colmap_vggtgs.io.tum import read_tum

log = logging.getLogger(__name__)

CALIB_PLOT_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")


# ---------------------------------------------------------------------------
def make_summary(*, frames: int, keyframes: int, submaps: Sequence[Any] = (), loops_accepted: int = 0,
                 loops_rejected: int = 0, loop_candidates: Sequence[dict] = (), camera=None,
                 camera_model: str = "OPENCV", timings: Optional[dict] = None,
                 cam_from_world: Optional[np.ndarray] = None, keyframe_indices: Optional[Sequence[int]] = None,
                 model_info=None, extra_loss_curves: Optional[dict] = None, **header: Any) -> dict:
    """Build a ``summary`` dict (schema in the module docstring) from pipeline results.

    ``submaps``: SubmapResult-like objects (``index``, ``camera``, ``prior_camera``,
    ``loss_history``, ``status``, ``message``, ``names``); ``camera``: the exported Camera;
    ``cam_from_world`` [N, 4, 4] world poses of every frame; ``header``: input, output, device,
    frontend, preset, elapsed, warnings.
    """
    s: dict[str, Any] = {"frames": int(frames), "keyframes": int(keyframes), "submaps": len(submaps),
                         "loops": {"accepted": int(loops_accepted), "rejected": int(loops_rejected),
                                   "candidates": list(loop_candidates)}}
    if camera is not None:
        s["calibration"] = {"model": camera_model, **camera.to_dict()}
    subs, curves, degenerate = [], {}, []
    for sm in submaps:
        i = int(getattr(sm, "index", len(subs)))
        subs.append({"index": i, "status": getattr(sm, "status", "ok"),
                     "prior": sm.prior_camera.to_dict() if getattr(sm, "prior_camera", None) else None,
                     "refined": sm.camera.to_dict() if getattr(sm, "camera", None) else None})
        hist = list(getattr(sm, "loss_history", []) or [])
        if hist:
            curves[f"submap {i:03d}"] = [float(v) for v in hist]
        if getattr(sm, "status", "ok") != "ok":
            names = list(getattr(sm, "names", []) or [])
            degenerate.append({"submap": i, "frames": f"{names[0]}..{names[-1]}" if names else "",
                               "status": sm.status, "message": getattr(sm, "message", "")})
    s["submap_calibrations"] = subs
    curves.update(extra_loss_curves or {})
    s["loss_curves"] = curves
    s["degenerate"] = degenerate
    if timings:
        s["timings"] = {k: float(v) for k, v in timings.items()}
    if cam_from_world is not None:
        T = np.asarray(cam_from_world, dtype=np.float64)
        centers = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
        s["trajectory"] = {"centers": centers.tolist(),
                           "keyframe_indices": [int(i) for i in (keyframe_indices or [])]}
    if model_info is not None:
        s["model"] = model_info.to_dict() if hasattr(model_info, "to_dict") else dict(model_info)
    s.update(header)
    return s


# ---------------------------------------------------------------------------
def _fmt_s(v: float) -> str:
    return f"{v:.1f} s" if v < 120 else f"{v / 60:.1f} min"


def _calib_line(c: dict) -> str:
    return (f"{c.get('model', '')} {c.get('width', '?')}x{c.get('height', '?')}  fx {c['fx']:.2f}  fy {c['fy']:.2f}  "
            f"cx {c['cx']:.2f}  cy {c['cy']:.2f}  k1 {c['k1']:+.4f}  k2 {c['k2']:+.4f}  k3 {c.get('k3', 0.0):+.4f}  "
            f"p1 {c['p1']:+.5f}  p2 {c['p2']:+.5f}").strip()


def _rows(summary: dict) -> list[tuple[str, str]]:
    rows = [("frames", str(summary.get("frames", "?"))), ("keyframes", str(summary.get("keyframes", "?"))),
            ("submaps", str(summary.get("submaps", "?")))]
    loops = summary.get("loops") or {}
    rows.append(("loops accepted / rejected", f"{loops.get('accepted', 0)} / {loops.get('rejected', 0)}"))
    deg = summary.get("degenerate") or []
    rows.append(("degenerate windows", str(len(deg)) if not deg else
                 f"{len(deg)}: " + ", ".join(f"#{d.get('submap')} {d.get('status')}" for d in deg)))
    if summary.get("calibration"):
        rows.append(("calibration", _calib_line(summary["calibration"])))
    m = summary.get("model")
    if m:
        rows.append(("COLMAP model", f"{m.get('num_images', '?')} images, {m.get('num_points3D', '?')} points3D, "
                                     f"track {m.get('mean_track_length', 0):.1f}, "
                                     f"reprojection {m.get('mean_reprojection_error_px', 0):.3f} px"))
    t = summary.get("timings") or {}
    if t:
        parts = [f"{k} {_fmt_s(v)}" for k, v in t.items() if k != "total"]
        total = t.get("total", summary.get("elapsed", sum(v for k, v in t.items() if k != "total")))
        rows.append(("timings", ", ".join(parts)))
        rows.append(("total", _fmt_s(float(total))))
    elif summary.get("elapsed") is not None:
        rows.append(("total", _fmt_s(float(summary["elapsed"]))))
    return rows


def format_summary_table(summary: dict) -> str:
    """A plain-text table of the run summary for the terminal."""
    rows = _rows(summary)
    w = max(len(k) for k, _ in rows)
    head = "colmap-vggtgs summary" + (f"  ({summary['output']})" if summary.get("output") else "")
    lines = [head, "-" * len(head)]
    lines += [f"{k:<{w}}  {v}" for k, v in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------------------
def _figure(w: float = 6.4, h: float = 4.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png_b64(fig) -> str:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _trajectory(summary: dict, out_dir: Path) -> Optional[tuple[np.ndarray, np.ndarray]]:
    tr = summary.get("trajectory")
    if tr and tr.get("centers"):
        c = np.asarray(tr["centers"], dtype=np.float64)
        kf = np.asarray(tr.get("keyframe_indices") or [], dtype=np.int64)
        return c, c[kf] if len(kf) else np.zeros((0, 3))
    p = out_dir / "trajectory.tum"
    if not p.exists():
        return None
    try:
        _, T = read_tum(p)
        k = out_dir / "keyframes.tum"
        kf = read_tum(k)[1][:, :3, 3] if k.exists() else np.zeros((0, 3))
    except Exception as e:  # the report must not fail on a damaged trajectory file
        log.warning("report: cannot read trajectories: %s", e)
        return None
    return T[:, :3, 3], kf


def plot_trajectory(centers: np.ndarray, kf_centers: np.ndarray) -> str:
    """Top view (the plane of the two principal directions of the camera centres)."""
    fig = _figure(6.4, 5.0)
    ax = fig.add_subplot(111)
    mu = centers.mean(0)
    if len(centers) >= 3:
        _, _, Vt = np.linalg.svd(centers - mu, full_matrices=False)
    else:
        Vt = np.eye(3)
    P = lambda x: (x - mu) @ Vt[:2].T  # noqa: E731
    xy = P(centers)
    ax.plot(xy[:, 0], xy[:, 1], "-", color="0.5", lw=1, label=f"all frames ({len(centers)})")
    ax.plot(xy[:1, 0], xy[:1, 1], "o", color="green", ms=7, label="start")
    if len(kf_centers):
        k = P(kf_centers)
        ax.plot(k[:, 0], k[:, 1], "o", color="tab:red", ms=4, label=f"keyframes ({len(kf_centers)})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("principal direction 1 (world units)")
    ax.set_ylabel("principal direction 2")
    ax.set_title("trajectory, top view")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _png_b64(fig)


def plot_submap_calibration(subs: list[dict], exported: Optional[dict] = None) -> str:
    """fx, fy, cx, cy, k1, k2, p1, p2 per submap, prior against refined (and the exported value)."""
    fig = _figure(9.6, 5.4)
    idx = [s.get("index", i) for i, s in enumerate(subs)]
    for j, name in enumerate(CALIB_PLOT_NAMES):
        ax = fig.add_subplot(2, 4, j + 1)
        for key, style, label in (("prior", "s--", "prior"), ("refined", "o-", "refined")):
            vals = [s[key][name] if s.get(key) else np.nan for s in subs]
            ax.plot(idx, vals, style, ms=4, lw=1, label=label)
        if exported is not None and name in exported:
            ax.axhline(float(exported[name]), color="k", ls=":", lw=1, label="exported")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=7)
        if j >= 4:
            ax.set_xlabel("submap", fontsize=8)
    return _png_b64(fig)


def plot_loss_curves(curves: dict) -> str:
    fig = _figure(6.4, 4.0)
    ax = fig.add_subplot(111)
    positive = True
    for name, vals in curves.items():
        v = np.asarray(vals, dtype=np.float64)
        if len(v):
            ax.plot(np.arange(len(v)), v, lw=1, label=name)
            positive &= bool(np.all(v[np.isfinite(v)] > 0))
    if positive:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_title("bundle adjustment loss")
    if len(curves) <= 12:
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _png_b64(fig)


def plot_timings(timings: dict) -> str:
    items = [(k, float(v)) for k, v in timings.items() if k != "total"]
    fig = _figure(6.4, 0.45 * len(items) + 1.2)
    ax = fig.add_subplot(111)
    names = [k for k, _ in items]
    vals = [v for _, v in items]
    ax.barh(range(len(items)), vals, color="tab:blue")
    ax.set_yticks(range(len(items)), names)
    ax.invert_yaxis()
    ax.set_xlabel("seconds")
    ax.set_title("wall time per stage")
    for i, v in enumerate(vals):
        ax.text(v, i, f" {v:.1f}", va="center", fontsize=8)
    ax.grid(alpha=0.3, axis="x")
    return _png_b64(fig)


_CSS = """body{font-family:sans-serif;margin:2em;max-width:1000px;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left;
font-size:14px;vertical-align:top}th{background:#f3f3f3}img{max-width:100%;border:1px solid #eee}
h2{margin-top:1.6em;border-bottom:1px solid #ddd}code{background:#f6f6f6}"""


def report_figures(summary: dict, out_dir: str | os.PathLike = ".") -> dict[str, str]:
    """The report's figures as HTML fragments, {title: fragment}, in report order.

    They read only ``trajectory`` (or ``OUT/trajectory.tum``), ``submap_calibrations``,
    ``calibration``, ``loss_curves`` and ``timings``, so they can be drawn before the rest of
    the summary is known (the export draws them while COLMAP undistorts the images) and handed
    to :func:`render_report_html`.
    """
    out_dir = Path(out_dir)
    e = html.escape
    figs: dict[str, str] = {}

    def fig(title: str, fn, *args):
        try:
            figs[title] = f"<h2>{e(title)}</h2><img alt='{e(title)}' src='data:image/png;base64,{fn(*args)}'>"
        except Exception as ex:  # a broken figure must not lose the rest of the report
            log.warning("report: %s figure failed: %s", title, ex)
            figs[title] = f"<h2>{e(title)}</h2><p>figure unavailable: {e(str(ex))}</p>"

    tr = _trajectory(summary, out_dir)
    if tr is not None and len(tr[0]):
        fig("Trajectory", plot_trajectory, *tr)
    subs = _calibrated_submaps(summary)
    if subs:
        cal = summary.get("calibration")
        ref = subs[0].get("refined") or subs[0].get("prior")
        same_size = cal and ref and (cal.get("width"), cal.get("height")) == (ref.get("width"), ref.get("height"))
        fig("Calibration per submap", plot_submap_calibration, subs, cal if same_size else None)
    curves = {k: v for k, v in (summary.get("loss_curves") or {}).items() if v}
    if curves:
        fig("Loss curves", plot_loss_curves, curves)
    if summary.get("timings"):
        fig("Timings", plot_timings, summary["timings"])
    return figs


def _calibrated_submaps(summary: dict) -> list[dict]:
    return [s for s in summary.get("submap_calibrations") or [] if s.get("prior") or s.get("refined")]


def render_report_html(summary: dict, out_dir: str | os.PathLike = ".", figures: Optional[dict] = None) -> str:
    """The report as one HTML string (figures embedded; ``figures`` from :func:`report_figures`
    if already drawn)."""
    out_dir = Path(out_dir)
    e = html.escape
    if figures is None:
        figures = report_figures(summary, out_dir)
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>colmap-vggtgs report</title>"
             f"<style>{_CSS}</style></head><body><h1>colmap-vggtgs report</h1>"]
    head = [(k, summary[k]) for k in ("input", "output", "device", "frontend", "preset") if summary.get(k)]
    if head:
        parts.append("<p>" + "<br>".join(f"<b>{e(k)}</b>: <code>{e(str(v))}</code>" for k, v in head) + "</p>")
    parts.append("<h2>Summary</h2><table>" + "".join(
        f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in _rows(summary)) + "</table>")

    if "Trajectory" in figures:
        parts.append(figures["Trajectory"])
    subs = _calibrated_submaps(summary)
    if "Calibration per submap" in figures:
        parts.append(figures["Calibration per submap"])
    if subs:
        rows = "".join(
            f"<tr><td>{s.get('index')}</td><td>{e(str(s.get('status', 'ok')))}</td>"
            + "".join(f"<td>{s['refined'][n]:.4g}</td>" if s.get("refined") else "<td>-</td>" for n in CALIB_PLOT_NAMES)
            + "</tr>" for s in subs)
        parts.append("<table><tr><th>submap</th><th>status</th>" + "".join(f"<th>{n}</th>" for n in CALIB_PLOT_NAMES)
                     + f"</tr>{rows}</table>")
    for title in ("Loss curves", "Timings"):
        if title in figures:
            parts.append(figures[title])
    loops = summary.get("loops") or {}
    if loops.get("candidates"):
        parts.append("<h2>Loop candidates</h2><table><tr><th>query</th><th>match</th><th>accepted</th>"
                     "<th>GNA loss</th><th>log scale</th><th>reason</th></tr>")
        for c in loops["candidates"]:
            f = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
            parts.append(f"<tr><td>{c.get('query')}</td><td>{c.get('match')}</td><td>{c.get('accepted')}</td>"
                         f"<td>{f(c.get('loss'))}</td><td>{f(c.get('log_scale'))}</td>"
                         f"<td>{e(str(c.get('reason', '')))}</td></tr>")
        parts.append("</table>")
    deg = summary.get("degenerate") or []
    if deg:
        parts.append("<h2>Degenerate windows</h2><table><tr><th>submap</th><th>frames</th><th>status</th>"
                     "<th>message</th></tr>" + "".join(
                         f"<tr><td>{d.get('submap')}</td><td>{e(str(d.get('frames', '')))}</td>"
                         f"<td>{e(str(d.get('status', '')))}</td><td>{e(str(d.get('message', '')))}</td></tr>"
                         for d in deg) + "</table>")
    if summary.get("warnings"):
        parts.append("<h2>Warnings</h2><ul>" + "".join(f"<li>{e(str(w))}</li>" for w in summary["warnings"]) + "</ul>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(out_dir: str | os.PathLike, summary: dict, figures: Optional[dict] = None) -> Path:
    """Write ``OUT/report.html`` atomically (schema of ``summary`` in the module docstring;
    ``figures`` from :func:`report_figures` if already drawn)."""
    out_dir = Path(out_dir)
    return atomic_write_text(out_dir / "report.html", render_report_html(summary, out_dir, figures))
