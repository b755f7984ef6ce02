"""Save and load a :class:`SubmapResult` (``OUT/submaps/NNN/``), so a run can resume.

Layout of one submap folder::

    result.json        index, frame indices, names, cameras (OpenCV convention), loss history,
                       timings, status, message, format version
    state.safetensors  cam_from_world [S,4,4] f64, exposure [S,2] f64, depth [S,H,W] f32 and the
                       Gaussian tensors (gaussians.means, ...), CPU

The folder is written next to its destination under a temporary name and renamed into place,
so an existing folder is always complete: a crash leaves either the old or the new state.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import torch

from ..camera import Camera
from ..errors import ExportError, InputError
from ..types import Gaussians, SubmapResult

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
RESULT_JSON = "result.json"
STATE_FILE = "state.safetensors"
_GAUSSIAN_PREFIX = "gaussians."


def submap_folder(out_dir: str | Path, index: int) -> Path:
    """``OUT/submaps/NNN`` for submap ``index``."""
    return Path(out_dir) / "submaps" / f"{index:03d}"


def save_submap(result: SubmapResult, folder: str | Path) -> Path:
    """Write ``result`` to ``folder`` atomically (replacing an existing one). Returns the folder."""
    from safetensors.torch import save_file

    folder = Path(folder)
    tmp = folder.parent / f".{folder.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
        tensors = {
            "cam_from_world": torch.as_tensor(np.asarray(result.cam_from_world, dtype=np.float64)),
            "exposure": torch.as_tensor(np.asarray(result.exposure, dtype=np.float64)),
            "depth": torch.as_tensor(np.asarray(result.depth, dtype=np.float32)),
        }
        for k, v in result.gaussians.state_dict().items():
            tensors[_GAUSSIAN_PREFIX + k] = v
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp / STATE_FILE))
        meta = {
            "format_version": FORMAT_VERSION,
            "index": int(result.index),
            "frame_indices": [int(i) for i in result.frame_indices],
            "names": list(result.names),
            "camera": result.camera.to_dict(),
            "prior_camera": result.prior_camera.to_dict(),
            "loss_history": [float(x) for x in result.loss_history],
            "timings": {k: float(v) for k, v in result.timings.items()},
            "status": result.status,
            "message": result.message,
        }
        (tmp / RESULT_JSON).write_text(json.dumps(meta, indent=1))
        old = None
        if folder.exists():
            old = folder.parent / f".{folder.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(folder, old)
        os.rename(tmp, folder)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ExportError(f"cannot write submap state to {folder}: {e.strerror or e}") from e
    logger.debug("saved submap %d to %s", result.index, folder)
    return folder


def load_submap(folder: str | Path) -> SubmapResult:
    """Read a folder written by :func:`save_submap` (tensors on the CPU)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    meta_path, state_path = folder / RESULT_JSON, folder / STATE_FILE
    if not meta_path.is_file() or not state_path.is_file():
        raise InputError(f"{folder} is not a saved submap (expected {RESULT_JSON} and {STATE_FILE}); "
                         "delete it to recompute the submap")
    try:
        meta = json.loads(meta_path.read_text())
        state = load_file(str(state_path))
    except (OSError, ValueError, SafetensorError) as e:
        raise InputError(f"saved submap {folder} is unreadable ({e}); delete it to recompute the submap") from e
    if meta.get("format_version") != FORMAT_VERSION:
        raise InputError(f"saved submap {folder} has format version {meta.get('format_version')}, "
                         f"expected {FORMAT_VERSION}; delete it to recompute the submap")
    g = {k[len(_GAUSSIAN_PREFIX):]: v for k, v in state.items() if k.startswith(_GAUSSIAN_PREFIX)}
    return SubmapResult(
        index=int(meta["index"]),
        frame_indices=[int(i) for i in meta["frame_indices"]],
        names=list(meta["names"]),
        cam_from_world=state["cam_from_world"].numpy(),
        camera=Camera.from_dict(meta["camera"]),
        gaussians=Gaussians.from_state_dict(g),
        exposure=state["exposure"].numpy(),
        depth=state["depth"].numpy(),
        prior_camera=Camera.from_dict(meta["prior_camera"]),
        loss_history=[float(x) for x in meta["loss_history"]],
        timings={k: float(v) for k, v in meta["timings"].items()},
        status=meta["status"],
        message=meta["message"],
    )
