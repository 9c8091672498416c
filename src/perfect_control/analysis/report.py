"""The agreement report: one row per controller, measured against the reference.

:func:`perfect_control.analysis.agreement.compare_runs` and
:func:`~perfect_control.analysis.agreement.compare_at_states` return an
:class:`AgreementReport` of :class:`AgreementRow`; the measurements and their
mathematics are described in :mod:`perfect_control.analysis.agreement`, the verdicts
in :mod:`perfect_control.analysis.verdicts`. Norms are Euclidean.
"""

from __future__ import annotations

from dataclasses import astuple, dataclass, field, fields
from pathlib import Path
from typing import Any

from ..tables import format_number, format_seconds, format_table, markdown_table, write_csv
from .closed_loop import ClosedLoopMetrics, metrics_legend, metrics_table, settings_text
from .verdicts import FAILED, REJECTED, AgreementTolerance

__all__ = ["AgreementRow", "AgreementReport"]


@dataclass(frozen=True)
class AgreementRow:
    """One controller compared with the reference.

    Attributes
    ----------
    controller:
        The name it was given.
    verdict:
        One of :data:`VERDICTS`.
    steps:
        Questions answered (for a rejected or failed controller: before the failure).
    max_du:
        ``max_k ||u(k) - u_law(k)||`` (the law asked the same question).
    max_dy:
        ``max_k ||y(k+d) - y_law(k+d)|| = max_k ||M du(k)||``.
    max_du_kernel, max_du_range:
        ``max_k`` of the norms of the parts of ``du(k)`` in ``ker(CB)`` and in ``range(CB^T)``.
    cost_difference:
        ``J(u) - J(u_law)`` at the step where its magnitude is largest (signed:
        negative means the controller found a lower cost than the reference).
    max_cost_law:
        ``max_k J(u_law(k))``: the cost the law leaves (zero when every ``r`` is in ``range(CB)``).
    max_u_law:
        ``max_k ||u_law(k)||``, the scale of ``du``.
    max_r:
        ``max_k ||y_ref(k+d) - f(k)||``, the right-hand side of the one-step
        problem; ``max_r**2`` is the scale of the cost (``J(0) = ||r||^2``), and
        ``max_r`` enters bounds such as the Tikhonov bias ``eps ||r|| / sigma_r^3``.
    run_max_du, run_max_dy:
        ``mode="closed-loop"`` only: ``max_k ||u(k) - u_run(k)||`` and
        ``max_k ||y(k) - y_run(k)||`` against the reference's own closed-loop
        run; ``None`` otherwise.
    time_per_step, time_max:
        Mean and largest wall time of one ``control`` call, seconds.
    solver:
        The solver's name when the controller reports one ("" otherwise).
    status:
        The solver statuses seen, with counts when they vary ("" when none).
    iterations:
        The largest iteration count reported, or ``None``.
    message:
        For a rejected or failed controller: the exception type and message.
    failed_step:
        The step at which it was rejected or failed, or ``None``.
    formulation_error_bound:
        The largest own error bound of the controller's formulation over the
        compared answers (``OneStepQP.last_step``), ``None`` when it reports none.
    note:
        ``"formulation loses accuracy: bound X > tolerance Y"`` when that bound
        exceeds the ``du`` tolerance ("" otherwise).
    """

    controller: str
    verdict: str
    steps: int
    max_du: float
    max_dy: float
    max_du_kernel: float
    max_du_range: float
    cost_difference: float
    max_cost_law: float
    max_u_law: float
    max_r: float
    run_max_du: float | None
    run_max_dy: float | None
    time_per_step: float
    time_max: float
    solver: str
    status: str
    iterations: int | None
    message: str
    failed_step: int | None
    formulation_error_bound: float | None = None
    note: str = ""

    @property
    def answered(self) -> bool:
        """The controller answered every question (verdict neither rejected nor failed)."""
        return self.verdict not in (REJECTED, FAILED)


