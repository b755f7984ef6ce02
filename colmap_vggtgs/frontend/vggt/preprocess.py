"""VGGT input preprocessing (the reference loaders) and the inverse geometry mapping.

Pixel convention everywhere: OpenCV, the centre of the top-left pixel is (0, 0) and
pixel ``i`` covers ``[i - 0.5, i + 0.5]``.  A Pillow resize from width ``W0`` to ``W1``
maps pixel centres as ``u1 = (u0 + 0.5) * W1 / W0 - 0.5``.

Geometry of one image through :func:`load_images` (recorded in :class:`PreprocessInfo`):

1. original ``(W0, H0)`` -> Pillow BICUBIC resize -> ``(W1, H1)``;
2. crop mode: rows ``[crop_top, crop_top + 518)`` are kept if ``H1 > 518``;
3. the (cropped) image is placed at ``(pad_left, pad_top)`` inside the white-padded model
   input of size ``input_size = (W, H)``.

So a model pixel ``(u_m, v_m)`` is the resized pixel ``(u_m - pad_left, v_m - pad_top +
crop_top)``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from ...errors import InputError

logger = logging.getLogger(__name__)

__all__ = [
    "PreprocessInfo",
    "ImageLike",
    "load_images",
    "load_and_preprocess_images",
    "load_and_preprocess_images_square",
    "rescale_intrinsics",
    "resample_maps_to_working",
    "working_valid_mask",
]

ImageLike = Union[str, Path, Image.Image, np.ndarray]

TARGET_SIZE = 518
PATCH = 14


@dataclass(frozen=True)
class PreprocessInfo:
    """How one image became a model input (all sizes are (width, height))."""

    orig_size: tuple[int, int]
    resized_size: tuple[int, int]
    crop_top: int
    pad_left: int
    pad_top: int
    input_size: tuple[int, int]
    mode: str

    @property
    def content_size(self) -> tuple[int, int]:
        """(width, height) of the image content inside the model input."""
        W1, H1 = self.resized_size
        if self.mode == "crop" and H1 > TARGET_SIZE:
            H1 = TARGET_SIZE
        return W1, H1

    def content_box(self) -> tuple[int, int, int, int]:
        """Model-input pixel box ``(x0, y0, x1, y1)`` (inclusive) holding image content."""
        wc, hc = self.content_size
        return self.pad_left, self.pad_top, self.pad_left + wc - 1, self.pad_top + hc - 1


def _open_rgb(src: ImageLike) -> Image.Image:
    """Open an image and return it as RGB; RGBA is composited over opaque white."""
    if isinstance(src, (str, Path)):
        try:
            img = Image.open(src)
            img.load()
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read image {src}: {exc}") from exc
    elif isinstance(src, Image.Image):
        img = src
    elif isinstance(src, np.ndarray):
        arr = src
        if arr.dtype != np.uint8:
            raise InputError(f"numpy images must be uint8 RGB(A), got {arr.dtype}")
        img = Image.fromarray(arr)
    else:
        raise InputError(f"unsupported image type {type(src).__name__}")
    if img.mode == "RGBA":
        bg = Image.new("RGBA", img.size, (255, 255, 255, 255))
        img = Image.alpha_composite(bg, img)
    return img.convert("RGB")


def _to_tensor(img: Image.Image) -> Tensor:
    """uint8 RGB PIL image -> float32 ``[3, H, W]`` = code / 255."""
    arr = np.asarray(img, dtype=np.uint8)
    return torch.from_numpy(arr.copy()).permute(2, 0, 1).to(torch.float32).div(255)


def load_images(
    images: Sequence[ImageLike], mode: str = "crop", target_size: int = TARGET_SIZE
) -> tuple[Tensor, list[PreprocessInfo]]:
    """Reference VGGT loader (``load_and_preprocess_images``) that also reports geometry.

    Args:
        images: paths, PIL images or uint8 RGB(A) arrays ``[H, W, 3|4]``.
        mode: ``"crop"`` (width -> 518, height rounded to a multiple of 14 and
            centre-cropped to 518 if larger) or ``"pad"`` (long side -> 518, white-padded
            to 518 x 518).  Mixed sizes are white-padded to the largest H and W.
    Returns:
        ``images [S, 3, H, W]`` float32 in [0, 1] and one :class:`PreprocessInfo` each.
    """
    if len(images) == 0:
        raise InputError("no images to preprocess")
    if mode not in ("crop", "pad"):
        raise InputError(f"preprocess mode must be 'crop' or 'pad', got {mode!r}")
    tensors: list[Tensor] = []
    infos: list[dict] = []
    for src in images:
        img = _open_rgb(src)
        width, height = img.size
        if mode == "pad" and width < height:
            new_h = target_size
            new_w = round(width * (new_h / height) / PATCH) * PATCH
        else:
            new_w = target_size
            new_h = round(height * (new_w / width) / PATCH) * PATCH
        img = img.resize((new_w, new_h), Image.Resampling.BICUBIC)
        t = _to_tensor(img)
        crop_top = 0
        if mode == "crop" and new_h > target_size:
            crop_top = (new_h - target_size) // 2
            t = t[:, crop_top : crop_top + target_size, :]
        pad_l = pad_t = 0
        if mode == "pad":
            hp, wp = target_size - t.shape[1], target_size - t.shape[2]
            if hp > 0 or wp > 0:
                pad_t, pad_l = hp // 2, wp // 2
                t = F.pad(t, (pad_l, wp - pad_l, pad_t, hp - pad_t), mode="constant", value=1.0)
        tensors.append(t)
        infos.append(
            dict(orig_size=(width, height), resized_size=(new_w, new_h), crop_top=crop_top, pad_left=pad_l, pad_top=pad_t)
        )
    shapes = {(t.shape[1], t.shape[2]) for t in tensors}
    if len(shapes) > 1:
        logger.info("images of different sizes %s: padding all to the largest", sorted(shapes))
        max_h = max(s[0] for s in shapes)
        max_w = max(s[1] for s in shapes)
        for i, t in enumerate(tensors):
            hp, wp = max_h - t.shape[1], max_w - t.shape[2]
            if hp > 0 or wp > 0:
                pt, pl = hp // 2, wp // 2
                tensors[i] = F.pad(t, (pl, wp - pl, pt, hp - pt), mode="constant", value=1.0)
                infos[i]["pad_left"] += pl
                infos[i]["pad_top"] += pt
    out = torch.stack(tensors)
    H, W = out.shape[-2:]
    return out, [PreprocessInfo(input_size=(W, H), mode=mode, **d) for d in infos]


def load_and_preprocess_images(
    images: Sequence[ImageLike], mode: str = "crop", target_size: int = TARGET_SIZE
) -> Tensor:
    """Reference loader: ``[S, 3, H, W]`` float32 in [0, 1] (see :func:`load_images`)."""
    return load_images(images, mode=mode, target_size=target_size)[0]


def load_and_preprocess_images_square(
    images: Sequence[ImageLike], target_size: int = 1024
) -> tuple[Tensor, Tensor]:
    """The square loader of the reference COLMAP demo.

    Each image is pasted centred on a black ``max(W, H)`` square and resized (Pillow
    BICUBIC) to ``target_size``.

    Returns:
        ``images [N, 3, T, T]`` float32 in [0, 1] and ``coords [N, 6]`` float32 =
        ``[x1, y1, x2, y2, W, H]``: the original image's box in target pixels and its size.
    """
    if len(images) == 0:
        raise InputError("no images to preprocess")
    tensors, coords = [], []
    for src in images:
        img = _open_rgb(src)
        width, height = img.size
        m = max(width, height)
        left, top = (m - width) // 2, (m - height) // 2
        scale = target_size / m
        coords.append([left * scale, top * scale, (left + width) * scale, (top + height) * scale, width, height])
        sq = Image.new("RGB", (m, m), (0, 0, 0))
        sq.paste(img, (left, top))
        sq = sq.resize((target_size, target_size), Image.Resampling.BICUBIC)
        tensors.append(_to_tensor(sq))
    return torch.stack(tensors), torch.from_numpy(np.array(coords)).float()


# ----------------------------------------------------------------------------------------
# inverse mapping: model input -> working resolution of the original image
# ----------------------------------------------------------------------------------------


def _scales(info: PreprocessInfo, work_size: tuple[int, int]) -> tuple[float, float]:
    """Scale factors resized-image -> working image (sx, sy)."""
    Ww, Hw = work_size
    W1, H1 = info.resized_size
    return Ww / W1, Hw / H1


def rescale_intrinsics(K: Tensor, info: PreprocessInfo, work_size: tuple[int, int]) -> Tensor:
    """Map model-input intrinsics to a working resolution of the original image.

    Args:
        K: ``[..., 3, 3]`` intrinsics in model-input pixels (e.g. from
            :func:`pose_encoding_to_extri_intri` with the model input size).
        info: the image's :class:`PreprocessInfo`.
        work_size: (width, height) of the working image, which covers the whole original
            image (usually the original size scaled uniformly).
    Returns:
        ``[..., 3, 3]`` float intrinsics in working pixels: crop/pad offsets removed, then
        ``f' = f * s`` and ``c' = (c + 0.5) * s - 0.5`` per axis.
    """
    sx, sy = _scales(info, work_size)
    cx_r = K[..., 0, 2] - info.pad_left
    cy_r = K[..., 1, 2] - info.pad_top + info.crop_top
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = (cx_r + 0.5) * sx - 0.5
    out[..., 1, 2] = (cy_r + 0.5) * sy - 0.5
    return out


def _work_to_model_coords(info: PreprocessInfo, work_size: tuple[int, int], device: torch.device) -> tuple[Tensor, Tensor]:
    """Model-input coordinates (u [Ww], v [Hw], float64) of the working pixel centres."""
    Ww, Hw = work_size
    sx, sy = _scales(info, work_size)
    u = (torch.arange(Ww, device=device, dtype=torch.float64) + 0.5) / sx - 0.5 + info.pad_left
    v = (torch.arange(Hw, device=device, dtype=torch.float64) + 0.5) / sy - 0.5 - info.crop_top + info.pad_top
    return u, v


def working_valid_mask(info: PreprocessInfo, work_size: tuple[int, int], device: torch.device | str = "cpu") -> Tensor:
    """``[Hw, Ww]`` bool: working pixels whose centre falls on image content of the model
    input (False e.g. for the rows cut off in crop mode)."""
    u, v = _work_to_model_coords(info, work_size, torch.device(device))
    x0, y0, x1, y1 = info.content_box()
    vu = (u >= x0 - 0.5) & (u <= x1 + 0.5)
    vv = (v >= y0 - 0.5) & (v <= y1 + 0.5)
    return vv[:, None] & vu[None, :]


def resample_maps_to_working(
    maps: Tensor,
    infos: PreprocessInfo | Sequence[PreprocessInfo],
    work_size: tuple[int, int],
    interp: str = "bilinear",
) -> tuple[Tensor, Tensor]:
    """Resample per-frame maps (depth, confidence, points) to a working resolution.

    Args:
        maps: ``[S, H, W]`` or ``[S, H, W, C]`` in model-input pixels (e.g.
            ``depth[0]`` ``[S, H, W, 1]``, ``depth_conf[0]``).
        infos: one :class:`PreprocessInfo` per frame (or one for all).
        work_size: (width, height) of the working image covering the whole original.
        interp: ``"bilinear"`` or ``"nearest"`` (nearest avoids mixing depths across
            discontinuities).
    Returns:
        ``maps_work [S, Hw, Ww(, C)]`` (same dtype) and ``valid [S, Hw, Ww]`` bool.  Invalid
        pixels (no model content, e.g. cropped-off rows) are 0; sampling never reads
        padding (coordinates are clamped to the content box).
    """
    if interp not in ("bilinear", "nearest"):
        raise ValueError(f"interp must be 'bilinear' or 'nearest', got {interp!r}")
    if maps.dim() not in (3, 4):
        raise ValueError(f"maps must be [S,H,W] or [S,H,W,C], got {tuple(maps.shape)}")
    has_c = maps.dim() == 4
    x = maps if has_c else maps[..., None]
    S, H, W, C = x.shape
    info_list = [infos] * S if isinstance(infos, PreprocessInfo) else list(infos)
    if len(info_list) != S:
        raise ValueError(f"{len(info_list)} infos for {S} maps")
    Ww, Hw = work_size
    dev = x.device
    out = torch.zeros((S, Hw, Ww, C), dtype=x.dtype, device=dev)
    valid = torch.zeros((S, Hw, Ww), dtype=torch.bool, device=dev)
    src = x.permute(0, 3, 1, 2)
    for i, info in enumerate(info_list):
        if info.input_size != (W, H):
            raise ValueError(f"map size {(W, H)} differs from the model input size {info.input_size}")
        u, v = _work_to_model_coords(info, work_size, dev)
        x0, y0, x1, y1 = info.content_box()
        m = working_valid_mask(info, work_size, dev)
        uc = u.clamp(x0, x1)
        vc = v.clamp(y0, y1)
        gx = (2 * uc / max(W - 1, 1) - 1).to(torch.float32)
        gy = (2 * vc / max(H - 1, 1) - 1).to(torch.float32)
        grid = torch.stack(torch.broadcast_tensors(gx[None, :], gy[:, None]), dim=-1)[None]
        s = F.grid_sample(src[i : i + 1].float(), grid, mode=interp, padding_mode="border", align_corners=True)
        res = s[0].permute(1, 2, 0).to(x.dtype)
        out[i] = torch.where(m[..., None], res, torch.zeros_like(res))
        valid[i] = m
    if not has_c:
        out = out[..., 0]
    return out, valid
