"""VGGT network (facebookresearch/vggt, "VGGT-1B") re-implemented in PyTorch.

The module tree is laid out so that ``VGGT.state_dict()`` has exactly the key
names, shapes and order of the official checkpoint (minus the track head, which
is not implemented; its keys are skipped on purpose by
:func:`colmap_vggtgs.frontend.vggt.weights.load_vggt`).

Conventions used throughout (see ``shared/vggt_reference/README.md``):

* images: ``[B, S, 3, H, W]`` (or ``[S, 3, H, W]``), float in [0, 1], H and W
  multiples of the patch size 14; ``h = H // 14``, ``w = W // 14``.
* tokens per frame: ``P = 5 + h * w`` = camera token, 4 register tokens, patches
  (row-major).  The aggregator outputs ``[B, S, P, 2E]``.
* ``pose_enc`` ``[B, S, 9]`` = ``[t(3), quat xyzw(4), fov_h, fov_w]``, the
  camera-from-world pose of every frame in the frame-0 camera frame (OpenCV
  axes); decode it with :mod:`.pose_encoding`.
* ``depth`` ``[B, S, H, W, 1]`` = z-depth along each camera's optical axis.
"""

from __future__ import annotations

import json
import logging
import math
from contextlib import nullcontext
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

logger = logging.getLogger(__name__)

