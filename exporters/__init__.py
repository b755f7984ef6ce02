"""Exporters to COLMAP, 3DGS PLY, trajectories and reports (installed as ``colmap_vggtgs.exporters``)."""
