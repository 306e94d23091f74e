"""torch -> one self-contained ONNX file with the metadata the runtime reads.

torch 2.13's default (dynamo) exporter writes weights to an external ``.onnx.data`` file when
given a path, and ``quant_pre_process`` cannot read such a model; so the export is done into
memory with ``external_data=False`` and saved as one file.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from edge.contract import (
    INPUT_CONTRACT, META_ARCHITECTURE, META_CLASS_NAMES, META_CONFIG_HASH, META_INPUT_HEIGHT,
    META_INPUT_WIDTH, META_METRICS, META_MODEL_HASH, META_PRECISION, SIZE_MULTIPLE,
)

__all__ = ["OPSET", "ExportError", "check_input_size", "export_onnx", "build_metadata", "set_metadata",
           "read_metadata", "INPUT_NAME", "OUTPUT_NAME"]

# ORT 1.32 runs opset 18 everywhere (CPU EP and the quantizer); torchlib is written at 18, so
# no version conversion happens on export.
OPSET = 18
INPUT_NAME = "input"
OUTPUT_NAME = "logits"


class ExportError(ValueError):
    """Export failed for a reason the user can fix; the message is one line."""


def check_input_size(width: int, height: int) -> None:
    if width <= 0 or height <= 0 or width % SIZE_MULTIPLE or height % SIZE_MULTIPLE:
        w = max(SIZE_MULTIPLE, round(width / SIZE_MULTIPLE) * SIZE_MULTIPLE)
        h = max(SIZE_MULTIPLE, round(height / SIZE_MULTIPLE) * SIZE_MULTIPLE)
        raise ExportError(f"input size {width}x{height} (WxH) is not divisible by {SIZE_MULTIPLE}; use e.g. {w}x{h}")


def build_metadata(meta: dict[str, Any], input_size: tuple[int, int], precision: str = "fp32") -> dict[str, str]:
    """metadata_props for a model exported from checkpoint metadata ``meta``."""
    props = dict(INPUT_CONTRACT.to_metadata())
    props.update({
        META_ARCHITECTURE: str(meta.get("arch", "mininet")).lower(),
        META_CLASS_NAMES: json.dumps(list(meta.get("class_names") or [])),
        META_INPUT_WIDTH: str(int(input_size[0])),
        META_INPUT_HEIGHT: str(int(input_size[1])),
        META_MODEL_HASH: str(meta.get("model_hash", "")),
        META_CONFIG_HASH: str(meta.get("config_hash", "")),
        META_METRICS: json.dumps(meta.get("metrics") or {}, sort_keys=True, default=str),
        META_PRECISION: precision,
    })
    return props


def set_metadata(model: onnx.ModelProto, props: dict[str, str]) -> None:
    existing = {p.key: p for p in model.metadata_props}
    for k, v in props.items():
        if k in existing:
            existing[k].value = v
        else:
            p = model.metadata_props.add()
            p.key, p.value = k, v


def read_metadata(model: onnx.ModelProto | str | Path) -> dict[str, str]:
    if not isinstance(model, onnx.ModelProto):
        model = onnx.load(str(model), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}


@contextlib.contextmanager
def _quiet():
    """The dynamo exporter prints progress lines and torchvision warnings; keep the CLI readable."""
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch._dynamo", "torch.export", "onnxscript")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    buf = io.StringIO()
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(buf):
            warnings.simplefilter("ignore")
            yield buf
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def export_onnx(model, input_size: tuple[int, int], metadata: dict[str, str] | None = None,
                dynamic_batch: bool = False, batch: int = 1) -> onnx.ModelProto:
    """Export ``model`` (eval mode) for NCHW input of ``input_size`` = (W, H).

    Static batch ``batch`` or, with ``dynamic_batch``, a symbolic first dimension.
    The result passes ``onnx.checker`` (full check) and has ``metadata`` in metadata_props.
    """
    import torch

    width, height = int(input_size[0]), int(input_size[1])
    check_input_size(width, height)
    if batch < 1:
        raise ExportError(f"batch must be >= 1, got {batch}")
    model = model.eval()
    x = torch.zeros(2 if dynamic_batch else batch, 3, height, width)
    kwargs: dict[str, Any] = dict(input_names=[INPUT_NAME], output_names=[OUTPUT_NAME], opset_version=OPSET,
                                  dynamo=True, external_data=False, optimize=True)
    if dynamic_batch:
        kwargs["dynamic_shapes"] = ({0: torch.export.Dim("batch", min=1, max=1024)},)
    try:
        with _quiet(), torch.no_grad():
            program = torch.onnx.export(model, (x,), **kwargs)
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ExportError(f"torch.onnx.export failed: {first}") from None
    proto = program.model_proto
    _strip_node_metadata(proto)
    if dynamic_batch:  # name the symbolic dim the same on input and output
        for vi in (proto.graph.input[0], proto.graph.output[0]):
            d = vi.type.tensor_type.shape.dim[0]
            d.ClearField("dim_value")
            d.dim_param = "batch"
    if metadata:
        set_metadata(proto, metadata)
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as e:
        raise ExportError(f"exported model fails onnx.checker: {str(e).splitlines()[0]}") from None
    return proto


# Node metadata the dynamo exporter writes: stack traces carry the build machine's paths and
# FX dumps, neither belongs in a shipped model. The module scopes stay (they name the layers in
# the per-layer error report and let ``--exclude-nodes`` users find them).
_KEEP_NODE_METADATA = {"namespace", "pkg.torch.onnx.name_scopes"}


def _strip_node_metadata(model: onnx.ModelProto) -> None:
    for n in model.graph.node:
        keep = [(p.key, p.value) for p in n.metadata_props if p.key in _KEEP_NODE_METADATA]
        del n.metadata_props[:]
        for k, v in keep:
            e = n.metadata_props.add()
            e.key, e.value = k, v


def save_model(model: onnx.ModelProto, path: str | Path) -> Path:
    """Save as one file with inline weights (our models are a few MB), atomically."""
    from edge.durable import write_atomic

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        write_atomic(path, model.SerializeToString())
    except OSError as e:
        raise ExportError(f"cannot write {path}: {e.strerror or e}") from None
    return path


def random_input(input_size: tuple[int, int], batch: int = 1, seed: int = 0) -> np.ndarray:
    """A contract-range input (x/255 - 0.5 lies in [-0.5, 0.5])."""
    rng = np.random.default_rng(seed)
    return (rng.random((batch, 3, int(input_size[1]), int(input_size[0])), dtype=np.float32) - 0.5)
