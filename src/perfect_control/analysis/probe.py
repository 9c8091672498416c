"""Probing controllers: ask a controller a question, keep its answer, its record and its refusal.

A :class:`Probe` wraps a controller for the comparisons of :mod:`perfect_control.analysis.agreement`: it
records each question ``(x, u_past, y_ref)`` it is asked in a closed loop, the controller's answer and
the solver record it kept (``last_record``), and stops the run (:class:`Stopped`) when the controller
raises. :class:`Refused` stands in for a controller that could not be built.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core._step_inputs import is_exact_finite
from ..core.plant import Plant
from ..core.simulate import preview_length
from ..errors import PerfectControlError, SolverError
from .verdicts import FAILED, REJECTED

__all__ = [
    "Question",
    "Stopped",
    "Probe",
    "Refused",
    "formulation_bound_of",
    "record_of",
    "solver_name",
    "status_summary",
    "max_iterations",
]


@dataclass(frozen=True)
class Question:
    x: np.ndarray
    u_past: np.ndarray
    y_ref: np.ndarray


class Stopped(Exception):
    """Raised by a probe to end a closed-loop run after the controller raised."""


def formulation_bound_of(controller: Any) -> float | None:
    """The controller's own formulation error bound of its latest answer (``last_step``), or ``None``."""
    step = getattr(controller, "last_step", None)
    bound = getattr(step, "formulation_error_bound", None)
    return float(bound) if isinstance(bound, (int, float)) else None


def record_of(controller: Any) -> Any:
    """The controller's ``last_record``: the record of its latest solve (OneStepQP, MPC), or ``None``."""
    rec = getattr(controller, "last_record", None)
    return rec if hasattr(rec, "status") else None


class Refused:
    """Stands in for a controller that could not be built: every ``control`` call raises that error.

    A comparison then files a solver that refused the problem at set-up
    (a :class:`~perfect_control.errors.SolverError`: ``"rejected"``) the same
    way as one that refuses it at the first solve, and any other error as
    ``"failed"``, instead of ending the whole comparison.

    Parameters
    ----------
    error:
        The exception the construction raised.
    """

    def __init__(self, error: BaseException) -> None:
        self.error = error

    def control(self, x, u_past, y_ref):
        """Raise the stored error."""
        raise self.error


class Probe:
    """Wraps a controller: times each call, keeps the questions, answers and solve records.

    The probe is asked only with data checked where it entered: by the
    closed loop (rows of its checked arrays) or from questions checked on
    entry, so it copies them without checking them again. The controller's
    answer is the data that enters here: the probe checks it, and after the
    wrapped controller raises or answers with something that is not an input
    vector, it remembers the error and raises :class:`Stopped`.
    """

    def __init__(self, plant: Plant, controller: Any, preview: bool = False) -> None:
        self.plant = plant
        self.controller = controller
        #: The reference preview the closed loop hands on (0: y_ref(k+d) only); questions keep its first row.
        self.preview = preview_length(controller) if preview else 0
        self.questions: list[Question] = []
        self.answers: list[np.ndarray] = []
        self.times: list[float] = []
        self.records: list[Any] = []
        self.bounds: list[float | None] = []
        self.error: BaseException | None = None
        self.error_verdict = ""
        self._u_shape = (plant.nu,)

    def control(self, x, u_past, y_ref) -> np.ndarray:
        plant = self.plant
        ahead = None if y_ref is None else np.array(y_ref)
        if ahead is not None and ahead.ndim == 2:  # a preview (P, ny): the question is its first row
            q = Question(np.array(x), np.array(u_past), ahead[0].copy())
        else:
            q = Question(np.array(x), np.array(u_past), np.zeros(plant.ny) if ahead is None else ahead)
            ahead = q.y_ref
        t0 = time.perf_counter()
        try:
            u = self.controller.control(q.x.copy(), q.u_past.copy(), ahead.copy())
            elapsed = time.perf_counter() - t0
        except SolverError as exc:
            self._stop(exc, REJECTED)
        except Exception as exc:  # noqa: BLE001 - a comparison must survive any controller
            self._stop(exc, FAILED)
        if is_exact_finite(u, self._u_shape):  # the cheap check, else the full one
            u = np.array(u, dtype=float)
        else:
            try:
                u = np.array(plant.check_input(u, "u"), dtype=float)
            except PerfectControlError as exc:
                self._stop(exc, FAILED)
        self.questions.append(q)
        self.answers.append(u)
        self.times.append(elapsed)
        self.records.append(record_of(self.controller))
        self.bounds.append(formulation_bound_of(self.controller))
        return u

    def _stop(self, exc: BaseException, verdict: str):
        self.error = exc
        self.error_verdict = verdict
        raise Stopped from exc


def solver_name(controller: Any, records: list[Any], error: BaseException | None) -> str:
    for rec in [getattr(error, "record", None), *reversed(records)]:
        name = getattr(rec, "solver", None)
        if name:
            return str(name)
    name = getattr(controller, "solver_name", None) or getattr(controller, "solver", None)
    return name if isinstance(name, str) else ""


def status_summary(records: list[Any], error: BaseException | None) -> str:
    statuses = [str(r.status) for r in records if r is not None and getattr(r, "status", None) is not None]
    err_status = getattr(error, "status", None) if error is not None else None
    if err_status is not None:
        statuses.append(str(err_status))
    if not statuses:
        return ""
    counts = Counter(statuses)
    if len(counts) == 1:
        return statuses[0]
    return ", ".join(f"{s} x{c}" for s, c in counts.most_common())


def max_iterations(records: list[Any]) -> int | None:
    its = [r.iterations for r in records if r is not None and isinstance(getattr(r, "iterations", None), int)]
    return max(its) if its else None


