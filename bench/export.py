"""Export benchmark: the issue-5 targets, measured side by side in one run.

512x256, batch 1, 2 intra-op threads, ORT CPU EP, ALL optimisations, each figure with the
intra-op spinning setting. Models (same class count for MiniNet and ERFNet):

- mininet fp32 raw       plain torch export (no rewrites)
- mininet fp32 shipped   export.pipeline.FP32_REWRITES (what model.onnx ships: crop folded into pads)
- mininet fp32 +fusesep  shipped + the 3-channel separable conv fused into one dense conv
- mininet fp32 +subpix   shipped + every ConvTranspose -> 4 phase Convs + DepthToSpace
- mininet fp32/int8 two-logits  shipped without binary_margin_output: the two-class output layer
                         computing both logits instead of their difference (the form shipped before)
- mininet int8 shipped   export.pipeline.INT8_REWRITES, then the avx2 preset (U8S8, per-channel,
                         reduce_range), SELU exact (model.int8.onnx with --selu exact, or --selu auto
                         without --val)
- mininet int8 nosubpix  INT8 without the sub-pixel rewrite
- mininet int8 d2s       INT8 with the sub-pixel phases interleaved by DepthToSpace (the form
                         shipped before the channels-last row-phase interleave)
- mininet int8 nofusesep INT8 without the separable-conv fusion
- mininet int8 approx-selu  shipped INT8 + the SELU approximation (every SELU island -> a fitted
                         QLinearLeakyRelu table): model.int8.onnx of `edge-export --int8 --val DIR`
                         (--selu auto, the default) when the accuracy gate accepts it, or --selu approx
- erfnet fp32 / int8     same pipeline (the MiniNet rewrites find nothing to change in ERFNet)

Each figure carries wall-clock p50/p90/min and the process CPU time per run: on a shared machine
the wall clock includes other people's load (the load average is printed; above 2 on this
2-core machine p50 ratios are noise), the CPU time is the work done and the minimum is the
least-disturbed run. Ratios are given on all three.

Ratios (all from one interleaved run): INT8 p50 / FP32 p50, FP32 p50 / roofline (FLOPs over a
2-thread 2048^2 SGEMM rate measured here), ERFNet p50 / MiniNet p50 (each at its fastest form),
and, with a trained checkpoint, FP32 vs INT8 text IoU on ICDAR 2015 images 201-250.

    python bench/export.py [--checkpoint models/dev/mininet-text-quick.pt] [--classes 2]
                           [--rounds 10] [--per-round 5] [--spinning both|on|off] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from export.onnx_export import export_onnx, random_input, save_model  # noqa: E402
from export.pipeline import FP32_REWRITES, INT8_REWRITES  # noqa: E402
from export.rewrites import apply_rewrites  # noqa: E402
from edge.onnx_session import make_session  # noqa: E402
from export.timing import measure_side_by_side  # noqa: E402
from roofline import sgemm_gflops  # noqa: E402  (bench/roofline.py, beside this script)

SIZE = (512, 256)
SHARED = REPO.parent / "shared" / "data"


def calibration_inputs(count: int) -> tuple[list[np.ndarray], str]:
    from quantize.calibration import load_calibration_images

    folder = SHARED / "icdar2015" / "images"
    if folder.is_dir():
        held_out = {f"img_{i}.jpg" for i in range(201, 251)}
        return load_calibration_images(folder, count, SIZE, exclude=held_out), "ICDAR 2015 images 1-200"
    return [random_input(SIZE, seed=i) for i in range(count)], "random inputs (no shared data)"


def op_shares(path: Path, x: np.ndarray, runs: int = 10) -> dict[str, float]:
    """Share of kernel time per op type (ORT profiler), spinning off."""
    import collections
    import os

    with tempfile.TemporaryDirectory() as td:
        s = make_session(path, profile_prefix=str(Path(td) / "p"))
        for _ in range(runs):
            s.run(None, {"input": x})
        prof = s.end_profiling()
        events = json.load(open(prof))
        os.unlink(prof)
    agg = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            agg[e["args"]["op_name"]] += e["dur"]
    tot = sum(agg.values()) or 1
    return {k: round(100 * v / tot, 1) for k, v in agg.most_common()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=REPO / "models" / "dev" / "mininet-text-quick.pt")
    ap.add_argument("--classes", type=int, default=None, help="class count when no checkpoint (default 2)")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--per-round", type=int, default=5)
    ap.add_argument("--spinning", choices=["both", "on", "off"], default="both")
    ap.add_argument("--calib-count", type=int, default=200, help="as edge-export's default")
    ap.add_argument("--no-erfnet", action="store_true")
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--profile", action="store_true", help="also report per-op kernel-time shares")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import onnxruntime as ort
    import torch

    from mininet.macs import count_macs
    from mininet.models import get_model
    from quantize.presets import get_preset
    from quantize.static import quantize_model

    trained = args.checkpoint.is_file()
    if trained:
        from mininet.checkpoint import load_checkpoint
        mininet, meta = load_checkpoint(args.checkpoint)
        classes = int(meta["num_classes"])
    else:
        classes = args.classes or 2
        torch.manual_seed(0)
        mininet = get_model("mininet", classes).eval()
    print(f"bench/export.py: MiniNet {'from ' + str(args.checkpoint) if trained else '(untrained)'}, "
          f"{classes} classes, {SIZE[0]}x{SIZE[1]}, batch 1, 2 threads, onnxruntime {ort.__version__}", flush=True)
    from edge.host_cpu import host_line

    print(f"bench/export.py: host {host_line()}", flush=True)
    calib, calib_src = calibration_inputs(args.calib_count)
    preset = get_preset("avx2")
    results: dict = {"config": {"size": list(SIZE), "batch": 1, "threads": 2, "classes": classes,
                                "trained_checkpoint": str(args.checkpoint) if trained else None,
                                "calibration": f"{len(calib)} x {calib_src}", "preset": preset.name,
                                "onnxruntime": ort.__version__, "torch": torch.__version__,
                                "machine": platform.processor() or platform.machine()}}
    td = tempfile.TemporaryDirectory(prefix="bench-export-")
    tmp = Path(td.name)
    paths: dict[str, Path] = {}

    def build(arch: str, net) -> None:
        raw = export_onnx(net, SIZE)
        variants = {"fp32 raw": [], "fp32 shipped": FP32_REWRITES, "fp32 +fusesep": FP32_REWRITES + ["fuse_separable"],
                    "fp32 +subpix": FP32_REWRITES + ["convtranspose_to_subpixel"]}
        int8_sources = {"int8 shipped": INT8_REWRITES,
                        "int8 nosubpix": [p for p in INT8_REWRITES if not p.startswith("convtranspose_to_")],
                        "int8 d2s": [p.replace("convtranspose_to_row_phases_hidden", "convtranspose_to_subpixel_hidden")
                                     for p in INT8_REWRITES],
                        "int8 nofusesep": [p for p in INT8_REWRITES if p != "fuse_separable"]}
        if classes == 2:  # binary_margin_output changes only a two-class output layer
            variants["fp32 two-logits"] = [p for p in FP32_REWRITES if p != "binary_margin_output"]
            int8_sources["int8 two-logits"] = [p for p in INT8_REWRITES if p != "binary_margin_output"]
        if arch != "mininet":
            variants = {"fp32 raw": []}
            int8_sources = {"int8": []}
        for label, passes in variants.items():
            m = onnx_copy(raw)
            apply_rewrites(m, passes)
            paths[f"{arch} {label}"] = save_model(m, tmp / f"{arch}-{label.replace(' ', '-')}.onnx")
        for label, passes in int8_sources.items():
            m = onnx_copy(raw)
            apply_rewrites(m, passes)
            src = save_model(m, tmp / f"{arch}-{label.replace(' ', '-')}-src.onnx")
            q = tmp / f"{arch}-{label.replace(' ', '-')}.onnx"
            quantize_model(src, q, calib, preset)
            paths[f"{arch} {label}"] = q
            if arch == "mininet" and label in ("int8 shipped", "int8 d2s"):
                from quantize.selu_approx import approximate_selu
                suffix = "" if label == "int8 shipped" else " d2s"
                qa = tmp / f"{arch}-int8-approx-selu{suffix.replace(' ', '-')}.onnx"
                approximate_selu(q, qa, calib)
                paths[f"{arch} int8 approx-selu{suffix}"] = qa

    t0 = time.perf_counter()
    build("mininet", mininet)
    gflop = count_macs(mininet, (1, 3, SIZE[1], SIZE[0])).gflops
    if not args.no_erfnet:
        torch.manual_seed(0)
        build("erfnet", get_model("erfnet", classes).eval())
    print(f"built {len(paths)} models in {time.perf_counter() - t0:.0f} s; calibration: {len(calib)} x {calib_src}",
          flush=True)

    x = random_input(SIZE)
    spins = {"both": [False, True], "on": [True], "off": [False]}[args.spinning]
    results["runs"] = {}
    for spin in spins:
        load_before = os.getloadavg()[0]
        rate = sgemm_gflops(2)
        lat = measure_side_by_side(paths, x, rounds=args.rounds, per_round=args.per_round, threads=2, spinning=spin)
        rate = max(rate, sgemm_gflops(2))  # before and after: the better one is the machine's rate
        roofline_ms = gflop / rate * 1e3
        p50 = {k: v["p50_ms"] for k, v in lat.items()}
        mn_fp32 = min((k for k in p50 if k.startswith("mininet fp32")), key=p50.get)
        mn_int8 = min((k for k in p50 if k.startswith("mininet int8")), key=p50.get)
        mn_best = min((k for k in p50 if k.startswith("mininet")), key=p50.get)
        cpu = {k: v["cpu_ms_per_run"] for k, v in lat.items()}
        mins = {k: v["min_ms"] for k, v in lat.items()}
        ratios = {
            "int8_over_fp32_min": round(mins["mininet int8 shipped"] / mins["mininet fp32 shipped"], 3),
            "fp32_over_roofline_min": round(mins["mininet fp32 shipped"] / roofline_ms, 3),
            "int8_over_fp32_p50": round(p50[mn_int8] / p50[mn_fp32], 3),
            "int8_over_fp32_cpu": round(cpu[mn_int8] / cpu[mn_fp32], 3),
            "shipped_int8_over_shipped_fp32_p50": round(p50["mininet int8 shipped"] / p50["mininet fp32 shipped"], 3),
            "shipped_int8_over_shipped_fp32_cpu": round(cpu["mininet int8 shipped"] / cpu["mininet fp32 shipped"], 3),
            "approx_selu_int8_over_shipped_fp32_p50": round(p50["mininet int8 approx-selu"] / p50["mininet fp32 shipped"], 3),
            "approx_selu_int8_over_shipped_fp32_cpu": round(cpu["mininet int8 approx-selu"] / cpu["mininet fp32 shipped"], 3),
            "approx_selu_int8_over_shipped_fp32_min": round(mins["mininet int8 approx-selu"] / mins["mininet fp32 shipped"], 3),
            "shipped_fp32_over_raw_cpu": round(cpu["mininet fp32 shipped"] / cpu["mininet fp32 raw"], 3),
            # the channels-last row-phase interleave against DepthToSpace, INT8 exact and approx-selu
            "row_phases_over_d2s_int8_p50": round(p50["mininet int8 shipped"] / p50["mininet int8 d2s"], 3),
            "row_phases_over_d2s_approx_selu_p50": round(p50["mininet int8 approx-selu"]
                                                         / p50["mininet int8 approx-selu d2s"], 3),
            # one binary-logit output channel against both logits (a two-class model only)
            **({f"binary_margin_over_two_logits_{prec}_{kind}": round(d[f"mininet {prec} shipped"] / d[f"mininet {prec} two-logits"], 3)
                for prec in ("fp32", "int8") for kind, d in (("p50", p50), ("cpu", cpu))} if classes == 2 else {}),
            "fp32_over_roofline": round(p50[mn_fp32] / roofline_ms, 3),
            "best_over_roofline": round(p50[mn_best] / roofline_ms, 3),
        }
        if not args.no_erfnet:
            er_best = min((k for k in p50 if k.startswith("erfnet")), key=p50.get)
            ratios["erfnet_over_mininet_best_forms"] = round(p50[er_best] / p50[mn_best], 3)
            ratios["erfnet_fp32_over_mininet_fp32"] = round(p50["erfnet fp32 raw"] / p50[mn_fp32], 3)
            ratios["erfnet_over_mininet_best_forms_min"] = round(
                min(v for k, v in mins.items() if k.startswith("erfnet")) / min(v for k, v in mins.items() if k.startswith("mininet")), 3)
            ratios["erfnet_over_mininet_best_forms_cpu"] = round(
                min(v for k, v in cpu.items() if k.startswith("erfnet")) / min(v for k, v in cpu.items() if k.startswith("mininet")), 3)
            ratios["forms"] = {"mininet": mn_best, "erfnet": er_best}
        ratios["forms_fp32_int8"] = {"fp32": mn_fp32, "int8": mn_int8}
        results["runs"]["spinning_on" if spin else "spinning_off"] = {
            "latency": lat, "sgemm_gflops_2t": round(rate, 1), "mininet_gflop": round(gflop, 3),
            "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            "roofline_ms": round(roofline_ms, 3), "ratios": ratios}
        print(f"\nintra-op spinning {'ON' if spin else 'OFF'}; SGEMM (2 threads) {rate:.0f} GFLOP/s; MiniNet "
              f"{gflop:.3f} GFLOP -> roofline {roofline_ms:.2f} ms; load average {load_before:.1f} -> "
              f"{os.getloadavg()[0]:.1f}")
        print(f"{'model':24s} {'p50 ms':>8s} {'p90 ms':>8s} {'min ms':>8s} {'cpu ms':>8s} {'p50/roofline':>12s}")
        for k, v in lat.items():
            rl = f"{v['p50_ms'] / roofline_ms:12.2f}" if k.startswith("mininet") else f"{'':12s}"
            print(f"{k:24s} {v['p50_ms']:8.2f} {v['p90_ms']:8.2f} {v['min_ms']:8.2f} {v['cpu_ms_per_run']:8.2f} {rl}")
        print(f"INT8/FP32 p50 {ratios['int8_over_fp32_p50']} (target <= 0.5; {mn_int8} vs {mn_fp32}); "
              f"CPU-time ratio {ratios['int8_over_fp32_cpu']}; shipped/shipped p50 "
              f"{ratios['shipped_int8_over_shipped_fp32_p50']}")
        print(f"INT8/FP32 shipped on min latency {ratios['int8_over_fp32_min']}, on CPU time "
              f"{ratios['shipped_int8_over_shipped_fp32_cpu']}")
        print(f"INT8 approx SELU (the --selu auto default when the gate accepts it) / FP32 shipped: p50 {ratios['approx_selu_int8_over_shipped_fp32_p50']}, min "
              f"{ratios['approx_selu_int8_over_shipped_fp32_min']}, CPU time {ratios['approx_selu_int8_over_shipped_fp32_cpu']}")
        print(f"row-phase interleave / DepthToSpace: INT8 p50 {ratios['row_phases_over_d2s_int8_p50']}, "
              f"approx SELU p50 {ratios['row_phases_over_d2s_approx_selu_p50']}")
        if classes == 2:
            print("binary-logit output / two logits: " + ", ".join(
                f"{prec.upper()} p50 {ratios[f'binary_margin_over_two_logits_{prec}_p50']} CPU {ratios[f'binary_margin_over_two_logits_{prec}_cpu']}"
                for prec in ("fp32", "int8")))
        print(f"FP32/roofline {ratios['fp32_over_roofline']} (target <= 2.5); best form/roofline "
              f"{ratios['best_over_roofline']}; shipped FP32 min/roofline {ratios['fp32_over_roofline_min']}")
        if "erfnet_over_mininet_best_forms" in ratios:
            print(f"ERFNet/MiniNet p50 {ratios['erfnet_over_mininet_best_forms']} at {classes} classes, fastest "
                  f"forms {ratios['forms']} (target >= 8); FP32 vs FP32 {ratios['erfnet_fp32_over_mininet_fp32']}; "
                  f"best forms on min {ratios['erfnet_over_mininet_best_forms_min']}, on CPU time "
                  f"{ratios['erfnet_over_mininet_best_forms_cpu']}")

    if args.profile:
        results["op_shares_pct_spinning_off"] = {k: op_shares(paths[k], x) for k in
                                                 ("mininet fp32 raw", "mininet fp32 shipped", "mininet int8 shipped",
                                                  "mininet int8 approx-selu")}
        for k, v in results["op_shares_pct_spinning_off"].items():
            print(f"op shares {k}: {v}")
        off = results["runs"].get("spinning_off")
        if off:
            # What no graph rewrite can remove: the time inside ORT's own Conv and Selu kernels (FP32)
            # and QLinearConv kernels (INT8), at the measured p50. Everything else at zero cost would
            # still leave these.
            sh, lat = results["op_shares_pct_spinning_off"], off["latency"]
            conv_selu = sum(sh["mininet fp32 shipped"].get(op, 0.0) for op in ("Conv", "FusedConv", "Selu"))
            floors = {"fp32_conv_selu_share_pct": round(conv_selu, 1),
                      "fp32_floor_over_roofline": round(conv_selu / 100 * lat["mininet fp32 shipped"]["p50_ms"]
                                                        / off["roofline_ms"], 2)}
            qconv = sh["mininet int8 approx-selu"].get("QLinearConv", 0.0)
            er = [v["p50_ms"] for k, v in lat.items() if k.startswith("erfnet")]
            if er and qconv:
                floors["int8_approx_qlinearconv_share_pct"] = round(qconv, 1)
                floors["erfnet_over_mininet_ceiling"] = round(
                    min(er) / (qconv / 100 * lat["mininet int8 approx-selu"]["p50_ms"]), 2)
            off["floors"] = floors
            print(f"FP32 floor: Conv+Selu kernels alone are {floors['fp32_conv_selu_share_pct']} % of the shipped "
                  f"FP32 time = {floors['fp32_floor_over_roofline']} x roofline (target <= 2.5)")
            if "erfnet_over_mininet_ceiling" in floors:
                print(f"ERFNet ratio ceiling: MiniNet INT8 approx SELU's QLinearConv kernels alone "
                      f"({floors['int8_approx_qlinearconv_share_pct']} %) leave ERFNet/MiniNet at most "
                      f"{floors['erfnet_over_mininet_ceiling']} (target >= 8)")

    if trained and not args.no_accuracy and (SHARED / "icdar2015").is_dir():
        from mininet.evaluation import evaluate_folder
        acc = {}
        for label in ("mininet fp32 shipped", "mininet int8 shipped", "mininet int8 approx-selu"):
            r = evaluate_folder(str(paths[label]), SHARED / "icdar2015", ids=set(range(201, 251)), threads=2)
            acc[label] = {k: r[k] for k in ("iou", "precision", "recall", "images")}
        base = acc["mininet fp32 shipped"]["iou"]
        for label in acc:
            acc[label]["iou_drop_points"] = round(base - acc[label]["iou"], 3)
        results["accuracy_icdar2015_201_250"] = acc
        print("\ntext IoU on ICDAR 2015 images 201-250 (target: INT8 within 1 point of FP32):")
        for label, a in acc.items():
            print(f"  {label:28s} IoU {a['iou']:6.2f} %  drop {a['iou_drop_points']:+.2f}")
    elif not trained:
        print("\naccuracy: no trained checkpoint (pass --checkpoint): INT8 IoU gate not measured")

    text = json.dumps(results, indent=2)
    print("\nJSON:\n" + text)
    if args.json:
        args.json.write_text(text + "\n")
    td.cleanup()
    return 0


def onnx_copy(m):
    import onnx

    c = onnx.ModelProto()
    c.CopyFrom(m)
    return c


if __name__ == "__main__":
    sys.exit(main())
