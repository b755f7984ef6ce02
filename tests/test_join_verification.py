"""A sequential join with (almost) no Gaussian counterparts is re-made by the feature bridge."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_vggtgs.align import sequence
from colmap_vggtgs.align.gna import GNAResult
from colmap_vggtgs.camera import Camera
from colmap_vggtgs.config import Settings
from colmap_vggtgs.geometry import Sim3
from colmap_vggtgs.types import Gaussians, SubmapResult


def _submap(index: int, frames: list[int]) -> SubmapResult:
    import torch

    S = len(frames)
    g = Gaussians(means=torch.zeros(1, 3), quats=torch.tensor([[1.0, 0, 0, 0]]), log_scales=torch.zeros(1, 3),
                  opacity_logits=torch.zeros(1), sh_dc=torch.zeros(1, 3), sh_rest=torch.zeros(1, 0, 3))
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)
    return SubmapResult(index=index, frame_indices=frames, names=[str(f) for f in frames],
                        cam_from_world=np.tile(np.eye(4), (S, 1, 1)), camera=cam, gaussians=g,
                        exposure=np.zeros((S, 2)), depth=np.ones((S, 48, 64), np.float32), prior_camera=cam)


@pytest.mark.parametrize("support, bridge_holds, expect", [
    (0.0, True, "bridge"),    # nothing matched: the bridge's transform is used
    (0.0, False, "gna"),      # nothing matched and no bridge: kept, reported as unverified
    (0.30, True, "gna"),      # a real overlap: GNA's transform, no bridge tried
])
def test_unverified_join_is_bridged(monkeypatch, support, bridge_holds, expect):
    ref, src = _submap(0, [0, 1, 2]), _submap(1, [2, 3, 4])
    gna_rel, bridge_rel = Sim3(0.027, np.eye(3), np.zeros(3)), Sim3(1.1, np.eye(3), np.ones(3))
    tried = []

    def fake_gna(a, b, settings):
        return GNAResult(ref_from_src=gna_rel, s0=0.027, s_star=0.027, loss=0.0, loss_init=0.0, success=True,
                         improved=False, kept_scale=0.027, inlier_fraction=support, inlier_fraction_init=support)

    def fake_bridge(a, b, source, min_inliers=20):
        tried.append((a.index, b.index))
        return (bridge_rel, "by feature matching (test)") if bridge_holds else (None, "too few matches")

    monkeypatch.setattr(sequence, "align_consecutive", fake_gna)
    monkeypatch.setattr(sequence, "feature_bridge", fake_bridge)
    settings = Settings().merged({"loops": {"enabled": False}})
    world, report = sequence.align_sequence([ref, src], None, settings, "cpu")
    entry = report["sequential"][0]
    assert entry["kind"] == expect
    assert bool(tried) == (support < settings.gna.min_join_fraction)
    assert np.isclose(world[1].s, (bridge_rel if expect == "bridge" else gna_rel).s)
    if support < settings.gna.min_join_fraction and not bridge_holds:
        assert "unverified" in entry
