"""INT8 behind an accuracy gate: quantize → check the gate → keep the costliest node FP32 → again.

The orchestration of the INT8 tools, as ORT's ``quantize.py`` is of its calibrator and quantizers:
``calibration`` (inputs), ``static`` (quantize_static with a preset), ``selu_approx`` (the SELU
lookup), ``sensitivity`` (which node costs the logits most), ``ops`` (the per-op table).
``edge-export --int8`` calls :func:`quantize_gated` and reports what it returns.

The loop: with ``selu="auto"`` the first attempt approximates SELU, and a failing gate first
drops the approximation. While the gate still fails and ``auto_exclude`` allows, the next
quantized node is kept FP32, ranked by measured sensitivity (logits SQNR gained with that node
alone in FP32, on calibration images), and the gate is checked again. Calibration runs once (its
tensor ranges are cached). The first passing attempt is shipped, else the one with the smallest
drop (fewest exclusions on ties).

The gate itself is :func:`passes_gate`: text IoU may drop at most ``max_iou_drop`` points against
the FP32 model on the validation images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import onnx

from edge.durable import write_atomic
from quantize.presets import QuantPreset

__all__ = ["SELU_MODES", "passes_gate", "GatedResult", "quantize_gated"]

# "approx": each SELU island becomes a fitted uint8 lookup (quantize.selu_approx, ~1.7x faster
# INT8); "exact": ORT's float Selu between Q/DQ; "auto": the approximation only where the accuracy
# gate can accept it (an evaluator given), exact SELU when it fails.
SELU_MODES = ("auto", "approx", "exact")


def passes_gate(drop_points: float, max_iou_drop: float) -> bool:
    """The accuracy gate: INT8 text IoU at most ``max_iou_drop`` points below FP32's."""
    return drop_points <= max_iou_drop


@dataclass
class GatedResult:
    attempts: list[dict]            # per attempt: excluded, int8_iou, text_iou_drop_points, passed, path, qinfo,
    #                                 accuracy, and "next" (what the following attempt changed)
    best: dict                      # the attempt to ship
    fp32_accuracy: dict | None      # the FP32 model on the validation images (None: no gate)
    sensitivity: dict | None        # measured once, when the gate first failed
    preprocessed: Path              # the float model the attempts were quantized from (same node names)

    def report(self, max_nodes: int) -> dict:
        """The export report's ``int8.auto_exclude`` record."""
        s = self.sensitivity
        return {
            "max_nodes": max_nodes, "chosen_attempt": self.attempts.index(self.best) + 1,
            **({"sensitivity": {"baseline_sqnr_db": s["baseline_sqnr_db"], "images": s["images"],
                                "top": s["ranking"][:8]}} if s else {}),
            "attempts": [{"selu": a["qinfo"]["selu"], "excluded": a["excluded"], "int8_iou": a["int8_iou"],
                          "text_iou_drop_points": a["text_iou_drop_points"], "passed": a["passed"],
                          **({"then_exact_selu": True} if a.get("next") == {"selu": "exact"} else
                             {"then_excluded": a["next"]} if "next" in a else {})} for a in self.attempts]}


