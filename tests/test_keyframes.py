"""edge.keyframes: base triggers, candidate window, quality and semantic scores, the streaming selector."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from edge.keyframes import (
    STAGES,
    KeyframeSelector,
    PoseTrigger,
    PoseTriggerConfig,
    SelectorConfig,
    VisualTrigger,
    VisualTriggerConfig,
    candidate_window,
    normalise_in_window,
    quality_raw,
    semantic_scores,
)
import edge.keyframes.new_content as new_content
from edge.keyframes.new_content import LIGHT_CHANGE
from edge.pose import Pose, quat_from_euler
from helpers import make_red_text_model, pan, texture


# -- window --------------------------------------------------------------------------------------
def test_window_is_half_the_gap_two_thirds_before():
    w = candidate_window(base=30, last_selected=6, max_window=30)
    assert (w.size, w.lo, w.hi) == (12, 22, 33)  # 8 before, base, 3 after
    assert len(w) == 12 and 30 in w
    capped = candidate_window(base=200, last_selected=0, max_window=30)
    assert len(capped) == 30 and capped.hi - 200 == 9
    first = candidate_window(base=0, last_selected=None, max_window=30)
    assert (first.lo, first.hi) == (0, 0)


def test_window_never_reaches_back_to_the_last_selection():
    # The base keyframe came before the previous selection (which was picked from its own "after").
    w = candidate_window(base=10, last_selected=12, max_window=30)
    assert w.lo == 13 and w.hi == 13
    w = candidate_window(base=20, last_selected=14, max_window=30)
    assert (w.lo, w.hi) == (18, 20)  # 2/3 of a half-gap never reaches back past the selection


# -- scores --------------------------------------------------------------------------------------
def test_quality_prefers_sharp_and_well_exposed_frames():
    sharp = texture(1)[:120, :160]
    blurred = cv2.GaussianBlur(sharp, (0, 0), 3)
    bl_sharp, br_sharp = quality_raw(sharp, sharpness="laplacian")  # eq. 2
    bl_blur, _ = quality_raw(blurred, sharpness="laplacian")
    assert bl_sharp > 5 * bl_blur
    assert quality_raw(sharp)[0] > 2 * quality_raw(blurred)[0]  # the default, relative
    over = np.clip(sharp.astype(int) + 120, 0, 255).astype(np.uint8)
    _, br_over = quality_raw(over)
    assert br_sharp > br_over
    q = normalise_in_window([bl_sharp, bl_blur], [br_sharp, br_sharp])
    assert q[0] == pytest.approx(1.0) and q[1] < 0.2


@pytest.mark.parametrize("brightness", ["eq3", "exposure"])
def test_both_brightness_scores_mark_down_over_and_under_exposure(brightness):
    frame = texture(1)[:120, :160]
    over = np.clip(frame.astype(int) + 120, 0, 255).astype(np.uint8)
    under = (frame * 0.25).astype(np.uint8)
    _, br = quality_raw(frame, brightness)
    assert br > quality_raw(over, brightness)[1] and br > quality_raw(under, brightness)[1]


def test_exposure_score_does_not_prefer_a_washed_out_frame():
    """eq. 3's mean (L − mid)² holds the frame's contrast too: a flat copy of the same, equally
    exposed view beats the crisp one. The exposure score ranks them alike and still marks down
    a darker copy."""
    rng = np.random.default_rng(3)
    crisp = np.where(rng.random((112, 112)) < 0.5, 60, 195).astype(np.uint8)  # mean L at mid, high contrast
    flat = ((crisp.astype(np.float32) - 127.5) * 0.3 + 127.5).astype(np.uint8)  # same mean, 30 % contrast
    dark = (crisp * 0.6).astype(np.uint8)
    eq3 = [quality_raw(f, "eq3")[1] for f in (crisp, flat)]
    assert eq3[1] > 2 * eq3[0]  # the paper's formula prefers the washed-out copy
    crisp_e, flat_e, dark_e = (quality_raw(f, "exposure")[1] for f in (crisp, flat, dark))
    assert flat_e == pytest.approx(crisp_e, rel=0.05)  # L is not linear in grey: means differ a little
    assert dark_e < 0.8 * crisp_e
    with pytest.raises(ValueError, match="brightness"):
        KeyframeSelector(SelectorConfig(mode="quality", brightness="contrast"), None)


def test_relative_sharpness_does_not_reward_more_detail_in_view_but_still_blur():
    """Eq. 2 grows with the detail in view: the same texture over a quarter of an empty frame
    scores well under half the full view (a car crossing an empty car park wins the window).
    The relative score divides by the gradient energy: it ranks the two alike, and still marks
    blur down."""
    tex = texture(1)[:120, :160]
    quarter = np.full_like(tex, 128)
    quarter[30:90, 40:120] = tex[30:90, 40:120]
    blurred = cv2.GaussianBlur(tex, (0, 0), 1.5)
    views = {"full": tex, "quarter": quarter, "blur": blurred}
    lap = {n: quality_raw(f, sharpness="laplacian")[0] for n, f in views.items()}
    rel = {n: quality_raw(f, sharpness="relative")[0] for n, f in views.items()}
    assert lap["quarter"] < 0.5 * lap["full"]
    assert rel["quarter"] > 0.8 * rel["full"]
    assert rel["blur"] < 0.8 * rel["full"] and lap["blur"] < 0.5 * lap["full"]
    assert quality_raw(np.full_like(tex, 90), sharpness="relative")[0] == 0.0  # no gradient at all
    with pytest.raises(ValueError, match="sharpness"):
        KeyframeSelector(SelectorConfig(mode="quality", sharpness="tenengrad"), None)


def test_semantic_score_penalises_text_on_the_border():
    masks = np.zeros((3, 64, 128), bool)
    masks[0, 20:40, 40:80] = True  # 800 px, inside
    masks[1, 0:30, 40:80] = True  # 1200 px, cut by the top edge
    masks[2, 30, 60] = True  # one stray pixel
    score, frac = semantic_scores(masks, border=0.05, min_fraction=0.001)
    assert score[0] == 800.0
    assert score[1] < score[0] / 2  # more text, but touching the border
    assert score[2] == 0.0 and frac[2] > 0


# -- triggers ------------------------------------------------------------------------------------
def _run_visual(frames, **cfg):
    trig = VisualTrigger(VisualTriggerConfig(**cfg))
    out = []
    for i, f in enumerate(frames):
        reason = trig.update(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
        if reason:
            out.append((i, reason))
            if reason not in ("first", "reinit", "new_map"):
                trig.reset_reference(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
    return out


def test_orb_slam2_rule_needs_tracking_to_drop_the_timer_alone_never_fires():
    """ORB-SLAM2's NeedNewKeyFrame: (c1a || c1b) && c2. A static, fully tracked view gets no
    keyframe after the first however long it lasts; a moving camera gets one whenever 10 % of
    the reference's points are gone."""
    tex = texture(2)
    assert _run_visual([pan(tex, 0)] * 60, max_frames=25) == [(0, "first")]
    moving = _run_visual([pan(tex, i, speed=4) for i in range(60)], max_frames=25)
    gaps = np.diff([i for i, _ in moving])
    assert all(r in ("first", "tracking") for _, r in moving)
    assert 2 <= gaps.min() and gaps.max() <= 12  # 10 % of the features leave every few frames


