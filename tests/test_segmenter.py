"""edge.segmenter: reads the model's metadata, runs a batch in one call, returns target-class masks.

The small ONNX model the keyframe/replay tests share (``make_red_text_model``) is in helpers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge.contract import META_CLASS_NAMES
from edge.segmenter import Segmenter, SegmenterError
from helpers import make_red_text_model, model_metadata


def red_square_frame(w: int, h: int, box: tuple[int, int, int, int] | None, bg: int = 200) -> np.ndarray:
    img = np.full((h, w, 3), bg, np.uint8)
    if box is not None:
        x0, y0, x1, y1 = box
        img[y0:y1, x0:x1] = (0, 0, 255)
    return img


@pytest.fixture()
def red_model(tmp_path):
    return make_red_text_model(tmp_path / "red.onnx")


def test_reads_metadata_and_masks_target_class(red_model):
    seg = Segmenter(red_model, intra_op_threads=1)
    assert seg.input_size == (128, 64)
    assert seg.info.class_names == ("background", "text")
    assert seg.info.precision == "fp32"
    assert seg.info.batch_dim is None
    # Frames of other sizes are resized to the model's input; the red box lands where it should.
    frames = [red_square_frame(256, 128, (64, 32, 128, 96)), red_square_frame(640, 320, None)]
    masks = seg.masks(frames)
    assert masks.shape == (2, 64, 128) and masks.dtype == bool
    assert masks[0, 16:48, 32:64].all()
    assert masks[0].sum() == 32 * 32
    assert not masks[1].any()


def test_batch_runs_in_one_call(red_model):
    seg = Segmenter(red_model, intra_op_threads=1)
    calls = []

    class Counting:
        def __init__(self, inner):
            self.inner = inner

        def run(self, *a, **k):
            calls.append(a[1]["image"].shape)
            return self.inner.run(*a, **k)

    seg.session = Counting(seg.session)
    masks = seg.masks([red_square_frame(128, 64, (0, 0, 10, 10))] * 5)
    assert masks.shape[0] == 5
    assert calls == [(5, 3, 64, 128)]


def test_fixed_batch_graph_is_fed_in_chunks(tmp_path):
    path = make_red_text_model(tmp_path / "b1.onnx", batch=1)
    seg = Segmenter(path, intra_op_threads=1)
    assert seg.info.batch_dim == 1
    frames = [red_square_frame(128, 64, (0, 0, 8 * (i + 1), 8)) for i in range(3)]
    masks = seg.masks(frames)
    assert [int(m.sum()) for m in masks] == [64, 128, 192]


def test_missing_and_corrupt_models_give_one_line_errors(tmp_path):
    with pytest.raises(SegmenterError, match="model not found"):
        Segmenter(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(SegmenterError, match="cannot load model") as e:
        Segmenter(bad)
    assert "\n" not in str(e.value)


def test_metadata_problems_are_reported(tmp_path):
    meta = model_metadata(128, 64, classes=("background", "person"))
    with pytest.raises(SegmenterError, match="no class 'text'"):
        Segmenter(make_red_text_model(tmp_path / "a.onnx", metadata=meta))
    meta = model_metadata(100, 64)
    with pytest.raises(SegmenterError, match="multiple of 64"):
        Segmenter(make_red_text_model(tmp_path / "b.onnx", metadata=meta))
    meta = model_metadata(128, 64, classes=("a", "b", "text"))
    with pytest.raises(SegmenterError, match="3 class names but the output has 2"):
        Segmenter(make_red_text_model(tmp_path / "c.onnx", metadata=meta))
    # No size metadata, dynamic spatial dims in the graph: nothing to feed it.
    meta = {META_CLASS_NAMES: json.dumps(["background", "text"])}
    with pytest.raises(SegmenterError, match="no input_width"):
        Segmenter(make_red_text_model(tmp_path / "d.onnx", metadata=meta, width="W", height="H"))


def make_mininet_model(path: Path, width: int = 128, height: int = 64) -> Path:
    """A real (untrained) MiniNet v1 exported with torch, metadata per edge.contract."""
    torch = pytest.importorskip("torch")
    onnx = pytest.importorskip("onnx")
    from mininet.models import MiniNet

    torch.manual_seed(0)
    model = MiniNet(2).eval()
    torch.onnx.export(
        model, torch.zeros(1, 3, height, width), str(path), input_names=["image"], output_names=["logits"],
        dynamic_axes={"image": {0: "batch"}, "logits": {0: "batch"}}, dynamo=False, opset_version=17,
    )
    m = onnx.load(str(path))
    for k, v in model_metadata(width, height).items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(m, str(path))
    return path


@pytest.mark.slow
def test_real_mininet_export_runs_a_batch(tmp_path):
    seg = Segmenter(make_mininet_model(tmp_path / "mininet.onnx"), intra_op_threads=2)
    frames = [np.random.default_rng(i).integers(0, 255, (90, 160, 3), dtype=np.uint8) for i in range(3)]
    logits = seg.run(seg.prepare(frames))
    assert logits.shape == (3, 2, 64, 128)
    masks = seg.masks_from_logits(logits)
    np.testing.assert_array_equal(masks, logits[:, 1] > logits[:, 0])


@pytest.mark.slow
def test_batch_parallel_matches_one_call_and_uses_one_ort_thread_per_worker(tmp_path):
    path = make_mininet_model(tmp_path / "mininet.onnx")
    par = Segmenter(path, intra_op_threads=2)
    ref = Segmenter(path, intra_op_threads=2, batch_parallel=False)
    assert par.threads["intra_op"] == 1 and par.threads["batch_workers"] == 2
    assert ref.threads["intra_op"] == 2 and ref.threads["batch_workers"] == 1
    frames = [np.random.default_rng(i).integers(0, 255, (90, 160, 3), dtype=np.uint8) for i in range(5)]
    for n in (1, 2, 5):
        batch = par.prepare(frames[:n])
        np.testing.assert_allclose(par.run(batch), ref.run(batch), rtol=1e-5, atol=1e-5)
    par.close()
    assert par.run(par.prepare(frames[:3])).shape == (3, 2, 64, 128)  # the pool restarts on demand


def test_binary_margin_output_gives_the_same_masks_for_either_class(tmp_path):
    onnx = pytest.importorskip("onnx")
    from export.rewrites import binary_margin_output

    two = make_red_text_model(tmp_path / "two.onnx")
    m = onnx.load(str(two))
    assert binary_margin_output(m) == 1
    one = tmp_path / "one.onnx"
    onnx.save(m, str(one))
    # grey 128 gives text logit -0.0 against the background's 0.5; 0.5 red gives a near tie
    frames = [red_square_frame(128, 64, (10, 5, 60, 40)), red_square_frame(128, 64, None, bg=128),
              np.random.default_rng(3).integers(0, 256, (64, 128, 3), dtype=np.uint8)]
    for target in ("text", "background"):
        a, b = Segmenter(two, intra_op_threads=1, target_class=target), Segmenter(one, intra_op_threads=1, target_class=target)
        assert b.info.class_names == ("background", "text")
        assert b.run(b.prepare(frames)).shape == (3, 1, 64, 128)
        ma, mb = a.masks(frames), b.masks(frames)
        assert ma.any() and not ma.all()
        np.testing.assert_array_equal(ma, mb)
    m3 = onnx.load(str(one))
    for p in m3.metadata_props:
        if p.key == META_CLASS_NAMES:
            p.value = json.dumps(["a", "b", "text"])
    onnx.save(m3, str(tmp_path / "three.onnx"))
    with pytest.raises(SegmenterError, match="3 class names but the output has 1"):
        Segmenter(tmp_path / "three.onnx")
