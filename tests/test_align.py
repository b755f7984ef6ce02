"""Camera-tied init, GNA, loop retrieval, bridges and verification on synthetic ground truth.

Submaps are built directly from ground truth: Gaussians on the true surface (back-projected
GT depth of a set of frames), isotropic covariances from the local pixel footprint, rendered
depths = GT depth, each submap in its first camera's frame times its own scale.
"""

from __future__ import annotations


from dataclasses import replace

import numpy as np
import pytest
import torch

from colmap_vggtgs.align.gna import align_consecutive, gna_refine
from colmap_vggtgs.align.camera_tied import camera_tied_from_views, camera_tied_init, find_shared_frames, shared_frames
from colmap_vggtgs.align.loops import colmap_bridge, verify_loop, vggt_bridge
from colmap_vggtgs.align.retrieval import LoopCandidate, VLADDescriptor, descriptor_distances, find_loop_candidates
from colmap_vggtgs.camera import backproject_depth
from colmap_vggtgs.config import GNASettings, LoopSettings
from colmap_vggtgs.geometry import Sim3, rotation_angle_deg, se3_inverse
from colmap_vggtgs.types import Gaussians, SubmapResult, WindowPrior

SH_C0 = 0.28209479177387814
# GNA on at most 2000 Gaussians a side keeps the tests fast (the default is 4000)
GNA = GNASettings(max_gaussians=2000)


def gt_submap(seq, idx, scale=1.0, stride=4, index=0, size_factor=0.5, colors=False) -> SubmapResult:
    """A SubmapResult of frames ``idx`` of a SyntheticSequence, in the frame of camera idx[0]
    with lengths multiplied by ``scale``."""
    T0 = seq.cam_from_world[idx[0]]
    cams = np.stack([seq.cam_from_world[i] @ se3_inverse(T0) for i in idx])
    cams[:, :3, 3] *= scale
    params = torch.as_tensor(seq.camera.params())
    pts, sizes, cols = [], [], []
    for k, i in enumerate(idx):
        P = backproject_depth(torch.as_tensor(seq.depth[i]).double(), params, stride).reshape(-1, 3).numpy()
        z = P[:, 2]
        ok = np.isfinite(z) & (z > 0)
        wfc = se3_inverse(cams[k])
        pts.append((P[ok] * scale) @ wfc[:3, :3].T + wfc[:3, 3])
        sizes.append(size_factor * stride * z[ok] * scale / seq.camera.fx)
        cols.append(seq.images[i][::stride, ::stride].reshape(-1, 3)[ok])
    means = torch.as_tensor(np.concatenate(pts))
    N = len(means)
    sh = (torch.as_tensor(np.concatenate(cols)).double() - 0.5) / SH_C0 if colors else torch.zeros(N, 3).double()
    g = Gaussians(means, torch.tensor([[1.0, 0, 0, 0]]).double().repeat(N, 1),
                  torch.log(torch.as_tensor(np.concatenate(sizes)))[:, None].repeat(1, 3),
                  torch.full((N,), 3.0).double(), sh, torch.zeros(N, 0, 3).double(),
                  observations=torch.ones(N).double())
    depth = np.stack([seq.depth[i] * scale for i in idx]).astype(np.float32)
    depth[~np.isfinite(depth)] = 0
    return SubmapResult(index=index, frame_indices=list(idx), names=[seq.names[i] for i in idx],
                        cam_from_world=cams, camera=seq.camera, gaussians=g,
                        exposure=np.zeros((len(idx), 2)), depth=depth, prior_camera=seq.camera)


def gt_world_from_submap(seq, sm: SubmapResult, scale: float) -> Sim3:
    """GT world_from_submap of a :func:`gt_submap` (x_world = (1/scale) R0^T (x - scale t0))."""
    T0 = seq.cam_from_world[sm.frame_indices[0]]
    sub_from_world = Sim3(scale, T0[:3, :3], scale * T0[:3, 3])
    return sub_from_world.inverse()


@pytest.fixture(scope="module")
def orbit():
    from colmap_vggtgs.synthetic import make_sequence

    return make_sequence(12, trajectory="orbit", supersample=1)


@pytest.fixture(scope="module")
def other():
    from colmap_vggtgs.synthetic import make_sequence

    return make_sequence(12, trajectory="orbit", supersample=1, scene="other")


