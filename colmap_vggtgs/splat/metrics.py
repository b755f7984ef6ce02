"""Image quality at held-out views: PSNR and SSIM as 3DGS reports them.

Both take rendered and reference images [C, H, W, 3] in [0, 1] (the rendering is clamped to
[0, 1] first) and return one value per image; a scene's figure is the mean over its views
(3DGS ``metrics.py``). SSIM is the 3DGS one: 11 x 11 Gaussian window (sigma 1.5), zero
padding, averaged over the colour channels and pixels (:func:`colmap_vggtgs.mapping.losses.ssim_map`).
LPIPS is not computed: it needs network weights that this package cannot download.
"""

from __future__ import annotations

import torch

from ..mapping.losses import ssim_map


def _check(rendered: torch.Tensor, reference: torch.Tensor) -> None:
    if rendered.shape != reference.shape or rendered.ndim != 4 or rendered.shape[-1] != 3:
        raise ValueError(f"expected two [C, H, W, 3] images of the same shape, got {tuple(rendered.shape)} "
                         f"and {tuple(reference.shape)}")


def psnr(rendered: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """[C] PSNR in dB of [C, H, W, 3] images (peak 1)."""
    _check(rendered, reference)
    mse = ((rendered.clamp(0, 1) - reference) ** 2).flatten(1).mean(1)
    return -10.0 * torch.log10(mse.clamp_min(1e-12))


def ssim(rendered: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """[C] mean SSIM of [C, H, W, 3] images."""
    _check(rendered, reference)
    return ssim_map(rendered.clamp(0, 1), reference).flatten(1).mean(1)
