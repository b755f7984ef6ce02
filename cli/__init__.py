"""Command-line interface (installed as ``colmap_vggtgs.cli``)."""
