"""Exporters: COLMAP model, 3DGS PLY, undistorted dataset, images, trajectories, calibration.

The synthetic case: Gaussians on the ground-truth surface of a synthetic sequence (back-
projected from its GT depth through its GT camera), GT poses and camera, GT depth standing
in for the rendered depth. Everything a trainer reads is read back and checked against GT.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.config import ExportSettings
from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.io.atomic import atomic_write_text, staging
from colmap_vggtgs.exporters.calibration import read_exported_camera, write_calibration
from colmap_vggtgs.exporters.colmap_model import (
    _remove_outliers, colmap_camera_to_ours, read_colmap_model, write_colmap_model)
from colmap_vggtgs.synthetic.reference_run import gaussians_from_depth
from colmap_vggtgs.exporters.images import image_size_of, link_images
from colmap_vggtgs.exporters.ply import gaussian_ply_attributes, read_gaussians_ply, write_gaussians_ply
from colmap_vggtgs.exporters.trajectory import world_from_cam, write_trajectories
from colmap_vggtgs.exporters.undistort import write_undistorted
from colmap_vggtgs.io.tum import read_tum
from colmap_vggtgs.synthetic import make_sequence
from colmap_vggtgs.types import Frame, Gaussians


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    seq = make_sequence(8, 128, 96, "orbit", supersample=1)
    folder = seq.write(tmp_path_factory.mktemp("input"))
    g, src = gaussians_from_depth(seq.images, seq.depth, seq.cam_from_world, seq.camera, stride=4)
    return seq, folder, g, src


@pytest.fixture(scope="module")
def model(synth, tmp_path_factory):
    seq, folder, g, src = synth
    out = tmp_path_factory.mktemp("out")
    info = write_colmap_model(out, seq.frames(), seq.cam_from_world, seq.camera, g,
                              settings=ExportSettings(text=True), keyframe_depths=seq.depth)
    return out, info


def _observations(rec):
    """[(image, point2D xy, point3D xyz)] for every track element."""
    out = []
    for pid, p in rec.points3D.items():
        for el in p.track.elements:
            img = rec.images[el.image_id]
            out.append((img, np.asarray(img.points2D[el.point2D_idx].xy), np.asarray(p.xyz)))
    return out


def test_colmap_model_reads_back_with_every_frame_registered(synth, model):
    seq, _, _, _ = synth
    out, info = model
    rec = read_colmap_model(out / "sparse" / "0")
    assert rec.num_reg_images() == len(seq) == info.num_images
    assert rec.num_frames() == len(seq) and rec.num_rigs() == 1
    names = {img.name: img for img in rec.images.values()}
    assert sorted(names) == sorted(seq.names)
    for i, name in enumerate(seq.names):
        img = names[name]
        assert img.has_pose
        T = np.eye(4)
        T[:3] = img.cam_from_world().matrix()
        np.testing.assert_allclose(T, seq.cam_from_world[i], atol=1e-9)
    (cam,) = rec.cameras.values()
    assert cam.model.name == "OPENCV" and (cam.width, cam.height) == (128, 96)
    np.testing.assert_allclose(cam.params, seq.camera.to_colmap("OPENCV")[1], rtol=1e-12)
    assert colmap_camera_to_ours(cam) == seq.camera
    # the text copy holds the same model
    assert (out / "sparse" / "0" / "images.txt").exists()
    import pycolmap

    rt = pycolmap.Reconstruction()
    rt.read_text(str(out / "sparse" / "0"))
    assert rt.num_reg_images() == len(seq) and rt.num_points3D() == rec.num_points3D()


def test_points3d_tracks_are_consistent_and_true(synth, model):
    seq, _, g, src = synth
    out, info = model
    rec = read_colmap_model(out / "sparse" / "0")
    assert rec.num_points3D() > 1000
    assert info.mean_track_length >= 2.0
    obs = _observations(rec)[::4]
    # Reprojection through the exported cameras and poses, computed by pycolmap itself.
    err = []
    for img, xy, X in obs:
        pc = img.cam_from_world() * X
        err.append(np.linalg.norm(img.camera.img_from_cam(pc[None])[0] - xy))
    assert np.mean(err) < 1.5 and rec.compute_mean_reprojection_error() < 1.5
    # Observations are genuine: GT depth at the observed pixel agrees with the point's depth.
    names = {n: i for i, n in enumerate(seq.names)}
    rel = []
    for img, xy, X in obs:
        i = names[img.name]
        z = (seq.cam_from_world[i][:3, :3] @ X + seq.cam_from_world[i][:3, 3])[2]
        u, v = np.rint(xy - 0.5).astype(int)  # COLMAP -> OpenCV pixel centres
        rel.append(abs(seq.depth[i, v, u] - z) / z)
    assert np.quantile(rel, 0.95) < 0.05
    # Each point lands (COLMAP convention) at its source pixel + 0.5 in its source frame.
    from scipy.spatial import cKDTree

    tree = cKDTree(g.means.double().numpy())
    hits = 0
    for img, xy, X in obs:
        d, j = tree.query(X)
        if d < 1e-5 and int(src[j, 0]) == names[img.name]:
            np.testing.assert_allclose(xy, src[j, 1:] + 0.5, atol=0.02)
            hits += 1
    assert hits > 200


def test_colmap_pixel_convention_half_pixel():
    """Our Camera (OpenCV, centre of the top-left pixel at 0) lands at +0.5 in COLMAP's."""
    from colmap_vggtgs.exporters.colmap_model import to_pycolmap_camera

    cam = Camera(200, 150, 180.0, 175.0, 101.3, 73.8, k1=-0.2, k2=0.05, k3=0.0, p1=0.002, p2=-0.001)
    pc = np.array([[0.1, -0.2, 1.0], [-0.4, 0.3, 2.0], [0.0, 0.0, 1.0], [0.3, 0.25, 1.5]])
    ours, valid = cam.project(pc)
    assert valid.all()
    for model in ("OPENCV", "FULL_OPENCV"):
        theirs = to_pycolmap_camera(cam, model, 1).img_from_cam(pc)
        np.testing.assert_allclose(theirs, ours + 0.5, atol=1e-9)
    cam3 = cam.replace(k3=0.03)
    theirs = to_pycolmap_camera(cam3, "FULL_OPENCV", 1).img_from_cam(pc)
    np.testing.assert_allclose(theirs, cam3.project(pc)[0] + 0.5, atol=1e-9)


