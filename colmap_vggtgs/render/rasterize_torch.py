"""Tile-based alpha compositing in PyTorch (the CPU backend, gsplat's rules).

Compositing rules, identical to gsplat 1.5's ``rasterize_to_pixels``:

* pixel (row i, column j) is evaluated at (j + 0.5, i + 0.5) in gsplat's convention, i.e.
  at (j, i) for our OpenCV-convention means2d (which are shifted by +0.5 before gsplat);
* a Gaussian is evaluated on every pixel of each tile its box touches (radii are
  opacity-aware, so the result does not depend on the tile size);
* ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy``, ``alpha = min(0.999, o exp(-sigma))``;
  skipped when ``sigma < 0`` or ``alpha < 1/255``;
* front to back by depth; a pixel stops before the Gaussian that would bring its
  transmittance to ``<= 1e-4``;
* ``out = sum_k alpha_k T_k f_k + T_final background``, ``alpha_out = 1 - T_final``.

Work is chunked over tiles (grouped by their number of Gaussians) so that at most
``max_elements`` pixel x Gaussian pairs are alive at once; with autograd each chunk is
checkpointed and recomputed in the backward pass, which keeps memory bounded.
"""

from __future__ import annotations

import math

import torch
from torch.utils.checkpoint import checkpoint

from .projection import GSPLAT_PIXEL_OFFSET

ALPHA_THRESHOLD = 1.0 / 255.0
ALPHA_MAX = 0.999
TRANSMITTANCE_MIN = 1e-4
TILE_SIZE = 16
BLOCK = 32  # Gaussians composited per step (early stop granularity)
# Alpha values kept from the forward pass for the backward (elements; beyond: recompute).
CACHE_ELEMENTS = 1 << 26


@torch.no_grad()
def tile_intersections(means2d: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor,
                       width: int, height: int, tile_size: int = TILE_SIZE):
    """Gaussian-tile pairs sorted by (view, tile, depth), as gsplat's ``isect_tiles``.

    Args:
        means2d: [C, N, 2] OpenCV pixels. radii: [C, N, 2] int. depths: [C, N].

    Returns:
        ``(flat_ids, tile_starts, tile_counts)``: flat_ids [M] indices into C*N sorted
        by global tile (c * tiles_per_view + tile) then depth; tile_starts, tile_counts
        [C * tiles_per_view].
    """
    C, N = depths.shape
    TW = math.ceil(width / tile_size)
    TH = math.ceil(height / tile_size)
    m = (means2d + GSPLAT_PIXEL_OFFSET).reshape(-1, 2) / tile_size
    r = radii.reshape(-1, 2).to(means2d.dtype) / tile_size
    valid = (radii.reshape(-1, 2) > 0).all(-1)
    tx0 = torch.floor(m[:, 0] - r[:, 0]).clamp(0, TW).long()
    tx1 = torch.ceil(m[:, 0] + r[:, 0]).clamp(0, TW).long()
    ty0 = torch.floor(m[:, 1] - r[:, 1]).clamp(0, TH).long()
    ty1 = torch.ceil(m[:, 1] + r[:, 1]).clamp(0, TH).long()
    wdt = (tx1 - tx0).clamp_min(0)
    cnt = wdt * (ty1 - ty0).clamp_min(0)
    cnt = torch.where(valid, cnt, torch.zeros_like(cnt))
    total = int(cnt.sum())
    device = means2d.device
    ids = torch.repeat_interleave(torch.arange(C * N, device=device), cnt)
    starts = torch.cumsum(cnt, 0) - cnt
    off = torch.arange(total, device=device) - starts[ids]
    w = wdt[ids]
    tx = tx0[ids] + off % w.clamp_min(1)
    ty = ty0[ids] + off // w.clamp_min(1)
    view = ids // N
    gtile = view * (TW * TH) + ty * TW + tx
    # Stable sorts: depth first, then tile, reproduce gsplat's (image | tile | depth) key order.
    order = torch.sort(depths.reshape(-1)[ids], stable=True).indices
    order = order[torch.sort(gtile[order], stable=True).indices]
    flat_ids = ids[order]
    tile_counts = torch.bincount(gtile, minlength=C * TW * TH)
    tile_starts = torch.cumsum(tile_counts, 0) - tile_counts
    return flat_ids, tile_starts, tile_counts


