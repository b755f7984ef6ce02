"""Gaussian refinement during submap BA: clone / split / prune (paper: "Gaussian refinement").

The rules of 3DGS as used by MonoGS:

* accumulate, per Gaussian, the norm of the image-space gradient of its projected centre
  (``means2d``), in normalised device units (pixels times W/2, H/2) and multiplied by the
  number of views rendered together (the loss averages over them), over the views in which
  it is visible;
* every ``densify_every`` iterations in ``[densify_from, densify_until]``: Gaussians whose
  mean gradient exceeds ``densify_grad_threshold`` are *cloned* when small (largest scale
  <= ``percent_dense`` x scene scale) and *split* into two when large (positions sampled
  from the Gaussian, scales divided by 1.6);
* then prune Gaussians with opacity below ``prune_opacity`` and those whose largest scale
  exceeds ``prune_scale`` x scene scale.

No periodic opacity reset is done: 3DGS resets every 3000 iterations, longer than a
submap's 550. The optimizer state of every Gaussian tensor is kept consistent (moments
of new Gaussians start at zero).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import torch

from ..geometry import quat_wxyz_to_rotmat

logger = logging.getLogger(__name__)

GAUSSIAN_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")
SPLIT_SCALE_DIVISOR = 1.6  # 3DGS: 0.8 * number of children (2)


@dataclass
class DensifyReport:
    cloned: int = 0
    split: int = 0
    pruned: int = 0
    total: int = 0


class GradientStats:
    """Running per-Gaussian sums of image-space gradient norms and visibility counts."""

    def __init__(self, n: int, device) -> None:
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)

    def reset(self, n: int) -> None:
        self.grad_sum = torch.zeros(n, device=self.grad_sum.device)
        self.count = torch.zeros(n, device=self.count.device)

    @torch.no_grad()
    def accumulate(self, means2d_grad: torch.Tensor, radii: torch.Tensor, width: int, height: int) -> None:
        """``means2d_grad`` [C, N, 2] (d loss / d pixel), ``radii`` [C, N, 2] (0 = culled)."""
        C = means2d_grad.shape[0]
        g = means2d_grad.clone()
        g[..., 0] *= 0.5 * width * C
        g[..., 1] *= 0.5 * height * C
        norm = g.norm(dim=-1)  # [C, N]
        vis = (radii > 0).all(dim=-1)
        self.grad_sum += torch.where(vis, norm, torch.zeros_like(norm)).sum(0)
        self.count += vis.sum(0).to(self.count.dtype)

    def mean(self) -> torch.Tensor:
        return self.grad_sum / self.count.clamp(min=1)


def replace_gaussian_tensors(params: dict[str, torch.nn.Parameter], optimizer: torch.optim.Optimizer,
                             param_fn: Callable[[str, torch.Tensor], torch.Tensor],
                             state_fn: Callable[[str, torch.Tensor], torch.Tensor]) -> None:
    """Swap each Gaussian Parameter (optimizer group named ``gs.<field>``) for
    ``param_fn(field, old)`` and map its per-element optimizer state with ``state_fn``
    (the scalar ``step`` is kept)."""
    for group in optimizer.param_groups:
        name = group.get("name", "")
        if not name.startswith("gs."):
            continue
        field = name[3:]
        old = group["params"][0]
        new = torch.nn.Parameter(param_fn(field, old.detach()), requires_grad=old.requires_grad)
        state = optimizer.state.pop(old, {})
        for k, v in list(state.items()):
            if k != "step" and torch.is_tensor(v) and v.shape == old.shape:
                state[k] = state_fn(k, v)
        group["params"][0] = new
        if state:
            optimizer.state[new] = state
        params[field] = new


def _append(params, optimizer, extra: dict[str, torch.Tensor]) -> None:
    replace_gaussian_tensors(
        params, optimizer,
        lambda f, p: torch.cat([p, extra[f].to(p.dtype)]),
        lambda k, v: torch.cat([v, torch.zeros((len(extra["means"]),) + v.shape[1:], dtype=v.dtype,
                                               device=v.device)]))


def _keep(params, optimizer, keep: torch.Tensor) -> None:
    replace_gaussian_tensors(params, optimizer, lambda f, p: p[keep], lambda k, v: v[keep])


@torch.no_grad()
def densify_and_prune(params: dict[str, torch.nn.Parameter], optimizer: torch.optim.Optimizer,
                      stats: GradientStats, scene_scale: float, grad_threshold: float,
                      percent_dense: float, prune_opacity: float, prune_scale: float,
                      max_gaussians: int, generator: torch.Generator | None = None) -> DensifyReport:
    """One densification round (see the module docstring). Resets ``stats``.

    ``params`` maps field names (:data:`GAUSSIAN_FIELDS`) to Parameters [N, ...]; the
    optimizer must hold each in a group named ``gs.<field>``.
    """
    n0 = params["means"].shape[0]
    grads = stats.mean()
    max_scale = torch.exp(params["log_scales"]).amax(dim=-1)
    high = grads > grad_threshold
    small = max_scale <= percent_dense * scene_scale
    clone = high & small
    split = high & ~small
    budget = max(0, max_gaussians - n0)
    n_new = int(clone.sum()) + int(split.sum())  # each split adds one net Gaussian
    if n_new > budget:  # keep the candidates with the largest gradients
        cand = torch.nonzero(clone | split).squeeze(1)
        order = torch.argsort(grads[cand], descending=True)
        chosen = torch.zeros_like(clone)
        chosen[cand[order[:budget]]] = True
        clone &= chosen
        split &= chosen
    rep = DensifyReport(cloned=int(clone.sum()), split=int(split.sum()))

    extra: dict[str, torch.Tensor] = {}
    if rep.cloned or rep.split:
        for f in GAUSSIAN_FIELDS:
            p = params[f].detach()
            parts = [p[clone]]
            if rep.split:
                sp = p[split]
                if f == "means":
                    R = quat_wxyz_to_rotmat(params["quats"][split])
                    s = torch.exp(params["log_scales"][split])
                    noise = torch.randn((2,) + s.shape, generator=generator, device=s.device)
                    offsets = torch.einsum("nij,knj->kni", R, noise * s)  # [2, M, 3]
                    sp = (sp[None] + offsets).reshape(-1, 3)
                elif f == "log_scales":
                    sp = (sp - torch.log(torch.tensor(SPLIT_SCALE_DIVISOR))).repeat(2, *([1] * (sp.ndim - 1)))
                else:
                    sp = sp.repeat(2, *([1] * (sp.ndim - 1)))
                parts.append(sp)
            extra[f] = torch.cat(parts)
        _append(params, optimizer, extra)
    n1 = params["means"].shape[0]
    # the split parents are replaced by their children
    remove = torch.zeros(n1, dtype=torch.bool, device=params["means"].device)
    remove[:n0] = split
    opac = torch.sigmoid(params["opacity_logits"])
    remove |= opac < prune_opacity
    remove |= torch.exp(params["log_scales"]).amax(dim=-1) > prune_scale * scene_scale
    rep.pruned = int(remove[:n0].sum()) - rep.split + int(remove[n0:].sum())
    if remove.any():
        _keep(params, optimizer, ~remove)
    rep.total = params["means"].shape[0]
    stats.reset(rep.total)
    logger.debug("densify: %d cloned, %d split, %d pruned -> %d Gaussians", rep.cloned, rep.split,
                 rep.pruned, rep.total)
    return rep
