"""Frontends: shared helpers, ground-truth priors, COLMAP SfM priors, the VGGT wrapper,
and ``make_frontend``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from colmap_vggtgs.config import FrontendSettings
from colmap_vggtgs.errors import FrontendError, WeightsError
from colmap_vggtgs.frontend import make_frontend
from colmap_vggtgs.frontend.base import Frontend, make_window_local, shared_camera_from_K
from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend, PriorPerturbation
from colmap_vggtgs.types import Frame


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def _relative_rotation_errors(est: np.ndarray, gt: np.ndarray) -> list[float]:
    """Errors of R_i R_0^T (window-local rotations; frame 0 is the anchor of both)."""
    return [_rot_err_deg(gt[i, :3, :3] @ gt[0, :3, :3].T, est[i, :3, :3] @ est[0, :3, :3].T)
            for i in range(len(gt))]


@pytest.fixture(scope="module")
def orbit_seq():
    from colmap_vggtgs.synthetic import make_sequence

    return make_sequence(num_frames=12, width=320, height=240, trajectory="orbit", supersample=1)


# --------------------------------------------------------------------------- helpers
def test_shared_camera_averages_K_with_zero_distortion():
    K = np.array([[[500, 0, 320], [0, 510, 240], [0, 0, 1]], [[520, 0, 322], [0, 530, 238], [0, 0, 1]]], float)
    cam = shared_camera_from_K(K, 640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (510, 520, 321, 239)
    assert np.all(cam.dist() == 0)
    with pytest.raises(FrontendError):
        shared_camera_from_K(np.full((1, 3, 3), np.inf), 640, 480)


def test_make_window_local_anchors_identity():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, :3, :3] = Rotation.random(4, random_state=1).as_matrix()
    T[:, :3, 3] = rng.normal(size=(4, 3))
    L = make_window_local(T)
    assert np.allclose(L[0], np.eye(4))
    # Relative poses are unchanged: L_i L_j^-1 = T_i T_j^-1.
    assert np.allclose(L[2] @ np.linalg.inv(L[3]), T[2] @ np.linalg.inv(T[3]), atol=1e-12)


# --------------------------------------------------------------------------- ground truth
def test_ground_truth_frontend_exact(orbit_seq):
    fe = GroundTruthFrontend(orbit_seq)
    assert isinstance(fe, Frontend)
    frames = orbit_seq.frames()[3:8]
    prior = fe.infer(frames, orbit_seq.images[3:8])
    gt = make_window_local(orbit_seq.cam_from_world[3:8])
    assert prior.frame_indices == [3, 4, 5, 6, 7]
    assert np.allclose(prior.cam_from_world, gt, atol=1e-12)
    assert np.allclose(prior.depth, orbit_seq.depth[3:8])
    assert np.allclose(prior.camera.K(), orbit_seq.camera.K()) and np.all(prior.camera.dist() == 0)
    assert prior.valid.all() == (orbit_seq.depth[3:8] > 0).all()


def test_ground_truth_frontend_perturbation(orbit_seq):
    p = PriorPerturbation(focal_scale=1.08, pp_offset_frac=0.03, rot_noise_deg=1.0, trans_noise=0.01,
                          depth_scale_err=0.05, depth_noise=0.02, window_scale=2.0, seed=3)
    fe = GroundTruthFrontend(orbit_seq, p)
    frames, imgs = orbit_seq.frames(), orbit_seq.images
    prior = fe.infer(frames, imgs)
    cam, W, H = orbit_seq.camera, 320, 240
    assert prior.camera.fx == pytest.approx(1.08 * cam.fx) and prior.camera.fy == pytest.approx(1.08 * cam.fy)
    assert prior.camera.cx == pytest.approx(cam.cx + 0.03 * W) and prior.camera.cy == pytest.approx(cam.cy + 0.03 * H)
    assert np.all(prior.camera.dist() == 0)
    gt = make_window_local(orbit_seq.cam_from_world)
    assert np.allclose(prior.cam_from_world[0], np.eye(4))
    errs = [_rot_err_deg(gt[i, :3, :3], prior.cam_from_world[i, :3, :3]) for i in range(1, 12)]
    assert 0.2 < np.mean(errs) < 3.0  # |N(0, 1 deg)| has mean 0.8 deg
    # Depth: window scale 2 times (1 + 5 %), per-pixel noise 2 % around it.
    v = prior.valid
    ratio = prior.depth[v] / orbit_seq.depth[v]
    assert np.median(ratio) == pytest.approx(2.0 * 1.05, rel=2e-3)
    assert np.std(ratio / np.median(ratio)) == pytest.approx(0.02, rel=0.1)
    # Translations carry the window scale (plus 1 cm noise).
    assert np.allclose(prior.cam_from_world[1:, :3, 3], 2.0 * gt[1:, :3, 3], atol=0.06)
    # Deterministic per window, different across windows.
    again = fe.infer(frames, imgs)
    assert np.array_equal(again.depth, prior.depth)
    other = fe.infer(frames[1:], imgs[1:])
    assert not np.allclose(other.cam_from_world[1], make_window_local(prior.cam_from_world[1:])[1])


def test_ground_truth_frontend_fixed_pose_noise(orbit_seq):
    """pose_noise="fixed": every pose but the first is off by exactly rot_noise_deg (random axis)
    and trans_noise (random direction)."""
    p = PriorPerturbation(rot_noise_deg=2.0, trans_noise=0.02, seed=1, pose_noise="fixed")
    prior = GroundTruthFrontend(orbit_seq, p).infer(orbit_seq.frames(), orbit_seq.images)
    gt = make_window_local(orbit_seq.cam_from_world)
    T = prior.cam_from_world
    np.testing.assert_array_equal(T[0], np.eye(4))
    for i in range(1, len(T)):
        assert _rot_err_deg(gt[i, :3, :3], T[i, :3, :3]) == pytest.approx(2.0, abs=1e-6)
        dR = T[i, :3, :3] @ gt[i, :3, :3].T
        assert np.linalg.norm(T[i, :3, 3] - dR @ gt[i, :3, 3]) == pytest.approx(0.02, abs=1e-9)
    with pytest.raises(ValueError):
        PriorPerturbation(pose_noise="uniform")


# --------------------------------------------------------------------------- COLMAP
@pytest.mark.slow
def test_colmap_frontend_on_synthetic_orbit(orbit_seq):
    from colmap_vggtgs.frontend.colmap import ColmapFrontend

    fe = ColmapFrontend(FrontendSettings(colmap_max_features=2048))
    prior = fe.infer(orbit_seq.frames(), orbit_seq.images)
    assert prior.source == "colmap"
    assert len(prior.frame_indices) >= 11
    idx = prior.frame_indices
    gt = orbit_seq.cam_from_world[idx]
    assert np.allclose(prior.cam_from_world[0], np.eye(4))
    assert max(_relative_rotation_errors(prior.cam_from_world, gt)) < 2.0
    # Camera centres agree up to a similarity.
    from colmap_vggtgs.geometry import se3_inverse, umeyama

    c_est = se3_inverse(prior.cam_from_world)[:, :3, 3]
    c_gt = se3_inverse(gt)[:, :3, 3]
    sim = umeyama(c_est, c_gt)
    resid = np.linalg.norm(sim.apply(c_est) - c_gt, axis=1)
    assert resid.max() < 0.03 * np.linalg.norm(c_gt - c_gt.mean(0), axis=1).max() + 0.01
    # Sparse depth matches GT up to the window scale.
    v = prior.valid
    assert v.sum() > 5000
    g = orbit_seq.depth[idx]
    scale = np.median(g[v] / prior.depth[v])
    # Depth and camera-centre scales agree to about the focal error (~4 % here).
    assert scale == pytest.approx(sim.s, rel=0.08)
    assert np.median(np.abs(prior.depth[v] * scale - g[v]) / g[v]) < 0.05
    assert np.all(prior.confidence[v] > 0)
    # Focal length within 8 % of the truth (the GT lens has k1 = -0.25; the prior has none).
    assert prior.camera.fx == pytest.approx(orbit_seq.camera.fx, rel=0.08)
    assert np.all(prior.camera.dist() == 0)


def test_colmap_frontend_fails_a_mostly_unregistered_window(orbit_seq):
    """12 textured orbit frames and 6 blank ones: 12 of 18 can register. Needing 80 % fails the
    window; needing 40 % keeps the 12 (the blank frames are dropped)."""
    from colmap_vggtgs.frontend.colmap import ColmapFrontend

    imgs = np.concatenate([orbit_seq.images, np.full((6,) + orbit_seq.images.shape[1:], 0.5, np.float32)])
    frames = orbit_seq.frames() + [Frame(12 + i, f"blank{i}.png", None, 12.0 + i) for i in range(6)]
    strict = FrontendSettings(colmap_max_features=2048, colmap_min_registered=0.8)
    with pytest.raises(FrontendError, match=r"of 18 frames .* registered \(need 15"):
        ColmapFrontend(strict, max_retries=0).infer(frames, imgs)
    loose = FrontendSettings(colmap_max_features=2048, colmap_min_registered=0.4)
    prior = ColmapFrontend(loose, max_retries=0).infer(frames, imgs)
    assert 8 <= len(prior.frame_indices) <= 12 and max(prior.frame_indices) < 12


def test_colmap_frontend_total_failure_raises():
    from colmap_vggtgs.frontend.colmap import ColmapFrontend

    frames = [Frame(i, f"{i}.png", None, float(i)) for i in range(3)]
    imgs = np.full((3, 120, 160, 3), 0.5, np.float32)
    with pytest.raises(FrontendError, match="colmap frontend"):
        ColmapFrontend(FrontendSettings(colmap_max_features=512)).infer(frames, imgs)


def _sfm_model(f_model: float, seed: int = 0):
    """A noise-free SfM model: 10 cameras of a slowly moving, turning camera (f = 200 px,
    160x120, SIMPLE_RADIAL k = 0) looking at 150 points 2-4 m away; every point observed by
    every camera. The model's camera starts at ``f_model`` (poses and points are the truth).
    Returns (reconstruction, camera centres [10, 3])."""
    import cv2
    import pycolmap

    from colmap_vggtgs.geometry import se3_inverse

    rng = np.random.default_rng(seed)
    f, W, H = 200.0, 160, 120
    X = np.column_stack([rng.uniform(-3.0, 1.2, 150), rng.uniform(-0.9, 0.9, 150), rng.uniform(2, 4, 150)])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H,
                                                    params=[f_model, W / 2, H / 2, 0.0], camera_id=1))
    T = []
    for i in range(10):
        M = np.eye(4)
        M[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.08 * i, 0.03 * i]))[0]
        M[:3, 3] = [-0.03 * i, 0.01 * i, 0.0]
        T.append(M)
        xc = X @ M[:3, :3].T + M[:3, 3]
        uv = f * xc[:, :2] / xc[:, 2:] + [W / 2, H / 2]
        img = pycolmap.Image(name=f"{i:04d}.png", keypoints=np.ascontiguousarray(uv), camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.ascontiguousarray(M[:3, :4])))
    for p in range(len(X)):
        track = pycolmap.Track()
        for i in range(10):
            track.add_element(i + 1, p)
        rec.add_point3D(X[p], track, np.zeros(3, np.uint8))
    rec.update_point_3d_errors()
    return rec, se3_inverse(np.stack(T))[:, :3, 3]


def _centres(rec) -> np.ndarray:
    from colmap_vggtgs.geometry import se3_inverse

    T = []
    for i in range(1, rec.num_images() + 1):
        M = np.eye(4)
        M[:3] = rec.images[i].cam_from_world().matrix()
        T.append(M)
    return se3_inverse(np.stack(T))[:, :3, 3]


def test_colmap_refix_focal_readjusts_a_departed_model():
    """A model 35 % off the self-calibrated focal is re-adjusted with that focal fixed."""
    import pycolmap

    from colmap_vggtgs.frontend.colmap import ColmapFrontend, _focal
    from colmap_vggtgs.geometry import umeyama

    rec, c_gt = _sfm_model(f_model=130.0)
    assert rec.compute_mean_reprojection_error() > 5.0  # the wrong focal does not fit
    fe = ColmapFrontend()
    fe.focal_prior = 200.0
    new = fe._refix_focal(pycolmap, rec)
    assert new is not rec and _focal(new) == pytest.approx(200.0)
    assert new.compute_mean_reprojection_error() < 0.05
    sim = umeyama(_centres(new), c_gt)
    assert sim.s == pytest.approx(1.0, rel=0.02)
    assert np.abs(sim.apply(_centres(new)) - c_gt).max() < 0.005
    assert _focal(rec) == pytest.approx(130.0)  # the input model is left as it was
    # within the tolerated departure (25 %) the model is returned untouched
    fe.focal_prior = 180.0
    ok, _ = _sfm_model(f_model=200.0)
    assert fe._refix_focal(pycolmap, ok) is ok


def test_colmap_refix_focal_keeps_the_model_when_the_fixed_focal_does_not_fit():
    import pycolmap

    from colmap_vggtgs.frontend.colmap import ColmapFrontend, _focal

    rec, _ = _sfm_model(f_model=200.0)  # the truth, 0 px
    fe = ColmapFrontend()
    fe.focal_prior = 600.0  # a wrong self-calibration: 3x
    assert fe._refix_focal(pycolmap, rec) is rec
    assert _focal(rec) == pytest.approx(200.0)
    # and models far (> 2x) from the prior rank below every plausible one
    assert not fe._focal_plausible(rec)
    fe.focal_prior = 210.0
    assert fe._focal_plausible(rec)
    far, _ = _sfm_model(f_model=450.0)
    assert fe._rank(rec) > fe._rank(far)


def test_colmap_frames_at_an_outlying_depth_are_dropped():
    """Frames SfM registered "inside" the scene (their points 10x nearer than the others') are
    deregistered; a consistent model is left alone."""
    import pycolmap

    from colmap_vggtgs.frontend.colmap import drop_depth_outliers, frame_depths

    rec, _ = _sfm_model(f_model=200.0)
    assert drop_depth_outliers(rec, 4.0) == [] and rec.num_reg_images() == 10
    for image_id in (4, 8):  # move two cameras 2.7 m forward, into the point cloud (2-4 m away)
        img = rec.images[image_id]
        M = img.cam_from_world().matrix().copy()
        M[2, 3] -= 2.7
        rec.frames[img.frame_id].rig_from_world = pycolmap.Rigid3d(np.ascontiguousarray(M))
    d = frame_depths(rec)
    assert d[4] < d[1] / 4 and d[8] < d[1] / 4
    assert sorted(drop_depth_outliers(rec, 4.0)) == ["0003.png", "0007.png"]
    assert rec.num_reg_images() == 8 and not rec.images[4].has_pose
    assert drop_depth_outliers(rec, 4.0) == []


def test_focal_from_homographies():
    from scipy.spatial.transform import Rotation

    from colmap_vggtgs.frontend.colmap import focal_from_homographies

    W, H, f = 640, 480, 517.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    Rs = Rotation.from_rotvec(np.array([[0.1, 0, 0], [0, 0.15, 0], [0.05, -0.1, 0.02], [0, 0, 0.2]])).as_matrix()
    hs = [K @ R @ np.linalg.inv(K) for R in Rs]
    assert focal_from_homographies(hs, W, H) == pytest.approx(f, rel=1e-3)
    # Pure in-plane rotation leaves f unobservable, as do too few pairs: no estimate.
    assert focal_from_homographies(hs[3:], W, H) is None


def _tum_window(shared_data: Path, n: int = 25):
    import cv2

    from colmap_vggtgs.config import KeyframeSettings
    from colmap_vggtgs.keyframes import select_keyframes

    paths = sorted((shared_data / "tum_fr1_rpy" / "rgb").glob("*.jpg"))[:90]
    if len(paths) < 90:
        pytest.skip("tum_fr1_rpy/rgb incomplete")
    frames = [Frame(i, p.name, p, float(i)) for i, p in enumerate(paths)]
    load = lambda f: cv2.cvtColor(cv2.imread(str(f.path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255  # noqa: E731
    kf = select_keyframes(frames, load, KeyframeSettings())[:n]
    return [frames[i] for i in kf], np.stack([load(frames[i]) for i in kf])


@pytest.mark.slow
def test_colmap_frontend_on_tum_fr1_rpy(shared_data):
    import time

    from colmap_vggtgs.frontend.colmap import ColmapFrontend

    frames, imgs = _tum_window(shared_data)
    fe = ColmapFrontend(FrontendSettings())
    t = time.perf_counter()
    prior = fe.infer(frames, imgs)
    elapsed = time.perf_counter() - t
    assert len(prior.frame_indices) >= 20, prior.frame_indices
    assert prior.valid.sum() > 20000
    # The rotation-based focal prior is close to the factory calibration (fx 517.3).
    assert fe.focal_prior == pytest.approx(517.3, rel=0.05)
    # fr1/rpy is rotation-dominated: relative rotations are what SfM must get right.
    from scipy.spatial.transform import Rotation

    gt = np.loadtxt(shared_data / "tum_fr1_rpy" / "groundtruth.txt", comments="#")
    R_gt = []
    for f in prior.names:
        k = np.argmin(np.abs(gt[:, 0] - float(Path(f).stem)))
        R_gt.append(Rotation.from_quat(gt[k, 4:8]).as_matrix().T)  # cam_from_world rotation
    T_gt = np.tile(np.eye(4), (len(R_gt), 1, 1))
    T_gt[:, :3, :3] = np.stack(R_gt)
    assert np.median(_relative_rotation_errors(prior.cam_from_world, T_gt)) < 3.0
    assert elapsed < 300


def _window_ate_vs_tum(shared_data: Path, names: list[str], cam_from_world: np.ndarray) -> float:
    """Sim(3)-aligned ATE (m) of a window's camera centres against the TUM ground truth."""
    from colmap_vggtgs.eval.trajectory import evaluate_trajectory
    from colmap_vggtgs.geometry import se3_inverse
    from colmap_vggtgs.io.tum import read_tum

    gst, gT = read_tum(shared_data / "tum_fr1_rpy" / "groundtruth.txt")
    stamps = np.array([float(Path(n).stem) for n in names])
    return evaluate_trajectory(stamps, se3_inverse(np.asarray(cam_from_world, np.float64)), gst, gT).ate_rmse_m


@pytest.mark.slow
def test_the_ba_keeps_sfm_poses_that_the_photometric_refinement_would_worsen(shared_data):
    """Why ba.refine_poses=auto holds the COLMAP frontend's poses: on fr1/rpy's first window at
    the default 320 px working size, SfM's poses are closer to the ground truth than the
    Gaussian BA's refinement of them (14.1 mm against 20.8 mm in the full run); with auto the
    BA keeps them (tests/test_mapping.py shows it holds them exactly)."""
    import dataclasses

    import cv2

    from colmap_vggtgs.config import Settings
    from colmap_vggtgs.frontend.colmap import ColmapFrontend
    from colmap_vggtgs.mapping import run_submap_ba
    from colmap_vggtgs.mapping.ba import refines_poses

    frames, imgs = _tum_window(shared_data)
    imgs = np.stack([cv2.resize(im, (320, 240), interpolation=cv2.INTER_AREA) for im in imgs])
    prior = ColmapFrontend(FrontendSettings()).infer(frames, imgs)
    ba = Settings.from_preset("default").ba
    assert ba.refine_poses == "auto" and prior.source == "colmap" and not refines_poses(ba, prior)
    refined = run_submap_ba(prior, dataclasses.replace(ba, refine_poses="on"), "cpu")
    a_sfm = _window_ate_vs_tum(shared_data, prior.names, prior.cam_from_world)
    a_ref = _window_ate_vs_tum(shared_data, prior.names, refined.cam_from_world)
    print(f"{len(prior.names)} frames: window ATE SfM {a_sfm * 1000:.2f} mm, refined {a_ref * 1000:.2f} mm")
    assert a_sfm < 0.018 and a_ref > 1.2 * a_sfm


def test_colmap_frontend_is_repeatable_on_a_weak_window(shared_data):
    """The same window twice gives the same prior. fr1/rpy frames 0-40 at 320x240 are the
    weak case: with COLMAP's threads and RANSAC seeds left free, three runs of this window
    registered it at 168, 255 and 880 px."""
    import cv2

    from colmap_vggtgs.frontend.colmap import ColmapFrontend

    paths = sorted((shared_data / "tum_fr1_rpy" / "rgb").glob("*.jpg"))[:41:2]
    if len(paths) < 21:
        pytest.skip("tum_fr1_rpy/rgb incomplete")
    frames = [Frame(i, p.name, p, float(i)) for i, p in enumerate(paths)]
    imgs = np.stack([cv2.resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), (320, 240),
                                interpolation=cv2.INTER_AREA) for p in paths]).astype(np.float32) / 255
    a = ColmapFrontend(FrontendSettings()).infer(frames, imgs)
    b = ColmapFrontend(FrontendSettings()).infer(frames, imgs)
    assert a.frame_indices == b.frame_indices
    assert np.array_equal(a.cam_from_world, b.cam_from_world)
    assert np.array_equal(a.depth, b.depth)
    assert a.camera == b.camera


