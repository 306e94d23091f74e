"""The replay report: score timeline PNG, base-vs-selected contact sheet, and an HTML page tying them.

Drawn with OpenCV only (the drone has no matplotlib), so the same report can be made on board.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import cv2
import numpy as np

__all__ = ["draw_timeline", "contact_sheet", "write_html", "CPU_TARGET_MS_PER_FRAME"]

# The selection's CPU budget per frame beside V-SLAM on the drone (docs/keyframes.md, "Cost").
CPU_TARGET_MS_PER_FRAME = 3.0
# summary["stage_cpu_ms_per_frame"] keys that are sums of the others, not stages of their own
_STAGE_SUMS = ("total", "base_trigger", "selection")

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_COLOURS = {  # BGR
    "text": (0, 0, 230),
    "blur": (200, 120, 0),
    "brightness": (0, 160, 0),
    "sc_quality": (160, 0, 160),
    "sc_semantic": (0, 0, 230),
    "base": (110, 110, 110),
    "selected": (0, 140, 255),
}


def _nice_step(span: float, n: int = 8) -> float:
    raw = max(span, 1e-9) / n
    mag = 10 ** int(np.floor(np.log10(raw)))
    return next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)


def draw_timeline(frames: list[dict], keyframes: list[dict], path: Path, width: int = 1600) -> None:
    """Per frame against time (s): sc_BL and sc_BR, each over its own maximum (left scale, 0-1),
    the window's sc_quality (left scale) and the text share of each scored frame in % of the frame
    (right scale, the unit the daemon prints); base keyframes as grey ticks (bottom) and selected
    keyframes as orange (top)."""
    height, left, right, top, bottom = 440, 70, 70, 40, 90
    img = np.full((height, width, 3), 255, np.uint8)
    per = sorted((f for f in frames if "blur" in f), key=lambda f: f["index"])  # window records come later
    t_of = {f["index"]: f["t"] for f in frames if "t" in f}
    t_end = max(t_of.values(), default=0.0) or 1.0
    dt = t_end / max(1, max(t_of, default=1))
    plot_w, plot_h = width - left - right, height - top - bottom

    def x_of_t(t):
        return int(left + plot_w * t / t_end)

    def x_of(i):
        return x_of_t(t_of.get(i, i * dt))

    def y_of(v):
        return int(top + plot_h * (1 - max(0.0, min(1.0, v))))

    def text(s, at, colour=(0, 0, 0), scale=0.45):
        cv2.putText(img, s, at, _FONT, scale, colour, 1, cv2.LINE_AA)

    cv2.rectangle(img, (left, top), (left + plot_w, top + plot_h), (0, 0, 0), 1)
    texts = [100 * f["text_fraction"] for f in frames if f.get("text_fraction") is not None]
    t_max = max(texts, default=0.0)
    pct_top = _nice_step(t_max, 4) * 4 if t_max > 0 else 1.0
    for v in (0.0, 0.25, 0.5, 0.75, 1.0):  # left scale: fraction of max; right scale: text %
        y = y_of(v)
        if 0 < v < 1:
            cv2.line(img, (left, y), (left + plot_w, y), (230, 230, 230), 1)
        text(f"{v:.2f}", (left - 42, y + 5))
        text(f"{v * pct_top:g} %", (left + plot_w + 6, y + 5), _COLOURS["text"])
    step = _nice_step(t_end)
    t = 0.0
    while t <= t_end + 1e-9:  # time axis in seconds
        x = x_of_t(t)
        cv2.line(img, (x, top + plot_h), (x, top + plot_h + 5), (0, 0, 0), 1)
        text(f"{t:g}", (x - 8, top + plot_h + 32))
        t += step
    text("time (s)", (left + plot_w // 2 - 30, top + plot_h + 50))
    text("score / its max", (4, top - 12))
    text("text % of frame", (left + plot_w - 60, top - 12), _COLOURS["text"])
    for key in ("blur", "brightness"):
        vals = np.array([f[key] for f in per], float)
        if vals.size and vals.max() > 0:
            vals = vals / vals.max()
            pts = np.array([[x_of(f["index"]), y_of(v)] for f, v in zip(per, vals)], np.int32)
            cv2.polylines(img, [pts], False, _COLOURS[key], 1, cv2.LINE_AA)
    for f in (f for f in frames if "sc_quality" in f):
        cv2.circle(img, (x_of(f["index"]), y_of(f["sc_quality"])), 2, _COLOURS["sc_quality"], -1)
    for f in frames:
        if f.get("text_fraction") is not None:
            cv2.drawMarker(img, (x_of(f["index"]), y_of(100 * f["text_fraction"] / pct_top)), _COLOURS["text"],
                           cv2.MARKER_TRIANGLE_UP, 7, 1)
    for k in keyframes:
        xb = x_of(k["base_frame"])
        cv2.line(img, (xb, top + plot_h), (xb, top + plot_h + 14), _COLOURS["base"], 2)
        xs = x_of(k["frame"])
        cv2.line(img, (xs, top - 8), (xs, top), _COLOURS["selected"], 2)
        cv2.line(img, (xs, top), (xs, top + plot_h), (200, 225, 255), 1)
    legend = [("sharpness sc_BL / max", "blur"), ("brightness sc_BR / max", "brightness"),
              ("sc_quality (window)", "sc_quality"), ("text % (right scale)", "text"),
              ("base keyframe (bottom)", "base"), ("selected keyframe (top)", "selected")]
    x = left
    for label, key in legend:
        cv2.rectangle(img, (x, height - 22), (x + 14, height - 10), _COLOURS[key], -1)
        text(label, (x + 20, height - 11))
        x += 30 + 9 * len(label)
    _write_image(path, img)


def _thumb(img: np.ndarray, width: int) -> np.ndarray:
    h = int(round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)


def _word_lines(side: dict, width: int, scale: float = 0.4) -> list[tuple[str, tuple[int, int, int]]]:
    """The words one frame read, wrapped to ``width`` px: first the present words it read (green),
    then those it missed (red, struck as "-WORD"), then other words read (grey)."""
    present, got = side["present"], set(side["read_present"])
    tokens = [(w, (0, 140, 0)) for w in present if w in got] + [("-" + w, (0, 0, 200)) for w in present if w not in got]
    tokens += [(w, (120, 120, 120)) for w in side["read"] if w not in set(present) and len(w) >= 2]
    head = f"read {len(got)}/{len(present)}" if present else f"read {len(side['read'])}"
    lines, cur, cur_w = [[(head + ":", (0, 0, 0))]], None, 0
    cur, cur_w = lines[0], cv2.getTextSize(head + ": ", _FONT, scale, 1)[0][0]
    for text, colour in tokens:
        tw = cv2.getTextSize(text + " ", _FONT, scale, 1)[0][0]
        if cur_w + tw > width and cur:
            cur, cur_w = [], 0
            lines.append(cur)
        cur.append((text, colour))
        cur_w += tw
    return lines[:4]  # at most four lines; the full lists are in keyframes_words.jsonl


def _draw_words(cell: np.ndarray, lines, x0: int, y0: int, scale: float = 0.4, step: int = 14) -> None:
    for r, line in enumerate(lines):
        x = x0
        for text, colour in line:
            cv2.putText(cell, text, (x, y0 + r * step), _FONT, scale, colour, 1, cv2.LINE_AA)
            x += cv2.getTextSize(text + " ", _FONT, scale, 1)[0][0]


def contact_sheet(pairs: list[tuple[dict, np.ndarray | None, np.ndarray]], path: Path, thumb_w: int = 240,
                  columns: int = 2, words: list[dict] | None = None) -> None:
    """One cell per keyframe: base frame (left) next to the selected frame (right), labelled; with
    ``words`` (per keyframe ``{"base": side, "selected": side}``, see edge-replay's
    ``keyframes_words.jsonl``) the words each of the two frames read are written under it."""
    if not pairs:
        return
    cells = []
    for n, (rec, base_img, sel_img) in enumerate(pairs):
        sel = _thumb(sel_img, thumb_w)
        if base_img is not None:
            base = _thumb(base_img, thumb_w)
        else:  # say why the cell is empty rather than leave a grey box
            base = np.full_like(sel, 235)
            for r, line in enumerate(("base frame not among", "the window's candidates,", "so not kept in memory")):
                cv2.putText(base, line, (8, 24 + 18 * r), _FONT, 0.45, (90, 90, 90), 1, cv2.LINE_AA)
        texts = None
        if words is not None and n < len(words):
            texts = (_word_lines(words[n]["base"], thumb_w), _word_lines(words[n]["selected"], thumb_w))
        extra = 0 if texts is None else 6 + 14 * max(len(texts[0]), len(texts[1]))
        cell = np.full((sel.shape[0] + 22 + extra, 2 * thumb_w + 6, 3), 255, np.uint8)
        cell[22 : 22 + base.shape[0], :thumb_w] = base
        cell[22 : 22 + sel.shape[0], thumb_w + 6 :] = sel
        same = rec["frame"] == rec["base_frame"]
        cv2.putText(cell, f"base {rec['base_frame']}", (2, 15), _FONT, 0.45, (80, 80, 80), 1, cv2.LINE_AA)
        label = f"selected {rec['frame']}" + (" (= base)" if same else "")
        if rec.get("sc_semantic"):
            label += f"  sem {rec['sc_semantic']:.0f}"
        cv2.putText(cell, label, (thumb_w + 8, 15), _FONT, 0.45, (0, 100, 230), 1, cv2.LINE_AA)
        if texts is not None:
            y0 = 22 + sel.shape[0] + 14
            _draw_words(cell, texts[0], 2, y0)
            _draw_words(cell, texts[1], thumb_w + 8, y0)
        cells.append(cell)
    h = max(c.shape[0] for c in cells)
    w = cells[0].shape[1]
    rows = (len(cells) + columns - 1) // columns
    sheet = np.full((rows * (h + 8), columns * (w + 12), 3), 255, np.uint8)
    for i, c in enumerate(cells):
        r, col = divmod(i, columns)
        sheet[r * (h + 8): r * (h + 8) + c.shape[0], col * (w + 12): col * (w + 12) + w] = c
    _write_image(path, sheet, quality=85)


def _write_image(path: Path, img: np.ndarray, quality: int = 90) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(path.suffix, img, params)
    if not ok:
        raise OSError(f"cannot encode {path.name}")
    path.write_bytes(buf.tobytes())


def _words_cell(side: dict | None) -> str:
    if side is None:
        return "<td></td>"
    esc = html.escape
    got = set(side["read_present"])
    parts = [f"<b style='color:#080'>{esc(w)}</b>" for w in side["present"] if w in got]
    parts += [f"<s style='color:#c00'>{esc(w)}</s>" for w in side["present"] if w not in got]
    parts += [f"<span style='color:#777'>{esc(w)}</span>" for w in side["read"] if w not in set(side["present"])]
    head = f"{len(got)}/{len(side['present'])}: " if side["present"] else ""
    return f"<td>{head}{' '.join(parts)}</td>"


def _summary_card(s: dict) -> str:
    """Frames, keyframes, how many changed from the base, CPU per frame against the target, and
    a bar of the CPU per stage."""
    esc = html.escape
    cpu = s.get("cpu_ms_per_frame", 0.0)
    ok = cpu <= CPU_TARGET_MS_PER_FRAME
    stages = {k: v for k, v in (s.get("stage_cpu_ms_per_frame") or {}).items() if k not in _STAGE_SUMS and v > 0}
    total = sum(stages.values()) or 1.0
    palette = ("#4c6ef5", "#e8590c", "#2f9e44", "#ae3ec9", "#f08c00", "#1098ad", "#c2255c", "#5c940d", "#868e96")
    bar = "".join(f'<span class="seg" title="{esc(k)}: {v:.2f} ms" data-stage="{esc(k)}" '
                  f'style="width:{100 * v / total:.2f}%;background:{palette[i % len(palette)]}"></span>'
                  for i, (k, v) in enumerate(stages.items()))
    legend = " · ".join(f'<span style="color:{palette[i % len(palette)]}">■</span> {esc(k)} {v:.2f} ms'
                        for i, (k, v) in enumerate(stages.items()))
    duration = s["frames"] / s["fps"] if s.get("fps") else 0.0
    model = s.get("model") or {}
    return f"""<div class="card" id="summary">
