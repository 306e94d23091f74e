"""Self-contained HTML report: the headline table plus inline SVG plots (no files, no network).

Per measurement (targets that share one are listed in its key): a latency histogram with p50/p90/p99 and the budget marked, a CDF, and (ONNX) the
per-op-type time bars. Each plot is ``<svg class="plot" data-plot=KIND data-key=MODEL@TARGET[+TARGET...]>``;
a few lines of script write the rendered size into ``data-rendered-*`` so a headless browser
dump shows that the plots were laid out, not merely present in the source.
"""

from __future__ import annotations

import html
import math
import re

import numpy as np

from profiles.report import HEADLINE_COLUMNS, headline_rows, render_markdown

__all__ = ["render_html", "svg_histogram", "svg_cdf", "svg_cdf_overlay", "svg_op_bars", "markdown_html"]

W, H = 460, 220
PAD_L, PAD_R, PAD_T, PAD_B = 48, 12, 22, 34
_COLORS = {"p50": "#2b8a3e", "p90": "#e67700", "p99": "#c92a2a", "budget": "#1864ab"}


def _esc(s) -> str:
    return html.escape(str(s), quote=True)


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    span = max(hi - lo, 1e-9)
    step = 10 ** math.floor(math.log10(span / n))
    for m in (1, 2, 5, 10):
        if span / (step * m) <= n:
            step *= m
            break
    first = math.ceil(lo / step) * step
    return [first + i * step for i in range(int((hi - first) / step) + 1)]


def _frame(title: str, kind: str, key: str, body: list[str], xlabel: str, ylabel: str) -> str:
    return (f'<svg class="plot" data-plot="{kind}" data-key="{_esc(key)}" xmlns="http://www.w3.org/2000/svg" '
            f'width="{W}" height="{H}" viewBox="0 0 {W} {H}" role="img"><title>{_esc(key)}: {_esc(title)}</title>'
            f'<text x="{W / 2}" y="14" text-anchor="middle" class="t">{_esc(title)}</text>'
            f'<text x="{W / 2}" y="{H - 4}" text-anchor="middle" class="l">{_esc(xlabel)}</text>'
            f'<text x="12" y="{H / 2}" text-anchor="middle" class="l" transform="rotate(-90 12 {H / 2})">{_esc(ylabel)}</text>'
            + "".join(body) + "</svg>")


def _x_axis(lo, hi, sx) -> list[str]:
    out = [f'<line x1="{PAD_L}" y1="{H - PAD_B}" x2="{W - PAD_R}" y2="{H - PAD_B}" class="ax"/>']
    for t in _nice_ticks(lo, hi):
        x = sx(t)
        out.append(f'<line x1="{x:.1f}" y1="{H - PAD_B}" x2="{x:.1f}" y2="{H - PAD_B + 4}" class="ax"/>'
                   f'<text x="{x:.1f}" y="{H - PAD_B + 15}" text-anchor="middle" class="k">{t:g}</text>')
    return out


def _y_axis(lo, hi, sy, fmt="{:g}") -> list[str]:
    out = [f'<line x1="{PAD_L}" y1="{PAD_T}" x2="{PAD_L}" y2="{H - PAD_B}" class="ax"/>']
    for t in _nice_ticks(lo, hi, 4):
        y = sy(t)
        out.append(f'<text x="{PAD_L - 4}" y="{y + 3:.1f}" text-anchor="end" class="k">{fmt.format(t)}</text>'
                   f'<line x1="{PAD_L}" y1="{y:.1f}" x2="{W - PAD_R}" y2="{y:.1f}" class="grid"/>')
    return out


def _markers(stats: dict, budgets: list[float], lo, hi, sx) -> list[str]:
    out = []
    marks = [(k, stats[k]) for k in ("p50", "p90", "p99")] + [("budget", b) for b in budgets]
    for i, (name, v) in enumerate(marks):
        if not lo <= v <= hi:
            continue
        x = sx(v)
        out.append(f'<line x1="{x:.1f}" y1="{PAD_T}" x2="{x:.1f}" y2="{H - PAD_B}" stroke="{_COLORS[name]}" '
                   f'stroke-dasharray="4 3" class="m" data-marker="{name}"/>'
                   f'<text x="{x + 2:.1f}" y="{PAD_T + 9 + 10 * i}" class="k" fill="{_COLORS[name]}">{name}</text>')
    return out