def quantize_gated(source: Path, workdir: Path, calib: list, preset: QuantPreset, *, float_path: Path,
                   stamp: Callable[[onnx.ModelProto, dict[str, str]], None],
                   evaluate: Callable[[Path, str], dict] | None = None, selu: str = "auto",
                   exclude_nodes: list[str] = (), auto_exclude: int = 4, max_iou_drop: float = 1.0,
                   calib_method: str | None = None, calib_percentile: float | None = None,
                   log: Callable[[str], Any] = print) -> GatedResult:
    """Quantize ``source`` (FP32 ONNX) with ``preset`` until the gate passes or nothing is left to try.

    ``workdir`` holds the attempts (``model.int8.<k>.onnx``), the pre-processed float model and the
    cached calibration ranges. ``evaluate(path, label)`` gives a model's text IoU etc. on the
    validation images (None: no gate, one attempt); ``float_path`` is the FP32 model it is compared
    with. ``stamp(model, extra)`` writes the exported model's metadata plus ``extra`` (the preset,
    the SELU approximation) into each attempt."""
    from quantize.static import quantize_model

    excluded = list(exclude_nodes)
    attempts: list[dict] = []
    fp32_acc: dict | None = None
    sensitivity: dict | None = None
    ranked: list[dict] = []
    approx = selu == "approx" or (selu == "auto" and evaluate is not None)
    pre, cache = workdir / "int8-source.pre.onnx", workdir / "calibration-ranges.json"
    while True:
        k = len(attempts)
        out_k = workdir / f"model.int8.{k}.onnx"
        qinfo = quantize_model(source, out_k, calib, preset, nodes_to_exclude=excluded, preprocessed=pre,
                               calibration_method=calib_method, percentile=calib_percentile,
                               calibration_cache=cache)
        if approx:
            from quantize.selu_approx import approximate_selu
            qinfo["selu_approximation"] = approximate_selu(out_k, out_k, calib)
        qinfo["selu"] = "approx" if approx else "exact"
        q = onnx.load(str(out_k))
        extra_meta = {"quantization_preset": preset.name}
        if approx:
            extra_meta["selu_approximation"] = "leakyrelu-fitted"
        stamp(q, extra_meta)
        onnx.checker.check_model(q)
        write_atomic(out_k, q.SerializeToString())
        acc = None
        if evaluate is not None:
            if fp32_acc is None:
                fp32_acc = evaluate(float_path, "fp32")
            acc = evaluate(out_k, "int8")
        drop = round(fp32_acc["iou"] - acc["iou"], 3) if acc else None
        att = {"excluded": list(excluded), "int8_iou": acc["iou"] if acc else None, "text_iou_drop_points": drop,
               "passed": None if acc is None else passes_gate(drop, max_iou_drop), "path": out_k, "qinfo": qinfo,
               "accuracy": acc}
        attempts.append(att)
        if acc is not None:
            log(f"int8 attempt {k + 1}: SELU {qinfo['selu']}, {len(excluded)} node(s) kept FP32"
                f"{' (' + ', '.join(excluded) + ')' if excluded else ''}: text IoU {acc['iou']:.2f} % "
                f"(drop {drop:.2f} points)")
        if approx and selu == "auto" and att["passed"] is False:
            log("int8: the SELU approximation fails the accuracy gate; quantizing again with exact SELU")
            att["next"] = {"selu": "exact"}
            approx = False
            continue
        added = len(excluded) - len(exclude_nodes)
        if acc is None or att["passed"] or added >= auto_exclude:
            break
        if sensitivity is None:
            from quantize.sensitivity import node_sensitivity
            log("int8: accuracy gate fails; measuring which quantized node costs the logits most "
                "(each kept FP32 alone, on calibration images)")
            step = max(1, len(calib) // 4)
            sensitivity = node_sensitivity(pre, out_k, calib[::step][:4], qinfo["op_types_quantized"],
                                           excluded=excluded)
            ranked = [r for r in sensitivity["ranking"] if r["gain_db"] > 0]
        pick = next((r for r in ranked if r["node"] not in excluded), None)
        if pick is None:
            break
        att["next"] = pick
        log(f"int8: keeping {pick['node']} ({pick['op_type']}) FP32: INT8 logits SQNR "
            f"{sensitivity['baseline_sqnr_db']} -> {pick['sqnr_db']} dB with it in FP32 alone")
        excluded.append(pick["node"])
    best = next((a for a in attempts if a["passed"]), None) or min(
        attempts, key=lambda a: (a["text_iou_drop_points"] if a["text_iou_drop_points"] is not None else 0.0,
                                 len(a["excluded"])))
    return GatedResult(attempts, best, fp32_acc, sensitivity, pre)
