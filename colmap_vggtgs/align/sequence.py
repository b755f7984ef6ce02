"""Global consistency: sequential GNA edges, verified loops, the Sim(3) pose graph.

Entry: :func:`align_sequence` turns the list of submaps into ``world_from_submap``
(one Sim(3) per submap, the first is the identity) and a report of every edge and
loop candidate for the run summary. :class:`AlignmentPrefetch` starts part of that work
(retrieval features, sequential GNA links) on a background thread while the bundle
adjustment of later windows still runs; the outcome is the same with or without it.
"""

from __future__ import annotations

import logging
from typing import Any, Callable, Optional

import numpy as np

from ..background import TimedWorker
from ..config import Settings
from ..errors import AlignmentError
from ..geometry import Sim3, se3_inverse
from ..types import SubmapResult
from .camera_tied import shared_frames
from .gna import GNAResult, align_consecutive
from .loops import colmap_bridge, verify_loop, vggt_bridge
from .pose_graph import Edge, chain_from_edges, optimize_pose_graph
from .retrieval import VLADDescriptor, find_loop_candidates

log = logging.getLogger(__name__)


class AlignmentPrefetch:
    """Alignment work done ahead, on one background thread, while the submap stage runs.

    The pipeline hands over each window's keyframe images as it loads them
    (:meth:`add_images`: their retrieval features are extracted) and the outcome of every
    window (:meth:`resolve`: its submap, or None when it failed). Once two successive
    successful windows are known, the GNA link between them starts. :func:`align_sequence`
    takes what is ready or running and computes the rest itself, so results do not depend on
    it (every piece is deterministic).
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._worker = TimedWorker("colmap-vggtgs-align")
        self._vlad = VLADDescriptor()  # only its feature parameters are used here
        self._features: dict = {}  # frame index -> Future of [N, 128] RootSIFT
        self._links: dict = {}  # (ref submap index, src submap index) -> Future of GNAResult
        self._resolved: dict[int, Optional[SubmapResult]] = {}  # window -> its submap or None
        self._window_frames: dict[int, list[int]] = {}  # window -> its prior's frames ([]: none)
        self._num_windows: Optional[int] = None
        self._vocabulary = None  # (frame indices, Future of their VLAD descriptors)
        self._submit = self._worker.submit

    @property
    def busy_seconds(self) -> float:
        """Time the background thread spent working."""
        return self._worker.busy_seconds

    def add_images(self, frame_indices, images) -> None:
        """Extract the retrieval features of these keyframes ([S, H, W, 3] working-size RGB)."""
        if not self.settings.loops.enabled:
            return
        for fi, im in zip(frame_indices, images):
            if int(fi) not in self._features:
                self._features[int(fi)] = self._submit(self._vlad.features, im)

    def expect(self, num_windows: int) -> None:
        """The run has ``num_windows`` windows (their priors are announced by :meth:`prior`)."""
        self._num_windows = int(num_windows)
        self._start_vocabulary()

    def prior(self, window: int, frame_indices) -> None:
        """Window ``window``'s prior holds these frames (its submap will, unless its BA fails).

        Once every window's frames are known, the retrieval vocabulary and descriptors of
        all of them are computed, before the last bundle adjustments end; the alignment uses
        them when its submaps hold exactly those frames."""
        self._window_frames.setdefault(int(window), [int(i) for i in frame_indices])
        self._start_vocabulary()

    def _start_vocabulary(self) -> None:
        if (self._vocabulary is not None or not self.settings.loops.enabled or self._num_windows is None
                or len(self._window_frames) < self._num_windows):
            return
        order = [i for w in sorted(self._window_frames) for i in self._window_frames[w]]
        futs = [self._features.get(i) for i in order]
        if not order or None in futs:
            return
        # the features were submitted earlier to this one-thread pool: they are done first
        self._vocabulary = (order, self._submit(lambda: VLADDescriptor().fit_describe_features(
            [f.result() for f in futs])))

    def descriptors(self, frame_indices):
        """The Future of the VLAD descriptors of exactly these frames (vocabulary fit on them),
        if they were started."""
        if self._vocabulary is None or self._vocabulary[0] != [int(i) for i in frame_indices]:
            return None
        return self._vocabulary[1]

    def resolve(self, window: int, submap: Optional[SubmapResult]) -> None:
        """Window ``window`` is done: ``submap`` is its result, or None if it has none.

        Windows may resolve in any order: the link between two successful windows starts once
        both are known and every window between them is known to have failed."""
        w = int(window)
        self._resolved[w] = submap
        self._window_frames.setdefault(w, [] if submap is None else [int(i) for i in submap.frame_indices])
        self._start_vocabulary()

        def neighbour(k: int, step: int) -> Optional[SubmapResult]:
            while k in self._resolved and self._resolved[k] is None:
                k += step
            return self._resolved.get(k)

        left, right = neighbour(w - 1, -1), neighbour(w + 1, 1)
        for a, b in ([(left, submap), (submap, right)] if submap is not None else [(left, right)]):
            if a is None or b is None or (a.index, b.index) in self._links or not _shares_keyframe(a, b):
                continue
            self._links[(a.index, b.index)] = self._submit(align_consecutive, a, b, self.settings.gna)

    def link(self, ref: SubmapResult, src: SubmapResult):
        """The Future of the GNA link ``ref <- src``, if it was started."""
        return self._links.pop((ref.index, src.index), None)

    def features(self, frame_index: int):
        """The Future of one keyframe's retrieval features, if they were started."""
        return self._features.get(int(frame_index))

    def close(self) -> None:
        self._worker.close()
        self._features.clear()
        self._links.clear()


