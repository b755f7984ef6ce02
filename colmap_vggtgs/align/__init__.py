"""Global consistency: camera-tied initialisation, Gaussian-native alignment (GNA), loop
retrieval / bridging / verification, and the Sim(3) pose graph over ``world_from_submap``.

Typical wiring (see pipeline.py)::

    seq = align_consecutive(sub[k - 1], sub[k], settings.gna)            # ref_from_src
    edges.append(Edge(k - 1, k, seq.ref_from_src, "sequential"))
    cand = find_loop_candidates(descriptors, k, settings.loops)
    if cand:
        bridge = colmap_bridge(...) or vggt_bridge(frontend.infer, ...)   # matched_from_query
        chain = nodes[cand.matched_submap].inverse() @ nodes[k]
        loop = verify_loop(cand, bridge, sub[cand.matched_submap], sub[k], chain,
                           settings.gna, settings.loops)
        if loop.accepted:
            edges.append(loop.edge)
    nodes = optimize_pose_graph(chain_from_edges(len(sub), edges), edges, settings.pose_graph)
"""

from .gna import GNAResult, align_consecutive, gna_refine
from .camera_tied import camera_tied_from_views, camera_tied_init, depth_ratio_scale, find_shared_frames
from .loops import BridgeResult, LoopResult, colmap_bridge, verify_loop, vggt_bridge
from .pose_graph import Edge, chain_from_edges, global_gaussians, optimize_pose_graph, sim3_exp, sim3_log
from .retrieval import GlobalDescriptor, LoopCandidate, VLADDescriptor, find_loop_candidates

__all__ = [
    "GNAResult", "align_consecutive", "gna_refine", "camera_tied_from_views", "camera_tied_init",
    "depth_ratio_scale", "find_shared_frames", "BridgeResult", "LoopResult", "colmap_bridge", "verify_loop",
    "vggt_bridge", "Edge", "chain_from_edges", "global_gaussians", "optimize_pose_graph", "sim3_exp",
    "sim3_log", "GlobalDescriptor", "LoopCandidate", "VLADDescriptor", "find_loop_candidates",
]
