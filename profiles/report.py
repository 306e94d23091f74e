"""The profile report: versioned JSON (validated against ``report.schema.json``), budget verdicts,
baseline comparison and the Markdown rendering. The HTML rendering is :mod:`profiles.html`."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = [
    "SCHEMA_ID", "SCHEMA_VERSION", "SCHEMA_PATH", "ReportError", "validate_report", "load_report",
    "budget_verdict", "compare_with_baseline", "headline_rows", "render_markdown", "result_key",
]

SCHEMA_ID = "mininet-edge/profile-report"
SCHEMA_VERSION = 1
SCHEMA_PATH = Path(__file__).resolve().parent / "report.schema.json"
METRICS = ("p50", "p90", "p99", "mean", "max")


class ReportError(ValueError):
    """A report that cannot be read or does not match the schema; the message is one line."""


def _schema() -> dict:
    return json.loads(SCHEMA_PATH.read_text())


def validate_report(report: dict, where: str = "report") -> None:
    """Raise ReportError unless ``report`` matches the schema (and this schema version)."""
    if not isinstance(report, dict) or report.get("schema") != SCHEMA_ID:
        raise ReportError(f"{where}: not an edge-profile report (schema field is not {SCHEMA_ID!r})")
    if report.get("schema_version") != SCHEMA_VERSION:
        raise ReportError(f"{where}: report schema version {report.get('schema_version')!r}, "
                          f"this edge-profile reads version {SCHEMA_VERSION}")
    import jsonschema

    try:
        jsonschema.validate(report, _schema())
    except jsonschema.ValidationError as e:
        path = "/".join(str(p) for p in e.absolute_path) or "(top level)"
        raise ReportError(f"{where}: schema violation at {path}: {e.message[:200]}") from None


def load_report(path: str | Path) -> dict:
    path = Path(path)
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReportError(f"{path}: no such report") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ReportError(f"{path}: not a readable JSON report: {e}") from None
    validate_report(report, str(path))
    return report


def budget_verdict(result: dict, target: dict) -> dict:
    """Does this model fit the target's budgets with the threads it is given?

    latency: p90 within ``latency_budget_ms``; rate: the mean keeps up with the frame rate in a
    single stream; memory: what the model added to the process (peak) within the memory budget.
    ``thread_share`` is the fraction of the model's threads' time busy at the frame rate.
    """
    lat = result["latency_ms"]
    period = 1000.0 / target["frame_rate_hz"]
    checks = {
        "latency": lat["p90"] <= target["latency_budget_ms"],
        "rate": lat["mean"] <= period,
        "memory": result["memory"]["peak_added_mib"] <= target["memory_budget_mib"],
    }
    return {
        "fits": all(checks.values()),
        "checks": checks,
        "headroom_ms": target["latency_budget_ms"] - lat["p90"],
        "thread_share": lat["mean"] / period,
    }


def result_key(r: dict) -> str:
    return f"{r['model_name']}@{r['target']}"


def compare_with_baseline(report: dict, baseline: dict, tolerance_pct: float, metric: str = "p90",
                          baseline_path: str = "") -> dict:
    """Match results by model file name and target; a regression is ``metric`` slower than
    baseline by more than ``tolerance_pct`` percent."""
    base = {result_key(r): r for r in baseline["results"] if r.get("latency_ms")}
    rows = []
    for r in report["results"]:
        key = result_key(r)
        b = base.pop(key, None)
        if not r.get("latency_ms"):
            rows.append({"key": key, "baseline_ms": b["latency_ms"][metric] if b else None, "current_ms": None,
                         "change_pct": None, "status": "failed"})
            continue
        cur = r["latency_ms"][metric]
        if b is None:
            rows.append({"key": key, "baseline_ms": None, "current_ms": cur, "change_pct": None, "status": "new"})
            continue
        old = b["latency_ms"][metric]
        change = (cur - old) / old * 100.0 if old > 0 else 0.0
        status = "regression" if change > tolerance_pct else ("improved" if change < -tolerance_pct else "ok")
        rows.append({"key": key, "baseline_ms": old, "current_ms": cur, "change_pct": change, "status": status})
    for key, b in base.items():
        rows.append({"key": key, "baseline_ms": b["latency_ms"][metric], "current_ms": None,
                     "change_pct": None, "status": "missing"})
    same_cpu = (baseline.get("environment", {}).get("cpu", {}).get("model")
                == report["environment"]["cpu"]["model"])
    return {
        "baseline": baseline_path,
        "baseline_created_utc": baseline.get("created_utc"),
        "metric": metric,
        "tolerance_pct": tolerance_pct,
        "same_cpu": same_cpu,
        "rows": rows,
        "regressions": sum(1 for r in rows if r["status"] in ("regression", "failed")),
    }


# ---------------------------------------------------------------------------------- Markdown

def _ms(v: float | None) -> str:
    if v is None:
        return "–"
    return f"{v:.1f}" if v >= 10 else f"{v:.2f}"


def _verdict_text(v: dict | None) -> str:
    if not v:
        return "–"
    text = "fits" if v["fits"] else "no: " + ", ".join(k for k, ok in v["checks"].items() if not ok)
    if v.get("mismatch"):  # the verdict is this host's, and the model or kernels are not the target's
        text += " (mismatch: " + "; ".join(v["mismatch"]) + ")"
    return text


HEADLINE_COLUMNS = ("model", "prec", "target", "run", "threads", "emulated", "p50 ms", "p90 ms", "p99 ms", "max ms",
                    "mean±std ms", "N runs", "fps", "init ms", "1st ms", "load MiB", "peak+ MiB", "budget (p90)",
                    "verdict")


def headline_rows(report: dict) -> list[list[str]]:
    targets = {t["name"]: t for t in report["targets"]}
    rows = []
    for r in report["results"]:
        t = targets[r["target"]]
        name = r["model_name"] + (" (torch)" if r["kind"] == "torch" else "")
        if r.get("error"):
            rows.append([name, r.get("precision") or "?", r["target"], str(r["measurement"]), str(t["threads"]),
                         "yes" if r["emulated"] else "no",
                         *["–"] * 12, f"{t['latency_budget_ms']:g} ms", "error"])
            continue
        s, m = r["latency_ms"], r["memory"]
        rows.append([
            name, r["precision"].upper(), r["target"], str(r["measurement"]), str(t["threads"]),
            "yes" if r["emulated"] else "no",
            _ms(s["p50"]), _ms(s["p90"]), _ms(s["p99"]), _ms(s["max"]), f"{_ms(s['mean'])}±{_ms(s['std'])}",
            str(s["n"]), f"{r['throughput_fps']:.1f}", f"{r['session_create_ms']:.0f}",
            _ms(r["first_inference_ms"]), f"{m['model_load_mib']:.0f}", f"{m['peak_added_mib']:.0f}",
            f"{t['latency_budget_ms']:g} ms", _verdict_text(r.get("verdict")),
        ])
    return rows


def _table(header, rows) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return out


def render_markdown(report: dict) -> str:
    env, st = report["environment"], report["settings"]
    cpu = env["cpu"]
    mode = f"{st['runs']} runs" if st.get("runs") else f"{st['duration_s']:g} s per model"
    if st.get("rounds", 1) > 1:
        mode += f" in {st['rounds']} interleaved rounds"
    lines = [
        "# edge-profile report", "",
        f"{report['created_utc']} · host **{cpu['model']}** ({cpu['arch']}, ISA tier present: "
        f"**{cpu['isa_tier']}**, {cpu['logical_cpus']} CPUs) · {mode} after {st['warmup']} warm-up · "
        f"spinning {'on' if st['spin'] else 'off'} · inter-op 1 · input {st.get('input_size_note', '')}", "",
        "Latencies in ms over every timed run (no outlier clipping); p90 is the headline. "
        "fps = timed runs / wall time (one stream). init = session creation, 1st = first inference, "
        "load = RSS added by loading, peak+ = peak RSS above the pre-load RSS. Rows with the same run number "
        "are one measurement judged against several targets' budgets (same threads, pinning and ISA here).", "",
        "## Headline", "",
        *_table(HEADLINE_COLUMNS, headline_rows(report)), "",
        "## Budget verdict per target", "",
    ]
    for t in report["targets"]:
        lines.append(f"- **{t['name']}** — {t['description']}: {t['threads']} of {t['logical_cpus']} threads, "
                     f"p90 ≤ {t['latency_budget_ms']:g} ms at {t['frame_rate_hz']:g} fps, "
                     f"≤ {t['memory_budget_mib']:g} MiB{' (emulated on this host)' if t['emulated'] else ''}")
        for r in report["results"]:
            if r["target"] != t["name"]:
                continue
            v = r.get("verdict")
            if not v:
                lines.append(f"  - {r['model_name']}: not measured ({r.get('error')})")
                continue
            lines.append(f"  - {r['model_name']} {r['precision'].upper()}: **{_verdict_text(v)}** — p90 "
                         f"{_ms(r['latency_ms']['p90'])} ms (headroom {v['headroom_ms']:+.1f} ms), "
                         f"{v['thread_share'] * 100:.0f} % of {t['threads']} threads busy at "
                         f"{t['frame_rate_hz']:g} fps, peak +{r['memory']['peak_added_mib']:.0f} MiB")
    lines.append("")
    emulated = [t for t in report["targets"] if t["emulation"]]
    if emulated:
        lines += ["## Emulation", ""]
        for t in emulated:
            lines.append(f"- **{t['name']}**: " + " ".join(t["emulation"]) + f" {t['torch_isa_note'].capitalize()}.")
        lines.append("")
    cmp_ = report.get("comparison")
    if cmp_:
        lines += [f"## Comparison with baseline ({cmp_['metric']}, tolerance {cmp_['tolerance_pct']:g} %)", "",
                  f"Baseline `{cmp_['baseline']}` from {cmp_['baseline_created_utc']}"
                  + ("" if cmp_["same_cpu"] else " — **recorded on a different CPU**") + ".", ""]
        lines += _table(("model@target", "baseline ms", "now ms", "change", "status"),
                        [[r["key"], _ms(r["baseline_ms"]), _ms(r["current_ms"]),
                          "–" if r["change_pct"] is None else f"{r['change_pct']:+.1f} %", r["status"]]
                         for r in cmp_["rows"]])
        lines.append("")
    lines += ["## Per-operator breakdown (ONNX Runtime profiler)", ""]
    shown = set()
    for r in report["results"]:
        op = r.get("op_profile")
        if not op or r["measurement"] in shown:
            continue
        shown.add(r["measurement"])
        same = [x["target"] for x in report["results"] if x.get("measurement") == r["measurement"]]
        lines += [f"### {r['model_name']} (run {r['measurement']}: {', '.join(same)})", "",
                  f"Kernel time {_ms(op['kernel_ms_per_run'])} ms of {_ms(op['model_run_ms'])} ms per run "
                  f"(mean of {op['runs']} profiled runs after one cold run; profiling adds overhead). "
                  "Kernel time by class: " + ", ".join(f"{c} {v * 100:.0f} %" for c, v in op["share_by_class"].items())
                  + ".", ""]
        lines += _table(("op type", "nodes", "ms/run", "share"),
                        [[o["op_type"], o["nodes"], _ms(o["ms_per_run"]), f"{o['share'] * 100:.1f} %"]
                         for o in op["by_op_type"][:10]])
        lines += ["", "Top nodes:", ""]
        lines += _table(("node", "op type", "ms/run", "share", "inputs"),
                        [[n["node"], n["op_type"], _ms(n["ms_per_run"]), f"{n['share'] * 100:.1f} %",
                          ", ".join(n["inputs"])] for n in op["top_nodes"][:5]])
        lines.append("")
    lib = env["libraries"]
    freq = env["frequency"]
    lines += [
        "## Environment", "",
        f"- CPU: {cpu['model']} · arch {cpu['arch']} · ISA tier {cpu['isa_tier']} · "
        f"{cpu['physical_cores']} cores / {cpu['logical_cpus']} CPUs · hypervisor: {'yes' if cpu['hypervisor'] else 'no'}",
        f"- ISA flags: {' '.join(cpu['isa_flags']) or 'none'}",
        f"- Frequency: governor {freq['governor'] or 'unknown'}, turbo "
        f"{'unknown' if freq['turbo'] is None else ('on' if freq['turbo'] else 'off')}, "
        f"min/max {freq['min_mhz'] or '?'}/{freq['max_mhz'] or '?'} MHz, before "
        f"{env['before']['frequency_mhz'] or '?'} MHz, after {env['after']['frequency_mhz'] or '?'} MHz",
        f"- Thermal throttle counters: "
        + ("unavailable on this host" if env["before"]["throttle_counters"] is None
           else f"moved by {sum((env['throttle_delta'] or {}).values())}"),
        f"- Load average before {env['before']['load_average']}, after {env['after']['load_average']}",
        f"- Affinity: allowed CPUs {env['allowed_cpus']}; cgroup quota "
        f"{env['cgroup']['cpu_quota_cpus'] or 'none'}, cpuset {env['cgroup']['cpuset'] or '?'}",
        f"- Libraries: " + ", ".join(f"{k} {v}" for k, v in lib.items() if v),
        f"- {env['os']}, ONNX Runtime providers: {', '.join(env['onnxruntime_providers'])}",
        "",
    ]
    if report["warnings"]:
        lines += ["## Warnings", ""] + [f"- {w}" for w in report["warnings"]] + [""]
    return "\n".join(lines)
