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

from ..core.simulate import Trajectory, trajectory_columns, trajectory_table
from ..errors import InvalidParameterError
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


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in TRAJECTORY_FORMATS:
        raise InvalidParameterError(
            f"cannot write a trajectory to {str(path)!r}: the file name must end in {' or '.join(TRAJECTORY_FORMATS)}."
        )
    return suffix


def write_trajectory(traj: Trajectory, path: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``traj`` to ``path`` (``.csv`` or ``.json``, chosen by the suffix).

    Numbers are written with 17 significant digits, so they read back exactly.
    ``metadata`` (plant name, controller, ...) goes into the JSON file only.
    """
    path = Path(path)
    suffix = _suffix(path)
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
        "metadata": dict(metadata or {}),
        "delay": traj.delay,
        "u_history": traj.u_history.tolist(),
        "columns": columns,
        "rows": [[int(row[0])] + [None if math.isnan(v) else float(v) for v in row[1:]] for row in table],
    }
    text = json.dumps(doc, indent=1) + "\n"
    with atomic_write(path) as fh:
        fh.write(text)
    return path


def _from_table(columns: list[str], table: np.ndarray, delay: int, u_history: np.ndarray | None) -> Trajectory:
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
    return Trajectory(*arrays, delay=delay)


def read_trajectory(path: str | Path, delay: int | None = None) -> tuple[Trajectory, dict[str, Any]]:
    """Read a file written by :func:`write_trajectory`; returns ``(trajectory, metadata)``.

    A JSON file carries its delay and input history. A CSV file does not:
    pass ``delay`` (the history is then taken as zeros) and the metadata is empty.
    """
    path = Path(path)
    if _suffix(path) == ".json":
        doc = json.loads(path.read_text(encoding="utf-8"))
        if doc.get("format") != _JSON_FORMAT:
            raise InvalidParameterError(
                f"{path}: not a perfect-control trajectory file (no 'format': {_JSON_FORMAT!r})."
            )
        table = np.array([[np.nan if v is None else v for v in row] for row in doc["rows"]], dtype=float)
        traj = _from_table(doc["columns"], table, int(doc["delay"]), np.array(doc["u_history"], dtype=float))
        return traj, doc["metadata"]
    if delay is None:
        raise InvalidParameterError(f"{path}: a CSV trajectory does not record the delay; pass delay=d.")
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    table = np.array([[float(v) if v != "" else np.nan for v in row] for row in rows[1:]], dtype=float)
    return _from_table(rows[0], table, int(delay), None), {}
