"""The run folder: layout, refusal to clobber, resume state, atomic completion.

Layout (see README "Run folder")::

    OUT/
      run.json            state of the run; "complete": true only once everything is written
      config.yaml         resolved settings
      run.log             full log
      keyframes.json      selected keyframes and windows (resume)
      submaps/NNN/        per-submap BA state (resume restarts from here)
      sparse/0/           COLMAP model             |
      gaussians.ply       merged 3DGS              |  written to OUT/.staging first,
      undistorted/        PINHOLE dataset          |  moved into place at the end
      trajectory.tum, keyframes.tum, calibration.json, report.html
      images/             links (or copies) of the input frames
      COMPLETE            written last
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

from .errors import InputError

log = logging.getLogger(__name__)

COMPLETE = "COMPLETE"
RUN_JSON = "run.json"
# Everything a run may create; --overwrite removes exactly these, nothing else.
RUN_ENTRIES = ("run.json", "config.yaml", "run.log", "keyframes.json", "submaps", "sparse", "gaussians.ply",
               "gaussians_submaps", "undistorted", "trajectory.tum", "keyframes.tum", "calibration.json",
               "report.html", "metrics.json", "compare.json", "compare_colmap", "images", "COMPLETE",
               ".staging", "summary.json")


def is_run_folder(out: Path) -> bool:
    return (out / RUN_JSON).exists() or (out / COMPLETE).exists() or (out / "submaps").is_dir()


def prepare(out: Path, input_path: Path, *, overwrite: bool, resume: bool) -> dict[str, Any]:
    """Create or reopen OUT. Returns the previous run.json state when resuming."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {out} exists and is not a folder")
    state: dict[str, Any] = {}
    if out.is_dir() and any(out.iterdir()):
        if resume:
            if not is_run_folder(out):
                raise InputError(f"--resume: {out} holds no colmap-vggtgs run to resume")
            try:
                state = json.loads((out / RUN_JSON).read_text())
            except (OSError, ValueError):
                state = {}
            prev = state.get("input")
            if prev and Path(prev).resolve() != Path(input_path).resolve():
                raise InputError(f"--resume: {out} was made from {prev}, not {input_path}; "
                                 "use another output folder or --overwrite")
            if (out / COMPLETE).exists():
                log.info("the run in %s was complete; re-exporting from its saved state", out)
                (out / COMPLETE).unlink()
        elif overwrite:
            if not is_run_folder(out):
                raise InputError(f"{out} is not empty and holds no colmap-vggtgs run; "
                                 "refusing to overwrite it (choose an empty or new folder)")
            for name in RUN_ENTRIES:
                p = out / name
                if p.is_symlink() or p.is_file():
                    p.unlink()
                elif p.is_dir():
                    shutil.rmtree(p)
        else:
            what = "a colmap-vggtgs run" if is_run_folder(out) else "other files"
            raise InputError(f"output folder {out} already holds {what}; "
                             "pass --overwrite to replace it or --resume to continue it")
    elif resume:
        log.info("--resume: %s holds no run yet; starting a new one", out)
    out.mkdir(parents=True, exist_ok=True)
    staging = out / ".staging"
    if staging.exists():
        shutil.rmtree(staging)
    return state


def write_json_atomic(path: Path, data: Any) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default))
    os.replace(tmp, path)


def write_text_atomic(path: Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def update_state(out: Path, **fields: Any) -> dict[str, Any]:
    p = Path(out) / RUN_JSON
    try:
        state = json.loads(p.read_text())
    except (OSError, ValueError):
        state = {}
    state.update(fields)
    state["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    write_json_atomic(p, state)
    return state


def publish(staging: Path, out: Path) -> None:
    """Move every entry of the staging folder into OUT, replacing older ones."""
    for entry in sorted(Path(staging).iterdir()):
        dst = Path(out) / entry.name
        if dst.is_symlink() or dst.is_file():
            dst.unlink()
        elif dst.is_dir():
            shutil.rmtree(dst)
        os.replace(entry, dst)
    shutil.rmtree(staging, ignore_errors=True)


def mark_complete(out: Path) -> None:
    update_state(out, complete=True, stage="complete")
    write_text_atomic(Path(out) / COMPLETE, time.strftime("%Y-%m-%dT%H:%M:%S\n"))


def _json_default(o):
    import numpy as np

    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
