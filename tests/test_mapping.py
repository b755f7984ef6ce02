"""Submap BA: losses, Gaussian initialisation, densification, storage, the numerical guard,
and the synthetic self-calibration test against ground truth."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.config import BASettings
from colmap_vggtgs.mapping import init_gaussians_from_prior, load_submap, save_submap
from colmap_vggtgs.mapping.gaussian_init import SH_C0
from colmap_vggtgs.mapping.losses import (depth_loss, iso_loss, normalized_confidence, rgb_loss,
                                          valid_image_mask)
from colmap_vggtgs.types import Gaussians, SubmapResult, WindowPrior


def _plane_prior(S=2, W=64, H=48, depth=2.0, f=50.0, seed=0) -> WindowPrior:
    """A fronto-parallel plane at constant depth seen by S pinhole cameras."""
    rng = np.random.default_rng(seed)
    cam = Camera(W, H, f, f, (W - 1) / 2, (H - 1) / 2)
    T = np.repeat(np.eye(4)[None], S, 0)
    for i in range(1, S):
        T[i, :3, 3] = (0.05 * i, 0.0, 0.0)
    return WindowPrior(
        frame_indices=list(range(S)), names=[f"{i:06d}.png" for i in range(S)],
        images=rng.uniform(0.1, 0.9, (S, H, W, 3)).astype(np.float32), cam_from_world=T,
        K=np.repeat(cam.K()[None], S, 0), depth=np.full((S, H, W), depth, np.float32), confidence=None,
        valid=np.ones((S, H, W), bool), camera=cam, source="test")


# ---------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------
def test_depth_loss_dead_zone():
    D = torch.full((1, 4, 4), 2.0)
    A = torch.ones_like(D)
    C = torch.ones_like(D)
    inside = depth_loss(D * 1.02, A, D, C, tau_depth=0.03, eps=1e-6).loss
    assert float(inside) == 0.0  # 2 % relative error is inside the 3 % dead zone
    outside = depth_loss(D * 1.10, A, D, C, tau_depth=0.03, eps=1e-6).loss
    assert float(outside) == pytest.approx(0.07 ** 2, rel=1e-4)  # ([0.10 - 0.03]_+)^2
    # invalid where the prior is 0, the rendering is 0, or alpha is 0 (and then no NaN leaks)
    Dp = D.clone()
    Dp[0, 0] = 0.0
    Dh = D * 1.10
    Dh[0, 1] = 0.0
    Ah = A.clone()
    Ah[0, 2] = 0.0
    terms = depth_loss(Dh, Ah, Dp, C, 0.03, 1e-6)
    assert int(terms.valid.sum()) == 4
    assert float(terms.loss) == pytest.approx(0.07 ** 2 * 4 / (4 + 1e-6), rel=1e-4)


def test_depth_loss_huber_bounds_outlier_pixels():
    """With huber = 1 a far-off rendered depth (a stray Gaussian: 50x the prior) costs
    2 r - 1 instead of r^2 and its gradient stays 2, while residuals below the joint are the
    paper's squares exactly."""
    Dp = torch.ones(1, 1, 2)
    Dh = torch.tensor([[[1.53, 50.03]]], requires_grad=True)  # r = 0.5 and 49
    C, A = torch.ones_like(Dp), torch.ones_like(Dp)
    plain = depth_loss(Dh, A, Dp, C, 0.03, 1e-6).loss.detach().item()
    assert plain == pytest.approx((0.5 ** 2 + 49 ** 2) / 2, rel=1e-4)
    loss = depth_loss(Dh, A, Dp, C, 0.03, 1e-6, huber=1.0).loss
    assert loss.detach().item() == pytest.approx((0.5 ** 2 + (2 * 49 - 1)) / 2, rel=1e-4)
    loss.backward()
    torch.testing.assert_close(Dh.grad, torch.tensor([[[0.5, 1.0]]]), rtol=1e-4, atol=1e-6)  # 2 r / 2, 2 / 2


