"""``edge-factorize``: a trained checkpoint as a factored architecture, with no training.

``mininet-relu-lr`` is ``mininet-relu`` with its hidden upsamplings factored through a few
channels; its ``adapt_state_dict`` writes a ``mininet-relu`` (or ``mininet``) state dict in its
shape by each layer's truncated SVD. The result is an ordinary checkpoint: ``edge-export`` and
``edge-eval-seg`` read it, and ``edge-train --set train.init_from=...`` can fine-tune it further.
Its accuracy is not the source's: score it (``edge-eval-seg ... --compare``) before shipping it.
"""

from __future__ import annotations

from pathlib import Path

from edge import cli

PROG = "edge-factorize"


def build_parser() -> cli.Parser:
    ap = cli.make_parser(PROG, "Write a trained MiniNet checkpoint as a factored architecture (truncated SVD of "
                               "its upsamplings, no training), e.g. mininet-relu -> mininet-relu-lr.")
    ap.add_argument("checkpoint", help="the trained checkpoint (.pt)")
    ap.add_argument("--arch", default="mininet-relu-lr", help="the factored architecture (default: %(default)s)")
    ap.add_argument("-o", "--out", required=True, metavar="FILE", help="the checkpoint to write (.pt)")
    return ap


def factorize(src_path: str | Path, arch: str, out: str | Path) -> dict:
    """Write ``src_path`` as ``arch`` to ``out``; returns a summary (parameters, the source)."""
    from mininet.checkpoint import (RESUME_KEYS, CheckpointError, read_checkpoint, save_checkpoint,
                                    state_dict_sha256)
    from mininet.models import get_model

    src = read_checkpoint(src_path)
    try:
        model = get_model(arch, int(src["num_classes"]))
    except ValueError as e:  # an unknown name: get_model's message lists the known ones
        raise cli.UsageError(str(e)) from None
    if not hasattr(model, "adapt_state_dict"):
        raise cli.UsageError(f"{arch} is not a factored architecture (it has no adapt_state_dict)")
    state = model.adapt_state_dict(src["model"], str(src["arch"]).lower())
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"{src_path}: a {src['arch']} checkpoint cannot become {arch}: "
                              f"{str(e).strip().splitlines()[0]}") from None
    data = {k: v for k, v in src.items() if k not in RESUME_KEYS}
    data.update(arch=arch.lower(), model=model.state_dict(), metrics={},
                factorized_from={"path": str(src_path), "arch": src["arch"],
                                 "model_hash": state_dict_sha256(src["model"]),
                                 "iteration": int(src.get("iteration", 0)), "metrics": src.get("metrics", {})})
    for k in ("best_metric", "best_iteration"):
        data.pop(k, None)
    save_checkpoint(out, data)
    return {"arch": arch, "parameters": sum(p.numel() for p in model.parameters()),
            "source_parameters": sum(v.numel() for v in src["model"].values()), "out": str(out)}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        cli.require_extra(PROG, "train", ["torch"])
        from mininet.checkpoint import CheckpointError

        try:
            s = factorize(args.checkpoint, args.arch, args.out)
        except CheckpointError as e:
            raise cli.UsageError(str(e)) from None
        cli.info(PROG, f"wrote {s['out']}: {s['arch']}, {s['parameters']:,} parameters "
                       f"(the source {s['source_parameters']:,}); score it before shipping it", args.verbosity)
        return 0

    return cli.run_command(PROG, body)


if __name__ == "__main__":
    raise SystemExit(main())
