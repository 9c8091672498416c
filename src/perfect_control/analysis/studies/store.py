"""A study's results on disk: one part file per finished batch, read back as one tidy table.

Layout of a results folder::

    results/
        study.toml          the study definition as run (copied at the start of every run)
        parts/
            part-<time_ns>-<pid>-<seq>.parquet   (or .csv): the rows of one finished batch

Every part is written to a temporary file in ``parts/`` and moved into place with
:func:`os.replace` (atomic on POSIX and Windows), so a part is either whole or
absent: a run stopped at any moment (Ctrl-C, SIGKILL of the driver, a lost
worker) leaves only complete parts behind, plus at most a stray ``.tmp`` file
that is ignored. :func:`read_results` concatenates the parts and keeps one row
per ``cell_id`` (the newest part wins), so a cell that two runs both finished
is counted once; :func:`done_cells` is the set a rerun skips.

Columns: :data:`COLUMNS` (name -> type), in that order. :data:`RUN_COLUMNS`
are the ones that depend on the run rather than the cell (timings, the worker,
cache hits); every other column is the same whoever runs the cell.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from ...errors import InvalidParameterError
from ...io.atomic import atomic_write

__all__ = ["COLUMNS", "RUN_COLUMNS", "FORMATS", "write_part", "read_results", "done_cells", "part_files",
           "atomic_write_bytes", "default_format"]

#: Every column of a row and its type ("str", "int", "float", "bool").
COLUMNS: dict[str, str] = {
    # the cell: its id, its full definition (JSON) and readable inputs
    "cell_id": "str", "definition": "str", "plant_kind": "str", "plant": "str", "plant_index": "int",
    "n": "int", "nu": "int", "ny": "int", "delay": "int", "rank_B": "int", "rank_CB": "int",
    "controller": "str", "controller_kind": "str", "solver": "str", "formulation": "str", "horizon": "int",
    "scenario": "str", "mode": "str", "mismatch": "float", "noise": "float", "disturbance": "float",
    "seed": "int", "steps": "int",
    # the outcome
    "status": "str", "error": "str", "verdict": "str", "message": "str", "compared_steps": "int",
    "failed_step": "float",
    # agreement with the law (analysis.agreement)
    "max_du": "float", "max_du_kernel": "float", "max_du_range": "float", "max_dy": "float",
    "cost_difference": "float", "max_u_law": "float", "max_r": "float",
    # the closed loop
    "cost": "float", "cost_law": "float", "energy": "float", "peak_u": "float", "bound_violation": "float",
    "spectral_radius": "float", "spectral_radius_true": "float", "settling_step": "float",
    # the solver
    "solver_status": "str", "iterations": "float", "error_estimate": "float",
    # the run (not part of the cell's result)
    "time_per_step": "float", "build_time": "float", "cell_time": "float", "cache_hit": "bool", "worker": "str",
}

#: Columns that depend on who ran the cell, and when.
RUN_COLUMNS = ("time_per_step", "build_time", "cell_time", "cache_hit", "worker")

FORMATS = ("parquet", "csv")

_DEFAULTS = {"str": "", "int": -1, "float": math.nan, "bool": False}


def default_format() -> str:
    """``"parquet"`` when pyarrow is installed, else ``"csv"``."""
    try:
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return "csv"
    return "parquet"


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` whole or not at all (:func:`perfect_control.io.atomic.atomic_write`)."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def _typed(rows: Iterable[Mapping[str, Any]]) -> dict[str, list]:
    cols: dict[str, list] = {name: [] for name in COLUMNS}
    for row in rows:
        for name, kind in COLUMNS.items():
            value = row.get(name, _DEFAULTS[kind])
            if value is None:
                value = _DEFAULTS[kind]
            cols[name].append({"str": str, "int": int, "float": float, "bool": bool}[kind](value))
    return cols


def _table_bytes(rows: list[Mapping[str, Any]], fmt: str) -> bytes:
    cols = _typed(rows)
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        types = {"str": pa.string(), "int": pa.int64(), "float": pa.float64(), "bool": pa.bool_()}
        schema = pa.schema([(name, types[kind]) for name, kind in COLUMNS.items()])
        sink = pa.BufferOutputStream()
        pq.write_table(pa.table(cols, schema=schema), sink)
        return sink.getvalue().to_pybytes()
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(list(COLUMNS))
    for values in zip(*cols.values()):
        w.writerow([repr(v) if isinstance(v, float) else v for v in values])
    return buf.getvalue().encode("utf-8")


def write_part(out: str | Path, rows: list[Mapping[str, Any]], fmt: str, seq: int = 0) -> Path:
    """Write one finished batch's rows as a new part file, atomically; returns its path."""
    if fmt not in FORMATS:
        raise InvalidParameterError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}.")
    parts = Path(out) / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    name = f"part-{time.time_ns():020d}-{os.getpid()}-{seq:06d}.{fmt}"
    return atomic_write_bytes(parts / name, _table_bytes(rows, fmt))


def part_files(out: str | Path) -> list[Path]:
    """The finished part files, oldest first (names sort by time)."""
    parts = Path(out) / "parts"
    if not parts.is_dir():
        return []
    return sorted(p for p in parts.iterdir() if p.suffix in (".parquet", ".csv") and p.name.startswith("part-"))


def _read_part(path: Path):
    import pandas as pd

    if path.suffix == ".parquet":
        return pd.read_parquet(path)
    dtypes = {name: {"str": str, "int": "int64", "float": "float64", "bool": str}[k] for name, k in COLUMNS.items()}
    frame = pd.read_csv(path, dtype=dtypes, keep_default_na=False, na_values={n: ["nan"] for n in dtypes
                                                                               if COLUMNS[n] == "float"})
    for name, kind in COLUMNS.items():
        if kind == "bool":
            frame[name] = frame[name] == "True"
    return frame


def read_results(out: str | Path, *, dedupe: bool = True):
    """All rows of a results folder as a ``pandas.DataFrame`` (columns :data:`COLUMNS`).

    With ``dedupe`` (the default) one row per ``cell_id``: the one in the newest part.
    """
    import pandas as pd

    frames = [_read_part(p) for p in part_files(out)]
    if not frames:
        return pd.DataFrame({name: pd.Series(dtype=_pandas_dtype(kind)) for name, kind in COLUMNS.items()})
    frame = pd.concat(frames, ignore_index=True)
    if dedupe:
        frame = frame.drop_duplicates("cell_id", keep="last").reset_index(drop=True)
    return frame


def _pandas_dtype(kind: str) -> str:
    return {"str": "object", "int": "int64", "float": "float64", "bool": "bool"}[kind]


def done_cells(out: str | Path, *, include_errors: bool = True) -> set[str]:
    """The ids of the cells already in the folder (without the failed ones unless ``include_errors``)."""
    frame = read_results(out)
    if not include_errors:
        frame = frame[frame["status"] == "ok"]
    return set(frame["cell_id"])