def test_confidence_is_median_normalised_and_clipped():
    conf = torch.ones(1, 2, 5)
    conf[0, 0, 0] = 100.0  # an overconfident outlier
    conf[0, 1, :] = 3.0
    depth = torch.ones(1, 2, 5)
    ct = normalized_confidence(conf, depth, c_max=5.0, eps=1e-6)
    med = float(conf.median())  # 1... the median of [100, 1, 1, 1, 1, 3, 3, 3, 3, 3]
    assert ct[0, 0, 0] == pytest.approx(5.0)  # 100 / median clipped at c_max
    assert ct[0, 1, 0] == pytest.approx(min(3.0 / med, 5.0))
    assert torch.equal(normalized_confidence(None, depth, 5.0, 1e-6), torch.ones_like(depth))
    # the weighting of the depth loss follows C~: two pixels with residuals r1, r2
    Dp = torch.full((1, 1, 2), 1.0)
    Dh = torch.tensor([[[1.13, 1.53]]])  # r = 0.10 and 0.50
    w = torch.tensor([[[5.0, 1.0]]])
    got = float(depth_loss(Dh, torch.ones_like(Dh), Dp, w, 0.03, 1e-6).loss)
    assert got == pytest.approx((5 * 0.1 ** 2 + 1 * 0.5 ** 2) / (6 + 1e-6), rel=1e-4)


def test_rgb_loss_ignores_black_borders():
    rng = torch.Generator().manual_seed(0)
    obs = torch.rand(2, 24, 32, 3, generator=rng) * 0.8 + 0.1
    obs[:, :, :4] = 0.0  # black left border (every channel below the threshold)
    obs[:, :3] = 0.01
    mask = valid_image_mask(obs, black_threshold=0.02)
    assert not mask[:, :, :4].any() and not mask[:, :3].any()
    assert mask[:, 3:, 4:].all()
    rendered = obs.clone()
    rendered[:, :, :4] = torch.rand(2, 24, 4, 3, generator=rng)  # garbage where the border is
    rendered[:, :3] = torch.rand(2, 3, 32, 3, generator=rng)
    assert float(rgb_loss(rendered, obs, mask, 0.2)) == pytest.approx(0.0, abs=1e-6)
    # without the mask the garbage counts, in L1 and in SSIM
    full = torch.ones_like(mask)
    assert float(rgb_loss(rendered, obs, full, 0.0)) > 0.02
    assert float(rgb_loss(rendered, obs, full, 1.0)) > 0.02
    # a real interior difference is seen: L1 of a constant offset is the offset
    shifted = obs + 0.05
    assert float(rgb_loss(shifted, obs, mask, 0.0)) == pytest.approx(0.05, rel=1e-4)


def test_ssim_band_filter_equals_conv2d_reference():
    """The separable band-matrix SSIM equals the 3DGS conv2d formulation (zero padding),
    values and gradients, on odd sizes where the window overlaps every border."""
    import torch.nn.functional as F

    from colmap_vggtgs.mapping.losses import (SSIM_C1, SSIM_C2, SSIM_SIGMA, SSIM_WINDOW,
                                              _gaussian_window, ssim_map)

    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 23, 37, 3, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(2, 23, 37, 3, generator=g, dtype=torch.float64)

    def reference(a, b):
        C, H, W, K = a.shape
        a = a.permute(0, 3, 1, 2).reshape(C * K, 1, H, W)
        b = b.permute(0, 3, 1, 2).reshape(C * K, 1, H, W)
        w = _gaussian_window(SSIM_WINDOW, SSIM_SIGMA, a.dtype, a.device)
        conv = lambda t: F.conv2d(t, w, padding=SSIM_WINDOW // 2)  # noqa: E731
        mx, my = conv(a), conv(b)
        sxx, syy, sxy = conv(a * a) - mx * mx, conv(b * b) - my * my, conv(a * b) - mx * my
        s = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)
             / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2)))
        return s.reshape(C, K, H, W).mean(1)

    ours, ref = ssim_map(x, y), reference(x, y)
    assert ours.shape == (2, 23, 37)
    assert torch.allclose(ours, ref, rtol=0, atol=1e-12)
    w = torch.rand(2, 23, 37, generator=g, dtype=torch.float64)
    (ga,) = torch.autograd.grad((ours * w).sum(), x)
    (gb,) = torch.autograd.grad((reference(x, y) * w).sum(), x)
    assert torch.allclose(ga, gb, rtol=0, atol=1e-12)


