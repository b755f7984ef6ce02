"""Benchmark: one submap BA window of TUM fr1/rpy with camera self-calibration.

Prior (until a network frontend is used here):

* depth: the TUM depth maps (``depth/*.png``, metres = value / 5000), associated to the colour
  frames by timestamp (|dt| < 20 ms; TUM fr1 depth is registered to the colour camera);
* calibration: a pinhole guess fx = fy = 525 px at 640x480 (the TUM "default" intrinsics),
  principal point at the image centre, zero distortion (``--focal-guess`` changes it);
* poses (``--poses``): ``colmap`` (the COLMAP frontend's window SfM, its depth scale
  matched to the TUM depth by the median ratio), ``gt`` (motion capture: the cleanest
  calibration measurement) or ``identity``.

Reported before and after BA: the calibration projection error against the TUM factory
calibration (fx 517.3, fy 516.5, cx 318.6, cy 255.3, k1 0.2624, k2 -0.9531, p1 -0.0054,
p2 0.0026, k3 1.1633 at 640x480, OpenCV convention) on a 41x31 pixel grid, the window ATE
(Sim(3)-aligned RMSE of the camera centres, metres), the training-view PSNR (rendered vs
exposure-compensated observed, valid pixels), iterations per second and the device.

    python examples/bench_ba_tum.py --device cpu --size 160 --iterations 100
    python examples/bench_ba_tum.py --device cuda --size 640        # the paper's setting
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "tum_fr1_rpy"


def projection_error(est, gt) -> float:
    """Mean pixel distance between the 41x31 grid pixels of the GT camera and their GT rays
    projected through the estimated camera (colmap_vggtgs.eval.calibration)."""
    from colmap_vggtgs.eval.calibration import calibration_errors

    return calibration_errors(gt, est).proj_err_px


def window_ate(cam_from_world: np.ndarray, gt_world_from_cam: np.ndarray) -> float:
    from colmap_vggtgs.geometry import se3_inverse, umeyama

    c_est = se3_inverse(cam_from_world)[:, :3, 3]
    c_gt = gt_world_from_cam[:, :3, 3]
    S = umeyama(c_est, c_gt)
    return float(np.sqrt(((S.apply(c_est) - c_gt) ** 2).sum(1).mean()))


def load_window(data: Path, indices: list[int] | None, first: int, count: int, size: int):
    """Frames (rgb index list), images [S,H,W,3], depth [S,H,W] m, GT world_from_cam [S,4,4]."""
    import cv2

    from colmap_vggtgs.eval.trajectory import associate
    from colmap_vggtgs.io.images import load_image, working_size
    from colmap_vggtgs.io.tum import read_rgb_txt, read_tum
    from colmap_vggtgs.types import Frame

    rgb = read_rgb_txt(data / "rgb.txt")
    depth = read_rgb_txt(data / "depth.txt")
    gt_t, gt_T = read_tum(data / "groundtruth.txt")
    t_rgb = np.array([t for t, _ in rgb])
    i_rgb, i_d = associate(t_rgb, np.array([t for t, _ in depth]), 0.02)
    d_of = dict(zip(i_rgb.tolist(), i_d.tolist()))
    i_rgb2, i_gt = associate(t_rgb, gt_t, 0.02)
    g_of = dict(zip(i_rgb2.tolist(), i_gt.tolist()))
    usable = [i for i in range(min(first, len(rgb))) if i in d_of and i in g_of]
    if indices is None:
        if len(usable) < count:
            raise SystemExit(f"only {len(usable)} of the first {first} frames have depth and ground truth")
        pick = np.round(np.linspace(0, len(usable) - 1, count)).astype(int)
        indices = [usable[k] for k in pick]
    bad = [i for i in indices if i not in d_of or i not in g_of]
    if bad:
        raise SystemExit(f"frames {bad} have no depth or ground truth within 20 ms")
    W, H = working_size(640, 480, size)
    frames, images, depths, T = [], [], [], []
    for i in indices:
        path = data / rgb[i][1]
        frames.append(Frame(index=i, name=rgb[i][1], path=path, timestamp=rgb[i][0]))
        images.append(load_image(path, size=(W, H)))
        d = cv2.imread(str(data / depth[d_of[i]][1]), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
        depths.append(cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST))
        T.append(gt_T[g_of[i]])
    return frames, np.stack(images), np.stack(depths), np.stack(T)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="TUM sequence folder")
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument("--size", type=int, default=640, help="longest image side (px)")
    ap.add_argument("--iterations", type=int, default=550)
    ap.add_argument("--frames", default=None, help="comma-separated rgb.txt indices (default: 25 spread over --first)")
    ap.add_argument("--first", type=int, default=250, help="pick keyframes among the first N colour frames")
    ap.add_argument("--count", type=int, default=25, help="keyframes in the window")
    ap.add_argument("--poses", choices=("colmap", "gt", "identity"), default="colmap")
    ap.add_argument("--focal-guess", type=float, default=525.0, help="pinhole focal guess at 640x480 (px)")
    ap.add_argument("--views-per-iter", type=int, default=0)
    ap.add_argument("--backend", default="auto", help="renderer backend: auto | gsplat | torch")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any other BASettings field, e.g. --set anchor_gaussians=true (repeatable)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)

    import torch
    from tqdm import tqdm

    from colmap_vggtgs.camera import Camera
    from colmap_vggtgs.config import BASettings
    from colmap_vggtgs.frontend.base import make_window_local
    from colmap_vggtgs.io.tum import TUM_FR1_FACTORY
    from colmap_vggtgs.geometry import se3_inverse
    from colmap_vggtgs.mapping import run_submap_ba
    from colmap_vggtgs.mapping.losses import apply_exposure, valid_image_mask
    from colmap_vggtgs.render import render
    from colmap_vggtgs.types import WindowPrior

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    indices = [int(x) for x in args.frames.split(",")] if args.frames else None
    frames, images, depth, gt_wfc = load_window(args.data, indices, args.first, args.count, args.size)
    S, H, W = depth.shape
    gt_cam = TUM_FR1_FACTORY.scaled(W, H)
    guess = Camera(640, 480, args.focal_guess, args.focal_guess, 319.5, 239.5).scaled(W, H)
    valid = depth > 1e-8

    t0 = time.perf_counter()
    if args.poses == "gt":
        T = make_window_local(se3_inverse(gt_wfc))
    elif args.poses == "identity":
        T = np.repeat(np.eye(4)[None], S, 0)
    else:
        from colmap_vggtgs.frontend.colmap import ColmapFrontend

        cp = ColmapFrontend().infer(frames, images)
        keep = [k for k, f in enumerate(frames) if f.index in set(cp.frame_indices)]
        if len(keep) < S:
            logging.warning("COLMAP registered %d of %d frames; the window keeps those", len(keep), S)
        frames = [frames[k] for k in keep]
        images, depth, valid, gt_wfc = images[keep], depth[keep], valid[keep], gt_wfc[keep]
        S = len(frames)
        T = make_window_local(cp.cam_from_world)
        both = cp.valid & valid
        ratio = np.median(cp.depth[both] / depth[both]) if both.any() else 1.0
        depth = depth * ratio  # TUM metres -> the COLMAP window's unit
        logging.info("COLMAP prior: %d frames, depth scale %.4f, COLMAP camera %s", S, ratio, cp.camera)
    t_prior = time.perf_counter() - t0
    prior = WindowPrior(frame_indices=[f.index for f in frames], names=[f.name for f in frames], images=images,
                        cam_from_world=T, K=np.repeat(guess.K()[None], S, 0), depth=depth.astype(np.float32),
                        confidence=None, valid=valid, camera=guess, source=f"tum-depth+{args.poses}")

    from colmap_vggtgs.config import parse_set_items
    from colmap_vggtgs.errors import ConfigError

    try:
        sets = parse_set_items(args.set, default_section="ba")
    except ConfigError as e:
        sys.exit(f"error: {e}")
    extra = sets.pop("ba", {})
    bad = [k for k in extra if not hasattr(BASettings, k)] + [f"{sec}.*" for sec in sets]
    if bad:
        sys.exit(f"error: --set takes BASettings fields only, got {', '.join(bad)}")
    settings = BASettings(**{"iterations": args.iterations, "views_per_iter": args.views_per_iter,
                             "render_backend": args.backend, **extra})
    with tqdm(total=args.iterations, desc="BA", unit="it", disable=None) as bar:
        res = run_submap_ba(prior, settings, device, progress=bar.update)

    # training-view PSNR of the final state
    with torch.no_grad():
        g = res.gaussians.to(device)
        calib = torch.as_tensor(res.camera.params(), dtype=torch.float32, device=device)
        Tt = torch.as_tensor(res.cam_from_world, dtype=torch.float32, device=device)
        obs_all = torch.as_tensor(images, device=device)
        ex = torch.as_tensor(res.exposure, dtype=torch.float32, device=device)
        se, n = 0.0, 0.0
        for i0 in range(0, S, 8):
            sl = slice(i0, min(S, i0 + 8))
            out = render(g, Tt[sl], calib, W, H, backend=args.backend)
            obs = apply_exposure(obs_all[sl], ex[sl, 0], ex[sl, 1])
            m = valid_image_mask(obs_all[sl], settings.black_threshold)[..., None].float()
            se += float((((out.rgb.clamp(0, 1) - obs.clamp(0, 1)) ** 2) * m).sum())
            n += float(m.sum()) * 3
        psnr = -10 * np.log10(se / max(n, 1))

    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else \
        f"CPU ({torch.get_num_threads()} threads)"
    rows = [
        ("projection error (px, 41x31 grid)", f"{projection_error(prior.camera, gt_cam):.2f}",
         f"{projection_error(res.camera, gt_cam):.2f}"),
        ("window ATE (cm, Sim3)", f"{window_ate(prior.cam_from_world, gt_wfc) * 100:.2f}",
         f"{window_ate(res.cam_from_world, gt_wfc) * 100:.2f}"),
        ("fx, fy (px)", f"{guess.fx:.1f}, {guess.fy:.1f}", f"{res.camera.fx:.1f}, {res.camera.fy:.1f}"),
        ("cx, cy (px)", f"{guess.cx:.1f}, {guess.cy:.1f}", f"{res.camera.cx:.1f}, {res.camera.cy:.1f}"),
        ("k1, k2, k3", "0, 0, 0", f"{res.camera.k1:.3f}, {res.camera.k2:.3f}, {res.camera.k3:.3f}"),
        ("p1, p2", "0, 0", f"{res.camera.p1:.4f}, {res.camera.p2:.4f}"),
        ("training-view PSNR (dB)", "", f"{psnr:.2f}"),
        ("loss", f"{res.loss_history[0]:.4f}", f"{res.loss_history[-1]:.4f}"),
        ("Gaussians", f"{int(res.timings['num_gaussians_init'])}", f"{int(res.timings['num_gaussians'])}"),
    ]
    print()
    print(f"TUM fr1/rpy, {S} keyframes ({frames[0].index}..{frames[-1].index}), {W}x{H}, poses: {args.poses}, "
          f"K guess f={guess.fx:.1f}; device: {dev_name}")
    print(f"GT (factory) at {W}x{H}: fx {gt_cam.fx:.1f} fy {gt_cam.fy:.1f} cx {gt_cam.cx:.1f} cy {gt_cam.cy:.1f}")
    w0 = max(len(r[0]) for r in rows)
    print(f"| {'':{w0}s} | {'prior':>14s} | {'after BA':>22s} |")
    print(f"|{'-' * (w0 + 2)}|{'-' * 16}|{'-' * 24}|")
    for r in rows:
        print(f"| {r[0]:{w0}s} | {r[1]:>14s} | {r[2]:>22s} |")
    t = res.timings
    print(f"\n{int(t['iterations'])} iterations in {t['optimize']:.1f} s = {t['iterations_per_s']:.2f} it/s "
          f"(init {t['init']:.1f} s, final render {t['finalize']:.1f} s, prior {t_prior:.1f} s); "
          f"status {res.status} {res.message}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
