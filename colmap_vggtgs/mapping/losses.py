"""The submap BA objective (paper: "Joint Bundle Adjustment", Objective).

``L_BA = L_rgb + lambda_depth L_depth + lambda_iso L_iso`` with

* ``L_rgb = (1 - lambda_dssim) |I_hat - I'|_{1, V^I} + lambda_dssim (1 - SSIM(I_hat, I'))`` on valid
  image pixels V^I (near-black borders excluded, from the L1 mean and the SSIM mean alike);
* ``L_depth = sum C~ r^2 / (sum C~ + eps)`` over V^D = {D > eps, D_hat > eps, A_hat > 0} with
  ``r = [|D_hat - D| / max(D, eps) - tau_depth]_+`` and the median-normalised, clipped confidence
  ``C~ = min(C / max(median(C_i), eps), c_max)`` (1 when no confidence is given);
* ``L_iso = 1/(3M) sum_j |s_j - mean(s_j) 1|_1`` on physical scales ``s = exp(log_scales)``.

Images are [C, H, W, 3] (channels last, as the renderer returns them); depth, alpha and masks
are [C, H, W].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F

SSIM_WINDOW = 11  # the 3DGS / MonoGS SSIM window
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


def valid_image_mask(images: torch.Tensor, black_threshold: float) -> torch.Tensor:
    """[C, H, W, 3] -> [C, H, W] bool: False where every channel is below ``black_threshold``
    (near-black borders of undistorted or letterboxed frames)."""
    return ~(images < black_threshold).all(dim=-1)


def _gaussian_window(size: int, sigma: float, dtype, device) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]  # [1, 1, k, k]


def ssim_map(x: torch.Tensor, y: torch.Tensor, window: int = SSIM_WINDOW,
             sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Per-pixel SSIM of [C, H, W, 3] images, averaged over colour channels -> [C, H, W].

    Gaussian window, zero padding and constants as in 3DGS.
    """
    C, H, W, K = x.shape
    xs = x.permute(0, 3, 1, 2).reshape(C * K, 1, H, W)
    ys = y.permute(0, 3, 1, 2).reshape(C * K, 1, H, W)
    w = _gaussian_window(window, sigma, x.dtype, x.device)
    pad = window // 2
    mu_x = F.conv2d(xs, w, padding=pad)
    mu_y = F.conv2d(ys, w, padding=pad)
    sxx = F.conv2d(xs * xs, w, padding=pad) - mu_x * mu_x
    syy = F.conv2d(ys * ys, w, padding=pad) - mu_y * mu_y
    sxy = F.conv2d(xs * ys, w, padding=pad) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sxy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sxx + syy + SSIM_C2)
    return (num / den).reshape(C, K, H, W).mean(dim=1)


def rgb_loss(rendered: torch.Tensor, observed: torch.Tensor, mask: torch.Tensor,
             lambda_dssim: float) -> torch.Tensor:
    """L_rgb over the pixels where ``mask`` [C, H, W] is True (scalar; 0 when the mask is empty).

    ``rendered`` and ``observed`` (already exposure-compensated, I') are [C, H, W, 3]. Masked-out
    pixels contribute neither to the L1 mean nor to any SSIM window.
    """
    m = mask.to(rendered.dtype)
    n = m.sum()
    if n <= 0:
        return rendered.sum() * 0.0
    l1 = ((rendered - observed).abs().mean(dim=-1) * m).sum() / n
    if lambda_dssim == 0:
        return l1
    # pixels outside the mask take the observed value in the rendering, so that they cannot
    # influence the SSIM windows of valid pixels either
    rendered_in = torch.where(mask[..., None], rendered, observed)
    ssim = (ssim_map(rendered_in, observed) * m).sum() / n
    return (1 - lambda_dssim) * l1 + lambda_dssim * (1 - ssim)


def normalized_confidence(confidence: Optional[torch.Tensor], depth: torch.Tensor, c_max: float,
                          eps: float) -> torch.Tensor:
    """C~ = min(C / max(median(C_i), eps), c_max) per frame i -> [C, H, W].

    The median of frame i is taken over its pixels with a valid prior depth (D > eps). Without
    a confidence map every pixel gets 1.
    """
    if confidence is None:
        return torch.ones_like(depth)
    out = torch.empty_like(confidence)
    for i in range(confidence.shape[0]):
        sel = confidence[i][depth[i] > eps]
        med = sel.median() if sel.numel() else confidence.new_tensor(1.0)
        out[i] = confidence[i] / torch.clamp(med, min=eps)
    return out.clamp(max=c_max)


@dataclass
class DepthLossTerms:
    loss: torch.Tensor  # scalar L_depth
    valid: torch.Tensor  # [C, H, W] bool, V^D


def depth_loss(rendered_depth: torch.Tensor, rendered_alpha: torch.Tensor, prior_depth: torch.Tensor,
               conf_tilde: torch.Tensor, tau_depth: float, eps: float) -> DepthLossTerms:
    """L_depth for [C, H, W] rendered expected depth D_hat, alpha A_hat, prior D and C~."""
    valid = (prior_depth > eps) & (rendered_depth > eps) & (rendered_alpha > 0)
    rel = (rendered_depth - prior_depth).abs() / prior_depth.clamp(min=eps)
    r = torch.relu(rel - tau_depth)
    w = torch.where(valid, conf_tilde, torch.zeros_like(conf_tilde))
    # where() keeps NaNs of invalid pixels (e.g. D_hat = 0/0) out of the sum and its gradient
    r2 = torch.where(valid, r * r, torch.zeros_like(r))
    loss = (w * r2).sum() / (w.sum() + eps)
    return DepthLossTerms(loss, valid)


def iso_loss(log_scales: torch.Tensor) -> torch.Tensor:
    """L_iso = 1/(3M) sum_j |s_j - mean(s_j)|_1 for log-scales [M, 3] (0 when M = 0)."""
    if log_scales.shape[0] == 0:
        return log_scales.sum() * 0.0
    s = torch.exp(log_scales)
    return (s - s.mean(dim=-1, keepdim=True)).abs().mean()


def apply_exposure(images: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """I' = exp(a) I + b per frame: images [C, H, W, 3], a and b [C]."""
    return torch.exp(a)[:, None, None, None] * images + b[:, None, None, None]
