"""Segmentation metrics and evaluation of a checkpoint or an ONNX model on an ICDAR-2015 folder.

Metrics are accumulated over the dataset (sum of intersections / sum of unions), never averaged
per image: an image with one tiny word would otherwise weigh as much as a sign-covered one.
Pixels labelled ``IGNORE_INDEX`` count nowhere.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from edge.contract import INPUT_CONTRACT, META_ARCHITECTURE, META_PRECISION, SIZE_MULTIPLE, preprocess
from edge.evaluation.bootstrap import paired_iou_difference
from edge.model_info import labels_from_logits
from mininet.data.icdar2015 import IGNORE_INDEX, IcdarFolder

__all__ = [
    "SegmentationMetrics", "binary_scores", "Predictor", "TorchPredictor", "OnnxPredictor", "PeerPredictor",
    "VerifiedPredictor", "ShapedPredictor", "load_predictor", "PEER_MODELS", "is_peer",
    "evaluate_folder", "compare_folder", "paired_iou_difference", "parse_size",
]


def binary_scores(tp: int, fp: int, fn: int) -> dict[str, float]:
    """Text IoU, precision and recall in percent (0 where undefined) from pixel counts."""
    def pct(num, den):
        return 100.0 * num / den if den > 0 else 0.0
    return {"iou": pct(tp, tp + fp + fn), "precision": pct(tp, tp + fp), "recall": pct(tp, tp + fn),
            "tp": int(tp), "fp": int(fp), "fn": int(fn)}


class SegmentationMetrics:
    """Confusion-matrix accumulator. ``update(pred, target)`` takes integer label maps of equal
    shape; target pixels equal to ``ignore_index`` are skipped."""

    def __init__(self, num_classes: int, ignore_index: int = IGNORE_INDEX):
        if num_classes < 2:
            raise ValueError("SegmentationMetrics: need at least 2 classes")
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.confusion = np.zeros((num_classes, num_classes), dtype=np.int64)  # [target, pred]

    def update(self, pred, target) -> None:
        pred = np.asarray(pred).reshape(-1).astype(np.int64)
        target = np.asarray(target).reshape(-1).astype(np.int64)
        if pred.shape != target.shape:
            raise ValueError(f"prediction has {pred.size} pixels, target {target.size}")
        keep = target != self.ignore_index
        pred, target = pred[keep], target[keep]
        if target.size and (target.max() >= self.num_classes or target.min() < 0):
            raise ValueError(f"target label {int(target.max())} outside 0..{self.num_classes - 1} (and not ignore)")
        pred = np.clip(pred, 0, self.num_classes - 1)
        self.confusion += np.bincount(target * self.num_classes + pred,
                                      minlength=self.num_classes ** 2).reshape(self.num_classes, self.num_classes)

    def merge(self, other: "SegmentationMetrics") -> None:
        self.confusion += other.confusion

    def per_class_iou(self) -> np.ndarray:
        """IoU per class in percent; NaN where a class never occurs in target nor prediction."""
        tp = np.diag(self.confusion).astype(np.float64)
        union = self.confusion.sum(0) + self.confusion.sum(1) - tp
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(union > 0, 100.0 * tp / union, np.nan)

    def binary(self, positive: int = 1) -> dict[str, float]:
        """Text IoU, precision and recall (percent) of class ``positive`` against the rest."""
        c = self.confusion
        tp = int(c[positive, positive])
        return binary_scores(tp, int(c[:, positive].sum()) - tp, int(c[positive, :].sum()) - tp)

    def summary(self, class_names: list[str] | None = None) -> dict[str, Any]:
        """Binary: iou/precision/recall of class 1 (plus miou). Multi-class: miou and per-class IoU."""
        ious = self.per_class_iou()
        valid = ious[~np.isnan(ious)]
        out: dict[str, Any] = {"miou": float(valid.mean()) if valid.size else 0.0,
                               "pixel_accuracy": float(100.0 * np.trace(self.confusion) / max(1, self.confusion.sum()))}
        names = class_names or [str(i) for i in range(self.num_classes)]
        out["class_iou"] = {n: (None if np.isnan(v) else float(v)) for n, v in zip(names, ious)}
        if self.num_classes == 2:
            out.update(self.binary(1))
        return out


def parse_size(text: str) -> tuple[int, int]:
    """``"512x256"`` -> (512, 256), checked against the model's size multiple."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"bad size {text!r}; use WxH, e.g. 512x256") from None
    if w <= 0 or h <= 0 or w % SIZE_MULTIPLE or h % SIZE_MULTIPLE:
        raise ValueError(f"size {w}x{h} must be positive multiples of {SIZE_MULTIPLE}")
    return w, h