def _tum_windows(shared_data, starts, step=2, size=21):
    import cv2

    paths = sorted((shared_data / "tum_fr1_rpy" / "rgb").glob("*.jpg"))
    out = []
    for s0 in starts:
        ps = paths[s0:s0 + step * size:step]
        if len(ps) < size:
            pytest.skip("tum_fr1_rpy/rgb incomplete")
        frames = [Frame(s0 + i, p.name, p, float(s0 + i)) for i, p in enumerate(ps)]
        imgs = np.stack([cv2.resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), (320, 240),
                                    interpolation=cv2.INTER_AREA) for p in ps]).astype(np.float32) / 255
        out.append((frames, imgs))
    return out


def test_colmap_frontend_submit_gives_the_one_by_one_priors(shared_data):
    """Three fr1/rpy windows on two threads give exactly the priors of three infer calls in
    order, although the later windows take their focal prior from the earlier ones."""
    from colmap_vggtgs.frontend.colmap import ColmapFrontend

    windows = _tum_windows(shared_data, [0, 120, 240])
    one = ColmapFrontend(FrontendSettings())
    seq = [one.infer(f, im) for f, im in windows]
    par = ColmapFrontend(FrontendSettings(colmap_workers=2))
    assert par.workers == 2
    try:
        futures = [par.submit(f, im) for f, im in windows]
        got = [fu.result(timeout=600) for fu in futures]
    finally:
        par.close()
    for a, b in zip(seq, got):
        assert a.frame_indices == b.frame_indices
        assert np.array_equal(a.cam_from_world, b.cam_from_world)
        assert np.array_equal(a.depth, b.depth)
        assert a.camera == b.camera
    assert par.busy_seconds > 0


