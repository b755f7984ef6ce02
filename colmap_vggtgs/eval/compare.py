"""``colmap-vggtgs compare OUT --colmap``: our calibration and poses against COLMAP's own SfM.

:func:`compare_with_colmap` runs pycolmap SfM (SIFT, exhaustive matching up to 50 images
and sequential beyond, incremental or global mapping, one shared OPENCV camera) on the
frames of ``OUT`` (``OUT/images`` unless another folder is given), in ``OUT/compare_colmap/``,
with SIFT capped at our working resolution (``input.max_size`` of ``OUT/config.yaml``).
It then reports, side by side:

* intrinsics and distortion, ours and COLMAP's, both at the exported image size (COLMAP
  runs on the same images, so its camera has that size too);
* projection and ray error between the two calibrations (and each against ``gt_calib``);
* Sim(3)-aligned pose agreement on common images (ATE RMSE in our units and relative to
  the camera spread, rotation error), registered-frame counts;
* wall times: ours from ``OUT/run.json`` ``"timings"``, COLMAP's as measured;
* with ``gt`` (a TUM trajectory, camera-to-world, associated by timestamp, or a JSON
  ``{"cameras": {name: {"R_world_from_cam", "center_world", "K"}}}``) both trajectories
  against ground truth (ATE in GT units after Sim(3) alignment, rotation error).

Results go to ``OUT/compare.json`` (atomically); :func:`format_comparison` gives the table.
ATE is :func:`colmap_vggtgs.eval.trajectory.ate` (Sim(3) Umeyama, as ``evaluate``); the
calibration projection/ray errors are implemented here (``colmap_vggtgs.eval`` had no
calibration metrics when this was written).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..camera import CALIB_NAMES, Camera
from ..errors import EvaluationError, InputError
from ..exporters.colmap_model import colmap_camera_to_ours, read_colmap_model
from ..geometry import rotation_angle_deg, rotation_between
from ..io.atomic import atomic_write_json
from ..io.tum import read_tum
from .calibration import calibration_errors as grid_calibration_errors
from .trajectory import ate

log = logging.getLogger(__name__)

SEQUENTIAL_ABOVE = 50  # images: exhaustive matching up to this many, sequential beyond
TUM_MAX_DT = 0.02  # s, association tolerance of TUM timestamps (as in the TUM tools)


# ---------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------
def calibration_errors(cam: Camera, ref: Camera) -> dict:
    """Projection and ray error of ``cam`` against ``ref`` on the paper's 41x31 grid.

    A thin view of :func:`colmap_vggtgs.eval.calibration.calibration_errors` (reference-camera
    rays projected through ``cam``; ray angle at the same pixel; ``cam`` rescaled to ``ref``'s
    size; grid points outside either model's monotonic field of view are left out).
    """
    e = grid_calibration_errors(ref, cam)
    n = max(e.num_points, 1)
    valid = 1.0 - e.num_failed / n
    if valid <= 0:
        return {"projection_px_mean": None, "projection_px_max": None, "ray_deg_mean": None,
                "ray_deg_max": None, "valid_fraction": 0.0}
    return {"projection_px_mean": float(e.proj_err_px), "projection_px_max": float(e.proj_err_max_px),
            "ray_deg_mean": float(e.ray_err_deg), "ray_deg_max": float(e.ray_err_max_deg),
            "focal_rel_err": float(e.focal_rel_err), "valid_fraction": float(valid)}


def _centres_and_rotations(cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t), np.swapaxes(R, 1, 2)  # centres, world_from_cam rotations


def pose_agreement(est: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> dict:
    """Sim(3)-align ``est`` onto ``ref`` (both ``name -> cam_from_world [4, 4]``) on common names.

    Returns ATE RMSE (``ref`` units) of camera centres after the Sim(3) (Umeyama) alignment, the
    same relative to the RMS spread of ``ref``'s centres, rotation errors (degrees) after the best
    global rotation between the orientations (``rotation_deg_*``) and after the centres' Sim(3)
    (``rotation_deg_mean_sim3``), the scale, and counts.
    """
    names = sorted(set(est) & set(ref))
    out = {"num_common": len(names)}
    if len(names) < 3:
        out.update(ate_rmse=None, ate_relative=None, rotation_deg_mean=None, rotation_deg_max=None,
                   rotation_deg_mean_sim3=None, scale=None)
        return out
    Te, Tr = np.stack([est[n] for n in names]), np.stack([ref[n] for n in names])
    ce, Re = _centres_and_rotations(Te)
    cr, Rr = _centres_and_rotations(Tr)
    _, err, S = ate(np.linalg.inv(Te), np.linalg.inv(Tr), alignment="sim3")
    spread = float(np.sqrt(((cr - cr.mean(0)) ** 2).sum(1).mean()))
    rot_sim3 = rotation_angle_deg(np.swapaxes(Rr, 1, 2) @ (S.R @ Re))
    # The centres fix the alignment's rotation poorly on short or straight paths; the rotation
    # error proper uses the best rotation between the two sets of orientations (chordal mean).
    Ra = rotation_between(Rr, Re)
    rot = rotation_angle_deg(np.swapaxes(Rr, 1, 2) @ (Ra @ Re))
    out.update(ate_rmse=float(np.sqrt((err ** 2).mean())),
               ate_relative=float(np.sqrt((err ** 2).mean()) / spread) if spread > 0 else None,
               rotation_deg_mean=float(np.mean(rot)), rotation_deg_max=float(np.max(rot)),
               rotation_deg_mean_sim3=float(np.mean(rot_sim3)), scale=S.s)
    return out


# ---------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------
def _model_poses(rec) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    poses, cam_ids = {}, {}
    for img in rec.images.values():
        if img.has_pose:
            T = np.eye(4)
            T[:3] = img.cam_from_world().matrix()
            poses[img.name] = T
            cam_ids[img.name] = img.camera_id
    return poses, cam_ids


def _shared_camera(rec, cam_ids: dict[str, int]) -> Camera:
    """The camera most images use (the shared one), as our Camera."""
    ids, counts = np.unique(list(cam_ids.values()), return_counts=True)
    return colmap_camera_to_ours(rec.cameras[int(ids[np.argmax(counts)])])


def name_timestamps(out_dir: Path, rec) -> dict[str, float]:
    """Image name -> timestamp in image-id (= frame) order: OUT/trajectory.tum rows are in that
    order; without it the file stem as a number (NaN when it is none)."""
    names_by_id = [rec.images[i].name for i in sorted(rec.images.keys())]
    ts = None
    traj = out_dir / "trajectory.tum"
    if traj.exists():
        try:
            t, _ = read_tum(traj)
            if len(t) == len(names_by_id):
                ts = dict(zip(names_by_id, t.tolist()))
        except Exception as e:  # a stale or foreign file: fall back to names
            log.warning("cannot use %s for timestamps: %s", traj, e)
    if ts is None:
        ts = {}
        for n in names_by_id:
            try:
                ts[n] = float(Path(n).stem)
            except ValueError:
                ts[n] = float("nan")  # still usable for association by index
    return ts


def load_gt_poses(gt: str | os.PathLike, name_timestamps: dict[str, float], max_dt: float = TUM_MAX_DT,
                  association: str = "stamp") -> dict[str, np.ndarray]:
    """Ground truth ``name -> cam_from_world``: a TUM file or a JSON
    ``{"cameras": {name: {"R_world_from_cam", "center_world"}}}`` (matched by image name).

    TUM rows are associated by nearest timestamp within ``max_dt`` (``association="stamp"``) or
    row k to the k-th image of ``name_timestamps`` (``"index"``, frame order)."""
    gt = Path(gt)
    if not gt.exists():
        raise EvaluationError(f"ground truth {gt} does not exist")
    if gt.suffix.lower() == ".json":
        out = {}
        try:
            d = json.loads(gt.read_text(encoding="utf-8"))
            for name, c in d.get("cameras", {}).items():
                R_wc = np.asarray(c["R_world_from_cam"], dtype=np.float64).reshape(3, 3)
                C = np.asarray(c["center_world"], dtype=np.float64).reshape(3)
                T = np.eye(4)
                T[:3, :3] = R_wc.T
                T[:3, 3] = -R_wc.T @ C
                out[name] = T
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as e:  # UnicodeDecodeError: ValueError
            raise EvaluationError(f"ground truth {gt} is not a readable camera file ({type(e).__name__}: {e}); "
                                  'expected {"cameras": {name: {"R_world_from_cam", "center_world"}}}') from e
        by_base = {Path(k).name: v for k, v in out.items()}
        return {n: out.get(n, by_base.get(Path(n).name)) for n in name_timestamps
                if n in out or Path(n).name in by_base}
    try:
        t, world_from_cam = read_tum(gt)
    except InputError as e:
        raise EvaluationError(f"ground truth: {e}") from e
    if association == "index":
        return {n: np.linalg.inv(world_from_cam[k]) for k, n in enumerate(name_timestamps) if k < len(t)}
    if association != "stamp":
        raise EvaluationError(f"gt association must be stamp or index, got {association!r}")
    out = {}
    for name, ts in name_timestamps.items():
        if not np.isfinite(ts):
            continue
        j = int(np.argmin(np.abs(t - ts)))
        if abs(t[j] - ts) <= max_dt:
            out[name] = np.linalg.inv(world_from_cam[j])
    return out


def load_gt_calibration(path: str | os.PathLike) -> Camera:
    """A reference camera from JSON: ``{"model", "width", "height", "params", "convention"}``
    (convention "opencv" or "colmap"), our ``calibration.json`` (its "exported" entry), a
    Camera dict (``fx``...), or a benchmark file with ``cameras: {name: {"K", "width",
    "height"}}`` and optional ``distortion`` (OpenCV order k1 k2 p1 p2 k3)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:  # UnicodeDecodeError is a ValueError
        raise EvaluationError(f"cannot read calibration {path}: {e}") from e
    try:
        return _camera_from_json(d, path)
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, StopIteration) as e:
        raise EvaluationError(f"calibration {path} is not a valid calibration ({type(e).__name__}: {e}); expected "
                              '{"model", "width", "height", "params": [numbers], "convention"}') from e


