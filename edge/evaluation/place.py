"""Place recognition against a keyframe set: ORB bag of words with a k-means vocabulary (DBoW2-like, flat).

The vocabulary is built by the project: ORB descriptors (256 bits) from sample frames are
clustered with k-means on their bits, and each centre is binarised back to a 256-bit word, so
assigning a descriptor to its word is a Hamming nearest-neighbour search, as in DBoW2. Images are
TF-IDF-weighted, L2-normalised word histograms compared by cosine similarity. DBoW2 uses a tree
of such vocabularies and an L1 score; a flat vocabulary of a few hundred words is plenty for the
few hundred keyframes of one recording.

Two labels say whether a retrieved keyframe recognised the query's place. ``time`` (no ground
truth needed): the keyframes bracketing the query in time. ``verified`` (relocalisation, as a
V-SLAM closes a loop): the keyframe's ORB matches with the query fit one epipolar geometry with
at least ``min_inliers`` RANSAC inliers (:class:`GeometricCheck`), whenever it was taken.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["OrbVocabulary", "GeometricCheck", "retrieval_hits", "retrieval_accuracy"]


def _orb_features(orb, image_bgr: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(keypoint positions (n, 2) float32, descriptors (n, 32) uint8) at ``width`` pixels wide at most."""
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    if gray.shape[1] > width:
        gray = cv2.resize(gray, (width, int(round(gray.shape[0] * width / gray.shape[1]))),
                          interpolation=cv2.INTER_AREA)
    kps, des = orb.detectAndCompute(gray, None)
    if des is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    return np.float32([k.pt for k in kps]).reshape(-1, 2), des


