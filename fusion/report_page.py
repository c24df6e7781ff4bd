"""The withdrawal report as one self-contained HTML page: styles inline, pictures as data URIs,
plots as inline SVG, no script and no external request, so that it can be saved, mailed and
printed to PDF from a browser. Its content is ``fusion.report.withdrawal_report``'s."""

from __future__ import annotations

import base64
import datetime
import html

import cv2
import numpy as np

STYLE = """
body{font:14px/1.45 system-ui,sans-serif;margin:24px auto;max-width:980px;color:#1d2330;padding:0 16px}
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;margin:26px 0 8px;border-bottom:1px solid #d8dce4;padding-bottom:3px}
.muted{color:#5b6577}.big{font-size:26px;font-weight:600}.cards{display:flex;gap:14px;flex-wrap:wrap}
.card{border:1px solid #d8dce4;border-radius:6px;padding:8px 14px;min-width:150px}
table{border-collapse:collapse;width:100%}td,th{border-bottom:1px solid #e4e7ee;padding:4px 6px;text-align:left;
vertical-align:top}th{font-weight:600;background:#f4f6f9}img{max-width:100%}.holes img{width:192px}
svg text{font:11px system-ui,sans-serif;fill:#5b6577}@media print{h2{break-after:avoid}tr{break-inside:avoid}}
"""


def _minutes(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m} min {s:02d} s"


def _number(x, digits: int = 1, unit: str = "") -> str:
    return "-" if x is None else f"{x:.{digits}f}{unit}"


def plot(series: list[list], title: str, y_label: str, y_max: float | None = None, marks=(), limit=None) -> str:
    """An inline SVG line plot of ``[t, y or None]`` (gaps where None), with ``marks`` (from_s,
    to_s) shaded and a dashed line at ``limit``."""
    w, h, left, bottom = 900, 190, 46, 26
    points = [(t, y) for t, y in series if y is not None]
    t_max = max([t for t, _ in series] + [1.0])
    top = y_max if y_max is not None else max([y for _, y in points] + [limit or 0.0, 1e-6]) * 1.15
    x = lambda t: left + (w - left - 8) * t / t_max
    y = lambda v: (h - bottom) - (h - bottom - 10) * v / top
    parts = [f'<svg viewBox="0 0 {w} {h}" width="100%" role="img" aria-label="{html.escape(title)}">']
    for a, b in marks:
        parts.append(
            f'<rect x="{x(a):.1f}" y="10" width="{max(1.0, x(b) - x(a)):.1f}" height="{h - bottom - 10}" '
            'fill="#f6c9c4"/>'
        )
    for k in range(5):
        v = top * k / 4
        parts.append(f'<line x1="{left}" x2="{w - 8}" y1="{y(v):.1f}" y2="{y(v):.1f}" stroke="#e4e7ee"/>')
        parts.append(f'<text x="{left - 4}" y="{y(v) + 4:.1f}" text-anchor="end">{v:.3g}</text>')
    for k in range(6):
        t = t_max * k / 5
        anchor = "start" if k == 0 else "end" if k == 5 else "middle"
        parts.append(f'<text x="{x(t):.1f}" y="{h - 8}" text-anchor="{anchor}">{_minutes(t)}</text>')
    if limit is not None:
        parts.append(
            f'<line x1="{left}" x2="{w - 8}" y1="{y(limit):.1f}" y2="{y(limit):.1f}" stroke="#c0392b" '
            'stroke-dasharray="5 4"/>'
        )
    runs, run = [], []
    for t, v in series:
        if v is None:
            runs, run = runs + [run] if run else runs, []
        else:
            run.append(f"{x(t):.1f},{y(v):.1f}")
    runs += [run] if run else []
    for r in runs:
        parts.append(f'<polyline points="{" ".join(r)}" fill="none" stroke="#2f6fb5" stroke-width="2"/>')
    parts.append(f'<text x="{left}" y="9">{html.escape(y_label)}</text></svg>')
    return "".join(parts)


def _png_uri(rgb: np.ndarray) -> str:
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii")


def _holes_section(report: dict) -> str:
    units = report.get("units") or {}
    scale = units.get("source") or "none: sizes and distances are in map units only"
    rows = []
    for hole in report["holes"]:
        area = hole["area_mm2"]
        picture = f'<img alt="hole {hole["id"]}" src="{hole["thumbnail"]}">' if hole["thumbnail"] else "no picture"
        seen = f"frames {hole['first_frame']} to {hole['last_frame']}" if hole["first_frame"] is not None else "-"
        size = _number(None if area is None else area / 100, 2, " cm²")
        rows.append(
            f"<tr><td>#{hole['id']}</td><td>{picture}</td><td>{size}</td>"
            f"<td>{hole['clock']} o'clock</td><td>{_number(hole['distance_mm'], 0, ' mm')}</td>"
            f"<td>{seen}; pictured: frame {hole['best_frame']}</td></tr>"
        )
    table = (
        "<table><tr><th>region</th><th>best view (outline in yellow)</th><th>size</th><th>clock</th>"
        "<th>distance from the start</th><th>seen</th></tr>" + "".join(rows) + "</table>"
        if rows
        else "<p>No unsurveyed region was found on the travelled wall.</p>"
    )
    return (
        f'<section id="holes"><h2>Unsurveyed regions ({len(rows)})</h2>{table}'
        f'<p class="muted">Scale: {html.escape(str(scale))}. Clock positions are seen from the camera, 12 o\'clock '
        "up in the image; distance is along the camera's path from the first frame.</p></section>"
    )


