"""``evaluate`` and ``compare`` on hostile files (issue 33): non-UTF-8 text, calibrations of the
wrong types, a garbled model, degenerate ground truth, no matching timestamps. Each is exit 2
with one line; ``compare`` says so before its minutes of SfM."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from colmap_vggtgs.cli.main import main
from colmap_vggtgs.io.tum import write_tum

STAMPS = [1.0 + 0.5 * i for i in range(6)]


def _run(args, capsys):
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def _one_line(code, err, expect):
    assert code == 2, (code, err)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0].lower(), lines


def _poses(n, offset=0.0):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.linspace(0, 1, n) + offset
    T[:, 1, 3] = np.linspace(0, 1, n) ** 2
    return T


@pytest.fixture
def run(tmp_path):
    """A finished run folder as evaluate and compare read it: trajectory.tum, sparse/0, images/."""
    import pycolmap

    out = tmp_path / "out"
    world_from_cam = _poses(len(STAMPS))
    write_tum(out / "trajectory.tum", STAMPS, world_from_cam)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="OPENCV", width=64, height=48,
                                                    params=[50, 50, 32, 24, 0, 0, 0, 0], camera_id=1))
    for i, T in enumerate(world_from_cam):
        cam_from_world = np.linalg.inv(T)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_world[:3, :3]), cam_from_world[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{i:03d}.png", camera_id=1, image_id=i + 1), pose)
    (out / "sparse" / "0").mkdir(parents=True)
    rec.write(str(out / "sparse" / "0"))
    (out / "images").mkdir()
    for i in range(len(STAMPS)):
        (out / "images" / f"{i:03d}.png").write_bytes(b"")
    gt = tmp_path / "gt.txt"
    write_tum(gt, STAMPS, _poses(len(STAMPS), offset=3.0))
    return out, gt


NOT_UTF8 = b"\xff\xfe\x00garbage \xe9\xe8\n1 2 3"


def _calib(tmp_path, params) -> Path:
    p = tmp_path / "calib.json"
    p.write_text(json.dumps({"model": "PINHOLE", "width": 64, "height": 48, "params": params,
                             "convention": "opencv"}))
    return p


def test_evaluate_on_a_good_run_works(run, capsys):
    out, gt = run
    assert main(["evaluate", str(out), "--gt", str(gt)]) == 0


@pytest.mark.parametrize("case, expect", [
    ("gt not utf-8", "not a text file"),
    ("trajectory not utf-8", "not a text file"),
    ("calib not utf-8", "not a valid calibration"),
    ("calib params not numbers", "not a valid calibration"),
    ("calib params a number", "not a valid calibration"),
    ("gt positions all equal", "all the same point"),
    ("gt with no matching timestamps", "ground-truth timestamp"),
])
def test_evaluate_hostile_files(case, expect, run, tmp_path, capsys):
    out, gt = run
    extra = []
    if case == "gt not utf-8":
        gt.write_bytes(NOT_UTF8)
    elif case == "trajectory not utf-8":
        (out / "trajectory.tum").write_bytes(NOT_UTF8)
    elif case == "calib not utf-8":
        (tmp_path / "calib.json").write_bytes(NOT_UTF8)
        extra = ["--gt-calib", tmp_path / "calib.json"]
    elif case == "calib params not numbers":
        extra = ["--gt-calib", _calib(tmp_path, ["a", "b", "c", "d"])]
    elif case == "calib params a number":
        extra = ["--gt-calib", _calib(tmp_path, 5)]
    elif case == "gt positions all equal":
        write_tum(gt, STAMPS, np.tile(np.eye(4), (len(STAMPS), 1, 1)))
    elif case == "gt with no matching timestamps":
        write_tum(gt, [100 + t for t in STAMPS], _poses(len(STAMPS)))
    _one_line(*_run(["evaluate", out, "--gt", gt, *extra], capsys), expect)
    assert not (out / "metrics.json").exists()


@pytest.mark.parametrize("case, expect", [
    ("garbled images.bin", "cannot read the colmap model"),
    ("gt with no matching timestamps", "only 0 of the 6 images"),
    ("gt positions all equal", "all the same point"),
    ("gt not utf-8", "not a text file"),
    ("gt json of the wrong shape", "not a readable camera file"),
    ("calib params not numbers", "not a valid calibration"),
    ("calib not utf-8", "cannot read calibration"),
])
def test_compare_hostile_files_fail_before_the_sfm(case, expect, run, tmp_path, capsys, monkeypatch):
    import colmap_vggtgs.eval.compare as compare

    def no_sfm(*a, **k):
        raise AssertionError("SfM started although the inputs were bad")

    monkeypatch.setattr(compare, "run_colmap_sfm", no_sfm)
    out, gt = run
    extra = ["--gt", gt]
    if case == "garbled images.bin":
        data = bytearray((out / "sparse" / "0" / "images.bin").read_bytes())
        data[8:40] = b"\xff" * 32  # the first image's id, pose and a name length that is no name
        (out / "sparse" / "0" / "images.bin").write_bytes(bytes(data[:60]))
    elif case == "gt with no matching timestamps":
        write_tum(gt, [100 + t for t in STAMPS], _poses(len(STAMPS)))
    elif case == "gt positions all equal":
        write_tum(gt, STAMPS, np.tile(np.eye(4), (len(STAMPS), 1, 1)))
    elif case == "gt not utf-8":
        gt.write_bytes(NOT_UTF8)
    elif case == "gt json of the wrong shape":
        bad = tmp_path / "gt.json"
        bad.write_text(json.dumps({"cameras": {"000.png": {"R_world_from_cam": "x", "center_world": 5}}}))
        extra = ["--gt", bad]
    elif case == "calib params not numbers":
        extra = ["--gt-calib", _calib(tmp_path, ["a", "b", "c", "d"])]
    elif case == "calib not utf-8":
        (tmp_path / "calib.json").write_bytes(NOT_UTF8)
        extra = ["--gt-calib", tmp_path / "calib.json"]
    _one_line(*_run(["compare", out, "--colmap", *extra], capsys), expect)
