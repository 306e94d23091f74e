"""What an exported model says about itself: the one reader of its ONNX metadata.

``edge-export`` writes the ``edge.contract`` META_* keys into the model's ``metadata_props``:
class names, input size, input contract, precision, architecture. The drone's segmenter and the
evaluator (and so the INT8 accuracy gate) read them here, with the same rules, rather than each
guessing from the graph.

Output: one channel per class (logits, argmax), or for a two-class model one channel, the binary
logit l1 - l0 (export's ``binary_margin_output``): class 1 where it is > 0, probability sigmoid.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from edge.contract import (
    META_ARCHITECTURE,
    META_CLASS_NAMES,
    META_INPUT_HEIGHT,
    META_INPUT_WIDTH,
    META_PRECISION,
    InputContract,
)

__all__ = ["ModelInfo", "ModelInfoError", "read_model_info", "labels_from_logits", "BINARY_TEXT_CLASSES"]

# The paper's binary text model, when it was exported without class names.
BINARY_TEXT_CLASSES = ("background", "text")


def labels_from_logits(logits: np.ndarray) -> np.ndarray:
    """Class per pixel, N x H x W, of a float N x C x H x W output: argmax over the classes, or for
    one channel (a two-class model's binary logit) class 1 where it is > 0."""
    if logits.shape[1] == 1:
        return (logits[:, 0] > 0).astype(np.int64)
    return logits.argmax(1)


class ModelInfoError(ValueError):
    """Metadata that is present but malformed; one line naming the model and the key."""


@dataclass(frozen=True)
class ModelInfo:
    path: str
    architecture: str
    class_names: tuple[str, ...] | None  # None: no names in the metadata and not a 1- or 2-channel output
    input_size: tuple[int, int] | None  # (width, height), OpenCV's convention: metadata, else a static graph input
    static_size: tuple[int, int] | None  # the graph's own input size when it is fixed
    input_rank: int
    precision: str
    contract: InputContract
    batch_dim: int | None  # fixed batch size of the graph, None when dynamic
    metadata: dict[str, str]


def read_model_info(session, path: str) -> ModelInfo:
    """Read a loaded ``onnxruntime.InferenceSession``'s metadata and input/output shapes."""
    meta = dict(session.get_modelmeta().custom_metadata_map or {})
    inp = session.get_inputs()[0]
    shape = list(inp.shape)
    rank = len(shape)
    static = (shape[3], shape[2]) if rank == 4 and all(isinstance(v, int) for v in shape[2:]) else None
    batch_dim = shape[0] if rank and isinstance(shape[0], int) else None

    def dim(key: str) -> int | None:
        if key not in meta:
            return None
        try:
            return int(meta[key])
        except ValueError:
            raise ModelInfoError(f"model {path}: metadata {key}={meta[key]!r} is not an integer") from None

    width, height = dim(META_INPUT_WIDTH), dim(META_INPUT_HEIGHT)
    if width is not None and height is not None:
        size = (width, height)
    elif rank == 4:  # one side from the metadata, the other from a fixed graph axis
        w = width if width is not None else shape[3] if isinstance(shape[3], int) else None
        h = height if height is not None else shape[2] if isinstance(shape[2], int) else None
        size = (w, h) if w is not None and h is not None else None
    else:
        size = None

    out_shape = session.get_outputs()[0].shape
    n_out = out_shape[1] if len(out_shape) == 4 and isinstance(out_shape[1], int) else None
    names: tuple[str, ...] | None
    if META_CLASS_NAMES in meta:
        try:
            parsed = json.loads(meta[META_CLASS_NAMES])
        except json.JSONDecodeError:
            raise ModelInfoError(f"model {path}: metadata {META_CLASS_NAMES} is not a JSON list") from None
        if not isinstance(parsed, list) or not all(isinstance(n, str) for n in parsed):
            raise ModelInfoError(f"model {path}: metadata {META_CLASS_NAMES} is not a list of names")
        if n_out is not None and n_out != len(parsed) and not (n_out == 1 and len(parsed) == 2):
            raise ModelInfoError(f"model {path}: {len(parsed)} class names but the output has {n_out} channels")
        names = tuple(parsed)
    elif n_out in (1, 2):
        names = BINARY_TEXT_CLASSES
    else:
        names = None

    return ModelInfo(
        path=str(path),
        architecture=meta.get(META_ARCHITECTURE, "unknown"),
        class_names=names,
        input_size=size,
        static_size=static,
        input_rank=rank,
        precision=meta.get(META_PRECISION, "unknown"),
        contract=InputContract.from_metadata(meta),
        batch_dim=batch_dim,
        metadata=meta,
    )