def _spans_section(report: dict) -> str:
    rows = "".join(
        f"<tr><td>{s['state']}</td><td>{_minutes(s['from_s'])}</td><td>{_minutes(s['to_s'])}</td>"
        f"<td>{s['frames']}</td><td>{html.escape(s['reason'])}</td></tr>"
        for s in report["spans"]
    )
    body = (
        "<table><tr><th>state</th><th>from</th><th>to</th><th>frames</th><th>why</th></tr>" + rows + "</table>"
        if rows
        else "<p>Every frame was tracked.</p>"
    )
    return f'<section id="spans"><h2>Lost, skipped and dropped frames</h2>{body}</section>'


TRUST = (
    "The map is built from a depth network's estimate and a camera tracker, not measured: sizes, "
    "distances and speeds carry the error of the scale named above (the lumen prior assumes an "
    "average colon's width), and a region is unsurveyed only on the wall between the path's two "
    "open ends. The report can show where the camera did not look and how the withdrawal went in "
    "time; it cannot show that a surveyed region was seen well enough to find a lesion, and it is no "
    "grade of the examination. Spans where tracking was lost leave their wall out of the map."
)


def report_page(report: dict, map_picture: np.ndarray | None = None) -> str:
    """The HTML page of ``report`` (``withdrawal_report``'s content) with the map picture."""
    cov = report["coverage"]
    judged = cov.get("judged", True)
    coverage = f"{100 * cov.get('fraction', 0.0):.0f}%" if judged else "not judged yet"
    frames = report["frames"]
    started = datetime.datetime.fromtimestamp(report.get("started", 0), datetime.timezone.utc)
    limit = report["speed_limit_mm_s"]
    fast = [(s["from_s"], s["to_s"]) for s in report["fast_spans"]]
    model = report["model"]
    cards = [
        ("withdrawal time", _minutes(report["duration_s"]), "first to last frame"),
        ("tracked time", _minutes(report["tracked_s"]), "frames placed in the map"),
        ("coverage", coverage, "of the travelled wall"),
        ("unsurveyed regions", str(len(report["holes"])), f"{frames['received']} frames received"),
    ]
    card_html = "".join(
        f'<div class="card"><div class="muted">{a}</div><div class="big">{b}</div><div class="muted">{c}</div></div>'
        for a, b, c in cards
    )
    counts = ", ".join(f"{frames[k]} {k}" for k in ("tracked", "lost", "skipped", "dropped", "rejected"))
    map_html = f'<img alt="the map" src="{_png_uri(map_picture)}">' if map_picture is not None else "<p>No map yet.</p>"
    return "".join(
        [
            '<!doctype html><html lang="en"><head><meta charset="utf-8"><title>ColDE withdrawal report ',
            html.escape(report["session_id"]),
            f"</title><style>{STYLE}</style></head><body>",
            f"<h1>Withdrawal report</h1><p class='muted'>session {html.escape(report['session_id'])}, started "
            f"{started:%Y-%m-%d %H:%M:%S} UTC; frames: {counts}</p>",
            f'<section id="summary"><div class="cards">{card_html}</div></section>',
            '<section id="coverage"><h2>Coverage of the travelled wall over time</h2>',
            plot(report["coverage_series"], "coverage over time", "share of the wall surveyed", y_max=1.0),
            "</section>",
            '<section id="speed"><h2>Withdrawal speed over time</h2>',
            plot(report["speed_series"], "speed over time", "mm per s", marks=fast, limit=limit),
            f"<p class='muted'>Shaded: faster than {limit:g} mm/s (a setting of the report, not a guideline); "
            f"{len(fast)} such stretch(es).</p></section>",
            _holes_section(report),
            f'<section id="map"><h2>The map</h2>{map_html}</section>',
            _spans_section(report),
            f'<section id="model"><h2>Model</h2><p>{html.escape(str(model["name"]))}, version '
            f"{html.escape(str(model['version']))} ({html.escape(str(model['precision']))}); trained on "
            f"{html.escape(str(model['trained_on']))}.</p></section>",
            f'<section id="trust"><h2>What these figures can be trusted for</h2><p>{TRUST}</p></section>',
            "</body></html>",
        ]
    )
