"""One plain-text table formatter for every command and benchmark."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["format_table", "format_value"]


def format_value(v: Any, digits: int = 4) -> str:
    """A table cell: None / non-finite as "-", floats with ``digits`` decimals (1 when >= 100)."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float) or type(v).__name__.startswith("float"):
        v = float(v)
        if not math.isfinite(v):
            return "-"
        return f"{v:.{digits}f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def format_table(
    rows: Sequence[dict[str, Any]],
    columns: Sequence[str] | None = None,
    digits: int = 4,
    markdown: bool = False,
    titles: dict[str, str] | None = None,
) -> str:
    """A table, one row per dict; first column left-aligned, the others right-aligned.

    ``columns`` default: every key in order of first appearance. Missing cells print as "-";
    strings are printed as they are (format numbers beforehand for other precisions).
    ``markdown``: a GitHub-flavoured Markdown table instead of plain text. ``titles`` renames
    column headers.
    """
    if not rows:
        return "(empty)"
    columns = list(columns or dict.fromkeys(k for r in rows for k in r))
    heads = [(titles or {}).get(c, c) for c in columns]
    cells = [[format_value(r.get(c), digits) for c in columns] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(heads) + " |", "|---|" + "---:|" * (len(heads) - 1)]
        return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in cells])
    columns = heads
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    header = "  ".join(c.ljust(w) for c, w in zip(columns, widths))
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(v.rjust(w) if i else v.ljust(w) for i, (v, w) in enumerate(zip(row, widths))) for row in cells]
    return "\n".join([header, sep, *body])