def test_opencv_requires_k3_zero_and_full_opencv_keeps_it(synth, tmp_path):
    seq, _, g, _ = synth
    cam3 = seq.camera.replace(k3=0.02)
    with pytest.raises(ExportError, match="k3"):
        write_colmap_model(tmp_path, seq.frames(), seq.cam_from_world, cam3, None)
    assert not (tmp_path / "sparse" / "0").exists()
    info = write_colmap_model(tmp_path, seq.frames(), seq.cam_from_world, cam3, None,
                              settings=ExportSettings(camera_model="FULL_OPENCV"))
    (cam,) = read_colmap_model(info.path).cameras.values()
    assert cam.model.name == "FULL_OPENCV"
    assert colmap_camera_to_ours(cam) == cam3


def test_export_at_input_resolution_and_per_submap_cameras(synth, tmp_path):
    """Cameras rescale to the image size; per-submap cameras are assigned per frame."""
    seq, _, g, _ = synth
    cams = [seq.camera, seq.camera.replace(fx=seq.camera.fx * 1.01, k1=-0.24)]
    assign = [0] * 4 + [1] * 4
    info = write_colmap_model(tmp_path, seq.frames(), seq.cam_from_world, cams, g, image_size=(256, 192),
                              camera_assignment=assign, keyframe_depths=seq.depth)
    rec = read_colmap_model(info.path)
    assert rec.num_cameras() == 2 and rec.num_reg_images() == 8
    for img in rec.images.values():
        i = seq.names.index(img.name)
        assert img.camera_id == assign[i] + 1
        c = colmap_camera_to_ours(img.camera)
        ref = cams[assign[i]].scaled(256, 192)
        np.testing.assert_allclose(c.params(), ref.params(), atol=1e-9)
        assert abs(c.fx - 2 * cams[assign[i]].fx) < 1e-9
    assert rec.compute_mean_reprojection_error() < 1.5
    # observations at 2x resolution still hit the GT surface
    obs = _observations(rec)
    rel = []
    for img, xy, X in obs[::7]:
        i = seq.names.index(img.name)
        z = (seq.cam_from_world[i][:3, :3] @ X + seq.cam_from_world[i][:3, 3])[2]
        u, v = np.clip(np.rint((xy - 0.5 - 0.5) / 2 + 0.0).astype(int), 0, [127, 95])  # 2x -> 1x pixels
        rel.append(abs(seq.depth[i, v, u] - z) / z)
    assert np.median(rel) < 0.05


