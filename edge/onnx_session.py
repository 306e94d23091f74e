"""The one place ONNX Runtime sessions are configured: the way the drone runs them.

Every caller (the drone's segmenter, the export's parity and quick latency, the profiler, the
INT8 tools, the evaluator, the benchmarks) builds its session here, so a latency measured on the
workstation means the same settings as on the drone:

* ``threads`` intra-op workers and one inter-op thread with sequential execution (the graph is
  a chain; parallel branches buy nothing);
* spinning off by default: a spinning pool burns a core even while it waits, stealing it from
  capture and telemetry on a 2-core companion computer;
* graph optimisation ``"all"`` unless a tool needs the graph as written (``"disable"``);
* ORT's warnings (unused initialisers) silenced.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["OPTIMIZATION_LEVELS", "session_options", "make_session", "first_line"]

OPTIMIZATION_LEVELS = ("disable", "basic", "extended", "all")


def session_options(threads: int | None = 2, *, inter_op_threads: int = 1, spinning: bool = False,
                    optimization: str = "all", profile_prefix: str | None = None,
                    optimized_path: str | Path | None = None) -> Any:
    """``onnxruntime.SessionOptions`` as described above. ``threads=None`` leaves the intra-op
    pool at ORT's default (one thread per core); ``profile_prefix`` turns ORT's op profiler on;
    ``optimized_path`` saves the optimised graph there when the session is built."""
    import onnxruntime as ort

    if optimization not in OPTIMIZATION_LEVELS:
        raise ValueError(f"optimization must be one of {', '.join(OPTIMIZATION_LEVELS)}, got {optimization!r}")
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = int(inter_op_threads)
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[optimization]
    spin = "1" if spinning else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", spin)
    so.add_session_config_entry("session.inter_op.allow_spinning", spin)
    so.log_severity_level = 3
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = str(profile_prefix)
    if optimized_path:
        so.optimized_model_filepath = str(optimized_path)
    return so


def make_session(model: str | Path | bytes, threads: int | None = 2, *, inter_op_threads: int = 1,
                 spinning: bool = False, optimization: str = "all", profile_prefix: str | None = None,
                 optimized_path: str | Path | None = None,
                 providers: tuple[str, ...] = ("CPUExecutionProvider",)) -> Any:
    """An ``onnxruntime.InferenceSession`` for a model file or serialised model bytes."""
    import onnxruntime as ort

    so = session_options(threads, inter_op_threads=inter_op_threads, spinning=spinning, optimization=optimization,
                         profile_prefix=profile_prefix, optimized_path=optimized_path)
    src = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(src, so, providers=list(providers))


def first_line(exc: BaseException) -> str:
    """ORT's load errors run to pages; the first line says what is wrong."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
