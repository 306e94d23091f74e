"""The replay report: score timeline PNG, base-vs-selected contact sheet, and an HTML page tying them.

Drawn with OpenCV only (the drone has no matplotlib), so the same report can be made on board.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import cv2
import numpy as np

__all__ = ["draw_timeline", "contact_sheet", "write_html"]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_COLOURS = {  # BGR
    "blur": (200, 120, 0),
    "brightness": (0, 160, 0),
    "sc_quality": (160, 0, 160),
    "sc_semantic": (0, 0, 230),
    "base": (110, 110, 110),
    "selected": (0, 140, 255),
}


def draw_timeline(frames: list[dict], keyframes: list[dict], path: Path, width: int = 1600) -> None:
    """Per-frame raw sc_BL / sc_BR (each over its max in the recording), window sc_quality and
    sc_semantic dots, base keyframes as grey ticks (bottom) and selected keyframes as orange (top)."""
    height, left, right, top, bottom = 420, 60, 20, 40, 70
    img = np.full((height, width, 3), 255, np.uint8)
    n = max((f["index"] for f in frames if "blur" in f), default=0) + 1
    plot_w, plot_h = width - left - right, height - top - bottom

    def x_of(i):
        return int(left + plot_w * i / max(1, n - 1))

    def y_of(v):
        return int(top + plot_h * (1 - max(0.0, min(1.0, v))))

    cv2.rectangle(img, (left, top), (left + plot_w, top + plot_h), (0, 0, 0), 1)
    for v in (0.25, 0.5, 0.75):
        cv2.line(img, (left, y_of(v)), (left + plot_w, y_of(v)), (230, 230, 230), 1)
    per = [f for f in frames if "blur" in f]
    for key in ("blur", "brightness"):
        vals = np.array([f[key] for f in per], float)
        if vals.size and vals.max() > 0:
            vals = vals / vals.max()
            pts = np.array([[x_of(f["index"]), y_of(v)] for f, v in zip(per, vals)], np.int32)
            cv2.polylines(img, [pts], False, _COLOURS[key], 1, cv2.LINE_AA)
    scored = [f for f in frames if "sc_quality" in f]
    for f in scored:
        cv2.circle(img, (x_of(f["index"]), y_of(f["sc_quality"])), 2, _COLOURS["sc_quality"], -1)
    sem = [f for f in frames if f.get("sc_semantic") is not None]
    smax = max((f["sc_semantic"] for f in sem), default=0.0)
    for f in sem:
        v = f["sc_semantic"] / smax if smax > 0 else 0.0
        cv2.drawMarker(img, (x_of(f["index"]), y_of(v)), _COLOURS["sc_semantic"], cv2.MARKER_TRIANGLE_UP, 7, 1)
    for k in keyframes:
        xb = x_of(k["base_frame"])
        cv2.line(img, (xb, top + plot_h), (xb, top + plot_h + 14), _COLOURS["base"], 2)
        xs = x_of(k["frame"])
        cv2.line(img, (xs, top - 14), (xs, top), _COLOURS["selected"], 2)
        cv2.line(img, (xs, top), (xs, top + plot_h), (200, 225, 255), 1)
    cv2.putText(img, "0", (left - 4, top + plot_h + 32), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"frame {n - 1}", (left + plot_w - 80, top + plot_h + 32), _FONT, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    legend = [("sc_BL / max", "blur"), ("sc_BR / max", "brightness"), ("sc_quality (window)", "sc_quality"),
              (f"sc_semantic / {smax:.0f}", "sc_semantic"), ("base keyframe (bottom)", "base"),
              ("selected keyframe (top)", "selected")]
    x = left
    for text, key in legend:
        cv2.rectangle(img, (x, height - 22), (x + 14, height - 10), _COLOURS[key], -1)
        cv2.putText(img, text, (x + 20, height - 11), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + 9 * len(text)
    _write_image(path, img)


def _thumb(img: np.ndarray, width: int) -> np.ndarray:
    h = int(round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)


def contact_sheet(pairs: list[tuple[dict, np.ndarray | None, np.ndarray]], path: Path, thumb_w: int = 240,
                  columns: int = 2) -> None:
    """One cell per keyframe: base frame (left) next to the selected frame (right), labelled."""
    if not pairs:
        return
    cells = []
    for rec, base_img, sel_img in pairs:
        sel = _thumb(sel_img, thumb_w)
        base = _thumb(base_img, thumb_w) if base_img is not None else np.full_like(sel, 235)
        cell = np.full((sel.shape[0] + 22, 2 * thumb_w + 6, 3), 255, np.uint8)
        cell[22:, :thumb_w] = base
        cell[22:, thumb_w + 6:] = sel
        same = rec["frame"] == rec["base_frame"]
        cv2.putText(cell, f"base {rec['base_frame']}", (2, 15), _FONT, 0.45, (80, 80, 80), 1, cv2.LINE_AA)
        label = f"selected {rec['frame']}" + (" (= base)" if same else "")
        if rec.get("sc_semantic"):
            label += f"  sem {rec['sc_semantic']:.0f}"
        cv2.putText(cell, label, (thumb_w + 8, 15), _FONT, 0.45, (0, 100, 230), 1, cv2.LINE_AA)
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


def write_html(path: Path, summary: dict, keyframes: list[dict], evaluation: dict | None) -> None:
    esc = html.escape
    rows = "\n".join(
        "<tr>" + "".join(
            f"<td>{esc(str(v))}</td>" for v in (
                k["frame"], f"{k['t']:.2f}", k["base_frame"], k["base_reason"], k["window"],
                "" if k["sc_quality"] is None else f"{k['sc_quality']:.3f}",
                "" if k["sc_semantic"] is None else f"{k['sc_semantic']:.1f}",
                "" if not k.get("pose") else ", ".join(f"{x:.2f}" for x in k["pose"].get("ned", [])),
            )
        ) + f"<td><img src='keyframes/{k['frame']:06d}.jpg' width='160'></td></tr>"
        for k in keyframes
    )
    ev = ""
    if evaluation:
        ev = "<h2>Evaluation</h2>" + _eval_tables(evaluation) + \
             f"<details><summary>raw</summary><pre>{esc(json.dumps(evaluation, indent=1))}</pre></details>"
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>edge-replay: {esc(summary['source'])}</title>
<style>body{{font-family:sans-serif;margin:1.5em}} td,th{{border:1px solid #ccc;padding:2px 6px;font-size:13px}}
table{{border-collapse:collapse}}</style></head><body>
<h1>Keyframes of {esc(Path(summary['source']).name)}</h1>
<pre>{esc(json.dumps(summary, indent=1))}</pre>
<h2>Score timeline</h2><img src="report/timeline.png" style="max-width:100%">
<h2>Base (left) vs selected (right)</h2><img src="report/contact_sheet.jpg" style="max-width:100%">
{ev}
<h2>Keyframes</h2><table><tr><th>frame</th><th>t (s)</th><th>base</th><th>trigger</th><th>window</th>
<th>sc_quality</th><th>sc_semantic</th><th>pose NED (m)</th><th>image</th></tr>
{rows}</table></body></html>
"""
    path.write_text(page)


def _eval_tables(ev: dict) -> str:
    out = []
    if "ocr" in ev:
        ocr = ev["ocr"]
        head = "<tr><th>budget</th><th>keyframes</th>" + "".join(f"<th>{m}</th>" for m in ocr["modes"]) + "</tr>"
        for metric, label in (("mean_recall", "mean per-keyframe recall of the word list"),
                              ("set_recall", "word-list recall over the set"),
                              ("words_per_keyframe", "dictionary-free words read per keyframe")):
            body = "".join(
                f"<tr><td>{b['budget']}%</td><td>{b['count']:.1f}</td>"
                + "".join(f"<td>{b['modes'][m].get(metric, float('nan')):.3f}</td>" for m in ocr["modes"]) + "</tr>"
                for b in ocr["budgets"]
            )
            out.append(f"<h3>Text: {label}</h3><table>{head}{body}</table>")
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
    return "\n".join(out)