class Predictor:
    """Turns a BGR uint8 image into a label map at the model's input size."""

    input_size: tuple[int, int]  # (W, H)
    class_names: list[str]
    description: dict[str, Any]

    def predict(self, image: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def logit_map(self, image: np.ndarray) -> np.ndarray:
        """The binary logit l_text - l_background (float32 H × W at the input size) of a two-class model."""
        raise TypeError(f"{type(self).__name__} has no logit map (a text verifier needs a MiniNet model)")

    def frame_text(self, image: np.ndarray, shape: str = "nearest") -> np.ndarray:
        """Boolean text mask at the image's own size: the label map nearest-neighbour, or (a
        two-class model) its regions drawn as ``shape`` (``edge.text_regions``)."""
        if shape != "nearest":
            from edge.text_regions import frame_mask
            return frame_mask(self.logit_map(image), (image.shape[1], image.shape[0]), shape)
        text_class = self.class_names.index("text") if "text" in self.class_names else 1
        pred = (self.predict(image) == text_class).astype(np.uint8)
        return cv2.resize(pred, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST).astype(bool)


class ShapedPredictor(Predictor):
    """A two-class MiniNet predictor (with or without a verifier) whose text regions are drawn at
    the image's size in one of ``edge.text_regions.SHAPES`` instead of ``nearest``."""

    def __init__(self, inner: Predictor, shape: str):
        from edge.text_regions import SHAPES

        if shape not in SHAPES:
            raise ValueError(f"unknown region shape {shape!r}; choose one of {', '.join(SHAPES)}")
        self.inner = inner
        self.shape = shape
        self.input_size = inner.input_size
        self.class_names = inner.class_names
        self.description = {**inner.description, "region_shape": shape}

    def predict(self, image: np.ndarray) -> np.ndarray:
        return self.inner.predict(image)

    def logit_map(self, image: np.ndarray) -> np.ndarray:
        return self.inner.logit_map(image)

    def frame_text(self, image: np.ndarray, shape: str | None = None) -> np.ndarray:
        return self.inner.frame_text(image, shape or self.shape)


class TorchPredictor(Predictor):
    def __init__(self, model, input_size: tuple[int, int], class_names: list[str] | None = None,
                 description: dict | None = None, device: str = "cpu"):
        import torch
        self.torch = torch
        self.model = model.to(device).eval()
        self.device = device
        self.input_size = tuple(input_size)
        n = getattr(model, "num_classes", 2)
        self.class_names = list(class_names or (["background", "text"] if n == 2 else [str(i) for i in range(n)]))
        self.description = description or {"kind": "torch", "arch": type(model).__name__.lower()}

    def _logits(self, image: np.ndarray):
        x = self.torch.from_numpy(preprocess(image, self.input_size)).to(self.device)
        with self.torch.inference_mode():
            return self.model(x)

    def predict(self, image: np.ndarray) -> np.ndarray:
        return self._logits(image).argmax(1)[0].to("cpu", self.torch.uint8).numpy()

    def logit_map(self, image: np.ndarray) -> np.ndarray:
        return _binary_logit(self._logits(image)[0].float().cpu().numpy(), self.class_names)


class OnnxPredictor(Predictor):
    """onnxruntime session; input size, class names and the input contract come from the
    metadata that ``export`` writes (edge/contract.py keys), or from a static input shape."""

    def __init__(self, path: str | Path, input_size: tuple[int, int] | None = None, threads: int | None = None):
        from edge.model_info import read_model_info
        from edge.onnx_session import first_line, make_session

        path = Path(path)
        if not path.is_file():
            raise ValueError(f"ONNX model not found: {path}")
        try:
            self.session = make_session(path, threads)
        except Exception as e:
            raise ValueError(f"cannot load ONNX model {path}: {first_line(e)}") from None
        info = read_model_info(self.session, str(path))  # the drone's reader and rules (ModelInfoError)
        meta = info.metadata
        self.contract = info.contract
        self.input_name = self.session.get_inputs()[0].name
        static = info.static_size
        size = tuple(input_size) if input_size else info.input_size
        if size is None:
            raise ValueError(f"{path}: no input size in its metadata or input shape; pass --input-size WxH")
        if static and tuple(size) != static:
            raise ValueError(f"{path} has a fixed input of {static[0]}x{static[1]}; cannot run it at {size[0]}x{size[1]}")
        self.input_size = (int(size[0]), int(size[1]))
        self.class_names = list(info.class_names or ("background", "text"))
        self.description = {"kind": "onnx", "path": str(path), "arch": meta.get(META_ARCHITECTURE),
                            "precision": meta.get(META_PRECISION)}

    def _output(self, image: np.ndarray) -> np.ndarray:
        x = preprocess(image, self.input_size, self.contract)
        return np.asarray(self.session.run(None, {self.input_name: x})[0])

    def predict(self, image: np.ndarray) -> np.ndarray:
        out = self._output(image)
        if out.ndim == 4 and (out.shape[1] > 1 or np.issubdtype(out.dtype, np.floating)):
            return labels_from_logits(out)[0].astype(np.uint8)  # logits, or one binary logit, NCHW
        if out.ndim == 4:                           # one channel of labels
            return out[0, 0].astype(np.uint8)
        if out.ndim == 3:                           # labels, N x H x W
            return out[0].astype(np.uint8)
        raise ValueError(f"unexpected ONNX output shape {out.shape}")

    def logit_map(self, image: np.ndarray) -> np.ndarray:
        out = self._output(image)
        if out.ndim != 4 or not np.issubdtype(out.dtype, np.floating):
            raise ValueError(f"{self.description['path']}: output {out.shape} {out.dtype} is not logits")
        return _binary_logit(out[0], self.class_names)


def _binary_logit(logits: np.ndarray, class_names: list[str]) -> np.ndarray:
    """C × H × W logits (C = 1: already l_text - l_background; C = 2) -> H × W float32 margin."""
    if logits.shape[0] == 1:
        return logits[0].astype(np.float32)
    if logits.shape[0] != 2:
        raise ValueError(f"a text verifier needs a two-class model, this one has {logits.shape[0]} classes")
    t = class_names.index("text") if "text" in class_names else 1
    return (logits[t] - logits[1 - t]).astype(np.float32)


class VerifiedPredictor(Predictor):
    """A MiniNet predictor whose text regions pass through a text verifier (``edge.text_verifier``):
    the label map is the model's text mask without the regions the verifier rejects."""

    def __init__(self, inner: Predictor, verifier_path: str | Path):
        from edge.text_verifier import TextVerifier, TextVerifierError

        try:
            self.verifier = TextVerifier(verifier_path)
        except TextVerifierError as e:
            raise ValueError(str(e)) from None
        self.inner = inner
        self.input_size = inner.input_size
        self.class_names = ["background", "text"]
        self.description = {**inner.description, "verifier": str(verifier_path),
                            "verifier_threshold": self.verifier.threshold}

    def predict(self, image: np.ndarray) -> np.ndarray:
        return self.verifier.filter(image, self.inner.logit_map(image)).astype(np.uint8)

    def logit_map(self, image: np.ndarray) -> np.ndarray:
        return self.inner.logit_map(image)

    def frame_text(self, image: np.ndarray, shape: str = "nearest") -> np.ndarray:
        """The kept regions at the image's size, drawn as ``shape`` (``edge.text_regions``)."""
        from edge.text_regions import frame_mask

        logits = self.inner.logit_map(image)
        regions, keep = self.verifier.keep(image, logits)
        return frame_mask(logits, (image.shape[1], image.shape[0]), shape, keep, self.verifier.map_threshold, regions)


class PeerPredictor(Predictor):
    """The off-the-shelf text detector (PP-OCRv4 det, ``edge.evaluation.ppocr``) fed the same input
    size as MiniNet; its boxes, filled at image size, are the label map."""

    def __init__(self, input_size: tuple[int, int] = (512, 256), threads: int | None = None):
        from edge.evaluation.ppocr import PPOCRDetector

        self.detector = PPOCRDetector(tuple(input_size), threads=int(threads or 2))
        self.input_size = tuple(input_size)
        self.class_names = ["background", "text"]
        self.description = {"kind": "peer", "name": self.detector.name, "path": str(self.detector.path),
                            "settings": self.detector.settings}

    def predict(self, image: np.ndarray) -> np.ndarray:
        return self.detector.predict(image)


# Names that load a peer instead of a file.
PEER_MODELS = ("ppocr-det",)


def is_peer(model) -> bool:
    """``model`` names a peer (and no file of that name is there)."""
    return isinstance(model, str) and model in PEER_MODELS and not Path(model).exists()


def load_predictor(model, input_size: tuple[int, int] | None = None, threads: int | None = None,
                   device: str = "cpu", verifier: str | Path | None = None,
                   region_shape: str = "nearest") -> Predictor:
    """``model``: a checkpoint path (.pt/.pth), an ONNX path (.onnx), an ``nn.Module``, or the name
    of a peer (``ppocr-det``: PP-OCRv4's detector, at ``input_size``, default 512x256).
    ``verifier``: a text verifier (``edge.text_verifier``) applied to the model's text regions.
    ``region_shape``: how the model's regions are drawn at image size (``edge.text_regions.SHAPES``)."""
    if region_shape != "nearest":
        if is_peer(model):
            raise ValueError("a region shape applies to a MiniNet model, not to the peer (its boxes are its own)")
        return ShapedPredictor(load_predictor(model, input_size, threads, device, verifier), region_shape)
    if verifier is not None:
        if is_peer(model):
            raise ValueError("a text verifier applies to a MiniNet model, not to the peer")
        return VerifiedPredictor(load_predictor(model, input_size, threads, device), verifier)
    if isinstance(model, Predictor):
        return model
    if is_peer(model):
        return PeerPredictor(tuple(input_size) if input_size else (512, 256), threads)
    if isinstance(model, (str, Path)):
        path = Path(model)
        if path.suffix.lower() == ".onnx":
            return OnnxPredictor(path, input_size, threads)
        from mininet.checkpoint import load_checkpoint
        if threads:
            import torch
            torch.set_num_threads(int(threads))
        net, meta = load_checkpoint(path)
        size = tuple(input_size) if input_size else tuple(meta["input_size"])
        desc = {"kind": "checkpoint", "path": str(path), "arch": meta["arch"], "iteration": meta["iteration"]}
        return TorchPredictor(net, size, meta["class_names"], desc, device)
    try:
        from torch import nn
    except ImportError:  # pragma: no cover - torch is a training dependency
        nn = None
    if nn is not None and isinstance(model, nn.Module):
        return TorchPredictor(model, tuple(input_size) if input_size else (512, 256), device=device)
    raise TypeError(f"evaluate: expected a checkpoint/ONNX path or an nn.Module, got {type(model).__name__}")


def _image_counts(predictors: list[Predictor], data: IcdarFolder,
                  progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, list[float]]:
    """Per-model, per-image text (tp, fp, fn) pixel counts, shape (models, N, 3), and each model's
    seconds spent in inference (prediction, and its text mask drawn at the image's size). Each
    image and its ground truth is read once for all models."""
    counts = np.zeros((len(predictors), len(data), 3), np.int64)
    infer = [0.0] * len(predictors)
    for k in range(len(data)):
        image, target = data[k]
        for j, predictor in enumerate(predictors):
            t = time.perf_counter()
            pred = predictor.frame_text(image).astype(np.uint8)
            infer[j] += time.perf_counter() - t
            m = SegmentationMetrics(2)
            m.update(pred, target)
            b = m.binary(1)
            counts[j, k] = (b["tp"], b["fp"], b["fn"])
        if progress:
            progress(k + 1, len(data))
    return counts, infer


def _summed(counts: np.ndarray) -> dict[str, float]:
    return binary_scores(*(int(v) for v in np.asarray(counts).reshape(-1, 3).sum(0)))


def _result(predictor: Predictor, data: IcdarFolder, folder, counts: np.ndarray, infer: float,
            t0: float) -> dict[str, Any]:
    res = _summed(counts)
    n = len(data)
    return {
        "iou": round(res["iou"], 3), "precision": round(res["precision"], 3), "recall": round(res["recall"], 3),
        "images": n, "input_size": f"{predictor.input_size[0]}x{predictor.input_size[1]}",
        "tp_pixels": res["tp"], "fp_pixels": res["fp"], "fn_pixels": res["fn"],
        "folder": str(folder), "ids": f"{min(data.ids())}-{max(data.ids())}" if n else "",
        "model": predictor.description,
        "mean_inference_ms": round(1000.0 * infer / max(1, n), 2),
        "seconds": round(time.perf_counter() - t0, 2),
    }


def evaluate_folder(model, folder: str | Path, input_size: tuple[int, int] | None = None, *,
                    ids: set[int] | None = None, threads: int | None = None, device: str = "cpu",
                    progress: Callable[[int, int], None] | None = None,
                    per_image: bool = False, verifier: str | Path | None = None,
                    region_shape: str = "nearest") -> dict[str, Any]:
    """Binary text metrics of ``model`` on an ICDAR-2015-layout folder.

    Each image is preprocessed to the model input (``edge.contract.preprocess``), predicted, the
    label map resized back to the original size (nearest; or its regions drawn there as
    ``region_shape``, ``edge.text_regions``) and compared with the rasterised quads;
    ``###`` regions are ignored, counts are summed over all images. Returns percent values:
    ``iou``, ``precision``, ``recall``, plus ``images``, ``input_size``, pixel counts and timing.
    ``per_image``: also ``per_image_counts``, each image's text (tp, fp, fn) pixels, for paired
    comparisons (``paired_iou_difference``).
    """
    predictor = load_predictor(model, input_size, threads, device, verifier, region_shape)
    data = IcdarFolder(folder, ids)
    t0 = time.perf_counter()
    counts, infer = _image_counts([predictor], data, progress)
    out = _result(predictor, data, folder, counts[0], infer[0], t0)
    if per_image:
        out["per_image_counts"] = counts[0].tolist()
    return out


def compare_folder(model_a, model_b, folder: str | Path, input_size: tuple[int, int] | None = None, *,
                   ids: set[int] | None = None, threads: int | None = None, device: str = "cpu",
                   boot: int = 4000, seed: int = 0,
                   progress: Callable[[int, int], None] | None = None,
                   verifiers: tuple[str | Path | None, str | Path | None] = (None, None),
                   region_shapes: tuple[str, str] = ("nearest", "nearest")) -> dict[str, Any]:
    """Both models' metrics on the same images (as ``evaluate_folder``) and b − a text IoU with
    its paired bootstrap interval (``paired_iou_difference``), under ``delta``."""
    predictors = [load_predictor(m, input_size, threads, device, v, r)
                  for m, v, r in zip((model_a, model_b), verifiers, region_shapes)]
    data = IcdarFolder(folder, ids)
    t0 = time.perf_counter()
    counts, infer = _image_counts(predictors, data, progress)
    out: dict[str, Any] = {key: _result(p, data, folder, c, t, t0)
                           for key, p, c, t in zip(("a", "b"), predictors, counts, infer)}
    d = paired_iou_difference(counts[0], counts[1], boot, seed)
    out["delta"] = {"iou": round(d["delta"], 3), "iou_95": [round(d["lo"], 3), round(d["hi"], 3)],
                    "p_not_better": round(d["p_not_better"], 4), "bootstrap": boot}
    return out