def test_timer_rule_is_the_fixed_rate_floor_and_keyframes_a_cut_at_once():
    tex, other = texture(2), texture(99)
    static = _run_visual([pan(tex, 0)] * 60, max_frames=25, rule="timer")
    assert static == [(0, "first"), (25, "max_frames"), (50, "max_frames")]
    cut = _run_visual([pan(tex, 0)] * 10 + [pan(other, 0)] * 10, max_frames=None, rule="timer")
    assert cut == [(0, "first"), (10, "reinit")]


def test_orb_slam2_rule_relocalises_without_a_keyframe_and_waits_max_frames():
    """Lost tracking (a blank frame) and back to the mapped view: relocalised against the last
    keyframe's ORB descriptors, no keyframe; with more than max_frames keyframes in the map none
    follows for max_frames frames. A cut to an unmapped view starts a new map (a keyframe)."""
    tex, other = texture(2), texture(99)
    blank = np.full_like(pan(tex, 0), 128)
    trig = VisualTrigger(VisualTriggerConfig(max_frames=25))
    reasons = [trig.update(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)) for f in [pan(tex, 0)] * 5 + [blank] + [pan(tex, 0)] * 5]
    assert reasons == ["first"] + [None] * 10
    assert trig.relocalisations == 1 and not trig.lost and trig.since_reloc == 4
    cut = _run_visual([pan(tex, 0)] * 10 + [pan(other, 0)] * 10, max_frames=25)
    assert cut == [(0, "first"), (11, "new_map")]  # initialised on frames 10 and 11
    frames = [pan(tex, i, speed=4) for i in range(40)] + [blank] + [pan(tex, 40 + i, speed=4) for i in range(30)]
    out = _run_visual(frames, max_frames=3)
    before = [i for i, _ in out if i < 40]
    after = [i for i, _ in out if i > 40]
    assert len(before) > 3 and after and all(r == "tracking" for i, r in out if i > 40)
    assert after[0] >= 41 + 3  # relocalised at 41; none in the max_frames frames after it


