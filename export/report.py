"""export-report.json (everything) and export-report.md (the same, for people)."""

from __future__ import annotations

import json
from pathlib import Path

from edge.durable import write_atomic

__all__ = ["write_reports", "to_markdown", "gate_states", "gates_line"]


def write_reports(report: dict, outdir: Path) -> tuple[Path, Path]:
    j, m = outdir / "export-report.json", outdir / "export-report.md"
    write_atomic(j, json.dumps(report, indent=2, sort_keys=False, default=str) + "\n")
    write_atomic(m, to_markdown(report))
    return j, m


def gate_states(report: dict) -> dict[str, str]:
    """Each gate of an export as "passed", "failed" or "not run" (the report's, the console's and
    the Markdown's one wording)."""
    states = {"parity": "passed" if report["parity_fp32_vs_torch"]["passed"] else "failed"}
    if "int8" in report:
        acc = report.get("accuracy", {})
        states["int8_accuracy"] = ("not run" if "skipped" in acc or not acc
                                   else "passed" if acc.get("passed") else "failed")
    return states


def gates_line(report: dict) -> str:
    """``parity passed, INT8 accuracy not run (no --val folder given)``."""
    names = {"parity": "parity", "int8_accuracy": "INT8 accuracy"}
    why = {"int8_accuracy": report.get("accuracy", {}).get("skipped")}
    parts = []
    for k, v in (report.get("gates") or gate_states(report)).items():
        reason = why.get(k) if v == "not run" else None
        parts.append(f"{names.get(k, k)} {v}" + (f" ({reason.split(':')[0]})" if reason else ""))
    return ", ".join(parts)


def _gates(r: dict) -> str:
    if r.get("gates_passed") is False:
        return "**FAILED**: " + "; ".join(r.get("gate_failures", [])) + f" ({gates_line(r)})"
    return ("all passed: " if r.get("gates_passed") else "") + gates_line(r)


