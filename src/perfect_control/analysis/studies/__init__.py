"""Comparison studies at scale: plant families x controllers x scenarios x seeds, run on an engine.

A study is data (:class:`Study`, from a TOML file with :func:`load_study` or a mapping with
:meth:`Study.from_dict`); each of its cells is a closed loop (or a per-state comparison)
reduced to one row of metrics (:func:`run_cell`; :func:`rerun_cell` runs a stored row's
cell again). :func:`run_study` runs the cells in this process, on local processes or on
Dask, writes one part file per finished batch and resumes where a previous run stopped;
:func:`read_results` reads the rows back (one per cell), :func:`summarize` tabulates them
against tolerances and :mod:`.plots` draws them.

Modules: :mod:`.spec` (the definition and its cells), :mod:`.cell` (one cell),
:mod:`.store` (the results folder), :mod:`.engine` (the engines), :mod:`.summary`,
:mod:`.plots`.
"""

from .cell import rerun_cell, run_cell
from .engine import StudyInterrupted, StudyRun, run_study
from .spec import Cell, Study, StudyError, cell_id, load_study
from .store import COLUMNS, RUN_COLUMNS, read_results

__all__ = [
    "Study",
    "Cell",
    "StudyError",
    "load_study",
    "cell_id",
    "run_cell",
    "rerun_cell",
    "run_study",
    "StudyRun",
    "StudyInterrupted",
    "read_results",
    "COLUMNS",
    "RUN_COLUMNS",
]
