#!/usr/bin/env python
"""Benchmark the VGGT re-implementation (random weights: timing does not depend on them).

GPU run (H100), VGGT-1B architecture, camera + depth heads, 518x392 inputs::

    PYTHONPATH=. python examples/bench_vggt.py --out bench_vggt.json

CPU smoke run with the tiny configuration::

    PYTHONPATH=. python examples/bench_vggt.py --quick --out /tmp/bench.json

Modes (``--modes``):

* ``fp32``      -- everything float32 (TF32 as set by ``--tf32``);
* ``bf16``      -- aggregator under bf16 autocast with float32 master weights (the
  reference demo's setting), heads float32;
* ``bf16w``     -- as ``bf16`` but the aggregator's Linear/Conv weights are stored in bf16
  (``VGGT.cast_aggregator_``): the same numerics, ~1.7 GiB less memory.

For each window size and mode: median wall time of the full forward (CUDA events after
warm-up), the aggregator-only time, and the peak allocated memory
(``torch.cuda.max_memory_allocated``, weights included).  Needs only torch + numpy and this
package on ``PYTHONPATH``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from colmap_vggtgs.frontend.vggt.model import VGGT, VGGTConfig
from colmap_vggtgs.frontend.vggt.weights import random_vggt

logger = logging.getLogger("bench_vggt")

GIB = 2**30


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time(fn: Callable[[], Any], device: torch.device, warmup: int, repeats: int) -> list[float]:
    """Seconds per call (CUDA events on GPU, perf_counter on CPU).

    The peak-memory counter is reset after the warm-up (cuDNN autotuning workspaces and
    compilation are not counted).
    """
    for _ in range(warmup):
        fn()
    _sync(device)
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            start = torch.cuda.Event(enable_timing=True)
            end = torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1000.0)
        else:
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return times


def _model_bytes(model: torch.nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in model.parameters())


def bench_one(
    model: VGGT,
    frames: int,
    hw: tuple[int, int],
    mode: str,
    device: torch.device,
    warmup: int,
    repeats: int,
    chunk: int | None,
) -> dict[str, Any]:
    H, W = hw
    amp = None if mode == "fp32" else torch.bfloat16
    g = torch.Generator(device="cpu").manual_seed(frames)
    images = torch.rand((1, frames, 3, H, W), generator=g).to(device)
    res: dict[str, Any] = {"frames": frames, "height": H, "width": W, "mode": mode, "frames_chunk_size": chunk}

    def full() -> dict:
        return model(images, autocast_dtype=amp, frames_chunk_size=chunk)

    def agg() -> list:
        return model.aggregate(images, autocast_dtype=amp)

    try:
        if device.type == "cuda":
            torch.cuda.empty_cache()
            base = torch.cuda.memory_allocated(device)
        with torch.inference_mode():
            t_full = _time(full, device, warmup, repeats)
            if device.type == "cuda":
                res["peak_mem_gib"] = torch.cuda.max_memory_allocated(device) / GIB
                res["resident_before_gib"] = base / GIB
            t_agg = _time(agg, device, max(1, warmup // 2), repeats)
            if device.type == "cuda":
                res["aggregator_peak_mem_gib"] = torch.cuda.max_memory_allocated(device) / GIB
            out = full()
            res["output_finite"] = bool(torch.isfinite(out["depth"]).all().item())
            del out
    except torch.cuda.OutOfMemoryError as exc:  # pragma: no cover - GPU only
        res["error"] = f"OOM: {str(exc).splitlines()[0]}"
        torch.cuda.empty_cache()
        return res
    res["median_s"] = statistics.median(t_full)
    res["min_s"] = min(t_full)
    res["aggregator_median_s"] = statistics.median(t_agg)
    res["heads_median_s"] = res["median_s"] - res["aggregator_median_s"]
    res["fps"] = frames / res["median_s"]
    return res


def verify_against_cpu(device: torch.device, compile_blocks: bool = False) -> dict[str, float]:
    """Tiny random model: float32 outputs on ``device`` (TF32 off) vs on the CPU.

    Returns max|dev - cpu| / max|cpu| per output (expected ~1e-6).
    """
    cfg = VGGTConfig.tiny(enable_point=True)
    model = random_vggt("cpu", cfg, seed=1)
    with torch.no_grad():
        for p in model.parameters():  # make LayerScale / tokens matter numerically
            p.add_(0.02 * torch.randn_like(p))
    images = torch.rand((2, 3, 3, 70, 98), generator=torch.Generator().manual_seed(7))
    old = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        with torch.inference_mode():
            ref = model(images, return_tokens=True)
            model.to(device)
            if compile_blocks:
                model.compile_blocks()
            got = model(images.to(device), return_tokens=True)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old
    errs = {}
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        r, g = ref[k].double(), got[k].cpu().double()
        errs[k] = ((g - r).abs().max() / r.abs().max()).item()
    r, g = ref["aggregated_tokens"][-1].double(), got["aggregated_tokens"][-1].cpu().double()
    errs["aggregated_tokens.last"] = ((g - r).abs().max() / r.abs().max()).item()
    return errs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="JSON output path")
    ap.add_argument("--quick", action="store_true", help="CPU smoke run with the tiny configuration")
    ap.add_argument("--frames", type=int, nargs="+", default=None, help="window sizes (default 8 16 25 50)")
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--modes", nargs="+", default=None, choices=["fp32", "bf16", "bf16w"])
    ap.add_argument("--warmup", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=8, help="DPT frames_chunk_size (0 = all frames at once)")
    ap.add_argument("--tf32", action="store_true", help="allow TF32 matmuls (cuDNN convs follow torch defaults)")
    ap.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    ap.add_argument("--compile", action="store_true", help="torch.compile the aggregator blocks (VGGT.compile_blocks)")
    ap.add_argument(
        "--sdpa", default="default", choices=["default", "flash", "cudnn", "efficient", "math"], help="restrict the SDPA backend"
    )
    ap.add_argument("--verify", action="store_true", help="also compare a tiny model on the device with the CPU (fp32)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    if args.quick:
        device = torch.device(args.device or "cpu")
        cfg = VGGTConfig.tiny()
        frames = args.frames or [2, 4]
        hw = (args.height, args.width) if args.frames else (56, 84)
        modes = args.modes or ["fp32", "bf16w"]
        warmup, repeats = args.warmup or 1, args.repeats or 2
    else:
        device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if device.type != "cuda":
            logger.warning("no CUDA device: running the 1B benchmark on %s will be very slow", device)
        cfg = VGGTConfig()
        frames = args.frames or [8, 16, 25, 50]
        hw = (args.height, args.width)
        modes = args.modes or ["fp32", "bf16", "bf16w"]
        warmup, repeats = args.warmup or 3, args.repeats or 10
    chunk = args.chunk or None
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = bool(args.tf32)
        torch.backends.cudnn.benchmark = True
        dev_name = torch.cuda.get_device_name(device)
    else:
        dev_name = platform.processor() or platform.machine()

    verify = None
    if args.verify:
        verify = verify_against_cpu(device, compile_blocks=args.compile)
        logger.info("device vs CPU (tiny model, fp32, TF32 off): %s", {k: f"{v:.1e}" for k, v in verify.items()})

    # fp32-weight modes first, then cast the aggregator once for bf16w
    order = [m for m in ("fp32", "bf16", "bf16w") if m in modes]
    model = random_vggt(device, cfg)
    if args.compile:
        model.compile_blocks()
    results: list[dict[str, Any]] = []
    weights_gib: dict[str, float] = {}
    backends = {
        "flash": SDPBackend.FLASH_ATTENTION,
        "cudnn": SDPBackend.CUDNN_ATTENTION,
        "efficient": SDPBackend.EFFICIENT_ATTENTION,
        "math": SDPBackend.MATH,
    }

    def sdpa_ctx() -> Any:
        if args.sdpa == "default":
            return contextlib.nullcontext()
        # the float32 heads fall back to the efficient / math kernels
        order = [backends[args.sdpa], SDPBackend.EFFICIENT_ATTENTION, SDPBackend.MATH]
        return sdpa_kernel(list(dict.fromkeys(order)), set_priority=True)

    for mode in order:
        if mode == "bf16w" and model.aggregator_weight_dtype() != torch.bfloat16:
            model.cast_aggregator_(torch.bfloat16)
            if device.type == "cuda":
                torch.cuda.empty_cache()
        weights_gib[mode] = _model_bytes(model) / GIB
        for n in frames:
            with sdpa_ctx():
                r = bench_one(model, n, hw, mode, device, warmup, repeats, chunk)
            r["compile"] = bool(args.compile)
            r["sdpa"] = args.sdpa
            r["weights_gib"] = weights_gib[mode]
            results.append(r)
            logger.info("%s", {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})

    header = f"VGGT {'tiny' if args.quick else '1B'} camera+depth on {dev_name} ({device}), {hw[1]}x{hw[0]}, torch {torch.__version__}"
    print(header)
    print(f"{'mode':6s} {'frames':>6s} {'total s':>9s} {'agg s':>8s} {'heads s':>8s} {'fps':>7s} {'peak GiB':>9s} {'weights GiB':>11s}")
    for r in results:
        if "error" in r:
            print(f"{r['mode']:6s} {r['frames']:6d}  {r['error']}")
            continue
        peak = f"{r['peak_mem_gib']:9.2f}" if "peak_mem_gib" in r else f"{'-':>9s}"
        print(
            f"{r['mode']:6s} {r['frames']:6d} {r['median_s']:9.4f} {r['aggregator_median_s']:8.4f} "
            f"{r['heads_median_s']:8.4f} {r['fps']:7.1f} {peak} {r['weights_gib']:11.2f}"
        )
    payload = {
        "device": dev_name,
        "device_type": device.type,
        "torch": torch.__version__,
        "python": sys.version.split()[0],
        "config": "tiny" if args.quick else "1B",
        "heads": ["camera", "depth"],
        "image_hw": list(hw),
        "warmup": warmup,
        "repeats": repeats,
        "compile": bool(args.compile),
        "sdpa": args.sdpa,
        "tf32_matmul": bool(args.tf32) if device.type == "cuda" else None,
        "cudnn_tf32": torch.backends.cudnn.allow_tf32 if device.type == "cuda" else None,
        "verify_vs_cpu": verify,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
