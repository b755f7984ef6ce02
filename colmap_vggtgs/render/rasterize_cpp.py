"""Fused C++ CPU tile rasterizer, the fast twin of :mod:`.rasterize_torch`.

Same compositing rules, inputs and outputs as :func:`.rasterize_torch.rasterize_torch`
(see its module docstring), forward and analytic backward in one OpenMP C++ extension
(``csrc/rasterize_cpu.cpp``): tiles are binned and depth-sorted in C++, each tile is
composited by one thread, and the backward pass replays each pixel front to back and then
accumulates exact suffix sums back to front, so deep opaque stacks stay accurate in float32.
Results do not depend on the number of threads. One difference: the background gradient
includes the pixels of tiles that no Gaussian touches (as the autograd twin,
``rasterize_torch(..., analytic_backward=False)``, does; the analytic torch backward leaves
them out).

The extension is compiled on first use with :func:`torch.utils.cpp_extension.load`
(needs ``g++`` and ``ninja``; plain ``-O3``, no ``-march=native``, so a cache shared by
several machines of one architecture works on all of them) and cached by torch under
``$TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``); later imports only load
it. :func:`cpu_extension_available` says whether it can be used: ``False`` (with one
logged warning) when the build fails, and whenever the environment variable
``COLMAP_VGGTGS_CPU_EXT=0`` is set. OpenMP uses ``torch.get_num_threads()`` threads.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import sys
import threading
from pathlib import Path

import torch

from .rasterize_torch import TILE_SIZE

log = logging.getLogger(__name__)

ENV_VAR = "COLMAP_VGGTGS_CPU_EXT"
SOURCE = Path(__file__).with_name("csrc") / "rasterize_cpu.cpp"
CFLAGS = ["-O3", "-fopenmp", "-ffp-contract=off"]  # no FMA contraction: torch's rounding

_lock = threading.Lock()
_state: dict = {"tried": False, "ext": None}


def _module_name() -> str:
    # The torch version is part of the name: a cache shared by several torch installs must
    # not load a module built against another ABI.
    return "colmap_vggtgs_raster_cpu_" + re.sub(r"[^0-9A-Za-z]", "_", torch.__version__)


@contextlib.contextmanager
def _ninja_on_path():
    """Put the interpreter's bin folder on PATH while building when ninja is only there.

    torch looks for ``ninja`` on PATH; in a virtual environment used without activation
    (``.venv/bin/python ...``) pip's ninja (a gsplat dependency) sits next to python but
    not on PATH.
    """
    old = os.environ.get("PATH", "")
    here = Path(sys.executable).parent
    add = shutil.which("ninja") is None and (here / "ninja").is_file()
    if add:
        os.environ["PATH"] = str(here) + os.pathsep + old
    try:
        yield
    finally:
        if add:
            os.environ["PATH"] = old


def _load():
    """The compiled module, building it on the first call; None when it cannot be built."""
    with _lock:
        if not _state["tried"]:
            _state["tried"] = True
            try:
                from torch.utils import cpp_extension

                with _ninja_on_path():
                    _state["ext"] = cpp_extension.load(
                        name=_module_name(), sources=[str(SOURCE)], extra_cflags=CFLAGS,
                        extra_ldflags=["-fopenmp"], verbose=False)
            except Exception as exc:  # compiler or ninja missing, build or load error
                lines = str(exc).strip().splitlines()
                log.warning("C++ CPU rasterizer unavailable, using the torch-ops rasterizer "
                            "(%s: %s)", type(exc).__name__, lines[-1] if lines else "")
        return _state["ext"]


def cpu_extension_available() -> bool:
    """True when the C++ rasterizer is built (building it now if needed) and not disabled.

    ``COLMAP_VGGTGS_CPU_EXT=0`` disables it; that is read on every call.
    """
    if os.environ.get(ENV_VAR, "").strip() == "0":
        return False
    return _load() is not None


class _RasterizeCpp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, features, opacities, background, radii, depths, width,
                height, tile_size):
        ext = _load()
        if ext is None:
            raise RuntimeError("the C++ CPU rasterizer could not be built (see the log); use "
                               "rasterize_torch instead")
        m, con, f, o, bg = (t.detach().contiguous() for t in
                            (means2d, conics, features, opacities, background))
        bins = ext.bin(m, radii.detach().to(torch.int32).contiguous(),
                       depths.detach().to(torch.float64).contiguous(), width, height, tile_size)
        flat_ids, tile_starts, tile_counts, gauss_starts = bins[:4]
        img, alpha, splats = ext.forward(m, con, f, o, bg, flat_ids, tile_starts, tile_counts,
                                         gauss_starts, width, height, tile_size)
        # splats: the per-Gaussian data the compositing derived from means2d, conics and
        # opacities (a byte tensor), so that the backward pass need not rebuild it.
        ctx.save_for_backward(splats, f, bg, *bins)
        ctx.grid = (width, height, tile_size)
        return img, alpha

    @staticmethod
    def backward(ctx, g_img, g_alpha):
        splats, f, bg, flat_ids, tile_starts, tile_counts, gauss_starts, slot_of = ctx.saved_tensors
        width, height, tile_size = ctx.grid
        g_img = g_img.to(f.dtype).contiguous()
        g_alpha = g_alpha.to(f.dtype).contiguous()
        gm, gc, gf, go, gbg = _load().backward(splats, f, bg, flat_ids, tile_starts, tile_counts,
                                               gauss_starts, slot_of, width, height, tile_size,
                                               g_img, g_alpha)
        return gm, gc, gf, go, gbg, None, None, None, None, None


def _check(name: str, t: torch.Tensor, shape: tuple, dtype: torch.dtype | None):
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if t.device.type != "cpu":
        raise ValueError(f"{name} must be a CPU tensor, got device {t.device}")
    if dtype is not None and t.dtype != dtype:
        raise ValueError(f"{name} must be {dtype} like features, got {t.dtype}")


def rasterize_cpp(means2d: torch.Tensor, conics: torch.Tensor, features: torch.Tensor,
                  opacities: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor,
                  width: int, height: int, background: torch.Tensor | None = None,
                  tile_size: int = TILE_SIZE, max_elements: int = 1 << 22,
                  analytic_backward: bool = True):
    """Rasterize projected Gaussians of C views on the CPU with the fused C++ extension.

    Same arguments, rules and results as :func:`.rasterize_torch.rasterize_torch`:

    Args:
        means2d: [C, N, 2] OpenCV-convention pixels. conics: [C, N, 3]. features: [C, N, D]
            float32 or float64 (all float inputs share this dtype).
        opacities: [C, N] (or broadcastable to it) in [0, 1]. radii: [C, N, 2] int
            (0 = culled). depths: [C, N] sort key.
        width, height: image size. background: [C, D] or None (zeros).
        tile_size: tile edge, 1..256 (radii are opacity-aware, so the image does not depend
            on it; render() uses 32, the fastest here).
        max_elements, analytic_backward: accepted for signature compatibility, unused (the
            extension needs no chunking and always runs its analytic backward).

    Returns:
        ``(image [C, H, W, D], alpha [C, H, W])``, differentiable w.r.t. means2d, conics,
        features, opacities and background (not radii or depths).

    Raises:
        RuntimeError: the extension is unavailable (check :func:`cpu_extension_available`).
    """
    del max_elements, analytic_backward
    if features.ndim != 3:
        raise ValueError(f"features must be [C, N, D], got {tuple(features.shape)}")
    C, N, D = features.shape
    dtype = features.dtype
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"features must be float32 or float64, got {dtype}")
    if background is None:
        background = torch.zeros(C, D, dtype=dtype)
    _check("features", features, (C, N, D), None)
    _check("means2d", means2d, (C, N, 2), dtype)
    _check("conics", conics, (C, N, 3), dtype)
    _check("radii", radii, (C, N, 2), None)
    _check("depths", depths, (C, N), None)
    _check("background", background, (C, D), dtype)
    if not 1 <= int(tile_size) <= 256:
        raise ValueError(f"tile_size must be in [1, 256], got {tile_size}")
    if opacities.dtype != dtype or opacities.device.type != "cpu":
        raise ValueError(f"opacities must be a CPU {dtype} tensor like features, got "
                         f"{opacities.dtype} on {opacities.device}")
    opacities = opacities.expand(C, N)
    return _RasterizeCpp.apply(means2d, conics, features, opacities, background, radii, depths,
                               int(width), int(height), int(tile_size))


__all__ = ["rasterize_cpp", "cpu_extension_available", "ENV_VAR"]