def test_visual_trigger_config_is_checked():
    with pytest.raises(ValueError, match="visual_rule must be one of orb-slam2, timer"):
        VisualTrigger(VisualTriggerConfig(rule="every-second"))
    with pytest.raises(ValueError, match="track_level"):
        VisualTrigger(VisualTriggerConfig(track_level=5))


def test_pose_trigger_translation_rotation_and_min_interval():
    trig = PoseTrigger(PoseTriggerConfig(t_min=1.0, r_min=0.2, min_interval_s=0.5))

    def pose(t, north, yaw):
        return Pose(t=t, ned=np.array([north, 0.0, 0.0]), q=quat_from_euler(0, 0, yaw))

    assert trig.update(0.0, None) is None
    assert trig.update(0.0, pose(0.0, 0.0, 0.0)) == "first_pose"
    trig.reset_reference(0.0, pose(0.0, 0.0, 0.0))
    assert trig.update(0.3, pose(0.3, 2.0, 0.0)) is None  # far enough, but too soon
    assert trig.update(0.6, pose(0.6, 0.5, 0.0)) is None
    assert trig.update(0.7, pose(0.7, 1.5, 0.0)) == "translation"
    trig.reset_reference(0.7, pose(0.7, 1.5, 0.0))
    assert trig.update(1.5, pose(1.5, 1.6, 0.3)) == "rotation"


# -- selector ------------------------------------------------------------------------------------
class Scripted:
    """A base trigger firing at given frames (stands in for a V-SLAM's decisions)."""

    tracked = None

    def __init__(self, frames):
        self.frames = set(frames)
        self.i = -1

    def update(self, gray, t, pose):
        self.i += 1
        return "scripted" if self.i in self.frames else None


def _scripted_video():
    """Frames 0–40: blurred texture; sharp at 18, 20, 22, 26; red "text" inside at 18, on the border at 26."""
    tex = texture(5)[:120, :240]
    blurred = cv2.GaussianBlur(tex, (0, 0), 4)
    frames = [blurred.copy() for _ in range(41)]
    for i in (18, 20, 22, 26):
        frames[i] = tex.copy()
    frames[18][40:80, 80:160] = (0, 0, 255)  # 40×80, fully visible
    frames[26][0:70, 60:200] = (0, 0, 255)  # larger, cut by the top edge
    return frames


@pytest.fixture()
def red_segmenter(tmp_path):
    from edge.segmenter import Segmenter

    return Segmenter(make_red_text_model(tmp_path / "red.onnx", width=128, height=64), intra_op_threads=1)


@pytest.mark.parametrize(
    "mode, expected",
    [("base", 24), ("quality", None), ("semantic", 26), ("full", 18)],
)
def test_modes_pick_what_the_paper_says(mode, expected, red_segmenter):
    records = []
    sel = KeyframeSelector(SelectorConfig(mode=mode), red_segmenter if mode != "base" else None,
                           on_frame=records.append, trigger=Scripted([0, 24]))
    out = []
    for i, f in enumerate(_scripted_video()):
        out += sel.push(f, i / 25.0)
    out += sel.finish()
    assert [k.base_frame for k in out] == [0, 24]
    kf = out[1]
    if mode != "base":
        assert kf.window == (16, 27)  # |24 − 0| / 2 = 12 frames: 8 before, 3 after
        assert kf.emitted_at == 27 and kf.latency_frames == 3
    if mode == "quality":
        scored = {r["index"]: r["sc_quality"] for r in records if r.get("window_of") == 24}
        assert kf.frame == max(scored, key=scored.get)
        assert kf.frame in (18, 20, 22, 26) and kf.sc_semantic is None
    else:
        assert kf.frame == expected
    if mode == "full":
        # Top ⌈12/3⌉ = 4 by quality are the four sharp frames; full visibility beats more pixels.
        assert kf.evaluated == 4 and kf.sc_semantic > 0 and kf.text_fraction > 0
        assert kf.to_dict()["window"] == [16, 27]


