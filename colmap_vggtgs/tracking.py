"""Non-keyframe pose estimation against fixed Gaussian submaps.

Paper, "Other Implementation Details / Non-keyframe pose estimation": after mapping and the
Sim(3) pose graph, every non-keyframe is localised against the local submap with the latest
starting keyframe at or before it (not a merged map); with the Gaussians and calibration
fixed, its pose is optimised in SE(3) for ``TrackingSettings.iterations`` iterations.

Per frame: the pose is initialised in the submap frame by interpolating the two neighbouring
keyframes of that submap (SLERP on the rotation, linear on the camera centre, by timestamp;
a frame outside its submap's keyframes, as a failed window leaves them, interpolates the
sequence's neighbouring keyframes in the world frame instead),
then refined by Adam on a left-multiplicative twist (as ``PoseParameters``, with separate
rotation / translation step sizes and a coarse-to-fine pyramid) minimising the
photometric L1 between the rendered image and the exposure-compensated frame
exp(a) I + b (per-frame affine exposure, initialised from the previous keyframe), over pixels
the submap covers (alpha > ``min_alpha``) that are not near-black border. Frames of one
submap are optimised ``batch_size`` at a time in one render call. A frame whose loss ends
above its initial loss keeps the interpolated pose. Keyframes keep their BA poses.
With ``TrackingSettings.enabled`` off (``--preset accurate``: the global BA has moved the
keyframes away from the rigid submaps, and interpolating between them was the more accurate:
docs/experiments.md) every non-keyframe keeps its interpolated pose.
"""

from __future__ import annotations

import logging
import time
from bisect import bisect_left
from typing import Callable, Mapping, Optional, Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from .background import TimedWorker
from .camera import Camera
from .config import TrackingSettings
from .geometry import Sim3, se3_exp, se3_inverse
from .types import Frame, Gaussians, SubmapResult

log = logging.getLogger(__name__)


def keyframe_poses_from_submaps(submaps: Sequence[SubmapResult], world_from_submap: Sequence[Sim3],
                                earlier: bool = False) -> dict[int, np.ndarray]:
    """World ``cam_from_world`` [4, 4] of every keyframe (by input frame index).

    A keyframe in two submaps (the overlap keyframe) takes its pose from the later one, the
    submap whose first keyframe is the latest at or before it (the rule tracking uses too);
    with ``earlier``, from the earlier one (the trajectory files and the global BA).
    """
    out: dict[int, np.ndarray] = {}
    for sm, G in zip(submaps, world_from_submap):
        world = G.transform_cam_from_world(np.asarray(sm.cam_from_world, np.float64))
        for fi, T in zip(sm.frame_indices, world):
            if not (earlier and int(fi) in out):
                out[int(fi)] = T
    return out


def submap_for_frame(frame_index: int, submaps: Sequence[SubmapResult]) -> int:
    """Index of the submap a non-keyframe is tracked against: the one whose first keyframe is
    the latest at or before ``frame_index`` (submap 0 for frames before every keyframe).

    Exception, for frames in a gap (a failed window leaves successive submaps without a shared
    keyframe): a frame after that submap's last keyframe goes to the next submap when the next
    one's first keyframe is nearer in frames. The earlier submap does not cover them: they
    stayed near its last keyframe's pose (docs/experiments.md).
    """
    best = 0
    best_first = None
    for k, sm in enumerate(submaps):
        first = min(sm.frame_indices)
        if first <= frame_index and (best_first is None or first >= best_first):
            best, best_first = k, first
    last = max(submaps[best].frame_indices)
    if best_first is not None and frame_index > last:
        later = [(min(sm.frame_indices), k) for k, sm in enumerate(submaps) if min(sm.frame_indices) > frame_index]
        if later:
            nxt_first, nxt = min(later)
            if nxt_first - frame_index < frame_index - last:
                return nxt
    return best


def interpolate_pose(T_a: np.ndarray, T_b: np.ndarray, alpha: float) -> np.ndarray:
    """cam_from_world between two poses: SLERP on the rotation, linear on the camera centre.

    ``alpha`` = 0 gives T_a, 1 gives T_b (values outside [0, 1] extrapolate linearly)."""
    Ra, Rb = T_a[:3, :3], T_b[:3, :3]
    ca, cb = -Ra.T @ T_a[:3, 3], -Rb.T @ T_b[:3, 3]
    a = float(np.clip(alpha, 0.0, 1.0))
    rots = Rotation.from_matrix(np.stack([Ra.T, Rb.T]))  # world_from_cam rotations
    R_wc = Slerp([0.0, 1.0], rots)([a]).as_matrix()[0]
    c = (1 - alpha) * ca + alpha * cb
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ c
    return T


