"""The export's fast paths write what the plain ones do, bit for bit.

* ``project_frame`` (one mask, one gather, on columns) against the straightforward
  projection through :meth:`Camera.project`;
* the visibility test on several threads against one thread;
* the undistorted dataset written in two passes on a thread (images first, from the cameras
  alone) against the one-call writer.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.config import ExportSettings
from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.exporters import colmap_model
from colmap_vggtgs.exporters.colmap_model import (
    _undistorted_bounds, colmap_frames_model, project_frame, select_points, write_colmap_model)
from colmap_vggtgs.exporters.images import link_images
from colmap_vggtgs.exporters.undistort import UndistortedWriter, write_undistorted
from colmap_vggtgs.synthetic.reference_run import gaussians_from_depth
from colmap_vggtgs.geometry import se3_exp
from colmap_vggtgs.synthetic import make_sequence


def _reference_project(points_world, cam_from_world, camera, bounds):
    """The projection written plainly: transform, front test, bounds, Camera.project, image test."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    pc = points_world @ np.ascontiguousarray(T[:3, :3].T) + T[:3, 3]
    front = pc[:, 2] > 1e-6
    idx, pc = np.flatnonzero(front), pc[front]
    if bounds is not None:
        u, v = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        keep = (u >= bounds[0]) & (u <= bounds[1]) & (v >= bounds[2]) & (v <= bounds[3])
        idx, pc = idx[keep], pc[keep]
    uv, ok = camera.project(pc)
    ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] < camera.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < camera.height - 0.5)
    return idx[ok], uv[ok], pc[ok, 2]


@pytest.mark.parametrize("with_bounds", [True, False])
def test_project_frame_matches_camera_project_bit_for_bit(with_bounds):
    import torch

    rng = np.random.default_rng(3)
    cam = Camera(160, 120, 110.0, 108.0, 81.3, 58.9, k1=-0.31, k2=0.12, k3=-0.02, p1=0.002, p2=-0.001)
    # points all around the camera: behind it, on its plane, far outside the image, inside it
    pts = rng.normal(size=(20000, 3)) * np.array([2.0, 1.5, 2.0])
    pts[:50, 2] = 0.0
    T = se3_exp(torch.tensor([0.1, -0.2, 0.05, 0.3, -0.1, 0.2], dtype=torch.float64)).numpy()
    bounds = _undistorted_bounds(cam) if with_bounds else None
    got = project_frame(pts, T, cam, bounds)
    ref = _reference_project(pts, T, cam, bounds)
    assert len(ref[0]) > 1000  # a real test: many points land in the image
    for a, b in zip(got, ref):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert all(np.array_equal(a, b) for a, b in zip(project_frame(pts, T, cam, bounds, cam.max_radius2()), ref))


@pytest.fixture(scope="module")
def scene():
    seq = make_sequence(6, 96, 72, "orbit", supersample=1)
    g, _ = gaussians_from_depth(seq.images, seq.depth, seq.cam_from_world, seq.camera, stride=2)
    return seq, g


@pytest.mark.parametrize("use_depth", [True, False])
def test_threaded_visibility_equals_one_thread(scene, monkeypatch, use_depth):
    seq, g = scene
    n = len(seq.cam_from_world)
    args = (g, seq.cam_from_world, [seq.camera], np.zeros(n, np.int64), np.arange(n),
            seq.depth if use_depth else None)
    kw = dict(min_opacity=0.0, max_points=500, seed=4)
    monkeypatch.setattr(colmap_model, "_observer_workers", lambda frames: 1)
    one = select_points(*args, **kw)
    monkeypatch.setattr(colmap_model, "_observer_workers", lambda frames: 3)
    three = select_points(*args, **kw)
    assert one[3] == three[3] and one[3]["points3D"] > 100
    assert np.array_equal(one[0], three[0]) and np.array_equal(one[1], three[1])
    assert len(one[2]) == len(three[2]) == n
    for (ia, ua), (ib, ub) in zip(one[2], three[2]):
        assert np.array_equal(ia, ib) and np.array_equal(ua, ub)


