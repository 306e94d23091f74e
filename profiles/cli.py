"""``edge-profile``: latency of FP32/INT8 ONNX models (and torch checkpoints, for reference) under
each target's thread limit, written as report.json, report.md and report.html.

Exit status (docs/cli.md): 0 all measured and every model fits every target's budgets, 1 a
check failed (a missed latency, rate or memory budget, or a regression against ``--baseline``
beyond ``--tolerance``), 2 bad input or a model that could not be loaded and measured.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

from edge import cli
from edge.durable import write_atomic
from edge.host_cpu import physical_core_cpus
from profiles import hostinfo
from profiles.emulation import emulation_notes, torch_isa_env
from profiles.report import (
    METRICS, SCHEMA_ID, SCHEMA_VERSION, ReportError, budget_verdict, compare_with_baseline, load_report,
    render_markdown, validate_report,
)
from profiles.stats import latency_stats
from edge.target import Target, TargetError, list_targets, load_target

__all__ = ["main", "build_parser"]

ONNX_SUFFIXES = (".onnx",)
TORCH_SUFFIXES = (".pt", ".pth")
DEFAULT_RUNS = 100


UsageError = cli.UsageError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 512x256, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _non_negative_int(text: str) -> int:
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def _positive_float(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def build_parser() -> cli.Parser:
    p = cli.make_parser(
        "edge-profile",
        "Profile ONNX models (FP32/INT8) and torch checkpoints under target CPU thread limits; judge each "
        "against the target's budgets. Exit 1 when a model misses a budget or regresses.",
        epilog=f"Targets: {', '.join(list_targets())} (edge/targets/*.toml), or a path to a .toml file.")
    p.add_argument("models", nargs="+", metavar="MODEL",
                   help=".onnx model, .pt/.pth checkpoint (torch reference), or an edge-export folder (its .onnx files)")
    p.add_argument("--target", action="append", required=True, metavar="NAME", help="target profile (repeatable)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--runs", type=_positive_int, help=f"timed runs per model and target (default {DEFAULT_RUNS})")
    g.add_argument("--duration", type=_positive_float, metavar="S", help="time each model for S seconds instead")
    p.add_argument("--rounds", type=_positive_int, default=1,
                   help="split the runs into R interleaved rounds, each in a fresh process (default 1)")
    p.add_argument("--warmup", type=_non_negative_int, default=10,
                   help="untimed warm-up runs per round (default 10)")
    p.add_argument("--profile-runs", type=_non_negative_int, default=10,
                   help="runs of a separate profiled ORT session for the per-op breakdown (default 10, 0 = off)")
    p.add_argument("--input-size", type=_size, metavar="WxH",
                   help="input size (default: the model's metadata or fixed shape, else 512x256)")
    cli.add_out(p, "report folder (default profile-out)", default="profile-out")
    p.add_argument("--baseline", metavar="REPORT.json", help="compare with a saved report; exit 1 on a regression")
    p.add_argument("--tolerance", type=float, default=10.0, metavar="PCT",
                   help="allowed slow-down against the baseline, percent (default 10)")
    p.add_argument("--metric", choices=METRICS, default="p90", help="latency compared with the baseline (default p90)")
    p.add_argument("--spin", action="store_true", help="let ORT pool threads spin between runs (default off)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random input (default 0)")
    cli.add_json(p, "the verdicts (model, target, latency, fits, headroom, mismatch)")
    cli.add_alias(p, "--no-progress", dest="no_progress", action="store_true")  # now -q/--quiet
    return p


class Progress:
    """edge.cli.Progress by job: a bar over all jobs on a terminal, a line per job otherwise."""

    def __init__(self, total: int, enabled: bool):
        self.bar = cli.Progress("edge-profile", total, enabled=enabled, unit="jobs done")
        self.index, self.total = 0, total

    def start(self, index: int, label: str) -> None:
        self.index = self.bar.done = index
        self.bar.stage(f"[{index + 1}/{self.total}] {label}")

    def update(self, fraction: float) -> None:
        if self.bar.tty:
            self.bar.update(self.index + fraction)

    def message(self, text: str) -> None:
        self.bar.message(text)

    def close(self) -> None:
        self.bar.close()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _model_kind(path: Path) -> str:
    if path.suffix.lower() in ONNX_SUFFIXES:
        return "onnx"
    if path.suffix.lower() in TORCH_SUFFIXES:
        return "torch"
    raise UsageError(f"{path}: unknown model type (expected {', '.join(ONNX_SUFFIXES + TORCH_SUFFIXES)})")


def _model_names(paths: list[Path]) -> list[str]:
    names = [p.name for p in paths]
    if len(set(names)) == len(names):
        return names
    return [str(p) for p in paths]  # same file name in two folders: keep them apart


def _run_job(job: dict, env_extra: dict, progress: Progress) -> dict:
    with tempfile.TemporaryDirectory(prefix="edge-profile-") as tmp:
        job_file, out_file = Path(tmp) / "job.json", Path(tmp) / "result.json"
        job_file.write_text(json.dumps(job))
        env = {**os.environ, **env_extra}
        # The worker must import this very package, wherever edge-profile was started from.
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        proc = subprocess.Popen([sys.executable, "-m", "profiles.measure", str(job_file), str(out_file)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        other = []
        for line in proc.stderr:
            if line.startswith("@progress "):
                try:
                    progress.update(float(line.split()[1]))
                except (IndexError, ValueError):
                    pass
            elif line.strip():
                other.append(line.rstrip())
        rc = proc.wait()
        if out_file.is_file():
            try:
                result = json.loads(out_file.read_text())
            except json.JSONDecodeError:
                result = {"error": "measurement worker wrote a broken result"}
        else:
            tail = other[-1] if other else f"exit status {rc}"
            result = {"error": f"measurement worker died: {tail[:300]}"}
        if other and "error" not in result:
            result["worker_messages"] = other[-20:]
        return result


def _merge_rounds(first: dict, later: dict) -> dict:
    """One measurement from several rounds: all latencies; creation/first-inference and load memory
    from the first (cold) round; the highest peak; the per-op profile from the round that has it."""
    if "error" in later:
        return later
    merged = dict(first)
    merged["latencies_ms"] = first["latencies_ms"] + later["latencies_ms"]
    merged["wall_s"] = first["wall_s"] + later["wall_s"]
    mem = dict(first["memory"])
    for k in ("peak_rss_mib", "peak_added_mib", "rss_after_runs_mib"):
        mem[k] = max(first["memory"][k], later["memory"][k])
    merged["memory"] = mem
    merged["op_profile"] = later.get("op_profile") or first.get("op_profile")
    if merged.get("precision") in (None, "unknown"):
        merged["precision"] = later.get("precision")
    merged["rounds"] = first.get("rounds", 1) + 1
    return merged


def _environment_warnings(env: dict, targets: list[Target], spin: bool, n_runs: int | None) -> list[str]:
    w = []
    load1 = env["before"]["load_average"][0]
    spare = len(env["allowed_cpus"]) - max(t.threads for t in targets)
    if load1 > spare + 0.5:
        w.append(f"load average {load1:.2f} on {len(env['allowed_cpus'])} CPUs before the run: other work "
                 "competes for the cores, expect inflated tails")
    gov = env["frequency"]["governor"]
    if gov and gov != "performance":
        w.append(f"CPU frequency governor is {gov!r}: clocks ramp with load; use 'performance' for stable numbers")
    if env["cgroup"]["cpu_quota_cpus"]:
        w.append(f"a cgroup CPU quota of {env['cgroup']['cpu_quota_cpus']} CPUs applies: CFS throttling "
                 "adds latency spikes that pinning does not")
    if spin:
        w.append("spinning on: ORT pool threads busy-wait between runs, using CPU the rest of the drone needs")
    if n_runs is not None and n_runs < 100:
        w.append(f"only {n_runs} timed runs per model: p99 is close to the maximum at this sample size")
    return w


def run(args: argparse.Namespace, argv: list[str]) -> int:
    # --- everything that can be wrong with the input, before measuring anything
    paths = []
    for m in map(Path, args.models):
        if m.is_dir():  # an edge-export folder: its ONNX models (model.onnx, model.int8.onnx)
            found = sorted(m.glob("*.onnx"), key=lambda q: (q.name.count("."), q.name))
            if not found:
                raise UsageError(f"{m}: folder holds no .onnx model")
            paths += found
            continue
        if not m.is_file():
            raise UsageError(f"{m}: no such model file")
        _model_kind(m)
        paths.append(m)
    targets = [load_target(name) for name in dict.fromkeys(args.target)]
    baseline = load_report(args.baseline) if args.baseline else None
    if args.tolerance < 0:
        raise UsageError(f"--tolerance must be >= 0, got {args.tolerance}")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "traces").mkdir(exist_ok=True)
    except OSError as e:
        raise UsageError(f"{out}: cannot create the report folder: {e.strerror or e}") from None
    runs = args.runs if args.runs or args.duration else DEFAULT_RUNS
    if runs is not None and args.rounds > runs:
        raise UsageError(f"--rounds {args.rounds} is more than the {runs} runs to split")

    env = hostinfo.fingerprint()
    env["before"] = hostinfo.dynamic_state()
    host = env["cpu"]
    names = _model_names(paths)
    target_rows = []
    plan = []  # one report row per model x target
    # Targets whose runs would be identical here (same model, threads, pinned CPUs, torch ISA cap)
    # share one measurement: two runs of the same thing would only show noise as a difference.
    unique: dict[tuple, dict] = {}
    warnings: list[str] = []
    for t in targets:
        cpus = physical_core_cpus(t.threads)
        if len(cpus) < t.threads:
            warnings.append(f"{t.name}: {t.threads} threads but only {len(cpus)} CPU(s) available here: "
                            "threads share cores, latencies are inflated")
        emulated, notes = emulation_notes(t, host, cpus)
        tenv, tnote = torch_isa_env(t, host["arch"])
        target_rows.append({**t.to_dict(), "emulated": emulated, "emulation": notes, "cpus": cpus,
                            "torch_isa_env": tenv, "torch_isa_note": tnote})
        for p, name in zip(paths, names):
            kind = _model_kind(p)
            job_env = dict(tenv) if kind == "torch" else {}
            if kind == "torch" and not args.spin and "OMP_WAIT_POLICY" not in os.environ:
                # torch's OpenMP threads spin at barriers by default: the same CPU burn as ORT
                # spinning, and on a loaded machine it slowed MiniNet ~8x. Off unless --spin.
                job_env["OMP_WAIT_POLICY"] = "PASSIVE"
            key = (str(p.resolve()), t.threads, tuple(cpus), tuple(sorted(job_env.items())))
            if key not in unique:
                safe = f"{name}--{t.name}".replace(os.sep, "_")
                unique[key] = {"job": {
                    "kind": kind, "model": str(p.resolve()), "threads": t.threads, "cpus": cpus,
                    "spin": args.spin, "warmup": args.warmup, "runs": runs, "duration_s": args.duration,
                    "profile_runs": args.profile_runs if kind == "onnx" else 0,
                    "input_size": list(args.input_size) if args.input_size else None, "seed": args.seed,
                    "trace_out": str((out / "traces" / f"{safe}.json").resolve())},
                    "env": job_env, "name": name, "targets": []}
            unique[key]["targets"].append(t.name)
            plan.append((t, p, name, kind, emulated, key))
    warnings += _environment_warnings(env, targets, args.spin, runs)

    # Rounds interleave the measurements (A B C, A B C, ...) so that load drifting on a shared
    # machine hits every model alike: ratios measured side by side, not one after the other.
    rounds = args.rounds
    progress = Progress(len(unique) * rounds, not (args.no_progress or args.verbosity < 0))
    measured: dict[tuple, tuple[int, dict]] = {}
    for rnd in range(rounds):
        for i, (key, u) in enumerate(unique.items()):
            if key in measured and "error" in measured[key][1]:
                continue
            label = f"{u['name']} for {', '.join(u['targets'])}" + (f" (round {rnd + 1}/{rounds})" if rounds > 1 else "")
            progress.start(rnd * len(unique) + i, label)
            job = dict(u["job"])
            if runs is not None:
                job["runs"] = runs // rounds + (1 if rnd < runs % rounds else 0)
            else:
                job["duration_s"] = args.duration / rounds
            if rnd < rounds - 1:
                job["profile_runs"] = 0  # the per-op profile once, in the last round
            r = _run_job(job, u["env"], progress)
            if "error" in r:
                progress.message(f"edge-profile: {u['name']} on {', '.join(u['targets'])}: {r['error']}")
            for msg in r.get("worker_messages", []):
                # runtime log lines ("[W:onnxruntime:...]") and errors; Python deprecation chatter is dropped
                if ":onnxruntime:" in msg or "Error" in msg:
                    warnings.append(f"{label}: {msg[:200]}")
            measured[key] = (i + 1, r if key not in measured else _merge_rounds(measured[key][1], r))
    progress.close()

    results = []
    hashes: dict[Path, str] = {}
    for t, p, name, kind, emulated, key in plan:
        run_no, r = measured[key]
        base = {"model": str(p), "model_name": name, "target": t.name, "kind": kind, "emulated": emulated,
                "measurement": run_no}
        if "error" in r:
            results.append({**base, "precision": None, "error": r["error"]})
            continue
        if p not in hashes:
            hashes[p] = _sha256(p)
        r = copy.deepcopy(r)
        r.pop("worker_messages", None)
        r.setdefault("rounds", 1)
        lat = r.pop("latencies_ms")
        stats = latency_stats(lat)
        row = {**base, "error": None, "precision": r.pop("precision"), "model_sha256": hashes[p], **r,
               "latency_ms": stats, "latencies_ms": lat, "throughput_fps": stats["n"] / r["wall_s"]}
        row["verdict"] = budget_verdict(row, t.to_dict())
        mismatch = mismatch_notes(t, host, row)
        if mismatch:
            row["verdict"]["mismatch"] = mismatch
        results.append(row)

    env["after"] = hostinfo.dynamic_state()
    b, a = env["before"]["throttle_counters"], env["after"]["throttle_counters"]
    env["throttle_delta"] = {k: a[k] - b.get(k, 0) for k in a} if a is not None and b is not None else None
    if env["throttle_delta"] and any(env["throttle_delta"].values()):
        moved = {k: v for k, v in env["throttle_delta"].items() if v}
        warnings.append(f"CPU thermal throttling happened during the run ({sum(moved.values())} events: "
                        f"{', '.join(sorted(moved)[:4])}): results are unreliable")

    try:
        version = metadata.version("mininet-edge")
    except metadata.PackageNotFoundError:
        version = "unknown"
    report = {
        "schema": SCHEMA_ID, "schema_version": SCHEMA_VERSION,
        "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "tool": {"name": "edge-profile", "version": version},
        "command": ["edge-profile", *argv],
        "settings": {"runs": runs, "duration_s": args.duration, "rounds": args.rounds,
                     "warmup": args.warmup, "spin": args.spin,
                     "profile_runs": args.profile_runs, "seed": args.seed,
                     "input_size": list(args.input_size) if args.input_size else None,
                     "input_size_note": (f"{args.input_size[0]}x{args.input_size[1]}" if args.input_size
                                         else "from model metadata/shape (else 512x256)")},
        "environment": env, "targets": target_rows, "results": results,
        "comparison": None, "warnings": warnings,
    }
    if baseline is not None:
        report["comparison"] = compare_with_baseline(report, baseline, args.tolerance, args.metric, args.baseline)
        if not report["comparison"]["same_cpu"]:
            warnings.append("the baseline was recorded on a different CPU: the comparison mixes machines")
    try:
        validate_report(report, "the new report")
        invalid = None
    except ReportError as e:
        # A bug on our side: keep the measurements (JSON only), but fail so CI notices.
        invalid = str(e)

    from profiles.html import render_html  # numpy-heavy SVG code, only needed now

    try:
        write_atomic(out / "report.json", json.dumps(report, indent=1))
        if invalid:
            print(f"edge-profile: error: {invalid}; wrote {out / 'report.json'} unvalidated", file=sys.stderr)
            return 2
        md = render_markdown(report)
        write_atomic(out / "report.md", md)
        write_atomic(out / "report.html", render_html(report))
    except OSError as e:
        raise UsageError(f"{out}: cannot write the reports: {e.strerror or e}") from None

    failed = [r for r in results if r["error"]]
    missed = [r for r in results if r.get("verdict") and not r["verdict"]["fits"]]
    if args.json:
        print(json.dumps({"reports": [str(out / f"report.{x}") for x in ("json", "md", "html")],
                          "verdicts": [verdict_record(r) for r in results], "warnings": warnings}, indent=1))
    else:
        print(md.split("## Headline", 1)[1].split("## Emulation")[0].split("## Comparison")[0].strip())
        print(f"\nreports: {out / 'report.json'}, {out / 'report.md'}, {out / 'report.html'}")
    if args.verbosity >= 0:
        for w in warnings:
            print(f"edge-profile: warning: {w}", file=sys.stderr)
    for r in missed:
        print(f"edge-profile: {r['model_name']} on {r['target']} misses its budget: "
              f"{', '.join(k for k, ok in r['verdict']['checks'].items() if not ok)}", file=sys.stderr)
    if report["comparison"]:
        regressions = [r for r in report["comparison"]["rows"] if r["status"] in ("regression", "failed")]
        for r in regressions:
            change = "failed" if r["change_pct"] is None else f"{r['change_pct']:+.1f} %"
            print(f"REGRESSION {r['key']}: {args.metric} {change} (tolerance {args.tolerance:g} %)", file=sys.stderr)
        if regressions:
            return cli.EXIT_CHECK_FAILED
    if failed:
        return cli.EXIT_USAGE
    return cli.EXIT_CHECK_FAILED if missed else cli.EXIT_OK


def mismatch_notes(t: Target, host: dict, row: dict) -> list[str]:
    """Why a verdict on this host may not hold on the target: an INT8 model quantized with another
    preset than the target's, or kernels of another ISA than the target's."""
    notes = []
    preset = (row.get("metadata") or {}).get("quantization_preset")
    if row.get("precision") == "int8" and preset and preset != t.quantization_preset:
        notes.append(f"model quantized with preset {preset}, the target's preset is {t.quantization_preset}")
    if not t.is_host and (host.get("arch") != t.arch or host.get("isa_tier") != t.isa_tier):
        notes.append(f"measured with {host.get('arch')}/{host.get('isa_tier')} kernels, the target runs "
                     f"{t.arch}/{t.isa_tier}")
    return notes


def verdict_record(r: dict) -> dict:
    v = r.get("verdict") or {}
    lat = r.get("latency_ms") or {}
    return {"model": r["model_name"], "precision": r.get("precision"), "target": r["target"],
            "emulated": r["emulated"], "error": r.get("error"), "p50_ms": lat.get("p50"), "p90_ms": lat.get("p90"),
            "fits": v.get("fits"), "checks": v.get("checks"), "headroom_ms": v.get("headroom_ms"),
            "thread_share": v.get("thread_share"), "mismatch": v.get("mismatch", [])}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    return cli.run_command("edge-profile", lambda: run(args, argv), usage=(TargetError, ReportError))


if __name__ == "__main__":
    sys.exit(main())
