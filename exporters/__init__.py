"""Exporters to COLMAP, 3DGS PLY, trajectories and reports (installed as ``colmap_vggtgs.exporters``).

One writer per output of the run folder; each writes under a temporary name and renames at
the end (:mod:`colmap_vggtgs.io.atomic`), so an interrupted run never leaves a half-written model.

============================  ===============================================  ======================
output                        writer                                           module
============================  ===============================================  ======================
``OUT/sparse/0``              :func:`write_colmap_model`                       :mod:`.colmap_model`
``OUT/gaussians.ply``         :func:`write_gaussians_ply`                      :mod:`.ply`
``OUT/images``                :func:`link_images`                              :mod:`.images`
``OUT/undistorted``           :func:`write_undistorted`                        :mod:`.undistort`
``OUT/{trajectory,keyframes}.tum``  :func:`write_trajectories`                 :mod:`.trajectory`
``OUT/calibration.json``      :func:`write_calibration`                        :mod:`.calibration`
``OUT/report.html``           :func:`write_report` (+ :func:`format_summary_table`)  :mod:`.report`
============================  ===============================================  ======================

Order matters in one place: :func:`write_undistorted` reads ``OUT/sparse/0`` and ``OUT/images``.
``colmap-vggtgs compare`` (evaluation, not a writer of the run) lives in
:mod:`colmap_vggtgs.eval.compare`. Heavy dependencies (pycolmap, plyfile, matplotlib, cv2)
load inside the functions.
"""

from colmap_vggtgs.io.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text, staging

from .calibration import calibration_dict, read_exported_camera, write_calibration
from .colmap_model import ColmapModelInfo, read_colmap_model, write_colmap_model
from .images import link_images
from .ply import read_gaussians_ply, write_gaussians_ply
from .report import format_summary_table, make_summary, write_report
from .trajectory import write_trajectories, write_trajectory_tum
from .undistort import write_undistorted

__all__ = [
    "atomic_write_bytes", "atomic_write_json", "atomic_write_text", "staging",
    "calibration_dict", "read_exported_camera", "write_calibration",
    "ColmapModelInfo", "read_colmap_model", "write_colmap_model",
    "link_images",
    "read_gaussians_ply", "write_gaussians_ply",
    "format_summary_table", "make_summary", "write_report",
    "write_trajectories", "write_trajectory_tum",
    "write_undistorted",
]