@pytest.fixture(scope="module")
def loop_seq():
    from colmap_vggtgs.synthetic import make_sequence

    return make_sequence(40, trajectory="loop", supersample=1)  # frame 39 revisits frame 0


def _sim3_close(a: Sim3, b: Sim3, rot_deg=0.05, rel_s=1e-3, trans=1e-3):
    assert rotation_angle_deg(a.R @ b.R.T) < rot_deg
    assert a.s == pytest.approx(b.s, rel=rel_s)
    assert np.linalg.norm(a.t - b.t) < trans


# ---------------------------------------------------------------------------
# Camera-tied initialisation
# ---------------------------------------------------------------------------
def test_camera_tied_init_matches_ground_truth(orbit):
    A = gt_submap(orbit, list(range(0, 7)), 1.0, index=0)
    B = gt_submap(orbit, list(range(6, 12)), 1.1, index=1)
    assert find_shared_frames(A, B) == (6, 0)
    init, s0 = camera_tied_init(A, B, 6, 0)
    gt = gt_world_from_submap(orbit, A, 1.0).inverse() @ gt_world_from_submap(orbit, B, 1.1)
    assert s0 == pytest.approx(1 / 1.1, rel=1e-5)
    _sim3_close(init, gt, rot_deg=1e-6, rel_s=1e-5, trans=1e-5)
    # the shared camera centres coincide: t0 = c_A - s0 R c_B
    c_a = -A.cam_from_world[6][:3, :3].T @ A.cam_from_world[6][:3, 3]
    assert np.allclose(init.apply(np.zeros(3)), c_a, atol=1e-9)  # c_B = 0 (B's first camera)


def test_camera_tied_init_pools_every_shared_keyframe(orbit):
    """Three shared keyframes (overlap O = 3): exact on clean poses; with independent pose
    noise on each shared view of B, the pooled link is closer to the truth than the link
    from any one shared view."""
    from scipy.spatial.transform import Rotation

    A = gt_submap(orbit, list(range(0, 8)), 1.0, index=0)
    B = gt_submap(orbit, list(range(5, 12)), 1.1, index=1)
    assert shared_frames(A, B) == [(5, 0), (6, 1), (7, 2)]
    gt = gt_world_from_submap(orbit, A, 1.0).inverse() @ gt_world_from_submap(orbit, B, 1.1)
    init, s0 = camera_tied_init(A, B)
    _sim3_close(init, gt, rot_deg=1e-6, rel_s=1e-5, trans=1e-5)

    rng = np.random.default_rng(3)
    noisy = B.cam_from_world.copy()
    for k in range(3):  # 1 deg and 2 cm (in B's units) of independent error per shared view
        axis = rng.normal(size=3)
        dR = Rotation.from_rotvec(np.radians(1.0) * axis / np.linalg.norm(axis)).as_matrix()
        noisy[k, :3, :3] = dR @ noisy[k, :3, :3]
        noisy[k, :3, 3] += 0.02 * 1.1 * rng.normal(size=3) / np.sqrt(3)
    Bn = replace(B, cam_from_world=noisy)

    def errors(sim):
        return rotation_angle_deg(sim.R @ gt.R.T), np.linalg.norm(sim.t - gt.t)

    pooled, _ = camera_tied_init(A, Bn)
    single = [errors(camera_tied_init(A, Bn, a, b)[0]) for a, b in shared_frames(A, Bn)]
    rot_p, trans_p = errors(pooled)
    assert rot_p < min(r for r, _ in single), (rot_p, single)
    assert trans_p < np.mean([t for _, t in single]), (trans_p, single)
    # with one shared keyframe the pooled rule is the single-view rule
    C = gt_submap(orbit, list(range(7, 12)), 1.1, index=2)
    one, _ = camera_tied_init(A, C)
    ref_one, _ = camera_tied_from_views(A.cam_from_world[7], A.depth[7], C.cam_from_world[0], C.depth[0])
    _sim3_close(one, ref_one, rot_deg=1e-5, rel_s=1e-12, trans=1e-12)  # arccos floor


def test_depth_ratio_is_robust_to_outliers_and_missing_pixels():
    rng = np.random.default_rng(0)
    d = rng.uniform(1, 3, (40, 50))
    d2 = d * 0.8
    d2[:5] = rng.uniform(0, 10, (5, 50))  # 10 % garbage
    d2[10:15] = 0  # unknown
    sim, s0 = camera_tied_from_views(np.eye(4), d, np.eye(4), d2)
    assert s0 == pytest.approx(1.25, rel=0.02)


