"""colmap-vggtgs: uncalibrated VGGT-GS SLAM as a COLMAP plugin.

Heavy modules (torch, pycolmap, gsplat) are imported lazily by the stages that
need them, so ``import colmap_vggtgs`` and ``colmap-vggtgs --help`` stay fast.
"""

__version__ = "0.1.0"
