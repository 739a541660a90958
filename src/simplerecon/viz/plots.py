"""Inline SVG line plots for the HTML report (no JavaScript library): per-frame latency and the like."""

from __future__ import annotations

import html
from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["line_plot_svg"]

_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def _nice_max(v: float) -> float:
    if not np.isfinite(v) or v <= 0:
        return 1.0
    e = 10 ** np.floor(np.log10(v))
    for m in (1, 2, 2.5, 5, 10):
        if v <= m * e:
            return float(m * e)
    return float(10 * e)


def line_plot_svg(
    series: Mapping[str, Sequence[float]],
    title: str = "",
    xlabel: str = "keyframe",
    ylabel: str = "ms",
    width: int = 640,
    height: int = 240,
) -> str:
    """An ``<svg>`` with one polyline per series (x = index), axes with ticks, a legend and, per
    series, its median as a dashed line. Non-finite values are left out."""
    ml, mr, mt, mb = 56, 12, 26, 36
    pw, ph = width - ml - mr, height - mt - mb
    vals = [np.asarray(v, np.float64) for v in series.values()]
    n = max((len(v) for v in vals), default=0)
    finite = np.concatenate([v[np.isfinite(v)] for v in vals]) if vals else np.zeros(0)
    ymax = _nice_max(float(finite.max()) if finite.size else 1.0)
    xmax = max(n - 1, 1)

    def xy(i: float, y: float) -> str:
        return f"{ml + pw * i / xmax:.1f},{mt + ph * (1 - min(y, ymax) / ymax):.1f}"

    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
        'font-family="sans-serif" font-size="11">',
        f'<text x="{ml}" y="16" font-size="13">{html.escape(title)}</text>',
        f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="none" stroke="#999"/>',
    ]
    for k in range(5):
        y = ymax * k / 4
        yy = mt + ph * (1 - k / 4)
        out.append(f'<line x1="{ml}" x2="{ml + pw}" y1="{yy:.1f}" y2="{yy:.1f}" stroke="#eee"/>')
        out.append(f'<text x="{ml - 4}" y="{yy + 4:.1f}" text-anchor="end">{y:g}</text>')
    for k in range(6):
        i = round(xmax * k / 5)
        out.append(f'<text x="{ml + pw * i / xmax:.1f}" y="{mt + ph + 14}" text-anchor="middle">{i}</text>')
    out.append(f'<text x="{ml + pw / 2}" y="{height - 4}" text-anchor="middle">{html.escape(xlabel)}</text>')
    out.append(
        f'<text x="12" y="{mt + ph / 2}" text-anchor="middle" transform="rotate(-90 12 {mt + ph / 2})">'
        f"{html.escape(ylabel)}</text>"
    )
    for j, (name, v) in enumerate(zip(series, vals)):
        col = _COLOURS[j % len(_COLOURS)]
        pts = " ".join(xy(i, y) for i, y in enumerate(v) if np.isfinite(y))
        if pts:
            out.append(f'<polyline fill="none" stroke="{col}" stroke-width="1.5" points="{pts}"/>')
        fin = v[np.isfinite(v)]
        label = html.escape(name)
        if fin.size:
            med = float(np.median(fin))
            yy = mt + ph * (1 - min(med, ymax) / ymax)
            out.append(
                f'<line x1="{ml}" x2="{ml + pw}" y1="{yy:.1f}" y2="{yy:.1f}" stroke="{col}" stroke-dasharray="4 3"/>'
            )
            label += f" (p50 {med:.1f})"
        lx = ml + 8 + 150 * j
        out.append(f'<rect x="{lx}" y="{mt + 6}" width="10" height="10" fill="{col}"/>')
        out.append(f'<text x="{lx + 14}" y="{mt + 15}">{label}</text>')
    out.append("</svg>")
    return "".join(out)
