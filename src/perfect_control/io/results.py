"""Trajectories as CSV and JSON files a spreadsheet or a script can read.

One row per time step ``k = 0 ... steps``, with the columns::

    k, x1 ... xn, u1 ... unu, y1 ... yny, y_ref1 ... y_refny

``u(k)`` exists for ``k < steps`` only, so the ``u`` cells of the last row
are empty in CSV (``null`` in JSON, NaN in pandas). The JSON file also keeps
the delay, the input history before the start and free-form metadata (plant,
controller), so :func:`read_trajectory` gives back the same
:class:`~perfect_control.Trajectory`.

The table itself (:func:`trajectory_columns`, :func:`trajectory_table`) is
built in :mod:`perfect_control.core.simulate`, next to the trajectory, and is
importable from here too; this module only reads and writes files.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import as_history, as_positive_int
from ..core.simulate import Trajectory, trajectory_columns, trajectory_table
from ..errors import InvalidParameterError, InvalidTypeError, PerfectControlError
from .atomic import atomic_write

__all__ = [
    "TRAJECTORY_FORMATS",
    "trajectory_columns",
    "trajectory_table",
    "write_trajectory",
    "read_trajectory",
]

#: File suffixes :func:`write_trajectory` understands.
TRAJECTORY_FORMATS = (".csv", ".json")
_JSON_FORMAT = "perfect-control trajectory 1"


def _suffix(path: Path, verb: str = "write a trajectory to") -> str:
    suffix = path.suffix.lower()
    if suffix not in TRAJECTORY_FORMATS:
        raise InvalidParameterError(
            f"cannot {verb} {str(path)!r}: the file name must end in {' or '.join(TRAJECTORY_FORMATS)}."
        )
    return suffix


def _json_value(value: Any) -> Any:
    """numpy numbers and arrays as JSON data; anything else is not JSON data."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON data")


def _checked_metadata(metadata: Any) -> dict[str, Any]:
    """``metadata`` as a dict that JSON can hold, or the package's error naming the entry that it cannot."""
    if metadata is None:
        return {}
    if not isinstance(metadata, Mapping):
        raise InvalidTypeError(
            f"metadata must be None or a mapping such as {{'plant': 'paper-c'}}, got {type(metadata).__name__}."
        )
    for key, value in metadata.items():
        if not isinstance(key, str):
            raise InvalidTypeError(f"metadata keys must be text, got the key {key!r}.")
        try:
            json.dumps(value, default=_json_value)
        except (TypeError, ValueError, RecursionError) as exc:
            raise InvalidTypeError(
                f"metadata[{key!r}] cannot be written as JSON ({exc}); use text, numbers, True/False, None, "
                "lists and mappings with text keys."
            ) from None
    return dict(metadata)


