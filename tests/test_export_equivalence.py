"""The export's fast paths write what the plain ones do, bit for bit.

* ``project_frame`` (one mask, one gather, on columns) against the straightforward
  projection through :meth:`Camera.project`;
* the visibility test on several threads against one thread.
"""

from __future__ import annotations

import numpy as np
import pytest

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.exporters import colmap_model
from colmap_vggtgs.exporters.colmap_model import _undistorted_bounds, project_frame, select_points
from colmap_vggtgs.exporters.groundtruth import gaussians_from_depth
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
