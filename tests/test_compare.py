"""``compare``: metrics against known answers, then COLMAP SfM on a synthetic run folder
written from ground truth (so "ours" is exact and COLMAP must come close to it)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.errors import EvaluationError
from colmap_vggtgs.eval.compare import (
    calibration_errors, compare_with_colmap, load_gt_calibration, pose_agreement)
from colmap_vggtgs.synthetic.reference_run import gaussians_from_depth, write_reference_run
from colmap_vggtgs.geometry import Sim3, so3_exp
from colmap_vggtgs.synthetic import make_sequence


def test_calibration_errors_known_answers():
    cam = Camera(160, 120, 130.0, 131.0, 79.5, 59.5, k1=-0.2, k2=0.05, p1=0.001, p2=-0.002)
    e = calibration_errors(cam, cam)
    assert e["projection_px_max"] < 1e-6 and e["ray_deg_max"] < 1e-6 and e["valid_fraction"] == 1.0
    pin = cam.pinhole()
    e = calibration_errors(pin.replace(cx=pin.cx + 2.0), pin)  # a pure shift moves every pixel by 2
    np.testing.assert_allclose([e["projection_px_mean"], e["projection_px_max"]], 2.0, atol=1e-6)
    # a camera at twice the size is rescaled before the comparison
    assert calibration_errors(cam.scaled(320, 240), cam)["projection_px_max"] < 1e-6
    e = calibration_errors(cam.replace(k1=-0.15), cam)
    assert 0.1 < e["projection_px_mean"] < e["projection_px_max"]


def test_pose_agreement_is_sim3_invariant():
    rng = np.random.default_rng(0)
    ref = {}
    for i in range(10):
        T = np.eye(4)
        T[:3, :3] = so3_exp(torch.as_tensor(rng.normal(size=3) * 0.3)).numpy()
        T[:3, 3] = rng.normal(size=3)
        ref[f"{i}.png"] = T
    S = Sim3(2.5, so3_exp(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)).numpy(),
             np.array([1.0, -2.0, 0.5]))
    est = {k: S.transform_cam_from_world(v) for k, v in ref.items()}
    p = pose_agreement(est, ref)
    assert p["num_common"] == 10 and p["ate_rmse"] < 1e-9 and p["rotation_deg_max"] < 1e-6
    assert abs(p["scale"] - 1 / 2.5) < 1e-9
    est["3.png"] = est["3.png"].copy()
    est["3.png"][:3, 3] += 0.5  # one bad camera shows up
    assert pose_agreement(est, ref)["ate_rmse"] > 1e-3
    assert pose_agreement({k: est[k] for k in list(est)[:2]}, ref)["ate_rmse"] is None


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    seq = make_sequence(10, 160, 120, "orbit", supersample=1)
    root = tmp_path_factory.mktemp("compare")
    seq.write(root / "in")
    g, _ = gaussians_from_depth(seq.images, seq.depth, seq.cam_from_world, seq.camera, stride=8)
    out = write_reference_run(root / "out", seq.frames(), seq.cam_from_world, seq.camera, g,
                              keyframe_depths=seq.depth)
    (out / "run.json").write_text(json.dumps({"input": str(root / "in"), "timings": {"frontend": 1.5, "ba": 3.0}}))
    return seq, root, out


def test_compare_with_colmap_on_synthetic_run(synthetic_run):
    seq, root, out = synthetic_run
    r = compare_with_colmap(out, gt=root / "in" / "groundtruth.txt", gt_calib=root / "in" / "calibration.json")
    saved = json.loads((out / "compare.json").read_text())
    assert saved["colmap"]["registered"] == r["colmap"]["registered"]
    assert r["ours"]["registered"] == 10 and r["ours"]["timings"]["total"] == pytest.approx(4.5)
    assert r["colmap"]["registered"] >= 7
    assert r["colmap"]["timings"]["total"] > 0
    # "ours" was written from ground truth: exact against GT, through the COLMAP round trip
    assert Camera.from_dict(r["gt_camera"]) == seq.camera
    assert r["calibration_vs_gt"]["ours"]["projection_px_max"] < 1e-6
    assert r["poses_vs_gt"]["ours"]["ate_rmse"] < 1e-6 and r["poses_vs_gt"]["ours"]["num_common"] == 10
    # COLMAP must land near the truth, and its agreement with ours must equal its error vs GT
    col = r["poses_vs_gt"]["colmap"]
    assert col["ate_relative"] < 0.3 and col["rotation_deg_mean"] < 3.0
    assert r["calibration_vs_gt"]["colmap"]["projection_px_mean"] < 8.0
    assert abs(r["poses_colmap_onto_ours"]["ate_rmse"] - col["ate_rmse"]) < 1e-6
    assert abs(r["calibration_ours_vs_colmap"]["ray_deg_mean"]
               - r["calibration_vs_gt"]["colmap"]["ray_deg_mean"]) < 1e-6
    table = r["table"]
    for key in ("fx", "k1", "registered frames", "wall time", "ATE", "projection"):
        assert key in table


def test_compare_needs_a_model(tmp_path):
    with pytest.raises(EvaluationError, match="sparse/0"):
        compare_with_colmap(tmp_path)


def test_gt_calibration_formats(tmp_path):
    cam = Camera(640, 480, 500.0, 501.0, 319.2, 240.1, k1=0.1)
    (tmp_path / "a.json").write_text(json.dumps(cam.to_dict()))
    assert load_gt_calibration(tmp_path / "a.json") == cam
    m, p = cam.to_colmap("OPENCV")
    (tmp_path / "b.json").write_text(json.dumps({"model": m, "width": 640, "height": 480, "params": p,
                                                 "convention": "colmap"}))
    np.testing.assert_allclose(load_gt_calibration(tmp_path / "b.json").params(), cam.params(), atol=1e-12)
    (tmp_path / "c.json").write_text(json.dumps({"cameras": {"0000.jpg": {"K": cam.K().tolist(), "width": 640,
                                                                          "height": 480}},
                                                 "distortion": [0.1, 0, 0, 0, 0]}))
    np.testing.assert_allclose(load_gt_calibration(tmp_path / "c.json").params(), cam.params(), atol=1e-12)


@pytest.mark.data
@pytest.mark.slow
def test_compare_on_strecha_fountain_reference(shared_data, tmp_path):
    """COLMAP against a reference run folder written from the benchmark's GT cameras."""
    from colmap_vggtgs.types import Frame

    folder = shared_data / "strecha_fountain_p11"
    gt = json.loads((folder / "cameras_gt.json").read_text())
    names = sorted(gt["cameras"])
    frames = [Frame(i, n, folder / "images" / n, float(i)) for i, n in enumerate(names)]
    cams = [gt["cameras"][n] for n in names]
    T = np.stack([np.block([[np.asarray(c["R_world_from_cam"]).T,
                             (-np.asarray(c["R_world_from_cam"]).T @ np.asarray(c["center_world"]))[:, None]],
                            [np.zeros((1, 3)), np.ones((1, 1))]]) for c in cams])
    K = np.asarray(cams[0]["K"])
    camera = Camera.from_K(cams[0]["width"], cams[0]["height"], K)
    out = write_reference_run(tmp_path / "out", frames, T, camera)
    r = compare_with_colmap(out, gt=folder / "cameras_gt.json", gt_calib=folder / "cameras_gt.json",
                            max_image_size=640)
    print(r["table"])
    assert r["colmap"]["registered"] >= 9
    assert r["poses_vs_gt"]["colmap"]["rotation_deg_mean"] < 1.0
    assert r["poses_vs_gt"]["colmap"]["ate_relative"] < 0.05
    assert r["calibration_vs_gt"]["colmap"]["ray_deg_mean"] < 1.0


