"""Model benchmark: MiniNet (2 and 19 classes), ERFNet and ENet at 512x256, batch 1, 2 threads.

For each model: parameters, GMACs (the project's MAC counter), torch eager and ONNX Runtime FP32
p50/p90 latency, achieved GFLOP/s (2 x MAC / p50) and the "roofline ratio" = p50 / (FLOPs / SGEMM
rate), where the SGEMM rate is a 2-thread 2048^2 fp32 matmul measured in the same run. Runs are
interleaved across models (one run of each in turn) so machine drift hits all models alike.
ONNX Runtime: intra-op 2 threads, inter-op 1, spinning off (the product's default), all graph
optimisations; the plain torch.onnx export (no project rewrites: those are `edge-export`'s job).

    python bench/models.py [--runs 50] [--warmup 5] [--threads 2] [--out models.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
import warnings
from pathlib import Path

import onnxruntime as ort
import torch

from edge.onnx_session import make_session
from mininet.macs import count_macs
from mininet.models import get_model
from profiles.stats import latency_stats
from roofline import sgemm_gflops  # bench/roofline.py, beside this script

WIDTH, HEIGHT = 512, 256
CONFIGS = [("mininet", 2), ("mininet", 19), ("erfnet", 2), ("erfnet", 19), ("enet", 19)]


def export_onnx(model: torch.nn.Module) -> bytes:
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # "torchvision is not installed" noise
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(model, (torch.zeros(1, 3, HEIGHT, WIDTH),), dynamo=True,
                                    input_names=["input"], output_names=["logits"], verbose=False)
    return program.model_proto.SerializeToString()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, help="write the JSON here too")
    args = ap.parse_args(argv)

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    x = torch.rand(1, 3, HEIGHT, WIDTH) - 0.5
    xn = x.numpy()
    entries = []
    from edge.host_cpu import host_line

    print(f"bench/models.py: host {host_line()}")
    print(f"building {len(CONFIGS)} models and exporting them to ONNX ...", file=sys.stderr)
    for arch, classes in CONFIGS:
        model = get_model(arch, classes).eval()
        macs = count_macs(model, (1, 3, HEIGHT, WIDTH)).total
        sess = make_session(export_onnx(model), args.threads)
        entries.append({"name": f"{arch}-{classes}", "arch": arch, "classes": classes, "model": model,
                        "sess": sess, "macs": macs, "params": sum(p.numel() for p in model.parameters()),
                        "torch": [], "ort": []})

    def run_torch(e):
        with torch.no_grad():
            e["model"](x)

    def run_ort(e):
        e["sess"].run(None, {"input": xn})

    for e in entries:
        for _ in range(args.warmup):
            run_torch(e)
            run_ort(e)
    rate_before = sgemm_gflops(args.threads)
    print(f"timing {args.runs} interleaved runs per model and runtime ...", file=sys.stderr)
    for _ in range(args.runs):
        for e in entries:
            for key, fn in (("torch", run_torch), ("ort", run_ort)):
                t0 = time.perf_counter()
                fn(e)
                e[key].append((time.perf_counter() - t0) * 1e3)
    rate_after = sgemm_gflops(args.threads)
    sgemm = max(rate_before, rate_after)

    rows = []
    for e in entries:
        flops = 2 * e["macs"]
        row = {"model": e["name"], "params": e["params"], "gmacs": e["macs"] / 1e9}
        for key in ("torch", "ort"):
            stats = latency_stats(e[key])
            p50 = stats["p50"]
            row[f"{key}_p50_ms"] = p50
            row[f"{key}_p90_ms"] = stats["p90"]
            row[f"{key}_gflops"] = flops / (p50 / 1e3) / 1e9
            row[f"{key}_roofline_ratio"] = p50 / (flops / (sgemm * 1e9) * 1e3)
        rows.append(row)
    by = {r["model"]: r for r in rows}
    ratios = {}
    for classes in (2, 19):
        for key in ("torch", "ort"):
            ratios[f"erfnet/mininet_{key}_c{classes}"] = by[f"erfnet-{classes}"][f"{key}_p50_ms"] / by[f"mininet-{classes}"][f"{key}_p50_ms"]

    result = {
        "input": f"{WIDTH}x{HEIGHT}", "batch": 1, "threads": args.threads, "runs": args.runs,
        "ort_settings": {"intra_op_num_threads": args.threads, "inter_op_num_threads": 1, "allow_spinning": False,
                         "graph_optimization_level": "ORT_ENABLE_ALL"},
        "sgemm_gflops": sgemm, "sgemm_gflops_before_after": [rate_before, rate_after],
        "versions": {"torch": torch.__version__, "onnxruntime": ort.__version__, "python": platform.python_version()},
        "cpu": platform.processor() or platform.machine(),
        "models": rows, "ratios": ratios,
    }

    hdr = f"{'model':<11}{'params':>10}{'GMACs':>7} | {'torch p50':>9}{'p90':>7}{'GF/s':>6}{'roof×':>6} | {'ORT p50':>8}{'p90':>7}{'GF/s':>6}{'roof×':>6}"
    print(f"\n512x256, batch 1, {args.threads} threads, {args.runs} runs; SGEMM {sgemm:.0f} GFLOP/s "
          f"(2048², {args.threads} threads); ORT spinning off; times in ms")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['model']:<11}{r['params']:>10,}{r['gmacs']:>7.3f} | {r['torch_p50_ms']:>9.1f}{r['torch_p90_ms']:>7.1f}"
              f"{r['torch_gflops']:>6.0f}{r['torch_roofline_ratio']:>6.1f} | {r['ort_p50_ms']:>8.1f}{r['ort_p90_ms']:>7.1f}"
              f"{r['ort_gflops']:>6.0f}{r['ort_roofline_ratio']:>6.1f}")
    print("ERFNet/MiniNet p50 ratio: " + ", ".join(f"{k.split('_', 1)[1]} {v:.2f}" for k, v in ratios.items()))
    print(json.dumps(result, indent=None))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
