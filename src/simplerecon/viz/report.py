"""A self-contained HTML report: headings, text, tables, images embedded as base64 PNG, inline SVG
plots and the interactive mesh viewer (:mod:`simplerecon.viz.viewer`, its script inlined).

One file, no external assets and no network, so it can be mailed or opened from any folder. Written
atomically (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from simplerecon.core.io import atomic_write_bytes  # re-exported (public name of this module, in __all__)
from simplerecon.viz.viewer import viewer_html

__all__ = ["HtmlReport", "png_bytes", "save_png", "atomic_write_bytes"]

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{font-size:1.6em} h2{font-size:1.25em;margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:8px 0} td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3} td:first-child,th:first-child{text-align:left}
.row{display:flex;flex-wrap:wrap;gap:10px;align-items:flex-start} .row.strip{flex-wrap:nowrap;overflow-x:auto}
figure{margin:0} figcaption{font-size:.85em;color:#555}
img{image-rendering:auto;border:1px solid #ddd}
pre{background:#f7f7f7;padding:6px}
.sr-viewer{display:block;border:1px solid #ccc;background:#f5f5f7;touch-action:none;cursor:grab}
.sr-viewer-controls{display:flex;flex-wrap:wrap;gap:14px;margin:6px 0;font-size:.9em}
.sr-viewer-help,.sr-viewer-note{font-size:.85em;color:#555;margin:2px 0}.sr-viewer-error{color:#b00}
.summary td{text-align:left} .summary td:first-child{font-weight:600}
"""


def png_bytes(image: np.ndarray) -> bytes:
    """Encode a uint8 image [H, W, 3] (RGB), [H, W] (grey) or uint16 [H, W] as PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def save_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Save an image as PNG atomically (see :func:`png_bytes` for accepted arrays)."""
    return atomic_write_bytes(path, png_bytes(image))


def _fmt(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "–"
        a = abs(float(v))
        return f"{v:.4f}" if a < 10 else f"{v:.2f}"
    return html.escape(str(v))


class HtmlReport:
    """Collects sections and writes one self-contained HTML file.

    Example::

        rep = HtmlReport("SimpleRecon demo")
        rep.heading("Depth")
        rep.images([("frame 0", rgb_uint8)])
        rep.table([{"metric": "abs_rel", "value": 0.05}])
        rep.write("out/report.html")
    """

    def __init__(self, title: str):
        self.title = title
        self._parts: list[str] = []

    def heading(self, text: str, level: int = 2) -> HtmlReport:
        """A heading ``<h{level}>`` (escaped)."""
        self._parts.append(f"<h{level}>{html.escape(text)}</h{level}>")
        return self

    def text(self, text: str, pre: bool = False) -> HtmlReport:
        """A paragraph (escaped), or preformatted text with ``pre``."""
        tag = "pre" if pre else "p"
        self._parts.append(f"<{tag}>{html.escape(text)}</{tag}>")
        return self

    def table(self, rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> HtmlReport:
        """A table with one row per dict; columns default to the keys of all rows in order."""
        if not rows:
            return self.text("(no rows)")
        if columns is None:
            columns = list(dict.fromkeys(k for r in rows for k in r))
        head = "".join(f"<th>{html.escape(str(c))}</th>" for c in columns)
        body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c, ''))}</td>" for c in columns) + "</tr>" for r in rows)
        self._parts.append(f"<table><tr>{head}</tr>{body}</table>")
        return self

    def images(
        self, items: Sequence[tuple[str, np.ndarray]], width: int | None = None, strip: bool = False
    ) -> HtmlReport:
        """A row of captioned images (uint8 arrays), embedded as base64 PNG; ``strip``: one line that
        scrolls sideways on narrow screens instead of wrapping."""
        figs = []
        for caption, img in items:
            b64 = base64.b64encode(png_bytes(img)).decode("ascii")
            wattr = f' width="{int(width)}"' if width else ""
            figs.append(
                f'<figure><img alt="{html.escape(caption)}"{wattr} src="data:image/png;base64,{b64}">'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>"
            )
        cls = "row strip" if strip else "row"
        self._parts.append(f'<div class="{cls}">' + "".join(figs) + "</div>")
        return self

    def raw(self, fragment: str) -> HtmlReport:
        """An HTML fragment as is (trusted: made by this package, e.g. an SVG plot or the viewer)."""
        self._parts.append(fragment)
        return self

    def viewer(self, meshes, trajectory=None, frustums=None, up=None, height: int = 560) -> HtmlReport:
        """The interactive mesh viewer (:func:`simplerecon.viz.viewer.viewer_html` arguments)."""
        return self.raw(viewer_html(meshes, trajectory, frustums, up, height))

    def link(self, href: str, text: str) -> HtmlReport:
        """A paragraph with a link to ``href`` (e.g. a file next to the report)."""
        self._parts.append(f'<p><a href="{html.escape(href)}">{html.escape(text)}</a></p>')
        return self

    def render(self) -> str:
        """The complete HTML document as a string."""
        t = html.escape(self.title)
        return (
            f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{t}</title>'
            '<meta name="viewport" content="width=device-width,initial-scale=1">'
            f"<style>{_CSS}</style></head><body><h1>{t}</h1>\n" + "\n".join(self._parts) + "\n</body></html>\n"
        )

    def write(self, path: str | os.PathLike) -> Path:
        """Write the report atomically; returns the path."""
        return atomic_write_bytes(path, self.render().encode("utf-8"))