def test_iso_loss_physical_scales():
    ls = torch.log(torch.tensor([[1.0, 2.0, 3.0], [0.5, 0.5, 0.5]]))
    # (|1-2| + 0 + |3-2| + 0) / (3 * 2)
    assert float(iso_loss(ls)) == pytest.approx(2.0 / 6.0, rel=1e-5)


# ---------------------------------------------------------------------------
# initialisation
# ---------------------------------------------------------------------------
def test_init_count_colour_and_nn_scale():
    prior = _plane_prior(S=2, W=64, H=48, depth=2.0, f=50.0)
    prior.valid[1, :, :32] = False  # half of frame 1 unusable
    prior.depth[0, :8] = 0.0  # two stride rows of frame 0 without depth
    stride = 4
    g = init_gaussians_from_prior(prior, prior.camera, stride, "cpu")
    per_frame = (48 // stride) * (64 // stride)  # 12 x 16 grid
    expected = (per_frame - 2 * 16) + per_frame // 2
    assert len(g) == expected
    assert torch.allclose(g.quats, torch.tensor([1.0, 0, 0, 0]).expand(len(g), 4))
    assert torch.all(g.opacity_logits == 0) and torch.allclose(g.opacities, torch.full((len(g),), 0.5))
    # the grid is centred: rows 1, 5, ..., 45 and columns 1, 5, ..., 61; frame 0's first kept
    # sample is pixel (row 9, column 1)
    rgb0 = torch.as_tensor(prior.images[0, 9, 1])
    assert torch.allclose(g.sh_dc[0] * SH_C0 + 0.5, rgb0, atol=1e-6)
    # nearest neighbour on a fronto-parallel grid: stride * depth / f, isotropic
    assert torch.allclose(g.log_scales, torch.full_like(g.log_scales, math.log(0.1 * stride * 2.0 / 50.0)),
                          atol=1e-4)
    # frame 1 points are moved into the window frame by its cam_from_world (x_cam = x_w + t)
    z = g.means[:, 2]
    assert torch.allclose(z, torch.full_like(z, 2.0), atol=1e-5)
    n0 = per_frame - 2 * 16
    assert float(g.means[n0:, 0].min()) == pytest.approx((33 - 31.5) * 2.0 / 50.0 - 0.05, abs=1e-5)


def test_init_points_lie_on_ground_truth_surfaces():
    from colmap_vggtgs.synthetic import make_sequence
    from colmap_vggtgs.camera import project_points

    seq = make_sequence(3, 64, 48, trajectory="orbit")
    T = seq.cam_from_world
    prior = WindowPrior(list(range(3)), seq.names, seq.images, T, np.repeat(seq.K[None], 3, 0), seq.depth,
                        None, seq.depth > 0, seq.camera, "gt")
    g = init_gaussians_from_prior(prior, seq.camera, 2, "cpu")  # distorted GT camera
    assert len(g) > 500
    # every point of frame 0 seen from frame 2 must land on frame 2's GT surface (where not occluded)
    n0 = int((seq.depth[0, ::2, ::2] > 0).sum())
    X = g.means[:n0].double()
    Tj = torch.as_tensor(T[2])
    Xc = X @ Tj[:3, :3].T + Tj[:3, 3]
    uv, ok = project_points(Xc, torch.as_tensor(seq.camera.params()), seq.camera.max_radius2())
    u, v = uv[:, 0].round().long(), uv[:, 1].round().long()
    ok &= (u >= 0) & (u < 64) & (v >= 0) & (v < 48)
    zt = torch.as_tensor(seq.depth[2])[v[ok], u[ok]].double()
    rel = (Xc[ok, 2] - zt).abs() / zt
    assert ok.sum() > 100
    # at least 70 % agree to 2 % (the rest: occlusions and depth edges at pixel rounding)
    assert float((rel < 0.02).double().mean()) > 0.7


# ---------------------------------------------------------------------------
# storage
# ---------------------------------------------------------------------------
def _random_result(n=50, S=3, H=6, W=8) -> SubmapResult:
    g = torch.Generator().manual_seed(1)
    gs = Gaussians(torch.randn(n, 3, generator=g), torch.randn(n, 4, generator=g), torch.randn(n, 3, generator=g),
                   torch.randn(n, generator=g), torch.randn(n, 3, generator=g), torch.randn(n, 3, 3, generator=g),
                   torch.randint(0, 5, (n,), generator=g, dtype=torch.int32))
    T = np.repeat(np.eye(4)[None], S, 0)
    T[1:, :3, 3] = np.random.default_rng(0).normal(size=(S - 1, 3))
    cam = Camera(W, H, 7.1, 7.2, 3.4, 2.6, -0.2, 0.05, 0.001, 0.0007, -0.0003)
    return SubmapResult(index=4, frame_indices=[10, 11, 13], names=["a/1.png", "a/2.png", "b/3.png"],
                        cam_from_world=T, camera=cam, gaussians=gs,
                        exposure=np.random.default_rng(1).normal(size=(S, 2)),
                        depth=np.random.default_rng(2).uniform(size=(S, H, W)).astype(np.float32),
                        prior_camera=cam.pinhole(), loss_history=[0.5, 0.25, 0.125],
                        timings={"optimize": 1.5, "iterations": 3.0}, status="degenerate", message="x")


def _assert_results_equal(a: SubmapResult, b: SubmapResult):
    assert (a.index, a.frame_indices, a.names, a.status, a.message) == \
        (b.index, b.frame_indices, b.names, b.status, b.message)
    assert a.camera == b.camera and a.prior_camera == b.prior_camera
    assert a.loss_history == b.loss_history and a.timings == b.timings
    np.testing.assert_array_equal(a.cam_from_world, b.cam_from_world)
    np.testing.assert_array_equal(a.exposure, b.exposure)
    np.testing.assert_array_equal(a.depth, b.depth)
    for k, v in a.gaussians.state_dict().items():
        assert torch.equal(v, b.gaussians.state_dict()[k]), k


def test_store_round_trip_and_atomic_replace(tmp_path):
    from colmap_vggtgs.mapping.store import submap_folder

    r = _random_result()
    folder = submap_folder(tmp_path, r.index)
    assert folder == tmp_path / "submaps" / "004"
    save_submap(r, folder)
    back = load_submap(folder)
    _assert_results_equal(r, back)
    assert back.cam_from_world.dtype == np.float64
    # replacing an existing folder leaves exactly the new state and no temporary folders
    r2 = _random_result(n=7)
    save_submap(r2, folder)
    _assert_results_equal(r2, load_submap(folder))
    assert sorted(p.name for p in folder.parent.iterdir()) == ["004"]


def test_store_rejects_incomplete_folder(tmp_path):
    from colmap_vggtgs.errors import InputError

    (tmp_path / "005").mkdir()
    (tmp_path / "005" / "result.json").write_text("{}")
    with pytest.raises(InputError, match="not a saved submap"):
        load_submap(tmp_path / "005")


# ---------------------------------------------------------------------------
# densification
# ---------------------------------------------------------------------------
def test_densify_clones_small_splits_large_prunes_transparent():
    from colmap_vggtgs.mapping.densify import GAUSSIAN_FIELDS, GradientStats, densify_and_prune

    n = 6
    params = {
        "means": torch.nn.Parameter(torch.arange(n * 3, dtype=torch.float32).reshape(n, 3)),
        "quats": torch.nn.Parameter(torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)),
        "log_scales": torch.nn.Parameter(torch.log(torch.tensor([0.001, 0.001, 0.5, 0.5, 0.001, 0.001]))[:, None]
                                         .repeat(1, 3)),
        "opacity_logits": torch.nn.Parameter(torch.tensor([0.0, 0.0, 0.0, 0.0, -10.0, 0.0])),
        "sh_dc": torch.nn.Parameter(torch.zeros(n, 3)),
        "sh_rest": torch.nn.Parameter(torch.zeros(n, 0, 3)),
    }
    opt = torch.optim.AdamW([{"params": [params[f]], "lr": 1e-3, "name": "gs." + f} for f in GAUSSIAN_FIELDS])
    sum(p.sum() for p in params.values()).backward()
    opt.step()  # creates moments
    stats = GradientStats(n, "cpu")
    grad = torch.zeros(1, n, 2)
    grad[0, [0, 2], 0] = 1.0  # high gradient: #0 small -> clone, #2 large -> split
    stats.accumulate(grad, torch.ones(1, n, 2, dtype=torch.int32), 64, 48)
    rep = densify_and_prune(params, opt, stats, scene_scale=10.0, grad_threshold=1e-3, percent_dense=0.01,
                            prune_opacity=0.005, prune_scale=1.0, max_gaussians=100)
    assert (rep.cloned, rep.split, rep.pruned) == (1, 1, 1)
    # 6 + 1 clone + 2 children - split parent - transparent #4
    assert rep.total == len(params["means"]) == 7
    for f in GAUSSIAN_FIELDS:
        p = next(g["params"][0] for g in opt.param_groups if g["name"] == "gs." + f)
        assert p is params[f] and p.shape[0] == 7
        assert opt.state[p]["exp_avg"].shape == p.shape
    # children of the split have scale / 1.6 (the AdamW step above moved them by ~1e-3)
    s = torch.exp(params["log_scales"][:, 0])
    assert torch.isclose(s, torch.tensor(0.5 / 1.6), rtol=1e-2).sum() == 2
    assert torch.isclose(s, torch.tensor(0.5), rtol=1e-2).sum() == 1  # #3 (not densified) remains
    assert stats.grad_sum.shape[0] == 7 and float(stats.grad_sum.sum()) == 0.0


