"""The paper's keyframe evaluation (§IV-B, Fig. 6) on one recording, at equal keyframe budgets.

1. Every ``query_every``-th frame is held back: the selector never sees it; it is a place query.
2. The base trigger runs once over the remaining stream: its keyframes are the 100 % budget.
3. For each budget (100/50/20 % of the base count) the base keyframes are thinned evenly (a
   sparser V-SLAM: every 2nd, every 5th), and every mode selects from the windows of those base
   keyframes, so all modes have the same number of keyframes at a budget. Each thinning phase is
   evaluated (at 20 %: 5 disjoint subsets) and the metrics averaged.
4. Text: Tesseract on every keyframe; recall against a word list. Place: ORB bag-of-words
   retrieval of the held-back queries against each keyframe set.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np

from edge.evaluation.ocr import read_words, text_metrics
from edge.evaluation.place import OrbVocabulary, paired_difference, retrieval_hits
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
    """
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
            for mode in modes:
                if mode == "base":
                    sets[mode] = list(chosen)
                    continue
                sel = KeyframeSelector(replace(config, mode=mode), segmenter, profile=False,
                                       trigger=ScriptedTrigger(chosen))
                got = []
                for t, img, pose in stream:
                    got += [k.frame for k in sel.push(img, t, pose)]
                got += [k.frame for k in sel.finish()]
                sets[mode] = got
            result[b].append(sets)
            log(f"  budget {b:g}% phase {ph}: {len(chosen)} keyframes per mode")
    return result


def _mean_dicts(dicts: list[dict]) -> dict:
    keys = [k for k, v in dicts[0].items() if isinstance(v, (int, float))]
    return {k: float(np.mean([d[k] for d in dicts])) for k in keys}


def evaluate_recording(frames, config: SelectorConfig, segmenter, modes=("base", "quality", "semantic", "full"),
                       budgets=(100, 50, 20), words=None, query_every=10, ocr=True, place=True,
                       ocr_jobs=2, max_phases: int = 5, words_of: dict[int, list[str]] | None = None,
                       log=print) -> dict:
    """``frames``: list of (index, t, BGR image, pose). Returns the metrics as a JSON-able dict.

    ``words_of`` (frame index → word list) replaces ``words`` where each scene has its own text.
    Metrics at a budget are means over its thinning phases; ``count`` is the mean set size.
    ``sets`` holds phase 0's keyframes, ``sets_all`` every phase's.
    """
    modes = [m for m in modes if m in ("base", "quality") or segmenter is not None]
    q0 = query_every // 2
    queries = [f for f in frames if query_every and f[0] % query_every == q0]
    stream_frames = [f for f in frames if not (query_every and f[0] % query_every == q0)]
    stream = [(t, img, pose) for _, t, img, pose in stream_frames]
    ids = [i for i, *_ in stream_frames]
    log(f"evaluation: {len(stream)} stream frames, {len(queries)} held-back queries, modes {', '.join(modes)}")
    sets = run_budgets(stream, config, segmenter, modes, budgets, max_phases=max_phases, log=log)
    by_id = {i: img for i, _, img, _ in frames}
    all_sets = {_key(b): [{m: [ids[p] for p in ph[m]] for m in modes} for ph in sets[b]] for b in budgets}
    out: dict = {"modes": list(modes), "budgets": list(budgets), "base_count": len(sets["base_positions"]),
                 "query_every": query_every, "sets": {k: v[0] for k, v in all_sets.items()}, "sets_all": all_sets}
    needed = sorted({i for b in all_sets.values() for ph in b for m in modes for i in ph[m]})

    def count(b):
        return float(np.mean([len(ph[modes[0]]) for ph in all_sets[_key(b)]]))

    if ocr:
        log(f"OCR: tesseract on {len(needed)} distinct keyframes")
        with ThreadPoolExecutor(max_workers=max(1, ocr_jobs)) as pool:
            read = dict(zip(needed, pool.map(lambda i: read_words(by_id[i]), needed)))
        rows = []
        for b in budgets:
            row = {"budget": b, "count": count(b), "phases": len(all_sets[_key(b)]), "modes": {}}
            for m in modes:
                row["modes"][m] = _mean_dicts([
                    text_metrics([read[i] for i in ph[m]], words,
                                 None if words_of is None else [words_of.get(i, []) for i in ph[m]])
                    for ph in all_sets[_key(b)]])
            rows.append(row)
        out["ocr"] = {"modes": list(modes), "budgets": rows,
                      "wordlist": list(words or []) if words_of is None else "per scene",
                      "words_read": {str(i): read[i] for i in needed}}

    if place and queries:
        vocab_ids = ids[::5]
        log(f"place: vocabulary from {len(vocab_ids)} stream frames, {len(queries)} queries")
        vocab = OrbVocabulary().build([by_id[i] for i in vocab_ids])
        vecs = {i: vocab.transform(by_id[i]) for i in needed}
        qids = [q[0] for q in queries]
        qv = np.stack([vocab.transform(q[2]) for q in queries])
        rows = []
        for b in budgets:
            row = {"budget": b, "count": count(b), "phases": len(all_sets[_key(b)]), "modes": {}, "vs_base": {}}
            per_query = {}  # mode -> k -> per-query hit rate over the phases
            for m in modes:
                hits = [retrieval_hits(qids, qv, ph[m], np.stack([vecs[i] for i in ph[m]]))
                        for ph in all_sets[_key(b)]]
                per_query[m] = {k: np.mean([h[k] for h in hits], axis=0) for k in (1, 5)}
                row["modes"][m] = {f"top{k}": float(v.mean()) for k, v in per_query[m].items()}
            if "base" in per_query:
                # the paper's claim is "not worse than the base": paired over the same queries
                for m in modes:
                    if m != "base":
                        row["vs_base"][m] = {f"top{k}": paired_difference(per_query[m][k], per_query["base"][k])
                                             for k in (1, 5)}
            rows.append(row)
        out["place"] = {"modes": list(modes), "budgets": rows, "queries": len(queries), "vocabulary_words": vocab.k}
    return out
