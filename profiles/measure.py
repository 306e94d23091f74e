"""One measurement (one model on one target), run in its own process.

``python -m profiles.measure JOB.json RESULT.json`` — the CLI starts one per model x target so
that (1) peak RSS belongs to that model alone, (2) CPU affinity and thread pools start fresh,
(3) ``ONEDNN_MAX_CPU_ISA`` takes effect for torch (oneDNN reads it once, at first use).
Progress goes to stderr as ``@progress <fraction>`` lines; anything else on stderr is a warning
from the runtime and is passed through.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["run_job", "parse_ort_profile", "op_class", "OP_CLASSES", "JobError"]

MIB = 1024 * 1024
# Cap on runs in duration mode, so a stuck clock cannot fill memory.
_MAX_RUNS = 1_000_000


class JobError(RuntimeError):
    """A model that cannot be loaded or run; the message is one line."""


def _progress(fraction: float) -> None:
    print(f"@progress {min(max(fraction, 0.0), 1.0):.4f}", file=sys.stderr, flush=True)


def _rss_mib() -> float:
    import psutil

    return psutil.Process().memory_info().rss / MIB


def _peak_rss_mib() -> float:
    # ru_maxrss is KiB on Linux: the process-lifetime high-water mark.
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _timed_loop(run, warmup: int, runs: int | None, duration_s: float | None) -> tuple[list[float], float]:
    """Warm-up, then N runs or runs until ``duration_s``; every sample is kept."""
    for _ in range(warmup):
        run()
    lat = []
    t_start = time.perf_counter()
    last_report = t_start
    while True:
        t0 = time.perf_counter_ns()
        run()
        lat.append((time.perf_counter_ns() - t0) / 1e6)
        now = time.perf_counter()
        if now - last_report > 0.2:
            last_report = now
            _progress(len(lat) / runs if runs else (now - t_start) / duration_s)
        if runs is not None and len(lat) >= runs:
            break
        if duration_s is not None and now - t_start >= duration_s:
            break
        if len(lat) >= _MAX_RUNS:
            break
    return lat, time.perf_counter() - t_start


def _input_feed(sess, size_wh, meta: dict, seed: int):
    import numpy as np

    from edge.contract import META_INPUT_HEIGHT, META_INPUT_WIDTH

    inputs = sess.get_inputs()
    if len(inputs) != 1:
        raise JobError(f"expected a model with one input, got {len(inputs)}")
    inp = inputs[0]
    shape = list(inp.shape)
    if len(shape) != 4:
        raise JobError(f"expected an NCHW input, got shape {shape}")
    if size_wh is None and META_INPUT_WIDTH in meta and META_INPUT_HEIGHT in meta:
        size_wh = (int(meta[META_INPUT_WIDTH]), int(meta[META_INPUT_HEIGHT]))
    for i, dim in ((3, 0), (2, 1)):
        if size_wh is not None:
            if isinstance(shape[i], int) and shape[i] != size_wh[dim]:
                raise JobError(f"model input is fixed at {shape[3]}x{shape[2]} (WxH), cannot run {size_wh[0]}x{size_wh[1]}")
            shape[i] = size_wh[dim]
        elif not isinstance(shape[i], int):
            shape[i] = (512, 256)[dim]  # the paper's input size
    shape[0] = 1
    shape[1] = shape[1] if isinstance(shape[1], int) else 3
    rng = np.random.default_rng(seed)
    if inp.type == "tensor(float)":
        # The input contract's range: x/255 - 0.5.
        x = rng.uniform(-0.5, 0.5, size=shape).astype(np.float32)
    elif inp.type == "tensor(float16)":
        x = rng.uniform(-0.5, 0.5, size=shape).astype(np.float16)
    elif inp.type == "tensor(uint8)":
        x = rng.integers(0, 256, size=shape, dtype=np.uint8)
    else:
        raise JobError(f"unsupported input type {inp.type}")
    return {inp.name: x}, {"name": inp.name, "shape": shape, "dtype": inp.type}


# Where an INT8 graph's time goes: real INT8 kernels, float<->int8 conversions around ops that
# stayed float (Selu, ConvTranspose on the CPU EP), layout changes, and float compute.
OP_CLASSES = ("int8", "quantize/dequantize", "layout", "float")


def op_class(op_type: str) -> str:
    if op_type.startswith(("QLinear", "QGemm", "QAttention")) or op_type in ("ConvInteger", "MatMulInteger", "MatMulIntegerToFloat"):
        return "int8"
    if op_type in ("QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear"):
        return "quantize/dequantize"
    if op_type.startswith("Reorder") or op_type in ("Transpose", "Reshape", "Slice", "Concat", "Pad", "Squeeze", "Unsqueeze"):
        return "layout"
    return "float"


def parse_ort_profile(trace: list[dict], top: int = 10) -> dict:
    """Per-op breakdown from an ORT Chrome-trace profile, first run (cold) excluded."""
    runs = sorted((e for e in trace if e.get("cat") == "Session" and e.get("name") == "model_run"),
                  key=lambda e: e["ts"])
    if not runs:
        raise JobError("ORT profile holds no model_run events")
    counted = runs[1:] if len(runs) > 1 else runs
    t_lo = counted[0]["ts"]
    by_type: dict[str, dict] = {}
    by_node: dict[str, dict] = {}
    for e in trace:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time") or e.get("ts", 0) < t_lo:
            continue
        args = e.get("args", {})
        op = args.get("op_name", "?")
        node = e["name"][: -len("_kernel_time")]
        t = by_type.setdefault(op, {"op_type": op, "total_us": 0.0, "nodes": set()})
        t["total_us"] += e["dur"]
        t["nodes"].add(node)
        n = by_node.setdefault(node, {"node": node, "op_type": op, "total_us": 0.0,
                                      "provider": args.get("provider"),
                                      # e.g. [{"float": [1, 96, 16, 32]}]: dtype + shape per input
                                      "inputs": [f"{k}{v}" for d in args.get("input_type_shape", [])
                                                 for k, v in d.items()][:3]})
        n["total_us"] += e["dur"]
    k = len(counted)
    kernel_total = sum(t["total_us"] for t in by_type.values()) / k
    run_mean = sum(e["dur"] for e in counted) / k
    rows = []
    for t in sorted(by_type.values(), key=lambda t: -t["total_us"]):
        ms = t["total_us"] / k / 1000
        rows.append({"op_type": t["op_type"], "ms_per_run": ms, "nodes": len(t["nodes"]),
                     "share": (t["total_us"] / k) / kernel_total if kernel_total else 0.0})
    nodes = sorted(by_node.values(), key=lambda n: -n["total_us"])[:top]
    classes = {c: 0.0 for c in OP_CLASSES}
    for r in rows:
        classes[op_class(r["op_type"])] += r["share"]
    return {
        "runs": k,
        "share_by_class": classes,
        "kernel_ms_per_run": kernel_total / 1000,
        "model_run_ms": run_mean / 1000,
        "by_op_type": rows,
        "top_nodes": [{"node": n["node"], "op_type": n["op_type"], "ms_per_run": n["total_us"] / k / 1000,
                       "share": (n["total_us"] / k) / kernel_total if kernel_total else 0.0,
                       "provider": n["provider"], "inputs": n["inputs"]} for n in nodes],
    }


_INT8_OPS = ("QuantizeLinear", "DequantizeLinear", "QLinear", "ConvInteger", "MatMulInteger", "DynamicQuantize")


def _precision_from_ops(path: str, op_profile: dict | None) -> str | None:
    """int8 when quantized ops run (profile) or are in the graph (onnx package, if installed)."""
    if op_profile:
        ops = {r["op_type"] for r in op_profile["by_op_type"]}
    else:
        try:
            import onnx
        except ImportError:
            return None
        try:
            ops = {n.op_type for n in onnx.load(path, load_external_data=False).graph.node}
        except Exception:  # the session loaded it; a parse quirk here only costs the label
            return None
    return "int8" if any(o.startswith(_INT8_OPS) for o in ops) else "fp32"


def _onnx_job(job: dict) -> dict:
    from edge.contract import META_PRECISION
    from edge.onnx_session import first_line, make_session

    path = job["model"]
    rss0 = _rss_mib()
    t0 = time.perf_counter()
    try:
        # Spinning keeps pool threads busy between runs: it buys latency with CPU the drone's
        # V-SLAM needs, so it is off unless asked for.
        sess = make_session(path, job["threads"], spinning=job["spin"])
    except Exception as e:  # ORT raises its own exception types (Fail, InvalidProtobuf, ...)
        raise JobError(f"{path}: onnxruntime cannot load it: {first_line(e)[:300]}") from None
    create_ms = (time.perf_counter() - t0) * 1000
    rss_loaded = _rss_mib()
    meta = dict(sess.get_modelmeta().custom_metadata_map)
    feed, input_info = _input_feed(sess, job.get("input_size"), meta, job.get("seed", 0))
    t0 = time.perf_counter()
    try:
        sess.run(None, feed)
    except Exception as e:
        raise JobError(f"{path}: first inference failed: {first_line(e)[:300]}") from None
    first_ms = (time.perf_counter() - t0) * 1000
    lat, wall = _timed_loop(lambda: sess.run(None, feed), job["warmup"], job.get("runs"), job.get("duration_s"))
    rss_end = _rss_mib()
    peak = max(_peak_rss_mib(), rss_end)  # the two counters round differently
    del sess

    op_profile = None
    if job.get("profile_runs", 0) > 0:
        with tempfile.TemporaryDirectory() as tmp:
            psess = make_session(path, job["threads"], spinning=job["spin"], profile_prefix=str(Path(tmp) / "ort"))
            for _ in range(job["profile_runs"] + 1):
                psess.run(None, feed)
            trace_file = psess.end_profiling()
            trace = json.loads(Path(trace_file).read_text())
            op_profile = parse_ort_profile(trace)
            if job.get("trace_out"):
                shutil.copyfile(trace_file, job["trace_out"])
                op_profile["trace_file"] = job["trace_out"]

    precision = meta.get(META_PRECISION) or _precision_from_ops(path, op_profile)
    return {
        "kind": "onnx",
        "precision": precision or "unknown",
        "input": input_info,
        "metadata": meta,
        "session_create_ms": create_ms,
        "first_inference_ms": first_ms,
        "latencies_ms": lat,
        "wall_s": wall,
        "memory": {"rss_before_load_mib": rss0, "model_load_mib": rss_loaded - rss0,
                   "rss_after_runs_mib": rss_end, "peak_rss_mib": peak, "peak_added_mib": peak - rss0},
        "op_profile": op_profile,
        "session": {"intra_op_num_threads": job["threads"], "inter_op_num_threads": 1,
                    "execution_mode": "sequential", "allow_spinning": job["spin"],
                    "graph_optimization_level": "ORT_ENABLE_ALL", "provider": "CPUExecutionProvider"},
    }


def _onednn_isa(run) -> dict:
    """Run once with oneDNN verbose on and read which ISA/kernels it dispatched to."""
    import torch

    fd, path = tempfile.mkstemp(suffix=".onednn")
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(fd, 1)
    try:
        with torch.backends.mkldnn.verbose(torch.backends.mkldnn.VERBOSE_ON):
            run()
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(fd)
    text = Path(path).read_text(errors="replace")
    os.unlink(path)
    isa, impls = None, set()
    for line in text.splitlines():
        parts = line.split(",")
        if ",isa:" in line:
            isa = line.split("isa:", 1)[1].strip()
        elif len(parts) > 6 and parts[2] == "primitive" and parts[3] == "exec":
            impls.add(parts[6])
    return {"onednn_isa": isa, "onednn_kernels": sorted(impls)[:20]}


def _torch_job(job: dict) -> dict:
    import numpy as np
    import torch

    from mininet.checkpoint import CheckpointError, load_checkpoint

    torch.set_num_threads(job["threads"])
    torch.set_num_interop_threads(1)
    path = job["model"]
    rss0 = _rss_mib()
    t0 = time.perf_counter()
    try:
        model, meta = load_checkpoint(path)
    except CheckpointError as e:
        raise JobError(str(e)) from None
    create_ms = (time.perf_counter() - t0) * 1000
    rss_loaded = _rss_mib()
    size = job.get("input_size") or meta["input_size"]
    w, h = int(size[0]), int(size[1])
    x = torch.from_numpy(np.random.default_rng(job.get("seed", 0)).uniform(-0.5, 0.5, (1, 3, h, w)).astype(np.float32))

    def run():
        model(x)

    with torch.inference_mode():
        t0 = time.perf_counter()
        run()
        first_ms = (time.perf_counter() - t0) * 1000
        isa = _onednn_isa(run)
        lat, wall = _timed_loop(run, job["warmup"], job.get("runs"), job.get("duration_s"))
    return {
        "kind": "torch",
        "precision": "fp32",
        "input": {"name": "x", "shape": [1, 3, h, w], "dtype": "tensor(float)"},
        "metadata": {"arch": str(meta["arch"]), "num_classes": str(meta["num_classes"]),
                     "model_hash": str(meta["model_hash"])},
        "session_create_ms": create_ms,
        "first_inference_ms": first_ms,
        "latencies_ms": lat,
        "wall_s": wall,
        "memory": {"rss_before_load_mib": rss0, "model_load_mib": rss_loaded - rss0,
                   "rss_after_runs_mib": _rss_mib(), "peak_rss_mib": _peak_rss_mib(),
                   "peak_added_mib": _peak_rss_mib() - rss0},
        "op_profile": None,
        "session": {"intra_op_num_threads": job["threads"], "inter_op_num_threads": 1,
                    "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                    "ONEDNN_MAX_CPU_ISA": os.environ.get("ONEDNN_MAX_CPU_ISA"),
                    "ATEN_CPU_CAPABILITY": os.environ.get("ATEN_CPU_CAPABILITY"),
                    "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY"),
                    "allow_spinning": os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE", **isa},
    }


def run_job(job: dict) -> dict:
    # Pin before any runtime starts its thread pool: pool threads inherit the mask.
    if job.get("cpus"):
        os.sched_setaffinity(0, job["cpus"])
    result = (_torch_job if job["kind"] == "torch" else _onnx_job)(job)
    result["affinity"] = sorted(os.sched_getaffinity(0))
    _progress(1.0)
    return result


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    job = json.loads(Path(argv[0]).read_text())
    out = Path(argv[1])
    try:
        result = run_job(job)
    except JobError as e:
        out.write_text(json.dumps({"error": str(e)}))
        return 1
    out.write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
