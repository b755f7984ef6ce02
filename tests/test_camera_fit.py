"""The exported sequence camera: consensus of the submap cameras."""

from __future__ import annotations

import numpy as np

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.camera_fit import consensus_camera, projection_difference
from colmap_vggtgs.eval.calibration import calibration_errors
from colmap_vggtgs.io.tum import TUM_FR1_FACTORY

# The six submap cameras of a CPU run on the first 300 frames of TUM fr1/rpy (320x240): two
# windows of near-pure rotation gave 169 px and 1175 px, the others 259-307 px.
FR1_SUBMAPS = [
    (168.63, 175.16, 161.15, 119.57, -0.0296, -0.0449, 0.0152, 0.0030, 0.0029),
    (1174.67, 1146.26, 167.64, 129.03, 0.6312, 0.6265, 0.6049, -0.0129, 0.0176),
    (258.94, 239.20, 157.51, 121.16, 0.2445, 0.3468, 0.3556, 0.0005, -0.0083),
    (269.04, 280.64, 159.49, 119.85, 0.0568, 0.0413, 0.0883, 0.0019, 0.0010),
    (279.65, 278.81, 160.11, 120.07, 0.0558, 0.0217, -0.0192, 0.0004, 0.0028),
    (307.40, 328.44, 159.80, 119.73, 0.1258, 0.0391, -0.0558, 0.0005, 0.0011),
]
FR1_FACTORY = TUM_FR1_FACTORY.scaled(320, 240)


def test_consensus_ignores_a_narrow_field_outlier():
    cams = [Camera.from_params(320, 240, p) for p in FR1_SUBMAPS]
    # one direction alone makes the 1175 px camera look closest to the rest (its grid rays all
    # lie near the axis): the reason the distance is symmetric
    one_way = [sum(projection_difference(a, b) for b in cams if b is not a) for a in cams]
    assert int(np.argmin(one_way)) == 1
    best = consensus_camera(cams)
    assert 250 < best.fx < 290  # one of the three cameras that agree (269 or 280 px)
    err = calibration_errors(FR1_FACTORY, best).proj_err_px
    assert err < 20.0, err  # the outlier would be hundreds of pixels off
    assert calibration_errors(FR1_FACTORY, cams[1]).proj_err_px > 100.0


def test_consensus_of_two_and_of_one():
    a = Camera(160, 120, 150.0, 150.0, 80.0, 60.0)
    b = a.replace(fx=155.0, fy=155.0)
    assert consensus_camera([a]) is a
    assert consensus_camera([a, b]) in (a, b)
