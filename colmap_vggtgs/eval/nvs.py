"""``colmap-vggtgs nvs OUT``: novel-view quality of splats trained on the run's model.

:func:`run_nvs` trains 3D Gaussian Splatting (:mod:`colmap_vggtgs.splat.trainer`, the original
3DGS recipe; gsplat on CUDA, this package's renderer on the CPU) on the run's undistorted model
(``OUT/undistorted/{images,sparse/0}``, PINHOLE), initialised from its points3D, and reports PSNR
and SSIM at held-out views: the registered images sorted by name, every ``test_every``-th from
the first held out (gsplat's and 3DGS's rule), images downscaled to ``max_side``.

With ``colmap=True`` it also runs pycolmap's own SfM on ``OUT/images``, undistorts it the same
way and trains on it; with ``gt`` (Strecha ``cameras_gt.json``, or a TUM ``groundtruth.txt``
with ``gt_calib``) it trains on the ground-truth camera and poses too (points3D triangulated
from SIFT matches with those poses fixed: :func:`colmap_vggtgs.splat.models.ground_truth_model`).
Every model holds out the same image names, trains with the same settings and seed, and is
evaluated on its own held-out views with its own poses and camera (the standard protocol: the
held-out poses come from the same SfM, which saw those images; no test-time pose optimisation).
A model that lacks some held-out image (not registered, no ground-truth pose) is evaluated on
the others; the figures over the views that every model has are reported as ``common``.

Results go to ``OUT/nvs.json`` (atomically; ours at the top level, ``colmap`` and ``gt``
objects with the same keys); intermediate models to ``OUT/nvs_work`` (removed afterwards
unless ``keep_work``). LPIPS is not reported: it needs network weights this package cannot
download.

:func:`run_nvs_ply` measures the run's own ``OUT/gaussians.ply`` at the held-out views, through
the exported OPENCV camera and poses against the original images, and refines it jointly with
the training poses and the camera (:func:`colmap_vggtgs.splat.refine.refine_map`) into
``OUT/gaussians_refined.ply``; results in ``OUT/nvs_ply.json``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import platform
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import numpy as np

from ..errors import EvaluationError, InputError

if TYPE_CHECKING:  # the trainer imports torch; this module stays light for the CLI
    from ..splat.refine import RefineResult, RefineSettings
    from ..splat.trainer import SplatTrainSettings

log = logging.getLogger(__name__)

MODEL_LABELS = {"ours": "ours", "colmap": "pycolmap", "gt": "GT poses"}
WORK_DIR = "nvs_work"


@dataclass
class NVSSettings:
    """Settings of :func:`run_nvs` (the training recipe is ``train``)."""

    test_every: int = 8  # hold out every K-th image (sorted by name)
    max_side: int = 1000  # long side of the training and test images (px; 0: full size)
    device: str = "auto"  # auto | cpu | cuda
    colmap: bool = False  # also train on pycolmap's SfM of the same images
    gt: Optional[Path] = None  # Strecha cameras_gt.json or TUM groundtruth.txt
    gt_calib: Optional[Path] = None  # camera JSON (colmap_vggtgs.eval.calibration format); TUM needs it
    gt_timestamps: str = "stamp"  # TUM association: nearest timestamp (stamp) or row k = frame k (index)
    init: str = "points3D"  # ours: points3D of the model, or "ply": centres and colours of OUT/gaussians.ply
    keep_work: bool = False  # keep OUT/nvs_work (the pycolmap and GT models)
    train: Optional["SplatTrainSettings"] = None  # the 3DGS recipe (None: its defaults)

    def __post_init__(self) -> None:
        if self.train is None:
            from ..splat.trainer import SplatTrainSettings

            self.train = SplatTrainSettings()
        if self.test_every < 2:
            raise InputError(f"--test-every must be >= 2, got {self.test_every}")
        if self.max_side < 0:
            raise InputError(f"--max-side must be >= 0, got {self.max_side}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise InputError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.init not in ("points3D", "ply"):
            raise InputError(f"init must be points3D or ply, got {self.init!r}")
        if self.gt_timestamps not in ("stamp", "index"):
            raise InputError(f"gt_timestamps must be stamp or index, got {self.gt_timestamps!r}")
        self.gt = Path(self.gt) if self.gt is not None else None
        self.gt_calib = Path(self.gt_calib) if self.gt_calib is not None else None

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("test_every", "max_side", "device", "colmap", "gt", "gt_calib",
                                           "gt_timestamps", "init")}
        d["train"] = self.train.to_dict()
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


@dataclass
class ModelNVS:
    """One model's novel-view result."""

    key: str  # "ours" | "colmap" | "gt"
    psnr: float  # dB, mean over its held-out views
    ssim: float
    num_test_views: int
    num_train_views: int
    iters: int
    device: str  # "cuda" | "cpu"
    renderer: str  # "gsplat" | "project"
    num_gaussians: int
    num_init_points: int
    train_seconds: float
    image_size: tuple[int, int]  # training / test images (W, H)
    per_view: list = field(default_factory=list)  # [ViewMetrics]
    missing_test_views: list[str] = field(default_factory=list)
    registered: int = 0  # images in the model
    model_seconds: Optional[float] = None  # building the model (SfM, triangulation), when done here
    common_psnr: Optional[float] = None  # over the held-out views every model has
    common_ssim: Optional[float] = None

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["per_view"] = {v.name: {"psnr": v.psnr, "ssim": v.ssim} for v in self.per_view}
        d["image_size"] = list(self.image_size)
        d.pop("key")
        return d