<div class="kv"><b>{s['frames']}</b> frames ({duration:.1f} s at {s['fps']:g} fps)</div>
<div class="kv"><b>{s['base_keyframes']}</b> base keyframes ({esc(s['visual_rule'])} rule, {esc(s['trigger'])} trigger),
<b>{s['selected_keyframes']}</b> selected in mode <b>{esc(s['mode'])}</b>,
<b>{s['selected_differs_from_base']}</b> changed vs base</div>
<div class="kv">CPU per frame: <b class="{'ok' if ok else 'over'}">{cpu:.2f} ms</b> against the
{CPU_TARGET_MS_PER_FRAME:g} ms target ({'within' if ok else 'over'}; decode included, wall
{s.get('wall_ms_per_frame', 0):.2f} ms per frame)</div>
<div class="kv">model: {esc(str(model.get('path', 'none')))} {esc(str(model.get('precision', '')))}
{'x'.join(map(str, model.get('input_size', []))) if model else ''}; {s.get('model_frames', 0)} frames through it;
poses on {s.get('frames_with_pose', 0)} keyframes</div>
<div class="stagebar">{bar}</div><div class="legend">CPU per frame by stage (ms): {legend}</div>
</div>"""


def write_html(path: Path, summary: dict, keyframes: list[dict], evaluation: dict | None,
               words: list[dict] | None = None) -> None:
    esc = html.escape
    by_kf = {w["keyframe"]: w for w in words or []}
    rows = "\n".join(
        "<tr>" + "".join(
            f"<td>{esc(str(v))}</td>" for v in (
                k["frame"], f"{k['t']:.2f}", k["base_frame"], k["base_reason"], k["window"],
                "" if k["sc_quality"] is None else f"{k['sc_quality']:.3f}",
                "" if k.get("text_fraction") is None else f"{100 * k['text_fraction']:.2f} %",
                "" if not k.get("pose") else ", ".join(f"{x:.2f}" for x in k["pose"].get("ned", [])),
            )
        ) + (_words_cell(by_kf.get(k["frame"], {}).get("base")) + _words_cell(by_kf.get(k["frame"], {}).get("selected"))
             if words is not None else "")
        + f"<td><img src='keyframes/{k['frame']:06d}.jpg' width='160'></td></tr>"
        for k in keyframes
    )
    word_heads = ("<th>words read on base (green: present and read, red: present, missed)</th>"
                  "<th>words read on selected</th>") if words is not None else ""
    ev = ""
    if evaluation:
        ev = "<h2>Evaluation</h2>" + _eval_tables(evaluation) + \
             f"<details><summary>raw</summary><pre>{esc(json.dumps(evaluation, indent=1))}</pre></details>"
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>edge-replay: {esc(summary['source'])}</title>
<style>body{{font-family:sans-serif;margin:1.5em}} td,th{{border:1px solid #ccc;padding:2px 6px;font-size:13px}}
table{{border-collapse:collapse}} .card{{border:1px solid #dee2e6;border-radius:6px;padding:10px 14px;max-width:900px}}
.kv{{margin:3px 0}} .ok{{color:#2b8a3e}} .over{{color:#c92a2a}}
.stagebar{{display:flex;height:18px;border:1px solid #ced4da;margin-top:8px}} .seg{{display:block;height:100%}}
.legend{{font-size:12px;color:#495057}}</style></head><body>
<h1>Keyframes of {esc(Path(summary['source']).name)}</h1>
{_summary_card(summary)}
<details><summary>summary.json</summary><pre>{esc(json.dumps(summary, indent=1))}</pre></details>
<h2>Score timeline</h2><img src="report/timeline.png" style="max-width:100%">
<h2>Base (left) vs selected (right){" and the words each read" if words is not None else ""}</h2>
<img src="report/contact_sheet.jpg" style="max-width:100%">
{ev}
<h2>Keyframes</h2><table><tr><th>frame</th><th>t (s)</th><th>base</th><th>trigger</th><th>window</th>
<th>sc_quality (0-1)</th><th>text % of frame</th><th>pose NED (m)</th>{word_heads}<th>image</th></tr>
{rows}</table></body></html>
"""
    path.write_text(page)


