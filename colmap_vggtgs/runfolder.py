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
import shutil
import time
from pathlib import Path
from typing import Any, Optional

from .errors import InputError
from .io.atomic import atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

COMPLETE = "COMPLETE"
RUN_JSON = "run.json"
# Everything a run may create; --overwrite removes exactly these, nothing else.
RUN_ENTRIES = ("run.json", "config.yaml", "run.log", "keyframes.json", "submaps", "sparse", "gaussians.ply",
               "gaussians_submaps", "undistorted", "trajectory.tum", "keyframes.tum", "calibration.json",
               "report.html", "metrics.json", "compare.json", "compare_colmap", "images", "COMPLETE",
               ".staging", "summary.json", "sfm")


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


def write_config(out: Path, settings_yaml: str) -> None:
    """``OUT/config.yaml``: the resolved settings of the run."""
    atomic_write_text(Path(out) / "config.yaml", settings_yaml)


def load_json(path: Path) -> Optional[Any]:
    """The JSON content of ``path``, or None when it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def load_keyframes(out: Path, num_frames: int) -> Optional[dict[str, Any]]:
    """``OUT/keyframes.json`` (``keyframes``, ``windows``) when it was written for ``num_frames`` frames."""
    state = load_json(Path(out) / "keyframes.json")
    if not state or state.get("num_frames") != num_frames:
        return None
    return state


def write_keyframes(out: Path, num_frames: int, keyframes: list[int], windows: list[list[int]]) -> None:
    """``OUT/keyframes.json``: the selected keyframes and windows, for ``--resume``."""
    atomic_write_json(Path(out) / "keyframes.json", {"num_frames": num_frames, "keyframes": keyframes,
                                                     "windows": windows})


def every_submap_saved(out: Path, num_frames: int) -> bool:
    """Whether every window of ``OUT/keyframes.json`` has its ``OUT/submaps/NNN`` (a resumed
    run with no bundle adjustment left to run: a re-export)."""
    state = load_keyframes(out, num_frames)
    if state is None:
        return False
    return all((Path(out) / "submaps" / f"{wi:03d}").is_dir() for wi in range(len(state.get("windows", []))))


def update_state(out: Path, **fields: Any) -> dict[str, Any]:
    p = Path(out) / RUN_JSON
    try:
        state = json.loads(p.read_text())
    except (OSError, ValueError):
        state = {}
    state.update(fields)
    state["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    atomic_write_json(p, state)
    return state


def mark_complete(out: Path) -> None:
    update_state(out, complete=True, stage="complete")
    atomic_write_text(Path(out) / COMPLETE, time.strftime("%Y-%m-%dT%H:%M:%S\n"))