@dataclass
class NVSReport:
    """What :func:`run_nvs` measured; ``to_dict`` is ``OUT/nvs.json``."""

    out_dir: Path
    settings: NVSSettings
    models: dict[str, ModelNVS]  # "ours", and "colmap" / "gt" when asked
    test_views: list[str]  # the held-out names (from the run's model)
    common_test_views: list[str]
    device_name: str

    def to_dict(self) -> dict:
        ours = self.models["ours"].to_dict()
        d = {**ours, "test_views": self.test_views, "common_test_views": self.common_test_views,
             "device_name": self.device_name, "settings": self.settings.to_dict(),
             "lpips": None, "lpips_note": "not computed: LPIPS needs network weights that cannot be downloaded here"}
        for k in ("colmap", "gt"):
            if k in self.models:
                d[k] = self.models[k].to_dict()
        return d

    @property
    def table(self) -> str:
        return format_nvs_table(self)


# ---------------------------------------------------------------------------
def resolve_device(device: str):
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available")
    return torch.device(device)


def _device_name(device) -> str:
    import torch

    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def _check_run(out_dir: Path) -> tuple[Path, Path]:
    if not out_dir.is_dir():
        raise InputError(f"{out_dir} is no run folder: run 'colmap-vggtgs reconstruct IMAGES {out_dir}' first")
    und = out_dir / "undistorted"
    model = und / "sparse" / "0"
    if not any((model / f"cameras.{e}").is_file() for e in ("bin", "txt")) or not (und / "images").is_dir():
        raise InputError(f"{out_dir} has no undistorted model (undistorted/sparse/0 and undistorted/images): "
                         "rerun reconstruct without --no-undistorted")
    return model, und / "images"


def _gt_inputs(settings: NVSSettings) -> None:
    if settings.gt is None:
        if settings.gt_calib is not None:
            raise InputError("--gt-calib needs --gt (the ground-truth poses)")
        return
    if not settings.gt.is_file():
        raise InputError(f"ground truth {settings.gt} does not exist")
    if settings.gt.suffix.lower() != ".json" and settings.gt_calib is None:
        raise InputError(f"{settings.gt} is a trajectory: pass the ground-truth camera with --gt-calib")
    if settings.gt_calib is not None and not settings.gt_calib.is_file():
        raise InputError(f"ground-truth calibration {settings.gt_calib} does not exist")


