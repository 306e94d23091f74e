"""The text peer: PP-OCRv4's detector from the rapidocr-onnxruntime wheel, scored like MiniNet."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from edge.evaluation.ppocr import SOFT_SCALE, PPOCRDetector, peer_model_path

pytest.importorskip("rapidocr_onnxruntime", reason="the [eval] extra (rapidocr-onnxruntime) is not installed")


def sign_image(w: int = 640, h: int = 360) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """A street-sign-like image: dark words on a light board over a textured wall."""
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(60, 140, (h, w, 3), dtype=np.uint8), (0, 0), 4)
    x0, y0, x1, y1 = 120, 120, 520, 220
    img[y0:y1, x0:x1] = (235, 235, 235)
    cv2.putText(img, "OPEN DAILY", (x0 + 20, y0 + 68), cv2.FONT_HERSHEY_DUPLEX, 2.0, (20, 20, 20), 4, cv2.LINE_AA)
    return img, (x0, y0, x1, y1)


def test_model_files_come_from_the_wheel():
    assert peer_model_path("det").name == "ch_PP-OCRv4_det_infer.onnx"
    with pytest.raises(ValueError, match="unknown PP-OCR model"):
        peer_model_path("layout")


def test_detector_finds_the_words_and_nothing_on_a_blank_wall():
    img, (x0, y0, x1, y1) = sign_image()
    det = PPOCRDetector((512, 256), threads=1)
    mask = det.predict(img)
    assert mask.shape == img.shape[:2] and set(np.unique(mask)) <= {0, 1}
    inside = mask[y0:y1, x0:x1].mean()
    outside = np.delete(mask, np.s_[y0:y1], axis=0).mean()
    assert inside > 0.25 and outside < 0.01
    soft = det.text_mask(img, soft=True)
    assert soft.max() <= SOFT_SCALE and soft[mask == 1].min() >= 0.3 * SOFT_SCALE   # box scores >= box_thresh
    blank = cv2.GaussianBlur(np.full_like(img, 110), (0, 0), 2)
    assert det.predict(blank).sum() == 0


def test_default_size_follows_the_peers_own_rule():
    det = PPOCRDetector(None, threads=1)
    assert det.network_size((720, 1280, 3)) == (1312, 736)   # shorter side 736, multiples of 32
    with pytest.raises(ValueError, match="multiples of 32"):
        PPOCRDetector((500, 256))


def test_edge_eval_seg_scores_the_peer_by_the_same_rule(tmp_path, capsys):
    from mininet.cli_eval import main as eval_main

    img, (x0, y0, x1, y1) = sign_image()
    (tmp_path / "images").mkdir()
    (tmp_path / "gt").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "img_1.png"), img)
    (tmp_path / "gt" / "gt_img_1.txt").write_text(f"{x0 + 15},{y0 + 20},{x1 - 15},{y0 + 20},{x1 - 15},{y1 - 20},"
                                                  f"{x0 + 15},{y1 - 20},OPEN DAILY\n")
    assert eval_main(["ppocr-det", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model"]["kind"] == "peer" and out["input_size"] == "512x256"
    assert out["iou"] > 40 and out["images"] == 1


def test_peer_on_real_icdar_test_images(shared_data):
    from mininet.evaluation import evaluate_folder

    res = evaluate_folder("ppocr-det", shared_data / "icdar2015", ids=set(range(201, 211)), threads=2)
    # the peer is a real detector: on ICDAR's incidental text at 512x256 it finds a good share
    assert res["images"] == 10 and 20 < res["iou"] < 80 and res["precision"] > 40
