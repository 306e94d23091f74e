"""Keyframe text usefulness: the PP-OCRv4 reader, the per-frame word ground truth of the camera
sweeps, the word cache, and edge-replay --eval reading words and showing them per keyframe."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.evaluation.ocr import WordCache, keyframe_hits, text_metrics
from edge.evaluation.sweeps import icdar_sweep, read_ground_truth, recording_digest, write_recording

WORDS = ("HARBOUR", "MARKET", "STATION", "BAKERY")  # left, right, left, right


def _photo(seed: int = 0, size=(1920, 720)):
    """A wide textured photo with four large printed words (two at each end), and its ICDAR
    ground-truth lines."""
    rng = np.random.default_rng(seed)
    w, h = size
    base = cv2.resize(rng.integers(150, 230, (h // 16, w // 16), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.cvtColor(base, cv2.COLOR_GRAY2BGR)
    lines = []
    for k, word in enumerate(WORDS):
        x, y = 60 + (k % 2) * 1300, 200 + (k // 2) * 300
        (tw, th), _ = cv2.getTextSize(word, cv2.FONT_HERSHEY_DUPLEX, 2.2, 5)
        cv2.rectangle(img, (x - 12, y - th - 14), (x + tw + 12, y + 16), (250, 250, 250), -1)
        cv2.putText(img, word, (x, y), cv2.FONT_HERSHEY_DUPLEX, 2.2, (20, 20, 20), 5, cv2.LINE_AA)
        x0, y0, x1, y1 = x - 4, y - th - 6, x + tw + 4, y + 8
        lines.append(f"{x0},{y0},{x1},{y0},{x1},{y1},{x0},{y1},{word.title()}")
    lines.append(f"{w - 60},{h - 40},{w - 20},{h - 40},{w - 20},{h - 20},{w - 60},{h - 20},###")
    return img, lines


def _photo_folder(root: Path, n: int = 2) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "gt").mkdir()
    for i in range(1, n + 1):
        img, lines = _photo(i)
        cv2.imwrite(str(root / "images" / f"img_{i}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        (root / "gt" / f"gt_img_{i}.txt").write_text("\ufeff" + "\n".join(lines) + "\n", encoding="utf-8")
    return root


# -- the sweeps' ground truth ---------------------------------------------------------------------
def test_sweep_is_reproducible_and_its_ground_truth_follows_the_view(tmp_path):
    root = _photo_folder(tmp_path / "photos")
    frames, words_of = icdar_sweep(root, [1, 2], seed=3, frames_per_scene=30)
    again, words_again = icdar_sweep(root, [1, 2], seed=3, frames_per_scene=30)
    assert len(frames) == 60 and recording_digest(frames, words_of) == recording_digest(again, words_again)
    assert recording_digest(frames, words_of) != recording_digest(*icdar_sweep(root, [1, 2], seed=4, frames_per_scene=30))
    counts = [len(words_of[i]) for i in range(60)]
    assert all(set(words_of[i]) <= set(WORDS) for i in range(60))  # never the don't-care region
    assert max(counts) >= 2 and min(counts) < max(counts)  # words enter and leave the view
    # A word is present exactly where its whole quad is in view: the pan starts at the photo's left
    # edge, so the right-hand words are out of view in the first frame and in view by the last.
    assert {"HARBOUR", "STATION"} <= set(words_of[0]) and not {"MARKET", "BAKERY"} & set(words_of[0])
    assert {"MARKET", "BAKERY"} <= set(words_of[29]) and not {"HARBOUR", "STATION"} & set(words_of[29])
    out = write_recording(frames, words_of, tmp_path / "rec")
    assert read_ground_truth(out / "words.jsonl") == words_of
    assert json.loads((out / "recording.json").read_text())["sha256"] == recording_digest(frames, words_of)
    assert cv2.imread(str(out / "000007.png")).tobytes() == frames[7][2].tobytes()  # lossless
    (tmp_path / "bad.jsonl").write_text('{"frame": 0, "words": []}\n{"frame": "x"}\n')
    with pytest.raises(ValueError, match="bad.jsonl:2"):
        read_ground_truth(tmp_path / "bad.jsonl")


def test_hits_count_a_keyframe_without_words_as_zero_and_set_recall_counts_words_once():
    read = [["SALE"], [], ["SALE", "EXIT"]]
    present = [["SALE", "BIG"], [], ["SALE", "EXIT"]]
    assert keyframe_hits(read, None, present).tolist() == [1.0, 0.0, 2.0]
    m = text_metrics(read, None, wordlists=present)
    assert m["mean_recall"] == pytest.approx((0.5 + 1.0) / 2) and m["frames_with_words"] == 2
    assert m["hits_per_keyframe"] == pytest.approx(1.0)
    assert m["set_recall"] == pytest.approx(2 / 3)  # SALE and EXIT of SALE, BIG, EXIT


# -- the word cache --------------------------------------------------------------------------------
class _CountingReader:
    name = "fake"

    def __init__(self, tag="a"):
        self.settings = {"tag": tag}
        self.calls = 0

    def words(self, images):
        self.calls += len(images)
        return [[f"W{int(im.mean())}"] for im in images]


def test_word_cache_reads_a_frame_once_across_runs_and_survives_a_torn_line(tmp_path):
    path = tmp_path / "cache.jsonl"
    a, b = np.full((8, 8, 3), 10, np.uint8), np.full((8, 8, 3), 20, np.uint8)
    r = _CountingReader()
    assert WordCache(path, r).words([a, b]) == [["W10"], ["W20"]] and r.calls == 2
    with open(path, "a") as f:
        f.write('{"key": "trunc')  # a write torn by a crash
    r2 = _CountingReader()
    cache = WordCache(path, r2)
    assert cache.words([b, a, b]) == [["W20"], ["W10"], ["W20"]] and r2.calls == 0 and cache.hits == 3
    other = _CountingReader(tag="b")  # other settings: never an old entry
    assert WordCache(path, other).words([a]) == [["W10"]] and other.calls == 1


# -- PP-OCRv4 --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ppocr():
    pytest.importorskip("rapidocr_onnxruntime", reason="the [eval] extra (rapidocr-onnxruntime) is not installed")
    from edge.evaluation.ppocr import PPOCRReader

    return PPOCRReader(threads=2)


@pytest.mark.slow
def test_ppocr_reads_printed_words_on_a_whole_frame_the_same_in_any_batch(ppocr):
    img, _ = _photo(0)
    alone = ppocr.words([img])[0]
    assert set(WORDS) <= set(alone)
    blurred = cv2.filter2D(img, -1, np.full((1, 41), 1 / 41, np.float32))
    both = ppocr.words([blurred, img])
    assert both[1] == alone  # a frame reads the same whatever it is batched with
    assert len(set(WORDS) & set(both[0])) < len(WORDS)  # heavy motion blur costs words


@pytest.mark.slow
def test_ppocr_reader_agrees_with_the_wheels_own_pipeline(ppocr, shared_data):
    """The wheel's RapidOCR (a client this project did not write) on ICDAR test images: the
    batched reader reads the same lines, up to a character where padding differs."""
    from rapidocr_onnxruntime import RapidOCR

    wheel = RapidOCR(intra_op_num_threads=2)
    same = total = 0
    for n in (201, 203, 207):
        img = cv2.imread(str(shared_data / "icdar2015" / "images" / f"img_{n}.jpg"))
        ours = {line[0] for line in ppocr.read([img])[0]}
        theirs = {line[1] for line in (wheel(img)[0] or [])}
        same += len(ours & theirs)
        total += len(theirs)
    assert total >= 10 and same >= 0.85 * total


@pytest.mark.slow
def test_replay_eval_reads_ground_truth_words_and_shows_them_per_keyframe(tmp_path, ppocr):
    from edge.replay.cli import main

    root = _photo_folder(tmp_path / "photos", n=1)
    frames, words_of = icdar_sweep(root, [1], seed=5, frames_per_scene=30, view=(640, 360))
    rec = write_recording(frames, words_of, tmp_path / "rec")
    out = tmp_path / "out"
    rc = main([str(rec), "--out", str(out), "--mode", "quality", "--eval", "--reader", "ppocr",
               "--ground-truth", str(rec / "words.jsonl"), "--budgets", "100", "--query-every", "10",
               "--ocr-cache", str(tmp_path / "ocr.jsonl")])
    assert rc == 0
    ev = json.loads((out / "eval.json").read_text())
    assert ev["ocr"]["reader"]["name"] == "ppocr" and ev["ocr"]["wordlist"] == "per frame"
    kfs = [json.loads(x) for x in (out / "keyframes.jsonl").read_text().splitlines()]
    shown = [json.loads(x) for x in (out / "keyframes_words.jsonl").read_text().splitlines()]
    assert [s["keyframe"] for s in shown] == [k["frame"] for k in kfs]
    for s, k in zip(shown, kfs):
        assert s["selected"]["present"] == sorted(words_of[k["frame"]])
        assert set(s["selected"]["read_present"]) <= set(s["selected"]["present"])
    assert sum(len(s["selected"]["read_present"]) for s in shown) > 0
    assert "words read on base" in (out / "report.html").read_text()
    sheet = cv2.imread(str(out / "report" / "contact_sheet.jpg"))
    assert sheet is not None and sheet.shape[0] > 0
    (tmp_path / "bad.jsonl").write_text("not json\n")
    assert main([str(rec), "--out", str(tmp_path / "o2"), "--mode", "base", "--eval",
                 "--ground-truth", str(tmp_path / "bad.jsonl")]) == 2
