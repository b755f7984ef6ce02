"""Benchmark the fused projection kernel (forward + backward) on a CUDA GPU.

Compares, at 1e3..1e6 Gaussians x 8 views (float32):

* ``triton-fp64reg``: fused Triton kernels, float64 registers (the default);
* ``triton-fp32``: fused Triton kernels, float32 arithmetic;
* ``torch-analytic``: the PyTorch twin with the hand-derived backward;
* ``torch-reference``: the PyTorch reference differentiated by autograd;
* ``gsplat-ffp``: gsplat's own ``fully_fused_projection`` (pinhole, no calibration gradients);

each timed with CUDA events after warm-up (median of ``--iters``), eagerly and, where capture
works, as a CUDA graph. Then a full render forward + backward at 518 x 392 x 25 views with
300k Gaussians (our projection + gsplat rasterizer). Prints a table with the device name.

Usage::

    python examples/bench_projection.py [--sizes 1e3 1e4 1e5 1e6] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time


def _setup(N, C, device, seed=0):
    import torch

    from colmap_vggtgs.camera import Camera
    from colmap_vggtgs.geometry import se3_exp
    from colmap_vggtgs.render.projection import max_radius2_tensor, quat_scale_to_covar6

    g = torch.Generator(device="cpu").manual_seed(seed)
    cam = Camera(518, 392, 400.0, 400.0, 258.7, 195.3, k1=-0.2, k2=0.05, k3=0.0, p1=0.001, p2=-0.0005)
    means = torch.randn(N, 3, generator=g) * torch.tensor([2.0, 1.5, 1.0])
    means[:, 2] += 4.0
    quats = torch.randn(N, 4, generator=g)
    log_scales = torch.randn(N, 3, generator=g) * 0.3 - 3.5
    covs = quat_scale_to_covar6(quats, log_scales)
    xi = torch.randn(C, 6, generator=g) * 0.05
    T = se3_exp(xi)
    calib = torch.tensor(cam.params(), dtype=torch.float32)[None].repeat(C, 1)
    opac = torch.rand(N, generator=g)
    d = dict(means=means, covs=covs, viewmats=T, calib=calib, opac=opac,
             r2=max_radius2_tensor(calib),
             g_m2d=torch.randn(C, N, 2, generator=g), g_con=torch.randn(C, N, 3, generator=g),
             g_dep=torch.randn(C, N, generator=g))
    d = {k: v.to(device=device, dtype=torch.float32).contiguous() for k, v in d.items()}
    return d, cam


def _make_step(method, d, cam):
    """A closure running forward + backward once (inputs are leaves that require grad)."""
    import torch

    leaves = {k: d[k].clone().requires_grad_() for k in ("means", "covs", "viewmats", "calib")}

    if method.startswith("triton"):
        from colmap_vggtgs.render import triton_projection as tp

        if not tp.triton_enabled():
            raise RuntimeError("Triton unavailable")

        def fwd():
            tp.COMPUTE_FLOAT64 = method == "triton-fp64reg"
            return tp.TritonProjectGaussians.apply(leaves["means"], leaves["covs"], leaves["viewmats"],
                                                   leaves["calib"], d["r2"], cam.width, cam.height,
                                                   0.01, 1e4, 0.3, d["opac"])[:3]
    elif method == "torch-analytic":
        from colmap_vggtgs.render.analytic import ProjectGaussians

        def fwd():
            return ProjectGaussians.apply(leaves["means"], leaves["covs"], leaves["viewmats"],
                                          leaves["calib"], d["r2"], cam.width, cam.height, 0.01, 1e4,
                                          0.3, d["opac"])[:3]
    elif method == "torch-reference":
        from colmap_vggtgs.render.projection import project_reference

        def fwd():
            p = project_reference(leaves["means"], leaves["covs"], leaves["viewmats"], leaves["calib"],
                                  cam.width, cam.height, r2_max=d["r2"], opacities=d["opac"])
            return p.means2d, p.conics, p.depths
    elif method == "gsplat-ffp":
        from gsplat import fully_fused_projection

        C = d["viewmats"].shape[0]
        K = torch.zeros(C, 3, 3, device=d["means"].device)
        K[:, 0, 0], K[:, 1, 1] = cam.fx, cam.fy
        K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = cam.cx + 0.5, cam.cy + 0.5, 1.0

        def fwd():
            radii, m2d, depths, conics, _ = fully_fused_projection(
                leaves["means"], leaves["covs"], None, None, leaves["viewmats"], K, cam.width,
                cam.height, opacities=d["opac"])
            return m2d, conics, depths
    else:
        raise ValueError(method)

    def step():
        for t in leaves.values():
            t.grad = None
        m2d, con, dep = fwd()
        torch.autograd.backward([m2d, con, dep], [d["g_m2d"], d["g_con"], d["g_dep"]])

    return step


def _time(step, iters, warmup=5, graph=False):
    import torch

    if graph:
        s = torch.cuda.Stream()
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            for _ in range(3):
                step()
        torch.cuda.current_stream().wait_stream(s)
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            step()
        run = g.replay
    else:
        run = step
    for _ in range(warmup):
        run()
    torch.cuda.synchronize()
    times = []
    for _ in range(iters):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        run()
        b.record()
        b.synchronize()
        times.append(a.elapsed_time(b))
    return statistics.median(times)


def bench_projection(sizes, C, iters, methods):
    import torch

    rows = []
    for N in sizes:
        d, cam = _setup(N, C, torch.device("cuda"))
        for method in methods:
            for graph in (False, True):
                row = dict(N=N, views=C, method=method, cuda_graph=graph)
                try:
                    step = _make_step(method, d, cam)
                    row["ms"] = _time(step, iters, graph=graph)
                except Exception as exc:  # report and continue (e.g. OOM, capture unsupported)
                    row["error"] = f"{type(exc).__name__}: {str(exc)[:120]}"
                    torch.cuda.synchronize()
                torch.cuda.empty_cache()
                rows.append(row)
                msg = f"{row['ms']:.3f} ms" if "ms" in row else row["error"]
                print(f"  N={N:>8d} {method:<16s} graph={graph!s:<5s} {msg}", flush=True)
    return rows


def bench_render(N=300_000, C=25, width=518, height=392, iters=5):
    import torch

    from colmap_vggtgs.render import render
    from colmap_vggtgs.types import Gaussians

    d, cam = _setup(N, C, torch.device("cuda"), seed=1)
    cam = cam.replace(width=width, height=height)
    g = torch.Generator(device="cpu").manual_seed(2)
    gs = Gaussians(d["means"].clone().requires_grad_(),
                   torch.randn(N, 4, generator=g).cuda().requires_grad_(),
                   (torch.randn(N, 3, generator=g) * 0.3 - 3.0).cuda().requires_grad_(),
                   torch.randn(N, generator=g).cuda().requires_grad_(),
                   torch.randn(N, 3, generator=g).cuda().requires_grad_(), torch.zeros(N, 0, 3).cuda())
    T = d["viewmats"].clone().requires_grad_()
    calib = d["calib"][0].clone().requires_grad_()
    target = torch.rand(C, height, width, 3, device="cuda")
    out = {}
    for proj in ("triton", "analytic"):
        def step():
            for t in (gs.means, gs.quats, gs.log_scales, gs.opacity_logits, gs.sh_dc, T, calib):
                t.grad = None
            o = render(gs, T, calib, width, height, projection=proj, backend="gsplat")
            ((o.rgb - target).abs().mean() + 0.01 * o.depth.mean()).backward()

        try:
            out[proj] = _time(step, iters, warmup=2)
        except Exception as exc:
            out[proj] = f"{type(exc).__name__}: {str(exc)[:120]}"
        print(f"  render {C} x {width}x{height}, {N} Gaussians, projection={proj}: {out[proj]}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e3, 1e4, 1e5, 1e6])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--methods", nargs="+", default=["triton-fp64reg", "triton-fp32", "torch-analytic",
                                                     "torch-reference", "gsplat-ffp"])
    ap.add_argument("--skip-render", action="store_true")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)

    import torch

    if not torch.cuda.is_available():
        print("bench_projection: needs a CUDA device", file=sys.stderr)
        return 2
    dev = torch.cuda.get_device_name()
    print(f"device: {dev}; torch {torch.__version__}", flush=True)
    t0 = time.time()
    rows = bench_projection([int(s) for s in args.sizes], args.views, args.iters, args.methods)
    render_res = {} if args.skip_render else bench_render()

    # table: best of eager / graph per method
    best = {}
    for r in rows:
        if "ms" in r:
            k = (r["N"], r["method"])
            best[k] = min(best.get(k, math.inf), r["ms"])
    methods = args.methods
    print(f"\nProjection forward+backward, {args.views} views, float32, median ms (best of eager/graph) "
          f"on {dev}")
    print(f"{'N':>9s} " + " ".join(f"{m:>16s}" for m in methods) + "   speedup-vs-ref  vs-gsplat")
    summary = []
    for N in [int(s) for s in args.sizes]:
        vals = [best.get((N, m), math.nan) for m in methods]
        tri = best.get((N, "triton-fp64reg"), math.nan)
        tri32 = best.get((N, "triton-fp32"), math.nan)
        ref = best.get((N, "torch-reference"), math.nan)
        gsp = best.get((N, "gsplat-ffp"), math.nan)
        fastest = min(tri, tri32)
        sp, rg = ref / fastest, fastest / gsp
        summary.append(dict(N=N, speedup_vs_reference=sp, ratio_vs_gsplat=rg,
                            speedup_vs_reference_fp64reg=ref / tri, ratio_vs_gsplat_fp64reg=tri / gsp))
        print(f"{N:>9d} " + " ".join(f"{v:>16.3f}" for v in vals) + f"   {sp:>12.1f}x  {rg:>8.2f}x")
    if render_res:
        print(f"\nFull render fwd+bwd (25 x 518x392, 300k Gaussians, gsplat rasterizer): {render_res}")
    print(f"(total {time.time() - t0:.0f} s)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(device=dev, torch=torch.__version__, rows=rows, summary=summary,
                           render_ms=render_res), f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
