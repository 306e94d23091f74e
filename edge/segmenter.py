"""ONNX Runtime session for the exported segmentation model: a batch of BGR frames in, class masks out.

The model file describes itself (``edge.contract`` META_* keys in its ``metadata_props``): class
names, input size, input contract, precision. The segmenter reads them rather than trusting the
caller, so a model trained at another size or colour order cannot be fed wrongly.

Thread settings matter on a 2-core companion computer: ``intra_op_threads`` workers with spinning
off (a spinning pool burns a core even while it waits, stealing it from capture and telemetry) and
one inter-op thread (the graph is a chain; parallel branches buy nothing).

A batch (the keyframe selector's Q candidates) is split across the threads instead of splitting
each operator (``batch_parallel``, the default): one single-threaded session run concurrently on
each part. MiniNet's small depthwise/pointwise ops parallelise poorly inside ORT, so this costs
≈ 20 % less CPU per frame and ≈ 20 % less wall time than ORT's own 2 threads at 512×256
(bench/keyframes.py). A single image then runs on one thread.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from edge.contract import META_CLASS_NAMES, META_INPUT_HEIGHT, META_INPUT_WIDTH, SIZE_MULTIPLE, preprocess
from edge.model_info import ModelInfo, ModelInfoError, read_model_info
from edge.onnx_session import first_line, make_session

__all__ = ["Segmenter", "SegmenterError"]


class SegmenterError(RuntimeError):
    """A model that cannot be used: missing, corrupt, or not described well enough to feed."""


class Segmenter:
    """Runs the model on a list of frames in one ``session.run`` call.

    ``target_class`` names the class whose mask :meth:`masks` returns (``"text"`` for the shipped
    models). ``intra_op_threads`` / ``spinning`` / ``inter_op_threads`` go straight to ORT.
    """

    def __init__(
        self,
        model_path: str | os.PathLike,
        intra_op_threads: int = 2,
        inter_op_threads: int = 1,
        spinning: bool = False,
        target_class: str = "text",
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
        batch_parallel: bool = True,
    ):
        path = Path(model_path)
        if not path.is_file():
            raise SegmenterError(f"model not found: {path}")
        workers = max(1, int(intra_op_threads))
        self._batch_workers = workers if batch_parallel else 1
        intra = 1 if self._batch_workers > 1 else workers
        try:
            self.session = make_session(path, intra, inter_op_threads=int(inter_op_threads), spinning=spinning,
                                        providers=providers)
        except Exception as exc:  # ORT raises its own exception types for corrupt/invalid graphs
            raise SegmenterError(f"cannot load model {path}: {first_line(exc)}") from exc
        self.threads = {"intra_op": intra, "inter_op": int(inter_op_threads), "spinning": spinning,
                        "batch_workers": self._batch_workers}
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        if self._batch_workers > 1:
            self._workers()  # started now, like ORT's own pool: they inherit the caller's CPU mask
        self.info = self._read_info(path)
        if target_class not in self.info.class_names:
            raise SegmenterError(
                f"model {path} has no class {target_class!r} (classes: {', '.join(self.info.class_names)})"
            )
        self.target_index = self.info.class_names.index(target_class)
        self.target_class = target_class
        self._input_name = self.session.get_inputs()[0].name

    def _read_info(self, path: Path) -> ModelInfo:
        """The model's own description (edge.model_info), held to what this runtime can feed."""
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise SegmenterError(f"model {path}: expected one NCHW image input, got {[i.shape for i in inputs]}")
        try:
            info = read_model_info(self.session, str(path))
        except ModelInfoError as e:
            raise SegmenterError(str(e)) from None
        if info.input_size is None:
            missing = META_INPUT_WIDTH if META_INPUT_WIDTH not in info.metadata else META_INPUT_HEIGHT
            raise SegmenterError(f"model {path}: no {missing} in metadata and the graph's input size is dynamic")
        width, height = info.input_size
        if width % SIZE_MULTIPLE or height % SIZE_MULTIPLE:
            raise SegmenterError(f"model {path}: input {width}x{height} is not a multiple of {SIZE_MULTIPLE}")
        if info.class_names is None:
            raise SegmenterError(f"model {path}: no {META_CLASS_NAMES} in metadata")
        contract = info.contract
        if contract.layout != "NCHW" or contract.dtype != "float32":
            raise SegmenterError(f"model {path}: input contract {contract.layout}/{contract.dtype} is not NCHW/float32")
        return info

    @property
    def input_size(self) -> tuple[int, int]:
        return self.info.input_size

    def prepare(self, frames_bgr: list[np.ndarray]) -> np.ndarray:
        """The float32 NCHW batch the model takes (resize + scale per the model's contract)."""
        return preprocess(frames_bgr, self.info.input_size, self.info.contract, input_order="BGR")

    def run(self, batch: np.ndarray) -> np.ndarray:
        """Raw model output (N, C, H, W) for a prepared batch."""
        n = batch.shape[0]
        b = self.info.batch_dim
        if b is None:
            parts = np.array_split(batch, min(n, self._batch_workers)) if n > 1 else [batch]
        else:
            # A graph exported with a fixed batch size: feed it in chunks of that size (padded).
            parts = []
            for i in range(0, n, b):
                chunk = batch[i : i + b]
                if chunk.shape[0] < b:
                    pad = np.zeros((b - chunk.shape[0],) + chunk.shape[1:], dtype=chunk.dtype)
                    chunk = np.concatenate([chunk, pad])
                parts.append(chunk)
        if len(parts) == 1:
            out = [self._run_one(parts[0])]
        else:
            # session.run releases the GIL and is safe to call concurrently on one session
            out = list(self._workers().map(self._run_one, parts))
        return (out[0] if len(out) == 1 else np.concatenate(out))[:n]

    def _run_one(self, x: np.ndarray) -> np.ndarray:
        return self.session.run(None, {self._input_name: x})[0]

    def _workers(self) -> ThreadPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self._batch_workers, thread_name_prefix="segmenter")
                # the executor spawns threads on demand; a barrier makes it start all of them now
                barrier = threading.Barrier(self._batch_workers)
                for f in [self._pool.submit(barrier.wait, 10.0) for _ in range(self._batch_workers)]:
                    f.result()
            return self._pool

    def close(self) -> None:
        """Stop the batch worker threads (they are also stopped at interpreter exit)."""
        with self._pool_lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None

    def masks(self, frames_bgr: list[np.ndarray]) -> np.ndarray:
        """Boolean (N, H, W) masks of ``target_class`` at the model's resolution, in one model call."""
        if len(frames_bgr) == 0:
            w, h = self.info.input_size
            return np.zeros((0, h, w), dtype=bool)
        return self.masks_from_logits(self.run(self.prepare(frames_bgr)))

    def masks_from_logits(self, logits: np.ndarray) -> np.ndarray:
        n = len(self.info.class_names)
        if logits.ndim != 4 or not (logits.shape[1] == n or (logits.shape[1] == 1 and n == 2)):
            raise SegmenterError(f"model output shape {logits.shape} does not match {n} classes")
        if logits.shape[1] == 1:
            # Binary logit l1 - l0: class 1 where it is > 0 (argmax's tie goes to class 0 too).
            return logits[:, 0] > 0 if self.target_index == 1 else logits[:, 0] < 0
        if logits.shape[1] == 2:
            # Binary model: comparing two channels is argmax without the reduction.
            other = 1 - self.target_index
            return logits[:, self.target_index] > logits[:, other]
        return np.argmax(logits, axis=1) == self.target_index