def _photometric_mask(target: torch.Tensor, alpha: torch.Tensor, settings: TrackingSettings) -> torch.Tensor:
    not_black = (target > settings.black_threshold).any(-1)
    return not_black & (alpha > settings.min_alpha)


def refine_poses(gaussians: Gaussians, camera: Camera, images: torch.Tensor, cam_from_submap: torch.Tensor,
                 settings: TrackingSettings, exposure: Optional[torch.Tensor] = None,
                 sh_degree: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Refine C camera poses against fixed Gaussians (one render call per iteration).

    ``gaussians``: the submap's Gaussians (submap frame, on the working device);
    ``camera``: its calibration at the images' size; ``images`` [C, H, W, 3] float in [0, 1];
    ``cam_from_submap`` [C, 4, 4] initial poses; ``exposure`` [C, 2] initial (a, b).
    Returns (refined cam_from_submap [C, 4, 4], exposure [C, 2], initial loss [C], final loss [C]),
    losses at full resolution. Frames whose loss did not decrease keep their initial pose.

    The pose is T = se3_exp(xi) T0 with xi = (v, w) (the left-multiplicative increment of
    ``PoseParameters``), held as its own parameter so that rotation (``lr_pose``, rad) and
    translation (``lr_translation`` times the median rendered depth) get separate Adam steps.
    The iterations are split over ``pyramid_levels`` resolutions (coarse to fine, factor 2).
    """
    import torch.nn.functional as F

    from .render import render

    dev = gaussians.means.device
    dtype = gaussians.means.dtype
    C, H, W = images.shape[:3]
    if (W, H) != (camera.width, camera.height):
        raise ValueError(f"images are {W}x{H} but the submap camera is {camera.width}x{camera.height}")
    g = gaussians.detach()
    target_full = images.to(device=dev, dtype=dtype)
    T0 = cam_from_submap.to(device=dev, dtype=torch.float64)
    expo_init = torch.zeros(C, 2, dtype=dtype, device=dev) if exposure is None else exposure.to(dev, dtype)
    expo = torch.nn.Parameter(expo_init.clone())

    levels = []  # (factor, width, height, calib, target)
    for lv in range(max(int(settings.pyramid_levels), 1) - 1, -1, -1):
        f = 2 ** lv
        w, h = W // f, H // f
        if lv and (w < 16 or h < 12):
            continue
        cam = camera if f == 1 else camera.scaled(w, h)
        tgt = target_full if f == 1 else F.avg_pool2d(
            target_full[:, : h * f, : w * f].permute(0, 3, 1, 2), f).permute(0, 2, 3, 1)
        levels.append((w, h, torch.as_tensor(cam.params(), dtype=dtype, device=dev), tgt))

    def losses(T, level, with_depth=False):
        w, h, calib, target = level
        out = render(g, T.to(dtype), calib, w, h, sh_degree=sh_degree, backend=settings.render_backend)
        tgt = torch.exp(expo[:, 0])[:, None, None, None] * target + expo[:, 1][:, None, None, None]
        mask = _photometric_mask(target, out.alpha.detach(), settings).to(dtype)
        l1 = ((out.rgb - tgt).abs().mean(-1) * mask).sum((1, 2)) / mask.sum((1, 2)).clamp_min(1.0)
        if with_depth:
            d = out.depth.detach()[out.alpha.detach() > settings.min_alpha]
            return l1, (float(d.median()) if d.numel() else 1.0)
        return l1

    with torch.no_grad():
        loss0, med_depth = losses(T0, levels[-1], with_depth=True)
    lr_t = settings.lr_translation * med_depth
    step = torch.tensor([lr_t] * 3 + [settings.lr_pose] * 3, dtype=torch.float64, device=dev)
    # Adam with unit lr on xi / step: per-coordinate steps of about step (rad, submap units)
    z = torch.nn.Parameter(torch.zeros(C, 6, dtype=torch.float64, device=dev))
    groups = [{"params": [z], "lr": 1.0}]
    if settings.optimize_exposure:
        groups.append({"params": [expo], "lr": settings.lr_exposure})
    opt = torch.optim.Adam(groups)
    n_it = max(int(settings.iterations), 0)
    gamma = settings.lr_final_factor ** (1.0 / max(n_it, 1))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
    pose = lambda: se3_exp(z * step) @ T0  # noqa: E731
    per_level = [n_it // len(levels)] * len(levels)
    per_level[-1] += n_it - sum(per_level)
    for level, n in zip(levels, per_level):
        if n <= 0:
            continue
        if settings.optimizer == "lbfgs":
            # quasi-Newton on the scaled twist (+ exposure): follows the rotation/translation
            # valley far better than Adam; n counts function evaluations
            params = [z] + ([expo] if settings.optimize_exposure else [])
            lb = torch.optim.LBFGS(params, lr=1.0, max_iter=n, max_eval=n, history_size=20,
                                   tolerance_grad=1e-12, tolerance_change=1e-14, line_search_fn="strong_wolfe")

            def closure(level=level):
                lb.zero_grad(set_to_none=True)
                loss = losses(pose(), level).sum()
                loss.backward()
                return loss

            lb.step(closure)
            continue
        for _ in range(n):
            opt.zero_grad(set_to_none=True)
            losses(pose(), level).sum().backward()
            opt.step()
            sched.step()
    with torch.no_grad():
        T = pose()
        loss1 = losses(T, levels[-1])
        bad = ~(loss1 <= loss0)
        T = torch.where(bad[:, None, None], T0, T)
        e = torch.where(bad[:, None], expo_init, expo.detach())
    return T.detach(), e.detach(), loss0.detach(), loss1.detach()


def interior_frames(submap: SubmapResult) -> list[int]:
    """The non-keyframes strictly between ``submap``'s first and last keyframe, in order.

    Whatever the other submaps are, :func:`submap_for_frame` gives them this submap, and their
    initial pose interpolates two of its own keyframes: their tracking depends on this submap
    alone, not on the alignment (:class:`InteriorTracker` runs it while later windows are
    still being mapped)."""
    own = {int(i) for i in submap.frame_indices}
    return [f for f in range(min(own) + 1, max(own)) if f not in own]


def _initial_pose(frame: Frame, sm: SubmapResult, ts: Mapping[int, float]):
    """(pose in the submap frame, exposure, whether it interpolates two keyframes of ``sm``)."""
    order = np.argsort(sm.frame_indices)
    kfi = np.asarray(sm.frame_indices)[order]
    prev = np.nonzero(kfi <= frame.index)[0]
    nxt = np.nonzero(kfi > frame.index)[0]
    if len(prev) and len(nxt):
        a, b = order[prev[-1]], order[nxt[0]]
        alpha = _fraction(frame, int(sm.frame_indices[a]), int(sm.frame_indices[b]), ts)
        return interpolate_pose(sm.cam_from_world[a], sm.cam_from_world[b], alpha), \
            np.asarray(sm.exposure[a], np.float64), True
    a = order[prev[-1]] if len(prev) else order[nxt[0]]
    return np.asarray(sm.cam_from_world[a], np.float64), np.asarray(sm.exposure[a], np.float64), False


def _refine_group(frames: Sequence[Frame], load_image, sm: SubmapResult, g, items, settings: TrackingSettings,
                  on_chunk: Optional[Callable[[int], None]] = None) -> dict[int, tuple]:
    """Refined poses (submap frame) of ``items`` [(position in frames, initial T, exposure)],
    ``settings.batch_size`` at a time in order: {position: (T_sub, loss before, loss after)}
    (losses NaN when refinement is off)."""
    out: dict[int, tuple] = {}
    for s in range(0, len(items), max(settings.batch_size, 1)):
        chunk = items[s:s + settings.batch_size]
        T_init = np.stack([c[1] for c in chunk])
        if settings.enabled:
            imgs = np.stack([_load(load_image, frames[c[0]], sm.camera) for c in chunk])
            expo = torch.as_tensor(np.stack([c[2] for c in chunk]))
            T_ref, _, l0, l1 = refine_poses(g, sm.camera, torch.as_tensor(imgs), torch.as_tensor(T_init),
                                            settings, expo)
            T_sub, l0, l1 = T_ref.cpu().numpy().astype(np.float64), l0.cpu().numpy(), l1.cpu().numpy()
        else:
            T_sub, l0, l1 = T_init, np.full(len(chunk), np.nan), np.full(len(chunk), np.nan)
        for j, c in enumerate(chunk):
            out[c[0]] = (T_sub[j], float(l0[j]), float(l1[j]))
        if on_chunk is not None:
            on_chunk(len(chunk))
    return out


def track_interior(frames: Sequence[Frame], load_image: Callable[[Frame], np.ndarray], submap: SubmapResult,
                   settings: TrackingSettings, device: torch.device | str = "cpu") -> dict[int, tuple]:
    """The :func:`interior_frames` of ``submap`` tracked as :func:`track_frames` tracks them:
    {frame position: (cam_from_submap [4, 4], loss before, loss after)}."""
    ts = {f.index: f.timestamp for f in frames}
    items = []
    for f in interior_frames(submap):
        T, e, _ = _initial_pose(frames[f], submap, ts)
        items.append((f, T, e))
    if not items:
        return {}
    g = submap.gaussians.to(device) if settings.enabled else None
    return _refine_group(frames, load_image, submap, g, items, settings)


def track_frames(frames: Sequence[Frame], load_image: Callable[[Frame], np.ndarray],
                 keyframe_poses_world: Optional[Mapping[int, np.ndarray]], submaps: Sequence[SubmapResult],
                 world_from_submap: Sequence[Sim3], settings: TrackingSettings,
                 device: torch.device | str = "cpu", progress: Optional[Callable[[int, int], None]] = None,
                 interior: Optional[Mapping[int, Mapping[int, tuple]]] = None) -> np.ndarray:
    """World poses of every input frame.

    ``frames``: all N input frames (``Frame.index`` = position); ``load_image(frame)`` returns
    [H, W, 3] float32 RGB in [0, 1] (resized to the submap's working resolution if needed);
    ``keyframe_poses_world``: {frame index: [4, 4] world cam_from_world} of the keyframes
    (None: :func:`keyframe_poses_from_submaps`); ``submaps`` with their optimised
    ``world_from_submap`` (x_world = s R x_submap + t).
    ``interior``: {submap index: :func:`track_interior` result} computed earlier (the same
    poses, not computed again).
    Returns cam_from_world [N, 4, 4] float64 in the world frame (rigid; world units).
    With ``settings.enabled`` False the interpolated poses are returned unrefined.

    A submap's interior frames (:func:`interior_frames`) are batched apart from its others,
    so that their result does not depend on the rest of the sequence.
    """
    if len(submaps) != len(world_from_submap):
        raise ValueError(f"{len(submaps)} submaps but {len(world_from_submap)} world_from_submap transforms")
    if not submaps:
        raise ValueError("track_frames needs at least one submap")
    kf_world = dict(keyframe_poses_world) if keyframe_poses_world is not None else \
        keyframe_poses_from_submaps(submaps, world_from_submap)
    N = len(frames)
    out = np.zeros((N, 4, 4))
    todo: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {}  # submap -> (pos, init T_sub, expo)
    ts = {f.index: f.timestamp for f in frames}
    kf_sorted = sorted(kf_world)
    for pos, fr in enumerate(frames):
        if fr.index in kf_world:
            out[pos] = kf_world[fr.index]
            continue
        k = submap_for_frame(fr.index, submaps)
        T, e, inside = _initial_pose(fr, submaps[k], ts)
        if not inside:
            T_gap = _gap_init(fr, kf_sorted, kf_world, ts, world_from_submap[k])
            if T_gap is not None:
                T = T_gap
        todo.setdefault(k, []).append((pos, T, e))
    n_total = sum(len(v) for v in todo.values())
    done = [0]
    t0 = time.time()
    refined: dict[int, tuple] = {}

    def advance(n: int) -> None:
        done[0] += n
        if progress is not None:
            progress(done[0], n_total)

    reused = 0
    for k, items in sorted(todo.items()):
        sm = submaps[k]
        inner = set(interior_frames(sm))
        groups = [[c for c in items if frames[c[0]].index in inner],
                  [c for c in items if frames[c[0]].index not in inner]]
        given = (interior or {}).get(int(sm.index))
        if given is not None and groups[0] and all(c[0] in given for c in groups[0]):
            refined.update({c[0]: given[c[0]] for c in groups[0]})
            reused += len(groups[0])
            advance(len(groups[0]))
            groups[0] = []
        if not any(groups):
            continue
        g = sm.gaussians.to(device) if settings.enabled else None
        for group in groups:
            refined.update(_refine_group(frames, load_image, sm, g, group, settings, advance))
    for k, items in todo.items():  # into the world frame, a submap at a time
        pos = [c[0] for c in items]
        out[pos] = world_from_submap[k].transform_cam_from_world(np.stack([refined[p][0] for p in pos]))
    if settings.enabled and refined:
        l0 = np.array([v[1] for v in refined.values()])
        l1 = np.array([v[2] for v in refined.values()])
        ahead = f" ({reused} of them ahead, while the submaps were mapped)" if reused else ""
        log.info("tracked %d non-keyframes in %.1f s%s: photometric L1 %.4f -> %.4f (median)", n_total,
                 time.time() - t0, ahead, float(np.median(l0)), float(np.median(l1)))
    elif not settings.enabled and n_total:
        log.info("%d non-keyframes interpolated between their keyframes (tracking.enabled is off)", n_total)
    return out


def follow_keyframes(frames: Sequence[Frame], cam_from_world: np.ndarray, submaps: Sequence[SubmapResult],
                     world_from_submap: Sequence[Sim3], keyframe_poses: Mapping[int, np.ndarray]) -> np.ndarray:
    """Every frame's world pose after the keyframes moved on their own (the global BA's
    adjusted ``keyframe_poses``, {frame index: cam_from_world}), each submap no longer rigid.

    ``cam_from_world`` [N, 4, 4]: the poses as tracked, through ``world_from_submap``. A
    keyframe in ``keyframe_poses`` takes that pose. Any other frame keeps its pose relative to
    the keyframes of the submap it was tracked in (:func:`submap_for_frame`): to the last one at
    or before it and the first one after it, the two results interpolated by time (one side
    alone at a submap's ends); the relative pose is the submap's, so it moves with them as
    ORB-SLAM's frames move with their reference keyframe. A frame outside the span of its
    submap's adjusted keyframes (a failed window's frames, or a window whose last keyframes were
    dropped) takes as the other side the sequence's adjusted keyframe on that side, through that
    keyframe's own submap (the earliest that holds it), so a gap blends the corrections of both
    its ends. An adjusted frame that no submap holds (a failed window's keyframe, registered by
    the global BA) is a side too where it is nearer, through its own tracked pose. A frame whose
    submap has no adjusted keyframe keeps its pose.
    """
    out = np.array(cam_from_world, np.float64, copy=True)
    if not keyframe_poses:
        return out
    ts = {f.index: f.timestamp for f in frames}
    # each submap's keyframes as posed through world_from_submap, inverted once
    inv_rigid = [se3_inverse(G.transform_cam_from_world(np.asarray(sm.cam_from_world, np.float64)))
                 for sm, G in zip(submaps, world_from_submap)]
    own = [sorted((int(fi), j) for j, fi in enumerate(sm.frame_indices) if int(fi) in keyframe_poses)
           for sm in submaps]
    # an adjusted frame -> its inverted pose as tracked: through the earliest submap holding it,
    # or its own tracked pose where no submap holds it
    ref: dict[int, np.ndarray] = {}
    for k in sorted(range(len(submaps)), key=lambda k: int(submaps[k].index)):
        for fi, j in own[k]:
            ref.setdefault(fi, inv_rigid[k][j])
    held = sorted(ref)
    pos_of = {fr.index: pos for pos, fr in enumerate(frames)}
    loose = sorted(fi for fi in keyframe_poses if fi not in ref and fi in pos_of)
    for fi in loose:
        ref[fi] = se3_inverse(np.asarray(cam_from_world[pos_of[fi]], np.float64))
    own_idx = [[fi for fi, _ in o] for o in own]
    for pos, fr in enumerate(frames):
        if fr.index in keyframe_poses:
            out[pos] = keyframe_poses[fr.index]
            continue
        k = submap_for_frame(fr.index, submaps)
        if not own[k]:
            continue
        idx = own_idx[k]
        j = int(np.searchsorted(idx, fr.index, side="right"))
        sides = [(fi, inv_rigid[k][local]) for fi, local in (own[k][m] for m in (j - 1, j) if 0 <= m < len(idx))]
        # outside the span of the submap's adjusted keyframes: the sequence's neighbour on that side
        nxt = int(np.searchsorted(held, fr.index, side="right"))
        if j == len(idx) and nxt < len(held):
            sides.append((held[nxt], ref[held[nxt]]))
        elif j == 0 and nxt > 0:
            sides.insert(0, (held[nxt - 1], ref[held[nxt - 1]]))
        if loose:  # a nearer adjusted frame outside every submap takes that side's place
            m = int(np.searchsorted(loose, fr.index, side="right"))
            before = [sd for sd in sides if sd[0] < fr.index]
            after = [sd for sd in sides if sd[0] > fr.index]
            if m > 0 and (not before or loose[m - 1] > before[0][0]):
                before = [(loose[m - 1], ref[loose[m - 1]])]
            if m < len(loose) and (not after or loose[m] < after[0][0]):
                after = [(loose[m], ref[loose[m]])]
            sides = before + after
        moved = [out[pos] @ inv @ keyframe_poses[fi] for fi, inv in sides]
        if len(moved) == 1:
            out[pos] = moved[0]
        else:
            out[pos] = interpolate_pose(moved[0], moved[1], _fraction(fr, sides[0][0], sides[1][0], ts))
    return out


class InteriorTracker:
    """:func:`track_interior` of each finished submap on a background thread, while the other
    windows are still being mapped (a GPU run: this process is otherwise only waiting for its
    bundle adjustment workers). :meth:`results` is the ``interior`` argument of
    :func:`track_frames`; a submap whose tracking failed is left out (tracked again there)."""

    def __init__(self, frames: Sequence[Frame], load_image: Callable[[Frame], np.ndarray],
                 settings: TrackingSettings, device: torch.device | str) -> None:
        self._args = (list(frames), load_image)
        self.settings, self.device = settings, device
        self._worker = TimedWorker("colmap-vggtgs-track")
        self._futures: dict[int, object] = {}

    @property
    def busy_seconds(self) -> float:
        return self._worker.busy_seconds

    def add(self, submap: SubmapResult) -> None:
        if int(submap.index) not in self._futures:
            self._futures[int(submap.index)] = self._worker.submit(
                track_interior, *self._args, submap, self.settings, self.device)

    def results(self) -> dict[int, dict[int, tuple]]:
        out = {}
        for k, fut in self._futures.items():
            try:
                out[k] = fut.result()
            except Exception as e:  # noqa: BLE001 - tracked again in track_frames
                log.warning("tracking ahead of submap %d failed (%s); it is tracked after the alignment", k, e)
        return out

    def close(self) -> None:
        self._worker.close()


def _fraction(frame: Frame, ia: int, ib: int, ts: Mapping[int, float]) -> float:
    """Where ``frame`` lies between frames ``ia`` and ``ib`` (0 at ia, 1 at ib): by timestamp,
    by index when the timestamps do not tell."""
    ta, tb = ts.get(ia, ia), ts.get(ib, ib)
    alpha = (frame.timestamp - ta) / (tb - ta) if tb != ta else 0.5
    return alpha if np.isfinite(alpha) else (frame.index - ia) / max(ib - ia, 1)


def _gap_init(frame: Frame, kf_sorted: Sequence[int], kf_world: Mapping[int, np.ndarray],
              ts: Mapping[int, float], world_from_submap: Sim3) -> Optional[np.ndarray]:
    """Initial pose (submap frame) of a frame outside its submap's keyframe span that has
    keyframes on both sides in the sequence (a failed window's frames): the world poses of those
    two keyframes (``kf_sorted``: their indices, sorted), interpolated, brought into the
    submap. None when one side has none."""
    j = bisect_left(kf_sorted, frame.index)
    if j == 0 or j == len(kf_sorted):
        return None
    ia, ib = kf_sorted[j - 1], kf_sorted[j]
    T_world = interpolate_pose(kf_world[ia], kf_world[ib], _fraction(frame, ia, ib, ts))
    return world_from_submap.inverse().transform_cam_from_world(T_world)


def _load(load_image, frame: Frame, camera: Camera) -> np.ndarray:
    img = np.asarray(load_image(frame), dtype=np.float32)
    if img.shape[:2] != (camera.height, camera.width):
        import cv2

        img = cv2.resize(img, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return img
