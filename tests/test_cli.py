"""The command-line conventions of docs/cli.md, checked on every command of [project.scripts]:
--version, help on every option and subcommand with defaults shown, hidden old spellings, one-line
usage errors with exit 2, no traceback, SIGPIPE, and the drone install's one-line messages."""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from helpers import BLOCK_TORCH, make_icdar_folder, make_red_text_model

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def _parser(script: str) -> argparse.ArgumentParser:
    module = importlib.import_module(SCRIPTS[script].split(":")[0])
    return module.build_parser()


def _all_parsers(p: argparse.ArgumentParser, name: str):
    yield name, p
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            helps = {c.dest: c.help for c in a._choices_actions}
            for sub, sp in a.choices.items():
                assert helps.get(sub), f"{name} {sub}: subcommand without help"
                yield from _all_parsers(sp, f"{name} {sub}")


def test_the_twelve_commands_are_all_here():
    assert set(SCRIPTS) == {"edge-export", "edge-profile", "edge-train", "edge-eval-seg", "edge-queue", "edge-ground",
                            "edge-keygen", "edge-daemon", "edge-replay", "edge-train-verifier", "edge-factorize",
                            "edge-ensemble-verifier"}


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_every_option_has_help_and_the_shared_flags(script):
    top = _parser(script)
    assert top.prog == script
    flags = {s for a in top._actions for s in a.option_strings}
    assert {"--version", "--quiet", "--verbose", "-q", "-v"} <= flags, script
    for name, p in _all_parsers(top, script):
        for a in p._actions:
            if a.help == argparse.SUPPRESS or isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            assert a.help and a.help.strip(), f"{name} {a.option_strings or a.dest}: no help text"
        text = p.format_help()
        assert "Traceback" not in text
        for a in p._actions:  # a default worth saying is said
            if a.option_strings and a.help != argparse.SUPPRESS and a.default not in (None, False, [], argparse.SUPPRESS) \
                    and not isinstance(a, (argparse._StoreConstAction, argparse._HelpAction, argparse._VersionAction)):
                assert "default" in p._get_formatter()._format_action(a).lower(), f"{name} {a.option_strings}"


def test_output_folder_config_and_json_follow_one_spelling():
    out_flag = {s: {o for a in _parser(s)._actions for o in a.option_strings} for s in SCRIPTS}
    for s in ("edge-export", "edge-profile", "edge-train", "edge-replay", "edge-queue", "edge-ground"):
        assert {"-o", "--out"} <= out_flag[s], s
    for s in ("edge-train", "edge-queue", "edge-daemon"):
        assert "--config" in out_flag[s], s
    for s in ("edge-export", "edge-profile", "edge-train", "edge-eval-seg", "edge-replay", "edge-train-verifier",
              "edge-ensemble-verifier"):
        assert "--json" in out_flag[s], s


