"""Prior providers behind one interface (:class:`~colmap_vggtgs.frontend.base.Frontend`).

``make_frontend(settings, device)`` implements ``--frontend auto|vggt|colmap``:

* ``vggt``: the VGGT-1B network; its checkpoint must resolve (``--vggt-weights PATH``,
  ``$COLMAP_VGGTGS_VGGT_WEIGHTS`` or the Hugging Face cache), else WeightsError;
* ``colmap``: pycolmap SfM inside each window (no weights, CPU, offline);
* ``auto``: ``vggt`` when weights resolve, otherwise ``colmap``; logs the choice;
* ``synthetic``: ground-truth priors of a SyntheticSequence (tests), needs ``sequence=``.
"""

from __future__ import annotations

import logging
from dataclasses import replace

from ..config import FrontendSettings
from ..errors import ConfigError, WeightsError
from .base import Frontend

logger = logging.getLogger(__name__)

__all__ = ["Frontend", "make_frontend"]


def _weights_howto() -> str:
    return ("put the VGGT-1B checkpoint (model.safetensors or model.pt from "
            "https://huggingface.co/facebook/VGGT-1B) somewhere and pass --vggt-weights PATH, "
            "or set COLMAP_VGGTGS_VGGT_WEIGHTS=PATH, or use --frontend colmap (no weights needed)")


def make_frontend(settings: FrontendSettings, device, sequence=None, perturb=None) -> Frontend:
    """Build the frontend that ``settings.kind`` asks for (see the module docstring).

    ``device``: torch device for the network frontends. ``sequence`` / ``perturb``: only
    for ``kind == "synthetic"`` (a SyntheticSequence and a PriorPerturbation or None).
    Raises WeightsError (``vggt`` without weights) or ConfigError.
    """
    kind = settings.kind
    if kind == "synthetic":
        if sequence is None:
            raise ConfigError("frontend 'synthetic' needs the synthetic sequence (tests only)")
        from .synthetic import GroundTruthFrontend

        return GroundTruthFrontend(sequence, perturb)
    if kind == "colmap":
        from .colmap import ColmapFrontend

        logger.info("frontend: colmap (pycolmap SfM per window)")
        return ColmapFrontend(settings)
    if kind not in ("auto", "vggt"):
        raise ConfigError(f"unknown frontend {kind!r}; choose auto, vggt or colmap")

    from .vggt.weights import resolve_weights  # light: no model is built here

    path = resolve_weights(settings.vggt_weights)  # raises WeightsError for a bad explicit path
    if path is None:
        if kind == "vggt":
            raise WeightsError(f"frontend 'vggt' was requested but no VGGT weights were found: {_weights_howto()}")
        from .colmap import ColmapFrontend

        logger.info("frontend: auto -> colmap (no VGGT weights found; %s)", _weights_howto())
        return ColmapFrontend(settings)
    from .vggt_frontend import VGGTFrontend

    logger.info("frontend: %s -> vggt (weights %s)", kind, path)
    return VGGTFrontend(replace(settings, vggt_weights=str(path)), device)
