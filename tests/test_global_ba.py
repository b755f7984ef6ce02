"""Global keyframe bundle adjustment (align.global_ba): submap transforms re-anchored on SIFT
tracks across all keyframes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_vggtgs.align.global_ba import fit_similarity, refine_submap_transforms
from colmap_vggtgs.config import GlobalBASettings, Settings
from colmap_vggtgs.eval.trajectory import align_positions
from colmap_vggtgs.geometry import Sim3, se3_inverse
from colmap_vggtgs.tracking import keyframe_poses_from_submaps


def _sim3(seed: int, scale: float, angle_deg: float, shift: float) -> Sim3:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    return Sim3(scale, R, rng.normal(size=3) * shift)


def _rot_deg(R: np.ndarray) -> float:
    from colmap_vggtgs.eval.trajectory import _rotation_angle_deg  # atan2 form: exact near 0

    return float(_rotation_angle_deg(R))


def test_fit_similarity_recovers_a_known_transform_exactly():
    rng = np.random.default_rng(3)
    local = np.tile(np.eye(4), (6, 1, 1))
    local[:, :3, :3] = Rotation.random(6, random_state=4).as_matrix()
    local[:, :3, 3] = rng.normal(size=(6, 3)) * 0.05  # centres a few cm apart, as in fr1/rpy
    G = _sim3(5, 1.7, 40.0, 2.0)
    fit = fit_similarity(local, G.transform_cam_from_world(local))
    assert fit is not None
    assert abs(fit.s - G.s) < 1e-9 and _rot_deg(fit.R.T @ G.R) < 1e-6 and np.allclose(fit.t, G.t, atol=1e-9)
    assert fit_similarity(local[:2], local[:2]) is None  # too few pairs


class _Source:
    """What the stage needs of a FrameSource: original images and their size."""

    def __init__(self, images: np.ndarray):
        self.images = (np.clip(images, 0, 1) * 255 + 0.5).astype(np.uint8)
        self.original_size = (self.images.shape[2], self.images.shape[1])

    def load_original(self, i: int) -> np.ndarray:
        return self.images[int(i)]


@pytest.fixture(scope="module")
def chain():
    """Three rigid submaps of a synthetic orbit (each in its own frame: a known Sim(3) from the
    world), sharing their boundary keyframes, and a drifted chain of world_from_submap."""
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(num_frames=24, width=320, height=240, trajectory="orbit", supersample=1)
    spans = [range(0, 9), range(8, 17), range(16, 24)]
    truth = [Sim3(), _sim3(1, 0.6, 25.0, 1.0), _sim3(2, 1.5, -30.0, 1.0)]
    submaps = []
    for k, (span, G) in enumerate(zip(spans, truth)):
        fi = np.array(list(span))
        local = G.inverse().transform_cam_from_world(seq.cam_from_world[fi])  # cam_from_submap
        submaps.append(SimpleNamespace(index=k, frame_indices=fi, cam_from_world=local, camera=seq.camera,
                                       status="ok"))
    # drift as a chain accumulates it: the later submaps scaled, turned and shifted in the world
    drift = [Sim3(), _sim3(7, 1.06, 2.0, 0.05), _sim3(8, 0.93, -3.0, 0.08)]
    drifted = [D @ G for D, G in zip(drift, truth)]
    return seq, submaps, truth, drifted


def _keyframe_ate(seq, submaps, world) -> float:
    return _ate(seq, keyframe_poses_from_submaps(submaps, world, earlier=True))


def _ate(seq, kf: dict) -> float:
    """RMSE of the camera centres in ``kf`` ({frame: cam_from_world}) after a Sim(3) fit."""
    idx = sorted(kf)
    c = se3_inverse(np.stack([kf[i] for i in idx]))[:, :3, 3]
    g = se3_inverse(seq.cam_from_world[idx])[:, :3, 3]
    S = align_positions(c, g)
    return float(np.sqrt((np.linalg.norm(S.apply(c) - g, axis=1) ** 2).mean()))


@pytest.mark.slow
def test_global_ba_undoes_chain_drift(chain, capfd):
    seq, submaps, truth, drifted = chain
    settings = Settings().merged({"global_ba": {"enabled": True}}).global_ba
    world, report, adjusted = refine_submap_transforms(submaps, drifted, _Source(seq.images), seq.camera, settings,
                                                       threads=2)
    err = capfd.readouterr().err  # COLMAP's INFO lines (hundreds) stay off the console
    assert "Triangulating image" not in err and "bundle adjustment" not in err.lower(), err[:500]
    assert report["ran"], report
    assert report["keyframes_adjusted"] == 24 and report["points"] > 500
    assert report["reprojection_error"] < 1.0
    extent = np.ptp(se3_inverse(seq.cam_from_world)[:, :3, 3], axis=0).max()
    before, after = _keyframe_ate(seq, submaps, drifted), _keyframe_ate(seq, submaps, world)
    assert before > 0.01 * extent  # the drift is there to undo
    assert after < 0.1 * before and after < 0.003 * extent, (before, after, extent)
    # the relative transforms between submaps are the true ones
    for a, b in ((0, 1), (1, 2)):
        est, gt = world[a].inverse() @ world[b], truth[a].inverse() @ truth[b]
        assert _rot_deg(est.R.T @ gt.R) < 0.2
        assert abs(est.s / gt.s - 1) < 0.03
    # the world frame stays the pose graph's: submap 0 barely moves
    assert _rot_deg(world[0].R.T @ drifted[0].R) < 2.0 and abs(world[0].s / drifted[0].s - 1) < 0.05
    # the adjusted keyframe poses themselves, in that world: as good as the re-anchored submaps
    assert sorted(adjusted) == list(range(24)) and _ate(seq, adjusted) < 0.003 * extent
    kf = keyframe_poses_from_submaps(submaps, world, earlier=True)
    assert max(np.linalg.norm(se3_inverse(adjusted[i])[:3, 3] - se3_inverse(kf[i])[:3, 3]) for i in kf) < 0.01 * extent


def test_global_ba_off_or_failing_keeps_the_pose_graph(chain):
    seq, submaps, _, drifted = chain
    world, report, adjusted = refine_submap_transforms(submaps, drifted, _Source(seq.images), seq.camera,
                                                       GlobalBASettings())
    assert world == drifted and not report["ran"] and "off" in report["message"] and adjusted == {}

    class Broken(_Source):
        def load_original(self, i):
            raise OSError("unreadable frame")

    world, report, adjusted = refine_submap_transforms(submaps, drifted, Broken(seq.images), seq.camera,
                                                       GlobalBASettings(enabled=True), threads=1)
    assert world == drifted and not report["ran"] and "unreadable frame" in report["message"] and adjusted == {}


@pytest.mark.slow
def test_global_ba_refines_a_wrong_focal_length(chain):
    """Given a camera 6 % too long in focal length, the adjustment recovers the focal (the
    principal point is held) and undoes the drift; holding the wrong focal fixed does worse."""
    seq, submaps, truth, drifted = chain
    wrong = seq.camera.replace(fx=seq.camera.fx * 1.06, fy=seq.camera.fy * 1.06)
    extent = np.ptp(se3_inverse(seq.cam_from_world)[:, :3, 3], axis=0).max()
    ate = {}
    for refine in (True, False):
        settings = Settings().merged({"global_ba": {"enabled": True, "refine_calibration": refine}}).global_ba
        world, report, _ = refine_submap_transforms(submaps, drifted, _Source(seq.images), wrong, settings, threads=2)
        assert report["ran"], report
        model, params = report["camera"]["model"], report["camera"]["params"]
        assert model == ("OPENCV" if refine else "FULL_OPENCV") and report["camera"]["width"] == seq.camera.width
        f_want = seq.camera if refine else wrong  # refined back to the truth, or held
        assert abs(params[0] / f_want.fx - 1) < 0.01 and abs(params[1] / f_want.fy - 1) < 0.01
        assert params[2] == pytest.approx(wrong.cx + 0.5) and params[3] == pytest.approx(wrong.cy + 0.5)
        ate[refine] = _keyframe_ate(seq, submaps, world)
    assert ate[True] < 0.003 * extent, (ate, extent)
    assert ate[True] < ate[False], ate


@pytest.mark.slow
def test_global_ba_registers_the_frames_of_a_failed_window(chain):
    """The middle submap failed: frames 9-15 are held by no submap. Given as extra frames, they
    are matched with their neighbours, registered into the adjusted model by absolute pose and
    adjusted with the keyframes: posed as accurately as them, while the submaps are still
    re-anchored on their own keyframes alone."""
    seq, submaps, truth, drifted = chain
    outer, world_in = [submaps[0], submaps[2]], [drifted[0], drifted[2]]
    settings = Settings().merged({"global_ba": {"enabled": True}}).global_ba
    world, report, adjusted = refine_submap_transforms(outer, world_in, _Source(seq.images), seq.camera, settings,
                                                       threads=2, extra_frames=range(24))
    assert report["ran"], report
    assert report["extra_frames"] == 7 and report["extra_registered"] == 7, report
    assert report["keyframes_adjusted"] == 17 and "+7 of 7 frames outside the submaps" in report["message"]
    assert sorted(adjusted) == list(range(24))
    extent = np.ptp(se3_inverse(seq.cam_from_world)[:, :3, 3], axis=0).max()
    # the keyframes' error, and the registered frames' against the same alignment
    kf_idx = [i for i in range(24) if not 9 <= i <= 15]
    c = se3_inverse(np.stack([adjusted[i] for i in range(24)]))[:, :3, 3]
    g = se3_inverse(seq.cam_from_world)[:, :3, 3]
    S = align_positions(c[kf_idx], g[kf_idx])
    err = np.linalg.norm(S.apply(c) - g, axis=1)
    # measured: at most 2.2 mm over the keyframes and 2.0 mm over the registered frames (extent 0.8)
    assert err[kf_idx].max() < 0.005 * extent and err[9:16].max() < 0.005 * extent, (err, extent)
    assert _keyframe_ate(seq, outer, world) < 0.1 * _keyframe_ate(seq, outer, world_in)


def test_keyframe_pairs_add_the_revisits():
    """A camera pans 80 degrees and back over 41 keyframes (2 degrees apart, a wall 2 m away):
    with ``covisible`` the pairs gain keyframes of the way back that see what a keyframe of the
    way out saw, and none that look elsewhere."""
    from colmap_vggtgs.align.global_ba import keyframe_pairs
    from colmap_vggtgs.camera import Camera

    cam = Camera(320, 240, 250.0, 250.0, 159.5, 119.5)  # 65 degrees across
    yaw = np.concatenate([np.arange(0, 82, 2), np.arange(78, -2, -2)]).astype(float)  # 0..80..0
    kf, depths = {}, {}
    xs, ys = np.meshgrid(np.linspace(0, 319, 8), np.linspace(0, 239, 6))
    rays = np.stack([(xs.ravel() - cam.cx) / cam.fx, (ys.ravel() - cam.cy) / cam.fy, np.ones(48)], 1)
    for i, a in enumerate(yaw):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("y", a, degrees=True).as_matrix().T  # cam_from_world
        kf[i] = T
        depths[i] = rays * 2.0
    seq = keyframe_pairs(kf, 5, 0, 0.5, cam, depths)
    assert seq == [(i, j) for i in range(len(yaw)) for j in range(i + 1, min(len(yaw), i + 6))]
    pairs = keyframe_pairs(kf, 5, 4, 0.5, cam, depths)
    extra = [(i, j) for i, j in pairs if j - i > 5]
    assert set(seq) < set(pairs) and extra
    assert all(abs(yaw[i] - yaw[j]) < 33 for i, j in extra)  # half the view overlaps: < 32.5 deg apart
    assert max(j - i for i, j in extra) > 60  # the way back, not only the next keyframes
    per = np.bincount([i for i, _ in extra], minlength=len(yaw))
    assert per.max() <= 4 and (per > 0).sum() > 30