def test_no_text_anywhere_falls_back_to_best_quality(red_segmenter):
    frames = _scripted_video()
    frames[18] = frames[20].copy()
    frames[26] = frames[22].copy()
    records = []
    sel = KeyframeSelector(SelectorConfig(mode="full"), red_segmenter, on_frame=records.append,
                           trigger=Scripted([0, 24]))
    out = [k for i, f in enumerate(frames) for k in sel.push(f, i / 25.0)] + sel.finish()
    scored = {r["index"]: r["sc_quality"] for r in records if r.get("window_of") == 24}
    assert out[1].frame == max(scored, key=scored.get)
    assert out[1].sc_semantic == 0.0


def test_streaming_bounds_on_a_moving_camera(red_segmenter):
    tex = texture(7, w=1600)
    sel = KeyframeSelector(SelectorConfig(mode="full", fps=25, max_window=12), red_segmenter)
    out = []
    for i in range(300):
        frame = pan(tex, i, speed=2)
        if i % 37 == 0:
            frame = frame.copy()
            frame[40:70, 50:110] = (0, 0, 255)
        got = sel.push(frame, i / 25.0)
        assert len(sel._buffer) <= 12
        for k in got:
            assert k.emitted_at == i and k.latency_frames <= sel.latency_bound_frames == 3
        out += got
    out += sel.finish()
    frames = [k.frame for k in out]
    assert frames == sorted(set(frames))  # strictly increasing
    assert len(out) == sel.base_count > 10  # one selection per base keyframe
    for k in out:
        assert k.window[0] <= k.frame <= k.window[1]
        assert k.window[0] <= k.base_frame <= k.window[1] or k.window[0] > k.base_frame
    assert sel.model_calls == sum(1 for k in out if k.evaluated)
    assert any(k.sc_semantic and k.frame % 37 == 0 for k in out)  # text frames won where they competed
    cost = sel.cost_per_frame_ms()
    assert cost["total"] == pytest.approx(sum(cost[s] for s in STAGES))
    assert cost["base_trigger"] == pytest.approx(cost["resize"] + cost["trigger"])
    assert cost["selection"] == pytest.approx(cost["total"] - cost["base_trigger"])


def test_semantic_modes_need_a_model_and_bad_input_is_rejected():
    with pytest.raises(ValueError, match="needs a segmentation model"):
        KeyframeSelector(SelectorConfig(mode="full"))
    with pytest.raises(ValueError, match="mode must be"):
        KeyframeSelector(SelectorConfig(mode="best"))
    sel = KeyframeSelector(SelectorConfig(mode="base"))
    with pytest.raises(ValueError, match="expected an HxWx3 image"):
        sel.push(np.zeros((0, 0, 3), np.uint8), 0.0)
    # Grey frames are accepted (EuRoC's cameras are monochrome).
    assert [k.frame for k in sel.push(texture(3)[:120, :160, 0], 0.0)] == [0]


def test_pose_only_trigger_falls_back_to_vision_when_telemetry_is_lost():
    tex = texture(8)
    cfg = SelectorConfig(mode="base", trigger="pose", pose=PoseTriggerConfig(t_min=1.0, r_min=math.pi))
    sel = KeyframeSelector(cfg)
    out = []
    for i in range(80):
        pose = Pose(t=i / 25, ned=np.array([0.1 * i, 0.0, 0.0])) if i < 40 else None
        out += sel.push(pan(tex, i, speed=4), i / 25, pose)
    reasons = [(k.frame, k.base_reason) for k in out]
    assert reasons[0] == (0, "first_pose")
    assert [f for f, r in reasons if r == "translation"] == [11, 22, 33]  # every 1.1 m
    assert any(r.startswith("fallback_") and f >= 40 for f, r in reasons)


