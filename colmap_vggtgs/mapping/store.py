"""Save and load a :class:`SubmapResult` (``OUT/submaps/NNN/``), so a run can resume.

Layout of one submap folder::

    result.json        index, frame indices, names, cameras (OpenCV convention), loss history,
                       timings, status, message, format version
    state.safetensors  cam_from_world [S,4,4] f64, exposure [S,2] f64, depth [S,H,W] f32 and the
                       Gaussian tensors (gaussians.means, ...), CPU

The folder is written next to its destination under a temporary name and renamed into place,
so an existing folder is always complete: a crash leaves either the old or the new state.

The driver holds each finished submap as a :class:`StoredSubmap`: a ``SubmapResult`` whose
Gaussians and rendered depth stay on disk and are read back on access through a small LRU
(:class:`SubmapCache`), so a long input does not keep every submap's map resident.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import threading
import uuid
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from ..camera import Camera
from ..errors import InputError
from ..types import Gaussians, SubmapResult

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
RESULT_JSON = "result.json"
STATE_FILE = "state.safetensors"
_GAUSSIAN_PREFIX = "gaussians."
CACHE_SIZE = 4  # submaps whose Gaussians and depth the driver keeps in memory at once
HEAVY_FIELDS = ("gaussians", "depth")  # SubmapResult fields that a StoredSubmap leaves on disk


def submap_folder(out_dir: str | Path, index: int) -> Path:
    """``OUT/submaps/NNN`` for submap ``index``."""
    return Path(out_dir) / "submaps" / f"{index:03d}"


def save_submap(result: SubmapResult, folder: str | Path) -> Path:
    """Write ``result`` to ``folder`` atomically (replacing an existing one). Returns the folder."""
    from safetensors import SafetensorError
    from safetensors.torch import save_file

    from ..io.atomic import write_failure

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
    except (OSError, SafetensorError) as e:  # safetensors reports a full disk as a SafetensorError
        shutil.rmtree(tmp, ignore_errors=True)
        raise write_failure(folder, e) from e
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


# ---------------------------------------------------------------------------------------------
# Finished submaps that stay on disk
# ---------------------------------------------------------------------------------------------
class SubmapCache:
    """The last ``capacity`` submaps read back from their folders (least recently used out)."""

    def __init__(self, capacity: int = CACHE_SIZE) -> None:
        self.capacity = max(int(capacity), 1)
        self._items: OrderedDict[Path, SubmapResult] = OrderedDict()
        self._lock = threading.RLock()  # the alignment prefetch thread reads submaps too
        self.loads = 0  # folders read so far (tests and logs)

    def get(self, folder: Path) -> SubmapResult:
        folder = Path(folder)
        with self._lock:
            res = self._items.get(folder)
            if res is not None:
                self._items.move_to_end(folder)
                return res
            res = load_submap(folder)
            self.loads += 1
            self.put(folder, res)
            return res

    def put(self, folder: Path, res: SubmapResult) -> None:
        with self._lock:
            self._items[Path(folder)] = res
            self._items.move_to_end(Path(folder))
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def stored(self, res: SubmapResult, folder: Path) -> "StoredSubmap":
        """A :class:`StoredSubmap` for ``res`` (full or header) saved in ``folder``."""
        return StoredSubmap(res, folder, self)


class StoredSubmap(SubmapResult):
    """A :class:`~colmap_vggtgs.types.SubmapResult` whose ``gaussians`` and ``depth`` are read
    from ``folder`` (``OUT/submaps/NNN``) when accessed, through a shared :class:`SubmapCache`.

    Every other field is held in memory. The heavy fields are read-only: consumers (alignment,
    tracking, export) only read them, and a change would be lost when the entry is evicted.
    """

    def __init__(self, header: SubmapResult, folder: Path, cache: SubmapCache) -> None:
        for f in dataclasses.fields(SubmapResult):
            if f.name not in HEAVY_FIELDS:
                object.__setattr__(self, f.name, getattr(header, f.name))
        object.__setattr__(self, "folder", Path(folder))
        object.__setattr__(self, "_cache", cache)

    @property
    def gaussians(self):  # type: ignore[override]
        return self._cache.get(self.folder).gaussians

    @property
    def depth(self):  # type: ignore[override]
        return self._cache.get(self.folder).depth

    def load(self) -> SubmapResult:
        """The full result as saved."""
        return self._cache.get(self.folder)

    def __repr__(self) -> str:
        return f"StoredSubmap(index={self.index}, frames={len(self.frame_indices)}, folder={str(self.folder)!r})"

    __eq__ = object.__eq__  # the dataclass equality would read both maps from disk
    __hash__ = object.__hash__