def test_focal_board_orders_concurrent_windows():
    """Window 1 publishes first but reads its sequence only after window 0 has published;
    a change of image size starts a new sequence; closing wakes a waiting window."""
    import threading

    from colmap_vggtgs.frontend.colmap import _FocalBoard

    board = _FocalBoard()
    t0, t1, t2 = board.reserve(), board.reserve(), board.reserve()
    got = {}
    th = threading.Thread(target=lambda: got.update(w1=board.sequence(t1, (320, 240))))
    board.publish(t1, (320, 240), 260.0)
    th.start()
    th.join(0.3)
    assert th.is_alive() and "w1" not in got  # waits for window 0
    board.publish(t0, (320, 240), 250.0)
    th.join(5)
    assert got["w1"] == [250.0, 260.0]
    board.publish(t0, (320, 240), 999.0)  # first publication wins
    board.publish(t2, (640, 480), None)
    assert board.sequence(t2, (640, 480)) == []  # new size: the 320x240 estimates do not count
    t3 = board.reserve()
    board.reserve()  # never published
    t5 = board.reserve()
    board.publish(t3, (640, 480), 500.0)
    board.publish(t5, (640, 480), 510.0)
    err = {}

    def wait():
        try:
            board.sequence(t5, (640, 480))
        except FrontendError as e:
            err["e"] = e

    th = threading.Thread(target=wait)
    th.start()
    th.join(0.3)
    assert th.is_alive()
    board.close()
    th.join(5)
    assert "stopped" in str(err["e"])