def test_keyframes_carry_the_cameras_frame_index_apart_from_the_selectors_count():
    """A camera that drops frames: frame counts what the selector was given, source_frame is the
    capture's own index, and the two drift apart."""
    tex = texture(8)
    sel = KeyframeSelector(SelectorConfig(mode="quality", fps=25))
    out = []
    for i in range(120):
        out += sel.push(pan(tex, i, speed=4), i / 25, None, source_frame=3 * i)  # two of three dropped
    out += sel.finish()
    assert len(out) >= 2
    assert all(k.source_frame == 3 * k.frame for k in out)
    assert out[-1].to_dict()["source_frame"] == 3 * out[-1].frame


def coarse_texture() -> np.ndarray:
    """A 900x160 BGR texture with coarse structure (what the 28x28 layout sees) under fine detail
    (what the blur score sees), for pans whose frames all show one view."""
    coarse = cv2.resize(np.random.default_rng(3).integers(0, 256, (10, 56), dtype=np.uint8), (900, 160),
                        interpolation=cv2.INTER_CUBIC)
    return cv2.cvtColor(cv2.addWeighted(coarse, 0.7, texture(3)[:, :, 0], 0.3, 0), cv2.COLOR_GRAY2BGR)


@pytest.mark.parametrize("new_content_only", [True, False])
def test_a_cut_is_not_answered_with_a_frame_from_before_it(new_content_only):
    # Scene A (sharp) until frame 19, a cut to scene B (softer) at 20, where the V-SLAM
    # re-initialises. Most of the window lies before the cut, where quality is higher.
    a = texture(1)[:120, :160]
    b = cv2.GaussianBlur(texture(2)[:120, :160], (0, 0), 1.5)
    frames = [a.copy() if i < 20 else b.copy() for i in range(40)]
    sel = KeyframeSelector(SelectorConfig(mode="quality", new_content_only=new_content_only),
                           trigger=Scripted([0, 20]))
    out = [k for i, f in enumerate(frames) for k in sel.push(f, i / 25.0)] + sel.finish()
    kf = out[1]
    assert kf.base_frame == 20 and kf.window == (14, 23)
    if new_content_only:
        assert 20 <= kf.frame <= 23  # scene B, which the base keyframe was made for
    else:
        assert kf.frame < 20  # the paper's window as written: a second copy of scene A


def test_new_content_test_ignores_exposure_and_blur():
    # A slow pan; the base keyframe (24) came out dark and blurred. The earlier, well-exposed frames
    # of the same view must still compete (and win on quality): layout, not quality, decides.
    tex = coarse_texture()
    frames = [pan(tex, i, speed=2) for i in range(40)]
    frames[24] = cv2.GaussianBlur(cv2.convertScaleAbs(frames[24], alpha=0.4), (0, 0), 2)
    records = []
    sel = KeyframeSelector(SelectorConfig(mode="quality"), trigger=Scripted([0, 24]), on_frame=records.append)
    out = [k for i, f in enumerate(frames) for k in sel.push(f, i / 25.0)] + sel.finish()
    kf = out[1]
    assert kf.window == (16, 27) and kf.frame != 24
    assert sorted(r["index"] for r in records if r.get("window_of") == 24) == list(range(16, 28))


@pytest.mark.parametrize("lit_after", [40, 22])
def test_a_light_switched_on_is_new_content_but_a_passing_bright_frame_is_not(lit_after):
    """The same view under one light until frame 19 and a brighter one from 20, where the V-SLAM
    keyframes (the shared text video's lightbox: grey level 118 -> 165). The frames under the old
    light are the better exposed and sharper ones, so quality alone answers the new view with a
    copy of the old one. While the new light stays on, frames from before 20 must not compete;
    when the view returns to the old light within the window (bright only 20-21: a passing
    exposure change, as far as the window can tell), the old-light frames win again."""
    # A slow pan over coarse structure, so the frames before 20 show the base keyframe's view.
    tex = coarse_texture()
    frames = [pan(tex, i, speed=2) for i in range(40)]
    for i in range(20, lit_after):
        frames[i] = cv2.GaussianBlur(cv2.convertScaleAbs(frames[i], alpha=1.0, beta=45), (0, 0), 1.0)
    assert cv2.mean(frames[20])[0] - cv2.mean(frames[19])[0] > 2 * LIGHT_CHANGE
    sel = KeyframeSelector(SelectorConfig(mode="quality"), trigger=Scripted([0, 20]))
    out = [k for i, f in enumerate(frames) for k in sel.push(f, i / 25.0)] + sel.finish()
    kf = out[1]
    assert kf.base_frame == 20 and kf.window == (14, 23)
    if lit_after == 40:
        assert 20 <= kf.frame <= 23  # the new light, which the base keyframe was made for
    else:
        assert kf.frame not in (20, 21)  # a frame under the steady light
    paper = KeyframeSelector(SelectorConfig(mode="quality", new_content_only=False), trigger=Scripted([0, 20]))
    assert ([k for i, f in enumerate(frames) for k in paper.push(f, i / 25.0)] + paper.finish())[1].frame < 20