def _range(lat: np.ndarray, budgets: list[float]) -> tuple[float, float]:
    """The x range: the data and every budget, so the budget line is in view whether the model
    beats it (the axis widens up) or misses it (the axis widens down)."""
    lo, hi = float(lat.min()), float(lat.max())
    for b in budgets:
        lo, hi = min(lo, b), max(hi, b)
    pad = max((hi - lo) * 0.05, 0.05)
    return max(0.0, lo - pad), hi + pad


def svg_histogram(latencies_ms, stats: dict, key: str, budgets: list[float] = (), bins: int = 30) -> str:
    lat = np.asarray(latencies_ms, dtype=float)
    lo, hi = _range(lat, budgets)
    counts, edges = np.histogram(lat, bins=bins, range=(lo, hi))
    top = max(int(counts.max()), 1)
    sx = lambda v: PAD_L + (v - lo) / (hi - lo) * (W - PAD_L - PAD_R)  # noqa: E731
    sy = lambda c: H - PAD_B - c / top * (H - PAD_B - PAD_T)  # noqa: E731
    body = _y_axis(0, top, sy)
    for c, a, b in zip(counts, edges[:-1], edges[1:]):
        if c:
            body.append(f'<rect class="bar" x="{sx(a):.1f}" y="{sy(c):.1f}" width="{max(sx(b) - sx(a) - 0.5, 0.5):.1f}" '
                        f'height="{H - PAD_B - sy(c):.1f}"><title>{a:.2f}–{b:.2f} ms: {c}</title></rect>')
    body += _x_axis(lo, hi, sx) + _markers(stats, list(budgets), lo, hi, sx)
    return _frame(f"latency histogram (n={lat.size})", "histogram", key, body, "latency (ms)", "runs")


def svg_cdf(latencies_ms, stats: dict, key: str, budgets: list[float] = ()) -> str:
    lat = np.sort(np.asarray(latencies_ms, dtype=float))
    lo, hi = _range(lat, budgets)
    sx = lambda v: PAD_L + (v - lo) / (hi - lo) * (W - PAD_L - PAD_R)  # noqa: E731
    sy = lambda p: H - PAD_B - p * (H - PAD_B - PAD_T)  # noqa: E731
    # At most ~400 steps so a 60 s run stays a small file.
    idx = np.unique(np.linspace(0, lat.size - 1, min(lat.size, 400)).astype(int))
    pts = [f"{sx(lat[0]):.1f},{sy(0):.1f}"]
    for i in idx:
        p = (i + 1) / lat.size
        pts.append(f"{sx(lat[i]):.1f},{sy(p):.1f}")
    body = _y_axis(0, 1, sy, "{:.1f}")
    body.append(f'<polyline class="cdf" fill="none" points="{" ".join(pts)}"/>')
    body += _x_axis(lo, hi, sx) + _markers(stats, list(budgets), lo, hi, sx)
    return _frame("latency CDF", "cdf", key, body, "latency (ms)", "fraction of runs ≤ x")


_SERIES = ("#4c6ef5", "#e8590c", "#2f9e44", "#ae3ec9")


def svg_cdf_overlay(series: list[tuple[str, list[float]]], key: str, budgets: list[float] = ()) -> str:
    """Several models' latency CDFs on one axis (FP32 vs INT8 of one target), the budget marked."""
    allv = np.concatenate([np.asarray(v, float) for _, v in series])
    lo, hi = _range(allv, budgets)
    sx = lambda v: PAD_L + (v - lo) / (hi - lo) * (W - PAD_L - PAD_R)  # noqa: E731
    sy = lambda p: H - PAD_B - p * (H - PAD_B - PAD_T)  # noqa: E731
    body = _y_axis(0, 1, sy, "{:.1f}")
    for n, (label, values) in enumerate(series):
        lat = np.sort(np.asarray(values, float))
        idx = np.unique(np.linspace(0, lat.size - 1, min(lat.size, 400)).astype(int))
        pts = " ".join(f"{sx(lat[i]):.1f},{sy((i + 1) / lat.size):.1f}" for i in idx)
        colour = _SERIES[n % len(_SERIES)]
        body.append(f'<polyline class="cdf" fill="none" stroke="{colour}" points="{pts}" data-series="{_esc(label)}"/>'
                    f'<text x="{W - PAD_R - 4}" y="{H - PAD_B - 8 - 12 * n}" text-anchor="end" class="k" '
                    f'fill="{colour}">{_esc(label)}</text>')
    body += _x_axis(lo, hi, sx) + _markers({"p50": -1, "p90": -1, "p99": -1}, list(budgets), lo, hi, sx)
    return _frame("FP32 vs INT8 latency CDF", "overlay", key, body, "latency (ms)", "fraction of runs ≤ x")


