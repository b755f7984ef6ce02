"""Structure from motion over a whole photo collection: every photo registered geometrically.

A folder of photos is not a video: consecutive files need not overlap, and every photo matters.
So the photos are matched by what they see (all pairs for small sets, image retrieval with a
vocabulary fit on the set for larger ones), mapped incrementally by COLMAP with one shared
camera at (or near) the input resolution, and the model is adjusted once more with the camera's
principal point estimated where the views support it (:mod:`.calibrate`). The result is one
:class:`~colmap_vggtgs.sfm.model.SparseModel` in one world frame: the submaps built on it for the
Gaussians need no alignment between them.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..config import SfMSettings
from ..errors import FrontendError, InputError
from ..types import Frame
from .calibrate import AdjustSettings, adjust_model
from .model import SparseModel
from .workspace import (Workspace, colmap_output_to, cpu_threads, extract_features, init_database, make_workspace,
                        match_pairs, sync_database_cameras)

log = logging.getLogger(__name__)


def photo_pairs(num: int, settings: SfMSettings, descriptors: Optional[np.ndarray] = None
                ) -> list[tuple[int, int]]:
    """Pairs of positions (i < j) to match among ``num`` photos: all of them up to
    ``exhaustive_up_to`` photos; beyond, each photo with its ``retrieval_neighbours`` nearest in
    ``descriptors`` ([num, D] global descriptors) and its ``sequential_neighbours`` in order."""
    if num <= settings.exhaustive_up_to or descriptors is None:
        return [(i, j) for i in range(num) for j in range(i + 1, num)]
    d = np.asarray(descriptors, np.float64)
    sim = d @ d.T
    np.fill_diagonal(sim, -np.inf)
    k = min(settings.retrieval_neighbours, num - 1)
    pairs = set()
    for i in range(num):
        for j in np.argsort(-sim[i])[:k]:
            pairs.add((min(i, int(j)), max(i, int(j))))
        for j in range(i + 1, min(num, i + 1 + settings.sequential_neighbours)):
            pairs.add((i, j))
    return sorted(pairs)


def _global_descriptors(ws: Workspace, order: Sequence[int], seed: int) -> np.ndarray:
    """VLAD descriptors [N, D] of the photos from the SIFT features COLMAP extracted (RootSIFT)."""
    import pycolmap

    from ..align.retrieval import VLADDescriptor

    db = pycolmap.Database.open(str(ws.db_path))
    try:
        by_name = {im.name: im.image_id for im in db.read_all_images()}
        descs = []
        for fi in order:
            d = np.asarray(db.read_descriptors(by_name[ws.names[int(fi)]]).data, np.float32)
            d = d / np.maximum(d.sum(1, keepdims=True), 1e-12)
            descs.append(np.sqrt(d))
    finally:
        db.close()
    vlad = VLADDescriptor(num_clusters=32, seed=seed)
    return vlad.fit_describe_features(descs)


def map_photos(frames: Sequence[Frame], source, settings: SfMSettings, work: Path,
               threads: Optional[int] = None, progress=None, seed: int = 0) -> SparseModel:
    """Register every photo of ``frames`` with COLMAP into one model, refined by :func:`adjust_model`.

    ``source``: the run's :class:`~colmap_vggtgs.io.FrameSource`; ``work``: an empty folder
    (the workspace stays there: database, images, logs). ``progress(done, total)``: called
    after each of the five steps. Raises :class:`InputError` when fewer than
    ``settings.min_registered`` of the photos register in one model.
    """
    import pycolmap

    settings.validate()
    threads = int(threads or cpu_threads())
    adjust_settings = AdjustSettings.from_settings(settings, threads=threads)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    order = [int(f.index) for f in frames]
    seconds: dict[str, float] = {}
    tic = time.perf_counter()

    def step(name: str, k: int) -> None:
        seconds[name] = round(time.perf_counter() - tic - sum(seconds.values()), 2)
        if progress is not None:
            progress(k, 5)

    ws = make_workspace(work, frames, source, settings.max_image_size, threads=threads)
    with colmap_output_to(work / "colmap.log"):
        init_database(ws, order, model=settings.camera_model)
        extract_features(ws, order, settings.max_features, threads)
        step("features", 1)
        desc = _global_descriptors(ws, order, seed) if len(order) > settings.exhaustive_up_to else None
        pos_pairs = photo_pairs(len(order), settings, desc)
        match_pairs(ws, [(order[a], order[b]) for a, b in pos_pairs], threads)
        step("matching", 2)
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = threads
        options.random_seed = options.mapper.random_seed = options.triangulation.random_seed = int(seed)
        options.multiple_models = True
        options.ba_refine_principal_point = False  # estimated once, in the final adjustment
        sparse = work / "sparse"
        sparse.mkdir(exist_ok=True)
        try:
            models = pycolmap.incremental_mapping(ws.db_path, ws.image_dir, sparse, options=options)
        except Exception as e:  # pycolmap raises a plain RuntimeError when nothing registers
            raise FrontendError(f"COLMAP could not map the photos: {e}") from e
        step("mapping", 3)
        if not models:  # the photos' fault, not the software's: a bad input (exit code 2)
            raise InputError(f"COLMAP registered none of the {len(order)} photos: too little overlap, "
                             "parallax or texture between them")
        ranked = sorted(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True)
        rec = ranked[0]
        others = [int(r.num_reg_images()) for r in ranked[1:]]
        n_reg = int(rec.num_reg_images())
        if n_reg < max(2, settings.min_registered * len(order)):
            raise InputError(f"COLMAP registered only {n_reg} of {len(order)} photos in one model "
                             f"(other models: {others or 'none'}): the photos overlap too little")

        tri_dir = work / "triangulated"
        tri_dir.mkdir(exist_ok=True)
        tri_options = pycolmap.IncrementalPipelineOptions()
        tri_options.num_threads = threads
        tri_options.random_seed = tri_options.triangulation.random_seed = int(seed)

        def retriangulate(r):
            sync_database_cameras(ws, r)
            return pycolmap.triangulate_points(r, ws.db_path, ws.image_dir, tri_dir, clear_points=False,
                                               options=tri_options)

        rec, adjust = adjust_model(rec, adjust_settings, retriangulate=retriangulate)
        rec.extract_colors_for_all_images(str(ws.image_dir))
        step("adjustment", 4)
    frame_of = ws.frame_of
    model = SparseModel.from_reconstruction(rec, frame_of, ws.size)
    unregistered = sorted(set(order) - set(model.registered))
    model.report = {
        "photos": len(order), "registered": len(model.registered), "unregistered": unregistered,
        "other_models": others, "pairs": len(pos_pairs),
        "matching": "exhaustive" if desc is None else "retrieval", "image_size": list(ws.size),
        "adjustment": adjust.to_dict(), "seconds": seconds,
    }
    step("model", 5)
    log.info("photo SfM: %d of %d photos registered (%s matching, %d pairs), %d points, reprojection error "
             "%.2f px, camera %s in %.1f s", len(model.registered), len(order), model.report["matching"],
             len(pos_pairs), rec.num_points3D(), rec.compute_mean_reprojection_error(),
             np.round(adjust.camera_after, 2).tolist(), time.perf_counter() - tic)
    if unregistered:
        log.warning("photo SfM: %d photo(s) could not be registered: %s", len(unregistered),
                    ", ".join(frames[order.index(fi)].name for fi in unregistered[:10]))
    return model