def _difference_cell(d: dict | None) -> str:
    """One table cell: a difference to base with its 95 % interval, marked where it excludes 0."""
    if d is None:
        return "<td></td>"
    tag = " (worse)" if d["hi"] < 0 else " (better)" if d["lo"] > 0 else ""
    return f"<td>{d['delta']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]{tag}</td>"


def _eval_tables(ev: dict) -> str:
    out = []
    if "ocr" in ev:
        ocr = ev["ocr"]
        reader = ocr.get("reader", {}).get("name", "tesseract")
        head = "<tr><th>budget</th><th>keyframes</th>" + "".join(f"<th>{m}</th>" for m in ocr["modes"]) + "</tr>"
        for metric, label in (("mean_recall", f"mean per-keyframe recall of the words present, read by {reader}"),
                              ("hits_per_keyframe", "words present and read, per keyframe"),
                              ("set_recall", "recall over the set (distinct words)"),
                              ("words_per_keyframe", "dictionary-free words read per keyframe")):
            body = "".join(
                f"<tr><td>{b['budget']}%</td><td>{b['count']:.1f}</td>"
                + "".join(f"<td>{b['modes'][m].get(metric, float('nan')):.3f}</td>" for m in ocr["modes"]) + "</tr>"
                for b in ocr["budgets"]
            )
            out.append(f"<h3>Text: {label}</h3><table>{head}{body}</table>")
        others = [m for m in ocr["modes"] if m != "base"]
        if any(b.get("vs_base") for b in ocr["budgets"]):
            vhead = "<tr><th>budget</th>" + "".join(f"<th>{m} − base</th>" for m in others) + "</tr>"
            vbody = "".join(
                f"<tr><td>{b['budget']}%</td>" + "".join(
                    "<td>{delta:+.3f} [{lo:+.3f}, {hi:+.3f}]</td>".format(**b["vs_base"][m]["mean_recall"])
                    if m in b.get("vs_base", {}) else "<td></td>" for m in others) + "</tr>"
                for b in ocr["budgets"])
            out.append("<h3>Text: recall difference to base, paired by window (95 % bootstrap interval)</h3>"
                       f"<table>{vhead}{vbody}</table>")
    for key, label in (("place", "a keyframe bracketing the query in time"),
                       ("place_verified", "a keyframe passing the geometric check")):
        if key not in ev:
            continue
        pl = ev[key]
        head = "<tr><th>budget</th><th>keyframes</th>" + "".join(
            f"<th>{m} top-1</th><th>{m} top-5</th>" for m in pl["modes"]) + "</tr>"
        body = "".join(
            f"<tr><td>{b['budget']}%</td><td>{b['count']:.1f}</td>"
            + "".join(f"<td>{b['modes'][m]['top1']:.3f}</td><td>{b['modes'][m]['top5']:.3f}</td>" for m in pl["modes"])
            + "</tr>" for b in pl["budgets"]
        )
        out.append(f"<h3>Place recognition ({pl['queries']} held-back queries; right = {label})</h3>"
                   f"<table>{head}{body}</table>")
        others = [m for m in pl["modes"] if m != "base"]
        if any(b.get("vs_base") for b in pl["budgets"]):
            vhead = "<tr><th>budget</th><th>windows</th>" + "".join(f"<th>{m} − base</th>" for m in others) + "</tr>"
            vbody = "".join(
                f"<tr><td>{b['budget']}%</td><td>{b.get('windows', '')}</td>"
                + "".join(_difference_cell(b["vs_base"].get(m, {}).get("top1")) for m in others) + "</tr>"
                for b in pl["budgets"] if b.get("vs_base"))
            # queries between the same two base keyframes win or lose together: resampled by window
            out.append(f"<h3>Place: top-1 difference to base (95 % bootstrap interval over the windows between "
                       f"base keyframes; right = {label})</h3><table>{vhead}{vbody}</table>")
    return "\n".join(out)
