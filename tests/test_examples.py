"""The examples run as written: each ``main`` on a small synthetic sequence, in seconds,
with explicit tolerances against its ground truth."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import _pipeline_runner as runner  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SEQUENCE = dict(runner.SEQUENCE, num_frames=12, width=64, height=48)
# two windows of a few BA iterations, everything else as the pipeline tests run it
OVERRIDES = {**runner.OVERRIDES, "windows": {"size": 6},
             "ba": {"iterations": 12, "init_stride": 4, "densify_from": 100},
             "tracking": {"iterations": 4, "batch_size": 8}}


def _example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    from colmap_vggtgs.synthetic import make_sequence

    seq = make_sequence(**SEQUENCE)
    return seq, seq.write(tmp_path_factory.mktemp("seq") / "images")


def test_reconstruct_from_python(sequence, tmp_path):
    from colmap_vggtgs.frontend.synthetic import GroundTruthFrontend

    seq, images = sequence
    out = tmp_path / "out"
    res = _example("reconstruct_from_python").main(
        images, out, overrides=OVERRIDES, gt=images / "groundtruth.txt", gt_calib=images / "calibration.json",
        frontend=GroundTruthFrontend(seq, runner.PERTURB), progress=False)
    assert (out / "COMPLETE").exists() and (out / "metrics.json").exists()
    assert res["summary"]["frames"] == SEQUENCE["num_frames"] and res["summary"]["submaps"] >= 2
    m = res["metrics"]
    assert m["num_frames_matched"] == SEQUENCE["num_frames"]
    assert m["ate_rmse_m"] < 0.05 * m["gt_extent_m"], m  # priors 1 deg / 1 cm off, a few BA steps


def test_custom_frontend(sequence, tmp_path):
    from colmap_vggtgs.eval.evaluate import evaluate

    seq, images = sequence
    depth = tmp_path / "depth"
    depth.mkdir()
    for name, d in zip(seq.names, seq.depth):
        np.save(depth / (Path(name).stem + ".npy"), d)
    out = tmp_path / "out"
    ex = _example("custom_frontend")
    result = ex.main(images, depth, images / "groundtruth.txt", images / "calibration.json", out,
                     overrides=OVERRIDES, progress=False)
    assert (out / "COMPLETE").exists() and result.out_dir == out
    assert "depth-sensor" in (out / "run.json").read_text()
    m = evaluate(out, images / "groundtruth.txt", write=False, echo=False)
    assert m["num_frames_matched"] == SEQUENCE["num_frames"]
    # exact poses and depth in, but the prior camera has no distortion (the sequence's k1 is -0.25):
    # a few BA steps at 64x48 trade some pose accuracy for it
    assert m["ate_rmse_m"] < 0.04 * m["gt_extent_m"], m