# ---------------------------------------------------------------------------
# GNA
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("perturb", [1.1, 1 / 1.1])
def test_gna_recovers_ten_percent_scale_error(orbit, perturb):
    """Two submaps with a 10 % relative scale (B scaled by 1.1) and s0 off by a further 10 %:
    GNA recovers the true relative scale within 1 %."""
    A = gt_submap(orbit, list(range(0, 7)), 1.0, index=0)
    B = gt_submap(orbit, list(range(6, 12)), 1.1, index=1)
    init, s0 = camera_tied_init(A, B)
    s_true = 1 / 1.1
    s_bad = s0 * perturb
    res = gna_refine(A, B, Sim3(s_bad, init.R, init.t), s_bad, GNA, "sequential")
    assert res.success and res.improved
    assert abs(res.s_star / s_true - 1) < 0.01, res.s_star
    assert res.ref_from_src.s == pytest.approx(res.s_star)
    assert res.loss < res.loss_init
    # the pivot (the shared camera centre) stays fixed: t = c_A - s R c_B with c_B = 0
    assert np.allclose(res.ref_from_src.t, init.t, atol=1e-9)
    assert res.n_ref >= GNA.min_selected and res.n_src >= GNA.min_selected


def test_align_consecutive_keeps_a_correct_scale(orbit):
    A = gt_submap(orbit, list(range(0, 7)), 1.0, index=0)
    B = gt_submap(orbit, list(range(6, 12)), 0.7, index=1)
    res = align_consecutive(A, B, GNA)
    assert res.kept_scale == pytest.approx(1 / 0.7, rel=0.005)
    gt = gt_world_from_submap(orbit, A, 1.0).inverse() @ gt_world_from_submap(orbit, B, 0.7)
    _sim3_close(res.ref_from_src, gt, rot_deg=1e-5, rel_s=0.005, trans=0.01)


def test_gna_fails_without_overlap(orbit):
    A = gt_submap(orbit, list(range(0, 3)), 1.0, index=0)
    B = gt_submap(orbit, list(range(6, 12)), 1.0, index=1)
    # anchor view of A (frame 0) is supported nowhere B's Gaussians land when B is far away
    far = Sim3(1.0, np.eye(3), np.array([0.0, 0.0, -50.0]))
    res = gna_refine(A, B, far, 1.0, GNASettings(), "sequential", anchor_ref=0, anchor_src=0)
    assert not res.success
    assert res.kept_scale == 1.0


# ---------------------------------------------------------------------------
# Loop verification
# ---------------------------------------------------------------------------
def _cand(q=3, m=0, qf=0, mf=6, d=0.5):
    return LoopCandidate(query_submap=q, query_frame=qf, matched_submap=m, matched_frame=mf, distance=d)


def test_verifier_accepts_true_loop_and_rejects_other_scene(orbit, other):
    from colmap_vggtgs.align.loops import BridgeResult

    A = gt_submap(orbit, list(range(0, 7)), 1.0, index=0, colors=True)
    B_true = gt_submap(orbit, list(range(6, 12)), 1.1, index=3, colors=True)
    B_other = gt_submap(other, list(range(6, 12)), 1.1, index=3, colors=True)
    settings = LoopSettings()
    results = {}
    for name, B in (("true", B_true), ("other", B_other)):
        # the bridge ties B's first frame to A's frame 6 (as a joint inference on that image would)
        T, s0 = camera_tied_from_views(A.cam_from_world[6], A.depth[6], B.cam_from_world[0], B.depth[0])
        bridge = BridgeResult(T, "vggt", query_frame=0, matched_frame=6)
        results[name] = verify_loop(_cand(), bridge, A, B, T, GNA, settings)
    good, bad = results["true"], results["other"]
    assert good.accepted, good.reason
    assert good.edge is not None and good.edge.kind == "loop" and (good.edge.i, good.edge.j) == (0, 3)
    assert good.edge.i_from_j is good.bridge.matched_from_query  # the bridge transform is kept
    assert good.loss <= settings.tau_L and good.delta_s <= settings.tau_s
    assert not bad.accepted, bad.reason
    assert bad.edge is None
    # geometry alone does not tell the scenes apart (their surfaces meet along the bridge's
    # anchor view); the colours of the counterpart pairs do
    assert bad.gna.inlier_fraction >= GNA.min_inlier_fraction
    assert bad.gna.color_correlation < GNA.min_color_correlation - 0.05
    assert good.gna.color_correlation > bad.gna.color_correlation + 0.4
    assert "colours correlate" in bad.reason


