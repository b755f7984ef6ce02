"""Run the pipeline from Python: settings built in code, the summary and the metrics as data.

    python examples/reconstruct_from_python.py IMAGES OUT [--preset accurate] [--set ba.iterations=300]
                                               [--gt groundtruth.txt] [--gt-calib calibration.json]

The same as ``colmap-vggtgs reconstruct`` followed by ``colmap-vggtgs evaluate``, for scripts
and notebooks. Keep the ``if __name__ == "__main__":`` guard of this file in your own scripts:
on a GPU the bundle adjustments run in spawned worker processes, which import the script.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Optional, get_args

from colmap_vggtgs.config import PresetName, Settings, parse_set_items
from colmap_vggtgs.eval.evaluate import evaluate
from colmap_vggtgs.exporters.report import format_summary_table
from colmap_vggtgs.frontend import Frontend
from colmap_vggtgs.pipeline import reconstruct


def main(images: Path, out: Path, *, preset: PresetName = "default", overrides: Optional[dict[str, Any]] = None,
         gt: Optional[Path] = None, gt_calib: Optional[Path] = None, frontend: Optional[Frontend] = None,
         overwrite: bool = False, progress: bool = True) -> dict[str, Any]:
    """Reconstruct ``images`` (an image folder, a TUM sequence or a video) into ``out``.

    ``overrides``: nested settings on top of ``preset``, e.g. ``{"ba": {"iterations": 300}}``;
    they count as set by the user, so a run on the CPU keeps them. ``gt`` / ``gt_calib``: a
    ground-truth trajectory (TUM, camera-to-world) and calibration JSON to evaluate against.
    ``frontend``: a prior provider instead of the one the settings select. Returns
    ``{"summary": OUT/summary.json as a dict, "metrics": OUT/metrics.json (empty without gt)}``.
    """
    overrides = overrides or {}
    settings = Settings.from_preset(preset).merged(overrides)
    user_keys = {(section, key) for section, values in overrides.items() if isinstance(values, dict)
                 for key in values}
    result = reconstruct(images, out, settings, overwrite=overwrite, progress=progress, user_keys=user_keys,
                         frontend=frontend)
    print(format_summary_table(result.summary))
    metrics = evaluate(out, gt, gt_calib=gt_calib) if gt is not None else {}
    return {"summary": result.summary, "metrics": metrics}


if __name__ == "__main__":  # the guard that spawned BA worker processes need
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", type=Path, help="image folder, TUM sequence folder or video file")
    p.add_argument("out", type=Path, help="output run folder")
    p.add_argument("--preset", choices=get_args(PresetName), default="default")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--gt", type=Path, help="ground-truth trajectory (TUM, camera-to-world)")
    p.add_argument("--gt-calib", type=Path, help="ground-truth calibration JSON")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args()
    main(a.images, a.out, preset=a.preset, overrides=parse_set_items(a.set), gt=a.gt, gt_calib=a.gt_calib,
         overwrite=a.overwrite)
