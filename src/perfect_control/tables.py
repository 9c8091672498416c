"""Tables as text: fixed-width for the terminal, Markdown for reports, CSV at full precision.

The one formatter behind the agreement report, the paper summary, the horizon
study, the console script and the comparison programs. A table is a sequence
of headers and a sequence of rows, one cell per header; text tables and
Markdown take strings (format numbers first, e.g. with :func:`format_number`),
CSV takes the raw values.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DimensionError, InvalidParameterError
from .io.atomic import atomic_write

__all__ = ["format_table", "markdown_table", "write_csv", "csv_value", "format_number", "format_seconds"]

_ALIGN = {"<": str.ljust, ">": str.rjust}


def _check(headers: Sequence[str], rows: Sequence[Sequence[Any]], align: str | None) -> str:
    """The alignment string (one ``<`` or ``>`` per column) after checking the row lengths."""
    m = len(headers)
    for i, row in enumerate(rows):
        if len(row) != m:
            raise DimensionError(
                f"table row {i} has {len(row)} cells but there are {m} headers {list(headers)}; "
                "give one cell per header."
            )
    align = "<" * m if align is None else align
    if len(align) != m or set(align) - set(_ALIGN):
        raise InvalidParameterError(
            f"align must be one '<' (left) or '>' (right) per column ({m} columns), got {align!r}."
        )
    return align


def format_table(headers: Sequence[str], rows: Sequence[Sequence[str]], align: str | None = None) -> str:
    """A fixed-width text table: the headers, a rule of dashes, the rows.

    Every column is as wide as its widest cell (header included), columns are
    separated by two spaces, and trailing spaces are dropped.

    Parameters
    ----------
    headers:
        One title per column.
    rows:
        The rows, each with one string per column.
    align:
        ``None`` (every column left-aligned) or one character per column,
        ``"<"`` left or ``">"`` right, e.g. ``"<>>"`` for a label and two numbers.

    Raises
    ------
    DimensionError
        A row with a different number of cells than ``headers``.
    InvalidParameterError
        ``align`` of the wrong length or with another character.
    """
    align = _check(headers, rows, align)
    cells = [[str(c) for c in headers], *([str(c) for c in row] for row in rows)]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]

    def line(row: Sequence[str]) -> str:
        return "  ".join(_ALIGN[a](c, w) for c, w, a in zip(row, widths, align)).rstrip()

    return "\n".join([line(cells[0]), line(["-" * w for w in widths]), *(line(r) for r in cells[1:])])


def _markdown_cell(text: Any) -> str:
    """Text safe inside a Markdown table cell: pipes escaped, one line."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]], align: str | None = None) -> str:
    """A Markdown pipe table (pipes in cells escaped, line breaks folded); ``align`` as in :func:`format_table`."""
    align = _check(headers, rows, align)
    rule = "|" + "".join("---|" if a == "<" else "--:|" for a in align)
    lines = ["| " + " | ".join(_markdown_cell(h) for h in headers) + " |", rule]
    lines += ["| " + " | ".join(_markdown_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def csv_value(value: Any) -> Any:
    """A value as a CSV cell: floats (numpy's too) at full precision (``repr``: read back exactly), ``None`` empty."""
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return value


def write_csv(path, headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    """Write ``headers`` and ``rows`` (raw values, see :func:`csv_value`) as a CSV file; returns its path.

    The parent folder is created when missing.
    """
    _check(headers, rows, None)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, newline="") as fh:  # whole or not at all
        writer = csv.writer(fh)
        writer.writerow(headers)
        writer.writerows([csv_value(v) for v in row] for row in rows)
    return path


def format_number(value: float | None, spec: str = ".2e") -> str:
    """``format(value, spec)``, or ``"-"`` for ``None`` and NaN (nothing measured)."""
    if value is None or math.isnan(value):
        return "-"
    return format(value, spec)


def format_seconds(seconds: float | None) -> str:
    """A duration for a table: ``"12.3 us"`` below a millisecond, ``"4.56 ms"`` above, ``"-"`` for NaN."""
    if seconds is None or math.isnan(seconds):
        return "-"
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} us"
    return f"{seconds * 1e3:.2f} ms"
