"""edge-export as a user runs it: outputs, metadata, reports, gates and one-line errors.

Fixtures are checkpoints in the training engineer's format (mininet.checkpoint) built from an
untrained MiniNet, at a small input size to keep the suite fast.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import onnx
import pytest
import torch

from edge.contract import (
    META_ARCHITECTURE, META_CLASS_NAMES, META_CONFIG_HASH, META_INPUT_HEIGHT, META_INPUT_WIDTH, META_METRICS,
    META_MODEL_HASH, META_PRECISION, INPUT_CONTRACT,
)
from export.cli import main
from edge.onnx_session import make_session
from mininet.checkpoint import save_checkpoint, state_dict_sha256
from mininet.models import MiniNet

SIZE = "128x64"


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    torch.manual_seed(0)
    net = MiniNet(2)
    ckpt = save_checkpoint(root / "net.pt", {
        "arch": "mininet", "num_classes": 2, "class_names": ["background", "text"], "input_size": [128, 64],
        "model": net.state_dict(), "config": {"lr": 0.001}, "metrics": {"iou": 12.5}, "iteration": 7})
    rng = np.random.default_rng(0)
    # Calibration images and a 2-image ICDAR-layout validation folder (quads in gt files).
    calib = root / "calib"
    calib.mkdir()
    val = root / "val"
    (val / "images").mkdir(parents=True)
    (val / "gt").mkdir()
    for i in range(1, 5):
        img = (rng.random((90, 160, 3)) * 255).astype(np.uint8)
        cv2.putText(img, "TEXT", (10, 60), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 3)
        cv2.imwrite(str(calib / f"frame_{i}.png"), img)
        if i <= 2:
            cv2.imwrite(str(val / "images" / f"img_{i}.jpg"), img)
            (val / "gt" / f"gt_img_{i}.txt").write_text("10,25,120,25,120,65,10,65,TEXT\n", encoding="utf-8")
    return {"root": root, "ckpt": ckpt, "net": net, "calib": calib, "val": val}


def _one_line_error(capsys, *words):
    lines = capsys.readouterr().err.strip().splitlines()
    # progress lines may come first (stderr); the error is one line, the last, and no traceback
    assert [line for line in lines if ": error:" in line] == lines[-1:], lines
    assert not any("Traceback" in line for line in lines)
    err = lines[-1]
    assert err.startswith("edge-export: error:")
    for w in words:
        assert w in err, err
    return err


@pytest.fixture(scope="module")
def int8_run(work):
    out = work["root"] / "out-int8"
    rc = main([str(work["ckpt"]), "-o", str(out), "--int8", "--selu", "exact", "--calib", str(work["calib"]),
               "--calib-count", "4", "--val", str(work["val"]), "--val-ids", "1-2", "--input-size", SIZE,
               "--runs", "10"])
    return rc, out


@pytest.mark.slow
def test_int8_export_writes_both_models_and_reports(work, int8_run):
    rc, out = int8_run
    assert rc == 0
    for name in ("model.onnx", "model.int8.onnx", "export-report.json", "export-report.md"):
        assert (out / name).is_file(), name
    assert not list(out.glob("*.data")), "weights must be inline"
    fp32 = onnx.load(str(out / "model.onnx"))
    onnx.checker.check_model(fp32, full_check=True)
    assert fp32.opset_import[0].version >= 17
    meta = {p.key: p.value for p in fp32.metadata_props}
    assert meta[META_ARCHITECTURE] == "mininet"
    assert json.loads(meta[META_CLASS_NAMES]) == ["background", "text"]
    assert (meta[META_INPUT_WIDTH], meta[META_INPUT_HEIGHT]) == ("128", "64")
    assert meta[META_MODEL_HASH] == state_dict_sha256(work["net"].state_dict())
    assert len(meta[META_CONFIG_HASH]) == 64
    assert json.loads(meta[META_METRICS]) == {"iou": 12.5}
    assert meta[META_PRECISION] == "fp32"
    for k, v in INPUT_CONTRACT.to_metadata().items():
        assert meta[k] == v
    q = onnx.load(str(out / "model.int8.onnx"))
    qmeta = {p.key: p.value for p in q.metadata_props}
    assert qmeta[META_PRECISION] == "int8" and qmeta["quantization_preset"] == "avx2"
    assert (out / "model.int8.onnx").stat().st_size < 0.5 * (out / "model.onnx").stat().st_size

    rep = json.loads((out / "export-report.json").read_text())
    assert rep["gates_passed"] is True
    assert rep["parity_fp32_vs_torch"]["argmax_agreement_pct"] >= 99.9
    assert rep["parity_fp32_vs_torch"]["source"].endswith("images")  # real images, not random
    cov = rep["coverage"]
    assert cov["int8_by_op"].get("QLinearConv", 0) > 50
    # sub-pixel form: every upsampling but the full-resolution logits layer is INT8
    assert cov["fp32_by_op"].get("ConvTranspose") == 1
    assert "Selu" in cov["fp32_reasons"]
    le = rep["layer_error"]
    assert le["worst_activations"] and le["worst_weights"]
    assert le["suggested_exclude_nodes"]
    # the suggestion is usable as given: re-quantizing with it keeps those nodes FP32 (below)
    work["suggested"] = le["suggested_exclude_nodes"]
    acc = rep["accuracy"]
    assert acc["fp32"]["images"] == 2 and acc["text_iou_drop_points"] == pytest.approx(
        acc["fp32"]["iou"] - acc["int8"]["iou"], abs=1e-3)
    # the gate judges the upper end of the drop's paired bootstrap interval, and says so
    lo, hi = acc["text_iou_drop_95"]
    assert lo <= acc["text_iou_drop_points"] <= hi and acc["passed"] == (hi <= acc["max_iou_drop"])
    assert "per_image_counts" not in acc["fp32"]
    assert rep["latency"]["fp32"]["intra_op_spinning"] is False and rep["latency"]["int8"]["threads"] == 2
    md = (out / "export-report.md").read_text()
    assert f"95 % paired bootstrap interval over the images {lo} to {hi}" in md
    for heading in ("Parity", "Coverage after ONNX Runtime optimisation", "Per-layer quantization error",
                    "Accuracy gate", "Quick latency"):
        assert heading in md

    x = np.random.default_rng(0).random((1, 3, 64, 128), dtype=np.float32) - 0.5
    y = make_session(out / "model.int8.onnx").run(None, {"input": x})[0]
    assert y.shape == (1, 1, 64, 128) and np.isfinite(y).all()  # two classes: one binary-logit channel


@pytest.mark.slow
def test_accuracy_gate_failure_exits_nonzero_and_keeps_the_report(work, int8_run, capsys):
    out = work["root"] / "out-gate"
    excluded = work.get("suggested") or []
    rc = main([str(work["ckpt"]), "-o", str(out), "--int8", "--selu", "exact", "--calib", str(work["calib"]),
               "--calib-count", "2", "--val", str(work["val"]), "--val-ids", "1-2", "--input-size", SIZE,
               "--runs", "10", "--max-iou-drop", "-1000", "--exclude-nodes", ",".join(excluded),
               "--auto-exclude", "0"])
    assert rc == 1  # a gate failed (docs/cli.md)
    _one_line_error(capsys, "accuracy gate failed", "--max-iou-drop")
    rep = json.loads((out / "export-report.json").read_text())
    assert rep["gates_passed"] is False and rep["accuracy"]["passed"] is False
    assert (out / "model.int8.onnx").is_file()
    assert rep["int8"]["nodes_excluded"] == excluded
    if excluded:  # an excluded node has no Q/DQ around it: fewer INT8 kernels than before
        before = json.loads((work["root"] / "out-int8" / "export-report.json").read_text())["coverage"]
        assert rep["coverage"]["int8_nodes"] < before["int8_nodes"]


@pytest.mark.slow
def test_auto_exclude_keeps_the_most_sensitive_nodes_fp32_until_the_gate_passes_or_n(work, int8_run, capsys):
    # An unreachable gate: the loop must run its N rounds, each adding the node measured to cost
    # the logits most, re-quantizing and re-checking; the best attempt ships and the report says why.
    out = work["root"] / "out-auto"
    rc = main([str(work["ckpt"]), "-o", str(out), "--int8", "--selu", "exact", "--calib", str(work["calib"]),
               "--calib-count", "4", "--val", str(work["val"]), "--val-ids", "1-2", "--input-size", SIZE,
               "--runs", "10", "--max-iou-drop", "-1000", "--auto-exclude", "2"])
    assert rc == 1  # a gate failed (docs/cli.md)
    _one_line_error(capsys, "accuracy gate failed", "--auto-exclude 2 tried 2 node(s) in FP32")
    rep = json.loads((out / "export-report.json").read_text())
    ae = rep["int8"]["auto_exclude"]
    attempts = ae["attempts"]
    assert [len(a["excluded"]) for a in attempts] == [0, 1, 2]
    assert attempts[2]["excluded"][:1] == attempts[1]["excluded"]
    top = ae["sensitivity"]["top"]
    assert attempts[1]["excluded"] == [top[0]["node"]] and top[0]["gain_db"] >= top[-1]["gain_db"]
    assert all(a["passed"] is False for a in attempts)
    chosen = attempts[ae["chosen_attempt"] - 1]
    assert chosen["text_iou_drop_95"][1] == min(a["text_iou_drop_95"][1] for a in attempts)
    assert rep["int8"]["nodes_excluded"] == chosen["excluded"]
    assert rep["accuracy"]["int8"]["iou"] == chosen["int8_iou"]
    md = (out / "export-report.md").read_text()
    assert "Automatic exclusion (`--auto-exclude 2`)" in md and top[0]["node"] in md
    # a passing gate stops at the first attempt
    first = json.loads((work["root"] / "out-int8" / "export-report.json").read_text())["int8"]
    assert len(first["auto_exclude"]["attempts"]) == 1 and first["nodes_excluded"] == []


@pytest.mark.slow
def test_approx_selu_turns_every_selu_island_into_a_uint8_lookup(work, int8_run):
    out = work["root"] / "out-approx"
    rc = main([str(work["ckpt"]), "-o", str(out), "--int8", "--selu", "approx", "--calib", str(work["calib"]),
               "--calib-count", "4", "--val", str(work["val"]), "--val-ids", "1-2", "--input-size", SIZE,
               "--runs", "10", "--max-iou-drop", "100"])
    assert rc == 0
    rep = json.loads((out / "export-report.json").read_text())
    before = json.loads((work["root"] / "out-int8" / "export-report.json").read_text())["coverage"]
    cov = rep["coverage"]
    sa = rep["int8"]["selu_approximation"]
    assert sa["nodes"] == before["fp32_by_op"]["Selu"] > 0
    assert "Selu" not in cov["fp32_by_op"] and cov["int8_by_op"]["QLinearLeakyRelu"] == sa["nodes"]
    assert cov["qdq_conversion_nodes"] < before["qdq_conversion_nodes"]
    assert all(0 < site["slope_over_alpha"] <= 1 for site in sa["sites"])
    q = onnx.load(str(out / "model.int8.onnx"))
    assert {p.key: p.value for p in q.metadata_props}["selu_approximation"] == "leakyrelu-fitted"
    assert "SELU approximation (`--selu approx`)" in (out / "export-report.md").read_text()
    assert rep["int8"]["selu"] == "approx"


@pytest.mark.slow
def test_selu_auto_takes_the_approximation_when_the_gate_accepts_it(work, int8_run):
    out = work["root"] / "out-auto-pass"
    rc = main([str(work["ckpt"]), "-o", str(out), "--int8", "--calib", str(work["calib"]), "--calib-count", "4",
               "--val", str(work["val"]), "--val-ids", "1-2", "--input-size", SIZE, "--runs", "10",
               "--max-iou-drop", "100"])
    assert rc == 0
    rep = json.loads((out / "export-report.json").read_text())
    assert rep["selu_mode"] == "auto" and rep["int8"]["selu"] == "approx"
    assert "Selu" not in rep["coverage"]["fp32_by_op"]
    assert [a["selu"] for a in rep["int8"]["auto_exclude"]["attempts"]] == ["approx"]


@pytest.mark.slow
def test_selu_auto_falls_back_to_exact_selu_before_excluding_nodes(work, int8_run, capsys):
    # An unreachable gate: auto first drops the SELU approximation, then keeps nodes FP32.
    out = work["root"] / "out-auto-fallback"
    rc = main([str(work["ckpt"]), "-o", str(out), "--int8", "--calib", str(work["calib"]), "--calib-count", "4",
               "--val", str(work["val"]), "--val-ids", "1-2", "--input-size", SIZE, "--runs", "10",
               "--max-iou-drop", "-1000", "--auto-exclude", "1"])
    assert rc == 1  # a gate failed (docs/cli.md)
    _one_line_error(capsys, "accuracy gate failed")
    rep = json.loads((out / "export-report.json").read_text())
    attempts = rep["int8"]["auto_exclude"]["attempts"]
    assert [(a["selu"], len(a["excluded"])) for a in attempts] == [("approx", 0), ("exact", 0), ("exact", 1)]
    assert attempts[0]["then_exact_selu"] is True and "then_excluded" in attempts[1]
    chosen = attempts[rep["int8"]["auto_exclude"]["chosen_attempt"] - 1]
    assert rep["int8"]["selu"] == chosen["selu"]
    md = (out / "export-report.md").read_text()
    assert "first the SELU approximation was dropped (`--selu auto`)" in md


@pytest.mark.slow
def test_selu_auto_without_validation_keeps_selu_exact(work, tmp_path, capsys):
    out = tmp_path / "out-auto-noval"
    rc = main([str(work["ckpt"]), "-o", str(out), "--int8", "--calib", str(work["calib"]), "--calib-count", "2",
               "--input-size", SIZE, "--runs", "10"])
    assert rc == 0
    captured = capsys.readouterr()
    assert "SELU kept exact" in captured.err
    # the gate that did not run is "not run" everywhere, never "passed"
    assert "gates: parity passed, INT8 accuracy not run (no --val folder given)" in captured.out
    rep = json.loads((out / "export-report.json").read_text())
    assert rep["gates"] == {"parity": "passed", "int8_accuracy": "not run"} and rep["gates_passed"] is None
    md = (out / "export-report.md").read_text()
    assert "INT8 accuracy not run" in md and "all passed" not in md
    assert rep["int8"]["selu"] == "exact" and "selu_approximation" not in rep["int8"]
    assert rep["coverage"]["fp32_by_op"].get("Selu", 0) > 0
    q = onnx.load(str(out / "model.int8.onnx"))
    assert "selu_approximation" not in {p.key for p in q.metadata_props}


@pytest.mark.slow
def test_dynamic_batch_export_runs_any_batch(work):
    out = work["root"] / "out-dyn"
    assert main([str(work["ckpt"]), "-o", str(out), "--batch", "dynamic", "--input-size", SIZE,
                 "--runs", "10"]) == 0
    s = make_session(out / "model.onnx")
    assert not isinstance(s.get_inputs()[0].shape[0], int)
    x = np.random.default_rng(1).random((3, 3, 64, 128), dtype=np.float32) - 0.5
    y = s.run(None, {"input": x})[0]
    with torch.no_grad():
        ref = work["net"].eval()(torch.from_numpy(x)).numpy()
    margin = ref[:, 1:2] - ref[:, 0:1]  # a two-class export ships the binary logit
    assert y.shape == (3, 1, 64, 128)
    assert np.abs(y - margin).max() <= 1e-4 * np.abs(margin).max()
    assert not (out / "model.int8.onnx").exists()


def test_missing_checkpoint(tmp_path, capsys):
    assert main([str(tmp_path / "nope.pt"), "-o", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "not found", "nope.pt")


def test_corrupt_checkpoint(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage\xff" * 100)
    assert main([str(bad), "-o", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "bad.pt")
    assert not (tmp_path / "o" / "model.onnx").exists()


def test_unknown_architecture(tmp_path, capsys):
    p = tmp_path / "alien.pt"
    torch.save({"arch": "resnet50", "num_classes": 2, "model": {}}, p)
    assert main([str(p), "-o", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "unknown architecture", "resnet50", "mininet")


def test_size_not_divisible_by_64(work, tmp_path, capsys):
    assert main([str(work["ckpt"]), "-o", str(tmp_path / "o"), "--input-size", "500x256"]) == 2
    _one_line_error(capsys, "500x256", "not divisible by 64", "512x256")


@pytest.mark.parametrize("args,words", [
    (["--int8"], ["--int8 needs --calib"]),
    (["--preset", "sse2"], ["unknown quantization preset", "avx2"]),
    (["--batch", "zero"], ["--batch"]),
    (["--int8", "--calib-method", "percentile", "--calib-percentile", "20"], ["calibration percentile", "20"]),
    (["--auto-exclude", "-1"], ["--auto-exclude must be >= 0"]),
    (["--selu", "approx"], ["--selu approx", "needs --int8"]),
    (["--approx-selu"], ["--selu approx", "needs --int8"]),
    (["--int8", "--calib", "/nonexistent/calib"], ["calibration source not found"]),
])
def test_bad_options_fail_with_one_line(work, tmp_path, capsys, args, words):
    rc = main([str(work["ckpt"]), "-o", str(tmp_path / "o"), "--input-size", SIZE, *args])
    assert rc == 2
    _one_line_error(capsys, *words)


@pytest.mark.parametrize("case", ["count 0", "corrupt video", "bad val folder"])
def test_inputs_are_checked_before_the_slow_export(work, tmp_path, capsys, case):
    """A bad calibration or validation input fails in one line before anything is exported."""
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00not a video" * 50)
    extra = {"count 0": ["--calib", str(work["calib"]), "--calib-count", "0"],
             "corrupt video": ["--calib", str(bad)],
             "bad val folder": ["--calib", str(work["calib"]), "--val", str(tmp_path)]}[case]
    out = tmp_path / "o"
    assert main([str(work["ckpt"]), "-o", str(out), "--int8", "--input-size", SIZE, *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # FFmpeg may add its own line first
    assert err.startswith("edge-export: error:")
    assert {"count 0": "--calib-count must be >= 1", "corrupt video": "cannot open calibration video",
            "bad val folder": "not an ICDAR-2015-layout folder"}[case] in err
    assert not (out / "model.onnx").exists()


def test_calibration_folder_skips_held_out_validation_images(work):
    from quantize.calibration import load_calibration_images

    every = load_calibration_images(work["val"] / "images", 10, (128, 64))
    kept = load_calibration_images(work["val"] / "images", 10, (128, 64), exclude={"img_1.jpg"})
    assert len(every) == 2 and len(kept) == 1
    assert kept[0].shape == (1, 3, 64, 128) and kept[0].dtype == np.float32
    assert -0.5 <= kept[0].min() and kept[0].max() <= 0.5


def test_calibration_from_real_video(shared_data):
    from quantize.calibration import load_calibration_images

    frames = load_calibration_images(shared_data / "videos" / "pexels_sample_video_for_text.mp4", 5, (128, 64))
    assert len(frames) == 5
    assert not np.allclose(frames[0], frames[-1])  # spread over the video, not one frame


@pytest.mark.slow
def test_exported_model_carries_no_build_paths(int8_run):
    _, out = int8_run
    for name in ("model.onnx", "model.int8.onnx"):
        data = (out / name).read_bytes()
        assert b"stack_trace" not in data and b"/mininet/models/" not in data, name


def test_output_folder_that_is_a_file(work, tmp_path, capsys):
    blocker = tmp_path / "out"
    blocker.write_text("not a folder")
    assert main([str(work["ckpt"]), "-o", str(blocker), "--input-size", SIZE]) == 2
    _one_line_error(capsys, str(blocker))
    assert blocker.read_text() == "not a folder"  # nothing overwritten


@pytest.mark.slow
def test_a_model_without_selu_gets_no_selu_approximation_or_retry(work):
    # mininet-relu has no SELU: the gated INT8 loop must not claim an approximation (metadata,
    # report) nor spend an "exact SELU" retry that changes nothing.
    from mininet.models import MiniNetReLU

    torch.manual_seed(0)
    ckpt = save_checkpoint(work["root"] / "relu.pt", {
        "arch": "mininet-relu", "num_classes": 2, "class_names": ["background", "text"], "input_size": [128, 64],
        "model": MiniNetReLU(2).state_dict(), "config": {}, "metrics": {}, "iteration": 1})
    out = work["root"] / "out-relu"
    rc = main([str(ckpt), "-o", str(out), "--int8", "--calib", str(work["calib"]), "--calib-count", "4",
               "--val", str(work["val"]), "--val-ids", "1-2", "--input-size", SIZE, "--runs", "5",
               "--max-iou-drop", "100"])
    assert rc == 0
    rep = json.loads((out / "export-report.json").read_text())
    assert rep["int8"]["selu"] == "none" and "selu_approximation" not in rep["int8"]
    assert [a["selu"] for a in rep["int8"]["auto_exclude"]["attempts"]] == ["none"]
    q = onnx.load(str(out / "model.int8.onnx"))
    assert "selu_approximation" not in {p.key for p in q.metadata_props}
    assert "No SELU in this model" in (out / "export-report.md").read_text()
