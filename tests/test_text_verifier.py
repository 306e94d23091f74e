"""The text verifier: regions and their inputs (edge.text_verifier), its ONNX contract and errors,
training and export (mininet.verifier), and edge-train-verifier / edge-eval-seg --verifier."""

from __future__ import annotations

import hashlib
import json
import re

import cv2
import numpy as np
import pytest

from edge.text_verifier import (FEATURES, META_VERIFIER, CropSpec, TextVerifier, TextVerifierError, find_regions,
                                region_inputs)
from helpers import make_red_text_model

onnx = pytest.importorskip("onnx")


def _settings(**kw) -> dict:
    return {"crop_width": 96, "crop_height": 32, "margin": 0.3, "threshold": 0.5, "map_threshold": 0.0,
            "features": list(FEATURES), **kw}


def make_max_logit_verifier(path, settings: dict | None = None, inputs=("crops", "features")):
    """A hand-built verifier: probability sigmoid(4 * (max_logit - 2)), so a region stays exactly
    when its highest logit is at least 2. The crops input is declared but not used."""
    from onnx import TensorProto, helper

    nodes = [
        helper.make_node("Gather", [inputs[1], "col"], ["top"], axis=1),
        helper.make_node("Sub", ["top", "two"], ["d"]),
        helper.make_node("Mul", ["d", "four"], ["z"]),
        helper.make_node("Sigmoid", ["z"], ["text_probability"]),
    ]
    graph = helper.make_graph(
        nodes, "max_logit_verifier",
        [helper.make_tensor_value_info(inputs[0], TensorProto.FLOAT, ["K", 2, 32, 96]),
         helper.make_tensor_value_info(inputs[1], TensorProto.FLOAT, ["K", len(FEATURES)])],
        [helper.make_tensor_value_info("text_probability", TensorProto.FLOAT, ["K"])],
        [helper.make_tensor("col", TensorProto.INT64, [], [FEATURES.index("max_logit")]),
         helper.make_tensor("two", TensorProto.FLOAT, [], [2.0]),
         helper.make_tensor("four", TensorProto.FLOAT, [], [4.0])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if settings is not False:
        p = model.metadata_props.add()
        p.key, p.value = META_VERIFIER, json.dumps(settings or _settings())
    onnx.save(model, str(path))
    return path


def two_region_map() -> np.ndarray:
    m = np.full((64, 128), -3.0, np.float32)
    m[10:20, 10:50] = 3.0   # confident, wide: kept by the max-logit verifier
    m[40:50, 80:90] = 1.0   # weak: rejected
    return m


def test_regions_and_their_features_come_from_the_map_and_the_frame():
    lm = two_region_map()
    lm[12, 12] = 5.0
    regions = find_regions(lm)
    assert regions.count == 2
    frame = np.full((256, 512, 3), 128, np.uint8)  # 4x the map: boxes scale to the frame
    frame[40:80, 40:200] = (0, 0, 0)
    crops, feats = region_inputs(frame, lm, regions)
    assert crops.shape == (2, 2, 32, 96) and feats.shape == (2, len(FEATURES))
    f = dict(zip(FEATURES, feats[0]))
    assert f["log_area"] == pytest.approx(np.log(400))
    assert f["max_logit"] == pytest.approx(5.0)
    assert f["mean_logit"] == pytest.approx((399 * 3 + 5) / 400)
    assert f["log_aspect"] == pytest.approx(np.log(40 / 10))
    assert f["fill"] == pytest.approx(1.0)
    assert f["crop_contrast"] > 0.5  # the dark block under the first region, in the frame
    assert dict(zip(FEATURES, feats[1]))["crop_contrast"] == pytest.approx(0.0)
    # the logit channel: the region's own logits scaled, everything else at the floor
    assert crops[0, 1].max() == pytest.approx(5.0 / 4.0, abs=0.3) and crops[0, 1].min() == pytest.approx(-1.0)


def test_filter_keeps_the_regions_the_verifier_accepts(tmp_path):
    v = TextVerifier(make_max_logit_verifier(tmp_path / "v.onnx"))
    lm = two_region_map()
    frame = np.full((64, 128, 3), 100, np.uint8)
    scores = v.scores(frame, lm)
    assert scores[0] > 0.9 and scores[1] < 0.1
    mask = v.filter(frame, lm)
    assert mask.shape == lm.shape
    assert mask[15, 30] and not mask[45, 85] and mask.sum() == 400
    assert not v.filter(frame, np.full((64, 128), -1.0, np.float32)).any()  # no regions: nothing to run


def test_threshold_comes_from_the_file(tmp_path):
    v = TextVerifier(make_max_logit_verifier(tmp_path / "v.onnx", _settings(threshold=0.01)))
    assert v.filter(np.zeros((64, 128, 3), np.uint8), two_region_map()).sum() == 400 + 100


def test_map_threshold_comes_from_the_file(tmp_path):
    # regions where the logit is above 2: only the confident one exists, the weak one is not a candidate
    v = TextVerifier(make_max_logit_verifier(tmp_path / "v.onnx", _settings(threshold=0.01, map_threshold=2.0)))
    lm = two_region_map()
    assert len(v.scores(np.zeros((64, 128, 3), np.uint8), lm)) == 1
    assert v.filter(np.zeros((64, 128, 3), np.uint8), lm).sum() == 400


@pytest.mark.parametrize("case, match", [
    ("missing", "text verifier not found"),
    ("corrupt", "cannot load text verifier"),
    ("no-metadata", "no mininet_edge.text_verifier metadata"),
    ("other-features", "feature list differs"),
    ("wrong-inputs", "expected \\['crops', 'features'\\]"),
])
def test_bad_verifier_files_give_one_line_errors(tmp_path, case, match):
    p = tmp_path / "v.onnx"
    if case == "corrupt":
        p.write_bytes(b"not an onnx file")
    elif case == "no-metadata":
        make_max_logit_verifier(p, settings=False)
    elif case == "other-features":
        make_max_logit_verifier(p, _settings(features=list(FEATURES[:-1])))
    elif case == "wrong-inputs":
        make_max_logit_verifier(p, inputs=("image", "features"))
    with pytest.raises(TextVerifierError, match=match) as e:
        TextVerifier(p)
    assert "\n" not in str(e.value)


# --- training, export and the commands ------------------------------------------------------

def make_red_word_folder(root, n: int, seed: int):
    """Images whose words are wide red bars (labelled) and whose clutter is red squares (not
    labelled): the red-text model finds both, only the shape tells them apart."""
    (root / "images").mkdir(parents=True)
    (root / "gt").mkdir()
    rng = np.random.default_rng(seed)
    for i in range(1, n + 1):
        img = np.full((200, 320, 3), 90, np.uint8)
        lines = []
        for row in range(3):
            y = 15 + 60 * row
            x = int(rng.integers(5, 60))
            img[y:y + 16, x:x + 90] = (0, 0, 255)
            img[y + 4:y + 12, x + 6:x + 84:12] = (0, 0, 120)  # strokes
            lines.append(f"{x},{y},{x + 89},{y},{x + 89},{y + 15},{x},{y + 15},WORD")
            s = int(rng.integers(22, 34))
            sx = int(rng.integers(170, 320 - s - 5))
            img[y:y + s, sx:sx + s] = (0, 0, 255)
        cv2.imwrite(str(root / "images" / f"img_{i}.png"), img)
        (root / "gt" / f"gt_img_{i}.txt").write_text("\n".join(lines) + "\n")
    return root


@pytest.mark.slow
def test_trained_verifier_removes_clutter_and_raises_iou(tmp_path, capsys):
    pytest.importorskip("torch")
    from mininet.cli_eval import main as eval_main
    from export.cli_verifier import main as train_main

    model = make_red_text_model(tmp_path / "red.onnx", 128, 64)
    train = make_red_word_folder(tmp_path / "train", 24, seed=0)
    val = make_red_word_folder(tmp_path / "val", 6, seed=1)
    out = tmp_path / "verifier.onnx"
    assert train_main([str(model), "--data", f"{train}:1-24", "-o", str(out), "--epochs", "25",
                       "--threads", "1", "--views", "0", "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["regions"] == 24 * 6 and summary["text_regions"] == 24 * 3
    meta = json.loads(TextVerifier(out).session.get_modelmeta().custom_metadata_map[META_VERIFIER])
    assert meta["features"] == list(FEATURES) and meta["data"] == [f"{train}:1-24"]
    assert len(meta["model_sha256"]) == 64

    assert eval_main([str(model), str(val), "--compare", str(model), "--compare-verifier", str(out),
                      "--json", "-q", "--bootstrap", "200"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["b"]["precision"] > r["a"]["precision"] + 20  # the squares are gone
    assert r["b"]["recall"] >= r["a"]["recall"] - 5        # the words are not
    assert r["delta"]["iou"] > 10 and r["b"]["model"]["verifier"] == str(out)


def test_exported_verifier_matches_torch_for_any_region_count(tmp_path):
    torch = pytest.importorskip("torch")
    from export.verifier import export_verifier
    from mininet.verifier import TextVerifierNet, VerifierRecipe

    torch.manual_seed(0)
    net = TextVerifierNet(np.arange(len(FEATURES), dtype=np.float32), np.full(len(FEATURES), 2.0, np.float32)).eval()
    path = export_verifier(net, tmp_path / "v.onnx", CropSpec(), VerifierRecipe(threshold=0.4))
    v = TextVerifier(path)
    assert v.threshold == pytest.approx(0.4) and v.spec == CropSpec()
    rng = np.random.default_rng(0)
    for k in (1, 7):
        crops = rng.standard_normal((k, 2, 32, 96)).astype(np.float32)
        feats = rng.standard_normal((k, len(FEATURES))).astype(np.float32)
        got = v.session.run(None, {"crops": crops, "features": feats})[0]
        with torch.no_grad():
            want = net(torch.from_numpy(crops), torch.from_numpy(feats)).numpy()
        assert got.shape == (k,) and np.allclose(got, want, atol=1e-5)


def test_cli_errors_are_one_line(tmp_path, capsys):
    pytest.importorskip("torch")
    from mininet.cli_eval import main as eval_main
    from export.cli_verifier import main as train_main

    model = make_red_text_model(tmp_path / "red.onnx", 128, 64)
    assert train_main([str(model), "--data", str(tmp_path / "nowhere"), "-o", str(tmp_path / "v.onnx")]) == 2
    assert "training folder not found" in capsys.readouterr().err
    folder = make_red_word_folder(tmp_path / "d", 1, seed=0)
    assert eval_main([str(model), str(folder), "--verifier", str(tmp_path / "missing.onnx")]) == 2
    assert "text verifier not found" in capsys.readouterr().err
    assert eval_main(["ppocr-det", str(folder), "--verifier", str(make_max_logit_verifier(tmp_path / "v.onnx"))]) == 2
    assert "not to the peer" in capsys.readouterr().err


def test_random_views_keep_labels_on_their_pixels():
    pytest.importorskip("torch")
    from mininet.verifier import random_view

    target = np.zeros((180, 320), np.uint8)
    target[20:60, 30:200] = 1
    target[100:150, 220:300] = 255          # don't care stays don't care
    image = np.where(target[..., None] == 1, 230, 40).astype(np.uint8).repeat(3, 2)
    rng = np.random.default_rng(3)
    zoomed = 0
    for _ in range(12):
        view, labels = random_view(image, target, rng)
        assert view.shape == image.shape and labels.shape == target.shape and view.dtype == np.uint8
        assert set(np.unique(labels)) <= {0, 1, 255}
        # the bright bar is where the labels say, whatever the zoom, exposure, blur or JPEG
        grey = view[..., 1].astype(np.float32)
        word, rest = grey[labels == 1], grey[labels == 0]
        if word.size and rest.size:
            assert np.median(word) > np.median(rest) + 40
        zoomed += (labels == 1).sum() > (target == 1).sum() * 1.2
    assert zoomed >= 3  # the views zoom, so words meet the model at other scales
    a = random_view(image, target, np.random.default_rng(5))
    b = random_view(image, target, np.random.default_rng(5))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_views_and_crop_size_reach_the_exported_verifier(tmp_path, capsys):
    pytest.importorskip("torch")
    from export.cli_verifier import main as train_main

    model = make_red_text_model(tmp_path / "red.onnx", 128, 64)
    train = make_red_word_folder(tmp_path / "train", 4, seed=0)
    out = tmp_path / "v.onnx"
    assert train_main([str(model), "--data", str(train), "-o", str(out), "--epochs", "1", "--threads", "1",
                       "--views", "2", "--crop", "48x16", "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["regions"] > 4 * 6  # the views add regions of their own
    v = TextVerifier(out)
    assert json.loads(v.session.get_modelmeta().custom_metadata_map[META_VERIFIER])["views"] == 2
    assert v.spec == CropSpec(48, 16) and v.session.get_inputs()[0].shape[2:] == [16, 48]
    for bad, match in ((["--crop", "4x4"], "at least 8x8"), (["--crop", "wide"], "WxH"),
                       (["--views", "-1"], "--views")):
        try:
            code = train_main([str(model), "--data", str(train), "-o", str(out), *bad])
        except SystemExit as e:  # argparse's own usage error
            code = e.code
        err = capsys.readouterr().err
        assert code == 2
        assert match in err and err.count("\n") <= 1


# --- ensembles ------------------------------------------------------------------------------

def make_affine_verifier(path, scale: float, shift: float, settings: dict | None = None):
    """Like ``make_max_logit_verifier`` with p = sigmoid(scale * (max_logit - shift))."""
    from onnx import TensorProto, helper

    nodes = [
        helper.make_node("Gather", ["features", "col"], ["top"], axis=1),
        helper.make_node("Sub", ["top", "shift"], ["d"]),
        helper.make_node("Mul", ["d", "scale"], ["z"]),
        helper.make_node("Sigmoid", ["z"], ["text_probability"]),
    ]
    graph = helper.make_graph(
        nodes, "affine_verifier",
        [helper.make_tensor_value_info("crops", TensorProto.FLOAT, ["K", 2, 32, 96]),
         helper.make_tensor_value_info("features", TensorProto.FLOAT, ["K", len(FEATURES)])],
        [helper.make_tensor_value_info("text_probability", TensorProto.FLOAT, ["K"])],
        [helper.make_tensor("col", TensorProto.INT64, [], [FEATURES.index("max_logit")]),
         helper.make_tensor("shift", TensorProto.FLOAT, [], [shift]),
         helper.make_tensor("scale", TensorProto.FLOAT, [], [scale])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    p = model.metadata_props.add()
    p.key, p.value = META_VERIFIER, json.dumps(settings or _settings(model_sha256="ab" * 32))
    onnx.save(model, str(path))
    return path


def test_ensemble_is_the_mean_of_its_members_and_keeps_their_settings(tmp_path, capsys):
    from export.cli_ensemble_verifier import main as ensemble_main

    # members that disagree about the weak region (max logit 1): one keeps it, two drop it
    members = [make_affine_verifier(tmp_path / f"m{i}.onnx", scale, shift)
               for i, (scale, shift) in enumerate(((4.0, 0.5), (4.0, 2.0), (1.0, 2.5)))]
    out = tmp_path / "ens.onnx"
    assert ensemble_main([*map(str, members), "-o", str(out), "--json", "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["members"] == list(map(str, members))
    ens = TextVerifier(out)
    singles = [TextVerifier(m) for m in members]
    lm, frame = two_region_map(), np.full((64, 128, 3), 100, np.uint8)
    want = np.mean([v.scores(frame, lm) for v in singles], axis=0)
    assert np.allclose(ens.scores(frame, lm), want, atol=1e-6)
    assert [v.scores(frame, lm)[1] >= 0.5 for v in singles] == [True, False, False]
    assert ens.filter(frame, lm).sum() == 400  # the weak region: mean p below 0.5, dropped
    meta = ens.settings
    assert meta["model_sha256"] == "ab" * 32 and meta["threshold"] == 0.5 and meta["features"] == list(FEATURES)
    assert [m["sha256"] for m in meta["members"]] == [hashlib.sha256(m.read_bytes()).hexdigest() for m in members]


@pytest.mark.parametrize("case, match", [
    ("one", "at least two"),
    ("missing", "text verifier not found"),
    ("corrupt", "not an ONNX file"),
    ("other-model", "differs from .* in model_sha256"),
    ("other-threshold", "differs from .* in threshold"),
    ("nested", "already an ensemble"),
    ("no-metadata", "not a text verifier"),
    ("bad-json", "metadata is not JSON"),
])
def test_ensemble_refuses_members_that_do_not_belong_together(tmp_path, capsys, case, match):
    from export.cli_ensemble_verifier import main as ensemble_main
    from export.verifier import ensemble_verifiers

    a = make_affine_verifier(tmp_path / "a.onnx", 4.0, 2.0)
    b = make_affine_verifier(tmp_path / "b.onnx", 2.0, 1.0)
    members = [a, b]
    if case == "one":
        members = [a]
    elif case == "missing":
        members = [a, tmp_path / "nowhere.onnx"]
    elif case == "corrupt":
        (tmp_path / "b.onnx").write_bytes(b"\x00garbage")
    elif case == "other-model":
        make_affine_verifier(b, 2.0, 1.0, _settings(model_sha256="cd" * 32))
    elif case == "other-threshold":
        make_affine_verifier(b, 2.0, 1.0, _settings(model_sha256="ab" * 32, threshold=0.4))
    elif case == "nested":
        members = [a, ensemble_verifiers([a, b], tmp_path / "e.onnx")]
    elif case == "no-metadata":
        make_max_logit_verifier(b, settings=False)
    elif case == "bad-json":
        m = onnx.load(str(b))
        m.metadata_props[0].value = "{not json"
        onnx.save(m, str(b))
    out = tmp_path / "out.onnx"
    assert ensemble_main([*map(str, members), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("edge-ensemble-verifier: error:") and err.count("\n") == 1
    assert re.search(match, err), err
    assert not out.exists()


@pytest.mark.slow
def test_seeds_train_each_member_as_its_seed_would(tmp_path, capsys):
    pytest.importorskip("torch")
    from export.cli_verifier import main as train_main
    from export.verifier import ensemble_verifiers

    model = make_red_text_model(tmp_path / "red.onnx", 128, 64)
    train = make_red_word_folder(tmp_path / "train", 6, seed=0)
    common = [str(model), "--data", str(train), "--epochs", "2", "--threads", "1", "--views", "1"]
    for s in (0, 1):
        assert train_main([*common, "--seed", str(s), "-o", str(tmp_path / f"s{s}.onnx"), "-q"]) == 0
    capsys.readouterr()
    assert train_main([*common, "--seeds", "0,1", "-o", str(tmp_path / "ens.onnx"), "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["seeds"] == [0, 1] and [m["seed"] for m in summary["members"]] == [0, 1]
    by_hand = ensemble_verifiers([tmp_path / "s0.onnx", tmp_path / "s1.onnx"], tmp_path / "by-hand.onnx")
    assert (tmp_path / "ens.onnx").read_bytes() == by_hand.read_bytes()
    assert (tmp_path / "s0.onnx").read_bytes() != (tmp_path / "s1.onnx").read_bytes()  # the seeds do differ
    for bad in ("0", "0,0", "a,b"):
        with pytest.raises(SystemExit) as e:
            train_main([*common, "--seeds", bad, "-o", str(tmp_path / "x.onnx")])
        assert e.value.code == 2
    assert "two or more different seeds" in capsys.readouterr().err


def test_regions_are_labelled_as_opencv_default_labels_them():
    """find_regions names its labelling algorithm for speed; the labels, their order and the stats
    must stay those of cv2.connectedComponentsWithStats, which the shipped verifiers trained on."""
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (256, 512)).astype(np.float32), (0, 0), 3)
    logit_map = noise * 40 - 0.5  # many blobs of every shape, some touching diagonally
    regions = find_regions(logit_map)
    count, labels, stats, _ = cv2.connectedComponentsWithStats((logit_map > 0).astype(np.uint8), connectivity=8)
    assert regions.count == count - 1 > 20
    np.testing.assert_array_equal(regions.labels, labels)
    np.testing.assert_array_equal(regions.stats, stats)