def svg_op_bars(by_op_type: list[dict], key: str, top: int = 12) -> str:
    rows = by_op_type[:top]
    h = PAD_T + 18 * len(rows) + 26
    vmax = max((r["ms_per_run"] for r in rows), default=1.0) or 1.0
    left, right = 130, 100
    body = []
    for i, r in enumerate(rows):
        y = PAD_T + 4 + 18 * i
        w = r["ms_per_run"] / vmax * (W - left - right)
        body.append(f'<text x="{left - 6}" y="{y + 11}" text-anchor="end" class="k">{_esc(r["op_type"])} ×{r["nodes"]}</text>'
                    f'<rect class="bar op" x="{left}" y="{y}" width="{max(w, 0.5):.1f}" height="14">'
                    f'<title>{_esc(r["op_type"])}: {r["ms_per_run"]:.3f} ms/run</title></rect>'
                    f'<text x="{left + w + 4:.1f}" y="{y + 11}" class="k">{r["ms_per_run"]:.2f} ms · {r["share"] * 100:.0f}%</text>')
    title = "time by op type per run (ORT profiler)"
    return (f'<svg class="plot" data-plot="ops" data-key="{_esc(key)}" xmlns="http://www.w3.org/2000/svg" '
            f'width="{W}" height="{h}" viewBox="0 0 {W} {h}" role="img"><title>{_esc(key)}: {_esc(title)}</title>'
            f'<text x="{W / 2}" y="14" text-anchor="middle" class="t">{_esc(title)}</text>' + "".join(body) + "</svg>")


_CSS = """
body{font:14px/1.45 system-ui,sans-serif;margin:24px;color:#212529;max-width:1500px}
table{border-collapse:collapse;font-size:12.5px;margin:8px 0 16px}
th,td{border:1px solid #dee2e6;padding:3px 6px;text-align:right}th{background:#f1f3f5}
td:first-child,td:nth-child(3){text-align:left}
.fits{background:#d3f9d8}.miss{background:#ffe3e3}
.plots{display:flex;flex-wrap:wrap;gap:8px}
svg.plot{border:1px solid #e9ecef;background:#fff}
svg .t{font-size:12px;font-weight:600}svg .l{font-size:11px;fill:#495057}svg .k{font-size:10px}
svg .ax{stroke:#495057}svg .grid{stroke:#f1f3f5}svg .bar{fill:#4c6ef5}svg .bar.op{fill:#f08c00}
svg .cdf{stroke:#4c6ef5;stroke-width:1.5}
pre{background:#f8f9fa;padding:10px;overflow:auto;font-size:12px}
.warn{color:#c92a2a}
.cards{display:flex;flex-wrap:wrap;gap:10px;margin:8px 0 16px}
.card{border:1px solid #dee2e6;border-radius:6px;padding:8px 12px;min-width:260px;max-width:460px}
.card h3{margin:0 0 4px;font-size:15px}.card .v{font-weight:600;padding:1px 6px;border-radius:4px}
.card .v.fits{background:#d3f9d8;color:#2b8a3e}.card .v.miss{background:#ffe3e3;color:#c92a2a}
.card .mismatch{color:#e67700;font-size:12px}.card .err{color:#c92a2a}
.ratio{font-size:13px;margin:2px 0 8px}
"""

