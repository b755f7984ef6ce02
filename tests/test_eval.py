"""Evaluation: association, ATE/RPE (against evo and closed forms), calibration error."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.errors import EvaluationError
from colmap_vggtgs.eval import associate, calibration_errors, evaluate, evaluate_trajectory, grid_pixels
from colmap_vggtgs.eval.calibration import camera_from_calibration_dict, read_estimated_camera
from colmap_vggtgs.geometry import Sim3, so3_exp
from colmap_vggtgs.io.tum import TUM_FR1_FACTORY, read_tum, write_tum

TUM_FR1 = TUM_FR1_FACTORY


def _rot(rng, scale=1.0):
    return so3_exp(torch.as_tensor(rng.normal(size=3) * scale)).numpy()


def _random_traj(rng, n=60):
    """A smooth random camera-to-world trajectory [n, 4, 4]."""
    T = np.tile(np.eye(4), (n, 1, 1))
    w = np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0)
    T[:, :3, :3] = so3_exp(torch.as_tensor(w)).numpy()
    T[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0)
    return T


def _moved(T, S: Sim3):
    """Apply x -> s R x + t to camera-to-world poses (orientation rotates by R)."""
    out = T.copy()
    out[:, :3, :3] = S.R @ T[:, :3, :3]
    out[:, :3, 3] = S.apply(T[:, :3, 3])
    return out


def _run_folder(tmp_path, stamps, world_from_cam, name="out"):
    out = tmp_path / name
    out.mkdir()
    write_tum(out / "trajectory.tum", stamps, world_from_cam)
    return out


# -- association ------------------------------------------------------------
def test_associate_nearest_within_threshold():
    gt = np.array([0.0, 0.033, 0.066, 0.1, 0.133, 0.3])
    est = np.array([0.01, 0.07, 0.2, 0.131])
    ie, ig = associate(est, gt, 0.02)
    assert ie.tolist() == [0, 1, 3] and ig.tolist() == [0, 2, 4]
    # Equal lengths iterate over the estimate; ties pick the earlier stamp (as evo).
    ie, ig = associate(np.array([0.5, 4.0]), np.array([0.25, 0.75]), 0.3)
    assert ie.tolist() == [0] and ig.tolist() == [0]


# -- ATE ------------------------------------------------------------------------
def test_evaluate_tum_groundtruth_moved_by_random_sim3(shared_data, tmp_path):
    """The must-show check: GT moved by a random Sim(3) -> ATE ~ 0 and scale = 1/s."""
    gt_file = tmp_path / "groundtruth.txt"
    shutil.copy(shared_data / "tum_fr1_rpy" / "groundtruth.txt", gt_file)
    ts, T = read_tum(gt_file)
    rng = np.random.default_rng(7)
    S = Sim3(float(np.exp(rng.uniform(-1.5, 1.5))), _rot(rng, 2.0), rng.normal(size=3) * 5)
    out = _run_folder(tmp_path, ts, _moved(T, S))
    m = evaluate(out, gt_file, echo=False)
    print(f"random Sim(3) s={S.s:.4f}: ATE {m['ate_rmse_m']:.2e} m, scale {m['scale']:.6f} "
          f"(expected {1 / S.s:.6f}), {m['num_frames_matched']} poses")
    assert m["ate_rmse_m"] < 1e-5
    assert m["scale"] == pytest.approx(1 / S.s, rel=1e-6)
    assert m["num_frames_matched"] == len(ts)
    assert m["rpe_trans_m"] < 1e-5 and m["rpe_rot_deg"] < 1e-3
    assert 0.05 < m["gt_extent_m"] < 1.0  # fr1_rpy moves ~0.2 m
    saved = json.loads((out / "metrics.json").read_text())
    for k in ("ate_rmse_m", "scale", "num_frames_matched", "gt_extent_m", "rpe_trans_m", "rpe_rot_deg"):
        assert k in saved
    # SE(3) alignment cannot absorb the scale.
    m_se3 = evaluate(out, gt_file, align="se3", write=False, echo=False)
    assert m_se3["scale"] == 1.0 and m_se3["ate_rmse_m"] > 0.01


def test_ate_known_answer_closed_form():
    """est = gt + d with d zero-mean and uncorrelated with gt: Umeyama keeps R = I,
    t = 0 and shrinks the scale to s = var_gt / (var_gt + var_d); then
    ATE^2 = (1 - s)^2 var_gt + s^2 var_d exactly."""
    n = 40
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    gt = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)  # unit circle, zero mean
    d = np.zeros((n, 3))
    d[:, 2] = 0.1 * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # +-0.1 m along z
    # Uncorrelated with gt: sum d_z * x = sum d_z * y = 0 for an even n on the circle.
    T_gt = np.tile(np.eye(4), (n, 1, 1))
    T_gt[:, :3, 3] = gt
    T_est = T_gt.copy()
    T_est[:, :3, 3] = gt + d
    st = np.arange(n, dtype=float)
    var_gt, var_d = 1.0, 0.01  # mean squared norms
    s = var_gt / (var_gt + var_d)
    expected = np.sqrt((1 - s) ** 2 * var_gt + s ** 2 * var_d)
    m = evaluate_trajectory(st, T_est, st, T_gt)
    assert m.scale == pytest.approx(s, rel=1e-9)
    assert m.ate_rmse_m == pytest.approx(expected, rel=1e-9)
    # Without scale: the error is the perturbation itself.
    m2 = evaluate_trajectory(st, T_est, st, T_gt, alignment="se3")
    assert m2.ate_rmse_m == pytest.approx(0.1, rel=1e-9)
    # No alignment at all: a constant 0.3 m offset on top adds in quadrature.
    T_off = T_est.copy()
    T_off[:, 0, 3] += 0.3
    m3 = evaluate_trajectory(st, T_off, st, T_gt, alignment="none")
    assert m3.ate_rmse_m == pytest.approx(np.hypot(0.1, 0.3), rel=1e-9) and m3.scale == 1.0


def test_rpe_known_answer():
    """A constant per-step translation error: RPE equals it exactly."""
    n = 20
    T_gt = np.tile(np.eye(4), (n, 1, 1))
    T_gt[:, 0, 3] = np.arange(n) * 0.1
    T_est = T_gt.copy()
    T_est[:, 1, 3] = np.arange(n) * 0.01  # drifts 1 cm per frame sideways
    st = np.arange(n, dtype=float)
    m = evaluate_trajectory(st, T_est, st, T_gt, alignment="none", delta=1)
    assert m.rpe_trans_m == pytest.approx(0.01, rel=1e-9) and m.num_rpe_pairs == n - 1
    assert m.rpe_rot_deg == pytest.approx(0.0, abs=1e-9)
    m = evaluate_trajectory(st, T_est, st, T_gt, alignment="none", delta=4)
    assert m.rpe_trans_m == pytest.approx(0.04, rel=1e-9) and m.num_rpe_pairs == n - 4


def test_matches_evo(tmp_path):
    """Numerically identical to evo_ape / evo_rpe (-as) on the same data."""
    evo = pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    rng = np.random.default_rng(3)
    T_gt = _random_traj(rng, 80)
    ts_gt = 100.0 + np.arange(80) / 30.0
    # Estimate: noisy, scaled, moved, with jittered and partly missing timestamps.
    S = Sim3(0.37, _rot(rng), rng.normal(size=3))
    T_est = _moved(T_gt, S)
    T_est[:, :3, 3] += rng.normal(size=(80, 3)) * 0.01
    noise_R = so3_exp(torch.as_tensor(rng.normal(size=(80, 3)) * 0.01)).numpy()
    T_est[:, :3, :3] = T_est[:, :3, :3] @ noise_R
    keep = np.sort(rng.choice(80, 60, replace=False))
    ts_est = ts_gt[keep] + rng.uniform(-0.012, 0.012, size=60)
    T_est = T_est[keep]
    write_tum(tmp_path / "gt.txt", ts_gt, T_gt)
    write_tum(tmp_path / "est.txt", ts_est, T_est)

    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt"))
    est = file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.02)
    est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    evo_ate = ape.get_statistic(metrics.StatisticsType.rmse)
    rpe_t = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames,
                        all_pairs=False)
    rpe_t.process_data((ref, est))
    rpe_r = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames,
                        all_pairs=False)
    rpe_r.process_data((ref, est))

    ts_e, Te = read_tum(tmp_path / "est.txt")
    ts_g, Tg = read_tum(tmp_path / "gt.txt")
    m = evaluate_trajectory(ts_e, Te, ts_g, Tg, alignment="sim3", delta=1, max_dt=0.02)
    print(f"ours ATE {m.ate_rmse_m:.9f} evo {evo_ate:.9f}; RPE {m.rpe_trans_m:.9f} / "
          f"{rpe_t.get_statistic(metrics.StatisticsType.rmse):.9f}")
    assert m.num_matched == ref.num_poses
    assert m.ate_rmse_m == pytest.approx(evo_ate, rel=1e-9, abs=1e-12)
    assert m.rpe_trans_m == pytest.approx(rpe_t.get_statistic(metrics.StatisticsType.rmse), rel=1e-7)
    assert m.rpe_rot_deg == pytest.approx(rpe_r.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)


def test_evaluate_run_folder_with_keyframes_calibration_and_errors(tmp_path):
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(12, 64, 48, trajectory="loop")
    data = seq.write(tmp_path / "data")
    T = seq.world_from_cam()
    S = Sim3(2.5, _rot(np.random.default_rng(1)), np.array([1.0, 2.0, 3.0]))
    out = _run_folder(tmp_path, seq.timestamps, _moved(T, S))
    write_tum(out / "keyframes.tum", seq.timestamps[::3], _moved(T, S)[::3])
    # The estimate's calibration: the exporter's calibration.json layout (COLMAP convention).
    est_cam = seq.camera.replace(fx=seq.camera.fx * 1.02)
    model, params = est_cam.to_colmap("FULL_OPENCV")
    (out / "calibration.json").write_text(json.dumps({"exported": {
        "model": model, "width": 64, "height": 48, "params": params, "convention": "colmap"}}))
    m = evaluate(out, data / "groundtruth.txt", gt_calib=data / "calibration.json", echo=False)
    assert m["ate_rmse_m"] < 1e-6 and m["keyframes_ate_rmse_m"] < 1e-6
    assert m["keyframes_num_matched"] == 4
    assert m["calib_focal_rel_err"] == pytest.approx(0.01, rel=1e-6)  # fx 2 % off, fy exact
    assert m["calib_proj_err_px"] > 0.1 and m["calib_ray_err_deg"] > 0.01
    saved = json.loads((out / "metrics.json").read_text())
    for k in ("calib_proj_err_px", "calib_ray_err_deg", "calib_focal_rel_err"):
        assert saved[k] == pytest.approx(m[k])
    assert "ATE RMSE" in m["table"]
    # Index association: the GT's row number is the timestamp.
    out2 = _run_folder(tmp_path, np.arange(12) + 0.0, _moved(T, S), "out_index")
    gt2 = tmp_path / "gt_stamps.txt"
    write_tum(gt2, 1000.0 + np.arange(12) * 0.5, T)
    with pytest.raises(EvaluationError, match="within 20 ms"):
        evaluate(out2, gt2, write=False, echo=False)
    m2 = evaluate(out2, gt2, gt_timestamps="index", write=False, echo=False)
    assert m2["ate_rmse_m"] < 1e-6 and m2["num_frames_matched"] == 12
    with pytest.raises(EvaluationError, match="trajectory.tum"):
        evaluate(tmp_path / "data", gt2, echo=False)
    with pytest.raises(EvaluationError, match="does not exist"):
        evaluate(out, tmp_path / "nope.txt", echo=False)


# -- calibration ----------------------------------------------------------------------
def test_tum_fr1_factory_calibration_vs_pinhole():
    """The error of ignoring TUM fr1's distortion (the baseline this product must beat),
    cross-checked against cv2.undistortPointsIter."""
    e = calibration_errors(TUM_FR1, TUM_FR1.pinhole())
    print(f"TUM fr1 factory calibration vs pinhole with the same K: projection error "
          f"{e.proj_err_px:.3f} px (max {e.proj_err_max_px:.2f}), ray error {e.ray_err_deg:.4f} deg "
          f"(max {e.ray_err_max_deg:.3f}), focal error {e.focal_rel_err:.1e}, "
          f"{e.num_failed} of {e.num_points} grid points excluded")
    assert e.num_points == 41 * 31 and e.num_failed == 0
    assert e.focal_rel_err == 0.0
    # Independent computation: OpenCV's undistortion gives the reference rays.
    px = grid_pixels(640, 480)
    K = TUM_FR1.K()
    xy = cv2.undistortPoints(px.reshape(-1, 1, 2), K, TUM_FR1.opencv_dist(),
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)).reshape(-1, 2)
    proj = xy * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]  # through the pinhole
    ref_proj = np.linalg.norm(proj - px, axis=1).mean()
    pin = (px - [K[0, 2], K[1, 2]]) / [K[0, 0], K[1, 1]]
    a = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    b = np.concatenate([pin, np.ones((len(pin), 1))], 1)
    cosang = np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    ref_ray = np.degrees(np.arccos(np.clip(cosang, -1, 1))).mean()
    assert e.proj_err_px == pytest.approx(ref_proj, abs=1e-3)
    assert e.ray_err_deg == pytest.approx(ref_ray, abs=1e-4)
    # A sane, clearly non-trivial value: several pixels on average, tens at the corners.
    assert 2.0 < e.proj_err_px < 20.0 and 10.0 < e.proj_err_max_px < 60.0
    assert 0.1 < e.ray_err_deg < 2.0


def test_calibration_error_identity_rescale_and_conventions():
    e = calibration_errors(TUM_FR1, TUM_FR1)
    assert e.proj_err_px < 1e-9 and e.ray_err_deg < 1e-9
    # An estimate at another resolution is rescaled to the reference size first.
    half = TUM_FR1.scaled(320, 240)
    e = calibration_errors(TUM_FR1, half)
    assert e.estimate.width == 640 and e.proj_err_px < 1e-9
    # A 1 px principal-point offset on a pinhole pair: 1 px everywhere.
    pin = TUM_FR1.pinhole()
    e = calibration_errors(pin, pin.replace(cx=pin.cx + 1.0))
    assert e.proj_err_px == pytest.approx(1.0, abs=1e-9) and e.proj_err_max_px == pytest.approx(1.0, abs=1e-9)
    # CALIB.json conventions: "colmap" puts the top-left pixel centre at 0.5.
    model, params = TUM_FR1.to_colmap("FULL_OPENCV")
    c1 = camera_from_calibration_dict({"model": model, "width": 640, "height": 480, "params": params,
                                       "convention": "colmap"})
    p_cv = list(params)
    p_cv[2] -= 0.5
    p_cv[3] -= 0.5
    c2 = camera_from_calibration_dict({"model": model, "width": 640, "height": 480, "params": p_cv,
                                       "convention": "opencv"})
    np.testing.assert_allclose(c1.params(), TUM_FR1.params(), atol=1e-12)
    np.testing.assert_allclose(c2.params(), TUM_FR1.params(), atol=1e-12)
    for model, params, expect in [
        ("SIMPLE_PINHOLE", [500, 320, 240], (500, 500, 320, 240, 0, 0)),
        ("PINHOLE", [500, 510, 320, 240], (500, 510, 320, 240, 0, 0)),
        ("SIMPLE_RADIAL", [500, 320, 240, 0.1], (500, 500, 320, 240, 0.1, 0)),
        ("RADIAL", [500, 320, 240, 0.1, -0.02], (500, 500, 320, 240, 0.1, -0.02)),
        ("OPENCV", [500, 510, 320, 240, 0.1, -0.02, 0.001, 0.002], (500, 510, 320, 240, 0.1, -0.02)),
    ]:
        c = camera_from_calibration_dict({"model": model, "width": 640, "height": 480, "params": params,
                                          "convention": "opencv"})
        np.testing.assert_allclose(c.params()[:6], expect, atol=1e-12)
    with pytest.raises(EvaluationError, match="convention"):
        camera_from_calibration_dict({"model": "PINHOLE", "width": 640, "height": 480, "params": [1, 1, 1, 1]})
    with pytest.raises(EvaluationError, match="takes 4"):
        camera_from_calibration_dict({"model": "PINHOLE", "width": 640, "height": 480, "params": [1, 1, 1],
                                      "convention": "opencv"})


def test_points_outside_estimated_fov_are_excluded_and_reported():
    """An estimate whose monotonic FoV ends inside the image: those grid points fail."""
    est = TUM_FR1.pinhole().replace(k1=-0.6)  # r -> r(1 - 0.6 r^2) folds back at r^2 = 1/1.8
    e = calibration_errors(TUM_FR1, est)
    assert e.num_failed_proj > 0 and e.num_failed_proj < e.num_points
    assert np.isfinite(e.proj_err_px) and np.isfinite(e.ray_err_deg)


def test_estimated_camera_from_sparse_model(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction()
    model, params = TUM_FR1.to_colmap("OPENCV")
    rec.add_camera(pycolmap.Camera(model=model, width=640, height=480, params=params, camera_id=1))
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    rec.write(str(tmp_path / "sparse" / "0"))
    cam, where = read_estimated_camera(tmp_path)
    assert "sparse" in where
    np.testing.assert_allclose(cam.params(), TUM_FR1.replace(k3=0.0).params(), atol=1e-9)