#: The columns of the text and Markdown tables: (field, title); norms are Euclidean.
_TEXT_COLUMNS: tuple[tuple[str, str], ...] = (
    ("controller", "controller"),
    ("verdict", "verdict"),
    ("max_du", "max|du|"),
    ("max_dy", "max|dy|"),
    ("max_du_kernel", "du in ker(CB)"),
    ("max_du_range", "du in range(CB')"),
    ("cost_difference", "J - J_law"),
    ("run_max_dy", "run max|dy|"),
    ("time_per_step", "time/step"),
    ("solver", "solver"),
    ("status", "status"),
)


#: What the column titles mean, printed under the tables (each entry names its column).
_LEGEND = (
    "du = u - u_law and dy = y(k+d) - y_law(k+d): the controller against the law asked at the same state; "
    "max over the steps, Euclidean norms",
    "du in ker(CB): the part of du that CB maps to zero (another minimiser: same y(k+d)); "
    "du in range(CB'): the part that changes y(k+d)",
    "J - J_law: cost J = ||y(k+d) - y_ref||^2 minus the law's, at the step where it is largest "
    "(negative: lower than the law's)",
    "time/step: mean wall time of one control call",
)
_RUN_LEGEND = "run max|dy|: largest output difference from the law's own closed-loop run"


def _cell(value: Any, name: str) -> str:
    if value is None:
        return "-"
    if name == "time_per_step":
        return format_seconds(value)
    if isinstance(value, float):
        return format_number(value)
    return str(value)


