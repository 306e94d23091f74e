"""edge-profile end to end on small real models: FP32 + INT8 ONNX exported here, a torch checkpoint.

Runs are few and inputs small (128x64); nothing here asserts a timing.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime.quantization")

from profiles.cli import main  # noqa: E402
from profiles.report import load_report  # noqa: E402
from profiles.stats import latency_stats  # noqa: E402

W, H = 128, 64
FAST = ["--runs", "6", "--warmup", "1", "--profile-runs", "2", "--no-progress"]

# Every test here runs edge-profile, which measures in subprocesses.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    from mininet.models import MiniNet

    d = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    net = MiniNet(2).eval()
    fp32, int8, ckpt = d / "mininet-fp32.onnx", d / "mininet-int8.onnx", d / "mininet.pt"
    torch.onnx.export(net, (torch.zeros(1, 3, H, W),), str(fp32), input_names=["input"], output_names=["logits"],
                      external_data=False, dynamo=True, verbose=False)

    class Reader(CalibrationDataReader):
        def __init__(self):
            rng = np.random.default_rng(0)
            self.batches = iter([{"input": rng.uniform(-0.5, 0.5, (1, 3, H, W)).astype(np.float32)} for _ in range(3)])

        def get_next(self):
            return next(self.batches, None)

    quantize_static(str(fp32), str(int8), Reader(), quant_format=QuantFormat.QDQ,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True)
    torch.save({"arch": "mininet", "num_classes": 2, "input_size": [W, H], "model": net.state_dict()}, ckpt)
    return {"fp32": fp32, "int8": int8, "ckpt": ckpt}


@pytest.fixture(scope="module")
def e2e(models, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()) as so:
        rc = main([str(models["fp32"]), str(models["int8"]), "--target", "nuc-i5-6260u", "--target", "host-2t",
                   "--out", str(out), *FAST[:-1]])  # with progress: one line per job off a terminal
    return {"rc": rc, "out": out, "stdout": so.getvalue(), "stderr": err.getvalue(), "models": models}


def budget_rc(report_json) -> int:
    """The exit status the verdicts call for: 1 when a model misses a target's budget (docs/cli.md)."""
    results = load_report(report_json)["results"]
    return 1 if any(r.get("verdict") and not r["verdict"]["fits"] for r in results) else 0


def test_reports_written_and_valid(e2e):
    assert e2e["rc"] == budget_rc(e2e["out"] / "report.json"), e2e["stderr"]
    out = e2e["out"]
    report = load_report(out / "report.json")  # validates against the schema
    results = report["results"]
    assert [(r["model_name"], r["target"]) for r in results] == [
        ("mininet-fp32.onnx", "nuc-i5-6260u"), ("mininet-int8.onnx", "nuc-i5-6260u"),
        ("mininet-fp32.onnx", "host-2t"), ("mininet-int8.onnx", "host-2t")]
    assert [r["precision"] for r in results] == ["fp32", "int8", "fp32", "int8"]
    allowed = len(os.sched_getaffinity(0))
    for r in results:
        assert r["error"] is None
        assert len(r["latencies_ms"]) == 6
        assert r["latency_ms"] == latency_stats(r["latencies_ms"])  # headline = every run, unclipped
        assert r["input"]["shape"] == [1, 3, H, W]
        assert r["session"]["intra_op_num_threads"] == 2 and r["session"]["inter_op_num_threads"] == 1
        assert r["session"]["allow_spinning"] is False
        assert len(r["affinity"]) == min(2, allowed)
        assert r["memory"]["peak_rss_mib"] >= r["memory"]["rss_after_runs_mib"] - 1
        assert r["session_create_ms"] > 0 and r["first_inference_ms"] > 0
        assert set(r["verdict"]["checks"]) == {"latency", "rate", "memory"}
        ops = {o["op_type"] for o in r["op_profile"]["by_op_type"]}
        assert "Conv" in ops if r["precision"] == "fp32" else ops & {"QLinearConv", "DequantizeLinear"}
        assert Path(r["op_profile"]["trace_file"]).is_file()  # Chrome-trace file for Perfetto
    # on this host both targets run 2 threads on the same CPUs: one measurement, judged twice
    by = {(r["model_name"], r["target"]): r for r in results}
    for m in ("mininet-fp32.onnx", "mininet-int8.onnx"):
        a, b = by[(m, "nuc-i5-6260u")], by[(m, "host-2t")]
        if a["affinity"] == b["affinity"]:
            assert a["measurement"] == b["measurement"] and a["latencies_ms"] == b["latencies_ms"]
    targets = {t["name"]: t for t in report["targets"]}
    assert targets["host-2t"]["emulated"] is False
    assert targets["nuc-i5-6260u"]["emulated"] is True and targets["nuc-i5-6260u"]["emulation"]
    env = report["environment"]
    assert env["cpu"]["model"] and "onnxruntime" in env["libraries"] and len(env["before"]["load_average"]) == 3


