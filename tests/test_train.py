"""Training: recipe config, poly LR, a real (tiny) run, exact resume, DDP under torchrun, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mininet.checkpoint import load_checkpoint, read_checkpoint, release_checkpoint
from mininet.cli_train import main as train_main
from mininet.train import load_config, train
from mininet.train.loop import poly_lr
from helpers import make_icdar_folder

REPO = Path(__file__).resolve().parents[1]


def write_recipe(tmp_path: Path, iterations: int = 4, extra: str = "") -> Path:
    icdar = make_icdar_folder(tmp_path / "icdar", n=4, size=(256, 128))
    bg = tmp_path / "bg"
    bg.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        img = cv2.GaussianBlur(rng.integers(0, 256, (150, 300, 3), dtype=np.uint8), (0, 0), 3)
        cv2.imwrite(str(bg / f"b{i}.png"), img)
    cfg = tmp_path / "recipe.toml"
    cfg.write_text(f"""
name = "tiny"
[model]
input_size = [128, 64]
[train]
iterations = {iterations}
batch_size = 2
val_every = 2
checkpoint_every = 2
log_every = 1
num_workers = 0
threads = 1
class_weight_samples = 4
device = "cpu"
{extra}
[data]
val = {{ kind = "icdar2015", path = "{icdar}", ids = "4" }}
[[data.train]]
kind = "icdar2015"
path = "{icdar}"
ids = "1-3"
[[data.train]]
kind = "synthetic"
vocab_icdar = "{icdar}"
vocab_ids = "1-3"
backgrounds = [{{ kind = "images", path = "{bg}" }}]
[data.train.synth]
words = [1, 3]
""")
    return cfg


def test_poly_lr_decays_from_lr_to_min():
    assert poly_lr(0, 100, 1e-3, 1e-6, 0.9) == pytest.approx(1e-3)
    assert poly_lr(100, 100, 1e-3, 1e-6, 0.9) == pytest.approx(1e-6)
    mid = poly_lr(50, 100, 1e-3, 1e-6, 0.9)
    assert mid == pytest.approx((1e-3 - 1e-6) * 0.5 ** 0.9 + 1e-6)


def test_config_rejects_typos_and_applies_overrides(tmp_path):
    cfg = write_recipe(tmp_path)
    c = load_config(cfg, ["train.iterations=9", "train.lr=0.002"])
    assert c["train"]["iterations"] == 9 and c["train"]["lr"] == 0.002 and c["train"]["poly_power"] == 0.9
    bad = tmp_path / "bad.toml"
    bad.write_text(cfg.read_text().replace("val_every", "val_evry"))
    with pytest.raises(ValueError, match="val_evry"):
        load_config(bad)
    with pytest.raises(ValueError, match="unknown option"):
        load_config(cfg, ["train.nonsense=1"])
    (tmp_path / "broken.toml").write_text("[train\n")
    with pytest.raises(ValueError, match="invalid TOML"):
        load_config(tmp_path / "broken.toml")


def test_overrides_pick_a_source_of_the_list_by_its_index():
    config = load_config(REPO / "configs" / "mininet-text-v2.toml", ["data.train.1.weight=3.0"])
    weights = [source["weight"] for source in config["data"]["train"]]
    base = [source["weight"] for source in load_config(REPO / "configs" / "mininet-text-v2.toml")["data"]["train"]]
    assert weights[1] == 3.0 and base[1] != 3.0 and weights[:1] + weights[2:] == base[:1] + base[2:]
    for bad, message in (("data.train.9.weight=1", "not an entry"), ("data.train.x.weight=1", "not an entry"),
                         ("data.train.weight=1", "name an entry"), ("data.train.1.wieght=1", "unknown option")):
        with pytest.raises(ValueError, match=message):
            load_config(REPO / "configs" / "mininet-text-v2.toml", [bad])


@pytest.mark.slow
def test_resume_with_weight_average_is_exact_and_ships_the_average(tmp_path):
    cfg = load_config(write_recipe(tmp_path, iterations=4, extra="ema_decay = 0.5\niou_loss_weight = 1.0"))
    train(cfg, tmp_path / "straight", progress=False)
    train(cfg, tmp_path / "split", progress=False, stop_at=2)
    train(cfg, tmp_path / "split", resume="auto", progress=False)
    a = read_checkpoint(tmp_path / "straight" / "last.pt")
    b = read_checkpoint(tmp_path / "split" / "last.pt")
    for key in ("model", "model_train"):
        for k, v in a[key].items():
            assert torch.equal(v, b[key][k]), (key, k)
    # the shipped weights are the average, not the last step's
    assert any(not torch.equal(v, a["model_train"][k]) for k, v in a["model"].items() if v.dtype.is_floating_point)
    release_checkpoint(tmp_path / "straight" / "last.pt", tmp_path / "rel.pt")
    rel = read_checkpoint(tmp_path / "rel.pt")
    assert "model_train" not in rel and all(torch.equal(v, a["model"][k]) for k, v in rel["model"].items())
    model, meta = load_checkpoint(tmp_path / "straight" / "best.pt")
    assert "model_train" not in meta


@pytest.mark.parametrize("recipe", ["mininet-text.toml", "mininet-text-finetune.toml", "mininet-text-iou.toml",
                                    "mininet-text-small-words.toml", "mininet-text-nodropout.toml",
                                    "mininet-text-more-synthetic.toml"])
def test_shipped_recipe_parses_and_keeps_test_images_out(recipe):
    c = load_config(REPO / "configs" / recipe)
    assert 0 < c["train"]["lr"] <= 1e-3 and c["model"]["input_size"] == [512, 256]
    from mininet.data.icdar2015 import parse_id_ranges
    used = set()
    for src in c["data"]["train"] + [c["data"]["val"]]:
        for spec in [src] + list(src.get("backgrounds", [])):
            if spec.get("kind") == "icdar2015":
                used |= parse_id_ranges(spec["ids"])
        if src.get("vocab_ids"):
            used |= parse_id_ranges(src["vocab_ids"])
    assert used and not used & set(range(201, 251))


def test_no_recipe_starts_from_a_shipped_model_file():
    # models/ holds whatever the latest release is: a recipe that init_from's it starts from a
    # different model after every release (v2's recipe once started from v2 itself this way)
    for path in sorted((REPO / "configs").glob("*.toml")):
        init = load_config(path)["train"].get("init_from") or ""
        assert Path(init).parts[:1] != ("models",), f"{path.name}: init_from {init}"


def test_model_dropout_option_sets_the_training_rate_and_rejects_what_cannot_apply():
    from mininet.train.loop import _model_options
    from mininet.models import get_model

    net = get_model("mininet", 2, **_model_options({"arch": "mininet", "dropout": 0.0}))
    rates = {m.p for m in net.modules() if isinstance(m, torch.nn.AlphaDropout)}
    assert rates == {0.0}
    assert {m.p for m in get_model("mininet", 2, **_model_options({"arch": "mininet", "dropout": None})).modules()
            if isinstance(m, torch.nn.AlphaDropout)} == {0.25}
    with pytest.raises(ValueError, match="not an option of erfnet"):
        _model_options({"arch": "erfnet", "dropout": 0.1})
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
        _model_options({"arch": "mininet", "dropout": 1.5})


def test_validation_records_no_gradients_and_restores_training_mode(tmp_path):
    from mininet.data.datasets import build_source
    from mininet.models import MiniNet
    from mininet.train.loop import validate

    icdar = make_icdar_folder(tmp_path / "icdar", n=2, size=(256, 128))
    net = MiniNet(2).train()
    seen = []
    net.register_forward_hook(lambda m, i, o: seen.append((torch.is_grad_enabled(), m.training)))
    metrics = validate(net, build_source({"kind": "icdar2015", "path": str(icdar), "ids": "1-2"}), (128, 64), 2,
                       torch.device("cpu"))
    assert metrics["images"] == 2 and seen and all(g is False and t is False for g, t in seen)
    assert net.training


@pytest.mark.slow
def test_tiny_run_writes_checkpoints_log_and_curve(tmp_path):
    cfg = load_config(write_recipe(tmp_path))
    out = tmp_path / "run"
    summary = train(cfg, out, progress=False)
    assert summary["iterations"] == 4
    for name in ("last.pt", "best.pt", "log.jsonl", "curve.png"):
        assert (out / name).is_file(), name
    recs = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    kinds = [r["kind"] for r in recs]
    assert kinds[0] == "start" and kinds[-1] == "end" and kinds.count("val") == 2
    assert all(np.isfinite(r["loss"]) for r in recs if r["kind"] == "train")
    assert {"iou", "precision", "recall", "miou"} <= set(next(r for r in recs if r["kind"] == "val"))
    model, meta = load_checkpoint(out / "last.pt")
    assert meta["iteration"] == 4 and meta["input_size"] == [128, 64] and meta["class_names"] == ["background", "text"]
    assert "iou" in meta["metrics"] and meta["config"]["train"]["iterations"] == 4
    best = read_checkpoint(out / "best.pt")
    assert best["metrics"]["iou"] == max(r["iou"] for r in recs if r["kind"] == "val")
    # release copy: no resume state, same weights
    rel = release_checkpoint(out / "last.pt", tmp_path / "release.pt")
    assert "optimizer" not in read_checkpoint(rel) and rel.stat().st_size < (out / "last.pt").stat().st_size
    m2, _ = load_checkpoint(rel)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), m2.state_dict().values()))


@pytest.mark.slow
def test_resume_is_exact(tmp_path):
    cfg = load_config(write_recipe(tmp_path, iterations=4))
    train(cfg, tmp_path / "straight", progress=False)
    train(cfg, tmp_path / "split", progress=False, stop_at=2)
    assert read_checkpoint(tmp_path / "split" / "last.pt")["iteration"] == 2
    # resumed with a loader worker process: neither resuming nor worker count changes the stream
    with_worker = load_config(write_recipe(tmp_path / "w", iterations=4), ["train.num_workers=1"])
    with_worker["data"] = cfg["data"]
    train(with_worker, tmp_path / "split", resume="auto", progress=False)
    a = read_checkpoint(tmp_path / "straight" / "last.pt")
    b = read_checkpoint(tmp_path / "split" / "last.pt")
    assert b["iteration"] == 4
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert a["optimizer"]["state"][0]["step"] == b["optimizer"]["state"][0]["step"]


@pytest.mark.slow
def test_init_from_fine_tunes_from_another_run(tmp_path):
    cfg = load_config(write_recipe(tmp_path, iterations=2))
    train(cfg, tmp_path / "a", progress=False)
    ft = load_config(write_recipe(tmp_path / "b", iterations=1),
                     [f'train.init_from="{tmp_path / "a" / "last.pt"}"', "train.lr=1e-12", "train.lr_min=0.0"])
    train(ft, tmp_path / "b" / "run", progress=False)
    a = read_checkpoint(tmp_path / "a" / "last.pt")
    b = read_checkpoint(tmp_path / "b" / "run" / "last.pt")
    assert b["iteration"] == 1 and b["train_seconds"] >= a["train_seconds"]
    for k, v in a["model"].items():
        assert torch.allclose(v, b["model"][k], atol=1e-6), k


def _relu_checkpoint(path: Path, seed: int = 0) -> Path:
    from mininet.checkpoint import save_checkpoint
    from mininet.models import MiniNetReLU

    torch.manual_seed(seed)
    return save_checkpoint(path, {"arch": "mininet-relu", "num_classes": 2, "model": MiniNetReLU(2).state_dict(),
                                  "metrics": {"text_iou": 12.5}, "iteration": 7, "optimizer": {"state": {}}})


def test_factorize_writes_a_lowrank_checkpoint_that_loads(tmp_path, capsys):
    from mininet.checkpoint import state_dict_sha256
    from mininet.cli_factorize import main as factorize_main
    from mininet.models import MiniNetReLULowRank

    src = _relu_checkpoint(tmp_path / "relu.pt")
    assert factorize_main([str(src), "-o", str(tmp_path / "lr.pt")]) == 0
    assert "1,986,531 parameters" in capsys.readouterr().err
    model, meta = load_checkpoint(tmp_path / "lr.pt")
    assert isinstance(model, MiniNetReLULowRank) and meta["arch"] == "mininet-relu-lr"
    raw = read_checkpoint(tmp_path / "lr.pt")
    # the source's scores are not this model's; its resume state does not fit it
    assert raw["metrics"] == {} and "optimizer" not in raw
    assert raw["factorized_from"]["metrics"] == {"text_iou": 12.5}
    assert raw["factorized_from"]["model_hash"] == state_dict_sha256(read_checkpoint(src)["model"])
    expected = MiniNetReLULowRank.adapt_state_dict(read_checkpoint(src)["model"], "mininet-relu")
    assert all(torch.equal(raw["model"][k], v) for k, v in expected.items())
    # bad input: one line, exit 2, nothing written
    (tmp_path / "junk.pt").write_bytes(b"junk")
    for args, says in ((["missing.pt"], "checkpoint not found"), ([str(tmp_path / "junk.pt")], "cannot read checkpoint"),
                       ([str(src), "--arch", "mininet"], "not a factored architecture"),
                       ([str(src), "--arch", "segformer"], "unknown architecture")):
        assert factorize_main([*args, "-o", str(tmp_path / "bad.pt")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
    assert not (tmp_path / "bad.pt").exists()


@pytest.mark.slow
def test_init_from_a_relu_run_factors_it_into_the_lowrank_variant(tmp_path):
    from mininet.models import MiniNetReLULowRank

    src = _relu_checkpoint(tmp_path / "relu.pt", seed=3)
    ft = load_config(write_recipe(tmp_path / "b", iterations=1),
                     ['model.arch="mininet-relu-lr"', f'train.init_from="{src}"', "train.lr=1e-12", "train.lr_min=0.0"])
    train(ft, tmp_path / "b" / "run", progress=False)
    b = read_checkpoint(tmp_path / "b" / "run" / "last.pt")
    assert b["arch"] == "mininet-relu-lr"
    expected = MiniNetReLULowRank.adapt_state_dict(read_checkpoint(src)["model"], "mininet-relu")
    for k, v in expected.items():
        assert torch.allclose(v, b["model"][k], atol=1e-6), k


@pytest.mark.slow
def test_cli_trains_and_reports_bad_input(tmp_path, capsys):
    cfg = write_recipe(tmp_path, iterations=2)
    assert train_main([str(cfg), "--out", str(tmp_path / "cli"), "--no-progress", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["iterations"] == 2
    assert train_main([str(tmp_path / "missing.toml")]) == 2
    assert "cannot read config" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert train_main([str(cfg), "--out", str(tmp_path / "cli2"), "--resume", str(tmp_path / "junk.pt"),
                       "--no-progress"]) == 2
    assert "cannot read checkpoint" in capsys.readouterr().err


@pytest.mark.slow
def test_ddp_two_cpu_processes_with_torchrun(tmp_path):
    cfg = write_recipe(tmp_path, iterations=3)
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "mininet.cli_train", str(cfg), "--out", str(out), "--no-progress"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    ck = read_checkpoint(out / "last.pt")
    assert ck["world_size"] == 2 and ck["iteration"] == 3
    start = json.loads((out / "log.jsonl").read_text().splitlines()[0])
    assert start["world_size"] == 2 and start["batch_size"] == 2
    # one process writes: exactly one start record, one end record
    kinds = [json.loads(line)["kind"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert kinds.count("start") == 1 and kinds.count("end") == 1


def test_soft_iou_loss_tracks_overlap_and_ignores_ignored_pixels():
    import torch.nn.functional as F
    from mininet.train.losses import segmentation_loss, soft_iou_loss
    y = torch.zeros(2, 8, 8, dtype=torch.long)
    y[:, 2:5, 2:5] = 1
    perfect = (F.one_hot(y, 2).permute(0, 3, 1, 2).float() - 0.5) * 40
    assert float(soft_iou_loss(perfect, y, 255)) < 0.05
    assert float(soft_iou_loss(-perfect, y, 255)) > 0.95
    # wrong predictions on ignored pixels change nothing
    y_ign = y.clone()
    y_ign[:, 6:, 6:] = 255
    bad = perfect.clone()
    bad[:, :, 6:, 6:] = bad[:, :, 6:, 6:].flip(1)
    assert abs(float(soft_iou_loss(bad, y_ign, 255)) - float(soft_iou_loss(perfect, y_ign, 255))) < 1e-6
    # weight 0 is the paper's weighted cross-entropy exactly; the IoU term has a gradient
    logits = torch.randn(2, 2, 8, 8, requires_grad=True)
    cw = torch.tensor([0.9, 1.3])
    assert torch.allclose(segmentation_loss(logits, y, cw, 255, 0.0), F.cross_entropy(logits, y, weight=cw, ignore_index=255))
    soft_iou_loss(logits, y, 255).backward()
    assert logits.grad is not None and float(logits.grad.abs().sum()) > 0
    assert float(segmentation_loss(logits, torch.full_like(y, 255), cw, 255, 1.0).detach()) == 0.0