def _camera_from_json(d, path: Path) -> Camera:
    if not isinstance(d, dict):
        raise EvaluationError(f"calibration {path} must hold a JSON object")
    if "exported" in d:
        d = d["exported"]
    if "fx" in d:
        return Camera.from_dict(d)
    if "params" in d:
        cam = Camera.from_colmap(d["model"], int(d["width"]), int(d["height"]), d["params"])
        if d.get("convention", "colmap") == "opencv":
            cam = cam.replace(cx=cam.cx + 0.5, cy=cam.cy + 0.5)
        return cam
    if "cameras" in d:
        c = next(iter(d["cameras"].values()))
        k1, k2, p1, p2, k3 = (list(d.get("distortion", [])) + [0.0] * 5)[:5]
        return Camera.from_K(int(c["width"]), int(c["height"]), np.asarray(c["K"]), (k1, k2, k3, p1, p2))
    raise EvaluationError(f"{path}: unknown calibration format (expected model/params, fx.., or cameras)")


def _working_max_size(out_dir: Path) -> int:
    cfg = out_dir / "config.yaml"
    if cfg.exists():
        import yaml

        try:
            return int((yaml.safe_load(cfg.read_text()) or {}).get("input", {}).get("max_size", 0) or 0)
        except (ValueError, TypeError, yaml.YAMLError):
            return 0
    return 0