def test_markdown_headline_and_progress(e2e):
    md = (e2e["out"] / "report.md").read_text()
    table = [line for line in md.split("## Headline")[1].split("##")[0].splitlines() if line.startswith("| mininet")]
    assert len(table) == 4
    assert "## Budget verdict per target" in md and "## Emulation" in md and "QLinearConv" in md
    # the headline table also goes to stdout; non-terminal progress is one line per job
    assert "mininet-int8.onnx | INT8 | host-2t" in e2e["stdout"]
    n = len({r["measurement"] for r in load_report(e2e["out"] / "report.json")["results"]})
    assert re.findall(rf"\[(\d)/{n}\]", e2e["stderr"]) == [str(i + 1) for i in range(n)]


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_html_plots_render_in_headless_chromium(e2e, tmp_path):
    browser = _chromium()
    if not browser:
        pytest.skip("chromium not installed (Debian package 'chromium', scripts/system-packages.txt)")
    html = e2e["out"] / "report.html"
    assert "<script src" not in html.read_text() and "<link" not in html.read_text()  # self-contained
    profile = tmp_path / "chromium-profile"
    profile.mkdir()
    proc = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}", "--dump-dom", html.as_uri()],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    dom = proc.stdout
    svgs = re.findall(r"<svg class=\"plot\"([^>]*)>", dom)
    kinds = {}
    for attrs in svgs:
        a = dict(re.findall(r'([\w-]+)="([^"]*)"', attrs))
        # the page's script wrote the laid-out size and mark count: the browser drew them
        assert int(a["data-rendered-width"]) > 100 and int(a["data-rendered-height"]) > 100, a
        assert int(a["data-rendered-marks"]) >= 1, a
        kinds.setdefault(a["data-key"], set()).add(a["data-plot"])
    results = load_report(e2e["out"] / "report.json")["results"]
    expected = {f"{r['model_name']}@" + "+".join(x["target"] for x in results if x["measurement"] == r["measurement"])
                for r in results}
    overlays = {k for k in kinds if " vs " in k}  # the FP32-vs-INT8 overlay, one per target
    assert len(expected) >= 2 and set(kinds) - overlays == expected
    targets = {x["target"] for x in results}
    assert {k.rpartition("@")[2] for k in overlays} == targets, overlays
    assert all(v == {"histogram", "cdf", "ops"} for k, v in kinds.items() if k not in overlays)
    assert all(len(kinds[k]) == 1 for k in overlays)  # one CDF overlay of both models per target
    assert f'data-plots-rendered="{len(svgs)}"' in dom


def _scaled_baseline(report_path, factor, dest):
    report = json.loads(report_path.read_text())
    for r in report["results"]:
        r["latency_ms"] = {k: (v * factor if k != "n" else v) for k, v in r["latency_ms"].items()}
        r["latencies_ms"] = [v * factor for v in r["latencies_ms"]]
    dest.write_text(json.dumps(report))
    return dest


