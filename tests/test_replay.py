"""edge-replay end to end on small recordings, and the evaluation pieces (OCR metrics, ORB place recognition)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.evaluation.ocr import normalise_word, text_metrics
from edge.evaluation.place import OrbVocabulary, retrieval_accuracy
from edge.replay.cli import main
from edge.replay.source import open_recording
from helpers import make_red_text_model, pan, synthetic_flight, texture, write_tlog



def _write_euroc(root: Path, n: int = 60) -> Path:
    """An ASL/EuRoC-layout folder: mav0/cam0/data/<ns>.png + data.csv, 20 Hz, a red sign now and then."""
    data = root / "mav0" / "cam0" / "data"
    data.mkdir(parents=True)
    tex = texture(11, w=1400, h=200)
    rows = ["#timestamp [ns],filename"]
    t0 = 1_403_715_273_262_142_976
    for i in range(n):
        img = pan(tex, i, speed=5, w=200, h=150)
        if 20 <= i < 30:
            img = img.copy()
            img[50:100, 60:140] = (0, 0, 255)
        name = f"{t0 + i * 50_000_000}.png"
        cv2.imwrite(str(data / name), img)
        rows.append(f"{t0 + i * 50_000_000},{name}")
    (root / "mav0" / "cam0" / "data.csv").write_text("\n".join(rows) + "\n")
    return root


def test_euroc_folder_times_come_from_data_csv(tmp_path):
    root = _write_euroc(tmp_path / "seq", n=10)
    (root / "mav0" / "cam0" / "data" / "9999999999999999999.png").write_bytes(b"not a png")
    rec = open_recording(root)
    assert rec.kind == "images"
    frames = list(rec.frames())
    # The stray unreadable file has no stamp in data.csv, so stamps fall back to the index rate.
    assert len(frames) == 10 and rec.skipped == 1
    root2 = _write_euroc(tmp_path / "seq2", n=10)
    rec2 = open_recording(root2)
    times = [t for _, t, _ in rec2.frames()]
    assert rec2.fps == pytest.approx(20.0) and times[3] == pytest.approx(0.15)


def test_replay_writes_keyframes_jpegs_and_report(tmp_path):
    root = _write_euroc(tmp_path / "seq")
    model = make_red_text_model(tmp_path / "red.onnx")
    tlog = tmp_path / "flight.tlog"
    write_tlog(tlog, synthetic_flight())
    out = tmp_path / "out"
    rc = main([str(root), "--model", str(model), "--out", str(out), "--tlog", str(tlog), "--time-offset", "5",
               "--mode", "full", "--threads", "1"])
    assert rc == 0
    lines = [json.loads(x) for x in (out / "keyframes.jsonl").read_text().splitlines()]
    summary = json.loads((out / "summary.json").read_text())
    assert len(lines) == summary["selected_keyframes"] == summary["base_keyframes"] >= 3
    assert (summary["brightness"], summary["new_content_only"]) == ("exposure", True)  # the run's own settings
    for k in lines:
        for key in ("frame", "t", "mode", "base_frame", "sc_quality", "sc_semantic", "pose"):
            assert key in k
        assert k["mode"] == "full"
        img = cv2.imread(str(out / "keyframes" / f"{k['frame']:06d}.jpg"))
        assert img is not None and img.shape[:2] == (150, 200)
        # Poses are the synthetic flight's at video time + 5 s: north = 2 m/s × t.
        assert k["pose"]["ned"][0] == pytest.approx(2.0 * (k["t"] + 5.0), abs=0.15)
    assert lines[0]["t"] == 0.0 and all(a["frame"] < b["frame"] for a, b in zip(lines, lines[1:]))
    assert any(k["sc_semantic"] for k in lines if 20 <= k["frame"] < 30)
    for f in ("report/timeline.png", "report/contact_sheet.jpg", "report.html", "frames.jsonl"):
        assert (out / f).stat().st_size > 0
    assert cv2.imread(str(out / "report" / "timeline.png")) is not None
    assert "timeline.png" in (out / "report.html").read_text()


@pytest.mark.parametrize(
    "argv_extra, message",
    [
        (["--mode", "full"], "needs --model"),
        (["--mode", "base", "--tlog", "MISSING.tlog"], "telemetry log not found"),
        (["--mode", "base", "--trigger", "pose"], "needs --tlog"),
        (["--mode", "full", "--model", "CORRUPT"], "cannot load model"),
    ],
)
def test_bad_input_gives_one_line_error(tmp_path, capsys, argv_extra, message):
    root = _write_euroc(tmp_path / "seq", n=5)
    (tmp_path / "CORRUPT").write_bytes(b"\x08\x07garbage")
    argv = [str(root), "--out", str(tmp_path / "o")] + [
        str(tmp_path / a) if a in ("MISSING.tlog", "CORRUPT") else a for a in argv_extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert main([str(tmp_path / "nothing-here"), "--out", str(tmp_path / "o"), "--mode", "base"]) == 2


def test_keyframe_recall_per_frame():
    from edge.evaluation.ocr import keyframe_recall

    r = keyframe_recall([["BLACK", "LIVES"], [], ["MATTER", "XYZ"]], ["Black", "Lives", "Matter"])
    assert r.tolist() == pytest.approx([2 / 3, 0.0, 1 / 3])
    r = keyframe_recall([["EXIT"], ["EXIT"]], None, wordlists=[["exit"], []])
    assert r[0] == 1.0 and np.isnan(r[1])


def test_text_metrics():
    m = text_metrics([["BLACK", "LIVES", "MATTER"], ["BLACK", "LVES"], []], ["#Black", "Lives", "Matter"])
    assert m["mean_recall"] == pytest.approx((1 + 1 / 3 + 0) / 3)
    assert m["set_recall"] == 1.0 and m["frames_with_all"] == 1
    assert normalise_word("#BLACK,") == "BLACK"


def test_retrieval_accuracy_uses_the_bracketing_keyframes():
    db_frames = [0, 10, 20, 30]
    db = np.eye(4)
    queries = np.array([[0, 1, 0, 0], [0, 0, 0.5, 1.0], [1, 0, 0, 0.9]])
    acc = retrieval_accuracy([15, 5, 25], queries, db_frames, db, ks=(1, 2))
    # q15 → keyframe 10 (brackets it) ✓; q5 → 30, then 20 ✗; q25 → keyframe 0 ✗, 2nd best 30 ✓
    assert acc == {"top1": pytest.approx(1 / 3), "top2": pytest.approx(2 / 3)}


def test_paired_difference_interval_separates_a_real_gap_from_luck():
    from edge.evaluation.place import paired_difference
    rng = np.random.default_rng(1)
    base = rng.random(200) < 0.5
    same = paired_difference(base, base)
    assert same["delta"] == 0.0 and same["lo"] == 0.0 and same["hi"] == 0.0
    noisy = base.copy()
    flip = rng.choice(200, 6, replace=False)  # 3 % of queries change either way
    noisy[flip] = ~noisy[flip]
    d = paired_difference(noisy, base)
    assert d["lo"] < 0 < d["hi"]  # a few flips either way is not a difference
    assert d["p_worse"] > 0.025 and same["p_worse"] == 1.0
    worse = base & (rng.random(200) < 0.6)  # loses ~40 % of the hits
    d = paired_difference(worse, base)
    assert d["hi"] < 0 and d["lo"] <= d["delta"] <= d["hi"] and d["p_worse"] < 0.001


def test_paired_difference_by_window_counts_windows_not_queries():
    from edge.evaluation.place import paired_difference
    # 93 queries in 3 windows; one moved keyframe loses 8 queries, all in one window: by query
    # that reads as a certain loss, by window it is one observation of three.
    base = np.ones(93, bool)
    moved = base.copy()
    moved[70:78] = False
    windows = np.repeat([0, 1, 2], 31)
    by_query = paired_difference(moved, base)
    by_window = paired_difference(moved, base, groups=windows)
    assert by_query["hi"] < 0 and by_query["p_worse"] < 0.025
    assert by_window["delta"] == by_query["delta"] and by_window["groups"] == 3
    assert by_window["hi"] >= 0 and by_window["p_worse"] > 0.025
    # A loss spread over many windows stays a loss when resampled by window.
    rng = np.random.default_rng(3)
    base = rng.random(400) < 0.7
    worse = base & (rng.random(400) < 0.6)
    d = paired_difference(worse, base, groups=np.arange(400) // 8)
    assert d["groups"] == 50 and d["hi"] < 0 and d["p_worse"] < 0.001
    with pytest.raises(ValueError, match="group labels"):
        paired_difference(worse, base, groups=[0, 1])


def test_holm_counts_the_cells_of_a_table():
    from edge.evaluation.place import holm
    # one borderline cell among 30 is what luck gives; a clear loss survives the count
    assert holm([0.02] + [0.5] * 29) == [False] * 30
    assert holm([0.02]) == [True]
    assert holm([0.0001, 0.02] + [0.5] * 28) == [True] + [False] * 29
    # step-down: the second-smallest is tested against alpha / (m - 1)
    assert holm([0.004, 0.012, 0.9], alpha=0.025) == [True, True, False]
    assert holm([]) == []


def test_orb_vocabulary_recognises_places():
    places = [texture(s, w=400, h=300)[:, :400] for s in (21, 22, 23, 24)]
    vocab = OrbVocabulary(words=64, features=300, width=400).build(places)
    db = np.stack([vocab.transform(p) for p in places])
    # Queries: the same places, shifted and darker (a later pass over them).
    hits = 0
    for i, p in enumerate(places):
        q = np.roll(p, 12, axis=1)
        q = (q.astype(np.float32) * 0.8).astype(np.uint8)
        hits += int(np.argmax(db @ vocab.transform(q)) == i)
    assert hits == 4


def test_geometric_check_verifies_the_same_place_and_rejects_another():
    from edge.evaluation.place import GeometricCheck

    tex = texture(25, w=1400, h=300)
    other = texture(26, w=1400, h=300)
    frames = {0: pan(tex, 0, speed=8, w=400, h=300), 1: pan(tex, 3, speed=8, w=400, h=300),  # 24 px further
              2: pan(other, 0, speed=8, w=400, h=300), 3: np.full((300, 400, 3), 128, np.uint8)}
    frames[1] = (frames[1].astype(np.float32) * 0.7).astype(np.uint8)  # and darker
    extractor = OrbVocabulary(features=500, width=640)
    calls = []

    def features_of(i):
        calls.append(i)
        return extractor.features(frames[i])

    check = GeometricCheck(features_of)
    assert check.inliers(0, 1) >= 3 * check.min_inliers and check(1, 0)
    assert check.inliers(0, 2) < check.min_inliers and not check(0, 2)
    assert check.inliers(0, 3) == 0  # a blank frame has no features to match
    n = len(calls)
    assert check.inliers(1, 0) == check.inliers(0, 1) and len(calls) == n  # cached, either order


def test_verified_label_credits_a_keyframe_of_the_same_place_whenever_it_was_taken():
    from edge.evaluation.place import retrieval_hits

    db_frames = [0, 10, 20, 30]
    db = np.eye(4)
    queries = np.array([[0, 0, 0, 1.0], [0, 0.9, 0, 1.0]])
    seen = {(5, 30), (15, 10)}  # q5 was taken where keyframe 30 is (a revisit); q15 near keyframe 10
    asked = []

    def same_place(q, kf):
        asked.append((q, kf))
        return (q, kf) in seen

    hits = retrieval_hits([5, 15], queries, db_frames, db, ks=(1, 2), same_place=same_place)
    assert hits[1].tolist() == [True, False]  # q15's best match (30) fails the check, 10 is second
    assert hits[2].tolist() == [True, True]
    timed = retrieval_hits([5, 15], queries, db_frames, db, ks=(1, 2))
    assert timed[1].tolist() == [False, False]  # by time, neither best match brackets its query
    assert asked[0] == (5, 30) and (15, 10) in asked  # asked in rank order


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("tesseract") is None, reason="tesseract-ocr not installed")
def test_replay_eval_reads_words_at_equal_budgets(tmp_path, capsys):
    """A sign that is sharp in a few frames and blurred in the rest: quality selection reads it more."""
    data = tmp_path / "frames"
    data.mkdir()
    rng = np.random.default_rng(0)
    tex = texture(31, w=1400, h=240)
    for i in range(40):
        img = pan(tex, i, speed=3, w=320, h=240).copy()
        cv2.rectangle(img, (30, 70), (290, 170), (255, 255, 255), -1)
        cv2.putText(img, "HELLO", (45, 115), cv2.FONT_HERSHEY_SIMPLEX, 1.4, (0, 0, 0), 3)
        cv2.putText(img, "WORLD", (45, 160), cv2.FONT_HERSHEY_SIMPLEX, 1.4, (0, 0, 0), 3)
        if i % 4:  # three frames in four are motion-blurred
            k = np.zeros((1, 15), np.float32)
            k[0, :] = 1 / 15
            img = cv2.filter2D(img, -1, k)
        img = np.clip(img.astype(int) + rng.integers(-3, 4, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(data / f"{i:04d}.png"), img)
    out = tmp_path / "out"
    rc = main([str(data), "--out", str(out), "--mode", "quality", "--eval", "--words", "HELLO WORLD",
               "--budgets", "100,50", "--query-every", "10", "--fps", "10"])
    assert rc == 0
    ev = json.loads((out / "eval.json").read_text())
    assert ev["modes"] == ["base", "quality"]  # no model: the semantic modes are left out
    rows = {r["budget"]: r for r in ev["ocr"]["budgets"]}
    for b in (100, 50):
        assert len(ev["sets"][str(b)]["base"]) == len(ev["sets"][str(b)]["quality"])
    assert rows[50]["modes"]["quality"]["mean_recall"] > rows[50]["modes"]["base"]["mean_recall"]
    assert rows[50]["modes"]["quality"]["mean_recall"] >= rows[100]["modes"]["base"]["mean_recall"]
    assert {"top1", "top5"} <= set(ev["place"]["budgets"][0]["modes"]["quality"])
    # One phase at 100 %: the window-paired difference is the difference of the two mean recalls.
    d = rows[100]["vs_base"]["quality"]["mean_recall"]
    gap = rows[100]["modes"]["quality"]["mean_recall"] - rows[100]["modes"]["base"]["mean_recall"]
    assert d["delta"] == pytest.approx(gap) and d["lo"] <= d["delta"] <= d["hi"]
    html = (out / "report.html").read_text()
    assert "Evaluation" in html
    # the place difference to base is in the report too, with how many windows it resampled
    p = ev["place"]["budgets"][0]["vs_base"]["quality"]["top1"]
    assert "Place: top-1 difference to base" in html and p["groups"] >= 2
    assert f"<td>{p['delta']:+.3f} [{p['lo']:+.3f}, {p['hi']:+.3f}]" in html
    printed = capsys.readouterr().out
    assert f"quality {p['delta']:+.2f} [{p['lo']:+.2f}, {p['hi']:+.2f}]" in printed
    assert f"({p['groups']} windows)" in printed


def test_realtime_paces_frames_at_the_recording_rate(tmp_path):
    import time

    root = _write_euroc(tmp_path / "seq", n=6)  # 20 Hz: frames at 0, 50, ..., 250 ms
    rec = open_recording(root)
    start = time.monotonic()
    arrivals = [time.monotonic() - start for _ in rec.frames(realtime=True)]
    assert len(arrivals) == 6
    assert arrivals[-1] >= 0.25  # never early; the upper side depends on the machine, not asserted
    assert len(list(open_recording(root).frames(limit=3))) == 3


def test_budget_thinning_phases_cover_every_base_keyframe():
    from edge.evaluation.experiment import phases, thin

    base = list(range(100, 120))
    assert thin(base, 100) == base
    assert [phases(b, 5) for b in (100, 50, 20)] == [1, 2, 5]
    subsets = [thin(base, 20, ph) for ph in range(phases(20, 5))]
    assert all(len(s) == 4 for s in subsets)
    assert sorted(x for s in subsets for x in s) == base  # disjoint, together all of them
    assert thin(base, 50, 1) == base[1::2]


def test_text_metrics_with_one_word_list_per_scene():
    m = text_metrics([["CAFE", "XYZ"], ["SALE"], ["SALE", "BIG"]], None,
                     wordlists=[["CAFE", "COFFEE"], ["SALE", "BIG"], ["SALE", "BIG"]])
    assert m["mean_recall"] == pytest.approx((0.5 + 0.5 + 1.0) / 3)
    assert m["hits_per_keyframe"] == pytest.approx(4 / 3)
    assert m["set_recall"] == pytest.approx(3 / 4)  # CAFE, SALE, BIG of CAFE, COFFEE, SALE, BIG


@pytest.mark.slow
def test_folds_hold_every_frame_back_once_and_pool_the_queries():
    from edge.evaluation.experiment import evaluate_recording
    from edge.keyframes import SelectorConfig, VisualTriggerConfig

    tex = texture(41, w=2400, h=200)
    frames = [(i, i / 10.0, pan(tex, i, speed=6, w=200, h=150), None) for i in range(80)]
    cfg = SelectorConfig(mode="quality", fps=10, max_window=12, visual=VisualTriggerConfig(max_frames=None))
    kw = dict(modes=("base", "quality"), budgets=(100, 50), query_every=4, ocr=False, log=lambda m: None)
    one = evaluate_recording(frames, cfg, None, folds=1, **kw)
    every = evaluate_recording(frames, cfg, None, folds=4, **kw)
    assert one["place"]["queries"] == 20 and one["folds"] == 1
    assert every["place"]["queries"] == 80 and every["folds"] == 4  # each frame a query exactly once
    assert len(every["base_count_folds"]) == 4
    # Fold 0 is the single-fold protocol: same held-back frames, same keyframes.
    assert every["sets"] == one["sets"]
    assert every["place_verified"]["queries"] == 80 and every["place_verified"]["label"] == "verified"
    # Every query of a slow pan overlaps its neighbouring keyframes: the check passes them.
    assert every["place_verified"]["budgets"][0]["modes"]["base"]["top5"] >= 0.9
    for row in every["place"]["budgets"] + every["place_verified"]["budgets"]:
        d = row["vs_base"]["quality"]["top1"]
        assert d["lo"] <= d["delta"] <= d["hi"] and 0.0 <= row["modes"]["base"]["top1"] <= 1.0
        # resampled by the base windows of each fold that hold a query: the keyframes here are
        # about as dense as the queries, so nearly every query has a window of its own
        assert 60 <= d["groups"] <= min(every["place"]["queries"], sum(every["base_count_folds"]) + 4)
        assert row["vs_base"]["quality"]["top1_queries"]["delta"] == d["delta"]
    assert evaluate_recording(frames, cfg, None, folds=99, **kw)["folds"] == 4  # capped at query_every


def test_random_control_draws_one_frame_from_each_quality_window():
    from edge.evaluation.experiment import run_budgets
    from edge.keyframes import SelectorConfig, VisualTriggerConfig

    tex = texture(43, w=2400, h=200)
    stream = [(i / 10.0, pan(tex, i, speed=6, w=200, h=150), None) for i in range(80)]
    cfg = SelectorConfig(mode="quality", fps=10, max_window=12, visual=VisualTriggerConfig(max_frames=None))
    got = run_budgets(stream, cfg, None, ["base", "quality", "random"], [100, 50], log=lambda m: None)
    for b in (100, 50):
        for sets in got[b]:
            assert list(sets) == ["base", "quality", "random"]
            assert len(sets["random"]) == len(sets["base"]) == len(sets["quality"])
            # each random pick lies in the window of its base keyframe, as quality's pick does
            for base, r, q in zip(sets["base"], sets["random"], sets["quality"]):
                assert abs(r - base) <= 12 and abs(q - base) <= 12
    assert any(s["random"] != s["quality"] for b in (100, 50) for s in got[b])
    with pytest.raises(ValueError, match="add mode quality"):
        run_budgets(stream, cfg, None, ["base", "random"], [100], log=lambda m: None)


def test_replay_rule_orb_slam2_keyframes_a_static_view_once_and_timer_every_second(tmp_path):
    data = tmp_path / "static"
    data.mkdir()
    frame = pan(texture(13, w=400, h=200), 0, w=200, h=150)
    for i in range(35):
        cv2.imwrite(str(data / f"{i:04d}.png"), frame)
    got = {}
    for rule in ("orb-slam2", "timer"):
        out = tmp_path / rule
        assert main([str(data), "--out", str(out), "--mode", "base", "--fps", "10", "--rule", rule]) == 0
        got[rule] = [json.loads(x) for x in (out / "keyframes.jsonl").read_text().splitlines()]
        assert json.loads((out / "summary.json").read_text())["visual_rule"] == rule
    assert [(k["frame"], k["base_reason"]) for k in got["orb-slam2"]] == [(0, "first")]
    assert [(k["frame"], k["base_reason"]) for k in got["timer"]] == [
        (0, "first"), (10, "max_frames"), (20, "max_frames"), (30, "max_frames")]