# ---------------------------------------------------------------------------
# numerical guard
# ---------------------------------------------------------------------------
def _tiny_ba(**kw):
    from colmap_vggtgs.mapping.ba import SubmapBA

    prior = _plane_prior(S=2, W=32, H=24, depth=2.0, f=25.0)
    s = BASettings(iterations=3, init_stride=4, densify_every=0, **kw)
    return SubmapBA(prior, s, "cpu")


def test_nan_loss_reverts_step_and_lowers_lr():
    ba = _tiny_ba()
    ba.step()
    before = {k: v.detach().clone() for k, v in ba.params.items()}
    xi_before = ba.poses.xi.detach().clone()
    lrs = [g["lr"] for g in ba.optimizer.param_groups]
    ba.step()  # a good step: parameters move
    assert not torch.equal(ba.params["means"], before["means"])
    # inject: the next loss evaluation returns NaN
    orig = ba.compute_loss

    def poisoned(views):
        loss, terms, out = orig(views)
        return loss * float("nan"), terms * float("nan"), out

    ba.compute_loss = poisoned
    ba.step()
    ba.compute_loss = orig
    assert ba.nan_reverts == 1
    for k, v in before.items():  # the step that led to the NaN is undone
        assert torch.equal(ba.params[k].detach(), v), k
    assert torch.equal(ba.poses.xi.detach(), xi_before)
    assert [g["lr"] for g in ba.optimizer.param_groups] == pytest.approx([lr * 0.5 for lr in lrs])
    t = ba.step()  # and the optimisation carries on
    assert math.isfinite(t.total) and ba.nan_reverts == 1