def test_baseline_regression_exits_nonzero(e2e, tmp_path, capsys):
    # a baseline claiming the model ran 10x faster: any real run is a regression beyond 10 %
    fast = _scaled_baseline(e2e["out"] / "report.json", 0.1, tmp_path / "fast.json")
    rc = main([str(e2e["models"]["fp32"]), "--target", "host-2t", "--out", str(tmp_path / "a"),
               "--baseline", str(fast), "--tolerance", "10", *FAST])
    err = capsys.readouterr().err
    assert rc == 1 and "REGRESSION mininet-fp32.onnx@host-2t" in err
    cmp_ = load_report(tmp_path / "a" / "report.json")["comparison"]
    status = {r["key"]: r["status"] for r in cmp_["rows"]}
    assert status["mininet-fp32.onnx@host-2t"] == "regression"
    assert status["mininet-int8.onnx@host-2t"] == "missing"  # in the baseline, not measured now
    # a baseline 10x slower: no regression, exit 0
    slow = _scaled_baseline(e2e["out"] / "report.json", 10.0, tmp_path / "slow.json")
    rc = main([str(e2e["models"]["fp32"]), "--target", "host-2t", "--out", str(tmp_path / "b"),
               "--baseline", str(slow), *FAST])
    assert rc == budget_rc(tmp_path / "b" / "report.json")
    assert "improved" in (tmp_path / "b" / "report.md").read_text()


def test_duration_mode_and_spin(models, tmp_path, capsys):
    rc = main([str(models["fp32"]), "--target", "host-2t", "--duration", "0.3", "--warmup", "0",
               "--profile-runs", "0", "--spin", "--no-progress", "--out", str(tmp_path)])
    assert rc == budget_rc(tmp_path / "report.json"), capsys.readouterr().err
    r = load_report(tmp_path / "report.json")
    res = r["results"][0]
    assert res["wall_s"] >= 0.3 and res["latency_ms"]["n"] >= 1 and res["op_profile"] is None
    assert res["session"]["allow_spinning"] is True and r["settings"]["duration_s"] == 0.3
    assert any("spinning on" in w for w in r["warnings"])


