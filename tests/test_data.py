"""Data: synthetic scene text, ICDAR / COCO-Text / Cityscapes loaders, augmentation, class weights."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mininet.data.augment import AugmentConfig, augment
from mininet.data.cityscapes import Cityscapes
from mininet.data.cocotext import CocoText
from mininet.data.datasets import MixtureDataset, build_source, median_frequency_weights
from mininet.data.icdar2015 import IGNORE_INDEX, IcdarFolder
from mininet.data.synthtext import (Background, SynthTextConfig, SynthTextGenerator, find_fonts,
                                    load_backgrounds, load_vocabulary)



def textured_backgrounds(n=3, size=(400, 300)):
    rng = np.random.default_rng(1)
    out = []
    for _ in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8), (0, 0), 4)
        out.append(Background(img))
    return out


@pytest.fixture(scope="module")
def generator():
    return SynthTextGenerator(textured_backgrounds(), ["Hello", "EXIT", "Cafe 24", "Street"],
                              config=SynthTextConfig(size=(256, 128), words=(2, 4)), seed=3)


def test_synthetic_is_deterministic_per_seed_and_index(generator):
    a_img, a_mask = generator[11]
    b_img, b_mask = generator[11]
    assert np.array_equal(a_img, b_img) and np.array_equal(a_mask, b_mask)
    c_img, _ = generator[12]
    assert not np.array_equal(a_img, c_img)
    other = SynthTextGenerator(generator.backgrounds, generator.vocabulary, config=generator.cfg, seed=4)
    assert not np.array_equal(other[11][0], a_img)
    assert a_img.shape == (128, 256, 3) and a_img.dtype == np.uint8 and a_mask.shape == (128, 256)


def test_synthetic_masks_mark_where_text_was_drawn(generator):
    # the text pixels must differ from the background more than non-text pixels on average
    text_share = []
    for i in range(8):
        img, mask = generator[i]
        assert set(np.unique(mask)) <= {0, 1}
        text_share.append((mask == 1).mean())
    assert np.mean(text_share) > 0.005 and max(text_share) < 0.8


def test_glyph_mask_is_inside_box_mask():
    bgs = [Background(np.full((200, 400, 3), 120, np.uint8))]
    vocab = ["WORD", "Text"]
    cfg = dict(size=(256, 128), words=(1, 1), height=(20.0, 30.0), blur_prob=0, noise_prob=0, jpeg_prob=0,
               lighting_prob=0, shadow_prob=0, outline_prob=0)
    box = SynthTextGenerator(bgs, vocab, config=SynthTextConfig(mask="box", **cfg), seed=0)
    glyph = SynthTextGenerator(bgs, vocab, config=SynthTextConfig(mask="glyph", **cfg), seed=0)
    for i in range(4):
        img, bm = box[i]
        _, gm = glyph[i]
        assert np.array_equal(img, glyph[i][0])  # the mask mode changes nothing in the image
        if gm.any():
            inside = (bm[gm == 1] == 1).mean()
            assert inside > 0.95 and (gm == 1).sum() < (bm == 1).sum()
            # on a flat grey background, glyph pixels are exactly the ones that changed colour
            changed = np.abs(img.astype(int) - 120).max(2) > 15
            assert changed[gm == 1].mean() > 0.8


def test_words_taller_than_the_image_are_skipped_not_an_error():
    # heights up to 1.5x the output height: before the fix, _paste asked numpy for an empty range
    gen = SynthTextGenerator(textured_backgrounds(), ["Hello", "EXIT"],
                             config=SynthTextConfig(size=(256, 128), words=(2, 4), height=(40.0, 192.0)), seed=0)
    shares = []
    for i in range(24):
        img, mask = gen[i]
        assert img.shape == (128, 256, 3) and set(np.unique(mask)) <= {0, 1}
        shares.append((mask == 1).mean())
    assert max(shares) > 0.05  # the words that fit are still drawn


def test_matplotlib_fonts_alone_suffice():
    fonts = find_fonts(system=False)
    assert any("DejaVuSans" in f for f in fonts)
    assert not any("Sym" in Path(f).name or "cmex" in Path(f).name for f in fonts)
    g = SynthTextGenerator(textured_backgrounds(1), ["Pip"], fonts=fonts, config=SynthTextConfig(size=(128, 64)))
    assert g[0][1].shape == (64, 128)


def test_annotated_background_keeps_its_labels(tmp_path):
    from helpers import make_icdar_folder
    folder = make_icdar_folder(tmp_path / "d", n=2, size=(512, 256))
    bgs = load_backgrounds([{"kind": "icdar2015", "path": str(folder), "ids": "1-2"}])
    assert len(bgs) == 2 and (bgs[0].mask == 1).any() and (bgs[0].mask == IGNORE_INDEX).any()
    g = SynthTextGenerator(bgs, ["x"], config=SynthTextConfig(size=(512, 256), words=(0, 0),
                                                               crop_scale=(1.0, 1.0)))
    _, mask = g[0]
    assert (mask == IGNORE_INDEX).any() and (mask == 1).any()


def test_vocabulary_excludes_dont_care_and_other_ids(tmp_path):
    from helpers import make_icdar_folder
    folder = make_icdar_folder(tmp_path / "d", n=2)
    words = tmp_path / "w"
    words.mkdir()
    (words / "gt.txt").write_text('\ufeffword_1.png, "Genaxis Theatre"\nword_2.png, "[06]"\n', encoding="utf-8")
    vocab = load_vocabulary(words, folder, {1})
    assert vocab[:2] == ["Genaxis Theatre", "[06]"] and "###" not in vocab
    assert vocab.count("HELLO, WORLD") == 2  # image 1 only


def test_unknown_background_kind_is_an_error():
    with pytest.raises(ValueError, match="unknown background kind"):
        load_backgrounds([{"kind": "nope", "path": "."}])


def test_cocotext_legible_machine_printed_subset(tmp_path):
    imgs = tmp_path / "train2014"
    imgs.mkdir()
    for n in (1, 2, 3):
        cv2.imwrite(str(imgs / f"COCO_train2014_{n:012d}.jpg"), np.full((60, 80, 3), 100, np.uint8))
    ann = {
        "imgs": {str(n): {"id": n, "file_name": f"COCO_train2014_{n:012d}.jpg", "set": "train" if n < 3 else "val",
                          "width": 80, "height": 60} for n in (1, 2, 3)},
        "anns": {
            "10": {"image_id": 1, "bbox": [10, 10, 20, 10], "legibility": "legible", "class": "machine printed"},
            "11": {"image_id": 1, "bbox": [40, 30, 10, 10], "legibility": "illegible", "class": "machine printed"},
            "12": {"image_id": 2, "bbox": [5, 5, 10, 10], "legibility": "legible", "class": "handwritten"},
            "13": {"image_id": 3, "bbox": [5, 5, 10, 10], "legibility": "legible", "class": "machine printed"},
        },
        "imgToAnns": {"1": [10, 11], "2": [12], "3": [13]},
    }
    path = tmp_path / "cocotext.v2.json"
    path.write_text(json.dumps(ann))
    train = CocoText(path, imgs, "train")
    assert len(train) == 1  # image 2 has only handwriting, image 3 is in val
    img, mask = train[0]
    assert mask[15, 20] == 1 and mask[35, 45] == IGNORE_INDEX and mask[50, 5] == 0
    assert (mask == 1).sum() == pytest.approx(21 * 11, abs=25)
    assert len(CocoText(path, imgs, "val")) == 1
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        CocoText(path, imgs)


def test_cityscapes_maps_label_ids_to_train_ids(tmp_path):
    city = tmp_path / "leftImg8bit" / "train" / "aachen"
    gt = tmp_path / "gtFine" / "train" / "aachen"
    city.mkdir(parents=True)
    gt.mkdir(parents=True)
    cv2.imwrite(str(city / "aachen_000000_000019_leftImg8bit.png"), np.zeros((8, 16, 3), np.uint8))
    lab = np.array([[7, 8, 26, 0, 33, 23, 1, 24]] * 8, np.uint8)
    lab = np.hstack([lab, lab])
    cv2.imwrite(str(gt / "aachen_000000_000019_gtFine_labelIds.png"), lab)
    ds = Cityscapes(tmp_path, "train")
    _, mask = ds[0]
    assert mask[0, :8].tolist() == [0, 1, 13, IGNORE_INDEX, 18, 10, IGNORE_INDEX, 11]
    assert len(ds.class_names) == 19
    with pytest.raises(ValueError, match="not a Cityscapes folder"):
        Cityscapes(tmp_path, "val")


def test_augment_flip_shift_and_grayscale_keep_image_and_mask_aligned():
    img = np.zeros((64, 128, 3), np.uint8)
    img[:, :32] = (255, 0, 0)
    mask = np.zeros((64, 128), np.uint8)
    mask[:, :32] = 1
    cfg = AugmentConfig(flip=1.0, shift=0.0, scale=0.0, contrast_prob=0.0, grayscale=0.0)
    a, m = augment(img, mask, (128, 64), np.random.default_rng(0), cfg)
    assert m[:, -32:].all() and not m[:, :96].any() and (a[:, -1] == (255, 0, 0)).all()
    cfg = AugmentConfig(flip=0.0, shift=0.1, scale=0.1, contrast_prob=0.0, grayscale=1.0)
    ignored = 0
    for seed in range(5):
        a, m = augment(img, mask, (128, 64), np.random.default_rng(seed), cfg)
        assert (a[..., 0] == a[..., 1]).all() and (a[..., 1] == a[..., 2]).all()
        ignored += (m == IGNORE_INDEX).sum()
        text = m == 1
        assert (a[text][:, 0] > 20).mean() > 0.9  # labelled pixels are still the blue band
    assert ignored > 0  # uncovered borders are ignore, not background


def test_augment_contrast_stays_in_range():
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    cfg = AugmentConfig(flip=0, shift=0, scale=0, contrast=(0.9, 1.2), contrast_prob=1.0, grayscale=0)
    for s in range(10):
        a, _ = augment(img, np.zeros((64, 64), np.uint8), (64, 64), np.random.default_rng(s), cfg)
        ratio = np.std(a.astype(float)) / np.std(img.astype(float))
        assert 0.88 < ratio < 1.21
    with pytest.raises(ValueError, match="unknown augment"):
        AugmentConfig.from_dict({"rotate": 5})


def test_median_frequency_weights_with_power():
    a = np.zeros((10, 10), np.uint8)
    a[:2] = 1          # image 1: 20 % text
    b = np.zeros((10, 10), np.uint8)  # image 2: no text
    b[0, 0] = IGNORE_INDEX
    w = median_frequency_weights([a, b], 2, power=1.0)
    f_bg, f_text = 179 / 199, 20 / 100  # text frequency over images where text appears
    med = np.median([f_bg, f_text])
    assert w == pytest.approx([med / f_bg, med / f_text], rel=1e-5)
    assert median_frequency_weights([a, b], 2, power=0.5) == pytest.approx(np.sqrt(w), rel=1e-5)
    assert median_frequency_weights([a, b], 2, power=0.0).tolist() == [1.0, 1.0]


def test_mixture_is_deterministic_and_respects_weights(tmp_path, generator):
    from helpers import make_icdar_folder
    icdar = IcdarFolder(make_icdar_folder(tmp_path / "d", n=2))
    ds = MixtureDataset([icdar, generator], [1.0, 0.0], (128, 64), AugmentConfig(), seed=5, crop=(64, 64))
    x1, y1 = ds[3]
    x2, y2 = ds[3]
    assert x1.shape == (3, 64, 64) and y1.shape == (64, 64)
    assert bool((x1 == x2).all()) and bool((y1 == y2).all())
    assert float(x1.min()) >= -0.5 and float(x1.max()) <= 0.5
    # weight 0 for the generator: every sample must come from the ICDAR folder (grey 90 backgrounds)
    for i in range(6):
        img, _ = ds.sample(i)
        assert np.median(img) < 160
    with pytest.raises(ValueError, match="larger than the input size"):
        MixtureDataset([icdar], [1.0], (128, 64), AugmentConfig(), crop=(256, 64))
    with pytest.raises(ValueError, match="unknown data source"):
        build_source({"kind": "imagenet"})


def test_generator_on_shared_data(shared_data):
    from helpers import need_file

    words = need_file(shared_data / "icdar2015_words_train")
    g = SynthTextGenerator.from_paths(
        [{"kind": "images", "path": str(shared_data / "drone_aerial_brighton_beach" / "images_2000px")}],
        words_dir=words, words_limit=300,
        config=SynthTextConfig(size=(512, 256)))
    # words_limit keeps only the first 300 crops and transcriptions (validation images' words out)
    assert 250 < len(g.vocabulary) <= 300 and 100 < len(g.word_crops) <= 300
    masks = [g[i][1] for i in range(5)]
    assert sum(int((m == 1).sum()) for m in masks) > 0