def test_nan_parameter_is_reverted():
    ba = _tiny_ba()
    good = {k: v.detach().clone() for k, v in ba.params.items()}
    ba.step()
    with torch.no_grad():
        ba.params["means"][3, 1] = float("nan")  # as if the step had produced a NaN
    ba.step()
    assert ba.nan_reverts == 1
    for k, v in good.items():  # that step is undone
        assert torch.equal(ba.params[k].detach(), v), k
    assert math.isfinite(ba.step().total)


# ---------------------------------------------------------------------------
# synthetic self-calibration (ground truth)
# ---------------------------------------------------------------------------
# Prior errors as a feed-forward network makes them (issue 4): focal +8 %, principal point off by
# 3 % of the image size, zero distortion while the truth has k1 = -0.25, k2 = 0.08, p1 = 0.001;
# every pose but the first off by 2 deg (random axis) and 2 cm (random direction); depth with a
# 5 % scale error and 2 % per-pixel noise.
# 160x120: at 64x48 a 2 cm camera-centre error at 3 m depth is a fraction of a pixel of parallax,
# so BA corrects the rotations but not the centres (ATE 1.53 -> 1.88 cm measured).
SYN_W, SYN_H, SYN_FRAMES = 160, 120, 8
# CPU-sized BA: fewer iterations than the paper's 550, so the focal and distortion learning rates
# are raised; no densification (too few iterations for its statistics). At stride 4 the paper's
# initial scale (0.1 x the nearest-neighbour distance) leaves much of every image uncovered, and
# the photometric loss then rewards a larger focal length (bigger footprints); 0.3 covers the
# images from the start. anchor_gaussians: each Gaussian keeps its host pixel and depth when the
# calibration or its host pose changes (without it every frame's own Gaussians pin the
# calibration to the prior).
SYN_SETTINGS = dict(iterations=150, init_stride=4, densify_every=0, lr_focal=5e-3, lr_pp=0.1, lr_dist=5e-3,
                    init_scale_factor=0.3, anchor_gaussians=True)