@pytest.mark.parametrize("script,old,new", [
    ("edge-export", ["ck.pt", "--outdir", "d", "--latency-runs", "7"], {"out": Path("d"), "runs": 7}),
    ("edge-profile", ["m.onnx", "--target", "host-2t", "--no-progress"], {"no_progress": True}),
    ("edge-train", ["recipe.toml", "--no-progress"], {"config_positional": "recipe.toml", "no_progress": True}),
    ("edge-queue", ["--root", "box", "stats"], {"out": "box"}),
    ("edge-ground", ["--root", "store", "--http", "127.0.0.1:0"], {"out": "store"}),
    ("edge-daemon", ["-c", "d.toml", "--check-config"], {"config": "d.toml", "check_config": True}),
    ("edge-eval-seg", ["m.onnx", "dir", "--progress"], {"old_progress": True}),
])
def test_old_spellings_still_parse_but_are_hidden(script, old, new):
    p = _parser(script)
    ns = p.parse_args(old)
    for k, v in new.items():
        assert getattr(ns, k) == v, (script, k)
    shown = p.format_help()
    for flag in ("--outdir", "--latency-runs", "--no-progress", "--root", "--progress"):
        assert f"{flag} " not in shown and f"{flag}\n" not in shown, (script, flag)


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_bad_usage_is_one_line_and_exit_2(script, capsys):
    module = importlib.import_module(SCRIPTS[script].split(":")[0])
    with pytest.raises(SystemExit) as e:
        module.main(["--no-such-option"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{script}: error:") and "--help" in err[0], err


@pytest.mark.parametrize("args,says", [
    (["--max-window", "-3"], "--max-window: must be >= 1"),
    (["--border", "2"], "--border: must be >= 0 and < 0.5"),
    (["--fps", "0"], "--fps: must be > 0"),
    (["--budgets", "0,50"], "--budgets must be percentages"),
])
def test_replay_refuses_bad_values_in_one_line(tmp_path, capsys, args, says):
    from edge.replay.cli import main

    try:
        rc = main([str(REPO / "edge" / "samples" / "text_sign.mp4"), "-o", str(tmp_path / "r"), "--mode", "base",
                   *args])
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and says in err[0], err
    assert not (tmp_path / "r" / "keyframes.jsonl").exists()


def test_ground_refuses_a_port_out_of_range(tmp_path, capsys):
    from ground.cli import main

    assert main(["-o", str(tmp_path / "g"), "--http", "127.0.0.1:99999"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "port in 0..65535" in err[0]


def test_progress_is_a_bar_on_a_terminal_and_lines_otherwise():
    import io

    from edge.cli import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        with Progress("edge-x", 10, stream=stream, unit="frames") as bar:
            bar.stage("selecting")
            bar.update(5)
    assert "\r[" in tty.getvalue() and "50%" in tty.getvalue()
    assert "\r" not in pipe.getvalue() and pipe.getvalue().startswith("edge-x: selecting, 0/10 frames")
    quiet = io.StringIO()
    with Progress("edge-x", 10, stream=quiet, enabled=False) as bar:
        bar.stage("x")
        bar.update(3)
    assert quiet.getvalue() == ""


def test_a_bug_is_one_line_exit_3_and_the_traceback_on_request(capsys, monkeypatch):
    from edge import cli

    def boom():
        raise KeyError("oops")

    assert cli.run_command("edge-x", boom) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "internal error" in err[0] and "EDGE_DEBUG=1" in err[0]
    monkeypatch.setenv("EDGE_DEBUG", "1")
    with pytest.raises(KeyError):
        cli.run_command("edge-x", boom)


@pytest.mark.slow
def test_closed_pipe_is_not_a_traceback(tmp_path):
    """`edge-daemon status --json | head`: the reader goes away before the write."""
    status = tmp_path / "status.json"
    status.write_text('{"state": "running", "pid": 1, "updated_unix": 0, "big": "' + "x" * 200000 + '"}')
    r = subprocess.run(["bash", "-c", f'"{sys.executable}" -m edge.daemon status --json --status-file "{status}" '
                                      '| head -c 10 >/dev/null; echo "rc=${PIPESTATUS[0]}" >&2'],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert "Traceback" not in r.stderr and "BrokenPipeError" not in r.stderr, r.stderr
    assert "rc=141" in r.stderr or "rc=3" in r.stderr or "rc=0" in r.stderr, r.stderr


_BLOCK_TORCH = BLOCK_TORCH + r"""
import runpy
sys.argv = sys.argv[1:]
runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
"""


def _without_torch(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _BLOCK_TORCH, *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd, env={**os.environ, "PYTHONPATH": str(REPO)})


@pytest.mark.slow
def test_drone_install_commands_say_what_is_missing_in_one_line(tmp_path):
    ck = REPO / "models" / "dev" / "mininet-text-quick.pt"
    for module, args, prog in (("mininet.cli_train", ["--config", str(REPO / "configs" / "mininet-text.toml")], "edge-train"),
                               ("export.cli", [str(ck), "-o", str(tmp_path / "x")], "edge-export"),
                               ("mininet.cli_eval", [str(ck), str(tmp_path)], "edge-eval-seg"),
                               ("mininet.cli_factorize", [str(ck), "-o", str(tmp_path / "f.pt")], "edge-factorize")):
        r = _without_torch(module, *args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 3 and lines == [f"{prog} needs the [train] extra: pip install 'mininet-edge[train]'"], \
            (module, r.stderr)
        helped = _without_torch(module, "--help")
        assert helped.returncode == 0 and "usage:" in helped.stdout, helped.stderr
    assert not (tmp_path / "x" / "model.onnx").exists()


@pytest.mark.slow
def test_eval_seg_scores_an_onnx_model_without_torch(tmp_path):
    model = make_red_text_model(tmp_path / "red.onnx", 128, 64)
    folder = make_icdar_folder(tmp_path / "icdar", n=3)
    r = _without_torch("mininet.cli_eval", str(model), str(folder), "--json", "-q")
    assert r.returncode == 0, r.stderr
    import json

    out = json.loads(r.stdout)
    assert out["images"] == 3 and 0 <= out["iou"] <= 100 and out["model"]["kind"] == "onnx"
