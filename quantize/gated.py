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

The gate itself is :func:`passes_gate`: the FP32 -> INT8 text IoU drop on the validation images,
with a 95 % paired bootstrap interval over those images (``edge.evaluation.bootstrap``), must have
its upper end at most ``max_iou_drop`` points. A point estimate cannot gate a point: on 50 images
an approximation that measured -0.02 points dropped 1.7 on 250 unseen ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import onnx

from edge.durable import write_atomic
from edge.evaluation.bootstrap import paired_iou_difference
from quantize.presets import QuantPreset

__all__ = ["SELU_MODES", "passes_gate", "GatedResult", "quantize_gated"]

# "approx": each SELU island becomes a fitted uint8 lookup (quantize.selu_approx, ~1.7x faster
# INT8); "exact": ORT's float Selu between Q/DQ; "auto": the approximation only where the accuracy
# gate can accept it (an evaluator given), exact SELU when it fails.
SELU_MODES = ("auto", "approx", "exact")


def passes_gate(drop_upper_points: float, max_iou_drop: float) -> bool:
    """The accuracy gate: the upper end of the 95 % interval of FP32 - INT8 text IoU (points) is at
    most ``max_iou_drop``."""
    return drop_upper_points <= max_iou_drop


def iou_drop(fp32: dict, int8: dict, boot: int = 4000) -> dict:
    """FP32 - INT8 text IoU in points with its 95 % paired bootstrap interval, from two
    evaluations of the same images that carry ``per_image_counts``."""
    d = paired_iou_difference(int8["per_image_counts"], fp32["per_image_counts"], boot)
    return {"drop": round(d["delta"], 3), "drop_95": [round(d["lo"], 3), round(d["hi"], 3)], "bootstrap": boot}


def _without_counts(acc: dict | None) -> dict | None:
    return None if acc is None else {k: v for k, v in acc.items() if k != "per_image_counts"}


@dataclass
class GatedResult:
    attempts: list[dict]            # per attempt: excluded, int8_iou, text_iou_drop_points, text_iou_drop_95,
    #                                 passed, path, qinfo, accuracy, and "next" (what the following attempt changed)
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
                          "text_iou_drop_points": a["text_iou_drop_points"],
                          "text_iou_drop_95": a["text_iou_drop_95"], "passed": a["passed"],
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
    validation images with ``per_image_counts`` (None: no gate, one attempt); ``float_path`` is the
    FP32 model it is compared
    with. ``stamp(model, extra)`` writes the exported model's metadata plus ``extra`` (the preset,
    the SELU approximation) into each attempt."""
    from quantize.static import quantize_model

    excluded = list(exclude_nodes)
    attempts: list[dict] = []
    fp32_acc: dict | None = None         # with per-image counts
    sensitivity: dict | None = None
    ranked: list[dict] = []
    # A model without SELU (e.g. mininet-relu) has nothing to approximate: no approximation
    # attempt, no "exact SELU" retry, no SELU metadata.
    has_selu = any(n.op_type == "Selu" for n in onnx.load(str(source)).graph.node)
    approx = has_selu and (selu == "approx" or (selu == "auto" and evaluate is not None))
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
        qinfo["selu"] = "approx" if approx else "exact" if has_selu else "none"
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
        gap = iou_drop(fp32_acc, acc) if acc else None
        att = {"excluded": list(excluded), "int8_iou": acc["iou"] if acc else None,
               "text_iou_drop_points": gap["drop"] if gap else None, "text_iou_drop_95": gap["drop_95"] if gap else None,
               "passed": None if gap is None else passes_gate(gap["drop_95"][1], max_iou_drop), "path": out_k,
               "qinfo": qinfo, "accuracy": _without_counts(acc)}
        attempts.append(att)
        if gap is not None:
            log(f"int8 attempt {k + 1}: SELU {qinfo['selu']}, {len(excluded)} node(s) kept FP32"
                f"{' (' + ', '.join(excluded) + ')' if excluded else ''}: text IoU {acc['iou']:.2f} % "
                f"(drop {gap['drop']:.2f} points, 95 % interval {gap['drop_95'][0]:.2f} to {gap['drop_95'][1]:.2f}; "
                f"{'passes' if att['passed'] else 'fails'}: upper end <= {max_iou_drop})")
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
                                           excluded=qinfo["nodes_fp32"])
            ranked = [r for r in sensitivity["ranking"] if r["gain_db"] > 0]
        pick = next((r for r in ranked if r["node"] not in qinfo["nodes_fp32"]), None)
        if pick is None:
            break
        att["next"] = pick
        log(f"int8: keeping {pick['node']} ({pick['op_type']}) FP32: INT8 logits SQNR "
            f"{sensitivity['baseline_sqnr_db']} -> {pick['sqnr_db']} dB with it in FP32 alone")
        excluded.append(pick["node"])
    best = next((a for a in attempts if a["passed"]), None) or min(
        attempts, key=lambda a: (a["text_iou_drop_95"][1] if a["text_iou_drop_95"] is not None else 0.0,
                                 len(a["excluded"])))
    return GatedResult(attempts, best, _without_counts(fp32_acc), sensitivity, pre)
