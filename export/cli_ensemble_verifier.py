"""``edge-ensemble-verifier``: put several text verifiers of one MiniNet model into one ONNX file
whose probability is the mean of theirs (``export.verifier.ensemble_verifiers``).

For verifiers trained already, e.g. with different ``edge-train-verifier --seed``; ``--seeds``
there trains the members and writes the same file in one go.
"""

from __future__ import annotations

import hashlib
import json
import sys

from edge import cli

PROG = "edge-ensemble-verifier"


def build_parser() -> cli.Parser:
    ap = cli.make_parser(PROG, "Put two or more text verifiers of the same MiniNet model (edge-train-verifier "
                               "files, e.g. trained with different --seed) into one ONNX file whose probability "
                               "is the mean of theirs (needs onnx, the [train] extra).")
    ap.add_argument("members", nargs="+", metavar="ONNX", help="the verifiers, two or more")
    ap.add_argument("-o", "--out", required=True, metavar="ONNX", help="where to write the ensemble")
    cli.add_json(ap, "what was written")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        cli.require_extra(PROG, "train", ["onnx"])
        from export.verifier import ensemble_verifiers

        try:
            out = ensemble_verifiers(args.members, args.out)
        except ValueError as e:
            raise cli.UsageError(str(e)) from None
        except OSError as e:
            raise cli.RuntimeFailure(f"cannot write {args.out}: {e.strerror or e}") from None
        result = {"out": str(out), "members": list(args.members),
                  "sha256": hashlib.sha256(out.read_bytes()).hexdigest()}
        print(json.dumps(result, indent=2) if args.json else
              f"{PROG}: wrote {out}, the mean of {len(args.members)} verifiers")
        return cli.EXIT_OK

    return cli.run_command(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
