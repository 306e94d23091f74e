"""The equal-weight mean of several checkpoints' weights (a "model soup"): a diagnostic of this
folder's rule (README.md), not a project command. Every floating-point tensor of the ``model``
state is averaged; the rest of the checkpoint (architecture, config, metrics) is the first's,
with the metrics dropped, since they were measured on the first alone.

    python models/mininet-text/training/seed-spread/soup.py OUT.pt A.pt B.pt [C.pt ...]
"""

import sys

import torch

from mininet.checkpoint import RESUME_KEYS, CheckpointError, read_checkpoint, save_checkpoint


def soup(paths: list[str]) -> dict:
    parts = [read_checkpoint(p) for p in paths]
    first = parts[0]
    for p, part in zip(paths[1:], parts[1:]):
        if part["arch"] != first["arch"] or part["model"].keys() != first["model"].keys():
            raise CheckpointError(f"{p}: not the same architecture as {paths[0]}")
    state = {}
    for name, tensor in first["model"].items():
        if tensor.is_floating_point():
            state[name] = torch.stack([part["model"][name].double() for part in parts]).mean(0).to(tensor.dtype)
        else:
            state[name] = tensor.clone()
    out = {k: v for k, v in first.items() if k not in RESUME_KEYS and k not in ("metrics", "best_metric", "best_iteration")}
    out["model"] = state
    out["soup_of"] = list(paths)
    return out


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__.strip().splitlines()[-1].strip())
    try:
        save_checkpoint(sys.argv[1], soup(sys.argv[2:]))
    except CheckpointError as e:
        sys.exit(f"soup: {e}")
    print(f"soup: wrote {sys.argv[1]} (mean of {len(sys.argv) - 2})")
