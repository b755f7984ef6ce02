"""Synthetic scenes: exact rendering through the OPENCV model, trajectories, files."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.synthetic import (TRAJECTORIES, default_camera, make_sequence,
                                     make_trajectory)


def _visible_clean_corners(seq, i, margin_px=8, win=4):
    """Projected GT corners of frame i that are unoccluded and whose neighbourhood
    (2 win + 1 px square) shows only the corner's own face."""
    scene, cam = seq.scene, seq.camera
    T = seq.cam_from_world[i]
    X = seq.corner_points()
    Xc = X @ T[:3, :3].T + T[:3, 3]
    uv, ok = cam.project(Xc)
    ok &= (uv[:, 0] > margin_px) & (uv[:, 0] < cam.width - 1 - margin_px)
    ok &= (uv[:, 1] > margin_px) & (uv[:, 1] < cam.height - 1 - margin_px)
    # Isolated: no other projected corner within 2.5 windows (oblique, tiny cells).
    cand = np.nonzero(ok)[0]
    if len(cand):
        dist = np.linalg.norm(uv[cand, None] - uv[None, cand], axis=-1)
        np.fill_diagonal(dist, np.inf)
        ok[cand[dist.min(1) < 2.5 * win]] = False
    centre = -T[:3, :3].T @ T[:3, 3]
    # Unoccluded: the ray towards the corner first hits the scene at the corner.
    t, face, _ = scene.intersect(centre, X[ok] - centre)
    idx = np.nonzero(ok)[0][np.abs(t - 1.0) < 1e-6]
    # The neighbourhood sees a single face: cast rays through a pixel window (one batch).
    gx, gy = np.meshgrid(np.arange(-win, win + 1), np.arange(-win, win + 1))
    offs = np.stack([gx.ravel(), gy.ravel()], 1)
    if len(idx) == 0:
        return idx, uv
    px = (np.round(uv[idx])[:, None, :] + offs[None]).reshape(-1, 2)
    _, f, _ = scene.intersect(centre, cam.rays(px) @ T[:3, :3])  # world directions R^T d (rows)
    _, f0, _ = scene.intersect(centre, X[idx] - centre)
    keep = idx[np.all(f.reshape(len(idx), -1) == f0[:, None], axis=1)]
    return np.array(keep, dtype=int), uv


def _corner_errors(seq, win):
    errs = []
    for i in range(len(seq)):
        keep, uv = _visible_clean_corners(seq, i, win=win + 1)
        gray = cv2.cvtColor(seq.images[i], cv2.COLOR_RGB2GRAY)
        for j in keep:
            # Start ~1 px off the truth so the refinement has to find the corner itself.
            start = (uv[j] + np.array([0.8, -0.6])).astype(np.float32).reshape(1, 1, 2)
            ref = cv2.cornerSubPix(gray, start, (win, win), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4))
            errs.append(ref.reshape(2) - uv[j])
    return np.array(errs)


def test_rendered_corners_match_projected_ground_truth():
    """Exactness: GT checker corners projected with the GT (distorted) camera land
    on the rendered X-junctions (cv2.cornerSubPix) within 0.5 px, without bias.

    Uses the clean grey checker texture (same ray caster, no blobs that would
    bias the detector) with 4x4 supersampling at 320x240."""
    seq = make_sequence(num_frames=2, width=320, height=240, texture="checker", supersample=4)
    e = _corner_errors(seq, win=4)
    n = np.linalg.norm(e, axis=1)
    print(f"checker 320x240: {len(n)} corners, bias {e.mean(0)}, median {np.median(n):.3f} px, "
          f"p90 {np.percentile(n, 90):.3f} px, max {n.max():.3f} px")
    assert len(n) >= 50, f"too few clean corners visible ({len(n)})"
    assert n.max() < 0.5
    assert np.median(n) < 0.15
    assert np.linalg.norm(e.mean(0)) < 0.03


@pytest.mark.parametrize("texture", ["checker", "rich"])
def test_default_renders_are_unbiased(texture):
    """The default (2x2 supersampled, rich texture) images: corner positions
    scatter only by detector noise; the mean offset is ~0."""
    seq = make_sequence(num_frames=2, width=320, height=240, texture=texture)
    e = _corner_errors(seq, win=4)
    n = np.linalg.norm(e, axis=1)
    print(f"{texture} default: {len(n)} corners, bias {e.mean(0)}, median {np.median(n):.3f} px, "
          f"p90 {np.percentile(n, 90):.3f} px")
    assert len(n) >= 50
    assert np.median(n) < 0.3
    assert np.percentile(n, 90) < 0.6
    assert np.linalg.norm(e.mean(0)) < 0.05