def _tree(root: Path) -> dict[str, bytes]:
    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = Path(dirpath) / f
            out[str(p.relative_to(root))] = p.read_bytes()
    return out


def _same_tree(a: Path, b: Path) -> None:
    ta, tb = _tree(a), _tree(b)
    assert sorted(ta) == sorted(tb)
    assert [k for k in ta if ta[k] != tb[k]] == []


@pytest.fixture(scope="module")
def exported(scene, tmp_path_factory):
    """A run folder with OUT/images and OUT/sparse/0 of the synthetic scene (distorted camera)."""
    seq, g = scene
    folder = seq.write(tmp_path_factory.mktemp("input"))
    out = tmp_path_factory.mktemp("out")
    frames = seq.frames()
    assert all(Path(f.path).parent == folder for f in frames)
    link_images(out, frames)
    settings = ExportSettings(max_points=800)
    info = write_colmap_model(out, frames, seq.cam_from_world, seq.camera, g, keyframe_depths=seq.depth,
                              settings=settings)
    frames_model = lambda: colmap_frames_model(frames, seq.cam_from_world, seq.camera, settings=settings)  # noqa: E731
    return out, info, frames_model


def test_frames_model_has_the_cameras_and_images_of_the_written_model(exported):
    import pycolmap

    out, info, frames_model = exported
    a, b = frames_model(), pycolmap.Reconstruction(str(info.path))
    assert a.num_points3D() == 0 and sorted(a.cameras) == sorted(b.cameras) and sorted(a.images) == sorted(b.images)
    for cid in a.cameras:
        assert a.cameras[cid].model == b.cameras[cid].model and np.array_equal(a.cameras[cid].params, b.cameras[cid].params)
    for iid in a.images:
        ia, ib = a.images[iid], b.images[iid]
        assert (ia.name, ia.camera_id) == (ib.name, ib.camera_id)
        assert np.array_equal(ia.cam_from_world().matrix(), ib.cam_from_world().matrix())


@pytest.mark.parametrize("keep_stereo", [False, True])
def test_two_pass_undistortion_writes_the_same_files(exported, tmp_path, keep_stereo):
    out, info, frames_model = exported
    one = write_undistorted(out, keep_stereo=keep_stereo)
    os.replace(one, tmp_path / "one")
    with UndistortedWriter(out, frames_model(), keep_stereo=keep_stereo) as w:
        w.model_written(num_images=info.num_images, num_points3D=info.num_points3D)
        two = w.result()
    assert two == out / "undistorted" and info.num_points3D > 100
    _same_tree(tmp_path / "one", two)
    assert [p.name for p in out.iterdir() if p.name.startswith(".tmp-")] == []


def test_undistortion_writer_closed_early_or_failing_leaves_nothing(exported, tmp_path):
    out, info, frames_model = exported
    os.symlink(out / "images", tmp_path / "images")
    with UndistortedWriter(tmp_path, frames_model()) as w:
        pass  # left before the model was written: cancelled
    with pytest.raises(ExportError):
        w.result()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images"]
    with UndistortedWriter(tmp_path, frames_model()) as w:  # a model that is not there
        w.model_written(tmp_path / "sparse" / "0")
        with pytest.raises(ExportError, match="no COLMAP model"):
            w.result()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images"]
    for key, what in (("num_points3D", "points3D"), ("num_images", "images")):  # the wrong model: caught
        with UndistortedWriter(tmp_path, frames_model()) as w:
            w.model_written(out / "sparse" / "0", **{key: getattr(info, key) + 1})
            with pytest.raises(ExportError, match=f"has .* {what}, its source"):
                w.result()
        assert sorted(p.name for p in tmp_path.iterdir()) == ["images"]