_SCRIPT = """
document.querySelectorAll('svg.plot').forEach(function(s){var r=s.getBoundingClientRect();
s.setAttribute('data-rendered-width',Math.round(r.width));s.setAttribute('data-rendered-height',Math.round(r.height));
s.setAttribute('data-rendered-marks',s.querySelectorAll('rect,polyline').length);});
document.body.setAttribute('data-plots-rendered',document.querySelectorAll('svg.plot[data-rendered-width]').length);
"""


def _inline(text: str) -> str:
    out = _esc(text)
    out = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", out)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", out)


def markdown_html(md: str) -> str:
    """The Markdown that :func:`profiles.report.render_markdown` writes (headings, tables, nested
    lists, paragraphs, bold, code), rendered: nothing else needs to be understood."""
    out, lines, i = [], md.splitlines(), 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            level = min(len(line) - len(line.lstrip("#")) + 1, 6)  # the page's own h1 is above
            out.append(f"<h{level}>{_inline(line.lstrip('#').strip())}</h{level}>")
        elif line.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip().replace("\\|", "|") for c in
                             re.split(r"(?<!\\)\|", lines[i].strip())[1:-1]])
                i += 1
            head, body = rows[0], [r for r in rows[1:] if not all(set(c) <= set("-: ") for c in r)]
            out.append("<table><thead><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr></thead><tbody>"
                       + "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in body)
                       + "</tbody></table>")
            continue
        elif line.lstrip().startswith("- "):
            depth = 0
            html_ = []
            while i < len(lines) and lines[i].lstrip().startswith("- "):
                d = (len(lines[i]) - len(lines[i].lstrip())) // 2
                while depth < d + 1:
                    html_.append("<ul>")
                    depth += 1
                while depth > d + 1:
                    html_.append("</ul>")
                    depth -= 1
                html_.append(f"<li>{_inline(lines[i].lstrip()[2:])}</li>")
                i += 1
            out.append("".join(html_) + "</ul>" * depth)
            continue
        elif line.strip():
            out.append(f"<p>{_inline(line)}</p>")
        i += 1
    return "\n".join(out)


def _verdict_cards(report: dict) -> str:
    """One card per target: each model's verdict (fits or not), headroom, CPU share, mismatch."""
    cards = []
    for t in report["targets"]:
        items = []
        for r in report["results"]:
            if r["target"] != t["name"]:
                continue
            v = r.get("verdict")
            name = f"{_esc(r['model_name'])} {_esc((r.get('precision') or '?').upper())}"
            if not v:
                items.append(f'<li>{name}: <span class="err">not measured: {_esc(r.get("error"))}</span></li>')
                continue
            missed = [k for k, ok in v["checks"].items() if not ok]
            verdict = ('<span class="v fits">fits</span>' if v["fits"] else
                       f'<span class="v miss">misses: {_esc(", ".join(missed))}</span>')
            mismatch = "".join(f'<div class="mismatch">⚠ {_esc(m)}</div>' for m in v.get("mismatch", []))
            items.append(f"<li>{name}: {verdict} · p90 {r['latency_ms']['p90']:.2f} ms of {t['latency_budget_ms']:g} ms "
                         f"(headroom {v['headroom_ms']:+.1f} ms) · CPU share {v['thread_share'] * 100:.0f} % of "
                         f"{t['threads']} threads at {t['frame_rate_hz']:g} fps · peak +{r['memory']['peak_added_mib']:.0f} MiB"
                         f"{mismatch}</li>")
        emulated = " (emulated on this host)" if t.get("emulated") else ""
        cards.append(f'<div class="card" data-target="{_esc(t["name"])}"><h3>{_esc(t["name"])}{emulated}</h3>'
                     f'<div>{_esc(t["description"])}</div><div>budget: p90 ≤ {t["latency_budget_ms"]:g} ms at '
                     f'{t["frame_rate_hz"]:g} fps, ≤ {t["memory_budget_mib"]:g} MiB, {t["threads"]} threads</div>'
                     f'<ul>{"".join(items)}</ul></div>')
    return f'<div class="cards">{"".join(cards)}</div>'