@pytest.fixture(scope="module")
def synthetic_window():
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend, PriorPerturbation
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(SYN_FRAMES, SYN_W, SYN_H, trajectory="orbit")
    pert = PriorPerturbation(focal_scale=1.08, pp_offset_frac=0.03, rot_noise_deg=2.0, trans_noise=0.02,
                             depth_scale_err=0.05, depth_noise=0.02, seed=1, pose_noise="fixed")
    prior = GroundTruthFrontend(seq, pert).infer(seq.frames(), seq.images)
    return seq, prior


def _window_ate(cam_from_world: np.ndarray, seq) -> float:
    from colmap_vggtgs.eval.trajectory import ate
    from colmap_vggtgs.geometry import se3_inverse

    return ate(se3_inverse(cam_from_world), seq.world_from_cam())[0]


def _proj_err(camera: Camera, seq) -> float:
    from colmap_vggtgs.eval.calibration import calibration_errors

    return calibration_errors(seq.camera, camera).proj_err_px


@pytest.mark.slow
def test_ba_recovers_calibration_and_poses(synthetic_window):
    from colmap_vggtgs.mapping import run_submap_ba

    seq, prior = synthetic_window
    e0, a0 = _proj_err(prior.camera, seq), _window_ate(prior.cam_from_world, seq)
    assert e0 > 2.0 and a0 > 0.01  # the prior really is off
    calls = []
    res = run_submap_ba(prior, BASettings(**SYN_SETTINGS), "cpu", index=3, progress=calls.append)
    e1, a1 = _proj_err(res.camera, seq), _window_ate(res.cam_from_world, seq)
    print(f"projection error {e0:.2f} -> {e1:.2f} px, ATE {a0 * 100:.2f} -> {a1 * 100:.2f} cm, "
          f"{res.timings['iterations_per_s']:.2f} it/s, camera {res.camera}")
    assert e1 <= 0.4 * e0, (e0, e1)  # >= 60 % lower
    assert a1 <= 0.6 * a0, (a0, a1)  # >= 40 % lower
    # bookkeeping of the result
    assert len(calls) == SYN_SETTINGS["iterations"] and res.index == 3 and res.status == "ok"
    np.testing.assert_array_equal(res.cam_from_world[0], np.eye(4))  # the first pose is fixed
    assert res.depth.shape == (SYN_FRAMES, SYN_H, SYN_W) and res.exposure.shape == (SYN_FRAMES, 2)
    covered = res.depth > 0
    assert covered.mean() > 0.8
    rel = np.abs(res.depth[covered] / (seq.depth[covered] * 1.05) - 1)  # prior unit: 5 % scale error
    assert np.median(rel) < 0.05
    obs = res.gaussians.observations
    assert obs is not None and obs.shape == (len(res.gaussians),)
    assert int(obs.max()) <= SYN_FRAMES and float((obs > 0).float().mean()) > 0.9
    assert res.loss_history[-1] < 0.5 * res.loss_history[0]
    assert res.timings["iterations"] == SYN_SETTINGS["iterations"] and res.timings["iterations_per_s"] > 0