def test_verifier_rejects_uncoloured_gaussians(orbit):
    """Without colour (constant SH DC) the appearance check cannot pass: no loop rather than an
    unverified one."""
    from colmap_vggtgs.align.loops import BridgeResult

    A = gt_submap(orbit, list(range(0, 7)), 1.0, index=0)
    B = gt_submap(orbit, list(range(6, 12)), 1.1, index=3)
    T, _ = camera_tied_from_views(A.cam_from_world[6], A.depth[6], B.cam_from_world[0], B.depth[0])
    res = verify_loop(_cand(), BridgeResult(T, "vggt", 0, 6), A, B, T, GNA, LoopSettings())
    assert res.gna.inlier_fraction > 0.9 and np.isnan(res.gna.color_correlation)
    assert not res.accepted and not res.checks["gna_success"]


def test_verifier_rotation_consistency_check(orbit):
    from colmap_vggtgs.align.loops import BridgeResult
    from scipy.spatial.transform import Rotation

    A = gt_submap(orbit, list(range(0, 7)), 1.0, index=0, colors=True)
    B = gt_submap(orbit, list(range(6, 12)), 1.0, index=3, colors=True)
    T, _ = camera_tied_from_views(A.cam_from_world[6], A.depth[6], B.cam_from_world[0], B.depth[0])
    flipped = Sim3(T.s, T.R @ Rotation.from_euler("y", 120, degrees=True).as_matrix(), T.t)
    res = verify_loop(_cand(), BridgeResult(T, "vggt", 0, 6), A, B, flipped, GNA, LoopSettings())
    assert not res.accepted and not res.checks["rotation_ok"] and res.checks["gna_success"]
    assert res.rotation_diff_deg == pytest.approx(120, abs=1e-6)


# ---------------------------------------------------------------------------
# Retrieval
# ---------------------------------------------------------------------------
def test_retrieval_finds_revisit_and_excludes_predecessor(loop_seq, other):
    windows = [list(range(k, min(k + 8, 40))) for k in range(0, 39, 7)]  # overlap of one frame
    vlad = VLADDescriptor(max_features=600)
    all_desc = vlad.fit_describe(loop_seq.images)
    desc = [all_desc[w] for w in windows]
    q = len(windows) - 1
    settings = LoopSettings()
    cand = find_loop_candidates(desc, q, settings)
    assert cand is not None
    assert cand.matched_submap == 0  # the true revisit (frame 39 = frame 0)
    assert windows[q][cand.query_frame] == 39 and windows[0][cand.matched_frame] == 0
    assert cand.distance < settings.tau_r
    # the predecessor shares the query's overlap keyframe (distance 0) but is excluded
    assert descriptor_distances(desc[q][:1], desc[q - 1][-1:])[0, 0] < 1e-5
    for k in range(1, q):  # intermediate submaps without a revisit find nothing
        c = find_loop_candidates(desc, k, settings)
        assert c is None or c.matched_submap <= k - 2
    # views of a different scene are no loop
    d_other = vlad.describe(other.images[::3])
    assert descriptor_distances(d_other, all_desc).min() > settings.tau_r
    assert find_loop_candidates(desc[:-1] + [d_other], q, settings) is None


# ---------------------------------------------------------------------------
# Bridges
# ---------------------------------------------------------------------------
def test_colmap_bridge_recovers_relative_sim3(loop_seq):
    """PnP bridge between the revisit frame 38 (query submap) and frame 1 (matched submap)."""
    M = gt_submap(loop_seq, [0, 1, 2, 3], 1.0, index=0)
    Q = gt_submap(loop_seq, [35, 36, 37, 38], 1.3, index=5)
    res = colmap_bridge(Q, loop_seq.images[38], 3, M, loop_seq.images[1], 1)
    assert res.ok, res.message
    gt = gt_world_from_submap(loop_seq, M, 1.0).inverse() @ gt_world_from_submap(loop_seq, Q, 1.3)
    _sim3_close(res.matched_from_query, gt, rot_deg=1.0, rel_s=0.03, trans=0.05)
    assert res.num_inliers >= 30


