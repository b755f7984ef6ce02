"""CUDA backend: gsplat 1.5's tile intersection and rasterizer fed with OUR projection.

gsplat evaluates pixel (row i, column j) at (j + 0.5, i + 0.5); our means2d use the
OpenCV convention (centre of the top-left pixel at (0, 0)), so they are shifted by +0.5
here and nowhere else. gsplat is imported lazily so the package imports without CUDA.
"""

from __future__ import annotations

import logging
import math

import torch

from ..errors import ColmapVggtgsError
from .projection import GSPLAT_PIXEL_OFFSET


log = logging.getLogger(__name__)
_FALLBACK_WARNED = [False]


def _gsplat():
    try:
        from gsplat.cuda._wrapper import isect_offset_encode, isect_tiles, rasterize_to_pixels
    except Exception as exc:  # ImportError, or a CUDA extension that fails to load
        raise ColmapVggtgsError(
            f"the gsplat CUDA rasterizer is unavailable ({exc}); install gsplat>=1.5,<1.6 with "
            "CUDA support or render with backend='torch'") from exc
    return isect_tiles, isect_offset_encode, rasterize_to_pixels


def rasterize_gsplat(means2d: torch.Tensor, conics: torch.Tensor, features: torch.Tensor,
                     opacities: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor,
                     width: int, height: int, background: torch.Tensor | None = None,
                     tile_size: int = 16):
    """Same contract as :func:`.rasterize_torch.rasterize_torch`, on CUDA through gsplat.

    Args:
        means2d [C, N, 2] OpenCV pixels; conics [C, N, 3]; features [C, N, D]; opacities [C, N];
        radii [C, N, 2] int32; depths [C, N]; background [C, D] or None.

    Returns:
        ``(image [C, H, W, D], alpha [C, H, W])``.
    """
    if not means2d.is_cuda:
        raise ColmapVggtgsError("backend 'gsplat' needs CUDA tensors; use backend='torch' on the CPU")
    try:
        isect_tiles, isect_offset_encode, rasterize_to_pixels = _gsplat()
    except ColmapVggtgsError as e:
        # A CUDA machine whose gsplat extension cannot build still renders, more slowly.
        if not _FALLBACK_WARNED[0]:
            log.warning("%s; falling back to the PyTorch rasterizer on %s", e, means2d.device)
            _FALLBACK_WARNED[0] = True
        from .rasterize_torch import rasterize_torch

        return rasterize_torch(means2d, conics, features, opacities, radii, depths, width, height,
                               background, tile_size=tile_size)
    C = means2d.shape[0]
    dtype = features.dtype
    f32 = lambda t: t.float().contiguous()  # noqa: E731  gsplat's kernels are float32
    m = f32(means2d + GSPLAT_PIXEL_OFFSET)
    tw = math.ceil(width / tile_size)
    th = math.ceil(height / tile_size)
    radii = radii.to(torch.int32).contiguous()
    _, isect_ids, flatten_ids = isect_tiles(m, radii, f32(depths.detach()), tile_size, tw, th)
    offsets = isect_offset_encode(isect_ids, C, tw, th)
    bg = None if background is None else f32(background)
    img, alpha = rasterize_to_pixels(m, f32(conics), f32(features), f32(opacities), width, height,
                                     tile_size, offsets, flatten_ids, backgrounds=bg)
    return img.to(dtype), alpha[..., 0].to(dtype)