def _shares_keyframe(a: SubmapResult, b: SubmapResult) -> bool:
    return bool(set(a.frame_indices) & set(b.frame_indices))


def align_sequence(submaps: list[SubmapResult], source, settings: Settings, device,
                   frontend_factory: Optional[Callable[[], Any]] = None,
                   prefetch: Optional[AlignmentPrefetch] = None) -> tuple[list[Sim3], dict]:
    """world_from_submap for every submap, plus a report dict.

    ``source``: the FrameSource (to load keyframe images for retrieval and bridges).
    ``frontend_factory``: returns the frontend used for VGGT loop bridges (None: the
    COLMAP-style bridge by feature matching and absolute pose).
    ``prefetch``: work already started for these submaps (same results, sooner).
    """
    n = len(submaps)
    report: dict[str, Any] = {"sequential": [], "loops": [], "breaks": []}
    edges: list[Edge] = []
    relative: list[Sim3] = []
    for k in range(1, n):
        ref, src = submaps[k - 1], submaps[k]
        entry: dict[str, Any] = {"ref": ref.index, "src": src.index}
        if not _shares_keyframe(ref, src):
            # A failed window, or an overlap keyframe the frontend could not register: link the
            # submaps through their nearest keyframes in time instead of breaking the trajectory.
            rel, how = bridge_gap(ref, src, source, settings.loops.gap_min_inliers)
            log.warning("submaps %d and %d share no keyframe (a failed window or an unregistered overlap "
                        "frame); linked %s", ref.index, src.index, how)
            report["breaks"].append({"ref": ref.index, "src": src.index, "link": how})
            entry.update(kind="gap", link=how)
        else:
            try:
                fut = prefetch.link(ref, src) if prefetch is not None else None
                g: GNAResult = fut.result() if fut is not None else align_consecutive(ref, src, settings.gna)
                rel = g.ref_from_src
                entry.update(kind="gna" if settings.gna.enabled else "camera_tied", **g.to_dict())
                support = g.inlier_fraction if g.improved else g.inlier_fraction_init
                if settings.gna.enabled and support < settings.gna.min_join_fraction:
                    bridged, how = feature_bridge(ref, src, source, settings.loops.gap_min_inliers)
                    why = (f"only {support:.1%} of the Gaussians found a counterpart "
                           f"(gna.min_join_fraction {settings.gna.min_join_fraction:.0%})")
                    if bridged is not None:
                        rel = bridged
                        log.warning("submaps %d -> %d: join not verified (%s); linked %s", ref.index, src.index,
                                    why, how)
                        report["breaks"].append({"ref": ref.index, "src": src.index, "link": how, "reason": why})
                        entry.update(kind="bridge", link=how, reason=why)
                    else:
                        log.warning("submaps %d -> %d: join not verified (%s) and no feature bridge holds "
                                    "(%s); kept", ref.index, src.index, why, how)
                        entry.update(unverified=why)
            except AlignmentError as e:
                log.warning("submaps %d -> %d: alignment failed (%s); identity link", ref.index, src.index, e)
                report["breaks"].append({"ref": ref.index, "src": src.index, "message": str(e)})
                rel = Sim3()
                entry.update(kind="break", message=str(e))
        relative.append(rel)
        edges.append(Edge(k - 1, k, rel, "sequential", 1.0))
        report["sequential"].append(entry)
    chain = chain_from_edges(n, edges)

    loop_edges = _loops(submaps, source, settings, chain, report, frontend_factory, prefetch)
    if loop_edges:
        world = optimize_pose_graph(chain, edges + loop_edges, settings.pose_graph)
        report["pose_graph"] = {"nodes": n, "edges": len(edges) + len(loop_edges), "optimized": True}
    else:
        world = chain
        report["pose_graph"] = {"nodes": n, "edges": len(edges), "optimized": False}
    report["loops_accepted"] = sum(1 for r in report["loops"] if r.get("accepted"))
    report["loops_rejected"] = sum(1 for r in report["loops"] if not r.get("accepted"))
    return world, report


