"""Benchmark the CPU rasterizers: torch ops (``rasterize_torch``) versus the fused C++
extension (``rasterize_cpp``), forward and forward + backward.

Scenes (``--scenes``), projected through an OPENCV camera into 4 views of 320 x 240
(float32, opacity-aware radii):

* ``room``: Gaussians initialised as mapping does, from 4 rendered frames of the synthetic
  room (opaque surfaces: pixels saturate after a few Gaussians);
* ``cloud``: small semi-transparent Gaussians scattered in a box (dozens of contributions
  per pixel): a stress case.

Both rasterizers composite RGB + depth (D = 4) with the tile size the renderer uses for
them (radii are opacity-aware: the images agree to float rounding). Times are wall-clock
medians after warm-up, the two rasterizers taking turns. Prints a table with the CPU model
and the thread count.

Usage::

    python examples/bench_cpu_raster.py [--sizes 20000 80000] [--scenes room cloud]
        [--iters 5] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown CPU"


def _cloud(N: int, C: int, width: int, height: int, seed: int = 0):
    """Gaussians a few centimetres across scattered in a 5 x 3.8 x 4 m box 2-6 m in front of
    the cameras, opacities uniform in (0.01, 0.99): a dense, semi-transparent stress case."""
    import torch

    from colmap_vggtgs.camera import Camera
    from colmap_vggtgs.geometry import se3_exp
    from colmap_vggtgs.render.projection import quat_scale_to_covar6

    g = torch.Generator().manual_seed(seed)
    cam = Camera(width, height, 0.8 * width, 0.8 * width, width / 2 - 0.3, height / 2 + 0.2,
                 k1=-0.1, k2=0.02, k3=0.0, p1=0.0005, p2=-0.0003)
    means = (torch.rand(N, 3, generator=g) - 0.5) * torch.tensor([5.0, 3.8, 4.0])
    means[:, 2] += 4.0
    quats = torch.randn(N, 4, generator=g)
    log_scales = torch.randn(N, 3, generator=g) * 0.3 - 3.7
    opac = torch.rand(N, generator=g) * 0.98 + 0.01
    xi = torch.randn(C, 6, generator=g) * 0.03
    xi[0] = 0
    colors = torch.rand(N, 3, generator=g)
    return cam, means, quat_scale_to_covar6(quats, log_scales), opac, colors, se3_exp(xi)


def _room(N: int, C: int, width: int, height: int, seed: int = 0, scale_factor: float = 0.3):
    """Gaussians initialised as mapping does: one per stride-th pixel of C rendered frames of
    the synthetic room, back-projected at their depth, isotropic with ``scale_factor`` times
    the nearest-neighbour distance (mapping starts at 0.1; Gaussians grow while optimised),
    opacities uniform in (0.3, 0.95); about N of them."""
    import math

    import numpy as np
    import torch

    from colmap_vggtgs.mapping.gaussian_init import SH_C0, init_gaussians_from_prior
    from colmap_vggtgs.render.projection import quat_scale_to_covar6
    from colmap_vggtgs.synthetic import make_sequence
    from colmap_vggtgs.types import WindowPrior

    seq = make_sequence(num_frames=C, width=width, height=height, supersample=1, seed=seed)
    prior = WindowPrior(frame_indices=list(range(C)), names=seq.names, images=seq.images,
                        cam_from_world=seq.cam_from_world, K=np.repeat(seq.K[None], C, 0),
                        depth=seq.depth, confidence=None, valid=seq.depth > 0, camera=seq.camera,
                        source="bench")
    stride = max(1, round(math.sqrt(C * width * height / N)))
    gs = init_gaussians_from_prior(prior, seq.camera, stride, scale_factor=scale_factor)
    n = len(gs)
    g = torch.Generator().manual_seed(seed)
    opac = torch.rand(n, generator=g) * 0.65 + 0.3
    colors = (SH_C0 * gs.sh_dc + 0.5).clamp(0, 1)
    T = torch.as_tensor(seq.cam_from_world, dtype=torch.float32)
    return seq.camera, gs.means, quat_scale_to_covar6(gs.quats, gs.log_scales), opac, colors, T


def _scene(N: int, C: int, width: int, height: int, kind: str = "room", seed: int = 0):
    """Projected Gaussians: (means2d, conics, features, opacities, radii, depths, bg)."""
    import torch

    from colmap_vggtgs.render.analytic import project_analytic

    cam, means, covs, opac, colors, cam_from_world = (_room if kind == "room" else _cloud)(
        N, C, width, height, seed)
    calib = torch.tensor(cam.params(), dtype=torch.float32)
    with torch.no_grad():
        proj = project_analytic(means, covs, cam_from_world, calib[None].expand(C, -1), width,
                                height, 0.01, 1e4, opacities=opac)
    feats = torch.cat([colors[None].expand(C, -1, -1), proj.depths[..., None]], -1)
    return (proj.means2d.contiguous(), proj.conics.contiguous(), feats.contiguous(),
            opac[None].expand(C, -1).contiguous(), proj.radii, proj.depths,
            torch.zeros(C, 4))


def _time_interleaved(fns, iters: int, warmup: int = 2) -> list[float]:
    """Median wall time of each function, the functions taking turns (so that load from
    other processes affects them alike)."""
    times = [[] for _ in fns]
    for it in range(warmup + iters):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            if it >= warmup:
                times[k].append(time.perf_counter() - t0)
    return [statistics.median(t) for t in times]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[20000, 80000])
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--scenes", nargs="+", choices=["room", "cloud"], default=["room"])
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = p.parse_args(argv)

    import torch

    from colmap_vggtgs.render.rasterize_cpp import cpu_extension_available, rasterize_cpp
    from colmap_vggtgs.render.rasterize_torch import rasterize_torch, tile_intersections

    if args.threads:
        torch.set_num_threads(args.threads)
    if not cpu_extension_available():
        print("the C++ CPU rasterizer is unavailable (see the warning above)", file=sys.stderr)
        return 1
    W, H, C = args.width, args.height, args.views
    # (name, function, tile size): the tile sizes render() uses for each backend.
    methods = [("rasterize_torch", rasterize_torch, 4), ("rasterize_cpp", rasterize_cpp, 32)]
    print(f"device: {_cpu_model()}, torch threads: {torch.get_num_threads()}, "
          f"torch {torch.__version__}")
    print(f"{C} views x {W}x{H}, D = 4 (RGB + depth), float32, wall-clock median of "
          f"{args.iters} after warm-up; speed-up of rasterize_cpp in brackets")
    head = (f"{'scene':<6} {'N':>6} {'method':<16} {'tile':>4} {'pairs':>9} {'forward ms':>11} "
            f"{'fwd+bwd ms':>11}")
    print(head)
    print("-" * len(head))
    for scene, N in ((sc, n) for sc in args.scenes for n in args.sizes):
        m2d, con, feats, op, radii, depths, bg = _scene(N, C, W, H, scene)
        N = m2d.shape[1]
        w = torch.randn(C, H, W, 4, generator=torch.Generator().manual_seed(1))
        fwds, fwd_bwds, images = [], [], []
        for name, fn, ts in methods:
            leaves = [t.clone().requires_grad_() for t in (m2d, con, feats, op)]

            def fwd(fn=fn, ts=ts):
                with torch.no_grad():
                    return fn(m2d, con, feats, op, radii, depths, W, H, bg, tile_size=ts)[0]

            def fwd_bwd(fn=fn, ts=ts, leaves=leaves):
                for t in leaves:
                    t.grad = None
                img, alpha = fn(*leaves, radii, depths, W, H, bg, tile_size=ts)
                ((img * w).sum() + alpha.sum()).backward()

            fwds.append(fwd)
            fwd_bwds.append(fwd_bwd)
            images.append(fwd())
        t_fwd = _time_interleaved(fwds, args.iters)
        t_fb = _time_interleaved(fwd_bwds, args.iters)
        for k, (name, _, ts) in enumerate(methods):
            pairs = tile_intersections(m2d, radii, depths, W, H, ts)[0].numel()
            speed = (f"  ({t_fwd[0] / t_fwd[k]:.1f}x, {t_fb[0] / t_fb[k]:.1f}x)" if k else "")
            print(f"{scene:<6} {N:>6} {name:<16} {ts:>4} {pairs:>9} {t_fwd[k] * 1e3:>11.1f} "
                  f"{t_fb[k] * 1e3:>11.1f}{speed}")
        diff = float((images[1] - images[0]).abs().max())
        print(f"{'':<6} {'':>6} max |image difference| {diff:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
