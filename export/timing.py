"""Side-by-side latency measurement of ONNX models (sessions from edge.onnx_session, as the drone runs them).

Latency of several models is measured interleaved (round-robin blocks) so a shared, noisy CPU
slows all of them alike and their ratios stay meaningful. Every figure carries the intra-op
spinning setting: on 2 threads it changes small-op graphs a lot.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from edge.onnx_session import make_session
from profiles.stats import latency_stats

__all__ = ["measure_side_by_side", "summarise"]


def summarise(times_s: list[float]) -> dict[str, float]:
    """The export report's latency keys, from the profiler's one summary (profiles.stats)."""
    s = latency_stats(np.asarray(times_s) * 1e3)
    return {"p50_ms": round(s["p50"], 3), "p90_ms": round(s["p90"], 3), "mean_ms": round(s["mean"], 3),
            "min_ms": round(s["min"], 3), "n": s["n"]}


def measure_side_by_side(models: dict[str, Any], x: np.ndarray, rounds: int = 10, per_round: int = 10,
                         warmup: int = 5, threads: int = 2, spinning: bool = False) -> dict[str, dict]:
    """p50/p90 per model; ``models`` maps a label to an ONNX path (or a ready session)."""
    sessions = {}
    for label, m in models.items():
        s = m if hasattr(m, "run") else make_session(m, threads=threads, spinning=spinning)
        sessions[label] = (s, s.get_inputs()[0].name)
    for s, name in sessions.values():
        for _ in range(warmup):
            s.run(None, {name: x})
    times: dict[str, list[float]] = {k: [] for k in sessions}
    cpu: dict[str, list[float]] = {k: [] for k in sessions}
    for _ in range(rounds):
        for label, (s, name) in sessions.items():
            c = time.process_time()
            for _ in range(per_round):
                t = time.perf_counter()
                s.run(None, {name: x})
                times[label].append(time.perf_counter() - t)
            cpu[label].append((time.process_time() - c) / per_round)
    out = {}
    for label, ts in times.items():
        out[label] = summarise(ts)
        # CPU time of the process per run (all threads): the work done, robust to other load on
        # a shared machine (wall time is not). With spinning on it includes spin time.
        out[label]["cpu_ms_per_run"] = round(float(np.median(cpu[label])) * 1e3, 3)
        out[label].update(threads=threads, intra_op_spinning=spinning)
    return out
