"""The paper's three examples end to end: diagnosis, closed loop, summary, figures.

For each example of Section V the law runs twice, with ``y_ref = 0`` (Figs.
2, 4, 6: deadbeat after d steps) and with a constant non-zero reference
(Figs. 1, 3, 5). The paper does not state its non-zero reference; we use
``y_ref = REFERENCE_LEVEL * [1, 1, ..., 1]``. By Theorem 1 it is not reached;
in the three examples ``rank CB = rank C`` (``= 2``), so ``range(CB) = range(C)``
and the outputs settle after d steps at its orthogonal projection onto
``range(C)``. That is a property of these plants, not of every non-full-rank
plant: when ``rank CB < rank C`` the output settles elsewhere in general (see
:mod:`perfect_control.core.diagnosis`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.examples import PAPER_EXAMPLES, paper_example
from ..core.law import PerfectControl
from ..core.simulate import Trajectory, simulate
from ..io.atomic import atomic_write
from ..tables import format_table, write_csv

__all__ = [
    "REFERENCE_LEVEL",
    "ExampleRun",
    "run_paper_examples",
    "format_summary",
    "figure_caption",
    "write_paper_outputs",
]

REFERENCE_LEVEL = 1.0
#: Figure numbers of the paper: (example, zero reference) -> figure.
FIGURE_NUMBER = {("A", False): 1, ("A", True): 2, ("B", False): 3, ("B", True): 4, ("C", False): 5, ("C", True): 6}
#: The fields of :class:`ExampleRun` in ``summary.csv`` (``name`` is written as ``example``), floats at full precision.
SUMMARY_CSV_COLUMNS = (
    "name",
    "delay",
    "rank_CB",
    "theorem_conditions",
    "deadbeat_steps",
    "max_pole_magnitude",
    "zero_ref_max_output",
    "projection_error",
    "reference_gap",
)


@dataclass(frozen=True)
class ExampleRun:
    """One example's two closed-loop runs and the figures of merit measured on them.

    ``zero_ref_max_output`` is ``max |y(k)|`` over ``k >= d`` with ``y_ref = 0``
    (the paper: zero). ``projection_error`` is ``max |y(k) - P y_ref|`` over
    ``k >= d`` with ``P`` the projector onto ``range(CB)`` (zero when
    ``rank CB = rank C``, as in the three examples), and ``reference_gap`` is
    ``max |y(k) - y_ref|`` there (Theorem 1: not zero).
    """

    name: str
    case: str
    delay: int
    rank_CB: int
    theorem_conditions: bool
    deadbeat_steps: int | None
    max_pole_magnitude: float
    zero_reference: Trajectory
    nonzero_reference: Trajectory
    zero_ref_max_output: float
    projection_error: float
    reference_gap: float


def run_paper_examples(steps: int = 12, level: float = REFERENCE_LEVEL) -> list[ExampleRun]:
    """Run the law on examples A, B and C with ``y_ref = 0`` and ``y_ref = level * 1``."""
    runs = []
    for name in PAPER_EXAMPLES:
        plant, x0 = paper_example(name)
        diag = plant.diagnose()
        law = PerfectControl(plant)
        d = plant.delay
        y_ref = np.full(plant.ny, level)
        zero = simulate(plant, law, x0, steps)
        nonzero = simulate(plant, law, x0, steps, y_ref=y_ref)
        settled = diag.output_projector @ y_ref
        runs.append(
            ExampleRun(
                name=name,
                case=diag.case,
                delay=d,
                rank_CB=diag.rank_CB,
                theorem_conditions=diag.theorem_conditions,
                deadbeat_steps=law.deadbeat_steps(),
                max_pole_magnitude=float(np.abs(law.closed_loop_poles()).max()),
                zero_reference=zero,
                nonzero_reference=nonzero,
                zero_ref_max_output=float(np.abs(zero.y[d:]).max()),
                projection_error=float(np.abs(nonzero.y[d:] - settled).max()),
                reference_gap=float(np.abs(nonzero.y[d:] - y_ref).max()),
            )
        )
    return runs


def format_summary(runs: list[ExampleRun]) -> str:
    """A plain-text table of the runs, one row per example."""
    head = (
        "example",
        "nu x ny",
        "d",
        "rank CB",
        "Thm 2",
        "deadbeat in",
        "max|pole|",
        "y_ref=0: max|y|, k>=d",
        "y_ref!=0: max|y-Py_ref|",
        "max|y-y_ref|",
    )
    rows = []
    for r in runs:
        t = r.zero_reference
        rows.append(
            (
                r.name,
                f"{t.u.shape[1]} x {t.y.shape[1]}",
                str(r.delay),
                str(r.rank_CB),
                "yes" if r.theorem_conditions else "no",
                "-" if r.deadbeat_steps is None else f"{r.deadbeat_steps} steps",
                "0 (nilpotent)" if r.deadbeat_steps is not None else f"{r.max_pole_magnitude:.1e}",
                f"{r.zero_ref_max_output:.1e}",
                f"{r.projection_error:.1e}",
                f"{r.reference_gap:.3f}",
            )
        )
    legend = (
        "Thm 2: rank B = rank C = n (the paper's conditions for a deadbeat loop); deadbeat in: steps until "
        "the closed loop's state is zero",
        "max|pole|: largest closed-loop pole magnitude; 0 (nilpotent): all poles are zero, the computed ones "
        "(up to ~1e-6) are rounding of zero poles",
        "y_ref=0: max|y|, k>=d: the output from the delay on, reference zero; y_ref!=0: the output's distance "
        "from P y_ref,",
        "  P = C C^+ the projection onto range(C), where the output settles; max|y-y_ref|: the gap to y_ref "
        "itself (Theorem 1: not zero)",
    )
    return format_table(head, rows) + "\n" + "\n".join(legend)


def figure_caption(run: ExampleRun, zero_reference: bool, level: float = REFERENCE_LEVEL) -> str:
    """The caption of the paper's figure for ``run``: example, sizes, delay, and the reference used.

    The paper does not give its non-zero reference; the caption says which one we chose.
    """
    t = run.zero_reference
    nu, ny = t.u.shape[1], t.y.shape[1]
    rel = "<" if nu < ny else ("=" if nu == ny else ">")
    number = FIGURE_NUMBER[(run.name, zero_reference)]
    head = f"Fig. {number}: example {run.name} (nu = {nu} {rel} ny = {ny}, rank CB = {run.rank_CB}, d = {run.delay})"
    if zero_reference:
        return f"{head}, y_ref = 0:\nevery output is zero from k = d = {run.delay} on"
    return (
        f"{head},\ny_ref = {level:g} on every output (our choice; the paper gives no value): "
        f"not reached,\noutputs settle from k = d at its projection onto range(C) (here rank CB = rank C)"
    )


def write_paper_outputs(
    runs: list[ExampleRun], out_dir, level: float = REFERENCE_LEVEL, progress: Callable[[], None] | None = None
) -> list[Path]:
    """Write Figures 1-6 (PNG) and ``summary.txt`` / ``summary.csv`` into ``out_dir``.

    ``summary.csv`` has the columns :data:`SUMMARY_CSV_COLUMNS`, floats at full
    precision and an empty ``deadbeat_steps`` for a loop that is not deadbeat.

    ``level`` is the reference the runs were made with (for the captions);
    ``progress`` is called once per figure written.
    """
    from ..plotting import plot_trajectory, save_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for r in runs:
        for zero, traj in ((False, r.nonzero_reference), (True, r.zero_reference)):
            number = FIGURE_NUMBER[(r.name, zero)]
            fig = plot_trajectory(traj, title=figure_caption(r, zero, level))
            path = out / f"fig{number}_example_{r.name}_{'zero' if zero else 'nonzero'}_reference.png"
            written.append(save_figure(fig, path))
            if progress is not None:
                progress()
    summary = out / "summary.txt"
    with atomic_write(summary) as fh:
        fh.write(format_summary(runs) + "\n")
    columns = SUMMARY_CSV_COLUMNS
    csv = write_csv(out / "summary.csv", ["example", *columns[1:]], [[getattr(r, c) for c in columns] for r in runs])
    return written + [summary, csv]