def _row(*cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def to_markdown(r: dict) -> str:
    out = [f"# Export report: {Path(r['checkpoint']).name}", ""]
    out += [f"- architecture: {r['architecture']}, {r['num_classes']} classes {r['class_names']}",
            f"- input: {r['input_size'][0]}x{r['input_size'][1]} (WxH), batch {r['batch']}, opset {r.get('opset')}",
            f"- model hash {r['model_hash'][:16]}…, config hash {str(r.get('config_hash'))[:16]}…",
            f"- versions: {', '.join(f'{k} {v}' for k, v in r['versions'].items())}",
            f"- gates: {_gates(r)}",
            ""]
    out += ["## Files", "", _row("file", "size (MB)", "nodes"), _row("---", "---", "---"),
            _row("model.onnx", r["fp32"]["size_mb"], r["fp32"]["nodes"])]
    if "int8" in r:
        out.append(_row("model.int8.onnx", r["int8"]["size_mb"], ""))
    out.append("")
    rw = r["rewrites_fp32"]
    out += ["## Graph rewrites (FP32)", "",
            f"Passes {rw['passes']}: sites {rw['sites']}; nodes {rw['nodes_before']} -> {rw['nodes_after']}; "
            f"max |Δ| vs the raw export {rw['max_abs_diff_vs_raw_export']} (relative {rw['relative']}, "
            f"tolerance {rw['tolerance_relative']}).", ""]
    p = r["parity_fp32_vs_torch"]
    out += ["## Parity FP32 ONNX vs PyTorch", "",
            f"{p['images']} images from {p['source']}: max |Δlogit| {p['max_abs_logit_diff']} "
            f"(logits up to {p['max_abs_logit']}), argmax agreement {p['argmax_agreement_pct']} % "
            f"(gate ≥ {p['gate_argmax_agreement_min_pct']} %: {'pass' if p['passed'] else 'FAIL'}).", ""]
    if "int8" in r:
        q = r["int8"]
        pr = q["preset"]
        out += ["## INT8", "",
                f"Preset **{pr['name']}** ({pr['description']}): activations {pr['activation_type']}, weights "
                f"{pr['weight_type']}, per-channel {pr['per_channel']}, reduce_range {pr['reduce_range']}, "
                f"calibration {q.get('calibration_method', pr['calibration_method'])}"
                f"{' ' + str(q['calibration_percentile']) if 'calibration_percentile' in q else ''} on "
                f"{q['calibration_images']} images; op types quantized "
                f"{q['op_types_quantized']}; excluded nodes {q['nodes_excluded'] or 'none'}"
                + (f"; kept FP32 by the preset (the convolution reading the input): {q['nodes_kept_fp32_by_preset']}"
                   if q.get("nodes_kept_fp32_by_preset") else "") + ".", ""]
        sa = q.get("selu_approximation")
        if sa:
            out += [f"SELU approximation (`--selu {r.get('selu_mode', 'approx')}`): {sa['nodes']} SELU islands (DQ → Selu → Q) rewritten to "
                    "DQ(scale·γ) → LeakyRelu(s) → Q, which ORT fuses into QLinearLeakyRelu (one uint8 table); s "
                    "and the floor fitted per node on the calibration images. Output-code RMS error vs the float SELU: mean "
                    f"{sa.get('mean_rms_code_error')}, worst {sa.get('max_rms_code_error')} codes. This is an "
                    "approximation of the trained network: the accuracy gate below is what accepts it.", ""]
        elif q.get("selu") == "none":
            out += ["No SELU in this model: nothing to approximate (`--selu` does not apply).", ""]
        elif q.get("selu") == "exact":
            out += [f"SELU exact (`--selu {r.get('selu_mode', 'exact')}`): each SELU runs as ORT's float Selu between "
                    "a DequantizeLinear and a QuantizeLinear"
                    + (" (no --val: the approximation is only taken where the accuracy gate can accept it)."
                       if r.get("selu_mode") == "auto" and "accuracy" in r and "skipped" in r["accuracy"] else "."), ""]
        ae = q.get("auto_exclude")
        if ae and len(ae["attempts"]) == 1 and ae["attempts"][0]["passed"]:
            out += [f"Automatic exclusion (`--auto-exclude {ae['max_nodes']}`): not needed, the first attempt "
                    "passed the accuracy gate.", ""]
        elif ae:
            fell_back = any(a.get("then_exact_selu") for a in ae["attempts"])
            out += [f"Automatic exclusion (`--auto-exclude {ae['max_nodes']}`): while the accuracy gate failed, "
                    + ("first the SELU approximation was dropped (`--selu auto`), then " if fell_back else "")
                    + "the quantized node whose FP32 form alone raised the INT8 logits' SQNR (vs FP32, on calibration "
                    "images) most was kept FP32, and the model re-quantized and re-checked. Attempt "
                    f"{ae['chosen_attempt']} is shipped.", "",
                    _row("attempt", "SELU", "nodes kept FP32", "INT8 text IoU %", "drop (points)",
                         "drop 95 % interval", "gate", "then"),
                    _row(*["---"] * 8)]
            base = ae.get("sensitivity", {}).get("baseline_sqnr_db")
            for i, a in enumerate(ae["attempts"], 1):
                nxt = a.get("then_excluded")
                why = (f"keep {nxt['node']} ({nxt['op_type']}) FP32: logits SQNR {base} → {nxt['sqnr_db']} dB alone "
                       "in FP32" if nxt else "exact SELU" if a.get("then_exact_selu") else "")
                ci = a.get("text_iou_drop_95")
                out.append(_row(i, a.get("selu", "exact"), ", ".join(a["excluded"]) or "none", a["int8_iou"],
                                a["text_iou_drop_points"], f"{ci[0]} to {ci[1]}" if ci else "",
                                "pass" if a["passed"] else "FAIL", why))
            out.append("")
        if "rewrites_int8_source" in r:
            rs = r["rewrites_int8_source"]
            out += [f"INT8 source graph rewrites {rs['passes']}: sites {rs['sites']}, max |Δ| vs raw "
                    f"{rs['max_abs_diff_vs_raw_export']}.", ""]
        pi = r.get("parity_int8_vs_fp32")
        if pi:
            out += [f"INT8 vs FP32 logits on {pi['images']} images: max |Δlogit| {pi['max_abs_logit_diff']}, "
                    f"argmax agreement {pi['argmax_agreement_pct']} %, mIoU of the INT8 label maps against the FP32 "
                    f"ones {pi['label_miou_pct']} % (all {r['num_classes']} classes).", ""]
        c = r["coverage"]
        out += ["### Coverage after ONNX Runtime optimisation (ORT_ENABLE_ALL, CPU EP)", "",
                f"{c['int8_nodes']} nodes run INT8, {c['fp32_nodes']} run FP32 ({100 * c['int8_share']:.1f} % INT8); "
                f"{c['qdq_conversion_nodes']} Quantize/Dequantize nodes remain at run time.", "",
                _row("runs INT8", "count"), _row("---", "---")]
        out += [_row(k, v) for k, v in c["int8_by_op"].items()]
        out += ["", _row("stays FP32", "count", "why"), _row("---", "---", "---")]
        out += [_row(k, v, c["fp32_reasons"].get(k, "")) for k, v in c["fp32_by_op"].items()]
        out.append("")
        le = r.get("layer_error", {})
        out += ["### Per-layer quantization error (onnxruntime.quantization.qdq_loss_debug)", ""]
        if "error" in le:
            out += [f"not available: {le['error']}", ""]
        elif le:
            out += [f"{le['activations']} activation tensors, median SQNR vs FP32 {le['median_xmodel_sqnr_db']} dB. "
                    "Worst (lowest SQNR; xmodel = INT8 model vs FP32 model at this tensor, qdq = this tensor's own "
                    "Q/DQ round trip):", "", _row("tensor", "xmodel SQNR (dB)", "qdq SQNR (dB)"),
                    _row("---", "---", "---")]
            out += [_row(a["tensor"], a["xmodel_sqnr_db"], a["qdq_sqnr_db"]) for a in le["worst_activations"]]
            if le.get("suggested_exclude_nodes"):
                out += ["", "If the accuracy gate fails, try keeping the nodes whose own quantization loses most in "
                        f"FP32: `--exclude-nodes {','.join(le['suggested_exclude_nodes'])}`."]
            out += ["", _row("weight", "SQNR (dB)"), _row("---", "---")]
            out += [_row(w["weight"], w["sqnr_db"]) for w in le["worst_weights"][:6]]
            out.append("")
        a = r.get("accuracy", {})
        out += ["### Accuracy gate", ""]
        if "skipped" in a:
            out += [a["skipped"], ""]
        elif a:
            out += [_row("model", "text IoU %", "precision %", "recall %", "images"), _row(*["---"] * 5)]
            out += [_row(k, a[k]["iou"], a[k]["precision"], a[k]["recall"], a[k]["images"]) for k in ("fp32", "int8")]
            ci = a.get("text_iou_drop_95") or [a["text_iou_drop_points"]] * 2
            out += ["", f"Drop {a['text_iou_drop_points']} points, 95 % paired bootstrap interval over the images "
                    f"{ci[0]} to {ci[1]}; the gate takes the upper end (limit {a['max_iou_drop']}): "
                    f"{'pass' if a['passed'] else 'FAIL'}. Folder {a['folder']}, images {a['ids'] or 'all'}.", ""]
    lat = r.get("latency", {})
    if lat:
        out += ["## Quick latency (this machine, 2 intra-op threads, spinning off, interleaved)", "",
                _row("model", "p50 ms", "p90 ms", "min ms", "CPU ms/run", "runs"), _row(*["---"] * 6)]
        out += [_row(k, v["p50_ms"], v["p90_ms"], v["min_ms"], v["cpu_ms_per_run"], v["n"])
                for k, v in lat.items() if isinstance(v, dict)]
        out += ["", f"Load average during the run: {lat.get('load_average_1min')} (on a busy machine the wall clock "
                "includes other programs; CPU time per run is the work done)."]
        if "int8_over_fp32_p50" in lat:
            out += ["", f"INT8 / FP32: p50 {lat['int8_over_fp32_p50']}, CPU time {lat['int8_over_fp32_cpu']}. "
                    "For target figures use bench/export.py."]
        out.append("")
    return "\n".join(out) + "\n"
