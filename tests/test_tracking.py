"""Non-keyframe tracking: submap choice, interpolation, and photometric SE(3) refinement."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from colmap_vggtgs.camera import backproject_depth
from colmap_vggtgs.config import TrackingSettings
from colmap_vggtgs.geometry import Sim3, rotation_angle_deg, se3_exp, se3_inverse
from colmap_vggtgs.tracking import (
    follow_keyframes, interpolate_pose, keyframe_poses_from_submaps, refine_poses, submap_for_frame, track_frames)
from colmap_vggtgs.types import Frame, Gaussians, SubmapResult

SH_C0 = 0.28209479177387814


def colored_submap(images, depth, cam_from_world, camera, idx, stride=2, scale=1.0, index=0,
                   size_factor=0.7, dtype=torch.float32) -> SubmapResult:
    """A SubmapResult from ground truth: coloured isotropic Gaussians on the GT surface of
    frames ``idx``, in camera idx[0]'s frame with lengths times ``scale``."""
    T0 = cam_from_world[idx[0]]
    cams = np.stack([cam_from_world[i] @ se3_inverse(T0) for i in idx])
    cams[:, :3, 3] *= scale
    params = torch.as_tensor(camera.params())
    pts, sizes, cols = [], [], []
    for k, i in enumerate(idx):
        P = backproject_depth(torch.as_tensor(depth[i]).double(), params, stride).reshape(-1, 3).numpy()
        z = P[:, 2]
        ok = np.isfinite(z) & (z > 0)
        wfc = se3_inverse(cams[k])
        pts.append((P[ok] * scale) @ wfc[:3, :3].T + wfc[:3, 3])
        sizes.append(size_factor * stride * z[ok] * scale / camera.fx)
        cols.append(images[i][::stride, ::stride].reshape(-1, 3)[ok])
    means = torch.as_tensor(np.concatenate(pts), dtype=dtype)
    N = len(means)
    g = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]], dtype=dtype).repeat(N, 1),
                  torch.log(torch.as_tensor(np.concatenate(sizes), dtype=dtype))[:, None].repeat(1, 3),
                  torch.full((N,), 4.0, dtype=dtype),
                  (torch.as_tensor(np.concatenate(cols), dtype=dtype) - 0.5) / SH_C0,
                  torch.zeros(N, 0, 3, dtype=dtype), observations=torch.ones(N, dtype=dtype))
    d = np.stack([depth[i] * scale for i in idx]).astype(np.float32)
    d[~np.isfinite(d)] = 0
    return SubmapResult(index=index, frame_indices=list(idx), names=[f"{i:06d}.png" for i in idx],
                        cam_from_world=cams, camera=camera, gaussians=g, exposure=np.zeros((len(idx), 2)),
                        depth=d, prior_camera=camera)


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, camera-centre error) of two cam_from_world poses."""
    dR = float(rotation_angle_deg(T_est[:3, :3] @ T_gt[:3, :3].T))
    c = -T_est[:3, :3].T @ T_est[:3, 3]
    cg = -T_gt[:3, :3].T @ T_gt[:3, 3]
    return dR, float(np.linalg.norm(c - cg))


def _submap_stub(frame_indices, index, cams=None):
    n = len(frame_indices)
    from colmap_vggtgs.camera import Camera

    cam = Camera(8, 6, 10.0, 10.0, 3.5, 2.5)
    g = Gaussians(torch.zeros(1, 3), torch.tensor([[1.0, 0, 0, 0]]), torch.zeros(1, 3), torch.zeros(1),
                  torch.zeros(1, 3), torch.zeros(1, 0, 3))
    return SubmapResult(index, list(frame_indices), [str(i) for i in frame_indices],
                        cams if cams is not None else np.stack([np.eye(4)] * n), cam, g,
                        np.zeros((n, 2)), np.zeros((n, 6, 8), np.float32), cam)


def test_submap_choice_and_keyframe_poses():
    s0 = _submap_stub([0, 3, 6], 0)
    s1 = _submap_stub([6, 9, 12], 1)
    assert [submap_for_frame(i, [s0, s1]) for i in (0, 2, 5, 6, 7, 20)] == [0, 0, 0, 1, 1, 1]
    # a failed window between them: frames of the gap go to the nearer submap in frames
    s2 = _submap_stub([30, 33, 36], 2)
    assert [submap_for_frame(i, [s0, s1, s2]) for i in (12, 13, 20, 21, 22, 29, 40)] == [1, 1, 1, 1, 2, 2, 2]
    from colmap_vggtgs.export import frame_submap_assignment
    from colmap_vggtgs.types import Frame

    frames = [Frame(index=i, name=str(i), path=None, timestamp=float(i)) for i in range(41)]
    assert list(frame_submap_assignment(frames, [s0, s1, s2])) == [submap_for_frame(i, [s0, s1, s2])
                                                                   for i in range(41)]
    G = [Sim3(), Sim3(2.0, np.eye(3), np.array([1.0, 0, 0]))]
    kf = keyframe_poses_from_submaps([s0, s1], G)
    # the overlap keyframe 6 takes the later submap's pose (its identity, moved by G_1)
    assert np.allclose(kf[6], G[1].transform_cam_from_world(np.eye(4)))
    assert set(kf) == {0, 3, 6, 9, 12}


def test_interpolate_pose_slerp_and_centres():
    from scipy.spatial.transform import Rotation

    Ta = np.eye(4)
    Rb = Rotation.from_euler("y", 40, degrees=True).as_matrix()
    Tb = np.eye(4)
    Tb[:3, :3] = Rb
    Tb[:3, 3] = -Rb @ np.array([1.0, 0.0, 0.0])  # centre at x = 1
    T = interpolate_pose(Ta, Tb, 0.25)
    assert rotation_angle_deg(T[:3, :3]) == pytest.approx(10.0, abs=1e-9)
    assert np.allclose(-T[:3, :3].T @ T[:3, 3], [0.25, 0, 0], atol=1e-12)
    assert np.allclose(interpolate_pose(Ta, Tb, 0.0), Ta) and np.allclose(interpolate_pose(Ta, Tb, 1.0), Tb)


def test_frames_of_a_failed_window_start_from_the_world_keyframes_around_them():
    """Submaps 0 (keyframes 0, 4) and 1 (keyframes 20, 24) share no keyframe: frames 5-19 lie
    outside both submaps' keyframes. Each starts (tracking disabled: stays) at the interpolation
    of the world poses of keyframes 4 and 20, not at one submap's last or first keyframe."""
    from scipy.spatial.transform import Rotation

    def pose(deg, x):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("y", deg, degrees=True).as_matrix()
        T[:3, 3] = [x, 0, 0]
        return T

    s0 = _submap_stub([0, 4], 0, np.stack([pose(0, 0), pose(5, 0.1)]))
    s1 = _submap_stub([20, 24], 1, np.stack([pose(0, 0), pose(4, 0.1)]))
    G = [Sim3(), Sim3(0.8, Rotation.from_euler("y", 30, degrees=True).as_matrix(), np.array([0.3, 0, 0.1]))]
    frames = [Frame(i, f"{i}.png", None, float(i)) for i in range(25)]
    out = track_frames(frames, lambda f: None, None, [s0, s1], G, TrackingSettings(enabled=False))
    kf4 = G[0].transform_cam_from_world(s0.cam_from_world[1])
    kf20 = G[1].transform_cam_from_world(s1.cam_from_world[0])
    for i in (5, 10, 12, 13, 19):  # both halves of the gap, whichever submap tracks them
        assert np.allclose(out[i], interpolate_pose(kf4, kf20, (i - 4) / 16), atol=1e-9), i
    # the rotation goes smoothly across the gap: no jump where the tracking submap changes
    steps = [rotation_angle_deg(out[i + 1][:3, :3] @ out[i][:3, :3].T) for i in range(4, 20)]
    assert max(steps) < 1.01 * min(steps) + 1e-6