def test_vggt_bridge_with_ground_truth_frontend(loop_seq):
    """The VGGT bridge plumbing with a frontend returning GT (in its own frame and scale)."""
    M = gt_submap(loop_seq, [0, 1, 2, 3], 1.0, index=0)
    Q = gt_submap(loop_seq, [35, 36, 37, 38], 1.3, index=5)
    frames = loop_seq.frames()

    def infer(frs, images):
        idx = [f.index for f in frs]
        T0 = loop_seq.cam_from_world[idx[0]]
        cams = np.stack([loop_seq.cam_from_world[i] @ se3_inverse(T0) for i in idx])
        cams[:, :3, 3] *= 0.6
        depth = np.stack([loop_seq.depth[i] * 0.6 for i in idx]).astype(np.float32)
        valid = np.isfinite(depth) & (depth > 0)
        return WindowPrior(idx, [f.name for f in frs], images, cams, np.stack([loop_seq.K] * len(idx)),
                           np.where(valid, depth, 0), None, valid, loop_seq.camera, "test")

    res = vggt_bridge(infer, [frames[i] for i in Q.frame_indices], loop_seq.images[Q.frame_indices], Q, 3,
                      frames[1], loop_seq.images[1], M, 1)
    assert res.ok, res.message
    gt = gt_world_from_submap(loop_seq, M, 1.0).inverse() @ gt_world_from_submap(loop_seq, Q, 1.3)
    _sim3_close(res.matched_from_query, gt, rot_deg=1e-5, rel_s=1e-4, trans=1e-4)


def test_gap_between_submaps_is_linked_by_pose_continuity():
    """Consecutive submaps without a shared keyframe (their overlap frame failed to register):
    when the feature bridge cannot run, the link puts the later submap's first camera on the
    earlier one's last camera, with the scale from the submaps' rendered depths. With the two
    frames showing the same view, that is the exact ref_from_src. The earlier submap's last
    frame renders 3x its others' depth (as one did on fr1/rpy): the scale comes from the whole
    submaps, so it does not matter."""
    from types import SimpleNamespace

    from colmap_vggtgs.geometry import Sim3, so3_exp
    from colmap_vggtgs.align.sequence import bridge_gap

    rng = np.random.default_rng(4)
    T_r = np.eye(4)
    T_r[:3, :3] = so3_exp(torch.tensor(rng.normal(size=3) * 0.3)).numpy()
    T_r[:3, 3] = rng.normal(size=3)
    src_from_ref = Sim3(1.7, so3_exp(torch.tensor([0.2, -0.4, 0.1], dtype=torch.float64)).numpy(),
                        np.array([0.5, -1.0, 2.0]))
    R, t, s = src_from_ref.R, src_from_ref.t, src_from_ref.s
    T_s = np.eye(4)
    T_s[:3, :3] = T_r[:3, :3] @ R.T
    T_s[:3, 3] = s * T_r[:3, 3] - T_r[:3, :3] @ R.T @ t
    depth = rng.uniform(1.0, 3.0, size=(12, 16))
    ref = SimpleNamespace(frame_indices=[0, 2, 5], cam_from_world=np.stack([np.eye(4), np.eye(4), T_r]),
                          depth=np.stack([depth, depth, 3.0 * depth]))
    src = SimpleNamespace(frame_indices=[6, 8], cam_from_world=np.stack([T_s, np.eye(4)]),
                          depth=np.stack([s * depth, s * depth]))

    class NoImages:
        def load_many(self, frames):
            raise OSError("no images in this test")

    rel, how = bridge_gap(ref, src, NoImages())
    assert "continuity" in how and "no images" in how
    want = src_from_ref.inverse()
    assert rel.s == pytest.approx(want.s, rel=1e-12)
    np.testing.assert_allclose(rel.R, want.R, atol=1e-12)
    np.testing.assert_allclose(rel.t, want.t, atol=1e-12)