def test_rounds_interleave_models_and_merge_into_one_measurement(models, tmp_path, capsys):
    rc = main([str(models["fp32"]), str(models["int8"]), "--target", "host-2t", "--runs", "3", "--rounds", "2",
               "--warmup", "0", "--profile-runs", "1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == budget_rc(tmp_path / "report.json"), err
    order = re.findall(r"\] (mininet-\w+)\.onnx for host-2t \(round (\d)/2\)", err)
    assert order == [("mininet-fp32", "1"), ("mininet-int8", "1"), ("mininet-fp32", "2"), ("mininet-int8", "2")]
    report = load_report(tmp_path / "report.json")
    for r in report["results"]:
        assert r["latency_ms"]["n"] == 3 and r["rounds"] == 2  # 2 + 1 runs
        assert r["op_profile"] is not None and r["precision"] in ("fp32", "int8")
    assert main([str(models["fp32"]), "--target", "host-2t", "--runs", "2", "--rounds", "3"]) == 2
    assert "--rounds 3 is more than the 2 runs" in capsys.readouterr().err


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="ISA caps apply to x86 hosts")
def test_torch_reference_runs_under_the_target_isa(models, tmp_path, capsys):
    rc = main([str(models["ckpt"]), "--target", "nuc-i5-6260u", "--runs", "3", "--warmup", "0",
               "--no-progress", "--out", str(tmp_path)])
    assert rc == budget_rc(tmp_path / "report.json"), capsys.readouterr().err
    res = load_report(tmp_path / "report.json")["results"][0]
    assert res["kind"] == "torch" and res["precision"] == "fp32" and res["input"]["shape"] == [1, 3, H, W]
    s = res["session"]
    assert s["ONEDNN_MAX_CPU_ISA"] == "AVX2" and s["ATEN_CPU_CAPABILITY"] == "avx2"
    assert s["cpu_capability"] == "AVX2"  # ATen really dropped to AVX2 kernels
    if "OMP_WAIT_POLICY" not in os.environ:
        assert s["OMP_WAIT_POLICY"] == "PASSIVE" and s["allow_spinning"] is False  # no spinning unless --spin
    if s["onednn_isa"] is not None:  # oneDNN's own report of the ISA it dispatched to
        assert "AVX2" in s["onednn_isa"] and "512" not in s["onednn_isa"]


def test_bad_inputs_fail_with_one_line(models, tmp_path, capsys):
    assert main([str(tmp_path / "missing.onnx"), "--target", "host-2t"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"edge-profile: error: {tmp_path / 'missing.onnx'}: no such model file"
    assert main([str(models["fp32"]), "--target", "no-such-cpu"]) == 2
    assert "unknown target 'no-such-cpu'" in capsys.readouterr().err
    (tmp_path / "notes.txt").write_text("x")
    assert main([str(tmp_path / "notes.txt"), "--target", "host-2t"]) == 2
    assert "unknown model type" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "--target", "host-2t"]) == 2
    assert "folder holds no .onnx model" in capsys.readouterr().err
    bad_base = tmp_path / "base.json"
    bad_base.write_text("[]")
    assert main([str(models["fp32"]), "--target", "host-2t", "--baseline", str(bad_base)]) == 2
    assert "not an edge-profile report" in capsys.readouterr().err


def test_garbage_model_is_reported_and_the_rest_still_measured(models, tmp_path, capsys):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(os.urandom(2048))
    junk_pt = tmp_path / "junk.pt"
    junk_pt.write_bytes(os.urandom(2048))
    out = tmp_path / "out"
    rc = main([str(junk), str(junk_pt), str(models["fp32"]), "--target", "host-2t", "--runs", "2", "--warmup", "0",
               "--profile-runs", "0", "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "junk.onnx for host-2t: " not in err
    assert "junk.onnx on host-2t: " in err and "onnxruntime cannot load it" in err
    assert "junk.pt on host-2t: " in err and "cannot read checkpoint" in err
    report = load_report(out / "report.json")
    junk_row, junk_pt_row, good_row = report["results"]
    assert junk_row["error"] and "latency_ms" not in junk_row and junk_pt_row["error"]
    assert good_row["error"] is None and good_row["latency_ms"]["n"] == 2
    assert (out / "report.html").is_file() and "not measured" in (out / "report.html").read_text()


def test_input_size_that_the_model_cannot_take(models, tmp_path, capsys):
    rc = main([str(models["fp32"]), "--target", "host-2t", "--input-size", "256x128", "--runs", "2",
               "--no-progress", "--out", str(tmp_path)])
    assert rc == 2
    assert f"model input is fixed at {W}x{H} (WxH), cannot run 256x128" in capsys.readouterr().err


def test_throttle_counters_that_move_are_warned_about(models, tmp_path, monkeypatch, capsys):
    from profiles import hostinfo

    calls = iter([{"cpu0/core_throttle_count": 4}, {"cpu0/core_throttle_count": 7}])
    monkeypatch.setattr(hostinfo, "throttle_counters", lambda: next(calls))
    rc = main([str(models["fp32"]), "--target", "host-2t", "--runs", "2", "--warmup", "0", "--profile-runs", "0",
               "--no-progress", "--out", str(tmp_path)])
    assert rc == budget_rc(tmp_path / "report.json")
    assert "thermal throttling happened during the run (3 events" in capsys.readouterr().err
    report = load_report(tmp_path / "report.json")
    assert report["environment"]["throttle_delta"] == {"cpu0/core_throttle_count": 3}
    assert "moved by 3" in (tmp_path / "report.md").read_text()


def test_a_report_that_fails_its_own_schema_still_keeps_the_measurements(models, tmp_path, monkeypatch, capsys):
    import profiles.cli as cli
    from profiles.report import ReportError

    def broken(report, where="report"):
        raise ReportError(f"{where}: schema violation at results/0: injected")

    monkeypatch.setattr(cli, "validate_report", broken)
    rc = main([str(models["fp32"]), "--target", "host-2t", "--runs", "2", "--warmup", "0", "--profile-runs", "0",
               "--no-progress", "--out", str(tmp_path)])
    assert rc == 2 and "injected" in capsys.readouterr().err
    kept = json.loads((tmp_path / "report.json").read_text())
    assert kept["results"][0]["latency_ms"]["n"] == 2
