"""The paper's keyframe evaluation (§IV-B, Fig. 6) on one recording, at equal keyframe budgets.

1. Every ``query_every``-th frame is held back: the selector never sees it; it is a place query.
   With ``folds`` > 1 this is repeated with the other held-back sets (every frame a query once).
2. The base trigger runs once over the remaining stream: its keyframes are the 100 % budget.
3. For each budget (100/50/20 % of the base count) the base keyframes are thinned evenly (a
   sparser V-SLAM: every 2nd, every 5th), and every mode selects from the windows of those base
   keyframes, so all modes have the same number of keyframes at a budget. Each thinning phase is
   evaluated (at 20 %: 5 disjoint subsets) and the metrics averaged.
4. Text: a reader (PP-OCRv4 by default, or Tesseract: ``edge.evaluation.ocr``) on every keyframe,
   each frame read once whichever sets hold it; recall against a word list or the frame's own
   ground truth. Place: ORB bag-of-words
   retrieval of the held-back queries against each keyframe set, scored with two labels
   (edge/evaluation/place.py): ``place`` counts a retrieved keyframe right when it brackets the
   query in time; ``place_verified`` when it passes a V-SLAM's geometric check against the query
   (relocalisation), whenever it was taken. The paired interval against ``base`` resamples the
   windows between base keyframes, not single queries (text pairs by window too): queries in one
   window win or lose together, so with a few keyframes the interval stays wide, as it should.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from edge.evaluation.ocr import keyframe_hits, keyframe_recall, make_reader, text_metrics
from edge.evaluation.place import GeometricCheck, OrbVocabulary, paired_difference, retrieval_hits
from edge.keyframes import KeyframeSelector, SelectorConfig

__all__ = ["ScriptedTrigger", "run_budgets", "evaluate_recording"]


def _key(budget: float) -> str:
    return f"{budget:g}"


class ScriptedTrigger:
    """Base keyframes at given stream positions (a thinned copy of the base trigger's decisions)."""

    tracked = None

    def __init__(self, positions):
        self.positions = set(int(p) for p in positions)
        self.i = -1

    def update(self, gray, t, pose):
        self.i += 1
        return "base" if self.i in self.positions else None


def thin(positions: list[int], budget_pct: float, offset: int = 0) -> list[int]:
    """Every (100 / budget)-th base keyframe, starting at ``offset`` (a sparser V-SLAM)."""
    step = 100.0 / budget_pct
    if step <= 1.0:
        return list(positions)
    picks = []
    k = 0
    while True:
        i = int(round(offset + k * step))
        if i >= len(positions):
            break
        picks.append(positions[i])
        k += 1
    return picks or [positions[min(offset, len(positions) - 1)]]


def phases(budget_pct: float, max_phases: int) -> int:
    """How many disjoint thinned subsets a budget has (2 at 50 %, 5 at 20 %), capped."""
    return max(1, min(max_phases, int(math.ceil(100.0 / budget_pct - 1e-9))))


def run_budgets(stream, config: SelectorConfig, segmenter, modes, budgets, max_phases: int = 5, log=print) -> dict:
    """{"base_positions": [...], budget: [{mode: [stream positions selected]} per phase]}.

    ``stream``: (t, img, pose) items. Each budget is evaluated on every phase of the thinning
    (at 20 %: base keyframes 0, 5, 10… then 1, 6, 11… and so on), so a sparse budget is judged on
    all the base keyframes rather than on one arbitrary fifth of them.

    Mode ``random`` is a control, not a selection strategy: a uniformly random frame of each
    window that ``quality`` competed over (so it needs ``quality``). Whatever a metric charges
    ``random`` is the price of moving a keyframe at all, whichever frame it moves to.
    """
    if "random" in modes and "quality" not in modes:
        raise ValueError("the random control draws from the quality mode's windows: add mode quality")
    base_sel = KeyframeSelector(replace(config, mode="base"), None, profile=False)
    base_positions = []
    for t, img, pose in stream:
        base_positions += [k.frame for k in base_sel.push(img, t, pose)]
    base_positions += [k.frame for k in base_sel.finish()]
    result = {"base_positions": base_positions}
    for b in budgets:
        result[b] = []
        for ph in range(phases(b, max_phases)):
            chosen = thin(base_positions, b, ph)
            sets = {}
            competed: dict[int, list[int]] = {}  # quality's windows: base position -> frames scored
            for mode in modes:
                if mode == "base":
                    sets[mode] = list(chosen)
                    continue
                if mode == "random":
                    continue
                on_frame = None
                if mode == "quality":
                    def on_frame(r, competed=competed):
                        if "window_of" in r:
                            competed.setdefault(r["window_of"], []).append(r["index"])
                sel = KeyframeSelector(replace(config, mode=mode), segmenter, profile=False,
                                       trigger=ScriptedTrigger(chosen), on_frame=on_frame)
                got = []
                for t, img, pose in stream:
                    got += [k.frame for k in sel.push(img, t, pose)]
                got += [k.frame for k in sel.finish()]
                sets[mode] = got
            if "random" in modes:
                rng = np.random.default_rng([int(b * 100), ph, len(stream)])
                sets["random"] = [int(rng.choice(competed[w])) for w in sorted(competed)]
                sets = {m: sets[m] for m in modes}
            result[b].append(sets)
            log(f"  budget {b:g}% phase {ph}: {len(chosen)} keyframes per mode")
    return result


def _mean_dicts(dicts: list[dict]) -> dict:
    keys = [k for k, v in dicts[0].items() if isinstance(v, (int, float))]
    return {k: float(np.mean([d[k] for d in dicts])) for k in keys}


def _fold_split(frames, query_every: int, fold: int):
    """(queries, stream frames) of one fold: fold f holds back every frame whose index is
    (query_every // 2 + f) mod query_every, so the folds are disjoint and together hold back every frame."""
    if not query_every:
        return [], list(frames)
    q0 = (query_every // 2 + fold) % query_every
    return ([f for f in frames if f[0] % query_every == q0], [f for f in frames if f[0] % query_every != q0])


def evaluate_recording(frames, config: SelectorConfig, segmenter, modes=("base", "quality", "semantic", "full"),
                       budgets=(100, 50, 20), words=None, query_every=10, ocr=True, place=True,
                       reader=None, max_phases: int = 5, words_of: dict[int, list[str]] | None = None,
                       folds: int = 1, verify: bool = True, read: dict[int, list[str]] | None = None,
                       read_batch: int = 8, log=print) -> dict:
    """``frames``: list of (index, t, BGR image, pose). Returns the metrics as a JSON-able dict.

    ``words_of`` (frame index → the words present in that frame) replaces ``words`` where each
    frame has its own ground truth. ``reader``: anything with ``words(images)`` (``name`` and
    ``settings`` reported; default ``make_reader()``), fed ``read_batch`` frames a call; ``read``:
    frame index → words already read (filled in here, so the caller can reuse it).
    ``folds`` (1 … ``query_every``): how many disjoint held-back query sets are evaluated, each
    with its own stream, base keyframes, selections and vocabulary. Which frames are held back moves
    every keyframe a little, and on a short recording that alone moves place top-1 by several
    points; with all folds every frame is a query once, and the per-query hits of all folds are
    pooled for the top-k figures and the paired interval. Text metrics are means over folds and
    over each budget's thinning phases; ``count`` is the mean set size. ``sets`` holds fold 0's
    phase-0 keyframes, ``sets_all`` fold 0's phases. ``verify``: also score place with the
    geometric check (``place_verified``).
    """
    modes = [m for m in modes if m in ("base", "quality", "random") or segmenter is not None]
    folds = max(1, min(int(folds), query_every or 1))
    by_id = {i: img for i, _, img, _ in frames}
    read = {} if read is None else read  # what a frame reads is the same whichever fold selected it
    if ocr and reader is None:
        reader = make_reader()
    fold_sets, fold_ocr, n_queries, base_counts = [], [], 0, []
    labels = ("time", "verified") if verify else ("time",)
    fold_hits: dict[str, list] = {label: [] for label in labels}
    features: dict[int, tuple] = {}  # ORB of a frame, whichever fold needs it
    extractor = OrbVocabulary()  # each fold's vocabulary has these ORB settings too

    def features_of(i):
        if i not in features:
            features[i] = extractor.features(by_id[i])
        return features[i]

    check = GeometricCheck(features_of)
    window_recall: dict = {}  # budget -> mode -> per-window recall, all phases and folds in one order
    window_hits: dict = {}  # the same for words read per keyframe
    query_window: list = []  # per query, in pooling order: fold * 10**6 + the base window it lies in
    vocab_words = None
    for fold in range(folds):
        queries, stream_frames = _fold_split(frames, query_every, fold)
        stream = [(t, img, pose) for _, t, img, pose in stream_frames]
        ids = [i for i, *_ in stream_frames]
        log(f"evaluation fold {fold + 1}/{folds}: {len(stream)} stream frames, {len(queries)} held-back queries, "
            f"modes {', '.join(modes)}")
        sets = run_budgets(stream, config, segmenter, modes, budgets, max_phases=max_phases, log=log)
        base_counts.append(len(sets["base_positions"]))
        all_sets = {_key(b): [{m: [ids[p] for p in ph[m]] for m in modes} for ph in sets[b]] for b in budgets}
        fold_sets.append(all_sets)
        needed = sorted({i for b in all_sets.values() for ph in b for m in modes for i in ph[m]})
        if ocr:
            todo = [i for i in needed if i not in read]
            log(f"OCR: {reader.name} on {len(todo)} keyframes ({len(needed) - len(todo)} read already)")
            for k in range(0, len(todo), max(1, read_batch)):
                chunk = todo[k : k + max(1, read_batch)]
                read.update(zip(chunk, reader.words([by_id[i] for i in chunk])))

            def read_and_lists(ph_m):  # one keyframe set: words read, and the words to find on each
                return ([read[i] for i in ph_m],
                        words, None if words_of is None else [words_of.get(i, []) for i in ph_m])

            fold_ocr.append({
                _key(b): {m: _mean_dicts([text_metrics(*read_and_lists(ph[m])) for ph in all_sets[_key(b)]])
                          for m in modes} for b in budgets})
            if words or words_of:
                for b in budgets:
                    for m in modes:
                        window_recall.setdefault(_key(b), {}).setdefault(m, []).extend(np.concatenate(
                            [keyframe_recall(*read_and_lists(ph[m])) for ph in all_sets[_key(b)]]))
                        window_hits.setdefault(_key(b), {}).setdefault(m, []).extend(np.concatenate(
                            [keyframe_hits(*read_and_lists(ph[m])) for ph in all_sets[_key(b)]]))
        if place and queries:
            vocab_ids = ids[::5]
            log(f"place: vocabulary from {len(vocab_ids)} stream frames, {len(queries)} queries")
            vocab = OrbVocabulary().fit([features_of(i)[1] for i in vocab_ids])
            vocab_words = vocab.k
            vecs = {i: vocab.vector(features_of(i)[1]) for i in needed}
            qids = [q[0] for q in queries]
            qv = np.stack([vocab.vector(features_of(i)[1]) for i in qids])
            # The window a query lies in: between which two base keyframes (the full base set, the
            # finest split any budget has). Its hits move together, so the interval resamples them.
            base_ids = np.asarray([ids[p] for p in sets["base_positions"]])
            query_window += [fold * 1_000_000 + int(w) for w in np.searchsorted(base_ids, qids, side="right")]
            n_queries += len(queries)
            for label in labels:
                same_place = check if label == "verified" else None
                hits = {}  # budget -> mode -> k -> per-query hit rate over the phases
                for b in budgets:
                    hits[_key(b)] = {}
                    for m in modes:
                        per_phase = [retrieval_hits(qids, qv, ph[m], np.stack([vecs[i] for i in ph[m]]),
                                                    same_place=same_place)
                                     for ph in all_sets[_key(b)]]
                        hits[_key(b)][m] = {k: np.mean([h[k] for h in per_phase], axis=0) for k in (1, 5)}
                fold_hits[label].append(hits)

    def count(b):
        return float(np.mean([len(ph[modes[0]]) for fs in fold_sets for ph in fs[_key(b)]]))

    def n_phases(b):
        return len(fold_sets[0][_key(b)])

    out: dict = {"modes": list(modes), "budgets": list(budgets), "base_count": base_counts[0],
                 "base_count_folds": base_counts, "query_every": query_every, "folds": folds,
                 "sets": {k: v[0] for k, v in fold_sets[0].items()}, "sets_all": fold_sets[0]}
    if ocr:
        rows = []
        for b in budgets:
            row = {"budget": b, "count": count(b), "phases": n_phases(b), "modes": {
                m: _mean_dicts([fo[_key(b)][m] for fo in fold_ocr]) for m in modes}, "vs_base": {}}
            # Every mode picks one frame per base-keyframe window, so the sets pair up window by
            # window: the interval says whether a recall gap is more than which frames got read.
            # Recall pairs the windows where both keyframes show words; hits pair every window.
            wr, wh = window_recall.get(_key(b), {}), window_hits.get(_key(b), {})
            if "base" in wr:
                base_r, base_h = np.asarray(wr["base"]), np.asarray(wh["base"])
                for m in modes:
                    if m != "base" and len(wr[m]) == len(base_r):
                        r = np.asarray(wr[m])
                        ok = ~(np.isnan(r) | np.isnan(base_r))
                        row["vs_base"][m] = {"mean_recall": paired_difference(r[ok], base_r[ok]),
                                             "hits": paired_difference(np.asarray(wh[m]), base_h),
                                             "paired_windows": int(ok.sum())}
            rows.append(row)
        out["ocr"] = {"modes": list(modes), "budgets": rows,
                      "wordlist": list(words or []) if words_of is None else "per frame",
                      "reader": {"name": reader.name, "settings": reader.settings},
                      "words_read": {str(i): read[i] for i in sorted(read) if i in by_id}}
    for label in labels:
        if not fold_hits[label]:
            continue
        rows = []
        for b in budgets:
            row = {"budget": b, "count": count(b), "phases": n_phases(b), "modes": {}, "vs_base": {},
                   "windows": len(set(query_window))}  # the units the place intervals resample
            pooled = {m: {k: np.concatenate([fh[_key(b)][m][k] for fh in fold_hits[label]]) for k in (1, 5)}
                      for m in modes}
            for m in modes:
                row["modes"][m] = {f"top{k}": float(v.mean()) for k, v in pooled[m].items()}
            if "base" in pooled:
                # the paper's claim is "not worse than the base": paired over the same queries,
                # resampled by the base window they lie in (``top1_queries``: by query, as before)
                for m in modes:
                    if m != "base":
                        row["vs_base"][m] = {f"top{k}": paired_difference(pooled[m][k], pooled["base"][k],
                                                                          groups=query_window)
                                             for k in (1, 5)}
                        row["vs_base"][m]["top1_queries"] = paired_difference(pooled[m][1], pooled["base"][1])
            rows.append(row)
        block = {"label": label, "modes": list(modes), "budgets": rows, "queries": n_queries, "folds": folds,
                 "vocabulary_words": vocab_words}
        if label == "verified":
            block["min_inliers"] = check.min_inliers
        out["place" if label == "time" else "place_verified"] = block
    return out