def test_point_filters_opacity_views_outliers_cap(synth, tmp_path):
    seq, _, g, _ = synth
    n = len(g)
    g2 = g.detach()
    g2.opacity_logits[: n // 2] = -5.0  # transparent: must go
    far = torch.tensor([[50.0, 50.0, 50.0]])  # an isolated floater in front of nobody
    g3 = Gaussians.concatenate([g2, g2.subset(slice(0, 1))])
    g3.means[-1] = far
    g3.opacity_logits[-1] = 5.0
    info = write_colmap_model(tmp_path, seq.frames(), seq.cam_from_world, seq.camera, g3,
                              settings=ExportSettings(max_points=700), keyframe_depths=seq.depth)
    c = info.points_filtered
    assert c["gaussians"] == n + 1 and c["opacity"] == n - n // 2 + 1
    assert c["visibility"] <= c["opacity"] - 1  # the floater is seen by nobody
    assert info.num_points3D == 700
    xyz = np.array([p.xyz for p in read_colmap_model(info.path).points3D.values()])
    assert np.abs(xyz).max() < 20
    # the z-buffer fallback (no rendered depth) also yields a consistent model
    info2 = write_colmap_model(tmp_path / "zb", seq.frames(), seq.cam_from_world, seq.camera, g,
                               settings=ExportSettings(max_points=2000))
    assert info2.num_points3D == 2000 and info2.mean_reprojection_error_px < 1.5


def test_statistical_outlier_removal_drops_floaters():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(2000, 3))
    pts[:10] = rng.normal(size=(10, 3)) * 0.1 + 30.0
    keep = _remove_outliers(pts, 20, 2.0)
    assert not np.isin(np.arange(10), keep).any() and len(keep) > 1800


def _read_classic_images_bin(path: Path) -> dict:
    """Minimal reader of the classic images.bin layout (as in 3DGS's read_write_model.py,
    the layout gsplat's and nerfstudio's readers expect)."""
    out = {}
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        for _ in range(n):
            image_id, qw, qx, qy, qz, tx, ty, tz, cam_id = struct.unpack("<idddddddi", f.read(64))
            name = b""
            while (c := f.read(1)) != b"\x00":
                name += c
            (np2d,) = struct.unpack("<Q", f.read(8))
            f.read(24 * np2d)
            out[name.decode()] = (np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cam_id, np2d)
        assert f.read() == b""
    return out


