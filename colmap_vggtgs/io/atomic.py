"""Atomic outputs: write under a temporary name in the destination folder, rename at the end.

A reader (or a resumed run) therefore sees either the previous complete file/folder or the
new complete one, never a half-written model. Errors of the file system (disk full,
permission denied) become :class:`~colmap_vggtgs.errors.ExportError` with the path in the
message; the temporary is removed.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from colmap_vggtgs.errors import ExportError

log = logging.getLogger(__name__)

TMP_PREFIX = ".tmp-"


def write_failure(final: str | os.PathLike, e: BaseException) -> ExportError:
    """The ExportError for a failed write of ``final``: a full disk says to free space and
    resume (as the CLI says for any ENOSPC), anything else names the system's reason. ``e``:
    the OSError, or a library's error that wraps one (safetensors' SafetensorError)."""
    code = getattr(e, "errno", None)
    text = str(e)
    if code in (errno.ENOSPC, errno.EDQUOT) or "No space left" in text or "StorageFull" in text or (
            "Disk quota" in text):
        return ExportError(f"no space left on the device while writing {final}; free some space and rerun "
                           "with --resume")
    return ExportError(f"cannot write {final}: {getattr(e, 'strerror', None) or e}")


def _tmp_sibling(final: Path) -> Path:
    return final.with_name(f"{TMP_PREFIX}{final.name}-{uuid.uuid4().hex[:8]}")


def _remove(path: Path) -> None:
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)
    elif path.is_dir():
        shutil.rmtree(path, ignore_errors=True)


def _replace(tmp: Path, final: Path) -> None:
    """Move ``tmp`` onto ``final``; a folder replaces an existing folder via a trash name."""
    if final.is_dir() and not final.is_symlink():
        trash = _tmp_sibling(final.with_name(final.name + "-old"))
        os.replace(final, trash)
        os.replace(tmp, final)
        shutil.rmtree(trash, ignore_errors=True)
    else:  # os.replace overwrites a file or a link atomically
        os.replace(tmp, final)


@contextlib.contextmanager
def staging(final: str | os.PathLike, *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; rename it onto ``final`` when the block succeeds.

    With ``directory=True`` the temporary folder is created for the caller; otherwise the caller
    creates the file. On an exception the temporary is deleted and ``final`` is left untouched.
    ``OSError`` (e.g. ENOSPC) is re-raised as ``ExportError`` naming ``final``.
    """
    final = Path(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = _tmp_sibling(final)
        if directory:
            tmp.mkdir()
    except OSError as e:
        raise write_failure(final, e) from e
    try:
        yield tmp
        if not (tmp.exists() or tmp.is_symlink()):
            raise ExportError(f"internal error: nothing was written for {final}")
        _replace(tmp, final)
    except OSError as e:
        _remove(tmp)
        raise write_failure(final, e) from e
    except BaseException:
        _remove(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (fsync before the rename). Returns the path."""
    path = Path(path)
    with staging(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> Path:
    """Write ``obj`` as JSON (NaN/Inf become null) to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(_json_safe(obj), indent=indent) + "\n")


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.ndarray):
        return _json_safe(v.tolist())
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, Path):
        return str(v)
    return v