def test_a_frame_caught_while_the_light_changes_does_not_compete(monkeypatch):
    """The shared text video's lightbox going off: lit until frame 19, one frame half-way (20),
    dark from 21, where the V-SLAM keyframes. The half-way frame is the sharpest and the best
    exposed of the window, yet it shows neither light (that frame of the video reads "B L AC K"):
    it must not be the keyframe. With the test off (an infinite threshold) it is."""
    tex = coarse_texture()
    frames = []
    for i in range(40):
        f = pan(tex, i, speed=1)
        if i < 20:
            f = cv2.convertScaleAbs(f, alpha=1.0, beta=60)
        elif i == 20:
            f = cv2.convertScaleAbs(f, alpha=0.85)
        else:
            f = cv2.GaussianBlur(cv2.convertScaleAbs(f, alpha=0.55), (0, 0), 1.2)
        frames.append(f)
    light = [cv2.mean(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))[0] for f in frames]
    assert light[19] - light[20] > 4 * new_content.TRANSIENT_LIGHT
    assert light[20] - light[21] > 4 * new_content.TRANSIENT_LIGHT

    def keyframe_for_the_dark():
        sel = KeyframeSelector(SelectorConfig(mode="quality"), trigger=Scripted([0, 21]))
        out = [k for i, f in enumerate(frames) for k in sel.push(f, i / 25.0)] + sel.finish()
        assert out[1].base_frame == 21 and out[1].window[0] <= 20 <= out[1].window[1]
        return out[1].frame

    assert 21 <= keyframe_for_the_dark() <= 24
    monkeypatch.setattr(new_content, "TRANSIENT_LIGHT", float("inf"))
    assert keyframe_for_the_dark() == 20


@pytest.mark.parametrize("case", ["ramp", "between_faults"])
def test_a_frame_between_other_lights_still_competes(case):
    """Frames the transient test must leave in, each the sharp frame of the window (22, after the
    base keyframe 21): on a pan or a slow exposure swing (``ramp``, 6 levels a frame) every frame
    lies between its neighbours but no light was switched across it; a well-exposed frame between
    an over- and an under-exposed one (``between_faults``) has no steady light on either side."""
    tex = coarse_texture()
    frames = []
    for i in range(40):
        if case == "ramp":
            f = cv2.convertScaleAbs(pan(tex, i, speed=1), alpha=0.5, beta=6 * min(max(i - 10, 0), 20))
        else:
            f = cv2.convertScaleAbs(pan(tex, i, speed=1), alpha={21: 1.8, 23: 0.45}.get(i, 1.0))
        frames.append(f if i == 22 else cv2.GaussianBlur(f, (0, 0), 1.5))
    light = [cv2.mean(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))[0] for f in frames]
    lo, hi = sorted((light[21], light[23]))
    assert lo + new_content.TRANSIENT_LIGHT < light[22] < hi - new_content.TRANSIENT_LIGHT
    if case == "ramp":
        assert hi - lo < new_content.LIGHT_CHANGE
    else:
        assert hi - lo > 4 * new_content.LIGHT_CHANGE
    sel = KeyframeSelector(SelectorConfig(mode="quality"), trigger=Scripted([0, 21]))
    out = [k for i, f in enumerate(frames) for k in sel.push(f, i / 25.0)] + sel.finish()
    assert out[1].base_frame == 21 and out[1].frame == 22