def _gt_camera(settings: NVSSettings, width: int, height: int):
    from .compare import load_gt_calibration
    from .calibration import read_calibration_json

    if settings.gt_calib is not None:
        cam = read_calibration_json(settings.gt_calib)
    else:
        cam = load_gt_calibration(settings.gt)
        d = json.loads(settings.gt.read_text()).get("cameras", {})
        Ks = np.array([np.asarray(c["K"], dtype=np.float64) for c in d.values()])
        if len(Ks) and np.abs(Ks - Ks[0]).max() > 1e-3 * Ks[0, 0, 0]:
            log.warning("the ground-truth cameras' K differ (up to %.3g px): using the first one as the shared camera",
                        np.abs(Ks - Ks[0]).max())
    if (cam.width, cam.height) != (width, height):
        if abs(cam.width / width - cam.height / height) > 1e-3:
            raise EvaluationError(f"the ground-truth camera is {cam.width}x{cam.height}, the images {width}x{height}")
        cam = cam.scaled(width, height)
    return cam


def _train_and_evaluate(key: str, scene, settings: NVSSettings, device, progress: bool, init_points=None):
    from ..splat.trainer import evaluate_splats, gaussians_from_points, train_splats

    pts, cols = init_points if init_points is not None else (scene.points, scene.colors)
    init = gaussians_from_points(pts, cols, sh_degree=settings.train.sh_degree,
                                 init_opacity=settings.train.init_opacity)
    trained = train_splats(scene.train, init, settings.train, device, scene_scale=scene.camera_extent(),
                           progress=progress, desc=MODEL_LABELS[key])
    ev = evaluate_splats(trained.gaussians, trained.sh_degree, scene.test, device, renderer=trained.renderer,
                         projection=settings.train.projection, near=settings.train.near, far=settings.train.far)
    log.info("%s: held-out PSNR %.2f dB, SSIM %.4f over %d views; %d Gaussians; %.1f s", MODEL_LABELS[key], ev.psnr,
             ev.ssim, len(ev.views), trained.num_gaussians, trained.train_seconds)
    return ModelNVS(key=key, psnr=ev.psnr, ssim=ev.ssim, num_test_views=len(ev.views),
                    num_train_views=len(scene.train), iters=trained.iters, device=device.type,
                    renderer=trained.renderer, num_gaussians=trained.num_gaussians, num_init_points=len(pts),
                    train_seconds=trained.train_seconds, image_size=scene.train[0].size, per_view=ev.views,
                    missing_test_views=list(scene.missing_test),
                    registered=len(scene.train) + len(scene.test))


def run_nvs(out_dir: str | os.PathLike, settings: Optional[NVSSettings] = None, *, progress: bool = False,
            write: bool = True) -> NVSReport:
    """Train and evaluate splats on the run in ``out_dir`` (see the module docstring).

    Raises:
        InputError: no run folder, no undistorted model, too few images, bad ground-truth inputs
            (checked before anything is trained or written).
        EvaluationError: pycolmap registered nothing, or the ground truth does not match the images.
    """
    from ..io.atomic import atomic_write_json
    from ..splat.dataset import load_colmap_views, read_model, registered_names, split_names

    settings = settings or NVSSettings()
    out_dir = Path(out_dir)
    model_dir, image_dir = _check_run(out_dir)
    _gt_inputs(settings)
    settings.train.validate()
    rec = read_model(model_dir)
    names = registered_names(rec)
    if len(names) < 2:
        raise InputError(f"the run's model has {len(names)} registered image(s): at least 2 are needed to hold "
                         "some out")
    _, test_names = split_names(names, settings.test_every)
    if len(test_names) >= len(names):
        raise InputError(f"holding out every {settings.test_every}-th of {len(names)} images leaves none to train on")
    originals = out_dir / "images"
    if (settings.colmap or settings.gt is not None) and not originals.is_dir():
        raise InputError(f"{out_dir} has no images/ folder: pycolmap and the ground-truth model are built from it")
    init_points = None
    if settings.init == "ply":
        init_points = _ply_points(out_dir)
    device = resolve_device(settings.device)

    work = out_dir / WORK_DIR
    models: dict[str, ModelNVS] = {}
    try:
        scene = load_colmap_views(model_dir, image_dir, test_names=test_names, max_side=settings.max_side,
                                  require_pinhole=True, rec=rec)
        models["ours"] = _train_and_evaluate("ours", scene, settings, device, progress, init_points)
        del scene
        if settings.colmap:
            models["colmap"] = _other_model("colmap", out_dir, names, test_names, settings, device, progress, work,
                                            rec)
        if settings.gt is not None:
            models["gt"] = _other_model("gt", out_dir, names, test_names, settings, device, progress, work, rec)
    finally:
        if not settings.keep_work:
            shutil.rmtree(work, ignore_errors=True)
    common = [n for n in test_names if all(n in {v.name for v in m.per_view} for m in models.values())]
    if any(m.num_test_views != len(common) for m in models.values()):
        from ..splat.trainer import SplatEvaluation

        for m in models.values():
            sub = SplatEvaluation(m.per_view).subset(common)
            m.common_psnr, m.common_ssim = (sub.psnr, sub.ssim) if common else (None, None)
    report = NVSReport(out_dir=out_dir, settings=settings, models=models, test_views=test_names,
                       common_test_views=common, device_name=_device_name(device))
    log.debug("novel views:\n%s", report.table)  # the CLI prints it
    if write:
        atomic_write_json(out_dir / "nvs.json", report.to_dict())
    return report