def test_distortion_is_really_rendered():
    """The same view rendered with a pinhole camera differs, and the difference is
    explained by the distortion: warping the pinhole render through the model
    reproduces the distorted one."""
    seq = make_sequence(num_frames=2, width=160, height=120)
    cam = seq.camera
    img_pin, _ = seq.render(seq.cam_from_world[0], cam.pinhole())
    img_dist = seq.images[0]
    assert np.abs(img_pin - img_dist).mean() > 0.03
    # For every pixel of the distorted image, where it looks in the pinhole image.
    grid = np.stack(np.meshgrid(np.arange(cam.width), np.arange(cam.height)), -1).reshape(-1, 2)
    xy = cam.unproject(grid.astype(np.float64))
    mx = (cam.fx * xy[:, 0] + cam.cx).reshape(cam.height, cam.width).astype(np.float32)
    my = (cam.fy * xy[:, 1] + cam.cy).reshape(cam.height, cam.width).astype(np.float32)
    warped = cv2.remap(img_pin, mx, my, cv2.INTER_LINEAR)
    inside = (mx > 2) & (mx < cam.width - 3) & (my > 2) & (my < cam.height - 3)
    # Resampling blurs high-frequency texture, so compare with a tolerance well
    # below the pinhole-vs-distorted difference.
    err = np.abs(warped - img_dist)[inside].mean()
    assert err < 0.5 * np.abs(img_pin - img_dist)[inside].mean()


def test_depth_is_z_depth_and_consistent_with_pose():
    seq = make_sequence(num_frames=3, width=80, height=60)
    cam = seq.camera
    T0, T1 = seq.cam_from_world[0], seq.cam_from_world[2]
    d0 = seq.depth[0]
    assert np.all(d0 > 0.1)
    # Back-project frame 0's depth and re-project into frame 2: depth must agree.
    grid = np.stack(np.meshgrid(np.arange(cam.width), np.arange(cam.height)), -1).reshape(-1, 2)
    xy = cam.unproject(grid.astype(np.float64))
    Xc0 = np.concatenate([xy, np.ones((len(xy), 1))], 1) * d0.reshape(-1, 1)
    Xw = (Xc0 - T0[:3, 3]) @ T0[:3, :3]
    Xc1 = Xw @ T1[:3, :3].T + T1[:3, 3]
    uv, ok = cam.project(Xc1)
    ok &= (uv[:, 0] > 1) & (uv[:, 0] < cam.width - 2) & (uv[:, 1] > 1) & (uv[:, 1] < cam.height - 2)
    centre1 = -T1[:3, :3].T @ T1[:3, 3]
    t, _, _ = seq.scene.intersect(centre1, Xw[ok] - centre1)
    vis = np.nonzero(ok)[0][np.abs(t - 1) < 1e-6]  # not occluded in frame 2
    assert len(vis) > 0.5 * len(Xw)
    d1 = cv2.remap(seq.depth[2], uv[vis, 0].astype(np.float32).reshape(1, -1),
                   uv[vis, 1].astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR)[0]
    rel = np.abs(d1 - Xc1[vis, 2]) / Xc1[vis, 2]
    # Interpolation across depth edges makes a few outliers; the bulk is exact.
    assert np.median(rel) < 2e-3 and np.mean(rel < 0.01) > 0.95


def test_trajectories_and_determinism():
    for kind in TRAJECTORIES:
        T = make_trajectory(kind, 40)
        assert T.shape == (40, 4, 4)
        R = T[:, :3, :3]
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.tile(np.eye(3), (40, 1, 1)), atol=1e-12)
        centres = -np.einsum("nji,nj->ni", R, T[:, :3, 3])
        travel = np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()
        if kind == "rotation":
            assert travel < 1e-9
        else:
            assert 0.5 < travel < 5.0, (kind, travel)
        if kind == "loop":
            np.testing.assert_allclose(T[-1], T[0], atol=1e-9)
        if kind == "orbit":
            extent = np.ptp(centres, axis=0).max()
            assert 0.5 <= extent <= 1.0
    a = make_sequence(4, 64, 48, trajectory="line", seed=3)
    b = make_sequence(4, 64, 48, trajectory="line", seed=3)
    np.testing.assert_array_equal(a.images, b.images)
    a.images[:] = 0  # the cache hands out copies
    c = make_sequence(4, 64, 48, trajectory="line", seed=3)
    assert c.images.mean() > 0.1


