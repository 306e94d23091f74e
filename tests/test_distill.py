"""Distillation from PP-OCRv4: cached teacher targets, the loss, two-channel masks, a real run."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mininet.data.augment import AugmentConfig, augment
from mininet.data.datasets import MixtureDataset, UnlabelledFrames, WithTeacher, build_source
from mininet.data.icdar2015 import IGNORE_INDEX
from mininet.data.teacher import NO_TEACHER, TEACHER_SCALE, TeacherTargets
from mininet.train import load_config, train
from mininet.train.losses import distillation_loss

pytest.importorskip("rapidocr_onnxruntime", reason="the [eval] extra (rapidocr-onnxruntime) is not installed")


def sign(w: int = 384, h: int = 216, word: str = "EXIT", seed: int = 0) -> tuple[np.ndarray, list[int]]:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(60, 140, (h, w, 3), dtype=np.uint8), (0, 0), 3)
    x0, y0 = int(rng.integers(10, w - 200)), int(rng.integers(10, h - 80))
    img[y0:y0 + 60, x0:x0 + 180] = (230, 230, 230)
    cv2.putText(img, word, (x0 + 12, y0 + 45), cv2.FONT_HERSHEY_DUPLEX, 1.4, (20, 20, 20), 3, cv2.LINE_AA)
    return img, [x0, y0, x0 + 180, y0 + 60]


def icdar_signs(root: Path, n: int) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "gt").mkdir()
    for i in range(1, n + 1):
        img, (x0, y0, x1, y1) = sign(seed=i, word=["EXIT", "OPEN", "CAFE", "BANK"][i % 4])
        cv2.imwrite(str(root / "images" / f"img_{i}.png"), img)
        (root / "gt" / f"gt_img_{i}.txt").write_text(f"{x0},{y0},{x1},{y0},{x1},{y1},{x0},{y1},WORD\n")
    return root


def test_teacher_targets_mark_the_words_and_are_cached(tmp_path):
    img, (x0, y0, x1, y1) = sign()
    teacher = TeacherTargets(tmp_path / "cache", {"limit_side_len": 736}, threads=1)
    t = teacher.target(img)
    assert t.shape == img.shape[:2] and t.dtype == np.uint8 and t.max() <= TEACHER_SCALE
    assert t[y0:y1, x0:x1].mean() > 0.2 * TEACHER_SCALE and t[y1 + 20:, :].max() == 0
    files = list(teacher.dir.glob("*.png"))
    assert len(files) == 1
    # a second use reads the cache: a doctored cached file is what comes back
    doctored = np.full_like(t, 7)
    cv2.imwrite(str(files[0]), doctored)
    assert (teacher.target(img) == 7).all()
    # other settings, other folder: never a stale target
    assert TeacherTargets(tmp_path / "cache", {"limit_side_len": 960}).dir != teacher.dir


def test_distillation_loss_follows_the_teacher_and_ignores_pixels_without_one():
    cw = torch.tensor([1.0, 1.0])
    teacher = torch.full((1, 4, 4), NO_TEACHER, dtype=torch.uint8)
    logits = torch.randn(1, 2, 4, 4, requires_grad=True)
    assert float(distillation_loss(logits, teacher, cw).detach()) == 0.0
    teacher[0, :2] = TEACHER_SCALE          # text in the top half, no target in the bottom half
    loss = distillation_loss(logits, teacher, cw)
    loss.backward()
    assert logits.grad[0, :, 2:].abs().sum() == 0                      # untargeted pixels: no gradient
    assert (logits.grad[0, 1, :2] < 0).all() and (logits.grad[0, 0, :2] > 0).all()   # pushed towards text
    z = logits[0, 1, :2] - logits[0, 0, :2]
    ref = torch.nn.functional.binary_cross_entropy_with_logits(z, torch.ones_like(z))
    assert torch.allclose(loss, ref)
    with pytest.raises(ValueError, match="2 classes"):
        distillation_loss(torch.zeros(1, 3, 4, 4), teacher, torch.ones(3))


def test_augment_moves_labels_and_teacher_alike():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (128, 256, 3), dtype=np.uint8)
    labels = np.zeros((128, 256), np.uint8)
    labels[30:60, 40:200] = 1
    mask = np.dstack([labels, labels * 200])
    cfg = AugmentConfig(flip=1.0, shift=0.1, scale=0.1)
    out_img, out = augment(img, mask, (256, 128), np.random.default_rng(3), cfg)
    assert out.shape == (128, 256, 2)
    uncovered = out[..., 0] == IGNORE_INDEX
    assert uncovered.any() and (out[..., 1][uncovered] == IGNORE_INDEX).all()   # NO_TEACHER == IGNORE_INDEX
    assert ((out[..., 0] == 1) == (out[..., 1] == 200)).all()


def test_mixture_with_teacher_stacks_sources_with_and_without_one(tmp_path):
    icdar = icdar_signs(tmp_path / "icdar", 3)
    teacher = TeacherTargets(tmp_path / "cache", {}, threads=1)
    with_t = build_source({"kind": "icdar2015", "path": str(icdar), "teacher": True}, (256, 128), teacher)
    assert isinstance(with_t, WithTeacher) and with_t[0][1].shape[2] == 2
    plain = build_source({"kind": "icdar2015", "path": str(icdar)}, (256, 128))
    ds = MixtureDataset([with_t, plain], [1.0, 1.0], (256, 128), AugmentConfig(enabled=False), teacher=True)
    seen = set()
    for i in range(12):
        x, y, t = ds[i]
        assert x.shape == (3, 128, 256) and y.shape == t.shape == (128, 256) and t.dtype == torch.uint8
        seen.add("none" if bool((t == NO_TEACHER).all()) else "teacher")
    assert seen == {"none", "teacher"}
    with pytest.raises(ValueError, match="no \\[teacher\\] cache"):
        build_source({"kind": "icdar2015", "path": str(icdar), "teacher": True}, (256, 128), None)


def test_unlabelled_frames_are_all_ignore(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    cv2.imwrite(str(d / "a.jpg"), sign()[0])
    frames = UnlabelledFrames([{"kind": "images", "path": str(d)}])
    image, mask = frames[0]
    assert len(frames) == 1 and mask.shape == image.shape[:2] and (mask == IGNORE_INDEX).all()


def _recipe(tmp_path: Path, distill: float) -> Path:
    icdar = icdar_signs(tmp_path / "icdar", 4)
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(2):
        cv2.imwrite(str(photos / f"p{i}.jpg"), sign(seed=10 + i, word="SHOP")[0])
    cfg = tmp_path / "recipe.toml"
    cfg.write_text(f"""
