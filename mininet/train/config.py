"""Training configuration: a TOML (or YAML) file with [model], [data], [augment] and [train].

Every option has a default here, unknown options are errors (a typo must not silently train
the wrong recipe), and relative data paths resolve against the working directory first, then
the config file's folder.
"""

from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path
from typing import Any

__all__ = ["DEFAULTS", "load_config", "merge_config", "apply_overrides", "resolve_paths"]

DEFAULTS: dict[str, Any] = {
    "name": "mininet-text",
    "model": {"arch": "mininet", "num_classes": 2, "class_names": ["background", "text"],
              "input_size": [512, 256], "dropout": None},   # None: the architecture's own rate
    "data": {"seed": 0, "train": [], "val": None, "val_limit": 0},
    # PP-OCRv4 det as a distillation teacher (mininet.data.teacher): off while cache is empty
    "teacher": {"cache": "", "limit_side_len": 736, "box_thresh": 0.5, "unclip_ratio": 1.6, "threads": 2},
    "augment": {},
    "train": {
        "iterations": 20000, "batch_size": 8, "lr": 1e-3, "lr_min": 1e-6, "poly_power": 0.9,
        "class_weight_power": 0.5, "iou_loss_weight": 0.0, "distill_weight": 0.0, "ema_decay": 0.0, "class_weight_samples": 64, "seed": 0, "val_every": 500,
        "checkpoint_every": 250, "snapshot_every": 0, "crop_size": [], "init_from": "", "log_every": 10, "num_workers": 1, "threads": 0, "device": "auto",
    },
}
_PATH_KEYS = ("path", "annotations", "images", "words_dir", "vocab_icdar")


def _read(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"cannot read config {path}: {e.strerror or e}") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ValueError(f"{path}: YAML configs need PyYAML (pip install pyyaml); or use TOML") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: invalid YAML: {str(e).splitlines()[0]}") from None
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: invalid TOML: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a config must be a table/mapping at the top level")
    return data


def merge_config(user: dict, defaults: dict = DEFAULTS, where: str = "") -> dict:
    out = copy.deepcopy(defaults)
    for k, v in user.items():
        if k not in defaults:
            raise ValueError(f"unknown config option {where + k!r}")
        if isinstance(defaults[k], dict) and defaults[k] and k != "augment":
            if not isinstance(v, dict):
                raise ValueError(f"config option {where + k!r} must be a table")
            out[k] = merge_config(v, defaults[k], f"{where}{k}.")
        else:
            out[k] = copy.deepcopy(v)
    return out


def _is_table_list(value) -> bool:
    """A TOML array of tables, such as ``[[data.train]]``."""
    return isinstance(value, list) and bool(value) and all(isinstance(e, dict) for e in value)


def apply_overrides(config: dict, overrides: list[str]) -> dict:
    """``section.key=value`` pairs (value parsed as TOML, else taken as a string). A number picks
    an entry of a list of tables, counted from 0: ``data.train.1.weight=3.0`` sets the second
    ``[[data.train]]`` source's weight."""
    config = copy.deepcopy(config)
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"bad override {item!r}; use section.key=value")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = config
        parts = key.split(".")
        for p in parts[:-1]:
            if isinstance(node, list):
                if not (p.isdigit() and int(p) < len(node)):
                    raise ValueError(f"override {key!r}: {p!r} is not an entry of that list (0 to {len(node) - 1})")
                node = node[int(p)]
            elif isinstance(node.get(p), dict) or _is_table_list(node.get(p)):
                node = node[p]
            else:
                raise ValueError(f"override {key!r}: no section {p!r}")
        if isinstance(node, list):
            raise ValueError(f"override {key!r}: name an entry of the list, counted from 0, then its option")
        if parts[-1] not in node and node is not config.get("augment"):
            raise ValueError(f"override {key!r}: unknown option")
        node[parts[-1]] = value
    return config


def resolve_paths(config: dict, base: Path | None) -> dict:
    config = copy.deepcopy(config)

    def fix(p: str) -> str:
        q = Path(p).expanduser()
        if q.is_absolute() or q.exists() or base is None:
            return str(q)
        alt = base / q
        return str(alt if alt.exists() else q)

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k in _PATH_KEYS and isinstance(v, str):
                    node[k] = fix(v)
                else:
                    walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(config["data"])
    return config


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> dict:
    user = _read(Path(path)) if path else {}
    config = merge_config(user)
    config = apply_overrides(config, overrides or [])
    config = resolve_paths(config, Path(path).resolve().parent if path else None)
    json.dumps(config)  # must be JSON-able: it is hashed and stored in checkpoints
    if not config["data"]["train"]:
        raise ValueError("config has no [[data.train]] sources")
    return config
