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
from colmap_vggtgs.config import SfMSettings
from colmap_vggtgs.sfm.photos import photo_pairs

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
    s = SfMSettings(exhaustive_up_to=5, retrieval_neighbours=2, sequential_neighbours=1)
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


def _model_poses(rec):
    poses = {}
    for im in rec.images.values():
        if im.has_pose:
            T = np.eye(4)
            T[:3, :4] = im.cam_from_world().matrix()
            poses[im.name] = T
    return poses


@needs_data
@pytest.mark.slow
def test_fountain_photo_set_end_to_end(tmp_path):
    """The default command on Strecha fountain-P11: every photo registered by the photo SfM,
    poses and camera at least as good as pycolmap's own SfM of the same photos (measured once:
    ATE 0.0048 m, 11.7 px calibration error), points3D from measured tracks whose reprojection
    errors pycolmap's bundle adjuster leaves almost as they are."""
    import pycolmap

    from colmap_vggtgs.cli.main import main
    from colmap_vggtgs.eval.calibration import calibration_errors
    from colmap_vggtgs.eval.trajectory import ate
    from colmap_vggtgs.geometry import se3_inverse

    src = DATA / "strecha_fountain_p11"
    out = tmp_path / "out"
    assert main(["reconstruct", str(src / "images"), str(out), "-q"]) == 0
    assert json.loads((out / "summary.json").read_text())["input_kind"] == "photos"
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    gt = read_photo_gt(src / "cameras_gt.json")
    poses = _model_poses(rec)
    assert len(poses) == 11, f"{len(poses)} of 11 photos registered"
    names = sorted(poses)
    err = ate(np.stack([se3_inverse(poses[n]) for n in names]), np.stack([se3_inverse(gt.pose(n)) for n in names]))[0]
    assert err < 0.0045, f"ATE {err:.4f} m"
    cam = next(iter(rec.cameras.values()))
    assert cam.model.name == "OPENCV"
    from colmap_vggtgs.camera import Camera

    ours = Camera.from_colmap("OPENCV", cam.width, cam.height, list(cam.params))
    ce = calibration_errors(gt.shared_camera(), ours)
    assert ce.focal_rel_err < 0.002, f"focal error {100 * ce.focal_rel_err:.3f} %"
    assert ce.proj_err_px < 3.0, f"calibration error {ce.proj_err_px:.2f} px"
    # measured tracks: thousands of points, real reprojection errors, every image observing
    assert rec.num_points3D() > 7000
    e0 = rec.compute_mean_reprojection_error()
    assert 0.05 < e0 < 1.0
    assert all(im.num_points3D > 100 for im in rec.images.values())
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    pycolmap.bundle_adjustment(rec, opts)
    assert abs(rec.compute_mean_reprojection_error() - e0) < 0.1 * e0
    # the splats and the undistorted set are there
    assert (out / "gaussians.ply").stat().st_size > 10_000
    assert len(list((out / "undistorted" / "images").iterdir())) == 11