def _alpha_block(pix, means, conics, opac, valid):
    """alpha [T, P, k] (0 where skipped) of k Gaussians at [T, P] pixels."""
    dx = means[:, None, :, 0] - pix[:, :, None, 0]
    dy = means[:, None, :, 1] - pix[:, :, None, 1]
    a = conics[:, None, :, 0]
    b = conics[:, None, :, 1]
    c = conics[:, None, :, 2]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp_max(opac[:, None, :] * torch.exp(-sigma), ALPHA_MAX)
    keep = valid[:, None, :] & (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
    return torch.where(keep, alpha, torch.zeros_like(alpha))


def _composite_chunk(pix, means, conics, opac, feats, valid, bg, block: int = BLOCK):
    """Composite [T, P] pixels against [T, K] depth-sorted Gaussians, front to back.

    pix [T, P, 2] gsplat coords; means [T, K, 2] gsplat coords; conics [T, K, 3];
    opac [T, K]; feats [T, K, D]; valid [T, K] bool; bg [T, D].
    Gaussians are consumed ``block`` at a time; tiles whose pixels have all reached the
    transmittance floor drop out (gsplat's early stop), which bounds the work in dense tiles.
    Returns out [T, P, D], alpha [T, P].
    """
    Tn, P = pix.shape[:2]
    K, D = feats.shape[1], feats.shape[2]
    acc = torch.zeros(Tn, P, D, dtype=feats.dtype, device=feats.device)
    trans = torch.ones(Tn, P, dtype=feats.dtype, device=feats.device)
    done = torch.zeros(Tn, P, dtype=torch.bool, device=feats.device)
    act = torch.arange(Tn, device=feats.device)
    for k0 in range(0, K, block):
        k1 = min(K, k0 + block)
        if k0 > 0:
            with torch.no_grad():
                keep_tiles = ~done[act].all(-1) & valid[act, k0]
            if not bool(keep_tiles.all()):
                act = act[keep_tiles]
                if act.numel() == 0:
                    break
        full = act.numel() == Tn
        sl = (slice(None), slice(k0, k1))
        if full:
            alpha = _alpha_block(pix, means[sl], conics[sl], opac[sl], valid[sl])
            t_run = trans
        else:
            alpha = _alpha_block(pix[act], means[act, k0:k1], conics[act, k0:k1],
                                 opac[act, k0:k1], valid[act, k0:k1])
            t_run = trans[act]
        with torch.no_grad():
            was_done = done if full else done[act]
            t_all = t_run[..., None] * torch.cumprod(1 - alpha, dim=-1)
            include = (t_all > TRANSMITTANCE_MIN) & ~was_done[..., None]
            now_done = was_done | (t_all[..., -1] <= TRANSMITTANCE_MIN)
        alpha = torch.where(include, alpha, torch.zeros_like(alpha))
        t_incl = torch.cumprod(1 - alpha, dim=-1)
        t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)
        w = alpha * t_excl * t_run[..., None]  # [T', P, k]
        f = feats[:, k0:k1] if full else feats[act, k0:k1]
        contrib = torch.bmm(w, f)
        t_new = t_run * t_incl[..., -1]
        if full:
            acc = acc + contrib
            trans = t_new
            done = now_done
        else:
            acc = acc.index_add(0, act, contrib)
            trans = trans.index_copy(0, act, t_new)
            done = done.index_copy(0, act, now_done)
    out = acc + trans[..., None] * bg[:, None, :]
    return out, 1 - trans