def test_scenes_differ_and_images_are_textured():
    room = make_sequence(3, 160, 120, trajectory="orbit")
    other = make_sequence(3, 160, 120, trajectory="orbit", scene="other")
    assert room.images.shape == (3, 120, 160, 3) and room.images.dtype == np.float32
    assert room.depth.shape == (3, 120, 160) and room.depth.dtype == np.float32
    assert 0.0 <= room.images.min() and room.images.max() <= 1.0
    assert np.abs(room.images - other.images).mean() > 0.1
    gray = cv2.cvtColor(room.images[0], cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(gray, 500, 0.01, 3)
    assert corners is not None and len(corners) > 150
    sift = cv2.SIFT_create()
    kp = sift.detect((gray * 255).astype(np.uint8), None)
    assert len(kp) > 80


def test_resolution_independence_and_custom_camera():
    small = make_sequence(2, 80, 60)
    large = make_sequence(2, 160, 120)
    down = cv2.resize(large.images[1], (80, 60), interpolation=cv2.INTER_AREA)
    assert np.abs(down - small.images[1]).mean() < 0.06
    assert small.camera == default_camera(80, 60)
    assert large.camera.scaled(80, 60) == pytest.approx(small.camera) or np.allclose(
        large.camera.scaled(80, 60).params(), small.camera.params())
    cam = Camera(100, 80, 90.0, 92.0, 49.0, 41.0, k1=0.1)
    seq = make_sequence(2, trajectory="rotation", camera=cam)
    assert seq.images.shape == (2, 80, 100, 3) and seq.camera == cam


def test_write_and_frames(tmp_path):
    from colmap_vggtgs.io.tum import read_tum

    seq = make_sequence(5, 64, 48)
    folder = seq.write(tmp_path / "synth")
    assert sorted(p.name for p in folder.glob("*.png")) == seq.names
    img = cv2.cvtColor(cv2.imread(str(folder / seq.names[2])), cv2.COLOR_BGR2RGB) / 255.0
    assert np.abs(img - seq.images[2]).max() <= 0.5 / 255 + 1e-6
    ts, world_from_cam = read_tum(folder / "groundtruth.txt")
    np.testing.assert_allclose(ts, seq.timestamps)
    np.testing.assert_allclose(np.linalg.inv(world_from_cam), seq.cam_from_world, atol=1e-7)
    calib = json.loads((folder / "calibration.json").read_text())
    assert calib["model"] == "FULL_OPENCV" and calib["convention"] == "opencv"
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = calib["params"][:9]
    np.testing.assert_allclose([fx, fy, cx, cy, k1, k2, k3, p1, p2], seq.camera.params())
    frames = seq.frames()
    assert [f.name for f in frames] == seq.names and frames[3].timestamp == 3.0
    assert frames[0].path == folder / "000000.png"
    # Reading the folder back gives the same names and timestamps (numeric stems),
    # so a run on it evaluates against groundtruth.txt by timestamp.
    from colmap_vggtgs.config import InputSettings
    from colmap_vggtgs.io import read_frames

    src = read_frames(folder, InputSettings(max_size=0))
    assert [f.name for f in src.frames] == seq.names
    np.testing.assert_allclose([f.timestamp for f in src.frames], ts)
    assert np.abs(src.load(4) - seq.images[4]).max() <= 0.5 / 255 + 1e-6


@pytest.mark.slow
def test_speed_40_frames():
    from colmap_vggtgs.synthetic import scene as synthetic

    synthetic._SEQ_CACHE.clear()
    t0 = time.process_time()
    seq = make_sequence(40, 160, 120, trajectory="loop", seed=11)
    dt = time.process_time() - t0
    print(f"40 frames at 160x120: {dt:.2f} s CPU")
    assert len(seq) == 40
    assert dt < 15.0
