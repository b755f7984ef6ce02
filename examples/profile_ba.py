"""Profile: time per submap BA iteration and what it launches, on one fr1/rpy window.

The window: 25 keyframes spread over the first ``--first`` frames of a TUM sequence, TUM depth as
the prior depth, motion-capture poses, the default preset's BA settings at ``--size`` px. Prints
ms per iteration for 4 and 8 views per iteration and, with ``--profile``, torch.profiler tables
(kernel launches and GPU time per iteration: on a GPU a 320x240 iteration is launch-bound).

    python examples/profile_ba.py --device cuda --profile
    python examples/profile_ba.py --device cpu --iterations 5
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ba_tum import DEFAULT_DATA, load_window  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="TUM sequence folder (with depth/)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--size", type=int, default=320, help="longest image side (px)")
    ap.add_argument("--first", type=int, default=100, help="pick the 25 keyframes among the first N frames")
    ap.add_argument("--iterations", type=int, default=40, help="timed iterations (after 10 warm-up ones)")
    ap.add_argument("--profile", action="store_true", help="also print torch.profiler tables")
    args = ap.parse_args(argv)

    import torch

    from colmap_vggtgs.camera import Camera
    from colmap_vggtgs.config import Settings
    from colmap_vggtgs.frontend.base import make_window_local
    from colmap_vggtgs.geometry import se3_inverse
    from colmap_vggtgs.mapping.ba import SubmapBA
    from colmap_vggtgs.types import WindowPrior

    frames, images, depth, gt = load_window(args.data, None, args.first, 25, args.size)
    S, H, W = depth.shape
    guess = Camera(640, 480, 525, 525, 319.5, 239.5).scaled(W, H)
    prior = WindowPrior(frame_indices=[f.index for f in frames], names=[f.name for f in frames], images=images,
                        cam_from_world=make_window_local(se3_inverse(gt)), K=np.repeat(guess.K()[None], S, 0),
                        depth=depth, confidence=None, valid=depth > 0, camera=guess, source="tum-depth+gt")
    dev = torch.device(args.device)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def make(views):
        st = Settings.from_preset("default").ba
        st.views_per_iter = views
        ba = SubmapBA(prior, st, dev)
        for _ in range(10):
            ba.step()
        return ba

    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU ({torch.get_num_threads()} threads)"
    print(f"BA iteration on {name}, {S} frames at {W}x{H}, default preset")
    for views in (4, 8):
        ba = make(views)
        sync()
        t0 = time.perf_counter()
        for _ in range(args.iterations):
            ba.step()
        sync()
        ms = (time.perf_counter() - t0) / args.iterations * 1e3
        print(f"views per iteration {views}: {ms:.2f} ms/it, {len(ba.gaussians())} Gaussians")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        ba = make(4)
        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
        n = 10
        with profile(activities=acts) as prof:
            for _ in range(n):
                ba.step()
            sync()
        ev = prof.key_averages()
        if dev.type == "cuda":
            k = [e for e in ev if e.device_type == torch.autograd.DeviceType.CUDA]
            print(f"per iteration: {sum(e.count for e in k) / n:.0f} kernels, "
                  f"{sum(e.self_device_time_total for e in k) / n / 1e3:.2f} ms of GPU time")
            print(ev.table(sort_by="self_cuda_time_total", row_limit=25))
        print(ev.table(sort_by="self_cpu_time_total", row_limit=25))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