__all__ = ["VGGTConfig", "VGGT", "Aggregator", "CameraHead", "DPTHead"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
#: number of special tokens (camera + registers) in front of the patches of a frame
PATCH_START_IDX = 5


# ----------------------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VGGTConfig:
    """Architecture and inference options of :class:`VGGT`.

    Defaults are the published VGGT-1B architecture with the camera and depth heads
    enabled (the point head is optional, the track head is not implemented).
    """

    img_size: int = 518
    patch_size: int = 14
    # aggregator (alternating frame / global attention)
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    rope_freq: float = 100.0
    aa_init_values: float = 0.01
    # DINOv2 patch embedding (ViT-L/14 with registers in the 1B model)
    dino_embed_dim: int = 1024
    dino_depth: int = 24
    dino_num_heads: int = 16
    dino_mlp_ratio: float = 4.0
    dino_num_register_tokens: int = 4
    dino_init_values: float = 1.0
    # camera head
    camera_trunk_depth: int = 4
    camera_num_heads: int = 16
    camera_mlp_ratio: float = 4.0
    camera_init_values: float = 0.01
    camera_iterations: int = 4
    # DPT heads
    dpt_features: int = 256
    dpt_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    dpt_layer_idx: tuple[int, int, int, int] = (4, 11, 17, 23)
    # which heads exist
    enable_camera: bool = True
    enable_depth: bool = True
    enable_point: bool = False
    enable_track: bool = False
    # inference
    frames_chunk_size: int | None = 8

    def __post_init__(self) -> None:
        if self.embed_dim != self.dino_embed_dim:
            raise ValueError("embed_dim must equal dino_embed_dim (patch tokens feed the aggregator)")
        if self.embed_dim % self.num_heads or (self.embed_dim // self.num_heads) % 4:
            raise ValueError("embed_dim / num_heads must be a multiple of 4 (2-D RoPE)")
        if any(not 0 <= i < self.depth for i in self.dpt_layer_idx):
            raise ValueError(f"dpt_layer_idx {self.dpt_layer_idx} out of range for depth {self.depth}")

    @classmethod
    def tiny(cls, **overrides: Any) -> "VGGTConfig":
        """The tiny test configuration of ``shared/vggt_reference/tiny_config.json``."""
        base = cls(
            embed_dim=128,
            depth=4,
            num_heads=2,
            dino_embed_dim=128,
            dino_depth=2,
            dino_num_heads=2,
            camera_trunk_depth=2,
            camera_num_heads=2,
            dpt_features=32,
            dpt_out_channels=(16, 32, 64, 64),
            dpt_layer_idx=(0, 1, 2, 3),
        )
        return replace(base, **overrides)

    @classmethod
    def from_reference_json(cls, path: str | Path, **overrides: Any) -> "VGGTConfig":
        """Build a config from a ``tiny_config.json``-style file (``modules.*.kwargs``)."""
        data = json.loads(Path(path).read_text())
        mods = data["modules"]
        agg = mods["aggregator"]["kwargs"]
        dino = mods["aggregator.patch_embed"]["kwargs"]
        cam = mods.get("camera_head") and mods["camera_head"]["kwargs"]
        dpt_mod = mods.get("depth_head") or mods.get("point_head")
        dpt = dpt_mod["kwargs"] if dpt_mod else None
        kw: dict[str, Any] = dict(
            img_size=int(agg["img_size"]),
            patch_size=int(agg["patch_size"]),
            embed_dim=int(agg["embed_dim"]),
            depth=int(agg["depth"]),
            num_heads=int(agg["num_heads"]),
            mlp_ratio=float(agg["mlp_ratio"]),
            num_register_tokens=int(agg["num_register_tokens"]),
            rope_freq=float(agg["rope_freq"]),
            aa_init_values=float(agg["init_values"]),
            dino_embed_dim=int(dino["embed_dim"]),
            dino_depth=int(dino["depth"]),
            dino_num_heads=int(dino["num_heads"]),
            dino_mlp_ratio=float(dino["mlp_ratio"]),
            dino_num_register_tokens=int(dino["num_register_tokens"]),
            dino_init_values=float(dino["init_values"]),
            enable_camera=bool(cam),
            enable_depth=bool(mods.get("depth_head")),
            enable_point=bool(mods.get("point_head")),
            enable_track=bool(mods.get("track_head")),
        )
        if cam:
            kw.update(
                camera_trunk_depth=int(cam["trunk_depth"]),
                camera_num_heads=int(cam["num_heads"]),
                camera_mlp_ratio=float(cam["mlp_ratio"]),
                camera_init_values=float(cam["init_values"]),
            )
        if dpt:
            kw.update(
                dpt_features=int(dpt["features"]),
                dpt_out_channels=tuple(int(c) for c in dpt["out_channels"]),
                dpt_layer_idx=tuple(int(i) for i in dpt["intermediate_layer_idx"]),
            )
        kw.update(overrides)
        return cls(**kw)

    def needed_layers(self) -> tuple[int, ...]:
        """Aggregator output layers read by the enabled heads (sorted)."""
        need: set[int] = set()
        if self.enable_camera:
            need.add(self.depth - 1)
        if self.enable_depth or self.enable_point:
            need.update(self.dpt_layer_idx)
        return tuple(sorted(need))

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ----------------------------------------------------------------------------------------
# transformer building blocks
# ----------------------------------------------------------------------------------------


class Mlp(nn.Module):
    """Two-layer MLP with exact (erf) GELU: ``[..., C] -> [..., C_out]``."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel learned scale ``x * gamma``."""

    def __init__(self, dim: int, init_values: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Rope2D:
    """2-D rotary position embedding tables (stateless helper, no parameters).

    Within each attention head of width ``d``, the first ``d/2`` channels are rotated by
    the token's row coordinate and the last ``d/2`` by its column coordinate; in each
    half, channel ``k`` pairs with ``k + d/4`` ("rotate-half") at frequency
    ``base^(-2k/(d/2))``.  Angles are computed in float32.
    """

    @staticmethod
    def tables(pos: Tensor, head_dim: int, base: float) -> tuple[Tensor, Tensor]:
        """Per-token tables for :meth:`apply`.

        Args:
            pos: ``[..., N, 2]`` integer (row, col) positions.
        Returns:
            ``cos, sin_signed`` of shape ``[..., N, head_dim]`` float32, where the sine is
            negated on the channels that receive ``-x_{k+d/4}`` in the rotate-half product.
        """
        half = head_dim // 2
        exponents = torch.arange(0, half, 2, device=pos.device).float() / half
        inv_freq = 1.0 / (float(base) ** exponents)  # [half/2]
        max_pos = int(pos.max().item()) + 1 if pos.numel() else 1
        angles = torch.arange(max_pos, device=pos.device, dtype=torch.float32)[:, None] * inv_freq[None, :]
        angles = torch.cat((angles, angles), dim=-1)  # [max_pos, half]
        cos_t, sin_t = angles.cos(), angles.sin()
        q = head_dim // 4
        sign = torch.ones(half, device=pos.device)
        sign[:q] = -1.0
        sin_s = sin_t * sign
        cos = torch.cat((cos_t[pos[..., 0]], cos_t[pos[..., 1]]), dim=-1)
        sin = torch.cat((sin_s[pos[..., 0]], sin_s[pos[..., 1]]), dim=-1)
        return cos, sin

    @staticmethod
    def apply(x: Tensor, cos: Tensor, sin_signed: Tensor) -> Tensor:
        """Rotate ``x`` ``[B, heads, N, d]`` with tables ``[N, d]`` from :meth:`tables`.

        Per half ``(a, b)`` (quarters of the head): ``out = (a, b) * cos + (b, a) * sin_signed``
        = ``(a cos - b sin, b cos + a sin)``.
        """
        shp = x.shape
        swapped = x.reshape(*shp[:-1], 2, 2, shp[-1] // 4).flip(-2).reshape(shp)
        return x * cos + swapped * sin_signed


class Attention(nn.Module):
    """Multi-head self-attention with optional q/k LayerNorm and 2-D RoPE.

    Input/output ``[B, N, C]``; uses ``F.scaled_dot_product_attention``.
    """

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.q_norm: nn.Module = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm: nn.Module = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        del qkv
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q = Rope2D.apply(q, *rope)
            k = Rope2D.apply(k, *rope)
        if torch.compiler.is_compiling():
            # give the fused attention kernels the standard [B, H, N, D] layout whatever
            # layout Inductor picked for its outputs
            q, k, v = q.contiguous(), k.contiguous(), v.contiguous()
        out = F.scaled_dot_product_attention(q, k, v)
        del q, k, v
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Block(nn.Module):
    """Pre-norm transformer block: ``x += ls1(attn(norm1(x)))``; ``x += ls2(mlp(norm2(x)))``."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float,
        init_values: float,
        norm_eps: float = 1e-5,
        qk_norm: bool = False,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        fn = self.__dict__.get("_compiled_forward")
        if fn is not None:
            return fn(self, x, rope)
        return _block_forward(self, x, rope)


def _block_forward(blk: Block, x: Tensor, rope: tuple[Tensor, Tensor] | None) -> Tensor:
    x = x + blk.ls1(blk.attn(blk.norm1(x), rope))
    x = x + blk.ls2(blk.mlp(blk.norm2(x)))
    return x


# One entry point per block kind, so that torch.compile keeps a separate cache (and
# recompile budget) for each: DINO blocks, frame blocks, global blocks.
def _dino_block_forward(blk: Block, x: Tensor, rope: tuple[Tensor, Tensor] | None) -> Tensor:
    return _block_forward(blk, x, rope)


def _frame_block_forward(blk: Block, x: Tensor, rope: tuple[Tensor, Tensor] | None) -> Tensor:
    return _block_forward(blk, x, rope)


def _global_block_forward(blk: Block, x: Tensor, rope: tuple[Tensor, Tensor] | None) -> Tensor:
    return _block_forward(blk, x, rope)


# ----------------------------------------------------------------------------------------
# DINOv2 patch embedding
# ----------------------------------------------------------------------------------------


class PatchEmbed(nn.Module):
    """14x14 stride-14 conv: ``[N, 3, H, W] -> [N, h*w, C]`` (row-major patches)."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT with register tokens, used as VGGT's patch embedding.

    ``forward`` returns the final-normed patch tokens ``[N, h*w, C]`` (class token and
    DINO registers discarded).
    """

    def __init__(
        self,
        img_size: int,
        patch_size: int,
        embed_dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float,
        num_register_tokens: int,
        init_values: float,
    ):
        super().__init__()
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
        # present in the checkpoint, unused at inference
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim), requires_grad=False)
        self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        self.blocks = nn.ModuleList(
            [Block(embed_dim, num_heads, mlp_ratio, init_values, norm_eps=1e-6) for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)

    def interpolate_pos_embed(self, H: int, W: int) -> Tensor:
        """Positional embedding for an ``H x W`` image: ``[1, 1 + h*w, C]`` float32.

        The stored 37x37 patch grid is resized (bicubic, antialias, align_corners off,
        explicit size) to ``h x w``; skipped only when ``h*w`` equals the stored count and
        ``H == W``.  The class slot is kept as it is.
        """
        h, w = H // self.patch_size, W // self.patch_size
        n_stored = self.pos_embed.shape[1] - 1
        if h * w == n_stored and H == W:
            return self.pos_embed.float()
        pos = self.pos_embed.float()
        dim = pos.shape[-1]
        m = int(math.sqrt(n_stored))
        grid = pos[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=True, align_corners=False)
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, dim)
        return torch.cat((pos[:, :1], grid), dim=1)

    def forward(self, x: Tensor, debug: dict[str, Tensor] | None = None) -> Tensor:
        N, _, H, W = x.shape
        tok = self.patch_embed(x).float()
        tok = torch.cat((self.cls_token.float().expand(N, -1, -1), tok), dim=1)
        pe = self.interpolate_pos_embed(H, W)
        if debug is not None:
            debug["debug.patch_embed.pos_embed_interp"] = pe.detach().clone()
        tok = tok + pe
        del pe
        tok = torch.cat((tok[:, :1], self.register_tokens.float().expand(N, -1, -1), tok[:, 1:]), dim=1)
        for blk in self.blocks:
            tok = blk(tok)
        tok = self.norm(tok)
        return tok[:, 1 + self.num_register_tokens :]


# ----------------------------------------------------------------------------------------
# aggregator
# ----------------------------------------------------------------------------------------


def _slot_expand(token: Tensor, B: int, S: int) -> Tensor:
    """``[1, 2, n, C]`` -> ``[B*S, n, C]``: slot 0 for frame 0, slot 1 for frames 1..S-1."""
    first = token[:, 0:1].expand(B, 1, *token.shape[2:])
    rest = token[:, 1:2].expand(B, S - 1, *token.shape[2:])
    return torch.cat((first, rest), dim=1).reshape(B * S, *token.shape[2:])


def token_positions(h: int, w: int, n_special: int, device: torch.device) -> Tensor:
    """RoPE positions of one frame's tokens: ``[n_special + h*w, 2]`` int64 (row, col).

    Patch (r, c) gets (r + 1, c + 1); the special tokens get (0, 0).
    """
    rows = torch.arange(h, device=device).repeat_interleave(w)
    cols = torch.arange(w, device=device).repeat(h)
    patch = torch.stack((rows, cols), dim=-1) + 1
    return torch.cat((torch.zeros(n_special, 2, dtype=torch.long, device=device), patch), dim=0)


class Aggregator(nn.Module):
    """DINOv2 patch embedding + alternating frame/global attention.

    ``forward(images [B,S,3,H,W])`` returns a list of ``depth`` entries, entry i being the
    concatenation ``[frame-block-i out, global-block-i out]`` ``[B, S, P, 2E]`` (float32),
    or ``None`` for layers not requested in ``keep_layers``.
    """

    def __init__(self, cfg: VGGTConfig):
        super().__init__()
        self.patch_size = cfg.patch_size
        self.depth = cfg.depth
        self.rope_freq = cfg.rope_freq
        self.head_dim = cfg.embed_dim // cfg.num_heads
        E = cfg.embed_dim
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, E))
        self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.num_register_tokens, E))
        self.patch_start_idx = 1 + cfg.num_register_tokens
        self.patch_embed = DinoVisionTransformer(
            img_size=cfg.img_size,
            patch_size=cfg.patch_size,
            embed_dim=cfg.dino_embed_dim,
            depth=cfg.dino_depth,
            num_heads=cfg.dino_num_heads,
            mlp_ratio=cfg.dino_mlp_ratio,
            num_register_tokens=cfg.dino_num_register_tokens,
            init_values=cfg.dino_init_values,
        )

        def mk() -> Block:
            return Block(E, cfg.num_heads, cfg.mlp_ratio, cfg.aa_init_values, norm_eps=1e-5, qk_norm=True)

        self.frame_blocks = nn.ModuleList([mk() for _ in range(cfg.depth)])
        self.global_blocks = nn.ModuleList([mk() for _ in range(cfg.depth)])

    def forward(
        self,
        images: Tensor,
        keep_layers: set[int] | None = None,
        debug: dict[str, Tensor] | None = None,
    ) -> list[Tensor | None]:
        B, S, C_in, H, W = images.shape
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of {self.patch_size}")
        dev = images.device
        mean = torch.tensor(_IMAGENET_MEAN, device=dev, dtype=images.dtype).view(1, 1, 3, 1, 1)
        std = torch.tensor(_IMAGENET_STD, device=dev, dtype=images.dtype).view(1, 1, 3, 1, 1)
        x = ((images - mean) / std).reshape(B * S, C_in, H, W)
        patches = self.patch_embed(x, debug=debug)  # [B*S, h*w, E]
        del x
        if debug is not None:
            debug["debug.patch_embed.x_norm_patchtokens"] = patches.detach().clone()
        tokens = torch.cat(
            (
                _slot_expand(self.camera_token.float(), B, S),
                _slot_expand(self.register_token.float(), B, S),
                patches,
            ),
            dim=1,
        )  # [B*S, P, E]
        del patches
        P, E = tokens.shape[1], tokens.shape[2]
        h, w = H // self.patch_size, W // self.patch_size
        pos = token_positions(h, w, self.patch_start_idx, dev)  # [P, 2]
        if debug is not None:
            debug["debug.pos"] = pos.unsqueeze(0).expand(B * S, -1, -1).clone()
            debug["debug.tokens_in"] = tokens.detach().clone()
        rope_frame = Rope2D.tables(pos, self.head_dim, self.rope_freq)  # [P, d] each
        rope_global = (rope_frame[0].repeat(S, 1), rope_frame[1].repeat(S, 1))  # [S*P, d]

        outputs: list[Tensor | None] = []
        for i in range(self.depth):
            tokens = self.frame_blocks[i](tokens.view(B * S, P, E), rope_frame)
            frame_out = tokens.view(B, S, P, E) if keep_layers is None or i in keep_layers else None
            tokens = self.global_blocks[i](tokens.view(B, S * P, E), rope_global)
            if frame_out is not None:
                outputs.append(torch.cat((frame_out, tokens.view(B, S, P, E)), dim=-1))
            else:
                outputs.append(None)
            del frame_out
        return outputs


# ----------------------------------------------------------------------------------------
# camera head
# ----------------------------------------------------------------------------------------


class CameraHead(nn.Module):
    """Iterative camera head: camera tokens ``[B, S, 2E]`` -> pose encodings ``[B, S, 9]``.

    Each iteration conditions (adaLN-style) on the running *un-activated* pose sum and
    outputs its activated version (FoV through ReLU).
    """

    target_dim = 9

    def __init__(self, dim_in: int, trunk_depth: int, num_heads: int, mlp_ratio: float, init_values: float):
        super().__init__()
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, self.target_dim))
        self.trunk = nn.Sequential(
            *[Block(dim_in, num_heads, mlp_ratio, init_values, norm_eps=1e-5) for _ in range(trunk_depth)]
        )
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.embed_pose = nn.Linear(self.target_dim, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, self.target_dim)

    @staticmethod
    def activate(p: Tensor) -> Tensor:
        """absT_quaR_FoV activation: translation/quaternion linear, FoV ReLU."""
        return torch.cat((p[..., :7], F.relu(p[..., 7:])), dim=-1)

    def forward(
        self, last_tokens: Tensor, num_iterations: int = 4, debug: dict[str, Tensor] | None = None
    ) -> list[Tensor]:
        """Args: last_tokens ``[B, S, P, 2E]`` (last aggregator layer). Returns a list of
        ``num_iterations`` pose encodings ``[B, S, 9]``."""
        c = self.token_norm(last_tokens[:, :, 0].float())
        if debug is not None:
            debug["debug.camera_head.token_norm_out"] = c.detach().clone()
        B, S, _ = c.shape
        c_norm = self.adaln_norm(c)
        p: Tensor | None = None
        out: list[Tensor] = []
        for _ in range(num_iterations):
            if p is None:
                cond = self.embed_pose(self.empty_pose_tokens.expand(B, S, -1))
            else:
                cond = self.embed_pose(p.detach())
            shift, scale, gate = self.poseLN_modulation(cond).chunk(3, dim=-1)
            x = gate * (c_norm * (1 + scale) + shift) + c
            x = self.trunk(x)
            delta = self.pose_branch(self.trunk_norm(x))
            p = delta if p is None else p + delta
            out.append(self.activate(p))
        return out


# ----------------------------------------------------------------------------------------
# DPT head
# ----------------------------------------------------------------------------------------


def uv_embedding(n_w: int, n_h: int, C: int, aspect: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """DPT UV positional embedding ``[C, n_h, n_w]`` (already scaled by 0.1).

    ``aspect`` = W / H of the input image.  The u/v grid is built in ``dtype``; the
    products and sin/cos are evaluated in float64 and cast back.
    """
    diag = (aspect**2 + 1.0) ** 0.5
    span_x = aspect / diag
    span_y = 1.0 / diag
    left_x = -span_x * (n_w - 1) / n_w
    right_x = span_x * (n_w - 1) / n_w
    top_y = -span_y * (n_h - 1) / n_h
    bottom_y = span_y * (n_h - 1) / n_h
    u = torch.linspace(left_x, right_x, steps=n_w, dtype=dtype, device=device)
    v = torch.linspace(top_y, bottom_y, steps=n_h, dtype=dtype, device=device)
    q = C // 4
    omega = torch.arange(q, dtype=torch.float64, device=device)
    omega = omega / (C / 4.0)
    omega = 1.0 / 100.0**omega  # [q]
    au = u.double()[:, None] * omega[None, :]  # [n_w, q]
    av = v.double()[:, None] * omega[None, :]  # [n_h, q]
    emb_u = torch.cat((au.sin(), au.cos()), dim=-1).to(torch.float32)  # [n_w, C/2]
    emb_v = torch.cat((av.sin(), av.cos()), dim=-1).to(torch.float32)  # [n_h, C/2]
    emb = torch.cat(
        (emb_u[None, :, :].expand(n_h, -1, -1), emb_v[:, None, :].expand(-1, n_w, -1)), dim=-1
    )  # [n_h, n_w, C]
    return (emb * 0.1).permute(2, 0, 1).to(dtype)


class ResidualConvUnit(nn.Module):
    """``conv2(relu(conv1(relu(x)))) + relu(x)`` (the reference's in-place ReLU quirk)."""

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, 1, 1, bias=True)
        self.conv2 = nn.Conv2d(features, features, 3, 1, 1, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return self.conv2(F.relu(self.conv1(x))) + x


class FeatureFusionBlock(nn.Module):
    """RefineNet-style fusion: ``out = RCU2(x + RCU1(skip))``, bilinear resize
    (align_corners=True), then a 1x1 conv."""

    def __init__(self, features: int, has_residual: bool):
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1, 1, 0, bias=True)
        self.has_residual = has_residual
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor | None = None, size: tuple[int, int] | None = None) -> Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class _Scratch(nn.Module):
    def __init__(self, in_channels: tuple[int, ...], features: int, output_dim: int):
        super().__init__()
        self.layer1_rn = nn.Conv2d(in_channels[0], features, 3, 1, 1, bias=False)
        self.layer2_rn = nn.Conv2d(in_channels[1], features, 3, 1, 1, bias=False)
        self.layer3_rn = nn.Conv2d(in_channels[2], features, 3, 1, 1, bias=False)
        self.layer4_rn = nn.Conv2d(in_channels[3], features, 3, 1, 1, bias=False)
        self.refinenet1 = FeatureFusionBlock(features, has_residual=True)
        self.refinenet2 = FeatureFusionBlock(features, has_residual=True)
        self.refinenet3 = FeatureFusionBlock(features, has_residual=True)
        self.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, 1, 1)
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(32, output_dim, 1, 1, 0),
        )


class DPTHead(nn.Module):
    """DPT dense head: 4 aggregator layers -> per-pixel values + confidence.

    ``activation`` ``"exp"`` (depth, 1 value channel) or ``"inv_log"`` (points, 3 value
    channels); confidence is ``1 + exp(y_last)``.
    """

    def __init__(
        self,
        dim_in: int,
        patch_size: int,
        features: int,
        out_channels: tuple[int, int, int, int],
        layer_idx: tuple[int, int, int, int],
        output_dim: int,
        activation: str,
        name: str,
    ):
        super().__init__()
        self.patch_size = patch_size
        self.layer_idx = tuple(layer_idx)
        self.activation = activation
        self.name = name
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList([nn.Conv2d(dim_in, oc, 1, 1, 0) for oc in out_channels])
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(out_channels[0], out_channels[0], kernel_size=4, stride=4, padding=0),
                nn.ConvTranspose2d(out_channels[1], out_channels[1], kernel_size=2, stride=2, padding=0),
                nn.Identity(),
                nn.Conv2d(out_channels[3], out_channels[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = _Scratch(tuple(out_channels), features, output_dim)

    def _add_uv(self, x: Tensor, aspect: float) -> Tensor:
        pe = uv_embedding(x.shape[-1], x.shape[-2], x.shape[1], aspect, x.dtype, x.device)
        if torch.is_grad_enabled():
            return x + pe
        return x.add_(pe)

    def _forward_chunk(
        self, tokens: list[Tensor | None], s0: int, s1: int, H: int, W: int, debug: dict[str, list[Tensor]] | None
    ) -> tuple[Tensor, Tensor]:
        ps = self.patch_size
        h, w = H // ps, W // ps
        aspect = W / H
        feats = []
        B = 0
        for j, li in enumerate(self.layer_idx):
            t = tokens[li]
            assert t is not None, f"aggregator layer {li} was not kept"
            B = t.shape[0]
            x = t[:, s0:s1, PATCH_START_IDX:].float()
            x = self.norm(x.reshape(-1, x.shape[-2], x.shape[-1]))  # [N, h*w, 2E]
            x = x.permute(0, 2, 1).reshape(x.shape[0], x.shape[-1], h, w)
            x = self.projects[j](x)
            x = self._add_uv(x, aspect)
            feats.append(self.resize_layers[j](x))
            del x
        sc = self.scratch
        l1, l2, l3, l4 = feats
        del feats
        l1 = sc.layer1_rn(l1)
        l2 = sc.layer2_rn(l2)
        l3 = sc.layer3_rn(l3)
        out = sc.refinenet4(sc.layer4_rn(l4), size=tuple(l3.shape[2:]))
        del l4
        out = sc.refinenet3(out, l3, size=tuple(l2.shape[2:]))
        del l3
        out = sc.refinenet2(out, l2, size=tuple(l1.shape[2:]))
        del l2
        out = sc.refinenet1(out, l1)
        del l1
        out = sc.output_conv1(out)
        out = F.interpolate(out, size=(h * ps, w * ps), mode="bilinear", align_corners=True)
        out = self._add_uv(out, aspect)
        if debug is not None:
            debug[f"debug.{self.name}.output_conv2_in"].append(out.detach().clone())
        out = sc.output_conv2(out)  # [N, C_out, H, W]
        if debug is not None:
            debug[f"debug.{self.name}.raw_logits"].append(out.detach().clone())
        y = out.permute(0, 2, 3, 1)  # [N, H, W, C_out]
        del out
        vals, conf_logit = y[..., :-1], y[..., -1]
        if self.activation == "exp":
            vals = torch.exp(vals)
        elif self.activation == "inv_log":
            vals = torch.sign(vals) * torch.expm1(torch.abs(vals))
        else:  # pragma: no cover - constructor only uses the two above
            raise ValueError(self.activation)
        conf = 1 + torch.exp(conf_logit)
        n = s1 - s0
        return vals.reshape(B, n, *vals.shape[1:]), conf.reshape(B, n, *conf.shape[1:])

    def forward(
        self,
        tokens: list[Tensor | None],
        image_hw: tuple[int, int],
        frames_chunk_size: int | None = 8,
        debug: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Args: tokens: aggregator outputs (``[B, S, P, 2E]`` at ``layer_idx``);
        image_hw: (H, W) of the model input.  Returns values ``[B, S, H, W, C]`` and
        confidence ``[B, S, H, W]`` (float32).  Frames are processed in chunks."""
        H, W = image_hw
        t0 = tokens[self.layer_idx[0]]
        assert t0 is not None
        B, S = t0.shape[:2]
        step = S if not frames_chunk_size or frames_chunk_size >= S else int(frames_chunk_size)
        dbg: dict[str, list[Tensor]] | None = None
        if debug is not None:
            dbg = {f"debug.{self.name}.output_conv2_in": [], f"debug.{self.name}.raw_logits": []}
        vals, confs = [], []
        for s0 in range(0, S, step):
            v, c = self._forward_chunk(tokens, s0, min(S, s0 + step), H, W, dbg)
            vals.append(v)
            confs.append(c)
        if debug is not None and dbg is not None:
            for k, lst in dbg.items():
                # chunks are [B*n, ...] per chunk; regroup as [B, S, ...] -> [B*S, ...]
                parts = [t.reshape(B, -1, *t.shape[1:]) for t in lst]
                full = torch.cat(parts, dim=1)
                debug[k] = full.reshape(B * S, *full.shape[2:])
        v = vals[0] if len(vals) == 1 else torch.cat(vals, dim=1)
        c = confs[0] if len(confs) == 1 else torch.cat(confs, dim=1)
        return v, c


# ----------------------------------------------------------------------------------------
# full model
# ----------------------------------------------------------------------------------------


class VGGT(nn.Module):
    """VGGT: images -> cameras, depth maps (and optionally point maps).

    Build with ``VGGT(VGGTConfig())`` (1B) or ``VGGT(VGGTConfig.tiny())``; load weights with
    :func:`colmap_vggtgs.frontend.vggt.weights.load_vggt`.
    """

    def __init__(self, config: VGGTConfig | None = None):
        super().__init__()
        cfg = config or VGGTConfig()
        if cfg.enable_track:
            raise NotImplementedError(
                "the VGGT track head is not implemented; build with enable_track=False "
                "(its checkpoint keys are skipped when loading)"
            )
        self.config = cfg
        two_e = 2 * cfg.embed_dim
        self.aggregator = Aggregator(cfg)
        self.camera_head = (
            CameraHead(two_e, cfg.camera_trunk_depth, cfg.camera_num_heads, cfg.camera_mlp_ratio, cfg.camera_init_values)
            if cfg.enable_camera
            else None
        )
        dpt_kw = dict(
            dim_in=two_e,
            patch_size=cfg.patch_size,
            features=cfg.dpt_features,
            out_channels=cfg.dpt_out_channels,
            layer_idx=cfg.dpt_layer_idx,
        )
        self.point_head = (
            DPTHead(**dpt_kw, output_dim=4, activation="inv_log", name="point_head") if cfg.enable_point else None
        )
        self.depth_head = (
            DPTHead(**dpt_kw, output_dim=2, activation="exp", name="depth_head") if cfg.enable_depth else None
        )
        self.track_head = None
        self._init_weights()

    # -- initialisation / precision -----------------------------------------------------

    @torch.no_grad()
    def _init_weights(self) -> None:
        """Reference-like random init (only matters for benchmarks; skipped on meta)."""
        if any(p.is_meta for p in self.parameters()):
            return
        agg = self.aggregator
        nn.init.normal_(agg.camera_token, std=1e-6)
        nn.init.normal_(agg.register_token, std=1e-6)
        pe = agg.patch_embed
        nn.init.trunc_normal_(pe.pos_embed, std=0.02)
        nn.init.normal_(pe.cls_token, std=1e-6)
        nn.init.normal_(pe.register_tokens, std=1e-6)
        for m in pe.blocks.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def compile_blocks(self, **compile_kwargs: Any) -> "VGGT":
        """``torch.compile`` the aggregator's transformer blocks (DINO, frame, global).

        Inductor fuses the memory-bound parts (LayerNorms incl. q/k norm, RoPE, casts,
        GELU, LayerScale + residual) around the matmuls and SDPA.  One graph is shared by
        all blocks of a kind (DINO / frame / global); the first calls compile (tens of
        seconds; with the default automatic dynamic shapes, a second window size makes the
        frame-count dimension dynamic instead of recompiling for every size).  Needs a
        working Triton; numerics change only at rounding level.  ``compile_kwargs`` go to
        ``torch.compile``.  Opt-in and experimental: faster (docs/benchmarks.md) but not yet
        validated over many window sizes (see ``examples/bench_vggt.py --compile --verify``).
        """
        agg = self.aggregator
        for fn, blocks in (
            (_dino_block_forward, agg.patch_embed.blocks),
            (_frame_block_forward, agg.frame_blocks),
            (_global_block_forward, agg.global_blocks),
        ):
            compiled = torch.compile(fn, **compile_kwargs)
            for blk in blocks:
                blk.__dict__["_compiled_forward"] = compiled
        return self

    def aggregator_weight_dtype(self) -> torch.dtype:
        return self.aggregator.frame_blocks[0].attn.qkv.weight.dtype

    def cast_aggregator_(self, dtype: torch.dtype = torch.bfloat16) -> "VGGT":
        """Store the aggregator's Linear/Conv weights in ``dtype`` (in place).

        Norms, LayerScale gammas, tokens and positional embeddings stay float32, so under
        autocast the numerics equal the reference demo's (aggregator autocast to bf16,
        float32 residual stream); this only saves the memory of float32 masters and of the
        per-call casts.  The heads stay float32.  ``forward`` then always runs the
        aggregator under autocast to this dtype.
        """
        for m in self.aggregator.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d)):
                m.to(dtype)
        return self

    # -- forward ------------------------------------------------------------------------

    def aggregate(
        self,
        images: Tensor,
        *,
        autocast_dtype: torch.dtype | None = None,
        keep_all_layers: bool = False,
        debug: dict[str, Tensor] | None = None,
    ) -> list[Tensor | None]:
        """Run only the aggregator on ``images [B, S, 3, H, W]`` (see :meth:`forward`).

        Returns the list of ``depth`` outputs ``[B, S, P, 2E]`` float32, ``None`` for the
        layers no enabled head reads (unless ``keep_all_layers``).
        """
        keep = None if keep_all_layers else set(self.config.needed_layers())
        amp = autocast_dtype
        wdt = self.aggregator_weight_dtype()
        if amp is None and wdt != torch.float32:
            amp = wdt
        if amp is None or amp == torch.float32:
            ctx: Any = nullcontext()
        else:
            ctx = torch.autocast(device_type=images.device.type, dtype=amp)
        with ctx:
            return self.aggregator(images, keep_layers=keep, debug=debug)

    def forward(
        self,
        images: Tensor,
        *,
        autocast_dtype: torch.dtype | None = None,
        frames_chunk_size: int | None | str = "config",
        keep_all_layers: bool = False,
        return_tokens: bool = False,
        debug: dict[str, Tensor] | None = None,
    ) -> dict[str, Any]:
        """Run VGGT.

        Args:
            images: ``[S, 3, H, W]`` or ``[B, S, 3, H, W]`` float in [0, 1] (H, W multiples
                of 14), on the model's device.
            autocast_dtype: run the aggregator under ``torch.autocast`` with this dtype
                (e.g. ``torch.bfloat16`` on CUDA); the heads always run in float32.  If the
                aggregator weights were cast with :meth:`cast_aggregator_`, their dtype is
                used when this is None.
            frames_chunk_size: frames per DPT-head chunk (None = all at once); default
                from the config.
            keep_all_layers: keep all ``depth`` aggregator outputs (reference behaviour);
                by default only the layers read by the enabled heads are kept.
            return_tokens: also return ``aggregated_tokens`` (list, ``None`` for dropped
                layers) and ``patch_start_idx``.
            debug: if a dict is given, intermediate tensors are stored in it under the
                reference's ``debug.*`` names.

        Returns:
            dict with ``pose_enc`` ``[B,S,9]``, ``pose_enc_list`` (list of ``[B,S,9]``),
            ``depth`` ``[B,S,H,W,1]``, ``depth_conf`` ``[B,S,H,W]``, and with the point
            head ``world_points`` ``[B,S,H,W,3]``, ``world_points_conf`` ``[B,S,H,W]``.
        """
        cfg = self.config
        if images.dim() == 4:
            images = images.unsqueeze(0)
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"expected images [S,3,H,W] or [B,S,3,H,W], got {tuple(images.shape)}")
        images = images.float()
        B, S, _, H, W = images.shape
        chunk = cfg.frames_chunk_size if frames_chunk_size == "config" else frames_chunk_size

        tokens = self.aggregate(images, autocast_dtype=autocast_dtype, keep_all_layers=keep_all_layers, debug=debug)

        out: dict[str, Any] = {}
        with torch.autocast(device_type=images.device.type, enabled=False):
            if self.camera_head is not None:
                last = tokens[-1]
                assert last is not None
                plist = self.camera_head(last, num_iterations=cfg.camera_iterations, debug=debug)
                out["pose_enc"] = plist[-1]
                out["pose_enc_list"] = plist
            if self.depth_head is not None:
                d, dc = self.depth_head(tokens, (H, W), frames_chunk_size=chunk, debug=debug)
                out["depth"] = d
                out["depth_conf"] = dc
            if self.point_head is not None:
                p, pc = self.point_head(tokens, (H, W), frames_chunk_size=chunk, debug=debug)
                out["world_points"] = p
                out["world_points_conf"] = pc
        if return_tokens:
            out["aggregated_tokens"] = tokens
            out["patch_start_idx"] = PATCH_START_IDX
        return out
