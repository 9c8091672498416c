"""Verdicts and expectations: how a comparison decides about a controller, and judges the outcome.

- :class:`AgreementTolerance` decides the verdict of an agreement row from
  its measured differences (the mathematics is in :mod:`perfect_control.analysis.agreement`):
  ``"agrees"``, ``"not minimum-norm"``, ``"disagrees"``; a controller that
  raised is ``"rejected"`` (``SolverError``) or ``"failed"`` (anything else).
  A controller whose formulation's own error bound exceeds the tolerance
  (a one-step QP in the normal equations on an ill-conditioned ``CB``) is
  never said to agree: its row is ``"formulation loses accuracy"`` instead of
  ``"agrees"`` or ``"not minimum-norm"``, whatever was measured, and instead of
  ``"disagrees"`` when the measured difference is within that bound
  (:meth:`AgreementTolerance.formulation_verdict`).
- :class:`Expectation` says which verdicts a comparison accepts of one
  controller, and why; :meth:`Expectation.judge` gives pass / rejected / fail.
- :class:`Check` is one expectation of a comparison program, checked: what
  was expected, what came, whether it held; :func:`check_table` lays a list
  of them out as the table the programs print.

All of it is data with its reason, so a comparison's verdicts can be read
(and printed) beside its numbers. This module knows nothing of the rows it
judges beyond their ``verdict`` and ``max_du``: the rows and the report
(:mod:`perfect_control.analysis.report`) import the verdict words and the
tolerance from here, never the other way round.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import Protocol, TextIO

import numpy as np

from .._validation import as_nonnegative_float
from ..errors import InvalidParameterError

__all__ = [
    "AGREES",
    "NOT_MINIMUM_NORM",
    "FORMULATION_LOSES_ACCURACY",
    "DISAGREES",
    "REJECTED",
    "FAILED",
    "VERDICTS",
    "AgreementTolerance",
    "Expectation",
    "Check",
    "check_table",
    "exit_code",
]

AGREES = "agrees"
NOT_MINIMUM_NORM = "not minimum-norm"
FORMULATION_LOSES_ACCURACY = "formulation loses accuracy"
DISAGREES = "disagrees"
REJECTED = "rejected"
FAILED = "failed"
#: Every verdict a row can carry, from best to worst.
VERDICTS: tuple[str, ...] = (AGREES, NOT_MINIMUM_NORM, FORMULATION_LOSES_ACCURACY, DISAGREES, REJECTED, FAILED)


@dataclass(frozen=True)
class AgreementTolerance:
    """The thresholds of the verdicts, kept as data with their reasons.

    A quantity passes when it is at most ``atol + rtol * scale``; the scale
    of ``du`` is ``max ||u_law||`` over the compared steps and the scale of
    the cost is ``max ||r||^2 = max J(0)``, the cost of doing nothing (``J(u_law)``
    itself can be zero, when ``r`` lies in ``range(CB)``).

    Attributes
    ----------
    u_atol, u_rtol:
        ``"agrees"`` when ``max ||u - u_law|| <= u_atol + u_rtol max ||u_law||``.
        Default ``1e-7`` absolute: what the exact QP formulations must meet
        (``||u_qp - u_law|| <= 1e-7``).
    range_atol, range_rtol:
        ``du`` counts as lying in ``ker(CB)`` when its part in
        ``range(CB^T)`` is at most this. Default ``1e-7``, the same accuracy
        as asked of ``du`` itself: a minimiser found to that accuracy.
    cost_atol, cost_rtol:
        "the same cost" when ``max |J(u) - J(u_law)| <= cost_atol + cost_rtol
        max ||r||^2``. ``J(u) - J(u_law) = ||M du||^2`` exactly, so a
        ``du_range`` of ``1e-7`` costs only ``~1e-14 ||M||^2``; the default
        ``1e-10`` absolute plus ``1e-9`` relative covers the rounding of
        ``J`` itself (its residual ``f + M u - y_ref`` is formed from terms of
        size ``||r||``, so ``J`` carries errors of a few ``eps ||r||^2``) with a
        wide margin, and the range test above is the sharper one.
    reason:
        Why these values; printed with the report.
    """

    u_atol: float = 1e-7
    u_rtol: float = 0.0
    range_atol: float = 1e-7
    range_rtol: float = 0.0
    cost_atol: float = 1e-10
    cost_rtol: float = 1e-9
    reason: str = "exact formulations must match the law to ||du|| <= 1e-7"

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name != "reason":
                as_nonnegative_float(getattr(self, f.name), f"AgreementTolerance.{f.name}")

    def u_threshold(self, u_scale: float) -> float:
        """``u_atol + u_rtol * u_scale``."""
        return self.u_atol + self.u_rtol * u_scale

    def range_threshold(self, u_scale: float) -> float:
        """``range_atol + range_rtol * u_scale``."""
        return self.range_atol + self.range_rtol * u_scale

    def cost_threshold(self, cost_scale: float) -> float:
        """``cost_atol + cost_rtol * cost_scale``."""
        return self.cost_atol + self.cost_rtol * cost_scale

    def verdict(self, max_du: float, max_du_range: float, cost_difference: float, u_scale: float, cost_scale: float):
        """The verdict for measured differences (for rows that were answered).

        ``cost_difference`` is signed; its magnitude is compared. A NaN or
        infinite measurement never agrees.
        """
        if not np.isfinite([max_du, max_du_range, cost_difference]).all():
            return DISAGREES
        if max_du <= self.u_threshold(u_scale):
            return AGREES
        if max_du_range <= self.range_threshold(u_scale) and abs(cost_difference) <= self.cost_threshold(cost_scale):
            return NOT_MINIMUM_NORM
        return DISAGREES

    def formulation_verdict(
        self, verdict: str, bound: float | None, u_scale: float, max_du: float = float("nan")
    ) -> tuple[str, str]:
        """The verdict once the formulation's own error bound is known, and the note that says why.

        ``bound`` is the largest ``formulation_error_bound`` of the compared
        answers (``None``: the controller reports none). When it exceeds the
        ``du`` threshold (or is NaN), an answer cannot be certified as the
        law's however close it was measured: ``"agrees"`` and ``"not
        minimum-norm"`` become ``"formulation loses accuracy"``. A
        ``"disagrees"`` becomes it too when the measured ``max_du`` is within
        the bound (the formulation explains the difference); beyond the bound,
        or with a NaN ``max_du``, it stays ``"disagrees"``, with the same note.
        """
        threshold = self.u_threshold(u_scale)
        if bound is None or bound <= threshold:
            return verdict, ""
        note = f"formulation loses accuracy: bound {bound:.2g} > tolerance {threshold:.2g}"
        if verdict in (AGREES, NOT_MINIMUM_NORM) or (verdict == DISAGREES and max_du <= bound):
            return FORMULATION_LOSES_ACCURACY, note
        return verdict, note

    def describe(self) -> str:
        """One line: the three thresholds."""

        def part(a: float, r: float, scale: str) -> str:
            return f"{a:.0e}" + (f" + {r:.0e} {scale}" if r else "")

        return (
            f"agrees: max||du|| <= {part(self.u_atol, self.u_rtol, 'max||u_law||')}; "
            f"not minimum-norm (another minimiser): du in range(CB') "
            f"<= {part(self.range_atol, self.range_rtol, 'max||u_law||')} "
            f"and |J - J_law| <= {part(self.cost_atol, self.cost_rtol, 'max||r||^2')}"
        )


class _Judged(Protocol):
    """What :meth:`Expectation.judge` reads of a row (an :class:`~perfect_control.analysis.report.AgreementRow`)."""

    verdict: str
    max_du: float


@dataclass(frozen=True)
class Expectation:
    """What a comparison expects of one controller, and why (data for comparison tables).

    Attributes
    ----------
    label:
        Short text for the "expected" column, e.g. ``"= law"``.
    verdicts:
        The verdicts that pass.
    rejected_ok:
        Whether a rejection by the solver is an acceptable outcome (reported
        as ``"rejected"``) rather than a failure.
    max_du:
        When given, passing also needs ``row.max_du <= max_du`` (a bound such
        as the Tikhonov bias); it is the "tolerance" of the comparison.
    reason:
        Why this is expected.
    """

    label: str
    verdicts: frozenset[str]
    rejected_ok: bool = False
    max_du: float | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        unknown = set(self.verdicts) - set(VERDICTS)
        if unknown:
            raise InvalidParameterError(
                f"Expectation.verdicts must be among {VERDICTS}, got unknown {sorted(unknown)}."
            )
        object.__setattr__(self, "verdicts", frozenset(self.verdicts))
        if self.max_du is not None:
            as_nonnegative_float(self.max_du, "Expectation.max_du")

    def judge(self, row: _Judged) -> str:
        """``"pass"``, ``"rejected"`` (an accepted rejection) or ``"fail"`` for an agreement row."""
        if row.verdict == REJECTED:
            return "rejected" if self.rejected_ok else "fail"
        if row.verdict not in self.verdicts:
            return "fail"
        if self.max_du is not None and not row.max_du <= self.max_du:
            return "fail"
        return "pass"


@dataclass(frozen=True)
class Check:
    """One expectation of a comparison program, checked.

    Attributes
    ----------
    subject:
        What was checked: a case, a plant.
    check:
        The statement, e.g. ``"law settles at d"``.
    expected, got:
        The expected value or bound, and the measured one, as text.
    ok:
        Whether the expectation held.
    """

    subject: str
    check: str
    expected: str
    got: str
    ok: bool

    @property
    def outcome(self) -> str:
        """``"pass"`` or ``"FAIL"``."""
        return "pass" if self.ok else "FAIL"


def check_table(checks: Iterable[Check], subject: str = "case") -> tuple[list[str], list[list[str]]]:
    """Headers and rows of the table of expected against got (for :mod:`perfect_control.tables`).

    ``subject`` is the title of the first column (``"case"``, ``"plant"``).
    """
    return [subject, "check", "expected", "got", "outcome"], [
        [c.subject, c.check, c.expected, c.got, c.outcome] for c in checks
    ]


def exit_code(checks: Iterable[Check], stream: TextIO | None = None) -> int:
    """A comparison program's exit code: 0 when every check held, else 1.

    The failed checks, if any, are named on ``stream`` (default stderr), so
    that a failing run says what failed below its tables.
    """
    failed = [c for c in checks if not c.ok]
    if not failed:
        return 0
    stream = sys.stderr if stream is None else stream
    print(f"\nUNEXPECTED: {len(failed)} check(s) failed:", file=stream)
    for c in failed:
        print(f"  {c.subject}: {c.check}: expected {c.expected}, got {c.got}", file=stream)
    return 1
