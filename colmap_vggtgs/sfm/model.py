"""A bundle-adjusted sparse model: one shared camera, registered frames, measured tracks.

It wraps the ``pycolmap.Reconstruction`` that the final adjustment produced, with the map from
its images to the run's frames. It is what the run exports as ``OUT/sparse/0`` (camera, poses
and points3D from the same adjustment) and what the Gaussian submaps of a photo collection are
built on. Saved in the run folder (``OUT/sfm/``) so that ``--resume`` starts after it.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import Camera

log = logging.getLogger(__name__)


@dataclass
class SparseModel:
    """The final sparse model. Images of ``reconstruction`` are those of the COLMAP workspace
    (at ``image_size``); ``frame_of_image`` maps their ids to frame indices."""

    reconstruction: Any  # pycolmap.Reconstruction
    frame_of_image: dict[int, int]  # COLMAP image id -> frame index
    image_size: tuple[int, int]  # (W, H) of the images the model was made on
    report: dict = field(default_factory=dict)

    @classmethod
    def from_reconstruction(cls, rec, frame_of_name: dict[str, int], image_size) -> "SparseModel":
        frame_of_image = {int(i): int(frame_of_name[im.name]) for i, im in rec.images.items()
                          if im.name in frame_of_name}
        return cls(rec, frame_of_image, (int(image_size[0]), int(image_size[1])))

    @property
    def registered(self) -> list[int]:
        """Frame indices with a pose, sorted."""
        rec = self.reconstruction
        return sorted(fi for i, fi in self.frame_of_image.items() if rec.images[i].has_pose)

    @property
    def camera(self) -> Camera:
        """The shared camera at ``image_size`` (OpenCV pixel convention)."""
        cam = next(iter(self.reconstruction.cameras.values()))
        return Camera.from_colmap(cam.model.name, int(cam.width), int(cam.height), list(cam.params))

    def cam_from_world(self) -> dict[int, np.ndarray]:
        """{frame index: [4, 4] cam_from_world} of the registered frames (model units)."""
        out = {}
        for i, fi in self.frame_of_image.items():
            im = self.reconstruction.images[i]
            if im.has_pose:
                T = np.eye(4)
                T[:3, :4] = im.cam_from_world().matrix()
                out[fi] = T
        return out

    def image_of_frame(self) -> dict[int, int]:
        return {fi: i for i, fi in self.frame_of_image.items()}

    def observations(self, frame_index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The frame's keypoints with a 3D point: pixels [P, 2] (OpenCV convention, at
        ``image_size``), point ids [P], camera z-depth [P] (model units) and reprojection
        errors [P] (px) of their points."""
        rec = self.reconstruction
        im = rec.images[self.image_of_frame()[frame_index]]
        T = np.eye(4)
        T[:3, :4] = im.cam_from_world().matrix()
        xy, ids = [], []
        for p2d in im.points2D:
            if p2d.has_point3D():
                xy.append(p2d.xy)
                ids.append(int(p2d.point3D_id))
        if not ids:
            z = np.zeros(0)
            return np.zeros((0, 2)), np.zeros(0, np.int64), z, z
        ids_a = np.asarray(ids, np.int64)
        xyz = np.stack([rec.points3D[i].xyz for i in ids])
        err = np.array([rec.points3D[i].error if rec.points3D[i].has_error() else 1.0 for i in ids])
        z = xyz @ T[2, :3] + T[2, 3]
        return np.asarray(xy, np.float64) - 0.5, ids_a, z, err

    def track_lengths(self, point_ids: np.ndarray) -> np.ndarray:
        rec = self.reconstruction
        return np.array([rec.points3D[int(i)].track.length() for i in point_ids], np.float64)

    # -- run folder -------------------------------------------------------------------------
    def save(self, folder: Path) -> None:
        """Write the model to ``folder`` (COLMAP binary files + ``model.json``), atomically."""
        import shutil
        import tempfile

        folder = Path(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.tmp-", dir=folder.parent))
        try:
            self.reconstruction.write(tmp)
            meta = {"frame_of_image": {str(k): v for k, v in self.frame_of_image.items()},
                    "image_size": list(self.image_size), "report": self.report}
            (tmp / "model.json").write_text(json.dumps(meta, indent=1, default=_json_default))
            if folder.exists():
                shutil.rmtree(folder)
            tmp.rename(folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    @classmethod
    def load(cls, folder: Path) -> "SparseModel":
        import pycolmap

        folder = Path(folder)
        meta = json.loads((folder / "model.json").read_text())
        rec = pycolmap.Reconstruction(str(folder))
        return cls(rec, {int(k): int(v) for k, v in meta["frame_of_image"].items()},
                   tuple(int(v) for v in meta["image_size"]), meta.get("report", {}))


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
