"""PP-OCRv4, the off-the-shelf text peer, as shipped in the ``rapidocr-onnxruntime`` 1.4.4 wheel.

The wheel carries the ONNX models (``rapidocr_onnxruntime/models/``), so nothing is downloaded at
run time. It is an evaluation and training reference (the ``[eval]`` extra), never part of the
drone install: it pulls the GUI ``opencv-python`` beside the drone's headless build.

:class:`PPOCRDetector` is the DB text detector read as a text mask, so it can be scored by the same
rule as MiniNet (``edge-eval-seg``: predict at one input size, compare at image size) and serve as
a teacher. Its raw output is DB's *shrunk* text kernel; the word region is the kernel's boxes
expanded by Vatti clipping (``unclip_ratio``), which is what is filled here.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np

__all__ = ["PeerUnavailable", "peer_model_path", "PPOCRDetector", "PEER_DET_NAME", "SOFT_SCALE"]

PEER_DET_NAME = "ppocr-det"
_WHEEL = "rapidocr_onnxruntime"
_FILES = {"det": "ch_PP-OCRv4_det_infer.onnx", "rec": "ch_PP-OCRv4_rec_infer.onnx",
          "cls": "ch_ppocr_mobile_v2.0_cls_infer.onnx"}
_INSTALL = "pip install 'mininet-edge[eval]' (rapidocr-onnxruntime 1.4.4)"
# A soft mask stores a box's score as round(score * SOFT_SCALE) in uint8; 255 stays free for "none".
SOFT_SCALE = 250


class PeerUnavailable(RuntimeError):
    """The rapidocr-onnxruntime wheel (or one of its models) is not installed; one line."""


def peer_model_path(kind: str = "det") -> Path:
    """Path of one of the wheel's ONNX models, found without importing the wheel's code."""
    if kind not in _FILES:
        raise ValueError(f"unknown PP-OCR model {kind!r}; use one of {', '.join(_FILES)}")
    spec = importlib.util.find_spec(_WHEEL)
    if spec is None or not spec.submodule_search_locations:
        raise PeerUnavailable(f"PP-OCRv4 needs the rapidocr-onnxruntime wheel: {_INSTALL}")
    path = Path(list(spec.submodule_search_locations)[0]) / "models" / _FILES[kind]
    if not path.is_file():
        raise PeerUnavailable(f"PP-OCRv4 model missing from the rapidocr-onnxruntime wheel: {path}")
    return path


def _multiple_of_32(v: float) -> int:
    return max(32, int(round(v / 32) * 32))


class PPOCRDetector:
    """PP-OCRv4 mobile text detection (DBNet) with the wheel's own post-processing settings.

    ``input_size`` (W, H), multiples of 32, fixes the network input, as MiniNet's is fixed; None
    uses the peer's own rule (shorter side scaled to ``limit_side_len``, 736 by default). Images
    are resized with INTER_AREA, the same image MiniNet is fed at that size.
    """

    name = PEER_DET_NAME

    def __init__(self, input_size: tuple[int, int] | None = None, threads: int = 2, limit_side_len: int = 736,
                 thresh: float = 0.3, box_thresh: float = 0.5, unclip_ratio: float = 1.6):
        if input_size is not None and (input_size[0] % 32 or input_size[1] % 32 or min(input_size) <= 0):
            raise ValueError(f"PP-OCRv4 input size must be multiples of 32, got {input_size[0]}x{input_size[1]}")
        self.path = peer_model_path("det")
        try:
            from rapidocr_onnxruntime.ch_ppocr_det.utils import DBPostProcess
        except ImportError as e:
            raise PeerUnavailable(f"rapidocr-onnxruntime is installed without its dependencies ({e}): {_INSTALL}") from None
        self.input_size = tuple(input_size) if input_size else None
        self.limit_side_len = int(limit_side_len)
        self.settings = {"model": self.path.name, "input_size": list(self.input_size) if self.input_size else None,
                         "limit_side_len": self.limit_side_len, "thresh": thresh, "box_thresh": box_thresh,
                         "unclip_ratio": unclip_ratio}
        self._post = DBPostProcess(thresh=thresh, box_thresh=box_thresh, max_candidates=1000,
                                   unclip_ratio=unclip_ratio, score_mode="fast", use_dilation=True)
        from edge.onnx_session import make_session

        self.session = make_session(self.path, threads)
        self._input = self.session.get_inputs()[0].name

    def network_size(self, image_shape: tuple[int, ...]) -> tuple[int, int]:
        """(W, H) the network runs at for an image of ``image_shape``."""
        if self.input_size:
            return self.input_size
        h, w = image_shape[:2]
        r = max(1.0, self.limit_side_len / min(h, w))
        return _multiple_of_32(w * r), _multiple_of_32(h * r)

    def probability(self, image: np.ndarray) -> np.ndarray:
        """DB's shrunk-kernel text probability, float32 at the network size."""
        w, h = self.network_size(image.shape)
        img = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR) if (image.shape[1], image.shape[0]) != (w, h) else image
        x = ((img.astype(np.float32) / 255.0 - 0.5) / 0.5).transpose(2, 0, 1)[None]
        return self.session.run(None, {self._input: np.ascontiguousarray(x)})[0][0, 0]

    def boxes(self, image: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """Word quads (float32 (4, 2), image pixels) and their DB scores."""
        prob = self.probability(image)
        boxes, scores = self._post(prob[None, None], prob.shape)
        # the wheel's TextDetector drops boxes 3 px or thinner at the size it ran at
        sx, sy = image.shape[1] / prob.shape[1], image.shape[0] / prob.shape[0]
        out_boxes, out_scores = [], []
        for b, score in zip(boxes, scores):
            b = np.asarray(b, np.float32)
            if np.linalg.norm(b[0] - b[1]) <= 3 or np.linalg.norm(b[0] - b[3]) <= 3:
                continue
            out_boxes.append(b * np.float32([sx, sy]))
            out_scores.append(float(score))
        return out_boxes, out_scores

    def text_mask(self, image: np.ndarray, soft: bool = False) -> np.ndarray:
        """uint8 mask at the image's size: the detected boxes filled with 1, or with
        round(score × SOFT_SCALE) when ``soft`` (overlaps keep the higher score)."""
        boxes, scores = self.boxes(image)
        mask = np.zeros(image.shape[:2], np.uint8)
        order = np.argsort(scores) if soft else range(len(boxes))
        for k in order:
            value = int(round(scores[k] * SOFT_SCALE)) if soft else 1
            cv2.fillPoly(mask, [np.round(boxes[k]).astype(np.int32)], value)
        return mask

    def predict(self, image: np.ndarray) -> np.ndarray:
        """The label map (0 background, 1 text) at the image's size, as edge-eval-seg scores it."""
        return self.text_mask(image)