def _orbit_pose(deg: float, x: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", deg, degrees=True).as_matrix()
    T[:3, 3] = [x, 0.02 * deg, 0]
    return T


def test_frames_follow_their_submaps_adjusted_keyframes():
    """Two submaps (keyframes 0, 4, 8 and 8, 12, 16) of a known trajectory, every frame posed
    through its submap's transform. The global BA moves submap 0's keyframes by one rigid motion
    and submap 1's by another; the frames between follow exactly, a frame keeps its pose
    relative to its keyframes, and the adjusted keyframes are taken as they are."""
    from scipy.spatial.transform import Rotation

    truth = np.stack([_orbit_pose(3.0 * i, 0.05 * i) for i in range(17)])
    G = [Sim3(), Sim3(0.5, Rotation.from_euler("z", 20, degrees=True).as_matrix(), np.array([0.1, 0.2, 0.3]))]
    spans = [[0, 4, 8], [8, 12, 16]]
    subs = [_submap_stub(sp, k, G[k].inverse().transform_cam_from_world(truth[sp])) for k, sp in enumerate(spans)]
    frames = [Frame(i, f"{i}.png", None, float(i)) for i in range(17)]
    M = [Sim3(1.0, Rotation.from_euler("x", 2, degrees=True).as_matrix(), np.array([0.01, 0, 0])),
         Sim3(1.0, Rotation.from_euler("y", -3, degrees=True).as_matrix(), np.array([0, 0.02, 0]))]
    moved = np.stack([M[0 if i < 8 else 1].inverse().transform_cam_from_world(truth[i][None])[0] for i in range(17)])
    # the overlap keyframe 8 moves with submap 0 (the earlier one, as the trajectory files take it)
    adjusted = {i: moved[i] if i != 8 else M[0].inverse().transform_cam_from_world(truth[8][None])[0]
                for i in (0, 4, 8, 12, 16)}
    out = follow_keyframes(frames, truth, subs, G, adjusted)
    for i in adjusted:
        assert np.allclose(out[i], adjusted[i], atol=1e-12)
    for i in (1, 2, 3, 5, 6, 7):  # between submap 0's keyframes: its motion exactly
        assert np.allclose(out[i], moved[i], atol=1e-9), i
    for i in (13, 14, 15):  # between submap 1's keyframes 12 and 16
        assert np.allclose(out[i], moved[i], atol=1e-9), i
    # frames 9-11 lie between keyframe 8 (moved with submap 0) and 12 (with submap 1): they blend
    # the two motions by time, and so lie between the two candidate poses
    for i in (9, 10, 11):
        c = se3_inverse(out[i])[:3, 3]
        a = se3_inverse(M[0].inverse().transform_cam_from_world(truth[i][None])[0])[:3, 3]
        b = se3_inverse(moved[i])[:3, 3]
        w = (i - 8) / 4
        assert np.allclose(c, (1 - w) * a + w * b, atol=1e-9), i
    # no adjusted keyframe: the poses stay; one in submap 1 only: submap 0's frames stay
    assert np.array_equal(follow_keyframes(frames, truth, subs, G, {}), truth)
    out = follow_keyframes(frames, truth, subs, G, {16: moved[16]})
    assert np.array_equal(out[:8], truth[:8]) and np.allclose(out[13], moved[13], atol=1e-9)

    # a failed window between them: submap 1 holds keyframes 12 and 16 only, and frames 9-11 were
    # tracked in submap 0, past its last keyframe. They blend submap 0's motion (through keyframe
    # 8) with submap 1's (through keyframe 12, the sequence's next), by time; one side alone would
    # leave a jump at keyframe 12
    subs = [subs[0], _submap_stub([12, 16], 1, G[1].inverse().transform_cam_from_world(truth[[12, 16]]))]
    adjusted = {i: M[0 if i <= 8 else 1].inverse().transform_cam_from_world(truth[i][None])[0]
                for i in (0, 4, 8, 12, 16)}
    out = follow_keyframes(frames, truth, subs, G, adjusted)
    for i in (9, 10, 11):
        c = se3_inverse(out[i])[:3, 3]
        a = se3_inverse(M[0].inverse().transform_cam_from_world(truth[i][None])[0])[:3, 3]
        b = se3_inverse(moved[i])[:3, 3]
        w = (i - 8) / 4
        assert np.linalg.norm(a - b) > 0.01 and np.allclose(c, (1 - w) * a + w * b, atol=1e-9), i
    for i in (13, 14, 15):
        assert np.allclose(out[i], moved[i], atol=1e-9), i

    # the global BA also registered the failed window's keyframe 10 (no submap holds it), moved by
    # a third motion: it takes its pose, and frames 9 and 11 blend it with their nearer
    # submap-held side (keyframes 8 and 12) through its tracked pose
    M2 = Sim3(1.0, Rotation.from_euler("z", 4, degrees=True).as_matrix(), np.array([0, 0, 0.03]))
    adjusted[10] = M2.inverse().transform_cam_from_world(truth[10][None])[0]
    out = follow_keyframes(frames, truth, subs, G, adjusted)
    assert np.allclose(out[10], adjusted[10], atol=1e-12)
    by = [M[0], M2, M[1]]
    for i, (a_motion, b_motion) in ((9, (0, 1)), (11, (1, 2))):
        c = se3_inverse(out[i])[:3, 3]
        a = se3_inverse(by[a_motion].inverse().transform_cam_from_world(truth[i][None])[0])[:3, 3]
        b = se3_inverse(by[b_motion].inverse().transform_cam_from_world(truth[i][None])[0])[:3, 3]
        assert np.linalg.norm(a - b) > 0.01 and np.allclose(c, 0.5 * a + 0.5 * b, atol=1e-9), i
    for i in (13, 14, 15):
        assert np.allclose(out[i], moved[i], atol=1e-9), i


def test_track_frames_without_refinement_interpolates_in_world():
    """With tracking disabled every non-keyframe gets the interpolated pose, keyframes their
    BA poses, all mapped through world_from_submap."""
    from scipy.spatial.transform import Rotation

    cams = []
    for k in range(3):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", 10 * k, degrees=True).as_matrix()
        T[:3, 3] = [0.1 * k, 0, 0]
        cams.append(T)
    s0 = _submap_stub([0, 4, 8], 0, np.stack(cams))
    G = [Sim3(1.5, Rotation.from_euler("x", 30, degrees=True).as_matrix(), np.array([0.0, 1.0, 2.0]))]
    frames = [Frame(i, f"{i}.png", None, float(i)) for i in range(10)]
    out = track_frames(frames, lambda f: None, None, [s0], G, TrackingSettings(enabled=False))
    assert out.shape == (10, 4, 4)
    for i, k in ((0, 0), (4, 1), (8, 2)):
        assert np.allclose(out[i], G[0].transform_cam_from_world(cams[k]))
    mid = G[0].transform_cam_from_world(interpolate_pose(cams[0], cams[1], 0.5))
    assert np.allclose(out[2], mid)
    assert np.allclose(out[9], out[8])  # after the last keyframe: hold its pose


def _tracking_scenario(device):
    """A GT-built submap of keyframes 0, 4, 8, 12 and target images rendered from it at the GT
    poses of all 13 frames. (The synthetic images themselves are not used as targets: opaque
    isotropic Gaussians on the GT surface render about a pixel off the ray-traced images, since
    the nearer neighbour wins each pixel on slanted faces, which moves the photometric optimum;
    a BA-refined map has no such bias.)"""
    from colmap_vggtgs.render import render
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(13, trajectory="orbit", supersample=2)
    sm = colored_submap(seq.images, seq.depth, seq.cam_from_world, seq.camera, [0, 4, 8, 12])
    T_sub = np.stack([seq.cam_from_world[i] @ se3_inverse(seq.cam_from_world[0]) for i in range(13)])
    g = sm.gaussians.to(device)
    with torch.no_grad():
        targets = render(g, torch.as_tensor(T_sub, dtype=torch.float32, device=device),
                         torch.as_tensor(seq.camera.params(), dtype=torch.float32, device=device),
                         seq.camera.width, seq.camera.height).rgb.cpu().numpy()
    return seq, sm, targets, T_sub


@pytest.mark.slow
@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.gpu)])
def test_refine_recovers_perturbed_poses(device):
    """~2 deg / ~2 cm perturbations of 9 frames come back to < 0.25 deg / < 5 mm (3 m depth) in
    the default 90 iterations. (With the earlier defaults, lr 2e-3 / 1e-3 and a two-level
    pyramid, they stalled at 0.3 deg / 1.8 cm: rotation and translation trade off in the valley.)"""
    device = torch.device(device)
    seq, sm, targets, T_sub = _tracking_scenario(device)
    test = [1, 2, 3, 5, 6, 7, 9, 10, 11]
    T_gt = T_sub[test]
    rng = np.random.default_rng(0)
    xi = np.concatenate([rng.normal(size=(len(test), 3)) * 0.02, rng.normal(size=(len(test), 3)) * 0.02], 1)
    T_init = se3_exp(torch.as_tensor(xi)) @ torch.as_tensor(T_gt)  # ~2 cm, ~2 deg
    T, _, l0, l1 = refine_poses(sm.gaussians.to(device), seq.camera, torch.as_tensor(targets[test]),
                                T_init, TrackingSettings())
    for k in range(len(test)):
        r0, t0 = pose_errors(T_init[k].numpy(), T_gt[k])
        r1, t1 = pose_errors(T[k].cpu().numpy(), T_gt[k])
        assert r0 > 0.5 or t0 > 0.01  # the perturbation is real
        assert r1 < 0.25 and t1 < 0.005, (k, r1, t1)
    assert (l1 < l0).all()