def test_classic_readers_understand_the_binary_model(synth, model):
    from colmap_vggtgs.geometry import quat_wxyz_to_rotmat

    seq, _, _, _ = synth
    out, info = model
    imgs = _read_classic_images_bin(out / "sparse" / "0" / "images.bin")
    assert sorted(imgs) == sorted(seq.names)
    for i, name in enumerate(seq.names):
        q, t, cam_id, _ = imgs[name]
        np.testing.assert_allclose(quat_wxyz_to_rotmat(q), seq.cam_from_world[i][:3, :3], atol=1e-9)
        np.testing.assert_allclose(t, seq.cam_from_world[i][:3, 3], atol=1e-9)
        assert cam_id == 1
    with open(out / "sparse" / "0" / "cameras.bin", "rb") as f:
        n, cam_id, model_id, w, h = struct.unpack("<QiiQQ", f.read(32))
        params = struct.unpack("<8d", f.read(64))
    assert (n, cam_id, model_id, w, h) == (1, 1, 4, 128, 96)  # 4 = OPENCV
    np.testing.assert_allclose(params, seq.camera.to_colmap("OPENCV")[1])
    with open(out / "sparse" / "0" / "points3D.bin", "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        for _ in range(n):
            pid, x, y, z, r, g, b, err, tl = struct.unpack("<QdddBBBdQ", f.read(51))
            f.read(8 * tl)
        assert f.read() == b""
    assert n == info.num_points3D


def test_gaussians_ply_layout_and_round_trip(synth, model, tmp_path):
    from plyfile import PlyData

    seq, _, g, _ = synth
    n = len(g)
    K = 3  # SH degree 1
    gen = torch.Generator().manual_seed(1)
    g1 = Gaussians(g.means, torch.randn(n, 4, generator=gen), g.log_scales, g.opacity_logits, g.sh_dc,
                   torch.randn(n, K, 3, generator=gen))
    path = write_gaussians_ply(tmp_path / "gaussians.ply", g1, sh_degree=1)
    ply = PlyData.read(str(path))
    assert ply.elements[0].name == "vertex" and not ply.text and ply.byte_order == "<"
    v = ply["vertex"].data
    assert list(v.dtype.names) == gaussian_ply_attributes(K)
    assert all(v.dtype[k] == np.dtype("<f4") for k in v.dtype.names)
    assert len(v) == n
    # f_rest is channel-major: f_rest_{c*K + k} = coefficient k of channel c
    for c in range(3):
        for k in range(K):
            np.testing.assert_allclose(v[f"f_rest_{c * K + k}"], g1.sh_rest[:, k, c].numpy(), rtol=1e-6)
    q = np.stack([v[f"rot_{i}"] for i in range(4)], 1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.abs((q * g1.quats.numpy()).sum(1)) / g1.quats.norm(dim=1).numpy(), 1, atol=1e-5)
    np.testing.assert_allclose(v["opacity"], g1.opacity_logits.numpy())
    np.testing.assert_allclose(v["scale_0"], g1.log_scales[:, 0].numpy())
    back = read_gaussians_ply(path)
    np.testing.assert_allclose(back.means.numpy(), g1.means.numpy())
    np.testing.assert_allclose(back.sh_rest.numpy(), g1.sh_rest.numpy(), rtol=1e-6)
    # the means live in the model's (COLMAP world) frame: every points3D is a PLY mean
    from scipy.spatial import cKDTree

    out, _ = model
    xyz = np.array([p.xyz for p in read_colmap_model(out / "sparse" / "0").points3D.values()])
    d, _ = cKDTree(back.means.double().numpy()).query(xyz)
    assert d.max() < 1e-5


def test_images_link_copy_and_video_frames(synth, tmp_path):
    seq, folder, _, _ = synth
    frames = seq.frames()
    p = link_images(tmp_path / "a", frames)
    assert sorted(x.name for x in p.iterdir()) == sorted(seq.names)
    assert all((p / n).is_symlink() and (p / n).resolve() == (folder / n).resolve() for n in seq.names)
    p = link_images(tmp_path / "b", frames[:3], copy=True)
    assert all((p / n).is_file() and not (p / n).is_symlink() for n in seq.names[:3])
    # nested names are kept; video frames are written as PNG by the callback
    vid = [Frame(i, f"video/frame_{i:06d}.png", None, float(i), video_index=i) for i in range(3)]
    p = link_images(tmp_path / "c", vid, load_image=lambda f: seq.images[f.index])
    import cv2

    img = cv2.imread(str(p / "video" / "frame_000001.png"))[:, :, ::-1] / 255.0
    assert np.abs(img - seq.images[1]).max() <= 0.5 / 255 + 1e-6
    with pytest.raises(ExportError, match="load_image"):
        link_images(tmp_path / "d", vid)
    assert not (tmp_path / "d" / "images").exists()


def test_undistorted_dataset_is_pinhole_with_consistent_sizes(synth, tmp_path):
    seq, _, g, _ = synth
    link_images(tmp_path, seq.frames())
    write_colmap_model(tmp_path, seq.frames(), seq.cam_from_world, seq.camera, g, keyframe_depths=seq.depth,
                       settings=ExportSettings(max_points=3000))
    und = write_undistorted(tmp_path)
    assert (und / "sparse" / "0" / "cameras.bin").exists() and not any(
        p.is_file() for p in (und / "sparse").iterdir())
    rec = read_colmap_model(und / "sparse" / "0")
    assert rec.num_reg_images() == len(seq)
    for cam in rec.cameras.values():
        assert cam.model.name == "PINHOLE"
    for img in rec.images.values():
        w, h = image_size_of(und / "images" / img.name)
        assert (w, h) == (img.camera.width, img.camera.height)
    # the undistorted model keeps the poses
    for img in rec.images.values():
        i = seq.names.index(img.name)
        np.testing.assert_allclose(img.cam_from_world().matrix(), seq.cam_from_world[i][:3], atol=1e-9)
    # and its points still reproject (undistorted tracks)
    assert rec.compute_mean_reprojection_error() < 1.5


def test_trajectories_and_calibration_json(synth, tmp_path):
    seq, _, _, _ = synth
    frames = seq.frames()
    traj, kf = write_trajectories(tmp_path, frames, seq.cam_from_world, keyframe_indices=[0, 3, 7])
    ts, T = read_tum(traj)
    np.testing.assert_allclose(ts, seq.timestamps)
    np.testing.assert_allclose(T, world_from_cam(seq.cam_from_world), atol=1e-8)
    np.testing.assert_allclose(np.linalg.inv(T[2]), seq.cam_from_world[2], atol=1e-8)
    ts_k, T_k = read_tum(kf)
    np.testing.assert_allclose(ts_k, seq.timestamps[[0, 3, 7]])
    np.testing.assert_allclose(T_k, T[[0, 3, 7]], atol=1e-12)

    class Sub:  # duck-typed SubmapResult
        def __init__(self, i, cam, prior):
            self.index, self.camera, self.prior_camera, self.frame_indices = i, cam, prior, [i, i + 1]

    prior = seq.camera.pinhole().replace(fx=100.0)
    p = write_calibration(tmp_path, seq.camera, "OPENCV", (256, 192), [Sub(0, seq.camera, prior)])
    d = json.loads(p.read_text())
    assert d["exported"]["model"] == "OPENCV" and d["exported"]["convention"] == "colmap"
    assert (d["exported"]["width"], d["exported"]["height"]) == (256, 192)
    assert Camera.from_dict(d["working"]) == seq.camera
    assert Camera.from_dict(d["submaps"][0]["prior"]) == prior
    assert d["submaps"][0]["frame_indices"] == [0, 1]
    np.testing.assert_allclose(read_exported_camera(p).params(), seq.camera.scaled(256, 192).params(), atol=1e-12)


def test_atomic_writes_keep_the_old_output_on_failure(tmp_path):
    f = atomic_write_text(tmp_path / "x.txt", "old")
    with pytest.raises(RuntimeError):
        with staging(f) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert f.read_text() == "old"
    d = tmp_path / "dir"
    with staging(d, directory=True) as tmp:
        (tmp / "a").write_text("1")
    with staging(d, directory=True) as tmp:  # a folder replaces a folder
        (tmp / "b").write_text("2")
    assert sorted(p.name for p in d.iterdir()) == ["b"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir", "x.txt"]  # no temporaries left


def test_summary_table_and_self_contained_report(synth, tmp_path):
    import base64
    import re

    from colmap_vggtgs.exporters.report import format_summary_table, make_summary, write_report

    seq, _, _, _ = synth

    class Sub:  # duck-typed SubmapResult
        def __init__(self, i, status="ok"):
            self.index, self.status, self.message = i, status, "pure rotation" if status != "ok" else ""
            self.camera = seq.camera.replace(fx=seq.camera.fx + i)
            self.prior_camera = seq.camera.pinhole()
            self.loss_history = list(np.linspace(1.0, 0.1, 50) * (i + 1))
            self.names = seq.names[i * 3:i * 3 + 4]

    summary = make_summary(frames=8, keyframes=7, submaps=[Sub(0), Sub(1, "degenerate"), Sub(2)],
                           loops_accepted=1, loops_rejected=2, camera=seq.camera,
                           timings={"frontend": 2.0, "ba": 30.0, "export": 1.5},
                           cam_from_world=seq.cam_from_world, keyframe_indices=[0, 2, 4, 6],
                           output=str(tmp_path), device="cpu")
    table = format_summary_table(summary)
    for needle in ("frames", "keyframes", "submaps", "1 / 2", "degenerate", "OPENCV", "fx 108.80", "33.5 s"):
        assert needle in table, needle
    p = write_report(tmp_path, summary)
    text = p.read_text()
    srcs = re.findall(r"src='([^']*)'", text)
    assert len(srcs) == 4 and all(s.startswith("data:image/png;base64,") for s in srcs)
    for s in srcs:
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "http" not in text and "<script" not in text and "<link" not in text
    assert "pure rotation" in text and "Calibration per submap" in text
    # without trajectory in the summary, the report reads OUT/trajectory.tum
    write_trajectories(tmp_path, seq.frames(), seq.cam_from_world, [0, 3])
    text = write_report(tmp_path, {"frames": 8, "keyframes": 2, "submaps": 1}).read_text()
    assert "Trajectory" in text and len(re.findall(r"src='data:image/png", text)) == 1


def test_full_disk_becomes_export_error(synth, model, tmp_path):
    """COLMAP's writers do not report a full disk; the exporter reads every model back."""
    import errno
    import shutil

    from colmap_vggtgs.exporters.colmap_model import verify_model

    _, info = model
    bad = tmp_path / "bad"
    shutil.copytree(info.path, bad)
    verify_model(bad, info.num_images, info.num_points3D)  # intact: passes
    with open(bad / "points3D.bin", "r+b") as f:  # what ENOSPC leaves behind
        f.truncate(1000)
    with pytest.raises(ExportError, match="failed"):
        verify_model(bad, info.num_images, info.num_points3D)
    with pytest.raises(ExportError, match="(?i)no space left"):
        with staging(tmp_path / "x.bin") as tmp:
            tmp.write_bytes(b"123")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad"]
