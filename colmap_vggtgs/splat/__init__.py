"""3D Gaussian Splatting on a COLMAP model: views and split (:mod:`.dataset`), the 3DGS trainer
(:mod:`.trainer`, gsplat on CUDA, this package's renderer on the CPU), metrics (:mod:`.metrics`)
and the joint refinement of a finished map with its poses and camera (:mod:`.refine`).

Nothing heavy is imported here: gsplat and pycolmap load when a function needs them.
"""
