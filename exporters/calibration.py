"""``OUT/calibration.json``: the exported calibration, the working one and every submap's.

Schema::

    {
      "exported": {"model": "OPENCV" | "FULL_OPENCV", "width": W, "height": H,
                   "params": [...COLMAP order...], "convention": "colmap"},
      "working": {"width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2"},
      "submaps": [{"index": i, "status": "ok", "frame_indices": [...],
                   "refined": <camera dict>, "prior": <camera dict>}, ...]
    }

Camera dicts (``Camera.to_dict``) use the OpenCV pixel convention (top-left pixel centre at
(0, 0)) at the working resolution; ``exported.params`` uses COLMAP's (+0.5) at the exported
image size, exactly as in ``OUT/sparse/0/cameras.bin``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Optional, Sequence

from colmap_vggtgs.camera import Camera
from colmap_vggtgs.io.atomic import atomic_write_json

from .colmap_model import export_cameras


def calibration_dict(working: Camera, model: str = "OPENCV", image_size: Optional[tuple[int, int]] = None,
                     submaps: Sequence[Any] = ()) -> dict:
    """Build the calibration.json content.

    ``submaps``: objects with ``index``, ``camera`` and ``prior_camera`` (e.g. SubmapResult),
    optionally ``status`` and ``frame_indices``; or dicts with those keys.
    """
    exported = export_cameras([working], image_size, model)[0]
    name, params = exported.to_colmap(model)
    out_subs = []
    for s in submaps:
        get = (lambda k, d=None: s.get(k, d)) if isinstance(s, dict) else (lambda k, d=None: getattr(s, k, d))
        refined, prior = get("camera"), get("prior_camera")
        entry = {"index": int(get("index", len(out_subs))), "status": get("status", "ok"),
                 "refined": refined.to_dict() if isinstance(refined, Camera) else refined,
                 "prior": prior.to_dict() if isinstance(prior, Camera) else prior}
        fi = get("frame_indices")
        if fi is not None:
            entry["frame_indices"] = [int(i) for i in fi]
        out_subs.append(entry)
    return {"exported": {"model": name, "width": exported.width, "height": exported.height,
                         "params": [float(p) for p in params], "convention": "colmap"},
            "working": working.to_dict(), "submaps": out_subs}


def write_calibration(out_dir: str | os.PathLike, working: Camera, model: str = "OPENCV",
                      image_size: Optional[tuple[int, int]] = None, submaps: Sequence[Any] = ()) -> Path:
    """Write ``OUT/calibration.json`` atomically (see the module docstring). Returns its path."""
    return atomic_write_json(Path(out_dir) / "calibration.json",
                             calibration_dict(working, model, image_size, submaps))


def read_exported_camera(path: str | os.PathLike) -> Camera:
    """The exported camera of a calibration.json, back in our (OpenCV-convention) Camera."""
    d = json.loads(Path(path).read_text())["exported"]
    return Camera.from_colmap(d["model"], int(d["width"]), int(d["height"]), d["params"])
