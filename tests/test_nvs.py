"""Novel-view training and evaluation (``colmap-vggtgs nvs``) on small synthetic scenes, on the CPU.

The scene: the synthetic room rendered exactly through a known camera along an orbit
(:func:`colmap_vggtgs.synthetic.make_sequence`), 64 x 48 pixels; initial points are back-projected
from the ground-truth depth of four frames (stride 4), as a sparse SfM point cloud would be.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from colmap_vggtgs.camera import backproject_depth
from colmap_vggtgs.splat.dataset import SplatView, camera_extent, split_names
from colmap_vggtgs.splat.trainer import (SplatTrainSettings, evaluate_splats, gaussians_from_points,
                                         train_splats)

W, H = 64, 48
NUM_FRAMES = 24
# a short 3DGS schedule: densify from 60 every 30, SH up every 100 (the full recipe's timings / 10)
SHORT = dict(refine_start=60, refine_every=30, refine_stop=1000, reset_every=0, sh_degree_interval=100, seed=0)


def _scene(camera=None, num_frames: int = NUM_FRAMES):
    from colmap_vggtgs.synthetic import default_camera, make_sequence

    cam = camera or default_camera(W, H).pinhole()
    seq = make_sequence(num_frames, camera=cam, trajectory="orbit")
    views = [SplatView(n, torch.from_numpy(seq.images[i].copy()), seq.cam_from_world[i].copy(), cam)
             for i, n in enumerate(seq.names)]
    pts, cols = [], []
    for i in range(0, num_frames, num_frames // 4):
        P = backproject_depth(torch.from_numpy(seq.depth[i]), torch.as_tensor(cam.params()), stride=4)
        T = np.linalg.inv(seq.cam_from_world[i])
        pts.append(P.reshape(-1, 3).numpy() @ T[:3, :3].T + T[:3, 3])
        cols.append(seq.images[i][::4, ::4].reshape(-1, 3))
    train_names, test_names = split_names(seq.names, 8)
    train = [v for v in views if v.name in set(train_names)]
    test = [v for v in views if v.name in set(test_names)]
    return seq, train, test, np.concatenate(pts), np.concatenate(cols)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """One torch thread: these renders are small, and on a shared 2-core machine a second OpenMP
    thread waiting for a busy core made an iteration 20x slower (0.27 s against 0.015 s)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def scene():
    return _scene()


def test_split_every_kth_sorted_from_the_first():
    train, test = split_names(["b.png", "a.png", "c.png", "e.png", "d.png"], 2)
    assert test == ["a.png", "c.png", "e.png"] and train == ["b.png", "d.png"]


def test_training_raises_held_out_psnr_above_floor(scene):
    """250 iterations on 21 views: the held-out PSNR must clear 19 dB and gain 6 dB on the init."""
    _, train, test, pts, cols = scene
    init = gaussians_from_points(pts, cols)
    before = evaluate_splats(init, 0, test, "cpu")
    trained = train_splats(train, init, SplatTrainSettings(iters=250, **SHORT), "cpu")
    after = evaluate_splats(trained.gaussians, trained.sh_degree, test, "cpu")
    assert trained.renderer == "project" and trained.device == "cpu"
    assert trained.num_gaussians > len(init), "densification should have added Gaussians"
    assert after.psnr > 19.0, f"held-out PSNR {after.psnr:.2f} dB (init {before.psnr:.2f})"
    assert after.psnr > before.psnr + 6.0
    assert after.ssim > 0.6 and after.ssim > before.ssim + 0.2
    assert len(after.views) == len(test) == 3