def _other_model(key: str, out_dir: Path, names: list[str], test_names: list[str], settings: NVSSettings, device,
                 progress: bool, work: Path, ours_rec) -> ModelNVS:
    """pycolmap's SfM ("colmap") or the ground truth ("gt") of OUT/images, undistorted, trained, evaluated."""
    from ..splat.dataset import load_colmap_views
    from ..splat.models import ground_truth_model, pycolmap_sfm_model, undistort_model

    images = out_dir / "images"
    wdir = work / key
    if key == "colmap":
        log.info("pycolmap SfM of the %d images in %s", len(names), images)
        built = pycolmap_sfm_model(images, names, wdir, seed=settings.train.seed)
    else:
        from .compare import load_gt_poses, name_timestamps
        from ..io.images import image_size

        if settings.gt.suffix.lower() == ".json":
            stamps = {n: float("nan") for n in names}  # matched by name
        else:  # OUT/trajectory.tum rows are in the image-id order of OUT/sparse/0
            from ..splat.dataset import read_model

            sparse = out_dir / "sparse" / "0"
            stamps = name_timestamps(out_dir, read_model(sparse) if sparse.is_dir() else ours_rec)
        poses = load_gt_poses(settings.gt, stamps, association=settings.gt_timestamps)
        poses = {n: T for n, T in poses.items() if T is not None}
        if len(poses) < 2:
            raise EvaluationError(f"{settings.gt} gives poses for {len(poses)} of the {len(names)} images")
        if len(poses) < len(names):
            log.warning("ground truth: poses for %d of %d images (the others are left out of the GT model)",
                        len(poses), len(names))
        w, h = image_size(images / names[0])
        camera = _gt_camera(settings, w, h)
        built = ground_truth_model(images, poses, camera, wdir)
    und = undistort_model(built.model_dir, images, wdir)
    scene = load_colmap_views(und / "sparse" / "0", und / "images", test_names=test_names,
                              max_side=settings.max_side, require_pinhole=True)
    if scene.missing_test:
        log.warning("%s: %d held-out image(s) not in its model (%s): evaluated on the other %d", MODEL_LABELS[key],
                    len(scene.missing_test), ", ".join(scene.missing_test[:3]), len(scene.test))
    result = _train_and_evaluate(key, scene, settings, device, progress)
    result.model_seconds = built.timings.get("total")
    return result