name = "tiny-distill"
[model]
input_size = [128, 64]
[train]
iterations = 3
batch_size = 2
val_every = 3
checkpoint_every = 3
snapshot_every = 2
log_every = 1
num_workers = 0
threads = 1
class_weight_samples = 4
device = "cpu"
distill_weight = {distill}
[teacher]
cache = "{tmp_path / 'cache'}"
threads = 1
[data]
val = {{ kind = "icdar2015", path = "{icdar}", ids = "4" }}
[[data.train]]
kind = "icdar2015"
path = "{icdar}"
ids = "1-3"
teacher = true
[[data.train]]
kind = "frames"
teacher = true
sources = [{{ kind = "images", path = "{photos}" }}]
""")
    return cfg


@pytest.mark.slow
def test_a_distilled_run_caches_its_teacher_once(tmp_path, capsys):
    cfg = load_config(_recipe(tmp_path, 1.0))
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["stopped_at"] == 3
    # weights kept at every snapshot_every-th iteration, without the resume state
    from mininet.checkpoint import read_checkpoint
    snap = read_checkpoint(tmp_path / "run" / "iter2.pt")
    assert snap["iteration"] == 2 and "optimizer" not in snap and not (tmp_path / "run" / "iter3.pt").exists()
    cached = list((tmp_path / "cache").glob("*/*.png"))
    assert len(cached) == 5                                 # 3 labelled images + 2 unlabelled frames
    stamps = {p: p.stat().st_mtime_ns for p in cached}
    train(cfg, tmp_path / "again", progress=False)
    assert {p: p.stat().st_mtime_ns for p in cached} == stamps   # the teacher ran once
    logs = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in logs if r["kind"] == "train")


@pytest.mark.slow
def test_without_a_teacher_the_unlabelled_frames_are_left_out(tmp_path, capsys):
    cfg = load_config(_recipe(tmp_path, 0.0))
    train(cfg, tmp_path / "run", progress=False)
    assert "frames' sources are left out" in capsys.readouterr().err
    assert not (tmp_path / "cache").exists()                # no teacher ran
    bad = load_config(_recipe(tmp_path / "b", 1.0), ['teacher.cache=""'])
    with pytest.raises(ValueError, match="teacher cache"):
        train(bad, tmp_path / "b" / "run", progress=False)