def test_ba_with_frozen_calibration_keeps_projection_error(synthetic_window):
    from colmap_vggtgs.mapping import run_submap_ba

    seq, prior = synthetic_window
    s = BASettings(**{**SYN_SETTINGS, "iterations": 5, "optimize_calibration": False,
                      "optimize_distortion": False})
    res = run_submap_ba(prior, s, "cpu")
    assert res.camera == prior.camera  # frozen groups keep the prior's exact values
    assert _proj_err(res.camera, seq) == pytest.approx(_proj_err(prior.camera, seq), abs=1e-9)
    # ... while the rest was optimised
    assert not np.allclose(res.cam_from_world[1:], prior.cam_from_world[1:], atol=1e-6)
    assert res.loss_history[-1] < res.loss_history[0]


def test_ba_keeps_sfm_poses_and_refines_the_rest(synthetic_window):
    """ba.refine_poses=auto holds the COLMAP frontend's poses exactly (SfM has bundle-adjusted
    them) while the Gaussians and the calibration are optimised; other priors are refined."""
    import dataclasses

    from colmap_vggtgs.mapping import run_submap_ba
    from colmap_vggtgs.mapping.ba import refines_poses

    seq, prior = synthetic_window
    sfm = dataclasses.replace(prior, source="colmap")
    s = BASettings(**{**SYN_SETTINGS, "iterations": 5})
    assert s.refine_poses == "auto" and not refines_poses(s, sfm) and refines_poses(s, prior)
    assert refines_poses(dataclasses.replace(s, refine_poses="on"), sfm)
    assert not refines_poses(dataclasses.replace(s, refine_poses="off"), prior)
    res = run_submap_ba(sfm, s, "cpu")
    np.testing.assert_array_equal(res.cam_from_world, sfm.cam_from_world)
    assert res.camera != sfm.camera and res.loss_history[-1] < res.loss_history[0]
    assert res.timings["num_gaussians"] > 0 and res.status == "ok"
    moved = run_submap_ba(sfm, dataclasses.replace(s, refine_poses="on"), "cpu")
    assert not np.allclose(moved.cam_from_world[1:], sfm.cam_from_world[1:], atol=1e-6)


@pytest.mark.slow
def test_ba_calibration_converges_from_consistent_structure():
    """With Gaussians placed through the true camera and exact poses, the calibration started at
    the perturbed prior (focal +8 %, principal point +3 %, no distortion) returns to the truth:
    the calibration gradients, their parameterisation and learning rates work inside the BA."""
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend
    from colmap_vggtgs.mapping.ba import SubmapBA
    from colmap_vggtgs.synthetic import make_sequence

    W, H = 64, 48  # small: this checks the calibration gradients, not observability
    seq = make_sequence(6, W, H, trajectory="orbit")
    prior = GroundTruthFrontend(seq).infer(seq.frames(), seq.images)
    prior.camera = seq.camera
    # the Gaussians stay where they are (no anchoring to the perturbed calibration)
    ba = SubmapBA(prior, BASettings(**{**SYN_SETTINGS, "iterations": 20, "lr_pp": 0.3, "init_scale_factor": 0.1,
                                       "anchor_gaussians": False}), "cpu")
    with torch.no_grad():
        ba.calib.log_f += math.log(1.08)
        ba.calib.pp += torch.tensor([0.03 * W, 0.03 * H])
        ba.calib.rho_k.zero_()
        ba.calib.rho_p.zero_()
    e0 = _proj_err(ba.camera(), seq)
    assert e0 > 3.0
    for _ in range(20):
        ba.step()
    e1 = _proj_err(ba.camera(), seq)
    print(f"projection error {e0:.2f} -> {e1:.2f} px, camera {ba.camera()}")
    assert e1 <= 0.4 * e0, (e0, e1)
    assert ba.camera().k1 < -0.08  # the barrel distortion is being recovered (truth -0.25)