def _fp32_int8_pairs(report: dict) -> list[tuple[str, dict, dict]]:
    """(target, FP32 row, INT8 row) for every target where one of each was measured."""
    pairs = []
    for t in report["targets"]:
        rows = [r for r in report["results"] if r["target"] == t["name"] and not r.get("error") and r["kind"] == "onnx"]
        fp32 = [r for r in rows if r.get("precision") == "fp32"]
        int8 = [r for r in rows if r.get("precision") == "int8"]
        if fp32 and int8:
            pairs.append((t["name"], fp32[0], int8[0]))
    return pairs


def render_html(report: dict) -> str:
    targets = {t["name"]: t for t in report["targets"]}
    head = "".join(f"<th>{_esc(c)}</th>" for c in HEADLINE_COLUMNS)
    body_rows = []
    for r, row in zip(report["results"], headline_rows(report)):
        v = r.get("verdict")
        cls = "fits" if v and v["fits"] else "miss"
        body_rows.append("<tr>" + "".join(
            f'<td class="{cls}">{_esc(c)}</td>' if i == len(row) - 1 else f"<td>{_esc(c)}</td>"
            for i, c in enumerate(row)) + "</tr>")
    sections = []
    shown = set()
    for r in report["results"]:
        if r["measurement"] in shown:
            continue
        shown.add(r["measurement"])
        same = [x for x in report["results"] if x["measurement"] == r["measurement"]]
        key = f"{r['model_name']}@{'+'.join(x['target'] for x in same)}"
        if r.get("error"):
            sections.append(f'<h3>{_esc(key)}</h3><p class="warn">not measured: {_esc(r["error"])}</p>')
            continue
        budgets = sorted({targets[x["target"]]["latency_budget_ms"] for x in same})
        plots = [svg_histogram(r["latencies_ms"], r["latency_ms"], key, budgets),
                 svg_cdf(r["latencies_ms"], r["latency_ms"], key, budgets)]
        if r.get("op_profile"):
            plots.append(svg_op_bars(r["op_profile"]["by_op_type"], key))
        sections.append(f"<h3>run {r['measurement']}: {_esc(key)} · {_esc(r['precision'].upper())} · {_esc(r['kind'])}</h3>"
                        f'<div class="plots">{"".join(plots)}</div>')
    overlays = []
    for target, fp32, int8 in _fp32_int8_pairs(report):
        budget = [targets[target]["latency_budget_ms"]]
        key = f"{fp32['model_name']} vs {int8['model_name']}@{target}"
        r50 = int8["latency_ms"]["p50"] / fp32["latency_ms"]["p50"]
        r90 = int8["latency_ms"]["p90"] / fp32["latency_ms"]["p90"]
        overlays.append(f'<h3>{_esc(target)}: FP32 vs INT8</h3><p class="ratio" data-ratio-p50="{r50:.3f}">INT8/FP32 '
                        f'latency ratio: p50 {r50:.2f}× ({int8["latency_ms"]["p50"]:.2f} ms vs '
                        f'{fp32["latency_ms"]["p50"]:.2f} ms), p90 {r90:.2f}×</p>'
                        + svg_cdf_overlay([(f"FP32 {fp32['model_name']}", fp32["latencies_ms"]),
                                           (f"INT8 {int8['model_name']}", int8["latencies_ms"])], key, budget))
    warnings = "".join(f'<li class="warn">{_esc(w)}</li>' for w in report["warnings"])
    return (
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>edge-profile report {_esc(report['created_utc'])}</title><style>{_CSS}</style></head><body>"
        f"<h1>edge-profile report</h1><p>{_esc(report['created_utc'])} · host {_esc(report['environment']['cpu']['model'])}"
        f" · schema {_esc(report['schema'])} v{report['schema_version']}</p>"
        + (f"<h2>Warnings</h2><ul>{warnings}</ul>" if warnings else "")
        + f"<h2>Verdict per target</h2>{_verdict_cards(report)}"
        + f"<h2>Headline</h2><table><thead><tr>{head}</tr></thead><tbody>{''.join(body_rows)}</tbody></table>"
        + ("<h2>FP32 vs INT8</h2>" + "".join(overlays) if overlays else "")
        + "<h2>Plots</h2>" + "".join(sections)
        + f'<h2>Full text report</h2><div class="md">{markdown_html(render_markdown(report).split(chr(10), 1)[1])}</div>'
        + f"<script>{_SCRIPT}</script></body></html>"
    )