def _perturbed(views, rot_deg: float, trans: float, seed: int):
    """Each pose turned by ``rot_deg`` about a random axis and its centre moved by ``trans``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = []
    for v in views:
        axis = rng.normal(size=3)
        dR = Rotation.from_rotvec(np.radians(rot_deg) * axis / np.linalg.norm(axis)).as_matrix()
        d = rng.normal(size=3)
        T = v.cam_from_world.copy()
        T[:3, :3] = dR @ T[:3, :3]
        T[:3, 3] = dR @ T[:3, 3] + trans * d / np.linalg.norm(d)
        out.append(SplatView(v.name, v.image, T, v.camera))
    return out


def test_ground_truth_poses_beat_perturbed_poses(scene):
    """Same images, init and recipe; poses off by 1.5 deg and 2 % of the scene scale (train and test,
    each model with its own poses, as the benchmark protocol): the GT poses must win by >= 2 dB."""
    _, train, test, pts, cols = scene
    settings = SplatTrainSettings(iters=200, **SHORT)
    scale = camera_extent([v.cam_from_world for v in train])
    results = {}
    for key, (tr, te) in {"gt": (train, test),
                          "perturbed": (_perturbed(train, 1.5, 0.02 * scale, 1),
                                        _perturbed(test, 1.5, 0.02 * scale, 2))}.items():
        trained = train_splats(tr, gaussians_from_points(pts, cols), settings, "cpu")
        results[key] = evaluate_splats(trained.gaussians, trained.sh_degree, te, "cpu")
    gt, bad = results["gt"], results["perturbed"]
    assert gt.psnr > bad.psnr + 2.0, f"GT {gt.psnr:.2f} dB vs perturbed {bad.psnr:.2f} dB"
    assert gt.ssim > bad.ssim


def test_refinement_aligns_colours_moves_camera_and_raises_psnr():
    """The --ply refinement through the OPENCV camera (k1 = -0.25): a map fit through a camera with fx
    4 % too long to images at half brightness (the BA's exposure gauge). The colour alignment must
    gain 2 dB at the held-out views, the joint refinement of Gaussians, poses and camera 3 dB more
    than the map as given, and the focal error must shrink by a fifth at least (300 iterations,
    no densification: the Gaussians absorb part of the error, so it does not vanish)."""
    from colmap_vggtgs.splat.refine import RefineSettings, refine_map
    from colmap_vggtgs.synthetic import default_camera

    cam = default_camera(W, H)
    _, train, test, pts, cols = _scene(cam)
    wrong = cam.replace(fx=cam.fx * 1.04, fy=cam.fy * 1.04)
    dark = [SplatView(v.name, v.image * 0.5, v.cam_from_world, wrong) for v in train]
    fit = train_splats(dark, gaussians_from_points(pts, cols * 0.5), SplatTrainSettings(iters=80, **SHORT), "cpu")
    settings = RefineSettings(iters=300, geometry_start=20, lr_focal=5e-3, lr_pp=0.05, lr_dist=2e-3, sh_degree=1,
                              densify=False, seed=0)
    res = refine_map(fit.gaussians, train, test, wrong, settings, "cpu")
    assert 1.5 < res.color_gain[0] < 3.5, res.color_gain
    assert res.after_color_alignment.psnr > res.before.psnr + 2.0, (res.before.psnr, res.after_color_alignment.psnr)
    assert res.after.psnr > res.before.psnr + 3.0, (res.before.psnr, res.after.psnr)
    err_before, err_after = abs(wrong.fx / cam.fx - 1), abs(res.camera_after.fx / cam.fx - 1)
    assert err_after < 0.8 * err_before, (wrong.fx, res.camera_after.fx, cam.fx)
    assert res.rotation_change_deg > 0 and res.num_test_views == 3 and res.num_train_views == 21


# ---------------------------------------------------------------------------
# the command on a run folder
# ---------------------------------------------------------------------------
def _write_run(out: Path, seq, names, cam, pts, cols, *, undistorted: bool = True) -> None:
    """A minimal run folder: images/, sparse/0 and undistorted/{images,sparse/0} (PINHOLE)."""
    import cv2
    import pycolmap

    from colmap_vggtgs.exporters.colmap_model import to_pycolmap_camera

    def model(folder: Path) -> None:
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(to_pycolmap_camera(cam, "PINHOLE", 1))
        for i, n in enumerate(names):
            j = seq.names.index(n)
            img = pycolmap.Image(name=n, keypoints=np.zeros((0, 2)), camera_id=1, image_id=i + 1)
            rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.ascontiguousarray(seq.cam_from_world[j][:3])))
        for p, c in zip(pts, cols):
            rec.add_point3D(p, pycolmap.Track(), np.clip(c * 255, 0, 255).astype(np.uint8))
        folder.mkdir(parents=True)
        rec.write(str(folder))

    for sub in (["images", "undistorted/images"] if undistorted else ["images"]):
        (out / sub).mkdir(parents=True)
        for n in names:
            img = seq.images[seq.names.index(n)]
            cv2.imwrite(str(out / sub / n), cv2.cvtColor((img * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR))
    model(out / "sparse" / "0")
    if undistorted:
        model(out / "undistorted" / "sparse" / "0")


def test_run_nvs_writes_json_with_every_key(tmp_path, scene):
    from colmap_vggtgs.eval.nvs import NVSSettings, run_nvs

    seq, _, _, pts, cols = scene
    _write_run(tmp_path / "out", seq, seq.names, seq.camera, pts[::4], cols[::4])
    report = run_nvs(tmp_path / "out", NVSSettings(device="cpu", max_side=48,
                                                   train=SplatTrainSettings(iters=30, **SHORT)))
    d = json.loads((tmp_path / "out" / "nvs.json").read_text())
    for k in ("psnr", "ssim", "num_test_views", "iters", "device", "num_gaussians", "train_seconds"):
        assert k in d, k
    assert d["num_test_views"] == 3 and d["iters"] == 30 and d["device"] == "cpu"
    assert d["test_views"] == ["000000.png", "000008.png", "000016.png"]
    assert d["image_size"] == [48, 36]  # --max-side scales images and intrinsics together
    assert np.isfinite(d["psnr"]) and report.models["ours"].psnr == pytest.approx(d["psnr"])
    assert "ours" in report.table and not (tmp_path / "out" / "nvs_work").exists()


# ---------------------------------------------------------------------------
# bad input: one line, exit 2, nothing written
# ---------------------------------------------------------------------------
def _cli(args, capsys):
    from colmap_vggtgs.cli.main import main

    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def _assert_clean(code, err, out: Path, expect: str):
    assert code == 2, (code, err)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], lines
    for name in ("nvs.json", "nvs_work", "nvs_ply.json", "gaussians_refined.ply"):
        assert not (out / name).exists(), name


def test_cli_no_run_folder(tmp_path, capsys):
    code, err = _cli(["nvs", tmp_path / "nope", "--device", "cpu"], capsys)
    _assert_clean(code, err, tmp_path / "nope", "no run folder")
    code, err = _cli(["nvs", tmp_path / "nope", "--ply", "--device", "cpu"], capsys)
    _assert_clean(code, err, tmp_path / "nope", "no run folder")


def test_cli_no_undistorted_model(tmp_path, capsys, scene):
    seq, _, _, pts, cols = scene
    _write_run(tmp_path / "out", seq, seq.names[:4], seq.camera, pts[:50], cols[:50], undistorted=False)
    code, err = _cli(["nvs", tmp_path / "out", "--device", "cpu"], capsys)
    _assert_clean(code, err, tmp_path / "out", "no undistorted model")


def test_cli_too_few_images(tmp_path, capsys, scene):
    seq, _, _, pts, cols = scene
    _write_run(tmp_path / "out", seq, seq.names[:1], seq.camera, pts[:50], cols[:50])
    code, err = _cli(["nvs", tmp_path / "out", "--device", "cpu"], capsys)
    _assert_clean(code, err, tmp_path / "out", "at least 2")
    # two images with K = 2: one held out, one to train on -> fine; K = 1 is refused
    code, err = _cli(["nvs", tmp_path / "out", "--device", "cpu", "--test-every", "1"], capsys)
    _assert_clean(code, err, tmp_path / "out", "--test-every must be >= 2")


def test_cli_bad_ground_truth_inputs(tmp_path, capsys, scene):
    seq, _, _, pts, cols = scene
    _write_run(tmp_path / "out", seq, seq.names[:4], seq.camera, pts[:50], cols[:50])
    code, err = _cli(["nvs", tmp_path / "out", "--device", "cpu", "--gt", tmp_path / "missing.json"], capsys)
    _assert_clean(code, err, tmp_path / "out", "does not exist")
    (tmp_path / "groundtruth.txt").write_text("0 0 0 0 0 0 0 1\n")
    code, err = _cli(["nvs", tmp_path / "out", "--device", "cpu", "--gt", tmp_path / "groundtruth.txt"], capsys)
    _assert_clean(code, err, tmp_path / "out", "--gt-calib")
    code, err = _cli(["nvs", tmp_path / "out", "--device", "cpu", "--iters", "0"], capsys)
    _assert_clean(code, err, tmp_path / "out", "--iters must be >= 1")
