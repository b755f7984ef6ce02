"""Finding and loading VGGT-1B weights (no network access, safe loading only).

Resolution order of :func:`resolve_weights`:

1. an explicit path (``--vggt-weights PATH``): must exist;
2. the environment variable ``COLMAP_VGGTGS_VGGT_WEIGHTS``: must exist if set;
3. a Hugging Face hub cache (``$HF_HUB_CACHE``, ``$HUGGINGFACE_HUB_CACHE``,
   ``$HF_HOME/hub``, ``~/.cache/huggingface/hub``) holding
   ``models--facebook--VGGT-1B`` (or ``...VGGT-1B-Commercial``)
   ``/snapshots/<rev>/model.safetensors`` or ``model.pt``.  ``huggingface_hub`` is not
   used; only the folder layout is read.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import torch
from torch import Tensor

from ...errors import WeightsError
from .model import VGGT, VGGTConfig

logger = logging.getLogger(__name__)

__all__ = [
    "ENV_VAR",
    "HF_REPOS",
    "resolve_weights",
    "read_state_dict",
    "check_state_dict",
    "load_vggt",
    "random_vggt",
]

ENV_VAR = "COLMAP_VGGTGS_VGGT_WEIGHTS"
HF_REPOS = ("facebook/VGGT-1B", "facebook/VGGT-1B-Commercial")
WEIGHT_FILES = ("model.safetensors", "model.pt")
#: state-dict prefixes of heads this package never builds
ALWAYS_SKIPPED = ("track_head.",)

_HOWTO = (
    "Download the VGGT-1B checkpoint (model.pt or model.safetensors from "
    "https://huggingface.co/facebook/VGGT-1B) and pass it with --vggt-weights PATH, or set "
    f"{ENV_VAR}=PATH, or place it in the Hugging Face cache "
    "(~/.cache/huggingface/hub/models--facebook--VGGT-1B/snapshots/<rev>/)."
)


def _hub_cache_dirs() -> list[Path]:
    dirs: list[Path] = []
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        if os.environ.get(var):
            dirs.append(Path(os.environ[var]).expanduser())
    if os.environ.get("HF_HOME"):
        dirs.append(Path(os.environ["HF_HOME"]).expanduser() / "hub")
    dirs.append(Path.home() / ".cache" / "huggingface" / "hub")
    seen: list[Path] = []
    for d in dirs:
        if d not in seen:
            seen.append(d)
    return seen


def _find_in_hub_cache(cache: Path) -> Path | None:
    for repo in HF_REPOS:
        root = cache / ("models--" + repo.replace("/", "--"))
        snaps = root / "snapshots"
        if not snaps.is_dir():
            continue
        revs: list[Path] = []
        ref = root / "refs" / "main"
        if ref.is_file():
            rev = ref.read_text().strip()
            if (snaps / rev).is_dir():
                revs.append(snaps / rev)
        others = sorted((p for p in snaps.iterdir() if p.is_dir() and p not in revs), key=lambda p: p.stat().st_mtime, reverse=True)
        for snap in revs + others:
            for name in WEIGHT_FILES:
                f = snap / name
                if f.is_file():  # follows the blob symlink; broken links are skipped
                    return f
    return None


def resolve_weights(path: str | os.PathLike[str] | None) -> Path | None:
    """Locate a VGGT checkpoint without network access.

    Args:
        path: explicit file (``--vggt-weights``); ``None`` to search the environment
            variable and the Hugging Face cache.
    Returns:
        the checkpoint file, or ``None`` if nothing was found (only when ``path`` is None
        and the environment variable is unset).
    Raises:
        WeightsError: the explicit path or the environment variable names no file.
    """
    if path is not None:
        p = Path(path).expanduser()
        if not p.is_file():
            raise WeightsError(f"VGGT weights not found at {p} (given with --vggt-weights). {_HOWTO}")
        return p
    env = os.environ.get(ENV_VAR)
    if env:
        p = Path(env).expanduser()
        if not p.is_file():
            raise WeightsError(f"VGGT weights not found at {p} (from ${ENV_VAR}). {_HOWTO}")
        return p
    for cache in _hub_cache_dirs():
        found = _find_in_hub_cache(cache)
        if found is not None:
            logger.info("using VGGT weights from the Hugging Face cache: %s", found)
            return found
    return None


def _describe(path: Path) -> str:
    try:
        size = path.stat().st_size
    except OSError:
        return "unreadable file"
    with open(path, "rb") as fh:
        head = fh.read(8)
    kind = "zip (torch.save)" if head[:2] == b"PK" else ("pickle" if head[:1] == b"\x80" else "unknown format")
    return f"{size / 2**20:.1f} MiB, {kind}"


def read_state_dict(path: str | os.PathLike[str]) -> dict[str, Tensor]:
    """Read a checkpoint safely onto the CPU.

    ``*.safetensors`` via safetensors; anything else via ``torch.load(weights_only=True)``
    (memory-mapped when possible).  A top-level ``{"model": ...}`` / ``{"state_dict": ...}``
    wrapper and a ``module.`` prefix are removed.

    Raises:
        WeightsError: the file is missing, corrupt or holds no tensors.
    """
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"VGGT weights not found at {p}. {_HOWTO}")
    try:
        if p.suffix == ".safetensors":
            from safetensors.torch import load_file

            obj: object = load_file(str(p), device="cpu")
        else:
            try:
                obj = torch.load(p, map_location="cpu", weights_only=True, mmap=True)
            except RuntimeError as exc:
                if "mmap" not in str(exc).lower():
                    raise
                obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt/truncated/unsafe pickle: all reported the same way
        raise WeightsError(
            f"could not read VGGT weights from {p} ({_describe(p)}): {type(exc).__name__}: {exc}. "
            f"The file may be incomplete or not a VGGT checkpoint. {_HOWTO}"
        ) from exc
    for _ in range(2):
        if isinstance(obj, Mapping) and not any(isinstance(v, Tensor) for v in obj.values()):
            for key in ("model", "state_dict", "model_state_dict"):
                if key in obj:
                    obj = obj[key]
                    break
    if not isinstance(obj, Mapping) or not obj or not all(isinstance(v, Tensor) for v in obj.values()):
        raise WeightsError(
            f"{p} ({_describe(p)}) does not contain a state dict of tensors "
            f"(found {type(obj).__name__}). {_HOWTO}"
        )
    sd = {str(k): v for k, v in obj.items()}
    if all(k.startswith("module.") for k in sd):
        sd = {k[len("module.") :]: v for k, v in sd.items()}
    return sd


def _skipped_prefixes(cfg: VGGTConfig) -> tuple[str, ...]:
    skip = list(ALWAYS_SKIPPED)
    if not cfg.enable_point:
        skip.append("point_head.")
    if not cfg.enable_depth:
        skip.append("depth_head.")
    if not cfg.enable_camera:
        skip.append("camera_head.")
    return tuple(skip)


def check_state_dict(model: VGGT, state_dict: Mapping[str, Tensor], source: str = "checkpoint") -> dict[str, Tensor]:
    """Strict key/shape check; returns the entries the model will load.

    Only keys of deliberately skipped heads (track head always; point/depth/camera heads
    when disabled in ``model.config``) may be unexpected.  Nothing may be missing.

    Raises:
        WeightsError: listing missing, unexpected and mis-shaped keys.
    """
    expected = model.state_dict(keep_vars=True)
    skip = _skipped_prefixes(model.config)
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected and not k.startswith(skip)]
    shape_bad = [
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in expected
        if k in state_dict and tuple(state_dict[k].shape) != tuple(expected[k].shape)
    ]
    if missing or unexpected or shape_bad:

        def fmt(name: str, items: list[str]) -> str:
            if not items:
                return ""
            more = f" (+{len(items) - 8} more)" if len(items) > 8 else ""
            return f"\n  {name} ({len(items)}): " + ", ".join(items[:8]) + more

        raise WeightsError(
            f"{source} does not match the VGGT-1B architecture:"
            + fmt("missing keys", missing)
            + fmt("unexpected keys", unexpected)
            + fmt("shape mismatches", shape_bad)
            + f"\n{_HOWTO}"
        )
    n_skipped = sum(1 for k in state_dict if k.startswith(skip))
    if n_skipped:
        logger.debug("skipping %d checkpoint tensors of unused heads %s", n_skipped, skip)
    return {k: state_dict[k] for k in expected}


def load_vggt(
    path: str | os.PathLike[str] | None,
    device: torch.device | str,
    enable_point: bool = False,
    *,
    config: VGGTConfig | None = None,
    aggregator_dtype: torch.dtype | None = None,
) -> VGGT:
    """Build VGGT and load a checkpoint into it (eval mode, no gradients).

    Args:
        path: checkpoint file, or None to use :func:`resolve_weights`.
        device: target device (always passed in).
        enable_point: also build/load the point head.
        config: architecture (default: VGGT-1B); ``enable_point`` overrides its flag.
        aggregator_dtype: e.g. ``torch.bfloat16`` to store the aggregator's Linear/Conv
            weights in bf16 (see :meth:`VGGT.cast_aggregator_`); None keeps float32.
    Raises:
        WeightsError: no checkpoint found, unreadable, or keys/shapes do not match.
    """
    resolved = resolve_weights(path)
    if resolved is None:
        raise WeightsError(f"no VGGT weights found. {_HOWTO}")
    cfg = config or VGGTConfig()
    if cfg.enable_point != enable_point:
        cfg = replace(cfg, enable_point=enable_point)
    sd = read_state_dict(resolved)
    with torch.device("meta"):
        model = VGGT(cfg)
    sd = check_state_dict(model, sd, source=str(resolved))
    sd = {k: v.to(torch.float32) if v.is_floating_point() else v for k, v in sd.items()}
    model.load_state_dict(sd, strict=True, assign=True)
    del sd
    model.requires_grad_(False)
    model.eval()
    if aggregator_dtype is not None and aggregator_dtype != torch.float32:
        model.cast_aggregator_(aggregator_dtype)  # before the copy: less device memory
    model.to(device)
    logger.info("loaded VGGT weights from %s onto %s", resolved, device)
    return model


def random_vggt(
    device: torch.device | str,
    config: VGGTConfig | None = None,
    *,
    aggregator_dtype: torch.dtype | None = None,
    seed: int = 0,
) -> VGGT:
    """Randomly initialised VGGT (for benchmarks: timing does not depend on weights)."""
    cfg = config or VGGTConfig()
    torch.manual_seed(seed)
    with torch.device(device):
        model = VGGT(cfg)
    model.requires_grad_(False)
    model.eval()
    if aggregator_dtype is not None and aggregator_dtype != torch.float32:
        model.cast_aggregator_(aggregator_dtype)
    return model