def write_trajectory(traj: Trajectory, path: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``traj`` to ``path`` (``.csv`` or ``.json``, chosen by the suffix).

    Numbers are written with 17 significant digits, so they read back exactly.
    ``metadata`` (plant name, controller, ...) goes into the JSON file only.
    """
    if not isinstance(traj, Trajectory):
        raise InvalidTypeError(f"traj must be a Trajectory (what simulate returns), got {type(traj).__name__}.")
    path = Path(path)
    suffix = _suffix(path)
    metadata = _checked_metadata(metadata)
    columns, table = trajectory_table(traj)
    if suffix == ".csv":  # written whole or not at all: an interrupted write leaves the old file
        with atomic_write(path, newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(columns)
            for row in table:
                writer.writerow([str(int(row[0]))] + ["" if math.isnan(v) else repr(float(v)) for v in row[1:]])
        return path
    doc = {
        "format": _JSON_FORMAT,
        "metadata": metadata,
        "delay": traj.delay,
        "dt": traj.dt,
        "u_history": traj.u_history.tolist(),
        "columns": columns,
        "rows": [[int(row[0])] + [None if math.isnan(v) else float(v) for v in row[1:]] for row in table],
    }
    text = json.dumps(doc, indent=1, default=_json_value) + "\n"
    with atomic_write(path) as fh:
        fh.write(text)
    return path


def _from_table(
    columns: list[str], table: np.ndarray, delay: int, u_history: np.ndarray | None, dt: float | None = None
) -> Trajectory:
    def block(prefix: str) -> np.ndarray:
        idx = [i for i, c in enumerate(columns) if c.startswith(prefix) and c[len(prefix) :].isdigit()]
        return table[:, idx]

    x, u, y, y_ref = block("x"), block("u")[:-1], block("y"), block("y_ref")
    if u_history is None:
        u_history = np.zeros((delay - 1, u.shape[1]))
    arrays = [
        np.ascontiguousarray(a) for a in (x, u, y, y_ref, np.asarray(u_history, dtype=float).reshape(-1, u.shape[1]))
    ]
    for a in arrays:
        a.setflags(write=False)
    if dt is None and "t" in columns and table.shape[0] > 1:
        dt = float(table[1, columns.index("t")])  # t = k dt, so the row k = 1 holds dt itself
    return Trajectory(*arrays, delay=delay, dt=dt)


def _unreadable(path: Path, problem: str) -> InvalidParameterError:
    return InvalidParameterError(
        f"{path}: not a readable trajectory file: {problem}. Read files that write_trajectory "
        "(or perfect-control simulate --out) wrote."
    )


def _cell(path: Path, value: Any, i: int, column: str) -> float:
    """One cell: a number, or empty (CSV ``""``, JSON ``null``) for a value never computed."""
    if value is None or value == "":
        return math.nan
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    raise _unreadable(path, f"row {i} (k = {i}), column {column!r} holds {value!r}, not a number")


def _checked_table(path: Path, columns: Any, rows: Any) -> tuple[list[str], np.ndarray]:
    """The header and the rows of a trajectory file as a float table, or the error saying what is wrong."""
    expected = "k, x1.., u1.., y1.., y_ref1.."
    if not isinstance(columns, list) or not all(isinstance(c, str) for c in columns) or columns[:1] != ["k"]:
        raise _unreadable(path, f"the header must be the columns {expected}, got {columns!r:.200}")
    counts = {p: sum(c.startswith(p) and c[len(p) :].isdigit() for c in columns) for p in ("x", "u", "y", "y_ref")}
    if min(counts.values()) == 0 or counts["y"] != counts["y_ref"]:
        raise _unreadable(path, f"the header must be the columns {expected}, got {', '.join(columns):.200}")
    if not isinstance(rows, list) or not rows:
        raise _unreadable(path, "it has no rows; a trajectory has one row per time step k = 0 ... steps")
    width = len(columns)
    for i, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != width:
            got = f"{len(row)} cells" if isinstance(row, list) else repr(row)
            raise _unreadable(path, f"row {i} has {got}, the header {width} columns")
    table = np.array([[_cell(path, v, i, c) for v, c in zip(row, columns)] for i, row in enumerate(rows)])
    return columns, table


def read_trajectory(path: str | Path, delay: int | None = None) -> tuple[Trajectory, dict[str, Any]]:
    """Read a file written by :func:`write_trajectory`; returns ``(trajectory, metadata)``.

    A JSON file carries its delay and input history. A CSV file does not:
    pass ``delay`` (the history is then taken as zeros) and the metadata is empty.

    Raises
    ------
    InvalidParameterError
        The file is not a trajectory file (empty, malformed, a header or a
        row that is not what :func:`write_trajectory` writes), naming the
        file and what is wrong; or a CSV file without ``delay``.
    OSError
        The file cannot be read (no such file, no permission).
    """
    path = Path(path)
    if _suffix(path, "read a trajectory from") == ".json":
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, RecursionError) as exc:  # malformed JSON or text, nesting deeper than the parser goes
            raise _unreadable(path, f"malformed JSON ({type(exc).__name__}: {str(exc):.200})") from None
        if not isinstance(doc, dict) or doc.get("format") != _JSON_FORMAT:
            raise InvalidParameterError(
                f"{path}: not a perfect-control trajectory file (no 'format': {_JSON_FORMAT!r})."
            )
        for key, kind in (("columns", list), ("rows", list), ("delay", int), ("u_history", list), ("metadata", dict)):
            if not isinstance(doc.get(key), kind) or isinstance(doc[key], bool):
                raise _unreadable(path, f"the key {key!r} is missing or not a {kind.__name__}")
        columns, table = _checked_table(path, doc["columns"], doc["rows"])
        history, dt = doc["u_history"], doc.get("dt")
    else:
        if delay is None:
            raise InvalidParameterError(f"{path}: a CSV trajectory does not record the delay; pass delay=d.")
        try:
            with path.open(newline="", encoding="utf-8") as fh:
                rows = list(csv.reader(fh))
        except (UnicodeDecodeError, csv.Error) as exc:
            raise _unreadable(path, f"not CSV text ({exc})") from None
        if not rows:
            raise _unreadable(path, "the file is empty")
        columns, table = _checked_table(path, rows[0], rows[1:])
        doc, history, dt = {"delay": delay, "metadata": {}}, None, None
    try:
        d = as_positive_int(doc["delay"], "delay")
        nu = sum(c.startswith("u") and c[1:].isdigit() for c in columns)
        if history is not None:
            history = as_history(history, "u_history", d - 1, nu)
        return _from_table(columns, table, d, history, dt), doc["metadata"]
    except PerfectControlError as exc:
        raise _unreadable(path, str(exc).rstrip(".")) from None