def _our_seconds(out_dir: Path) -> Optional[dict]:
    try:
        state = json.loads((out_dir / "run.json").read_text())
    except (OSError, ValueError):
        return None
    t = state.get("timings")
    if not isinstance(t, dict) or not t:
        return None
    t = {k: float(v) for k, v in t.items() if isinstance(v, (int, float))}
    if "total" not in t:
        t["total"] = float(sum(t.values()))
    return t


# ---------------------------------------------------------------------------
# COLMAP
# ---------------------------------------------------------------------------
def run_colmap_sfm(image_dir: str | os.PathLike, image_names: list[str], work_dir: str | os.PathLike, *,
                   mapper: str = "incremental", max_image_size: int = -1, camera_model: str = "OPENCV",
                   num_threads: int = -1, max_num_features: int = 8192, seed: int = 0):
    """pycolmap SfM on ``image_names`` of ``image_dir`` with one shared camera.

    Returns ``(reconstruction or None, timings {extract, match, map, total} s, matcher)``.
    """
    import pycolmap

    work = Path(work_dir)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    db = work / "database.db"
    timings = {}
    old = pycolmap.logging.minloglevel
    if not os.environ.get("COLMAP_VGGTGS_COLMAP_LOG"):
        pycolmap.logging.minloglevel = 2
    try:
        t0 = time.perf_counter()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        ext = pycolmap.FeatureExtractionOptions()
        ext.num_threads = num_threads
        ext.use_gpu = False
        ext.max_image_size = int(max_image_size)
        ext.sift.max_num_features = max_num_features
        pycolmap.extract_features(db, str(image_dir), image_names=image_names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
        timings["extract"] = time.perf_counter() - t0
        t = time.perf_counter()
        mopt = pycolmap.FeatureMatchingOptions()
        mopt.num_threads = num_threads
        mopt.use_gpu = False
        if len(image_names) > SEQUENTIAL_ABOVE:
            matcher = "sequential"
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = 10
            pycolmap.match_sequential(db, matching_options=mopt, pairing_options=pairing, device=pycolmap.Device.cpu)
        else:
            matcher = "exhaustive"
            pycolmap.match_exhaustive(db, matching_options=mopt, device=pycolmap.Device.cpu)
        timings["match"] = time.perf_counter() - t
        t = time.perf_counter()
        sparse = work / "sparse"
        sparse.mkdir()
        try:
            if mapper == "global":
                opts = pycolmap.GlobalPipelineOptions()
                opts.num_threads = num_threads
                opts.random_seed = seed
                recs = pycolmap.global_mapping(db, str(image_dir), sparse, options=opts)
            elif mapper == "incremental":
                opts = pycolmap.IncrementalPipelineOptions()
                opts.num_threads = num_threads
                opts.random_seed = seed
                recs = pycolmap.incremental_mapping(db, str(image_dir), sparse, options=opts)
            else:
                raise EvaluationError(f"mapper must be incremental or global, got {mapper!r}")
        except EvaluationError:
            raise
        except Exception as e:  # pycolmap raises plain RuntimeError when nothing registers
            log.warning("COLMAP mapping failed: %s", e)
            recs = {}
        timings["map"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0
    finally:
        pycolmap.logging.minloglevel = old
    rec = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
    return rec, timings, matcher


# ---------------------------------------------------------------------------
def compare_with_colmap(out_dir: str | os.PathLike, images_dir: str | os.PathLike | None = None,
                        gt: str | os.PathLike | None = None, gt_calib: str | os.PathLike | None = None, *,
                        gt_timestamps: str = "stamp", mapper: str = "incremental",
                        max_image_size: Optional[int] = None, num_threads: int = -1, keep_work: bool = True,
                        write: bool = True, epipolar: bool = True) -> dict:
    """Compare the run in ``out_dir`` with COLMAP SfM on the same frames (see module docstring).

    ``epipolar``: also fit independent SIFT matches (each image with its next 3) to both models
    (Sampson distance, :mod:`colmap_vggtgs.eval.epipolar`): a check that needs no ground truth.

    ``images_dir`` defaults to ``OUT/images`` (then the input folder in ``OUT/run.json``);
    ``max_image_size`` defaults to the run's ``input.max_size``; ``gt_timestamps`` is how TUM
    ground truth is associated ("stamp": nearest timestamp, "index": row k = k-th frame).
    Returns the result dict that is also written to ``OUT/compare.json``; its ``"table"`` is the
    side-by-side text for the terminal (the CLI prints it; the library only logs it).
    """
    out_dir = Path(out_dir)
    model_dir = out_dir / "sparse" / "0"
    if not model_dir.is_dir():
        raise EvaluationError(f"{out_dir} holds no COLMAP model (sparse/0): run reconstruct first")
    try:
        ours_rec = read_colmap_model(model_dir)
        ours_poses, ours_cam_ids = _model_poses(ours_rec)
        if ours_poses:
            ours_cam = _shared_camera(ours_rec, ours_cam_ids)
        names = sorted(img.name for img in ours_rec.images.values())
    except (RuntimeError, ValueError, IndexError, KeyError, OSError, EOFError) as e:  # pycolmap: any of these
        raise EvaluationError(f"cannot read the COLMAP model in {model_dir} ({type(e).__name__}: {e}); is it "
                              "damaged? reconstruct --resume writes it again") from e
    if not ours_poses:
        raise EvaluationError(f"the model in {model_dir} has no registered images")
    # the ground truth is checked before the minutes of SfM
    ref_cam = load_gt_calibration(gt_calib) if gt_calib is not None else None
    gt_poses = None
    if gt is not None:
        gt_poses = load_gt_poses(gt, name_timestamps(out_dir, ours_rec), association=gt_timestamps)
        _check_gt_poses(gt_poses, gt, len(names), gt_timestamps)

    if images_dir is None:
        images_dir = out_dir / "images"
        if not images_dir.is_dir():
            try:
                images_dir = Path(json.loads((out_dir / "run.json").read_text())["input"])
            except (OSError, ValueError, KeyError) as e:
                raise EvaluationError(f"no OUT/images in {out_dir} and no input folder in run.json; "
                                      "pass the image folder") from e
    images_dir = Path(images_dir)
    missing = [n for n in names if not (images_dir / n).exists()]
    if missing:
        raise EvaluationError(f"{len(missing)} model images missing in {images_dir}, e.g. {missing[0]}")
    if max_image_size is None:
        ms = _working_max_size(out_dir)
        max_image_size = ms if ms > 0 else -1
    if max_image_size > 0 and max(ours_cam.width, ours_cam.height) <= max_image_size:
        max_image_size = -1  # already at (or below) the working resolution

    log.info("running COLMAP SfM (%s mapping) on %d images of %s", mapper, len(names), images_dir)
    rec, col_timings, matcher = run_colmap_sfm(images_dir, names, out_dir / "compare_colmap", mapper=mapper,
                                               max_image_size=max_image_size, num_threads=num_threads)
    result: dict = {
        "images_dir": str(images_dir), "num_images": len(names), "mapper": mapper, "matcher": matcher,
        "sift_max_image_size": max_image_size, "image_size": [ours_cam.width, ours_cam.height],
        "ours": {"registered": len(ours_poses), "camera": ours_cam.to_dict(),
                 "camera_model": ours_rec.cameras[ours_cam_ids[next(iter(ours_cam_ids))]].model.name,
                 "timings": _our_seconds(out_dir)},
        "colmap": {"registered": 0, "camera": None, "timings": col_timings},
    }
    col_poses: dict[str, np.ndarray] = {}
    col_cam = None
    if rec is not None:
        col_poses, col_ids = _model_poses(rec)
        col_cam = _shared_camera(rec, col_ids)
        if (col_cam.width, col_cam.height) != (ours_cam.width, ours_cam.height):
            col_cam = col_cam.scaled(ours_cam.width, ours_cam.height)
        result["colmap"].update(registered=len(col_poses), camera=col_cam.to_dict(),
                                num_points3D=rec.num_points3D(),
                                mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()))
        result["calibration_ours_vs_colmap"] = calibration_errors(ours_cam, col_cam)
        result["poses_colmap_onto_ours"] = pose_agreement(col_poses, ours_poses)

    if ref_cam is not None:
        ref = ref_cam
        if (ref.width, ref.height) != (ours_cam.width, ours_cam.height):
            ref = ref.scaled(ours_cam.width, ours_cam.height)
        result["gt_camera"] = ref.to_dict()
        result["calibration_vs_gt"] = {"ours": calibration_errors(ours_cam, ref),
                                       "colmap": calibration_errors(col_cam, ref) if col_cam else None}
    if gt_poses is not None:
        result["poses_vs_gt"] = {"num_gt": len(gt_poses), "ours": pose_agreement(ours_poses, gt_poses),
                                 "colmap": pose_agreement(col_poses, gt_poses)}
    if epipolar:  # without ground truth: independent matches against each model (eval/epipolar.py)
        from .epipolar import epipolar_check, match_sequence

        matches = match_sequence(images_dir, names)
        result["epipolar"] = {"neighbours": 3, "ours": epipolar_check(ours_rec, images_dir, matches=matches),
                              "colmap": epipolar_check(rec, images_dir, matches=matches) if rec is not None else None}
    result["table"] = format_comparison(result)
    log.info("comparison with COLMAP:\n%s", result["table"])
    if write:
        atomic_write_json(out_dir / "compare.json", result)
    if not keep_work:
        shutil.rmtree(out_dir / "compare_colmap", ignore_errors=True)
    return result


def _check_gt_poses(gt_poses: dict[str, np.ndarray], gt, num_images: int, association: str) -> None:
    """EvaluationError unless at least 3 images have a ground-truth pose whose centres are not
    all the same point (what ``evaluate`` needs of the same file)."""
    if len(gt_poses) < 3:
        how = ("by timestamp within %g ms" % (TUM_MAX_DT * 1000)) if association == "stamp" else "by index"
        raise EvaluationError(f"only {len(gt_poses)} of the {num_images} images have a ground-truth pose in {gt} "
                              f"(associated {how}); an alignment needs 3: check the file, or pass "
                              "--gt-timestamps index for frames timestamped by their index")
    centres, _ = _centres_and_rotations(np.stack(list(gt_poses.values())))
    if np.ptp(centres, axis=0).max() <= 1e-9:
        raise EvaluationError(f"the ground-truth positions in {gt} matched to the run are all the same point: "
                              "no alignment is defined; check the file")


# ---------------------------------------------------------------------------
def _f(v, fmt="{:.4g}") -> str:
    return "-" if v is None else fmt.format(v)


def format_comparison(r: dict) -> str:
    """The side-by-side table of a :func:`compare_with_colmap` result."""
    ours, col = r["ours"], r["colmap"]
    gtc = r.get("gt_camera")
    w = 14
    lines = [f"compare: {r['num_images']} images of {r['images_dir']} at {r['image_size'][0]}x{r['image_size'][1]} "
             f"(COLMAP: {r['matcher']} matching, {r['mapper']} mapping, one shared OPENCV camera)",
             f"{'':<26}{'ours':>{w}}{'COLMAP':>{w}}" + (f"{'GT':>{w}}" if gtc else "")]
    for n in CALIB_NAMES:
        a = ours["camera"][n]
        b = col["camera"][n] if col["camera"] else None
        fmt = "{:.2f}" if n in ("fx", "fy", "cx", "cy") else "{:+.5f}"
        line = f"{n:<26}{_f(a, fmt):>{w}}{_f(b, fmt):>{w}}"
        if gtc:
            line += f"{_f(gtc[n], fmt):>{w}}"
        lines.append(line)
    lines.append(f"{'camera model':<26}{ours['camera_model']:>{w}}{'OPENCV':>{w}}")
    lines.append(f"{'registered frames':<26}{ours['registered']:>{w}}{col['registered']:>{w}}")
    ot = (ours.get("timings") or {}).get("total")
    lines.append(f"{'wall time (s)':<26}{_f(ot, '{:.1f}'):>{w}}{_f(col['timings'].get('total'), '{:.1f}'):>{w}}")
    c = r.get("calibration_ours_vs_colmap")
    if c:
        lines.append(f"calibration ours vs COLMAP: projection {_f(c['projection_px_mean'], '{:.3f}')} px mean, "
                     f"{_f(c['projection_px_max'], '{:.3f}')} px max; ray {_f(c['ray_deg_mean'], '{:.4f}')} deg mean")
    p = r.get("poses_colmap_onto_ours")
    if p:
        lines.append(f"poses, COLMAP Sim(3)-aligned onto ours ({p['num_common']} common): ATE "
                     f"{_f(p['ate_rmse'])} (ours units) = {_f(p['ate_relative'], '{:.3%}')} of the camera "
                     f"spread, rotation {_f(p['rotation_deg_mean'], '{:.3f}')} deg mean / "
                     f"{_f(p['rotation_deg_max'], '{:.3f}')} max")
    cg = r.get("calibration_vs_gt")
    if cg:
        for who in ("ours", "colmap"):
            e = cg[who]
            if e:
                lines.append(f"calibration {who} vs GT: projection {_f(e['projection_px_mean'], '{:.3f}')} px mean, "
                             f"{_f(e['projection_px_max'], '{:.3f}')} max; ray {_f(e['ray_deg_mean'], '{:.4f}')} deg")
    ep = r.get("epipolar")
    if ep:
        for who in ("ours", "colmap"):
            e = ep.get(who)
            if e and e.get("matches"):
                lines.append(f"GT-free, {who}: {e['matches']} independent SIFT matches (each image with its next "
                             f"{ep['neighbours']}): Sampson distance median {e['median_px']:.3f} px, "
                             f"{100 * e['within_1px']:.1f} % within 1 px")
    pg = r.get("poses_vs_gt")
    if pg:
        for who in ("ours", "colmap"):
            e = pg[who]
            lines.append(f"poses {who} vs GT ({e['num_common']} of {pg['num_gt']} GT-associated frames): ATE "
                         f"{_f(e['ate_rmse'])} (GT units), rotation {_f(e['rotation_deg_mean'], '{:.3f}')} deg mean")
    return "\n".join(lines)