class OrbVocabulary:
    def __init__(self, words: int = 256, features: int = 500, width: int = 640, seed: int = 0):
        self.k = words
        self.width = width
        self.seed = seed
        self._orb = cv2.ORB_create(nfeatures=features)
        self.centres: np.ndarray | None = None  # (k, 32) uint8, binarised
        self.idf: np.ndarray | None = None
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def features(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(keypoint positions, descriptors): what :meth:`vector` and :class:`GeometricCheck` take."""
        return _orb_features(self._orb, image_bgr, self.width)

    def descriptors(self, image_bgr: np.ndarray) -> np.ndarray:
        return self.features(image_bgr)[1]

    def build(self, images: list[np.ndarray], max_descriptors: int = 40000) -> "OrbVocabulary":
        return self.fit([self.descriptors(im) for im in images], max_descriptors)

    def fit(self, des: list[np.ndarray], max_descriptors: int = 40000) -> "OrbVocabulary":
        """The vocabulary from each sample image's descriptors (when they are computed anyway)."""
        allp = np.concatenate([d for d in des if len(d)]) if any(len(d) for d in des) else None
        if allp is None or len(allp) < self.k:
            raise ValueError(f"too few ORB features ({0 if allp is None else len(allp)}) for {self.k} words")
        rng = np.random.default_rng(self.seed)
        if len(allp) > max_descriptors:
            allp = allp[rng.choice(len(allp), max_descriptors, replace=False)]
        bits = np.unpackbits(allp, axis=1).astype(np.float32)
        cv2.setRNGSeed(self.seed)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 20, 1e-3)
        _, _, centres = cv2.kmeans(bits, self.k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
        self.centres = np.packbits(centres > 0.5, axis=1)
        # IDF from the same sample images: words seen everywhere say little about the place.
        df = np.zeros(self.k)
        for d in des:
            if len(d):
                df[np.unique(self._assign(d))] += 1
        self.idf = np.log((len(des) + 1) / (df + 1))
        return self

    def _assign(self, des: np.ndarray) -> np.ndarray:
        return np.array([m.trainIdx for m in self._matcher.match(des, self.centres)], dtype=int)

    def transform(self, image_bgr: np.ndarray) -> np.ndarray:
        return self.vector(self.descriptors(image_bgr))

    def vector(self, des: np.ndarray) -> np.ndarray:
        """The TF-IDF word histogram (unit length) of one image's descriptors."""
        if self.centres is None:
            raise RuntimeError("vocabulary not built")
        v = np.zeros(self.k)
        if len(des):
            np.add.at(v, self._assign(des), 1.0)
            v = v / v.sum() * self.idf
        n = np.linalg.norm(v)
        return v / n if n > 0 else v


class GeometricCheck:
    """Whether two frames see the same place, checked as a V-SLAM checks a loop candidate.

    ORB matches that pass Lowe's ratio test (0.8) must fit one fundamental matrix (RANSAC, 1 px at
    the features' scale) with at least ``min_inliers`` inliers. Measured on the shared handheld
    motion video (500 features at 640 px, 10th–90th percentile): frames 1–10 apart share 25–300
    inliers, frames 13 s apart (other views) 0–8, so the default of 20 separates them; EuRoC
    frames 4 s apart still share 170–290 (the same room). ``features_of(frame) -> (points, descriptors)``;
    inlier counts are cached per pair (the same query meets the same keyframe in many sets).
    """

    def __init__(self, features_of, min_inliers: int = 20, ratio: float = 0.8):
        self.features_of = features_of
        self.min_inliers = min_inliers
        self.ratio = ratio
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._inliers: dict[tuple[int, int], int] = {}

    def inliers(self, a: int, b: int) -> int:
        key = (a, b) if a <= b else (b, a)
        if key not in self._inliers:
            self._inliers[key] = self._count(*key)
        return self._inliers[key]

    def _count(self, a: int, b: int) -> int:
        (pa, da), (pb, db) = self.features_of(a), self.features_of(b)
        if len(da) < 8 or len(db) < 8:
            return 0
        good = [m[0] for m in self._matcher.knnMatch(da, db, k=2)
                if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        if len(good) < 8:  # the fewest a fundamental matrix can be fitted to
            return 0
        src = pa[[m.queryIdx for m in good]]
        dst = pb[[m.trainIdx for m in good]]
        try:
            _, mask = cv2.findFundamentalMat(src, dst, cv2.FM_RANSAC, 1.0, 0.999)
        except cv2.error:  # degenerate match sets (all points on a line) have no fundamental matrix
            return 0
        return 0 if mask is None else int(mask.sum())

    def __call__(self, a: int, b: int) -> bool:
        return self.inliers(a, b) >= self.min_inliers


def retrieval_hits(query_frames: list[int], query_vecs: np.ndarray, db_frames: list[int],
                   db_vecs: np.ndarray, ks=(1, 5), same_place=None) -> dict[int, np.ndarray]:
    """Per query, whether it was recognised within its top k (bool array per k).

    ``same_place`` None (the ``time`` label): a query is recognised when one of its k best matches
    is a keyframe bracketing it in time (the last keyframe at or before it, or the first after
    it), the keyframes that cover the place the query was taken at. A callable
    ``same_place(query_frame, keyframe_frame) -> bool`` (e.g. a :class:`GeometricCheck`, the
    ``verified`` label) decides instead, asked in rank order until one of the k best says yes.
    """
    db_frames = np.asarray(db_frames)
    order = np.argsort(db_frames)
    db_frames, db_vecs = db_frames[order], np.asarray(db_vecs)[order]
    sims = np.asarray(query_vecs) @ db_vecs.T
    hits = {k: np.zeros(len(query_frames), bool) for k in ks}
    for qi, qf in enumerate(query_frames):
        ranked = np.argsort(-sims[qi], kind="stable")
        if same_place is None:
            pos = int(np.searchsorted(db_frames, qf))
            good = {p for p in (pos - 1, pos) if 0 <= p < len(db_frames)}
            first = next((r for r, p in enumerate(ranked) if int(p) in good), len(ranked))
        else:
            first = next((r for r, p in enumerate(ranked[:max(ks)]) if same_place(qf, int(db_frames[p]))),
                         len(ranked))
        for k in ks:
            hits[k][qi] = first < k
    return hits


def retrieval_accuracy(query_frames: list[int], query_vecs: np.ndarray, db_frames: list[int],
                       db_vecs: np.ndarray, ks=(1, 5)) -> dict:
    """Top-k accuracy (fraction of queries recognised, see :func:`retrieval_hits`)."""
    hits = retrieval_hits(query_frames, query_vecs, db_frames, db_vecs, ks)
    return {f"top{k}": float(h.mean()) if len(h) else 0.0 for k, h in hits.items()}


def paired_difference(a: np.ndarray, b: np.ndarray, boot: int = 4000, seed: int = 0, groups=None) -> dict:
    """Mean of a − b over paired items (the same queries) with a 95 % bootstrap interval, and
    ``p_worse``: the share of bootstrap means ≥ 0, a one-sided p-value for "a is worse than b"
    (below 0.025 exactly when the whole interval is below 0).

    With ~100 queries one query is 1 point of accuracy: the interval says whether a gap between
    two keyframe sets is more than the luck of which queries happen to match.

    ``groups`` (one label per item): resample whole groups instead of items (a cluster
    bootstrap; the statistic stays the mean over the items drawn). Queries between the same two
    keyframes retrieve against the same one or two frames, so they win or lose together: with
    two keyframes, 93 queries are two observations, not 93, and an item bootstrap reads one moved
    keyframe as a certain loss. ``groups`` in the result is how many were resampled."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if d.size == 0:
        return {"delta": 0.0, "lo": 0.0, "hi": 0.0, "p_worse": 1.0}
    rng = np.random.default_rng(seed)
    if groups is None:
        means = d[rng.integers(0, d.size, (boot, d.size))].mean(axis=1)
        extra = {}
    else:
        labels = np.asarray(groups)
        if labels.shape != d.shape:
            raise ValueError(f"paired_difference: {labels.size} group labels for {d.size} items")
        _, inverse = np.unique(labels, return_inverse=True)
        sums = np.bincount(inverse, weights=d)
        counts = np.bincount(inverse).astype(np.float64)
        pick = rng.integers(0, sums.size, (boot, sums.size))
        means = sums[pick].sum(axis=1) / counts[pick].sum(axis=1)
        extra = {"groups": int(sums.size)}
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"delta": float(d.mean()), "lo": float(lo), "hi": float(hi), "p_worse": float(np.mean(means >= 0)),
            **extra}


def holm(pvalues, alpha: float = 0.025) -> list[bool]:
    """Holm's step-down test over a family of one-sided p-values: which hypotheses are rejected
    with the chance of any false rejection in the family at most ``alpha``.

    A table of many cells, each tested at 2.5 % one-sided, shows about one "worse" cell in 40 by
    luck alone when nothing differs; this says which losses survive counting the cells."""
    p = np.asarray(pvalues, np.float64)
    order = np.argsort(p, kind="stable")
    reject = np.zeros(p.size, bool)
    for rank, i in enumerate(order):
        if p[i] > alpha / (p.size - rank):
            break
        reject[i] = True
    return reject.tolist()
