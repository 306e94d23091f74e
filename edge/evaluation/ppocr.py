"""PP-OCRv4, the off-the-shelf text peer, as shipped in the ``rapidocr-onnxruntime`` 1.4.4 wheel.

The wheel carries the ONNX models (``rapidocr_onnxruntime/models/``), so nothing is downloaded at
run time. It is an evaluation and training reference (the ``[eval]`` extra), never part of the
drone install: it pulls the GUI ``opencv-python`` beside the drone's headless build.

:class:`PPOCRDetector` is the DB text detector read as a text mask, so it can be scored by the same
rule as MiniNet (``edge-eval-seg``: predict at one input size, compare at image size) and serve as
a teacher. Its raw output is DB's *shrunk* text kernel; the word region is the kernel's boxes
expanded by Vatti clipping (``unclip_ratio``), which is what is filled here.

:class:`PPOCRReader` is the whole reader, detection + direction classifier + recognition, as the
wheel's ``RapidOCR`` pipeline runs them and with its settings, but batched across frames: the
word crops of many frames share the classifier's and recogniser's batches (sorted by aspect, as
the wheel sorts them, so one batch pads little). ``edge-replay --eval`` scores keyframes with it
(a scene-text reader; Tesseract reads crops, not scenes).
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import cv2
import numpy as np

__all__ = ["PeerUnavailable", "peer_model_path", "PPOCRDetector", "PPOCRReader", "PEER_DET_NAME", "SOFT_SCALE"]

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


def _crop(image: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """The word quad (tl, tr, br, bl) warped upright to its own size; tall crops turned a quarter
    (the wheel's get_rotate_crop_image)."""
    quad = np.asarray(quad, np.float32)
    w = max(1, int(max(np.linalg.norm(quad[0] - quad[1]), np.linalg.norm(quad[2] - quad[3]))))
    h = max(1, int(max(np.linalg.norm(quad[0] - quad[3]), np.linalg.norm(quad[1] - quad[2]))))
    m = cv2.getPerspectiveTransform(quad, np.float32([[0, 0], [w, 0], [w, h], [0, h]]))
    crop = cv2.warpPerspective(image, m, (w, h), borderMode=cv2.BORDER_REPLICATE, flags=cv2.INTER_CUBIC)
    return np.rot90(crop) if h / w >= 1.5 else crop


def _normalised_strip(crop: np.ndarray, height: int, width: int) -> np.ndarray:
    """A crop resized to ``height`` (aspect kept, at most ``width``), scaled to [-1, 1], CHW,
    right-padded with zeros to ``width`` (the wheel's resize_norm_img for cls and rec)."""
    h, w = crop.shape[:2]
    rw = min(width, int(math.ceil(height * w / float(h))))
    x = cv2.resize(crop, (max(1, rw), height)).astype(np.float32).transpose(2, 0, 1) * (2.0 / 255.0) - 1.0
    out = np.zeros((3, height, width), np.float32)
    out[:, :, : x.shape[2]] = x
    return out


class PPOCRReader:
    """PP-OCRv4 mobile det + cls + rec: the words read on whole frames.

    Settings are the wheel's ``config.yaml`` (detector: shorter side to 736, DB thresholds 0.3 /
    0.5, unclip 1.6; classifier 3×48×192, turned when "180" scores over 0.9; recogniser 3×48×W,
    W = 48 × the widest crop's aspect in its batch; lines kept when their score is ≥
    ``text_score`` 0.5). :meth:`read` gives per frame the (text, score, quad) lines; :meth:`words`
    the normalised words (``edge.evaluation.ocr.normalise_word``) of each frame.
    """

    name = "ppocr"

    def __init__(self, threads: int = 2, limit_side_len: int = 736, text_score: float = 0.5, batch: int = 16):
        self.detector = PPOCRDetector(threads=threads, limit_side_len=limit_side_len)
        try:
            from rapidocr_onnxruntime.ch_ppocr_det.text_detect import TextDetector
            from rapidocr_onnxruntime.ch_ppocr_det.utils import DBPostProcess
            from rapidocr_onnxruntime.ch_ppocr_rec.utils import CTCLabelDecode
        except ImportError as e:
            raise PeerUnavailable(f"rapidocr-onnxruntime is installed without its dependencies ({e}): {_INSTALL}") from None
        st = self.detector.settings
        # The wheel's own box rule: DB boxes scaled to the image (rounded there), then ordered
        # clockwise, clipped to the image and dropped when 3 px or thinner (TextDetector).
        self._post = DBPostProcess(thresh=st["thresh"], box_thresh=st["box_thresh"], max_candidates=1000,
                                   unclip_ratio=st["unclip_ratio"], score_mode="fast", use_dilation=True)
        self._filter = TextDetector.filter_tag_det_res.__get__(TextDetector.__new__(TextDetector))
        from edge.onnx_session import make_session

        self._cls = make_session(peer_model_path("cls"), threads)
        self._rec = make_session(peer_model_path("rec"), threads)
        chars = self._rec.get_modelmeta().custom_metadata_map.get("character")
        if not chars:
            raise PeerUnavailable(f"PP-OCRv4 recogniser {peer_model_path('rec')} carries no character list")
        self._decode = CTCLabelDecode(character=chars.splitlines())
        self.text_score = float(text_score)
        self.batch = max(1, int(batch))
        self.settings = {**self.detector.settings, "cls": peer_model_path("cls").name,
                         "rec": peer_model_path("rec").name, "text_score": self.text_score}

    def read(self, images: list[np.ndarray]) -> list[list[tuple[str, float, np.ndarray]]]:
        """Per image, the lines read: (text, score, quad in image pixels), score >= text_score."""
        crops, owner, quads = [], [], []
        for k, img in enumerate(images):
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            prob = self.detector.probability(img)
            boxes, _ = self._post(prob[None, None], img.shape[:2])
            for quad in (self._filter(np.asarray(boxes, np.float32), img.shape[:2]) if len(boxes) else []):
                crops.append(_crop(img, quad))
                owner.append(k)
                quads.append(quad)
        out: list[list[tuple[str, float, np.ndarray]]] = [[] for _ in images]
        if not crops:
            return out
        crops = self._upright(crops)
        for k, quad, (text, score) in zip(owner, quads, self._recognise(crops)):
            if score >= self.text_score and text.strip():
                out[k].append((text, float(score), quad))
        return out

    def words(self, images: list[np.ndarray]) -> list[list[str]]:
        """Per image, the normalised words of its lines (a line can hold several words)."""
        from edge.evaluation.ocr import normalise_word

        return [[w for line in lines for w in map(normalise_word, line[0].split()) if w] for lines in self.read(images)]

    def _batches(self, crops: list[np.ndarray], bucket_px: int | None = None):
        """Index batches of at most ``batch`` crops. With ``bucket_px``, each batch holds crops of
        one padded width (48 × aspect, at least 320, rounded up to ``bucket_px``), the width they
        are padded to: what a crop reads then depends on that crop alone, never on which frames
        were read with it (the wheel pads to the widest crop of its batch of six)."""
        ratios = [c.shape[1] / float(c.shape[0]) for c in crops]
        if bucket_px is None:
            keys = [0] * len(crops)
        else:
            keys = [self._padded_width(r, bucket_px) for r in ratios]
        order = sorted(range(len(crops)), key=lambda i: (keys[i], ratios[i]))
        i = 0
        while i < len(order):
            j = i
            while j < len(order) and j - i < self.batch and keys[order[j]] == keys[order[i]]:
                j += 1
            yield [order[k] for k in range(i, j)], keys[order[i]]
            i = j

    @staticmethod
    def _padded_width(ratio: float, bucket_px: int) -> int:
        return int(math.ceil(max(320.0, 48.0 * ratio) / bucket_px) * bucket_px)

    def _upright(self, crops: list[np.ndarray]) -> list[np.ndarray]:
        crops = list(crops)
        name = self._cls.get_inputs()[0].name
        for idx, _ in self._batches(crops):
            x = np.stack([_normalised_strip(crops[i], 48, 192) for i in idx])
            prob = self._cls.run(None, {name: x})[0]
            for i, p in zip(idx, prob):
                if int(np.argmax(p)) == 1 and p[1] > 0.9:  # label "180"
                    crops[i] = cv2.rotate(crops[i], cv2.ROTATE_180)
        return crops

    def _recognise(self, crops: list[np.ndarray]) -> list[tuple[str, float]]:
        res: list[tuple[str, float]] = [("", 0.0)] * len(crops)
        name = self._rec.get_inputs()[0].name
        for idx, width in self._batches(crops, bucket_px=32):
            x = np.stack([_normalised_strip(crops[i], 48, width) for i in idx])
            preds = self._rec.run(None, {name: x})[0]
            for i, (text, score) in zip(idx, self._decode(preds)):
                res[i] = (text, float(score))
        return res
