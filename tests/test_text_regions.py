"""Text regions at frame size (edge.text_regions) and edge-eval-seg --region-shape."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from edge.text_regions import SHAPES, frame_mask
from helpers import make_red_text_model
from test_text_verifier import make_max_logit_verifier, make_red_word_folder

FRAME = (640, 360)  # W, H
MAP = (128, 64)     # 5 and 5.625 frame pixels per map pixel


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def rotated_word(angle: float, centre=(300.0, 170.0), size=(260.0, 30.0)) -> tuple[np.ndarray, np.ndarray]:
    """A rotated word filled at frame size, and the binary logit map a perfect model would give
    at the map's size: +4 where the map pixel is all text, −4 where none, linear between."""
    truth = np.zeros(FRAME[::-1], np.uint8)
    box = cv2.boxPoints((centre, size, angle))
    cv2.fillPoly(truth, [np.round(box).astype(np.int32)], 1)
    frac = cv2.resize(truth.astype(np.float32), MAP, interpolation=cv2.INTER_AREA)
    return truth.astype(bool), (8.0 * (frac - 0.5)).astype(np.float32)


@pytest.mark.parametrize("angle", [0.0, 12.0, -25.0])
def test_bilinear_follows_a_rotated_word_and_hulls_enclose_it(angle):
    truth, logits = rotated_word(angle)
    masks = {s: frame_mask(logits, FRAME, s) for s in SHAPES}
    iou = {s: _iou(m, truth) for s, m in masks.items()}
    assert 0.8 < iou["nearest"] < 0.95               # the staircase: close, not exact
    assert iou["bilinear"] > iou["nearest"] + 0.05 and iou["bilinear"] > 0.95
    for s in ("hull", "rect"):  # drawn around the region's pixel squares: the whole word, and more
        recall = (masks[s] & truth).sum() / truth.sum()
        assert recall > 0.93 and masks[s].sum() >= 0.93 * truth.sum(), s
    if angle:  # a tilted word's staircase pokes out of its rectangle; the hull of the steps is larger
        assert masks["rect"].sum() > 1.1 * truth.sum() and iou["rect"] < iou["nearest"]


def test_every_shape_is_the_frame_size_and_empty_maps_give_empty_masks():
    empty = np.full(MAP[::-1], -3.0, np.float32)
    for s in SHAPES:
        m = frame_mask(empty, FRAME, s)
        assert m.shape == FRAME[::-1] and m.dtype == bool and not m.any()


def test_regions_not_kept_are_left_out_whatever_the_shape():
    logits = np.full(MAP[::-1], -3.0, np.float32)
    logits[10:14, 10:40] = 3.0   # region 1 (top left)
    logits[40:46, 80:120] = 3.0  # region 2 (bottom right)
    for s in SHAPES:
        both = frame_mask(logits, FRAME, s)
        first = frame_mask(logits, FRAME, s, keep=np.array([True, False]))
        assert both[:180, :320].any() and both[180:, 320:].any()
        assert first[:180, :320].any() and not first[180:, 320:].any(), s
        assert not frame_mask(logits, FRAME, s, keep=np.array([False, False])).any()


def test_bad_shape_and_bad_keep_are_one_line_errors():
    logits = np.zeros(MAP[::-1], np.float32)
    logits[5:9, 5:30] = 2.0
    with pytest.raises(ValueError, match="unknown region shape 'blob'"):
        frame_mask(logits, FRAME, "blob")
    with pytest.raises(ValueError, match="keep has 2 flags for 1 regions"):
        frame_mask(logits, FRAME, "rect", keep=np.array([True, True]))


def test_verified_nearest_regions_are_the_verifier_mask_scaled(tmp_path):
    """The shaped path with the default shape reproduces the verifier's own filter, nearest-scaled."""
    pytest.importorskip("onnx")
    from mininet.evaluation import load_predictor

    model = make_red_text_model(tmp_path / "red.onnx", 128, 64)
    folder = make_red_word_folder(tmp_path / "d", 2, seed=3)
    p = load_predictor(str(model), verifier=make_max_logit_verifier(tmp_path / "v.onnx"))
    for i in (1, 2):
        img = cv2.imread(str(folder / "images" / f"img_{i}.png"))
        want = cv2.resize(p.predict(img), (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
        got = p.frame_text(img)
        assert got.shape == img.shape[:2] and np.array_equal(got, want.astype(bool))


def test_eval_seg_region_shape_option(tmp_path, capsys):
    pytest.importorskip("onnx")
    from mininet.cli_eval import main as eval_main

    model = make_red_text_model(tmp_path / "red.onnx", 128, 64)
    folder = make_red_word_folder(tmp_path / "d", 3, seed=1)
    assert eval_main([str(model), str(folder), "--region-shape", "nearest", "--compare", str(model),
                      "--compare-region-shape", "hull", "--json", "-q", "--bootstrap", "200"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert "region_shape" not in r["a"]["model"] and r["b"]["model"]["region_shape"] == "hull"
    # hulls fill the word bars' stroke gaps: more text pixels, not fewer
    assert r["b"]["tp_pixels"] + r["b"]["fp_pixels"] > r["a"]["tp_pixels"] + r["a"]["fp_pixels"]
    assert eval_main([str(model), str(folder), "--json", "-q"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert (plain["tp_pixels"], plain["fp_pixels"]) == (r["a"]["tp_pixels"], r["a"]["fp_pixels"])

    assert eval_main([str(model), str(folder), "--compare-region-shape", "rect"]) == 2
    assert "needs --compare" in capsys.readouterr().err
    assert eval_main(["ppocr-det", str(folder), "--region-shape", "rect"]) == 2
    assert "not to the peer" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        eval_main([str(model), str(folder), "--region-shape", "blob"])
    assert e.value.code == 2 and "invalid choice: 'blob'" in capsys.readouterr().err
