"""Evaluation: ICDAR parsing, ignore-aware dataset-level metrics, checkpoints, ONNX, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from mininet.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from mininet.cli_eval import main as eval_main
from mininet.data.icdar2015 import IGNORE_INDEX, parse_id_ranges, rasterize_words, read_icdar_gt
from mininet.evaluation import SegmentationMetrics, evaluate_folder, paired_iou_difference
from mininet.models import MiniNet
from helpers import make_icdar_folder, need_file



class ConstantText(nn.Module):
    """Predicts 'text' everywhere (logit 1 vs 0), whatever the input."""

    num_classes = 2

    def forward(self, x):
        logits = torch.zeros(x.shape[0], 2, x.shape[2], x.shape[3])
        logits[:, 1] = 1.0
        return logits


def test_gt_parsing_keeps_commas_and_strips_bom(tmp_path):
    folder = make_icdar_folder(tmp_path / "d", n=1)
    words = read_icdar_gt(folder / "gt" / "gt_img_1.txt")
    assert [w.text for w in words] == ["HELLO, WORLD", "HELLO, WORLD", "###"]
    assert [w.ignore for w in words] == [False, False, True]
    assert words[0].quad.shape == (4, 2)


def test_gt_parsing_reports_bad_line(tmp_path):
    p = tmp_path / "gt_img_1.txt"
    p.write_text("1,2,3,four,5,6,7,8,x\n")
    with pytest.raises(ValueError, match=r"gt_img_1.txt:1"):
        read_icdar_gt(p)


def test_rasterize_dont_care_overrides_text():
    from mininet.data.icdar2015 import Word
    a = Word(np.array([[0, 0], [9, 0], [9, 9], [0, 9]], np.int32), "A")
    b = Word(np.array([[5, 5], [14, 5], [14, 14], [5, 14]], np.int32), "###")
    m = rasterize_words([a, b], (20, 20))
    assert m[2, 2] == 1 and m[7, 7] == IGNORE_INDEX and m[12, 12] == IGNORE_INDEX and m[18, 18] == 0


def test_metrics_sum_over_dataset_not_mean_of_images():
    m = SegmentationMetrics(2)
    # image 1: 1 tp, 1 fp; image 2: 3 tp, 0 fp, 1 fn; one ignored pixel that the model got "wrong"
    m.update(np.array([1, 1, 0]), np.array([1, 0, 0]))
    m.update(np.array([1, 1, 1, 0, 1]), np.array([1, 1, 1, 1, IGNORE_INDEX]))
    r = m.binary()
    assert (r["tp"], r["fp"], r["fn"]) == (4, 1, 1)
    assert r["iou"] == pytest.approx(100 * 4 / 6)
    assert r["precision"] == pytest.approx(100 * 4 / 5)
    assert r["recall"] == pytest.approx(100 * 4 / 5)
    per_image_mean = (100 * 1 / 2 + 100 * 3 / 4) / 2
    assert r["iou"] != pytest.approx(per_image_mean)


def test_multiclass_miou_skips_absent_classes():
    m = SegmentationMetrics(4)
    m.update(np.array([0, 1, 1, 2]), np.array([0, 1, 2, 2]))
    s = m.summary(["a", "b", "c", "d"])
    assert s["class_iou"]["a"] == pytest.approx(100)
    assert s["class_iou"]["b"] == pytest.approx(50)
    assert s["class_iou"]["c"] == pytest.approx(50)
    assert s["class_iou"]["d"] is None
    assert s["miou"] == pytest.approx(200 / 3)


def test_all_text_model_has_full_recall_and_ignore_is_excluded(tmp_path):
    folder = make_icdar_folder(tmp_path / "d", n=3)
    res = evaluate_folder(ConstantText(), folder, (128, 64))
    text = other = 0
    for i in range(1, 4):
        mask = rasterize_words(read_icdar_gt(folder / "gt" / f"gt_img_{i}.txt"), (200, 320))
        text += int((mask == 1).sum())
        other += int((mask == 0).sum())
    assert res["images"] == 3
    assert res["recall"] == pytest.approx(100.0)
    assert res["precision"] == pytest.approx(100 * text / (text + other), abs=1e-3)
    assert res["tp_pixels"] + res["fp_pixels"] == text + other  # ### pixels counted nowhere


def _save(path, model, **extra):
    ckpt = {"arch": "mininet", "num_classes": 2, "class_names": ["background", "text"],
            "input_size": [128, 64], "model": model.state_dict(), "config": {"lr": 1e-3},
            "metrics": {"iou": 1.0}, "iteration": 7}
    ckpt.update(extra)
    return save_checkpoint(path, ckpt)


@pytest.mark.slow
def test_checkpoint_round_trip_and_onnx_agree(tmp_path):
    torch.manual_seed(0)
    net = MiniNet(2).eval()
    ck = _save(tmp_path / "m.pt", net)
    model, meta = load_checkpoint(ck)
    assert meta["input_size"] == [128, 64] and meta["iteration"] == 7 and len(meta["config_hash"]) == 64
    x = torch.randn(1, 3, 64, 128)
    with torch.no_grad():
        assert torch.equal(model(x), net(x))
    folder = make_icdar_folder(tmp_path / "d", n=2)
    from_ckpt = evaluate_folder(ck, folder)  # input size from the checkpoint
    assert from_ckpt["input_size"] == "128x64"

    import onnx
    onnx_path = tmp_path / "m.onnx"
    torch.onnx.export(model, (x,), str(onnx_path), input_names=["input"], output_names=["logits"],
                      dynamo=False)
    proto = onnx.load(str(onnx_path))
    for k, v in {"input_width": "128", "input_height": "64", "class_names": '["background", "text"]'}.items():
        e = proto.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(proto, str(onnx_path))
    from_onnx = evaluate_folder(onnx_path, folder)
    assert from_onnx["input_size"] == "128x64"
    # argmax of near-equal logits may flip a handful of pixels between runtimes
    assert from_onnx["tp_pixels"] + from_onnx["fp_pixels"] == pytest.approx(
        from_ckpt["tp_pixels"] + from_ckpt["fp_pixels"], rel=0.01, abs=20)
    with pytest.raises(ValueError, match="fixed input"):
        evaluate_folder(onnx_path, folder, (256, 128))


@pytest.mark.slow
def test_checkpoint_errors_are_one_line(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(CheckpointError, match="cannot read") as e:
        load_checkpoint(junk)
    assert "\n" not in str(e.value)
    _save(tmp_path / "alien.pt", MiniNet(2), arch="resnet")
    with pytest.raises(CheckpointError, match="unknown architecture"):
        load_checkpoint(tmp_path / "alien.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="lacks"):
        load_checkpoint(tmp_path / "other.pt")
    _save(tmp_path / "wrong.pt", MiniNet(3), num_classes=2)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(tmp_path / "wrong.pt")


def test_cli_prints_json_and_fails_cleanly(tmp_path, capsys):
    torch.manual_seed(0)
    ck = _save(tmp_path / "m.pt", MiniNet(2))
    folder = make_icdar_folder(tmp_path / "d", n=3)
    assert eval_main([str(ck), str(folder), "--ids", "2-3", "--input-size", "192x128", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["images"] == 2 and out["input_size"] == "192x128" and out["ids"] == "2-3"
    assert {"iou", "precision", "recall"} <= set(out)
    assert eval_main([str(ck), str(folder), "--input-size", "100x50"]) == 2
    err = capsys.readouterr().err
    assert "multiples of 64" in err and err.count("\n") == 1
    assert eval_main([str(tmp_path / "missing.pt"), str(folder)]) == 2
    assert "not found" in capsys.readouterr().err


def test_paired_iou_difference_separates_a_real_gain_from_luck():
    rng = np.random.default_rng(0)
    text = rng.integers(500, 5000, 30)
    a = np.stack([text // 2, text // 2, text - text // 2], 1)          # half found, as much false
    better = np.stack([text - text // 10, text // 4, text // 10], 1)     # found more, marked less
    d = paired_iou_difference(a, better)
    assert d["delta"] > 20 and d["lo"] > 0 and d["p_not_better"] < 0.025
    same = paired_iou_difference(a, a.copy())
    assert same["delta"] == 0 and same["lo"] == same["hi"] == 0 and same["p_not_better"] == 1.0
    # better on one big image, worse on the other nine: the summed IoU rises, but by one image's luck
    lucky = a.copy()
    lucky[0] = (100_000, 0, 0)
    lucky[1:10] = np.stack([text[1:10] // 3, text[1:10], text[1:10] - text[1:10] // 3], 1)
    d = paired_iou_difference(a[:10], lucky[:10])
    assert d["delta"] > 0 and d["lo"] < 0 < d["hi"] and d["p_not_better"] > 0.025
    with pytest.raises(ValueError, match="one shape"):
        paired_iou_difference(a, a[:5])


@pytest.mark.slow
def test_cli_compare_prints_both_models_and_the_interval(tmp_path, capsys):
    torch.manual_seed(0)
    ck_a = _save(tmp_path / "a.pt", MiniNet(2))
    torch.manual_seed(1)
    ck_b = _save(tmp_path / "b.pt", MiniNet(2))
    folder = make_icdar_folder(tmp_path / "d", n=4)
    assert eval_main([str(ck_a), str(folder), "--compare", str(ck_b), "--bootstrap", "500", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["a"]["images"] == out["b"]["images"] == 4
    assert out["a"]["model"]["path"] == str(ck_a) and out["b"]["model"]["path"] == str(ck_b)
    assert out["delta"]["iou"] == pytest.approx(out["b"]["iou"] - out["a"]["iou"], abs=2e-3)
    lo, hi = out["delta"]["iou_95"]
    assert lo <= hi and out["delta"]["bootstrap"] == 500
    assert eval_main([str(ck_a), str(folder), "--compare", str(ck_a), "--json"]) == 0
    same = json.loads(capsys.readouterr().out)["delta"]
    assert same["iou"] == 0 and same["iou_95"] == [0, 0] and same["p_not_better"] == 1.0
    assert eval_main([str(ck_a), str(folder), "--compare", str(tmp_path / "missing.pt")]) == 2
    assert "not found" in capsys.readouterr().err
    assert eval_main([str(ck_a), str(folder), "--compare", str(ck_b), "--bootstrap", "5"]) == 2
    assert "--bootstrap" in capsys.readouterr().err


def test_id_ranges():
    assert parse_id_ranges("201-203,7") == {7, 201, 202, 203}
    assert parse_id_ranges(None) is None
    with pytest.raises(ValueError):
        parse_id_ranges("5-1")


def test_real_icdar_images_all_text_model(shared_data):
    need_file(shared_data / "icdar2015" / "gt")
    res = evaluate_folder(ConstantText(), shared_data / "icdar2015", (128, 64), ids={1, 2, 3})
    assert res["images"] == 3 and res["recall"] == pytest.approx(100.0)
    assert 0 < res["precision"] < 20  # incidental text covers a small part of a frame


@pytest.mark.slow
def test_checkpoints_of_every_architecture_load(tmp_path):
    from mininet.models import get_model, list_models
    for arch in list_models():
        net = get_model(arch, 2)
        path = save_checkpoint(tmp_path / f"{arch}.pt", {"arch": arch, "num_classes": 2, "model": net.state_dict()})
        model, meta = load_checkpoint(path)
        assert type(model) is type(net) and len(meta["model_hash"]) == 64
        assert meta["class_names"] == ["background", "text"] and meta["input_size"] == [512, 256]
