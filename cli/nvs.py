"""``colmap-vggtgs nvs OUT``: train 3D Gaussian Splatting on the run's model and score held-out views.

Thin: parse, build the settings, call :func:`colmap_vggtgs.eval.nvs.run_nvs` (or
:func:`~colmap_vggtgs.eval.nvs.run_nvs_ply` with ``--ply``), print the table. Only argparse is
imported at module level, so ``--help`` stays instant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DESCRIPTION = """\
Train 3D Gaussian Splatting on the run's undistorted model (OUT/undistorted, PINHOLE) with the
original 3DGS recipe (L1 + 0.2 D-SSIM, its learning rates and schedules, SH degree up to 3, gsplat's
DefaultStrategy densification; initialised from the model's points3D) and report PSNR and SSIM at
held-out views: the images sorted by name, every K-th from the first held out. On CUDA it trains with
gsplat.rasterization, elsewhere with this package's CPU renderer (slowly). Results go to OUT/nvs.json.

--colmap also trains on pycolmap's own SfM of the same images, --gt on the ground-truth poses and
camera (points3D triangulated from SIFT matches with those poses fixed); all hold out the same
image names with the same iterations and seed. Each model is evaluated on its own held-out views
with its own poses and camera (the standard protocol; no test-time pose optimisation).

--ply instead measures OUT/gaussians.ply itself at the held-out views (exported OPENCV camera and
poses, original images) and refines it jointly with the training poses and the shared camera
through the analytic calibration Jacobians, writing OUT/gaussians_refined.ply and OUT/nvs_ply.json.
LPIPS is not computed: it needs network weights that cannot be downloaded here."""


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("nvs", help="novel-view benchmark: train 3DGS on the run's model, PSNR/SSIM "
                                          "at held-out views",
                              description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="run folder written by reconstruct")
    p.add_argument("--iters", type=int, default=7000, help="training iterations (default 7000)")
    p.add_argument("--max-side", type=int, default=1000,
                   help="long side of the training and test images in px; intrinsics follow (default 1000; "
                        "0: full size)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                   help="auto: CUDA (gsplat) when available, else the CPU renderer")
    p.add_argument("--test-every", type=int, default=8, metavar="K",
                   help="hold out every K-th image, sorted by name, from the first (default 8)")
    p.add_argument("--seed", type=int, default=0, help="random seed (view order, densification)")
    p.add_argument("--sh-degree", type=int, default=3, choices=[0, 1, 2, 3], help="highest SH degree (default 3)")
    p.add_argument("--colmap", action="store_true", help="also train on pycolmap's SfM of the same images")
    p.add_argument("--gt", type=Path, help="ground-truth poses: Strecha cameras_gt.json, or a TUM groundtruth.txt "
                                           "with --gt-calib")
    p.add_argument("--gt-calib", type=Path,
                   help='ground-truth camera JSON {"model","width","height","params","convention"}')
    p.add_argument("--gt-timestamps", choices=["stamp", "index"], default="stamp",
                   help="TUM association: nearest timestamp within 20 ms (stamp) or row k = frame k (index)")
    p.add_argument("--init", choices=["points3D", "ply"], default="points3D",
                   help="our model's initial Gaussians: its points3D (default, as a trainer does) or the "
                        "centres and colours of OUT/gaussians.ply")
    p.add_argument("--keep-work", action="store_true", help="keep OUT/nvs_work (pycolmap's and the GT models)")
    g = p.add_argument_group("OUT/gaussians.ply")
    g.add_argument("--ply", action="store_true",
                   help="measure OUT/gaussians.ply at the held-out views and refine it (no training from scratch)")
    g.add_argument("--refine-iters", type=int, default=3000,
                   help="joint refinement iterations with --ply (default 3000; 0: only measure)")
    g.add_argument("--no-refine-poses", action="store_true", help="hold the training poses in the refinement")
    g.add_argument("--no-refine-camera", action="store_true", help="hold the camera in the refinement")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return p


def run(args) -> int:
    if args.ply:
        from colmap_vggtgs.eval.nvs import run_nvs_ply
        from colmap_vggtgs.splat.refine import RefineSettings

        refine = RefineSettings(iters=args.refine_iters, sh_degree=args.sh_degree,
                                optimize_poses=not args.no_refine_poses, optimize_camera=not args.no_refine_camera,
                                seed=args.seed)
        report = run_nvs_ply(args.out, refine, test_every=args.test_every, max_side=args.max_side,
                             device=args.device, progress=not args.quiet and sys.stderr.isatty())
        print(report.table)
        return 0
    from colmap_vggtgs.errors import InputError
    from colmap_vggtgs.eval.nvs import NVSSettings, run_nvs
    from colmap_vggtgs.splat.trainer import SplatTrainSettings

    if args.iters < 1:
        raise InputError(f"--iters must be >= 1, got {args.iters}")
    settings = NVSSettings(test_every=args.test_every, max_side=args.max_side, device=args.device,
                           colmap=args.colmap, gt=args.gt, gt_calib=args.gt_calib, gt_timestamps=args.gt_timestamps,
                           init=args.init, keep_work=args.keep_work,
                           train=SplatTrainSettings(iters=args.iters, seed=args.seed, sh_degree=args.sh_degree))
    report = run_nvs(args.out, settings, progress=not args.quiet and sys.stderr.isatty())
    print(report.table)
    return 0
