"""Place recognition against a keyframe set: ORB bag of words with a k-means vocabulary (DBoW2-like, flat).

The vocabulary is built by the project: ORB descriptors (256 bits) from sample frames are
clustered with k-means on their bits, and each centre is binarised back to a 256-bit word, so
assigning a descriptor to its word is a Hamming nearest-neighbour search, as in DBoW2. Images are
TF-IDF-weighted, L2-normalised word histograms compared by cosine similarity. DBoW2 uses a tree
of such vocabularies and an L1 score; a flat vocabulary of a few hundred words is plenty for the
few hundred keyframes of one recording.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["OrbVocabulary", "retrieval_accuracy"]


def _orb_descriptors(orb, image_bgr: np.ndarray, width: int) -> np.ndarray:
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    if gray.shape[1] > width:
        gray = cv2.resize(gray, (width, int(round(gray.shape[0] * width / gray.shape[1]))),
                          interpolation=cv2.INTER_AREA)
    _, des = orb.detectAndCompute(gray, None)
    return np.zeros((0, 32), np.uint8) if des is None else des


class OrbVocabulary:
    def __init__(self, words: int = 256, features: int = 500, width: int = 640, seed: int = 0):
        self.k = words
        self.width = width
        self.seed = seed
        self._orb = cv2.ORB_create(nfeatures=features)
        self.centres: np.ndarray | None = None  # (k, 32) uint8, binarised
        self.idf: np.ndarray | None = None
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def descriptors(self, image_bgr: np.ndarray) -> np.ndarray:
        return _orb_descriptors(self._orb, image_bgr, self.width)

    def build(self, images: list[np.ndarray], max_descriptors: int = 40000) -> "OrbVocabulary":
        des = [self.descriptors(im) for im in images]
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
        self.idf = np.log((len(images) + 1) / (df + 1))
        return self

    def _assign(self, des: np.ndarray) -> np.ndarray:
        return np.array([m.trainIdx for m in self._matcher.match(des, self.centres)], dtype=int)

    def transform(self, image_bgr: np.ndarray) -> np.ndarray:
        if self.centres is None:
            raise RuntimeError("vocabulary not built")
        des = self.descriptors(image_bgr)
        v = np.zeros(self.k)
        if len(des):
            np.add.at(v, self._assign(des), 1.0)
            v = v / v.sum() * self.idf
        n = np.linalg.norm(v)
        return v / n if n > 0 else v


def retrieval_hits(query_frames: list[int], query_vecs: np.ndarray, db_frames: list[int],
                   db_vecs: np.ndarray, ks=(1, 5)) -> dict[int, np.ndarray]:
    """Per query, whether it was recognised within its top k (bool array per k).

    A query is recognised when one of its k best matches is a keyframe bracketing it in time (the
    last keyframe at or before it, or the first after it): the keyframes that cover the place the
    query was taken at. Without ground-truth poses, time is the place label.
    """
    db_frames = np.asarray(db_frames)
    order = np.argsort(db_frames)
    db_frames, db_vecs = db_frames[order], np.asarray(db_vecs)[order]
    sims = np.asarray(query_vecs) @ db_vecs.T
    hits = {k: np.zeros(len(query_frames), bool) for k in ks}
    for qi, qf in enumerate(query_frames):
        pos = int(np.searchsorted(db_frames, qf))
        good = {p for p in (pos - 1, pos) if 0 <= p < len(db_frames)}
        ranked = np.argsort(-sims[qi], kind="stable")
        for k in ks:
            hits[k][qi] = bool(good & set(ranked[:k].tolist()))
    return hits


def retrieval_accuracy(query_frames: list[int], query_vecs: np.ndarray, db_frames: list[int],
                       db_vecs: np.ndarray, ks=(1, 5)) -> dict:
    """Top-k accuracy (fraction of queries recognised, see :func:`retrieval_hits`)."""
    hits = retrieval_hits(query_frames, query_vecs, db_frames, db_vecs, ks)
    return {f"top{k}": float(h.mean()) if len(h) else 0.0 for k, h in hits.items()}


def paired_difference(a: np.ndarray, b: np.ndarray, boot: int = 4000, seed: int = 0) -> dict:
    """Mean of a − b over paired items (the same queries) with a 95 % bootstrap interval.

    With ~100 queries one query is 1 point of accuracy: the interval says whether a gap between
    two keyframe sets is more than the luck of which queries happen to match."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if d.size == 0:
        return {"delta": 0.0, "lo": 0.0, "hi": 0.0}
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, (boot, d.size))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"delta": float(d.mean()), "lo": float(lo), "hi": float(hi)}