def test_anchor_carry_keeps_uncarriable_points_and_finite_gradients():
    """A Gaussian far outside its host camera's monotonic field of view (normalised radius 17
    under k2 < 0) cannot be re-lifted: it keeps its position and adds no NaN to the pose or
    calibration gradients, while an ordinary point moves with the new calibration exactly."""
    from colmap_vggtgs.camera import project_points
    from colmap_vggtgs.mapping.ba import _carry_means

    k0 = torch.tensor([138.0, 143.0, 84.6, 60.6, -0.126, -0.110, -0.038, 0.0024, 0.0010])
    k1 = (k0 * torch.tensor([1.02, 1.02, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])).requires_grad_(True)
    T = torch.eye(4).repeat(2, 1, 1)
    X = torch.tensor([[0.1, -0.05, 2.0], [17.0 * 3.5, 0.0, 3.5]])
    T1 = T.clone().requires_grad_(True)
    moved = _carry_means(X, k0, T, k1, T1)
    assert torch.isfinite(moved).all()
    assert torch.equal(moved[1], X[1])  # not carried
    # the carried point keeps its host pixel and depth under the new calibration
    px0, _ = project_points(X[:1], k0, 1e9)
    px1, _ = project_points(moved[:1].detach(), k1.detach(), 1e9)
    torch.testing.assert_close(px1, px0, atol=1e-3, rtol=0)
    assert moved[0, 2].item() == pytest.approx(2.0, abs=1e-6)
    moved.sum().backward()
    assert torch.isfinite(k1.grad).all() and torch.isfinite(T1.grad).all()
    assert k1.grad[0].abs() > 0  # the carried point does depend on the focal length


def test_warm_up_runs_a_tiny_ba_and_leaves_the_random_state_alone():
    from colmap_vggtgs.mapping.ba import warm_up

    torch.manual_seed(123)
    state = torch.get_rng_state()
    np_state = np.random.get_state()[1].copy()
    seconds = warm_up("cpu", BASettings(), 48, 36)
    assert seconds > 0
    assert torch.equal(torch.get_rng_state(), state)
    assert np.array_equal(np.random.get_state()[1], np_state)


def test_a_last_step_that_leaves_a_non_finite_parameter_is_undone(monkeypatch):
    """The guard checks parameters at the start of the next iteration; after the last one,
    run_submap_ba checks them once more."""
    from colmap_vggtgs.mapping import ba as ba_mod

    prior = _plane_prior(S=2, W=32, H=24, depth=2.0, f=25.0)
    s = BASettings(iterations=2, init_stride=4, densify_every=0)
    seen = {}
    real_step = ba_mod.SubmapBA.step

    def step(self):
        terms = real_step(self)
        if self.iteration == s.iterations:  # as if the last step had produced a NaN
            seen["before"] = self._snapshot.tensors["gs.means"].clone()
            with torch.no_grad():
                self.params["means"][0, 0] = float("nan")
        return terms

    monkeypatch.setattr(ba_mod.SubmapBA, "step", step)
    res = ba_mod.run_submap_ba(prior, s, "cpu")
    assert torch.isfinite(res.gaussians.means).all()
    assert torch.equal(res.gaussians.means, seen["before"].cpu())
