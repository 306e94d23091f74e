"""``edge-train``: train a segmentation model from a recipe file (TOML or YAML).

Runs on CPU or CUDA (auto-detected), and unchanged under ``torchrun --nproc_per_node=N`` (DDP).
Needs torch (the ``[train]`` extra): on the drone install it says so in one line.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from edge import cli

PROG = "edge-train"
TRAIN_EXTRA = ("torch", "tqdm", "matplotlib")


def build_parser() -> cli.Parser:
    ap = cli.make_parser(PROG, "Train a segmentation model from a recipe file (TOML, or YAML with PyYAML "
                               "installed). CPU or CUDA; unchanged under torchrun (DDP).")
    cli.add_config(ap, "the recipe file (.toml, or .yaml with PyYAML installed)")
    ap.add_argument("config_positional", nargs="?", metavar="CONFIG", help=argparse_suppress())
    cli.add_out(ap, "run folder for checkpoints and logs (default: runs/<name>)")
    ap.add_argument("--resume", nargs="?", const="auto", default=None,
                    help="resume from a checkpoint; bare --resume continues OUT/last.pt")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config option, e.g. --set train.iterations=2000 (repeatable)")
    ap.add_argument("--device", help="auto, cpu or cuda (default: train.device of the recipe)")
    ap.add_argument("--threads", type=int, help="torch CPU threads per process (default: train.threads)")
    ap.add_argument("--stop-at", type=int, metavar="N", help="stop after iteration N (checkpointed; resume later)")
    cli.add_json(ap, "the end-of-run summary")
    cli.add_alias(ap, "--no-progress", dest="no_progress", action="store_true")  # now --quiet
    return ap


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS  # the recipe as a positional argument: the spelling before --config


def _human(s: dict) -> str:
    best = s.get("best_metric")
    return (f"edge-train: stopped at iteration {s.get('stopped_at')} of {s.get('iterations')} after "
            f"{s.get('train_seconds', 0):.0f} s of training; best validation metric "
            f"{'none (no validation yet)' if best is None or best != best or abs(best) == float('inf') else f'{best:.2f} %'} (iteration {s.get('best_iteration', '-')}); "
            f"checkpoints in {s.get('out_dir')}")


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    config_file = args.config or args.config_positional
    if config_file is None:
        ap.error("give the recipe: --config FILE (e.g. --config configs/mininet-text.toml)")
    if args.config and args.config_positional:
        ap.error("give the recipe once: --config FILE")

    def body() -> int:
        cli.require_extra(PROG, "train", TRAIN_EXTRA)
        from mininet.checkpoint import CheckpointError
        from mininet.train import load_config, train

        overrides = list(args.overrides)
        if args.device:
            overrides.append(f'train.device="{args.device}"')
        if args.threads:
            overrides.append(f"train.threads={args.threads}")
        try:
            config = load_config(config_file, overrides)
            out = Path(args.out) if args.out else Path("runs") / str(config.get("name", "run"))
            summary = train(config, out, resume=args.resume, progress=not (args.no_progress or args.verbosity < 0),
                            stop_at=args.stop_at)
        except (ValueError, CheckpointError, FileNotFoundError) as e:
            raise cli.UsageError(str(e)) from None
        except KeyboardInterrupt:
            print("edge-train: interrupted; resume with --resume (last.pt holds the last checkpoint)",
                  file=sys.stderr)
            return cli.EXIT_INTERRUPTED
        if int(os.environ.get("RANK", "0")) == 0:
            print(json.dumps(summary, indent=2) if args.json else _human(summary))
        return cli.EXIT_OK

    return cli.run_command(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