def bridge_gap(ref: SubmapResult, src: SubmapResult, source, min_inliers: int = 20) -> tuple[Sim3, str]:
    """``ref_from_src`` for consecutive submaps without a shared keyframe, and how it was found.

    Uses ``ref``'s last keyframe and ``src``'s first (neighbours in time): first the feature
    bridge of loop closure (matches lifted with ``ref``'s rendered depth, PnP in ``src``'s frame,
    scale from ``src``'s depth; at least ``min_inliers`` PnP inliers); if that fails, pose
    continuity: ``src``'s first camera is put on ``ref``'s last camera, with the scale from the
    ratio of the two submaps' median rendered depths.
    """
    i_ref = int(np.argmax(ref.frame_indices))
    i_src = int(np.argmin(src.frame_indices))
    rel, why = feature_bridge(ref, src, source, min_inliers)
    if rel is not None:
        return rel, why
    T_r = np.asarray(ref.cam_from_world[i_ref], np.float64)
    T_s = np.asarray(src.cam_from_world[i_src], np.float64)
    # Scale from the whole submaps' rendered depth (median of the per-frame medians), not from
    # the two boundary frames, whose depth can be far off the rest (docs/experiments.md).
    d_r, d_s = _median_depth(ref), _median_depth(src)
    scale = d_r / d_s if d_r > 0 and d_s > 0 else 1.0
    R = T_r[:3, :3].T @ T_s[:3, :3]
    c_r = se3_inverse(T_r)[:3, 3]
    c_s = se3_inverse(T_s)[:3, 3]
    return Sim3(scale, R, c_r - scale * R @ c_s), f"by pose continuity (feature bridge failed: {why})"


def feature_bridge(ref: SubmapResult, src: SubmapResult, source,
                   min_inliers: int = 20) -> tuple[Optional[Sim3], str]:
    """``(ref_from_src, how)`` from the feature bridge of loop closure between ``ref``'s last
    keyframe and ``src``'s first (matches lifted with ``ref``'s rendered depth, PnP in ``src``'s
    frame, scale from ``src``'s depth; at least ``min_inliers`` PnP inliers), or ``(None, why not)``."""
    i_ref = int(np.argmax(ref.frame_indices))
    i_src = int(np.argmin(src.frame_indices))
    try:
        imgs = source.load_many([int(ref.frame_indices[i_ref]), int(src.frame_indices[i_src])])
        b = colmap_bridge(src, imgs[1], i_src, ref, imgs[0], i_ref, min_inliers=min_inliers)
        if b.ok:
            return b.matched_from_query, f"by feature matching (frames {ref.frame_indices[i_ref]} and " \
                                         f"{src.frame_indices[i_src]}, {b.num_inliers} PnP inliers)"
        return None, b.message
    except Exception as e:  # a best-effort link: never fatal
        return None, str(e)