def test_alignment_prefetch_gives_the_same_alignment(loop_seq, monkeypatch):
    """Features and sequential links computed ahead on the background thread (windows resolved
    out of order, one failed) give exactly the alignment computed on the spot; each link starts
    as soon as both its submaps are known, and none is computed twice."""
    import colmap_vggtgs.align.sequence as gna_mod  # where align_sequence and the prefetch look it up
    from colmap_vggtgs.config import Settings
    from colmap_vggtgs.align.sequence import AlignmentPrefetch, align_sequence

    windows = [list(range(k, min(k + 8, 40))) for k in range(0, 39, 7)]
    scales = [1.0, 1.2, 0.9, 1.1, 0.8, 1.3]
    subs = [gt_submap(loop_seq, w, s, index=k, colors=True) for k, (w, s) in enumerate(zip(windows, scales))]
    # window 6 (index 6) failed in the frontend: the prefetch must still link 0..5 in order
    settings = Settings().merged({"gna": {"max_gaussians": 2000}})

    class Source:
        frames = None

        def load_many(self, idx):
            return np.stack([loop_seq.images[i] for i in idx])

    calls = []
    real = gna_mod.align_consecutive
    monkeypatch.setattr(gna_mod, "align_consecutive",
                        lambda *a, **k: calls.append((a[0].index, a[1].index)) or real(*a, **k))
    world_a, rep_a = align_sequence(subs, Source(), settings, "cpu")
    n_direct = len(calls)
    assert n_direct == len(subs) - 1

    calls.clear()
    import threading

    from colmap_vggtgs.align.retrieval import VLADDescriptor

    fits = []
    real_fit = VLADDescriptor.fit_describe_features
    monkeypatch.setattr(VLADDescriptor, "fit_describe_features",
                        lambda self, d: fits.append(threading.current_thread().name) or real_fit(self, d))
    pre = AlignmentPrefetch(settings)
    try:
        pre.expect(len(subs) + 1)
        for k, sm in enumerate(subs):
            pre.add_images(sm.frame_indices, Source().load_many(sm.frame_indices))
            pre.prior(k, sm.frame_indices)
        for k in (1, 0, 4, 3, 6, 5, 2):  # out of order, like BA workers finishing
            pre.resolve(k, subs[k] if k < len(subs) else None)
        assert pre.descriptors(subs[0].frame_indices) is None, "descriptors of other frames are not these"
        world_b, rep_b = align_sequence(subs, Source(), settings, "cpu", prefetch=pre)
    finally:
        pre.close()
    # every link came from the prefetch, none twice, each started once both its submaps were known
    assert calls == [(0, 1), (3, 4), (4, 5), (1, 2), (2, 3)]
    # the vocabulary and descriptors were made on the prefetch thread once every prior was known
    assert len(fits) == 1 and fits[0].startswith("colmap-vggtgs-align"), fits
    assert pre.busy_seconds > 0
    assert rep_a["loops"] == rep_b["loops"] and rep_a["sequential"] == rep_b["sequential"]
    for a, b in zip(world_a, world_b):
        assert a.s == b.s and np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)


def test_gap_link_takes_a_feature_bridge_with_fewer_inliers_than_a_loop(monkeypatch):
    """A gap link uses the feature bridge from loops.gap_min_inliers (20) PnP inliers on: the
    submaps are neighbours in time, and pose continuity can be far off (27 deg on fr1/rpy)."""
    from types import SimpleNamespace

    import colmap_vggtgs.align.sequence as loops_mod  # where bridge_gap looks it up
    from colmap_vggtgs.align.loops import BridgeResult
    from colmap_vggtgs.config import LoopSettings
    from colmap_vggtgs.align.sequence import bridge_gap

    found = Sim3(1.3, np.eye(3), np.array([0.1, 0.0, 0.0]))

    def bridge_with_28_inliers(query, q_img, qf, matched, m_img, mf, *, min_inliers=30, **kw):
        if 28 < min_inliers:
            return BridgeResult(None, "colmap", qf, mf, 40, 28, f"PnP found 28 inliers (need {min_inliers})")
        return BridgeResult(found, "colmap", qf, mf, 40, 28)

    monkeypatch.setattr(loops_mod, "colmap_bridge", bridge_with_28_inliers)
    ref = SimpleNamespace(frame_indices=[0, 4], cam_from_world=np.stack([np.eye(4)] * 2),
                          depth=np.ones((2, 6, 8)))
    src = SimpleNamespace(frame_indices=[9, 12], cam_from_world=np.stack([np.eye(4)] * 2),
                          depth=np.ones((2, 6, 8)))
    source = SimpleNamespace(load_many=lambda idx: np.zeros((len(idx), 6, 8, 3), np.float32))
    rel, how = bridge_gap(ref, src, source, LoopSettings().gap_min_inliers)
    assert "feature matching" in how and "28 PnP inliers" in how
    assert rel is found
    rel, how = bridge_gap(ref, src, source, 30)  # the loops' threshold: continuity instead
    assert "continuity" in how and "need 30" in how
