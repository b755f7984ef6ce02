"""export.export_run on a small synthetic run: the undistortion that runs alongside the other
writers leaves the files the one-call writer does, and a failure on either side is handled.

Two submaps over the synthetic sequence (ground-truth poses, camera and depth, Gaussians on the
surface), world_from_submap the identity: what the pipeline hands the export after tracking.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from colmap_vggtgs.config import Settings
from colmap_vggtgs.errors import ExportError
from colmap_vggtgs.exporters import undistort
from colmap_vggtgs.synthetic.reference_run import gaussians_from_depth
from colmap_vggtgs.exporters.report import render_report_html
from colmap_vggtgs.exporters.undistort import write_undistorted
from colmap_vggtgs.export import export_run
from colmap_vggtgs.geometry import Sim3
from colmap_vggtgs.synthetic import make_sequence
from colmap_vggtgs.types import SubmapResult


@pytest.fixture(scope="module")
def run_inputs(tmp_path_factory):
    seq = make_sequence(8, 96, 72, "orbit", supersample=1)
    seq.write(tmp_path_factory.mktemp("input"))
    submaps = []
    for k, idx in enumerate(([0, 2, 4], [4, 6, 7])):
        g, _ = gaussians_from_depth(seq.images[idx], seq.depth[idx], seq.cam_from_world[idx], seq.camera, stride=3)
        submaps.append(SubmapResult(
            index=k, frame_indices=idx, names=[seq.names[i] for i in idx], cam_from_world=seq.cam_from_world[idx],
            camera=seq.camera, gaussians=g, exposure=np.zeros((3, 2)),
            depth=np.nan_to_num(seq.depth[idx]).astype(np.float32), prior_camera=seq.camera,
            loss_history=[1.0, 0.5, 0.25]))
    settings = Settings().merged({"device": "cpu", "export": {"undistorted": True, "max_points": 600}})
    return dict(input_path=seq.path, frames=seq.frames(), load_image=None, submaps=submaps,
                world_from_submap=[Sim3(), Sim3()], cam_from_world=seq.cam_from_world,
                keyframe_indices=[0, 2, 4, 6, 7], settings=settings, align_report={},
                timings={"ba": 1.0, "tracking": 0.5}, elapsed=2.0, device="cpu",
                original_size=(seq.camera.width, seq.camera.height), frontend="test")


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _temporaries(out: Path) -> list[str]:
    return [str(p.relative_to(out)) for p in out.rglob(".tmp-*")]


def test_export_run_writes_what_the_writers_write_one_after_the_other(run_inputs, tmp_path):
    out = tmp_path / "out"
    summary = export_run(out_dir=out, events=[], **run_inputs)
    assert summary["model"]["num_points3D"] > 100 and summary["warnings"] == []
    # the undistorted set of the background writer is the one-call writer's on the final model
    ref = tmp_path / "ref"
    shutil.copytree(out / "sparse", ref / "sparse")
    os.symlink(out / "images", ref / "images")
    write_undistorted(ref)
    assert _tree(out / "undistorted") == _tree(ref / "undistorted")
    # the figures drawn before the model was written are those of the final summary
    assert (out / "report.html").read_text() == render_report_html(summary, out)
    assert _temporaries(out) == []


def test_a_failed_undistortion_is_a_warning(run_inputs, tmp_path, monkeypatch):
    def fail(self, frames_model):
        raise ExportError("disk full (simulated)")

    monkeypatch.setattr(undistort.UndistortedWriter, "_write", fail)
    events: list = []
    out = tmp_path / "out"
    summary = export_run(out_dir=out, events=events, **run_inputs)
    assert events == [{"kind": "undistorted_failed", "message": "disk full (simulated)"}]
    assert summary["warnings"] == ["undistorted_failed: disk full (simulated)"]
    assert (out / "sparse" / "0" / "points3D.bin").exists() and (out / "report.html").exists()
    assert not (out / "undistorted").exists() and _temporaries(out) == []


def test_a_failed_model_stops_the_undistortion_and_leaves_no_temporary(run_inputs, tmp_path, monkeypatch):
    import colmap_vggtgs.export as colmap_model  # where export_run looks the writer up

    def fail(*a, **k):
        raise ExportError("cannot write the COLMAP model (simulated)")

    monkeypatch.setattr(colmap_model, "write_colmap_model", fail)
    out = tmp_path / "out"
    with pytest.raises(ExportError, match="simulated"):
        export_run(out_dir=out, events=[], **run_inputs)
    assert not (out / "undistorted").exists() and _temporaries(out) == []


def test_the_export_started_before_the_poses_are_final_writes_the_same_files(run_inputs, tmp_path):
    """A GPU run starts the export's pose-free part (OUT/images, the undistorted images) once the
    BA is done, before alignment and tracking: the run folder is the one of the export in one go,
    and a run that stops before its export leaves no undistorted set and no temporary."""
    from colmap_vggtgs.export import start_export

    def start(out):
        return start_export(out, run_inputs["frames"], run_inputs["submaps"], run_inputs["settings"],
                            run_inputs["original_size"], run_inputs["load_image"], [])

    one, two = tmp_path / "one", tmp_path / "two"
    export_run(out_dir=one, events=[], **run_inputs)
    export_run(out_dir=two, events=[], started=start(two), **run_inputs)
    ta, tb = _tree(one), _tree(two)
    assert sorted(ta) == sorted(tb) and "undistorted/sparse/0/cameras.bin" in ta
    # the report, the summary and the run state name their own folder
    assert [k for k in ta if ta[k] != tb[k] and k not in ("report.html", "summary.json", "run.json")] == []
    stopped = tmp_path / "stopped"
    start(stopped).close()
    assert not (stopped / "undistorted").exists() and _temporaries(stopped) == []
