"""VGGT prior (paper, "VGGT initialization"): the network in ``frontend/vggt`` wrapped
behind the :class:`~colmap_vggtgs.frontend.base.Frontend` interface.

Per window:

1. preprocessing as the reference loader: landscape frames in ``crop`` mode (width
   518, height rounded to a multiple of 14, e.g. 640x480 -> 518x392, nothing cropped
   for aspect ratios up to 1:1), portrait frames in ``pad`` mode (long side 518, white
   padding) so no image content is lost;
2. one forward pass (camera + depth heads) in eval mode; on CUDA the aggregator runs
   under bf16 autocast, the DPT head is chunked over ``settings.vggt_chunk`` frames;
3. ``pose_enc`` decoded to ``cam_from_world`` and K at the model-input size, K mapped
   back to the working resolution (pixel-area convention), poses made window-local
   (frame 0 identity); depth and ``depth_conf`` resampled to the working resolution
   (bilinear); ``confidence = depth_conf``; ``valid`` = depth > 1e-8 on image content.

The ``vggt`` package is imported lazily so that the COLMAP path never loads torch
model code it does not need.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any, Optional

import numpy as np
import torch

from ..config import FrontendSettings
from ..errors import FrontendError
from ..types import Frame, WindowPrior
from .base import Frontend, build_prior, check_window

logger = logging.getLogger(__name__)


class VGGTFrontend(Frontend):
    """VGGT-1B per window. ``model``: an already built network (tests pass a tiny
    random-weight one); None loads the checkpoint resolved from ``settings.vggt_weights``
    (raises WeightsError with instructions when there is none)."""

    name = "vggt"

    def __init__(self, settings: Optional[FrontendSettings], device: torch.device | str,
                 model: Optional[Any] = None):
        self.settings = settings or FrontendSettings()
        self.device = torch.device(device)
        if model is None:
            from .vggt import load_vggt

            # bf16 aggregator weights on CUDA halve its memory; the heads stay float32.
            agg_dtype = torch.bfloat16 if self.device.type == "cuda" else None
            model = load_vggt(self.settings.vggt_weights, self.device, aggregator_dtype=agg_dtype)
        self.model = model
        self.last_timings: dict[str, float] = {}

    def shrink(self) -> bool:
        """Halve the frames per DPT head chunk (after an out-of-memory error)."""
        if self.settings.vggt_chunk <= 1:
            return False
        self.settings = replace(self.settings, vggt_chunk=max(1, self.settings.vggt_chunk // 2))
        return True

    def infer(self, frames: list[Frame], images: np.ndarray) -> WindowPrior:
        """Prior for one window; ``images`` [S, H, W, 3] float32 in [0, 1] (working res)."""
        from .vggt import load_images, pose_encoding_to_extri_intri, rescale_intrinsics, resample_maps_to_working

        S, H, W = check_window(frames, images)
        t0 = time.perf_counter()
        u8 = [np.clip(np.round(np.asarray(im) * 255.0), 0, 255).astype(np.uint8) for im in images]
        mode = "crop" if W >= H else "pad"
        x, infos = load_images(u8, mode=mode)  # [S, 3, h, w] in [0, 1]
        h, w = x.shape[-2:]
        x = x.to(self.device)
        amp = torch.bfloat16 if self.device.type == "cuda" else None
        t1 = time.perf_counter()
        try:
            with torch.inference_mode():
                out = self.model(x, autocast_dtype=amp, frames_chunk_size=self.settings.vggt_chunk)
        except torch.cuda.OutOfMemoryError as e:
            raise FrontendError(f"VGGT ran out of GPU memory on a {S}-frame window at {w}x{h}; "
                                "use shorter windows (--config windows.size) or a larger GPU") from e
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t2 = time.perf_counter()
        pose_enc = out["pose_enc"].float().reshape(S, 9)
        extr, K_model = pose_encoding_to_extri_intri(pose_enc, (h, w))  # [S, 3, 4], [S, 3, 3]
        K = torch.stack([rescale_intrinsics(K_model[i].double(), infos[i], (W, H)) for i in range(S)])
        depth, valid = resample_maps_to_working(out["depth"].float().reshape(S, h, w), infos, (W, H))
        conf, _ = resample_maps_to_working(out["depth_conf"].float().reshape(S, h, w), infos, (W, H))
        T = np.tile(np.eye(4), (S, 1, 1))
        T[:, :3, :4] = extr.double().cpu().numpy()
        depth_np = depth.cpu().numpy()
        valid_np = valid.cpu().numpy() & np.isfinite(depth_np) & (depth_np > 1e-8)
        self.last_timings = {"preprocess": t1 - t0, "network": t2 - t1, "postprocess": time.perf_counter() - t2}
        logger.info("vggt: %d frames at %dx%d in %.2f s (network %.2f s)", S, w, h,
                    time.perf_counter() - t0, t2 - t1)
        return self._build(frames, images, T, K.cpu().numpy(), depth_np, conf.cpu().numpy(), valid_np)

    def _build(self, frames, images, T, K, depth, conf, valid) -> WindowPrior:
        """The decoded network outputs -> WindowPrior (a hook for the random-weights benchmark)."""
        return build_prior(frames, images, T, K, depth, conf, valid, source=self.name)
