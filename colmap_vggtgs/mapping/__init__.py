"""Submap mapping: Gaussian initialisation from depth, the BA objective, densification and
the joint bundle adjustment with camera self-calibration (entry: :func:`run_submap_ba`)."""

from .ba import SubmapBA, run_submap_ba
from .gaussian_init import init_gaussians_from_prior
from .store import StoredSubmap, SubmapCache, load_submap, save_submap, submap_folder

__all__ = ["run_submap_ba", "init_gaussians_from_prior", "save_submap", "load_submap", "submap_folder",
           "SubmapBA", "StoredSubmap", "SubmapCache"]
