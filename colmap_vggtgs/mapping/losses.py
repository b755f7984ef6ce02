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
    """The 2D window [1, 1, k, k] (outer product of the 1D Gaussian taps)."""
    g = _gaussian_taps(size, sigma, dtype, device)
    return (g[:, None] * g[None, :])[None, None]


def _gaussian_taps(size: int, sigma: float, dtype, device) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    return g / g.sum()


_BAND_CACHE: dict = {}


def _band_matrix(n: int, size: int, sigma: float, dtype, device) -> torch.Tensor:
    """[n, n] matrix B with (B v)_i = sum_k g_k v_{i+k-size//2}, zero outside 0..n-1.

    Filtering rows and columns with it equals a zero-padded 2D convolution with the separable
    window; two matrix products are much cheaper than a depthwise 11x11 convolution, whose
    backward pass dominated a CPU BA iteration."""
    key = (n, size, sigma, dtype, str(device))
    B = _BAND_CACHE.get(key)
    if B is None:
        g = _gaussian_taps(size, sigma, torch.float64, "cpu")
        pad = size // 2
        idx = torch.arange(n)
        off = idx[None, :] - idx[:, None] + pad  # column j, row i -> tap j - i + pad
        inside = (off >= 0) & (off < size)
        B = torch.where(inside, g[off.clamp(0, size - 1)], torch.zeros((), dtype=torch.float64))
        B = B.to(dtype=dtype, device=device)
        if len(_BAND_CACHE) > 32:
            _BAND_CACHE.clear()
        _BAND_CACHE[key] = B
    return B


def gaussian_blur(x: torch.Tensor, window: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Zero-padded Gaussian filtering of [..., H, W] (same as conv2d with padding window//2)."""
    H, W = x.shape[-2:]
    Bh = _band_matrix(H, window, sigma, x.dtype, x.device)
    Bw = _band_matrix(W, window, sigma, x.dtype, x.device)
    return Bh @ x @ Bw.T


def ssim_map(x: torch.Tensor, y: torch.Tensor, window: int = SSIM_WINDOW,
             sigma: float = SSIM_SIGMA) -> torch.Tensor:
    """Per-pixel SSIM of [C, H, W, 3] images, averaged over colour channels -> [C, H, W].

    Gaussian window, zero padding and constants as in 3DGS.
    """
    C, H, W, K = x.shape
    xs = x.permute(0, 3, 1, 2)
    ys = y.permute(0, 3, 1, 2)
    stats = gaussian_blur(torch.stack([xs, ys, xs * xs, ys * ys, xs * ys]), window, sigma)
    mu_x, mu_y, exx, eyy, exy = stats.unbind(0)
    sxx = exx - mu_x * mu_x
    syy = eyy - mu_y * mu_y
    sxy = exy - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sxy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sxx + syy + SSIM_C2)
    return (num / den).mean(dim=1)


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
               conf_tilde: torch.Tensor, tau_depth: float, eps: float, huber: float = 0.0) -> DepthLossTerms:
    """L_depth for [C, H, W] rendered expected depth D_hat, alpha A_hat, prior D and C~.

    ``huber`` > 0 replaces ``r^2`` by the Huber function ``2 huber r - huber^2`` where
    ``r > huber`` (same value and slope at the joint); 0 is the paper's plain square.
    """
    valid = (prior_depth > eps) & (rendered_depth > eps) & (rendered_alpha > 0)
    rel = (rendered_depth - prior_depth).abs() / prior_depth.clamp(min=eps)
    r = torch.relu(rel - tau_depth)
    w = torch.where(valid, conf_tilde, torch.zeros_like(conf_tilde))
    sq = r * r
    if huber > 0:
        sq = torch.where(r <= huber, sq, 2 * huber * r - huber * huber)
    # where() keeps NaNs of invalid pixels (e.g. D_hat = 0/0) out of the sum and its gradient
    r2 = torch.where(valid, sq, torch.zeros_like(r))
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