def _ply_points(out_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Centres [N, 3] and DC colours [N, 3] in [0, 1] of OUT/gaussians.ply (for ``init="ply"``)."""
    from ..exporters.ply import read_gaussians_ply
    from ..splat.trainer import SH_C0

    path = out_dir / "gaussians.ply"
    if not path.is_file():
        raise InputError(f"--init ply: {path} does not exist")
    g = read_gaussians_ply(path)
    cols = np.clip(0.5 + SH_C0 * g.sh_dc.numpy(), 0.0, 1.0)
    return g.means.numpy().astype(np.float64), cols.astype(np.float32)


# ---------------------------------------------------------------------------
def _f(v, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def format_nvs_table(report: NVSReport) -> str:
    """The side-by-side table of a :class:`NVSReport`."""
    ms = report.models
    keys = [k for k in ("ours", "colmap", "gt") if k in ms]
    w = 16
    s = report.settings
    first = ms["ours"]
    lines = [f"novel views of {report.out_dir}: 1 in {s.test_every} images held out ({len(report.test_views)} "
             f"of {first.registered}), {first.image_size[0]}x{first.image_size[1]}, {first.iters} iterations, "
             f"seed {s.train.seed}, {report.device_name}",
             f"{'':<22}" + "".join(f"{MODEL_LABELS[k]:>{w}}" for k in keys)]

    def row(label: str, fn) -> None:
        lines.append(f"{label:<22}" + "".join(f"{fn(ms[k]):>{w}}" for k in keys))

    row("PSNR (dB)", lambda m: _f(m.psnr, "{:.2f}"))
    row("SSIM", lambda m: _f(m.ssim, "{:.4f}"))
    if any(m.common_psnr is not None for m in ms.values()):
        row(f"PSNR common ({len(report.common_test_views)})", lambda m: _f(m.common_psnr, "{:.2f}"))
        row(f"SSIM common ({len(report.common_test_views)})", lambda m: _f(m.common_ssim, "{:.4f}"))
    row("test / train views", lambda m: f"{m.num_test_views} / {m.num_train_views}")
    row("Gaussians", lambda m: f"{m.num_gaussians}")
    row("init points3D", lambda m: f"{m.num_init_points}")
    row("train time (s)", lambda m: _f(m.train_seconds, "{:.1f}"))
    row("device", lambda m: f"{m.device} ({m.renderer})")
    lines.append("each model on its own held-out views, poses and camera; LPIPS not computed (no network weights)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# OUT/gaussians.ply
# ---------------------------------------------------------------------------
@dataclass
class PlyNVSReport:
    """What :func:`run_nvs_ply` measured; ``to_dict`` is ``OUT/nvs_ply.json``."""

    out_dir: Path
    result: "RefineResult"
    test_views: list[str]
    image_size: tuple[int, int]
    refined_ply: Optional[Path]
    device_name: str
    settings: "RefineSettings"

    def to_dict(self) -> dict:
        r = self.result
        per = lambda ev: {v.name: {"psnr": v.psnr, "ssim": v.ssim} for v in ev.views}  # noqa: E731
        d = {"before": {"psnr": r.before.psnr, "ssim": r.before.ssim, "num_gaussians": r.num_gaussians_before,
                        "per_view": per(r.before)},
             "num_test_views": r.num_test_views, "num_train_views": r.num_train_views, "test_views": self.test_views,
             "image_size": list(self.image_size), "iters": r.iters, "device": r.device,
             "device_name": self.device_name, "camera_before": r.camera_before.to_dict(),
             "settings": dataclasses.asdict(self.settings),
             "lpips": None, "lpips_note": "not computed: LPIPS needs network weights that cannot be downloaded here"}
        if r.after_color_alignment is not None:
            d["after_color_alignment"] = {"psnr": r.after_color_alignment.psnr, "ssim": r.after_color_alignment.ssim,
                                          "gain": r.color_gain, "offset": r.color_offset}
        if r.after is not None:
            d["after"] = {"psnr": r.after.psnr, "ssim": r.after.ssim, "num_gaussians": len(r.gaussians),
                          "per_view": per(r.after)}
            d.update(psnr=r.after.psnr, ssim=r.after.ssim, num_gaussians=len(r.gaussians),
                     train_seconds=r.train_seconds, camera_after=r.camera_after.to_dict(),
                     pose_change={"rotation_deg_mean": r.rotation_change_deg,
                                  "translation_mean": r.translation_change},
                     refined_ply=str(self.refined_ply) if self.refined_ply else None)
        else:
            d.update(psnr=r.before.psnr, ssim=r.before.ssim, num_gaussians=r.num_gaussians_before, train_seconds=0.0)
        return d

    @property
    def table(self) -> str:
        r = self.result
        lines = [f"OUT/gaussians.ply of {self.out_dir} at {r.num_test_views} held-out views "
                 f"({self.image_size[0]}x{self.image_size[1]}, exported OPENCV camera and poses, original images), "
                 f"{self.device_name}",
                 f"{'':<22}{'as exported':>14}" + (f"{'refined':>14}" if r.after is not None else "")]
        row = lambda lab, a, b: lines.append(f"{lab:<22}{a:>14}" + (f"{b:>14}" if r.after is not None else ""))  # noqa: E731
        row("PSNR (dB)", f"{r.before.psnr:.2f}", f"{r.after.psnr:.2f}" if r.after else "")
        if r.after_color_alignment is not None:
            row("PSNR colour-aligned", f"{r.after_color_alignment.psnr:.2f}", "")
        row("SSIM", f"{r.before.ssim:.4f}", f"{r.after.ssim:.4f}" if r.after else "")
        row("Gaussians", f"{r.num_gaussians_before}", f"{len(r.gaussians)}")
        if r.after is not None:
            lines.append(f"refinement: {r.iters} iterations on {r.num_train_views} views in {r.train_seconds:.1f} s; "
                         f"training poses moved {r.rotation_change_deg:.3f} deg / {r.translation_change:.4g} units "
                         f"on average; fx {r.camera_before.fx:.2f} -> {r.camera_after.fx:.2f}; "
                         f"-> {self.refined_ply}")
        lines.append("held-out views keep their exported poses; LPIPS not computed (no network weights)")
        return "\n".join(lines)


def run_nvs_ply(out_dir: str | os.PathLike, refine=None, *, test_every: int = 8, max_side: int = 1000,
                device: str = "auto", progress: bool = False, write: bool = True) -> PlyNVSReport:
    """Measure ``OUT/gaussians.ply`` at the held-out views and refine it (see the module docstring).

    ``refine``: :class:`colmap_vggtgs.splat.refine.RefineSettings` (``iters=0`` only measures).
    Writes ``OUT/gaussians_refined.ply`` (when refined) and ``OUT/nvs_ply.json``.
    """
    from ..io.atomic import atomic_write_json
    from ..exporters.ply import read_gaussians_ply, write_gaussians_ply
    from ..splat.dataset import load_colmap_views, read_model, registered_names, split_names
    from ..splat.refine import RefineSettings, refine_map

    refine = refine or RefineSettings()
    refine.validate()
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError(f"{out_dir} is no run folder: run 'colmap-vggtgs reconstruct IMAGES {out_dir}' first")
    model_dir = out_dir / "sparse" / "0"
    ply = out_dir / "gaussians.ply"
    for p, what in ((model_dir, "a COLMAP model (sparse/0)"), (out_dir / "images", "images/"), (ply, "gaussians.ply")):
        if not p.exists():
            raise InputError(f"{out_dir} has no {what}: run reconstruct first")
    if test_every < 2:
        raise InputError(f"--test-every must be >= 2, got {test_every}")
    rec = read_model(model_dir)
    names = registered_names(rec)
    if len(names) < 2:
        raise InputError(f"the run's model has {len(names)} registered image(s): at least 2 are needed")
    _, test_names = split_names(names, test_every)
    cam_ids = {img.camera_id for img in rec.images.values()}
    if len(cam_ids) > 1:
        raise InputError(f"the model in {model_dir} has {len(cam_ids)} cameras; the refinement takes one shared camera")
    from ..camera import Camera

    c = rec.cameras[next(iter(cam_ids))]
    camera = Camera.from_colmap(c.model.name, int(c.width), int(c.height), list(c.params))
    dev = resolve_device(device)
    gaussians = read_gaussians_ply(ply)
    scene = load_colmap_views(model_dir, out_dir / "images", test_names=test_names, max_side=max_side, rec=rec)
    result = refine_map(gaussians, scene.train, scene.test, camera, refine, dev, camera_model=c.model.name,
                        progress=progress)
    refined = None
    if result.after is not None and write:
        refined = write_gaussians_ply(out_dir / "gaussians_refined.ply", result.gaussians)
    report = PlyNVSReport(out_dir=out_dir, result=result, test_views=test_names, image_size=scene.train[0].size,
                          refined_ply=refined, device_name=_device_name(dev), settings=refine)
    log.debug("gaussians.ply at the held-out views:\n%s", report.table)  # the CLI prints it
    if write:
        atomic_write_json(out_dir / "nvs_ply.json", report.to_dict())
    return report