def test_gt_pose_association_by_stamp_and_index(tmp_path):
    from colmap_vggtgs.eval.compare import load_gt_poses
    from colmap_vggtgs.io.tum import write_tum

    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 0, 3] = [0.0, 1.0, 2.0]  # world_from_cam centres
    write_tum(tmp_path / "gt.txt", [10.0, 11.0, 12.0], T)
    names = {"a.png": 10.005, "b.png": 11.5, "c.png": 12.0}
    by_stamp = load_gt_poses(tmp_path / "gt.txt", names)
    assert sorted(by_stamp) == ["a.png", "c.png"]  # b is 0.5 s from any GT row
    np.testing.assert_allclose(np.linalg.inv(by_stamp["c.png"]), T[2], atol=1e-9)
    by_index = load_gt_poses(tmp_path / "gt.txt", {"x.png": float("nan"), "y.png": float("nan")},
                             association="index")
    np.testing.assert_allclose(np.linalg.inv(by_index["y.png"]), T[1], atol=1e-9)


def test_compare_reports_a_colmap_failure(tmp_path):
    """Textureless frames: COLMAP registers nothing; the comparison still completes and says so."""
    import cv2

    from colmap_vggtgs.synthetic import make_trajectory
    from colmap_vggtgs.types import Frame

    frames = []
    for i in range(4):
        p = tmp_path / "in" / f"{i}.png"
        p.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(p), np.full((60, 80, 3), 128, np.uint8))
        frames.append(Frame(i, p.name, p, float(i)))
    cam = Camera(80, 60, 70.0, 70.0, 39.5, 29.5)
    out = write_reference_run(tmp_path / "out", frames, make_trajectory("line", 4), cam)
    r = compare_with_colmap(out)
    assert r["ours"]["registered"] == 4 and r["colmap"]["registered"] == 0
    assert "calibration_ours_vs_colmap" not in r
    assert "registered frames" in r["table"] and json.loads((out / "compare.json").read_text())["colmap"]["camera"] is None