# --------------------------------------------------------------------------- VGGT wrapper
class _FakeVGGT:
    """Returns fixed pose encodings and depth at the model-input size (no network)."""

    def __init__(self, cam_from_world: np.ndarray, K_model: np.ndarray, depth_value: float):
        self.T, self.K, self.d = cam_from_world, K_model, depth_value
        self.seen = None

    def __call__(self, x, autocast_dtype=None, frames_chunk_size=None):
        from colmap_vggtgs.frontend.vggt import extri_intri_to_pose_encoding

        S, _, h, w = x.shape
        self.seen = (tuple(x.shape), autocast_dtype)
        enc = extri_intri_to_pose_encoding(torch.as_tensor(self.T[:, :3, :4]), torch.as_tensor(self.K), (h, w))
        return {"pose_enc": enc[None].float(), "depth": torch.full((1, S, h, w, 1), self.d),
                "depth_conf": torch.full((1, S, h, w), 3.0)}


def test_vggt_wrapper_decodes_and_rescales():
    from scipy.spatial.transform import Rotation

    from colmap_vggtgs.frontend.vggt_frontend import VGGTFrontend

    S, W, H = 3, 640, 480
    T = np.tile(np.eye(4), (S, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec([[0.1, 0.2, 0.0], [0.0, 0.3, 0.1], [0.2, 0.0, -0.1]]).as_matrix()
    T[:, :3, 3] = [[0.1, 0.0, 0.2], [0.3, -0.1, 0.0], [0.0, 0.2, 0.1]]
    # Model input for 640x480 is 518x392 (width 518, height a multiple of 14).
    f_model = 420.0
    K_model = np.tile(np.array([[f_model, 0, 259.0], [0, f_model, 196.0], [0, 0, 1]]), (S, 1, 1))
    fake = _FakeVGGT(T, K_model, 2.5)
    fe = VGGTFrontend(FrontendSettings(), "cpu", model=fake)
    frames = [Frame(i, f"{i}.png", None, float(i)) for i in range(S)]
    prior = fe.infer(frames, np.random.default_rng(0).random((S, H, W, 3), dtype=np.float32))
    assert fake.seen == ((S, 3, 392, 518), None)  # no autocast on CPU
    assert np.allclose(prior.cam_from_world, make_window_local(T), atol=1e-5)
    # K back at 640x480: per-axis scale 640/518 and 480/392, pixel-area convention.
    sx, sy = W / 518, H / 392
    assert prior.K[0, 0, 0] == pytest.approx(f_model * sx, rel=1e-5)
    assert prior.K[0, 1, 1] == pytest.approx(f_model * sy, rel=1e-5)
    assert prior.K[0, 0, 2] == pytest.approx((259.0 + 0.5) * sx - 0.5, abs=1e-3)
    assert prior.K[0, 1, 2] == pytest.approx((196.0 + 0.5) * sy - 0.5, abs=1e-3)
    assert prior.depth.shape == (S, H, W) and np.allclose(prior.depth[prior.valid], 2.5)
    assert prior.valid.mean() > 0.99 and np.allclose(prior.confidence, 3.0)


@pytest.mark.slow
def test_vggt_wrapper_with_tiny_reference_model(vggt_reference):
    from colmap_vggtgs.frontend.vggt import VGGTConfig, load_vggt
    from colmap_vggtgs.frontend.vggt_frontend import VGGTFrontend

    cfg = VGGTConfig.from_reference_json(vggt_reference / "tiny_config.json")
    model = load_vggt(vggt_reference / "tiny_weights.safetensors", "cpu", config=cfg)
    fe = VGGTFrontend(FrontendSettings(), "cpu", model=model)
    frames = [Frame(i, f"{i}.png", None, float(i)) for i in range(2)]
    imgs = np.random.default_rng(0).random((2, 90, 120, 3), dtype=np.float32)
    prior = fe.infer(frames, imgs)
    assert prior.source == "vggt" and prior.depth.shape == (2, 90, 120)
    assert np.allclose(prior.cam_from_world[0], np.eye(4))
    assert np.isfinite(prior.K).all() and prior.camera.width == 120
    assert prior.valid.any() and np.all(prior.confidence >= 1.0 - 1e-6)  # depth_conf = 1 + exp(.)


# --------------------------------------------------------------------------- make_frontend
@pytest.fixture
def no_weights(monkeypatch, tmp_path):
    monkeypatch.delenv("COLMAP_VGGTGS_VGGT_WEIGHTS", raising=False)
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HOME", str(tmp_path))
    return tmp_path


def test_make_frontend_kinds(no_weights, orbit_seq, caplog):
    import logging

    from colmap_vggtgs.frontend.colmap import ColmapFrontend

    assert isinstance(make_frontend(FrontendSettings(kind="colmap"), "cpu"), ColmapFrontend)
    with caplog.at_level(logging.INFO, logger="colmap_vggtgs.frontend"):
        fe = make_frontend(FrontendSettings(kind="auto"), "cpu")
    assert isinstance(fe, ColmapFrontend)
    assert "auto -> colmap" in caplog.text
    with pytest.raises(WeightsError, match="--vggt-weights PATH.*COLMAP_VGGTGS_VGGT_WEIGHTS"):
        make_frontend(FrontendSettings(kind="vggt"), "cpu")
    with pytest.raises(WeightsError):
        make_frontend(FrontendSettings(kind="auto", vggt_weights=str(no_weights / "missing.pt")), "cpu")
    assert isinstance(make_frontend(FrontendSettings(kind="synthetic"), "cpu", sequence=orbit_seq),
                      GroundTruthFrontend)
