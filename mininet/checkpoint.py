"""Training checkpoints: one file holds the weights, what the model is, and how to resume.

Format (read by ``export`` as well): ``torch.save`` of a dict with ``arch``, ``num_classes``,
``class_names``, ``input_size`` ([W, H]), ``model`` (state_dict), ``config`` (training config),
``config_hash``, ``metrics`` (validation metrics), ``iteration``, and for resume ``optimizer``,
``scheduler``, ``rng``. Only tensors and plain Python values are stored, so the file loads with
``torch.load(weights_only=True)``: a checkpoint never executes code.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from edge.durable import write_atomic
from mininet.models import get_model, list_models

__all__ = [
    "CheckpointError", "FORMAT_VERSION", "config_hash", "state_dict_sha256", "save_checkpoint",
    "read_checkpoint", "load_checkpoint", "release_checkpoint", "RESUME_KEYS",
]

FORMAT_VERSION = 1
_REQUIRED = ("arch", "num_classes", "model")


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable or not one of ours; the message is one line."""


def config_hash(config: dict) -> str:
    """sha256 of the config as canonical JSON (sorted keys), so equal recipes hash equal."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()


def state_dict_sha256(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over parameter names, shapes and bytes in name order: identical weights, identical hash."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_checkpoint(path: str | Path, ckpt: dict[str, Any]) -> Path:
    """Write atomically (temp file + rename): a full disk or a kill mid-write never destroys the
    previous checkpoint at ``path``."""
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(f"checkpoint dict lacks {', '.join(missing)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = dict(ckpt)
    data.setdefault("format_version", FORMAT_VERSION)
    if "config" in data and "config_hash" not in data:
        data["config_hash"] = config_hash(data["config"])
    buf = io.BytesIO()
    torch.save(data, buf)
    try:
        write_atomic(path, buf.getvalue())
    except OSError as e:
        raise CheckpointError(f"cannot write checkpoint {path}: {e.strerror or e}") from None
    return path


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict, validated; CheckpointError with one line on any problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        # TorchVersion: a str subclass older checkpoints stored for ``torch_version``
        with torch.serialization.safe_globals([torch.torch_version.TorchVersion]):
            data = torch.load(path, map_location=map_location, weights_only=True)
    except (zipfile.BadZipFile, EOFError, RuntimeError, OSError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"cannot read checkpoint {path} (corrupt or not a torch file): {first}") from None
    except Exception as e:  # the unpickler raises assorted types on garbage bytes
        raise CheckpointError(f"cannot read checkpoint {path}: {type(e).__name__}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} is not a MiniNet Edge checkpoint (holds {type(data).__name__}, not a dict)")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise CheckpointError(f"{path} is not a MiniNet Edge checkpoint (lacks {', '.join(missing)})")
    if str(data["arch"]).lower() not in list_models():
        raise CheckpointError(f"{path}: unknown architecture {data['arch']!r}; known: {', '.join(list_models())}")
    return data


def build_model(meta: dict[str, Any]) -> nn.Module:
    return get_model(str(meta["arch"]), int(meta["num_classes"]))


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """(model in eval mode with the weights loaded, metadata dict). The metadata is the checkpoint
    without ``model``, with defaults filled in: ``class_names`` and ``input_size`` ([W, H])."""
    data = read_checkpoint(path, map_location)
    model = build_model(data)
    try:
        model.load_state_dict(data["model"])
    except (RuntimeError, TypeError, AttributeError) as e:
        first = str(e).strip().splitlines()[0]
        raise CheckpointError(f"{path}: weights do not fit {data['arch']} with {data['num_classes']} classes: {first}") from None
    model.eval()
    meta = {k: v for k, v in data.items() if k not in ("model", "model_train")}
    n = int(meta["num_classes"])
    meta.setdefault("class_names", ["background", "text"] if n == 2 else [f"class_{i}" for i in range(n)])
    meta["input_size"] = [int(v) for v in meta.get("input_size") or (512, 256)]
    meta.setdefault("metrics", {})
    meta.setdefault("iteration", 0)
    meta.setdefault("config", {})
    meta.setdefault("config_hash", config_hash(meta["config"]))
    meta["model_hash"] = state_dict_sha256(data["model"])
    return model, meta


# what only resuming a run needs; a release and a factored copy leave it out
RESUME_KEYS = ("optimizer", "scheduler", "rng", "model_train")


def release_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """Copy of a training checkpoint without the resume state (optimizer, schedule, RNG): a third
    of the size, everything ``load_checkpoint`` and ``export`` read is kept."""
    data = read_checkpoint(src)
    return save_checkpoint(dst, {k: v for k, v in data.items() if k not in RESUME_KEYS})
