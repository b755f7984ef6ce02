"""Photometric anchoring (issue 33): the submap BA's per-frame exposures have zero mean over the
window, so the map's colours are the photos' (at the window's mean exposure), whatever the
frames' brightness."""

from __future__ import annotations

import numpy as np
import torch

from colmap_vggtgs.config import BASettings


def test_the_map_reproduces_the_photos_and_the_exposures_have_zero_mean():
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend
    from colmap_vggtgs.mapping import run_submap_ba
    from colmap_vggtgs.render import render
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(6, 64, 48, trajectory="orbit")
    prior = GroundTruthFrontend(seq).infer(seq.frames(), seq.images)
    photos = prior.images.copy()
    gains = np.array([0.75, 0.9, 1.0, 1.1, 1.25, 1.0], np.float32)  # auto-exposure from frame to frame
    prior.images = np.clip(photos * gains[:, None, None, None], 0, 1).astype(np.float32)
    settings = BASettings(iterations=40, views_per_iter=0, densify_every=0, refine_poses="off",
                          optimize_calibration=False, optimize_distortion=False, lr_exposure=2e-2)
    res = run_submap_ba(prior, settings, "cpu")
    a, b = res.exposure[:, 0], res.exposure[:, 1]
    assert abs(a.mean()) < 1e-6 and abs(b.mean()) < 1e-6  # the gauge: the window's mean exposure is identity
    # each frame's exposure goes the way that undoes its gain (slowly: ba.lr_exposure, as unanchored)
    assert np.corrcoef(gains, a)[0, 1] < -0.8, a
    with torch.no_grad():
        out = render(res.gaussians, torch.as_tensor(res.cam_from_world, dtype=torch.float32),
                     torch.as_tensor(res.camera.params(), dtype=torch.float32), 64, 48)
    alpha = out.alpha.numpy()
    covered = alpha > 0.5
    colour = (out.rgb.numpy()[covered] / alpha[covered][:, None]).mean()  # the Gaussians' own colour
    # the photos' brightness (unanchored, the exposures drift dark together: mean a -0.27 here, and
    # the map with them)
    assert abs(colour / photos[covered].mean() - 1) < 0.06, (colour, photos[covered].mean())