@dataclass(frozen=True)
class AgreementReport:
    """The table of an agreement study: one :class:`AgreementRow` per controller.

    Prints as a text table (``str``), and saves with :meth:`to_csv` and
    :meth:`to_markdown`. ``report["name"]`` is the row of that controller.

    Attributes
    ----------
    plant:
        The plant's name (or repr).
    reference:
        The reference controller's name (``"law"``: :class:`PerfectControl`).
    mode:
        ``"states"``, ``"along"`` or ``"closed-loop"`` (see the module docstring).
    steps:
        Questions asked of each controller.
    rank_CB, sigma_r:
        The rank of ``C B`` and its smallest non-zero singular value.
    tolerance:
        The thresholds the verdicts were decided with.
    reference_time_per_step:
        Mean wall time of one ``control`` call of the reference, seconds.
    rows:
        One row per controller, in the order given.
    closed_loop:
        ``mode="closed-loop"``: the
        :class:`~perfect_control.analysis.closed_loop.ClosedLoopMetrics` of the
        reference's run first, then of every controller whose run completed
        (empty otherwise).
    cost_weights:
        The weights ``Q``, ``R``, ``R_delta`` of the closed-loop cost as given
        (absent: ``Q = I``, ``R = R_delta = 0``).
    """

    plant: str
    reference: str
    mode: str
    steps: int
    rank_CB: int
    sigma_r: float
    tolerance: AgreementTolerance
    reference_time_per_step: float
    rows: tuple[AgreementRow, ...] = field(default_factory=tuple)
    closed_loop: tuple[ClosedLoopMetrics, ...] = field(default_factory=tuple)
    cost_weights: dict[str, Any] = field(default_factory=dict)

    def metrics(self, name: str) -> ClosedLoopMetrics:
        """The closed-loop metrics of the run of controller ``name`` (the reference's too)."""
        for m in self.closed_loop:
            if m.controller == name:
                return m
        names = [m.controller for m in self.closed_loop]
        raise KeyError(f"no closed-loop run of {name!r} in this report; it has {names}.")

    def closed_loop_text(self) -> list[str]:
        """The closed-loop table, its legend and each controller's settings, as lines (empty without runs)."""
        if not self.closed_loop:
            return []
        lines = ["closed loop (every run from the same x0 and reference):"]
        lines.append(format_table(*metrics_table(self.closed_loop)))
        lines += metrics_legend(self.closed_loop, self.cost_weights)
        lines += [f"settings of {m.controller}: {settings_text(m.settings)}" for m in self.closed_loop]
        return lines

    def __len__(self) -> int:
        return len(self.rows)

    def __iter__(self):
        return iter(self.rows)

    def __getitem__(self, name: str) -> AgreementRow:
        for row in self.rows:
            if row.controller == name:
                return row
        raise KeyError(f"no controller named {name!r} in this report; it has {[r.controller for r in self.rows]}.")

    @property
    def verdicts(self) -> dict[str, str]:
        """``{controller: verdict}``."""
        return {row.controller: row.verdict for row in self.rows}

    # ------------------------------------------------------------------ output
    def header(self) -> str:
        """The lines above the table: what was compared, and the tolerance."""
        where = {
            "states": "at given states",
            "along": "along the reference's closed-loop run",
            "closed-loop": "each in its own closed loop, reference asked at the same states",
        }[self.mode]
        return (
            f"Agreement with {self.reference!r} on {self.plant}: {where}, {self.steps} step(s); "
            f"rank CB = {self.rank_CB}, smallest non-zero singular value sigma_r = {self.sigma_r:.3g}; "
            f"{self.reference} takes {format_seconds(self.reference_time_per_step)} per step\n"
            f"tolerance: {self.tolerance.describe()} ({self.tolerance.reason})"
        )

    def _table_cells(self) -> tuple[list[str], list[list[str]]]:
        columns = [(n, t) for n, t in _TEXT_COLUMNS if n != "run_max_dy" or self.mode == "closed-loop"]
        heads = [t for _, t in columns]
        body = [[_cell(getattr(row, n), n) for n, _ in columns] for row in self.rows]
        return heads, body

    def legend(self) -> list[str]:
        """The lines that define the table's column titles."""
        extra = [_RUN_LEGEND] if self.mode == "closed-loop" else []
        return [*_LEGEND[:3], *extra, _LEGEND[3]]

    def _notes(self) -> list[str]:
        notes = [
            f"{row.controller}: {row.verdict} at step {row.failed_step}: {row.message}"
            for row in self.rows
            if row.message
        ]
        return notes + [f"{row.controller}: {row.note}" for row in self.rows if row.note]

    def __str__(self) -> str:
        lines = [self.header(), format_table(*self._table_cells()), *self.legend()]
        if self.closed_loop:
            lines += ["", *self.closed_loop_text()]
        notes = self._notes()
        if notes:
            lines.append("notes:")
            lines += [f"  {n}" for n in notes]
        return "\n".join(lines)

    def to_markdown(self) -> str:
        """A Markdown section: the header as text, the table, the notes of rejected/failed rows."""
        lines = [line + "  " for line in self.header().splitlines()]
        lines += ["", markdown_table(*self._table_cells()), "", *(f"- {line}" for line in self.legend())]
        if self.closed_loop:
            lines += ["", "Closed loop (every run from the same x0 and reference):", ""]
            lines += [markdown_table(*metrics_table(self.closed_loop)), ""]
            lines += [f"- {line}" for line in metrics_legend(self.closed_loop, self.cost_weights)]
            lines += [f"- settings of {m.controller}: {settings_text(m.settings)}" for m in self.closed_loop]
        notes = self._notes()
        if notes:
            lines += ["", *(f"- {n}" for n in notes)]
        return "\n".join(lines) + "\n"

    def to_csv(self, path) -> Path:
        """Write every field of every row, with plant, reference and mode columns; returns the path.

        Floats are written at full precision, ``None`` as an empty cell.
        """
        headers = ["plant", "reference", "mode", *(f.name for f in fields(AgreementRow))]
        return write_csv(path, headers, [[self.plant, self.reference, self.mode, *astuple(row)] for row in self.rows])

    def closed_loop_to_csv(self, path) -> Path:
        """Write the closed-loop metrics, one row per run (settings as text, ignored bounds joined by ``;``)."""
        names = [f.name for f in fields(ClosedLoopMetrics)]
        body = []
        for m in self.closed_loop:
            cells = [getattr(m, n) for n in names]
            cells[names.index("settings")] = settings_text(m.settings)
            cells[names.index("ignored_bounds")] = ";".join(m.ignored_bounds)
            body.append([self.plant, *cells])
        return write_csv(path, ["plant", *names], body)