def _median_depth(res: SubmapResult) -> float:
    """Median over a submap's frames of each frame's median rendered depth (0: none)."""
    meds = [float(np.median(d[d > 0])) for d in np.asarray(res.depth) if (d > 0).any()]
    return float(np.median(meds)) if meds else 0.0


def _describe(submaps, images_of: Callable[[int], np.ndarray], prefetch: Optional[AlignmentPrefetch]):
    """VLAD descriptors [sum of S_k, D] of every submap's keyframes, the vocabulary fit on them
    (from the prefetched features where there are)."""
    vlad = VLADDescriptor()
    feats = []
    for k, res in enumerate(submaps):
        futs = [prefetch.features(fi) if prefetch is not None else None for fi in res.frame_indices]
        ims = images_of(k) if None in futs else [None] * len(futs)  # read only what was not prefetched
        feats += [f.result() if f is not None else vlad.features(im) for f, im in zip(futs, ims)]
    return vlad.fit_describe_features(feats)


def _loops(submaps, source, settings: Settings, chain: list[Sim3], report: dict, frontend_factory,
           prefetch: Optional[AlignmentPrefetch] = None):
    """Retrieval, bridge and GNA verification for every submap; accepted edges."""
    if not settings.loops.enabled or len(submaps) < settings.loops.min_submap_gap + 1:
        return []
    loaded: dict[int, np.ndarray] = {}

    def images_of(k: int) -> np.ndarray:  # submap k's keyframe images, read when first needed
        if k not in loaded:
            loaded[k] = source.load_many(submaps[k].frame_indices)
        return loaded[k]

    try:
        ahead = prefetch.descriptors([i for res in submaps for i in res.frame_indices]) \
            if prefetch is not None else None
        all_desc = ahead.result() if ahead is not None else _describe(submaps, images_of, prefetch)
    except Exception as e:  # retrieval is best effort: no loops rather than no model
        log.warning("loop retrieval unavailable (%s); continuing without loop closure", e)
        return []
    desc, start = [], 0
    for res in submaps:
        desc.append(all_desc[start:start + len(res.frame_indices)])
        start += len(res.frame_indices)
    # The overlap keyframes duplicate the predecessor's last frames: never a query.
    exclude = [[b for _, b in shared_frames(submaps[k - 1], res)] if k > 0 else []
               for k, res in enumerate(submaps)]
    accepted = []
    for q in range(len(submaps)):
        cand = find_loop_candidates(desc, q, settings.loops, exclude_frames=exclude)
        if cand is None:
            continue
        query, matched = submaps[q], submaps[cand.matched_submap]
        front = frontend_factory() if frontend_factory is not None else None
        if front is not None and getattr(front, "name", "") == "vggt":
            frames = [source.frames[i] for i in query.frame_indices]
            bridge = vggt_bridge(front.infer, frames, images_of(q), query, cand.query_frame,
                                 source.frames[matched.frame_indices[cand.matched_frame]],
                                 images_of(cand.matched_submap)[cand.matched_frame], matched, cand.matched_frame)
        else:
            bridge = colmap_bridge(query, images_of(q)[cand.query_frame], cand.query_frame, matched,
                                   images_of(cand.matched_submap)[cand.matched_frame], cand.matched_frame)
        chain_mq = chain[cand.matched_submap].inverse() @ chain[q]
        res = verify_loop(cand, bridge, matched, query, chain_mq, settings.gna, settings.loops)
        report["loops"].append(res.to_dict())
        log.info("loop %d <-> %d: %s (%s)", q, cand.matched_submap, "accepted" if res.accepted else "rejected",
                 res.reason)
        if res.accepted:
            accepted.append(res.edge if res.edge is not None else
                            Edge(cand.matched_submap, q, bridge.matched_from_query, "loop", 1.0))
    return accepted