def _chunks(means2d, radii, depths, width, height, tile_size, max_elements):
    """Per-chunk gather indices (no grad): list of dicts, plus tile grid sizes."""
    device = means2d.device
    TW = math.ceil(width / tile_size)
    TH = math.ceil(height / tile_size)
    TT = TW * TH
    P = tile_size * tile_size
    flat_ids, tile_starts, tile_counts = tile_intersections(means2d, radii, depths, width, height,
                                                           tile_size)
    ly, lx = torch.meshgrid(torch.arange(tile_size, device=device),
                            torch.arange(tile_size, device=device), indexing="ij")
    ly, lx = ly.reshape(-1), lx.reshape(-1)  # [P]
    tiles = torch.nonzero(tile_counts > 0).reshape(-1)
    out = []
    if tiles.numel() == 0:
        return out
    srt = torch.sort(tile_counts[tiles], descending=True)
    tiles, counts_list = tiles[srt.indices], srt.values.tolist()
    i, n_tiles = 0, len(counts_list)
    while i < n_tiles:
        K = counts_list[i]
        # The live block is [T, P, BLOCK]; the gathered per-tile lists [T, K] are small.
        T = max(1, min(n_tiles - i, max_elements // (P * min(K, BLOCK))))
        tsel = tiles[i:i + T]
        i += T
        kk = torch.arange(K, device=device)
        valid = kk[None, :] < tile_counts[tsel][:, None]  # [T, K]
        idx = (tile_starts[tsel][:, None] + kk[None, :]).clamp_max(max(0, flat_ids.numel() - 1))
        gid = torch.where(valid, flat_ids[idx], torch.zeros_like(idx))  # [T, K] into C*N
        view = tsel // TT
        local = tsel % TT
        px = (local % TW)[:, None] * tile_size + lx[None, :]  # [T, P]
        py = (local // TW)[:, None] * tile_size + ly[None, :]
        inside = (px < width) & (py < height)
        pid = (view[:, None] * height + py) * width + px
        out.append(dict(gid=gid, valid=valid, view=view, px=px, py=py, inside=inside, pid=pid))
    return out


def _blocks(pix, means, conics, opac, valid, block=BLOCK):
    """Front-to-back Gaussian blocks with gsplat's skip/stop rules (no grad).

    Yields ``(act, k0, k1, alpha, t_run)``: active tile indices (None = all), the block
    range, alpha [T', P, k] with skipped/stopped entries zeroed, transmittance before the
    block [T', P]. The caller must send the block's final transmittance back via ``send``.
    """
    Tn, P = pix.shape[:2]
    K = means.shape[1]
    trans = torch.ones(Tn, P, dtype=pix.dtype, device=pix.device)
    done = torch.zeros(Tn, P, dtype=torch.bool, device=pix.device)
    act = torch.arange(Tn, device=pix.device)
    for k0 in range(0, K, block):
        k1 = min(K, k0 + block)
        if k0 > 0:
            keep_tiles = ~done[act].all(-1) & valid[act, k0]
            if not bool(keep_tiles.all()):
                act = act[keep_tiles]
                if act.numel() == 0:
                    break
        full = act.numel() == Tn
        if full:
            alpha = _alpha_block(pix, means[:, k0:k1], conics[:, k0:k1], opac[:, k0:k1], valid[:, k0:k1])
            t_run, was_done = trans, done
        else:
            alpha = _alpha_block(pix[act], means[act, k0:k1], conics[act, k0:k1], opac[act, k0:k1],
                                 valid[act, k0:k1])
            t_run, was_done = trans[act], done[act]
        t_all = t_run[..., None] * torch.cumprod(1 - alpha, dim=-1)
        include = (t_all > TRANSMITTANCE_MIN) & ~was_done[..., None]
        now_done = was_done | (t_all[..., -1] <= TRANSMITTANCE_MIN)
        alpha = alpha * include
        t_new = yield (None if full else act), k0, k1, alpha, t_run
        if full:
            trans, done = t_new, now_done
        else:
            trans = trans.index_copy(0, act, t_new)
            done = done.index_copy(0, act, now_done)


def _forward_chunk(pix, means, conics, opac, feats, valid, bg, record=None):
    """out [T, P, D], final transmittance [T, P] (no grad).

    ``record``: a list that receives each block's (act, k0, k1, alpha, t_run) so that the
    backward pass can skip recomputing them.
    """
    Tn, P = pix.shape[:2]
    acc = torch.zeros(Tn, P, feats.shape[-1], dtype=feats.dtype, device=feats.device)
    trans = torch.ones(Tn, P, dtype=feats.dtype, device=feats.device)
    gen = _blocks(pix, means, conics, opac, valid)
    msg = None
    while True:
        try:
            act, k0, k1, alpha, t_run = gen.send(msg)
        except StopIteration:
            break
        if record is not None:
            record.append((act, k0, k1, alpha, t_run))
        t_incl = torch.cumprod(1 - alpha, dim=-1)
        t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)
        w = alpha * t_excl * t_run[..., None]
        f = feats[:, k0:k1] if act is None else feats[act, k0:k1]
        t_new = t_run * t_incl[..., -1]
        if act is None:
            acc += torch.bmm(w, f)
            trans = t_new
        else:
            acc.index_add_(0, act, torch.bmm(w, f))
            trans = trans.index_copy(0, act, t_new)
        msg = t_new
    return acc + trans[..., None] * bg[:, None, :], trans


def _replay(blocks):
    """Feed recorded forward blocks through the generator protocol of :func:`_blocks`."""
    for b in blocks:
        yield b


def _backward_chunk(pix, means, conics, opac, feats, valid, bg, out, trans_final, g_out, g_alpha,
                    blocks=None):
    """Analytic gradients of one chunk (front to back, suffix sums from the known totals).

    With w_k = alpha_k T_k and S_k = sum_{j>k} w_j f_j + T_final bg:
    dL/dalpha_k = T_k f_k.g - (S_k.g - gA T_final) / (1 - alpha_k), dL/df_k = w_k g.
    Returns grads for means [T,K,2], conics [T,K,3], opac [T,K], feats [T,K,D], bg [T,D].
    """
    Tn, P = pix.shape[:2]
    g_means = torch.zeros_like(means)
    g_con = torch.zeros_like(conics)
    g_op = torch.zeros_like(opac)
    g_feat = torch.zeros_like(feats)
    g_bg = (trans_final[..., None] * g_out).sum(1)
    bg_g = (bg[:, None, :] * g_out).sum(-1)  # [T, P]
    total = (out * g_out).sum(-1) - trans_final * bg_g  # sum_k w_k f_k.g
    tail = trans_final * bg_g - g_alpha * trans_final  # [T, P]
    prefix = torch.zeros(Tn, P, dtype=feats.dtype, device=feats.device)
    gen = _blocks(pix, means, conics, opac, valid) if blocks is None else _replay(blocks)
    msg = None
    while True:
        try:
            act, k0, k1, alpha, t_run = gen.send(msg)
        except StopIteration:
            break
        sel = (slice(None),) if act is None else (act,)
        pm = pix if act is None else pix[act]
        m = means[sel + (slice(k0, k1),)]
        cn = conics[sel + (slice(k0, k1),)]
        o = opac[sel + (slice(k0, k1),)]
        f = feats[sel + (slice(k0, k1),)]
        g = g_out if act is None else g_out[act]
        one_minus = 1 - alpha
        t_incl = torch.cumprod(one_minus, dim=-1)
        t_excl = torch.cat([torch.ones_like(t_incl[..., :1]), t_incl[..., :-1]], dim=-1)
        tk = t_excl * t_run[..., None]
        w = alpha * tk  # [T', P, k]
        fg = torch.einsum("tpd,tkd->tpk", g, f)
        c = w * fg
        pre = (prefix if act is None else prefix[act])[..., None] + torch.cumsum(c, -1)
        suffix = (total if act is None else total[act])[..., None] - pre
        tl_ = (tail if act is None else tail[act])[..., None]
        d_alpha = tk * fg - (suffix + tl_) / one_minus
        # alpha = min(0.999, o exp(-sigma)): no gradient where skipped or clamped
        live = (alpha > 0) & (alpha < ALPHA_MAX)
        d_alpha = torch.where(live, d_alpha, torch.zeros_like(d_alpha))
        dx = m[:, None, :, 0] - pm[:, :, None, 0]
        dy = m[:, None, :, 1] - pm[:, :, None, 1]
        d_sigma = -alpha * d_alpha
        gf = torch.einsum("tpk,tpd->tkd", w, g)
        go = (d_alpha * alpha).sum(1) / o.clamp_min(1e-30)
        ga = 0.5 * (d_sigma * dx * dx).sum(1)
        gb = (d_sigma * dx * dy).sum(1)
        gc = 0.5 * (d_sigma * dy * dy).sum(1)
        a, b, cc = cn[:, None, :, 0], cn[:, None, :, 1], cn[:, None, :, 2]
        gmx = (d_sigma * (a * dx + b * dy)).sum(1)
        gmy = (d_sigma * (cc * dy + b * dx)).sum(1)
        gm = torch.stack([gmx, gmy], -1)
        gcn = torch.stack([ga, gb, gc], -1)
        if act is None:
            g_means[:, k0:k1] += gm
            g_con[:, k0:k1] += gcn
            g_op[:, k0:k1] += go
            g_feat[:, k0:k1] += gf
            prefix = pre[..., -1]
        else:
            g_means[act, k0:k1] += gm
            g_con[act, k0:k1] += gcn
            g_op[act, k0:k1] += go
            g_feat[act, k0:k1] += gf
            prefix = prefix.index_copy(0, act, pre[..., -1])
        msg = t_run * t_incl[..., -1]
    return g_means, g_con, g_op, g_feat, g_bg


class _RasterizeTorch(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, features, opacities, background, radii, depths, width, height,
                tile_size, max_elements):
        C, N, D = features.shape
        dtype, device = features.dtype, features.device
        chunks = _chunks(means2d.detach(), radii, depths.detach(), width, height, tile_size,
                         max_elements)
        m_flat = (means2d.detach() + GSPLAT_PIXEL_OFFSET).reshape(-1, 2)
        con_flat, op_flat = conics.detach().reshape(-1, 3), opacities.detach().reshape(-1)
        f_flat = features.detach().reshape(-1, D)
        img = background.detach()[:, None, :].expand(C, height * width, D).reshape(-1, D).clone()
        alp = torch.zeros(C * height * width, dtype=dtype, device=device)
        saved = []
        # Keep each block's alpha for the backward pass while it fits the budget.
        budget = [CACHE_ELEMENTS if any(ctx.needs_input_grad[:5]) else 0]
        for ch in chunks:
            pix = torch.stack([ch["px"], ch["py"]], -1).to(dtype) + GSPLAT_PIXEL_OFFSET
            gid = ch["gid"]
            rec = [] if budget[0] > 0 else None
            out, tf = _forward_chunk(pix, m_flat[gid], con_flat[gid], op_flat[gid], f_flat[gid],
                                     ch["valid"], background.detach()[ch["view"]], rec)
            if rec is not None:
                budget[0] -= sum(b[3].numel() for b in rec)
                if budget[0] < 0:
                    rec = None
            ch["blocks"] = rec
            ins = ch["inside"]
            img[ch["pid"][ins]] = out[ins]
            alp[ch["pid"][ins]] = 1 - tf[ins]
            saved.append((out, tf))
        ctx.chunks, ctx.saved_out = chunks, saved
        ctx.save_for_backward(means2d, conics, features, opacities, background)
        ctx.hw = (height, width)
        return img.reshape(C, height, width, D), alp.reshape(C, height, width)

    @staticmethod
    def backward(ctx, g_img, g_alpha):
        means2d, conics, features, opacities, background = ctx.saved_tensors
        C, N, D = features.shape
        H, W = ctx.hw
        dtype = features.dtype
        g_img = (torch.zeros(C, H, W, D, dtype=dtype, device=features.device) if g_img is None
                 else g_img).reshape(-1, D)
        g_alpha = (torch.zeros(C, H, W, dtype=dtype, device=features.device) if g_alpha is None
                   else g_alpha).reshape(-1)
        m_flat = (means2d + GSPLAT_PIXEL_OFFSET).reshape(-1, 2)
        con_flat, op_flat = conics.reshape(-1, 3), opacities.reshape(-1)
        f_flat = features.reshape(-1, D)
        gm = torch.zeros_like(m_flat)
        gc = torch.zeros_like(con_flat)
        go = torch.zeros_like(op_flat)
        gf = torch.zeros_like(f_flat)
        gbg = torch.zeros_like(background)
        # Pixels of tiles no Gaussian touches show the background alone: their whole upstream
        # gradient goes to it (the chunks below cover only the touched tiles).
        untouched = torch.ones(C * H * W, dtype=torch.bool, device=features.device)
        for ch in ctx.chunks:
            untouched[ch["pid"][ch["inside"]]] = False
        gbg += (g_img * untouched[:, None].to(dtype)).reshape(C, H * W, D).sum(1)
        # pixels outside the image belong to no output: zero upstream gradient there
        for ch, (out, tf) in zip(ctx.chunks, ctx.saved_out):
            pix = torch.stack([ch["px"], ch["py"]], -1).to(dtype) + GSPLAT_PIXEL_OFFSET
            gid, ins = ch["gid"], ch["inside"]
            pid = ch["pid"].clamp_max(g_img.shape[0] - 1)
            go_ = torch.where(ins[..., None], g_img[pid], torch.zeros((), dtype=dtype))
            ga_ = torch.where(ins, g_alpha[pid], torch.zeros((), dtype=dtype))
            r = _backward_chunk(pix, m_flat[gid], con_flat[gid], op_flat[gid], f_flat[gid],
                                ch["valid"], background[ch["view"]], out, tf, go_, ga_,
                                ch.get("blocks"))
            v = ch["valid"]
            gm.index_add_(0, gid[v], r[0][v])
            gc.index_add_(0, gid[v], r[1][v])
            go.index_add_(0, gid[v], r[2][v])
            gf.index_add_(0, gid[v], r[3][v])
            gbg.index_add_(0, ch["view"], r[4])
        return (gm.reshape(means2d.shape), gc.reshape(conics.shape), gf.reshape(features.shape),
                go.reshape(opacities.shape), gbg, None, None, None, None, None, None)


def rasterize_torch(means2d: torch.Tensor, conics: torch.Tensor, features: torch.Tensor,
                    opacities: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor,
                    width: int, height: int, background: torch.Tensor | None = None,
                    tile_size: int = TILE_SIZE, max_elements: int = 1 << 22,
                    analytic_backward: bool = True):
    """Rasterize projected Gaussians of C views on the CPU (or any device) with torch ops.

    Args:
        means2d: [C, N, 2] OpenCV-convention pixels. conics: [C, N, 3]. features: [C, N, D].
        opacities: [C, N] in [0, 1]. radii: [C, N, 2] int (0 = culled). depths: [C, N] sort key.
        width, height: image size. background: [C, D] or None (zeros).
        tile_size: tile edge (gsplat uses 16). max_elements: pixel x Gaussian pairs per block.
        analytic_backward: hand-derived backward (recomputing each chunk); False
            differentiates the compositing with autograd (checkpointed chunks), the twin
            used in tests.

    Returns:
        ``(image [C, H, W, D], alpha [C, H, W])``, differentiable w.r.t. means2d, conics,
        features, opacities and background.
    """
    C, N, D = features.shape
    if background is None:
        background = torch.zeros(C, D, dtype=features.dtype, device=features.device)
    if analytic_backward:
        return _RasterizeTorch.apply(means2d, conics, features, opacities.expand(C, N), background,
                                     radii, depths, int(width), int(height), int(tile_size),
                                     int(max_elements))
    return _rasterize_autograd(means2d, conics, features, opacities, radii, depths, width, height,
                               background, tile_size, max_elements)


def _rasterize_autograd(means2d, conics, features, opacities, radii, depths, width, height,
                        background, tile_size=TILE_SIZE, max_elements=1 << 22):
    """The autograd twin: the same chunks as the analytic path, each composited by
    :func:`_composite_chunk` (checkpointed when gradients are needed)."""
    C, N, D = features.shape
    dtype, device = features.dtype, features.device
    if background is None:
        background = torch.zeros(C, D, dtype=dtype, device=device)
    chunks = _chunks(means2d.detach(), radii, depths.detach(), width, height, tile_size, max_elements)

    m_flat = (means2d + GSPLAT_PIXEL_OFFSET).reshape(-1, 2)
    con_flat = conics.reshape(-1, 3)
    op_flat = opacities.reshape(-1)
    f_flat = features.reshape(-1, D)

    # Every pixel starts as background with alpha 0; covered tiles overwrite their pixels.
    img = background[:, None, :].expand(C, height * width, D).reshape(C * height * width, D)
    alp = torch.zeros(C * height * width, dtype=dtype, device=device)
    if not chunks:
        return img.reshape(C, height, width, D), alp.reshape(C, height, width)

    vals, alphas, pix_ids = [], [], []
    use_ckpt = torch.is_grad_enabled() and any(
        t.requires_grad for t in (means2d, conics, features, opacities, background))
    for ch in chunks:
        gid, ins = ch["gid"], ch["inside"]
        pix = torch.stack([ch["px"], ch["py"]], -1).to(dtype) + GSPLAT_PIXEL_OFFSET
        args = (pix, m_flat[gid], con_flat[gid], op_flat[gid], f_flat[gid], ch["valid"], background[ch["view"]])
        if use_ckpt:
            out, a = checkpoint(_composite_chunk, *args, use_reentrant=False)
        else:
            out, a = _composite_chunk(*args)
        vals.append(out[ins])
        alphas.append(a[ins])
        pix_ids.append(ch["pid"][ins])
    pix_ids = torch.cat(pix_ids)
    img = img.index_copy(0, pix_ids, torch.cat(vals))
    alp = alp.index_copy(0, pix_ids, torch.cat(alphas))
    return img.reshape(C, height, width, D), alp.reshape(C, height, width)
