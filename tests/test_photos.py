"""Photo collections: input kind, ground-truth readers, pair selection, the principal-point prior,
covisible windows and priors cut from a model (math on small inputs, readers on ../shared/data)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from colmap_vggtgs.eval.photo_gt import is_photo_gt, read_photo_gt
from colmap_vggtgs.errors import EvaluationError
from colmap_vggtgs.sfm.calibrate import combine_with_prior
from colmap_vggtgs.sfm.photos import PhotoSettings, photo_pairs

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data not found at {DATA}")


def test_prior_keeps_a_well_observed_principal_point_and_centres_a_poor_one():
    centre = np.array([768.0, 512.0])
    pp = np.array([758.0, 502.0])
    sharp = combine_with_prior(pp, np.diag([0.5 ** 2, 0.5 ** 2]), centre, prior_std=30.0)
    assert np.allclose(sharp, pp, atol=0.01)
    vague = combine_with_prior(pp, np.diag([300.0 ** 2, 300.0 ** 2]), centre, prior_std=30.0)
    assert np.allclose(vague, centre, atol=0.2)
    # half-way where the two are equally certain
    half = combine_with_prior(pp, np.diag([30.0 ** 2, 30.0 ** 2]), centre, prior_std=30.0)
    assert np.allclose(half, (pp + centre) / 2, atol=1e-6)
    # no covariance (rank-deficient adjustment): the centre
    assert np.allclose(combine_with_prior(pp, np.full((2, 2), np.inf), centre, 30.0), centre)


def test_photo_pairs_exhaustive_then_retrieval():
    s = PhotoSettings(exhaustive_up_to=5, retrieval_neighbours=2, sequential_neighbours=1)
    assert photo_pairs(5, s) == [(i, j) for i in range(5) for j in range(i + 1, 5)]
    # 8 photos in two scenes (0-3, 4-7): retrieval pairs stay inside a scene but for order neighbours
    d = np.zeros((8, 2))
    d[:4, 0] = 1.0
    d[4:, 1] = 1.0
    d += 0.01 * np.arange(8)[:, None]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pairs = photo_pairs(8, s, d)
    cross = [(a, b) for a, b in pairs if (a < 4) != (b < 4)]
    assert cross == [(3, 4)]  # the file-order neighbour only
    assert all((i, i + 1) in pairs for i in range(7))
    assert len(pairs) < 28


def _tum_like_strecha(tmp_path: Path) -> Path:
    p = tmp_path / "cameras_gt.json"
    p.write_text(json.dumps({"distortion": [0, 0, 0, 0, 0], "cameras": {"a.jpg": {
        "K": [[100, 0, 50], [0, 100, 40], [0, 0, 1]], "R_world_from_cam": np.eye(3).tolist(),
        "center_world": [1, 2, 3], "width": 100, "height": 80}}}))
    return p


def test_strecha_reader_poses_and_bad_files(tmp_path):
    gt = read_photo_gt(_tum_like_strecha(tmp_path))
    T = gt.pose("images/a.jpg")  # matched on the file name
    assert np.allclose(T[:3, 3], [-1, -2, -3])
    assert gt.shared_camera().fx == 100 and is_photo_gt(tmp_path / "cameras_gt.json")
    bad = tmp_path / "bad.json"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(EvaluationError, match="UTF-8"):
        read_photo_gt(bad)
    bad.write_text(json.dumps({"cameras": {"a.jpg": {"K": "x", "R_world_from_cam": 1, "center_world": [1],
                                                     "width": 1, "height": 1}}}))
    with pytest.raises(EvaluationError):
        read_photo_gt(bad)


@needs_data
def test_middlebury_reader_turns_cameras_into_the_files_frame():
    """The shared temple images are the parameter file's frame rotated: the scene's bounding box
    (Middlebury README) must project inside the files' 480 x 640 images, and the principal point
    sit near their centre."""
    gt = read_photo_gt(DATA / "middlebury_templering" / "templeR_par.txt")
    cam = gt.shared_camera()
    assert (cam.width, cam.height) == (480, 640)
    assert abs(cam.cx - 239.5) < 20 and abs(cam.cy - 319.5) < 20
    lo, hi = np.array([-0.023121, -0.038009, -0.091940]), np.array([0.078626, 0.121636, -0.017395])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for name in list(gt.cam_from_world)[::6]:
        T, c = gt.pose(name), gt.cameras[name]
        px, ok = c.project(corners @ T[:3, :3].T + T[:3, 3])
        assert ok.all()
        assert (px[:, 0] > -5).all() and (px[:, 0] < 485).all() and (px[:, 1] > -5).all() and (px[:, 1] < 645).all()


@needs_data
def test_input_kind_of_the_shared_data():
    from colmap_vggtgs.config import InputSettings, KeyframeSettings
    from colmap_vggtgs.input_kind import detect_input_kind
    from colmap_vggtgs.io import read_frames

    def kind(folder):
        return detect_input_kind(read_frames(DATA / folder, InputSettings(max_size=320)), KeyframeSettings())[0]

    assert kind("strecha_fountain_p11/images") == "photos"
    assert kind("middlebury_templering") == "photos"
    assert kind("tum_fr3_office_17") == "photos"  # frames 1 s apart (rgb.txt)
    assert kind("tum_fr1_rpy") == "video"  # 30 Hz
