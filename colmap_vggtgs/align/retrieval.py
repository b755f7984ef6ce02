"""Loop retrieval: per-frame global descriptors and the closest-pair candidate search.

Paper, "Loop Closure with Gaussian-Native Verification": per-frame descriptors of each new
window are matched against all earlier submaps except the immediate predecessor; at most the
closest pair whose descriptor distance is below tau_r is kept.

The paper uses SALAD (L2-normalised descriptors compared by Euclidean distance, tau_r = 1.05).
The weights-free default here is VLAD over RootSIFT with a k-means vocabulary built on the
sequence's own keyframes (:class:`VLADDescriptor`); its descriptors are L2-normalised too, so
distances lie in [0, 2] (sqrt(2) = orthogonal) and are compared against the same tau_r,
which keeps near-identical revisits and rejects other scenes (docs/experiments.md); this
weights-free descriptor recalls fewer loops than SALAD would.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from ..config import LoopSettings
from ..errors import AlignmentError

log = logging.getLogger(__name__)


@runtime_checkable
class GlobalDescriptor(Protocol):
    """Per-frame global image descriptors (L2-normalised rows)."""

    name: str

    def describe(self, images: np.ndarray) -> np.ndarray:
        """``images``: [S, H, W, 3] float32 RGB in [0, 1]. Returns [S, D] float32, unit rows."""
        ...


def _gray_u8(image: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def root_sift(image: np.ndarray, max_features: int = 1000, upscale_below: int = 320):
    """RootSIFT keypoints and descriptors of one RGB image [H, W, 3] (float in [0, 1] or uint8).

    Images narrower than ``upscale_below`` px are upsampled x2 first (SIFT finds too few
    features on 160x120 frames otherwise); keypoints are returned in the input's pixels
    (OpenCV convention). Returns (keypoints [N, 2] float64, descriptors [N, 128] float32).
    """
    import cv2

    g = _gray_u8(image)
    f = 1.0
    if g.shape[1] < upscale_below:
        f = 2.0
        g = cv2.resize(g, None, fx=f, fy=f, interpolation=cv2.INTER_LINEAR)
    sift = cv2.SIFT_create(nfeatures=max_features)
    kps, desc = sift.detectAndCompute(g, None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    desc = desc / np.maximum(desc.sum(1, keepdims=True), 1e-12)
    desc = np.sqrt(desc).astype(np.float32)
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    # cv2 keypoints use the pixel-centre-at-integer convention; undo the upsampling about it
    pts = (pts + 0.5) / f - 0.5
    return pts, desc


class VLADDescriptor:
    """VLAD over RootSIFT with a vocabulary fit on the sequence (weights-free default).

    ``fit(images)`` builds ``num_clusters`` k-means words from the keyframes' descriptors;
    ``describe`` returns intra-normalised, power-normalised, L2-normalised VLAD vectors
    [S, num_clusters * 128].
    """

    name = "vlad-rootsift"

    def __init__(self, num_clusters: int = 16, max_features: int = 1000, max_training: int = 60000,
                 seed: int = 0):
        self.num_clusters = int(num_clusters)
        self.max_features = int(max_features)
        self.max_training = int(max_training)
        self.seed = int(seed)
        self.centers: Optional[np.ndarray] = None  # [K, 128]

    def fit(self, images: np.ndarray | Sequence[np.ndarray]) -> "VLADDescriptor":
        """Build the vocabulary from [S, H, W, 3] images (the sequence's keyframes)."""
        self._fit_descs([root_sift(im, self.max_features)[1] for im in images])
        return self

    def fit_describe(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """``fit`` then ``describe`` the same images, extracting SIFT once. Returns [S, D]."""
        return self.fit_describe_features([self.features(im) for im in images])

    def features(self, image: np.ndarray) -> np.ndarray:
        """The RootSIFT descriptors [N, 128] of one image, as ``fit`` and ``describe`` use them
        (for callers that extract them ahead of time, e.g. while the bundle adjustment runs)."""
        return root_sift(image, self.max_features)[1]

    def fit_describe_features(self, descs: Sequence[np.ndarray]) -> np.ndarray:
        """``fit_describe`` from per-image :meth:`features`. Returns [S, D]."""
        descs = list(descs)
        self._fit_descs(descs)
        return np.stack([self._vlad(d) for d in descs], 0)

    def _fit_descs(self, descs: list[np.ndarray]) -> None:
        import cv2

        X = np.concatenate([d for d in descs if len(d)], 0) if any(len(d) for d in descs) else np.zeros((0, 128))
        if len(X) < self.num_clusters:
            raise AlignmentError(f"VLAD vocabulary needs at least {self.num_clusters} SIFT features, "
                                 f"found {len(X)} in {len(descs)} images")
        rng = np.random.default_rng(self.seed)
        if len(X) > self.max_training:
            X = X[rng.choice(len(X), self.max_training, replace=False)]
        cv2.setRNGSeed(self.seed)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
        _, _, centers = cv2.kmeans(X.astype(np.float32), self.num_clusters, None, crit, 2, cv2.KMEANS_PP_CENTERS)
        self.centers = centers.astype(np.float32)
        log.info("VLAD vocabulary: %d words from %d RootSIFT descriptors of %d images",
                 self.num_clusters, len(X), len(descs))

    def _vlad(self, desc: np.ndarray) -> np.ndarray:
        K, D = self.centers.shape
        v = np.zeros((K, D), np.float64)
        if len(desc):
            d2 = ((desc[:, None, :] - self.centers[None]) ** 2).sum(-1)
            a = d2.argmin(1)
            np.add.at(v, a, desc - self.centers[a])
        v = np.sign(v) * np.sqrt(np.abs(v))  # power normalisation (burstiness)
        n = np.linalg.norm(v, axis=1, keepdims=True)
        v = np.where(n > 0, v / np.maximum(n, 1e-12), 0.0)  # intra-normalisation
        v = v.ravel()
        return (v / max(np.linalg.norm(v), 1e-12)).astype(np.float32)

    def describe(self, images: np.ndarray) -> np.ndarray:
        if self.centers is None:
            raise AlignmentError("VLADDescriptor.describe called before fit(); build the vocabulary "
                                 "on the sequence's keyframes first")
        return np.stack([self._vlad(root_sift(im, self.max_features)[1]) for im in images], 0)


@dataclass
class LoopCandidate:
    """The closest descriptor pair between a query submap and an earlier, non-adjacent one."""

    query_submap: int
    query_frame: int  # local index in the query submap
    matched_submap: int
    matched_frame: int  # local index in the matched submap
    distance: float  # descriptor distance (compare with tau_r)


def descriptor_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[Sa, Sb] Euclidean distances between rows of a [Sa, D] and b [Sb, D]."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T
    return np.sqrt(np.maximum(d2, 0.0))


def find_loop_candidates(descriptors: Sequence[np.ndarray], query: int, settings: LoopSettings,
                         exclude_frames: Optional[Sequence[Sequence[int]]] = None) -> Optional[LoopCandidate]:
    """At most one loop candidate for submap ``query``.

    ``descriptors``: per submap [S_k, D] descriptors (index = submap number; later entries are
    ignored). Submaps ``query - min_submap_gap + 1 .. query`` are excluded (the immediate
    predecessor with the default gap 2). ``exclude_frames``: optional per-submap local frame
    indices never to use (e.g. the overlap keyframe, which duplicates the predecessor's).
    Returns the closest pair if its distance is below ``settings.tau_r``, else None.
    """
    if not settings.enabled:
        return None
    if not 0 <= query < len(descriptors):
        raise AlignmentError(f"query submap {query} out of range (have {len(descriptors)} descriptor sets)")
    q = np.asarray(descriptors[query])
    if len(q) == 0:
        return None
    qmask = np.ones(len(q), bool)
    if exclude_frames is not None and exclude_frames[query]:
        qmask[list(exclude_frames[query])] = False
    best: Optional[LoopCandidate] = None
    for m in range(0, query - settings.min_submap_gap + 1):
        d = np.asarray(descriptors[m])
        if len(d) == 0:
            continue
        D = descriptor_distances(q, d)
        D[~qmask] = np.inf
        if exclude_frames is not None and exclude_frames[m]:
            D[:, list(exclude_frames[m])] = np.inf
        k = int(np.argmin(D))
        qi, mi = divmod(k, D.shape[1])
        if np.isfinite(D[qi, mi]) and (best is None or D[qi, mi] < best.distance):
            best = LoopCandidate(query, qi, m, mi, float(D[qi, mi]))
    if best is not None and best.distance < settings.tau_r:
        log.info("loop candidate: submap %d frame %d <-> submap %d frame %d (distance %.3f)",
                 best.query_submap, best.query_frame, best.matched_submap, best.matched_frame, best.distance)
        return best
    if best is not None:
        log.debug("no loop for submap %d: closest distance %.3f >= tau_r %.3f", query, best.distance,
                  settings.tau_r)
    return None