@pytest.mark.slow
@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.gpu)])
def test_track_frames_end_to_end(device):
    device = torch.device(device)
    seq, sm, targets, T_sub = _tracking_scenario(device)
    G = [Sim3(1.3, np.eye(3), np.array([0.2, 0.0, 0.1]))]
    out = track_frames(seq.frames(), lambda f: targets[f.index], None, [sm], G, TrackingSettings(), device)
    world_gt = G[0].transform_cam_from_world(T_sub)
    for i in range(13):
        r, t = pose_errors(out[i], world_gt[i])
        assert r < 0.5 and t < 0.01 * 1.3, (i, r, t)


def test_interior_frames_tracked_ahead_give_the_same_poses():
    """A submap's interior non-keyframes (strictly between its first and last keyframe) depend on
    that submap alone: tracked ahead with track_interior (as a GPU run does while later windows
    are mapped), track_frames returns bit for bit what it computes itself; the frames after the
    last submap's last keyframe are tracked there."""
    from colmap_vggtgs.render import render
    from colmap_vggtgs.synthetic import make_sequence
    from colmap_vggtgs.tracking import interior_frames, track_interior

    seq = make_sequence(15, trajectory="orbit", supersample=2)
    s0 = colored_submap(seq.images, seq.depth, seq.cam_from_world, seq.camera, [0, 4, 8], index=0)
    s1 = colored_submap(seq.images, seq.depth, seq.cam_from_world, seq.camera, [8, 12], index=1, scale=0.7)
    assert interior_frames(s0) == [1, 2, 3, 5, 6, 7] and interior_frames(s1) == [9, 10, 11]
    G = [Sim3(), Sim3(1.3, np.eye(3), np.array([0.1, 0.0, 0.0]))]  # any: tracking is in the submap frame
    T0 = seq.cam_from_world[0]
    T_sub = np.stack([seq.cam_from_world[i] @ se3_inverse(T0) for i in range(15)])
    with torch.no_grad():
        targets = render(s0.gaussians, torch.as_tensor(T_sub, dtype=torch.float32),
                         torch.as_tensor(seq.camera.params(), dtype=torch.float32),
                         seq.camera.width, seq.camera.height).rgb.numpy()
    frames = seq.frames()
    load = lambda f: targets[f.index]  # noqa: E731
    settings = TrackingSettings(iterations=6, batch_size=2)
    plain = track_frames(frames, load, None, [s0, s1], G, settings)
    ahead = {sm.index: track_interior(frames, load, sm, settings) for sm in (s0, s1)}
    assert sorted(ahead[1]) == [9, 10, 11]
    reused = track_frames(frames, load, None, [s0, s1], G, settings, interior=ahead)
    np.testing.assert_array_equal(plain, reused)
    # the poses came from `ahead`: altered there, they show in the output
    ahead[0][2] = (np.eye(4), 0.0, 0.0)
    moved = track_frames(frames, load, None, [s0, s1], G, settings, interior=ahead)
    np.testing.assert_array_equal(moved[2], np.eye(4))
    np.testing.assert_array_equal(np.delete(moved, 2, 0), np.delete(plain, 2, 0))
