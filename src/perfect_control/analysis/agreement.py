"""Agreement reports: how far a set of controllers is from a reference (the law by default).

Every controller answers the one-step question of the paper (eq. 12): given
``x(k)``, ``u_past`` and ``y_ref(k+d)``, choose ``u(k)``. With ``M = C B``,
the free response ``f(k)`` (eq. 21) and ``r = y_ref(k+d) - f(k)``, the output
that ``u`` produces is ``y(k+d) = f(k) + M u`` and its cost is

.. math::  J(u) = \\| y(k+d) - y_{ref}(k+d) \\|^2 = \\| M u - r \\|^2 .

The law's ``u_law = M^+ r`` is the minimum-norm minimiser of ``J``. For a
controller's answer ``u`` write ``du = u - u_law`` and split it with the
orthogonal projector ``P = M^+ M`` onto ``range(M^T)``:

.. math::

    du = \\underbrace{(I - M^+ M)\\, du}_{\\in\\, \\ker M}
       + \\underbrace{M^+ M \\, du}_{\\in\\, \\mathrm{range}(M^T)},
    \\qquad \\|du\\|^2 = \\|du_{\\ker}\\|^2 + \\|du_{\\mathrm{range}}\\|^2 .

Since the law's residual ``M u_law - r`` is orthogonal to ``range(M)``,
``J(u) - J(u_law) = ||M du||^2 = ||M du_range||^2``: a controller whose
``du`` lies in ``ker M`` is another minimiser (same cost) that is not the
minimum-norm one, and one whose ``du`` has a part in ``range(M^T)`` pays for
it in cost and in ``y(k+d)``.

Verdicts, decided per controller from an :class:`AgreementTolerance` (data):

``"agrees"``
    ``max ||du|| <= u_tol``.
``"not minimum-norm"``
    not the above, but the part of ``du`` in ``range(M^T)`` is within
    ``range_tol`` and the cost equals the law's within ``cost_tol``: ``du``
    lies in ``ker(CB)``.
``"formulation loses accuracy"``
    the controller reports an own error bound of its formulation
    (``last_step.formulation_error_bound``, as
    :class:`~perfect_control.qp.one_step.OneStepQP` does) above the ``du``
    tolerance: then its answers are not called the law's even when they
    measured within the tolerance (``"agrees"`` or ``"not minimum-norm"``
    otherwise). The row's ``formulation_error_bound`` and ``note`` say by how much.
``"disagrees"``
    anything else that the controller returned.
``"rejected"``
    the controller raised :class:`~perfect_control.errors.SolverError`
    (its solver refused or failed); the error's solver name, status and
    message are kept.
``"failed"``
    the controller raised another exception or returned something that is
    not a finite input vector.

Norms of vectors are Euclidean; "max" is over the compared steps.

Three ways to pose the questions:

- :func:`compare_at_states`: a given list of ``(x, u_past, y_ref)``;
- :func:`compare_runs` with ``mode="along"``: the states of the reference's
  own closed-loop run (every controller answers the same questions);
- :func:`compare_runs` with ``mode="closed-loop"``: every controller runs
  its own closed loop (via :func:`~perfect_control.core.simulate`); at each of its
  states the reference is asked the same question, so the verdict stays a
  per-step statement, and the deviation of the whole run from the
  reference's run is reported beside it (``run_max_du``, ``run_max_dy``).
  The two differ when ``B ker(CB) != {0}``: a non-minimum-norm minimiser then
  moves the state, and later outputs, even though each step is optimal.

A controller that keeps the record of its latest solve as ``last_record``
(a :class:`~perfect_control.solvers.contract.SolveRecord`, as
:class:`~perfect_control.qp.one_step.OneStepQP` and :class:`~perfect_control.mpc.controller.MPC`
do) has its solver name, statuses and iteration count reported in its row.
A controller that cannot be built can stand in as :class:`Refused`.

This module asks the questions and measures the answers; the rows and the
report are in :mod:`perfect_control.analysis.report`, the tolerance, the
verdicts and the expectations of comparisons in :mod:`perfect_control.analysis.verdicts`.
Every public name of the three is importable from here.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from .._validation import as_positive_int
from ..core.inverses import cb_rank, pinv
from ..core.law import PerfectControl
from ..core.plant import Plant, as_plant
from ..core.simulate import _closed_loop
from ..errors import InvalidParameterError, InvalidTypeError, SolverError
from .closed_loop import closed_loop_metrics, controller_settings, given_bounds, honoured_bounds, settling_band
from .probe import (
    Probe,
    Question,
    Refused,
    Stopped,
    max_iterations,
    solver_name,
    status_summary,
)
from .report import AgreementReport, AgreementRow
from .verdicts import (
    AGREES,
    DISAGREES,
    FAILED,
    FORMULATION_LOSES_ACCURACY,
    NOT_MINIMUM_NORM,
    REJECTED,
    VERDICTS,
    AgreementTolerance,
    Expectation,
)

__all__ = [
    "AGREES",
    "NOT_MINIMUM_NORM",
    "FORMULATION_LOSES_ACCURACY",
    "DISAGREES",
    "REJECTED",
    "FAILED",
    "VERDICTS",
    "AgreementTolerance",
    "AgreementRow",
    "AgreementReport",
    "Expectation",
    "Refused",
    "compare_at_states",
    "compare_runs",
]


# --------------------------------------------------------------------------- the comparison core
class _Geometry:
    """``M = CB``, the projector ``M^+ M`` onto ``range(M^T)``, the rank and ``sigma_r``."""

    def __init__(self, plant: Plant, tol: float | None) -> None:
        M = plant.CB
        self.M = M
        decision = cb_rank(plant.C, plant.B, tol)  # the package's one decision of rank CB
        self.range_projector = pinv(M, decision.tolerance) @ M
        self.rank = decision.rank
        self.sigma_r = decision.sigma_above


def _nanmax(values: np.ndarray) -> float:
    return float(np.max(values)) if values.size else float("nan")


def _row(
    name: str,
    plant: Plant,
    geo: _Geometry,
    probe: Probe,
    u_ref: np.ndarray,
    tolerance: AgreementTolerance,
    run: tuple[float, float] | None,
) -> AgreementRow:
    """Measure one controller's answers ``probe.answers`` against the reference's ``u_ref``."""
    k = len(probe.answers)
    u = np.array(probe.answers).reshape(k, plant.nu)
    u_ref = u_ref.reshape(k, plant.nu)
    Phi, H = plant.free_response_matrices  # f = Phi x + H vec(u_past) of the (checked) questions
    f = np.array([Phi @ q.x + H @ q.u_past.reshape(-1) for q in probe.questions]).reshape(k, plant.ny)
    y_ref = np.array([q.y_ref for q in probe.questions]).reshape(k, plant.ny)
    du = u - u_ref
    du_range = du @ geo.range_projector.T  # the projector is symmetric; .T for clarity of the row layout
    du_kernel = du - du_range
    cost = np.sum((f + u @ geo.M.T - y_ref) ** 2, axis=1)
    cost_law = np.sum((f + u_ref @ geo.M.T - y_ref) ** 2, axis=1)
    dcost = cost - cost_law
    norms = {
        "du": np.linalg.norm(du, axis=1),
        "dy": np.linalg.norm(du @ geo.M.T, axis=1),
        "ker": np.linalg.norm(du_kernel, axis=1),
        "range": np.linalg.norm(du_range, axis=1),
    }
    max_du, max_du_range = _nanmax(norms["du"]), _nanmax(norms["range"])
    cost_difference = float(dcost[np.argmax(np.abs(dcost))]) if k else float("nan")
    u_scale = _nanmax(np.linalg.norm(u_ref, axis=1))
    max_r = _nanmax(np.linalg.norm(y_ref - f, axis=1))
    bounds = [b for b in probe.bounds if b is not None]
    bound = (float("nan") if any(b != b for b in bounds) else max(bounds)) if bounds else None
    note = ""
    if probe.error is not None:
        verdict = probe.error_verdict
        message = f"{type(probe.error).__name__}: {probe.error}"
    else:
        verdict = tolerance.verdict(max_du, max_du_range, cost_difference, u_scale, max_r**2)
        verdict, note = tolerance.formulation_verdict(verdict, bound, u_scale, max_du)
        message = ""
    times = np.array(probe.times)
    return AgreementRow(
        controller=name,
        verdict=verdict,
        steps=k,
        max_du=max_du,
        max_dy=_nanmax(norms["dy"]),
        max_du_kernel=_nanmax(norms["ker"]),
        max_du_range=max_du_range,
        cost_difference=cost_difference,
        max_cost_law=_nanmax(cost_law),
        max_u_law=u_scale,
        max_r=max_r,
        run_max_du=None if run is None else run[0],
        run_max_dy=None if run is None else run[1],
        time_per_step=float(times.mean()) if k else float("nan"),
        time_max=float(times.max()) if k else float("nan"),
        solver=solver_name(probe.controller, probe.records, probe.error),
        status=status_summary(probe.records, probe.error),
        iterations=max_iterations(probe.records),
        message=message,
        failed_step=k if probe.error is not None else None,
        formulation_error_bound=bound,
        note=note,
    )


def _check_inputs(plant, controllers, reference, tolerance):
    as_plant(plant)
    if not isinstance(controllers, Mapping) or not controllers:
        raise InvalidParameterError(
            "controllers must be a non-empty mapping {name: controller}, "
            f"got {type(controllers).__name__} {'(empty)' if isinstance(controllers, Mapping) else ''}."
        )
    for name, c in controllers.items():
        if not isinstance(name, str):
            raise InvalidTypeError(f"controller names must be strings, got {name!r}.")
        if not callable(getattr(c, "control", None)):
            raise InvalidTypeError(
                f"controller {name!r} must have a method control(x, u_past, y_ref), got {type(c).__name__}."
            )
    if reference is None:
        ref_name, ref = "law", PerfectControl(plant)
    elif isinstance(reference, str):
        if reference not in controllers:
            raise InvalidParameterError(
                f"reference {reference!r} is not one of the controllers {list(controllers)}; "
                "pass one of their names, a controller object, or None for the law."
            )
        ref_name, ref = reference, controllers[reference]
    elif callable(getattr(reference, "control", None)):
        ref_name, ref = ("law" if isinstance(reference, PerfectControl) else type(reference).__name__), reference
    else:
        raise InvalidTypeError(
            f"reference must be None (the law), a controller name or a controller, got {type(reference).__name__}."
        )
    others = {n: c for n, c in controllers.items() if n != ref_name or c is not ref}
    if tolerance is None:
        tolerance = AgreementTolerance()
    elif not isinstance(tolerance, AgreementTolerance):
        raise InvalidTypeError(f"tolerance must be an AgreementTolerance or None, got {type(tolerance).__name__}.")
    return ref_name, ref, others, tolerance


def _ask_reference(plant: Plant, ref_name: str, reference: Any, questions: list[Question]):
    """The reference's answers and mean time per call; the reference must not fail."""
    probe = Probe(plant, reference)
    _answer_all(probe, questions)
    if probe.error is not None:
        raise _reference_failed(ref_name, probe, f"at question {len(probe.answers)}") from probe.error
    u = np.array(probe.answers).reshape(len(questions), plant.nu)
    return u, float(np.mean(probe.times)) if probe.times else float("nan")


def _reference_failed(ref_name: str, probe: Probe, where: str) -> SolverError:
    """The error of a comparison whose reference raised (it needs a reference that always answers)."""
    return SolverError(
        f"the reference {ref_name!r} failed {where}: {type(probe.error).__name__}: {probe.error}. "
        "A comparison needs a reference that always answers.",
        getattr(probe.error, "record", None),
    )


def _report(plant, ref_name, mode, steps, geo, tolerance, ref_time, rows, **closed_loop) -> AgreementReport:
    return AgreementReport(
        plant=plant.name or repr(plant),
        reference=ref_name,
        mode=mode,
        steps=steps,
        rank_CB=geo.rank,
        sigma_r=geo.sigma_r,
        tolerance=tolerance,
        reference_time_per_step=ref_time,
        rows=tuple(rows),
        **closed_loop,
    )


def _answer_all(probe: Probe, questions: list[Question]) -> None:
    try:
        for q in questions:
            probe.control(q.x, q.u_past, q.y_ref)
    except Stopped:
        pass


def compare_at_states(
    plant: Plant,
    controllers: Mapping[str, Any],
    states: Iterable,
    *,
    reference=None,
    tolerance: AgreementTolerance | None = None,
    rank_tol: float | None = None,
) -> AgreementReport:
    """Ask every controller the same one-step questions and compare with the reference.

    Parameters
    ----------
    plant:
        The plant (it defines ``M = C B`` and the free response ``f``).
    controllers:
        ``{name: controller}``; each has ``control(x, u_past, y_ref) -> u``.
    states:
        Questions ``(x, u_past, y_ref)``: ``y_ref`` is ``y_ref(k+d)``, and
        ``u_past`` or ``y_ref`` may be ``None`` (zeros) or left out.
    reference:
        ``None`` (default): the law ``PerfectControl(plant)``, named
        ``"law"``. A name from ``controllers`` (that controller is the
        reference and gets no row), or a controller object.
    tolerance:
        Thresholds of the verdicts; default :class:`AgreementTolerance()`.
    rank_tol:
        Rank threshold for ``ker(CB)`` / ``range(CB^T)`` (see :mod:`perfect_control.core.inverses`).

    Returns
    -------
    AgreementReport
        ``mode="states"``. A controller that raises is recorded as rejected
        or failed and asked nothing more.
    """
    ref_name, ref, others, tolerance = _check_inputs(plant, controllers, reference, tolerance)
    questions = []
    for i, s in enumerate(states):
        s = (s,) if isinstance(s, np.ndarray) and s.ndim == 1 else tuple(s)
        if not 1 <= len(s) <= 3:
            raise InvalidParameterError(
                f"state {i} must be (x,), (x, u_past) or (x, u_past, y_ref); got {len(s)} items."
            )
        x, u_past, y_ref = (*s, None, None)[:3]
        questions.append(
            Question(
                np.array(plant.check_state(x)),
                np.array(plant.check_history(u_past)),
                np.zeros(plant.ny) if y_ref is None else np.array(plant.check_output(y_ref)),
            )
        )
    if not questions:
        raise InvalidParameterError("states must hold at least one (x, u_past, y_ref).")
    geo = _Geometry(plant, rank_tol)
    u_ref, ref_time = _ask_reference(plant, ref_name, ref, questions)
    rows = []
    for name, c in others.items():
        probe = Probe(plant, c)
        _answer_all(probe, questions)
        rows.append(_row(name, plant, geo, probe, u_ref[: len(probe.answers)], tolerance, None))
    return _report(plant, ref_name, "states", len(questions), geo, tolerance, ref_time, rows)


def compare_runs(
    plant: Plant,
    controllers: Mapping[str, Any],
    x0,
    steps: int,
    *,
    y_ref=None,
    u_history=None,
    mode: str = "closed-loop",
    reference=None,
    tolerance: AgreementTolerance | None = None,
    rank_tol: float | None = None,
    bounds: Mapping[str, Any] | None = None,
    cost_weights: Mapping[str, Any] | None = None,
    band: float | None = None,
    preview: bool = True,
) -> AgreementReport:
    """Compare controllers over a whole closed-loop run from ``x0``.

    Parameters
    ----------
    plant, controllers, reference, tolerance, rank_tol:
        As in :func:`compare_at_states`.
    x0, steps, y_ref, u_history:
        As in :func:`~perfect_control.core.simulate` (``y_ref`` may be a constant,
        a (T, ny) array or a callable of k).
    mode:
        ``"closed-loop"`` (default): every controller runs its own closed
        loop; the reference is asked at the controller's states, and the
        run's deviation from the reference's run is reported in
        ``run_max_du`` / ``run_max_dy``. ``"along"``: every controller
        answers the questions of the reference's own run.
    bounds:
        ``{"u_min": ..., "y_max": ...}`` (names of
        :data:`~perfect_control.analysis.closed_loop.BOUND_NAMES`): the bounds
        every run's violations are measured against, whether or not the
        controller enforces them (the report says which ignore which).
    cost_weights:
        ``{"Q": ..., "R": ..., "R_delta": ...}``, the weights of the closed-loop
        cost ``J`` counted from ``k = d``; default ``Q = I``, ``R = R_delta = 0``.
    band:
        The absolute settling band; default
        :func:`~perfect_control.analysis.closed_loop.settling_band` of the reference's run.
    preview:
        As in :func:`~perfect_control.core.simulate`: in its own closed loop a
        controller with a ``preview`` attribute (MPC) is handed the reference
        preview ``y_ref(k+d), ..., y_ref(k+d+P-1)``; the one-step questions
        (and the reference asked at its states) keep ``y_ref(k+d)``.

    Returns
    -------
    AgreementReport
        A controller that raises is recorded as rejected or failed at that
        step; in closed-loop mode its run ends there. In closed-loop mode
        ``report.closed_loop`` holds the
        :class:`~perfect_control.analysis.closed_loop.ClosedLoopMetrics` of the
        reference's run and of every run that completed (see
        :mod:`perfect_control.analysis.closed_loop`).
    """
    if mode not in ("along", "closed-loop"):
        raise InvalidParameterError(f"mode must be 'closed-loop' or 'along', got {mode!r}.")
    ref_name, ref, others, tolerance = _check_inputs(plant, controllers, reference, tolerance)
    steps = as_positive_int(steps, "steps")
    geo = _Geometry(plant, rank_tol)
    ref_probe = Probe(plant, ref, preview)
    try:
        ref_run = _closed_loop(
            plant, ref_probe, x0, steps, y_ref, u_history, None, check_u=False, preview=ref_probe.preview
        )
    except Stopped:
        raise _reference_failed(
            ref_name, ref_probe, f"at step {len(ref_probe.answers)} of its own run"
        ) from ref_probe.error
    ref_time = float(np.mean(ref_probe.times))
    weights = dict(cost_weights or {})
    unknown = set(weights) - {"Q", "R", "R_delta"}
    if unknown:
        raise InvalidParameterError(f"cost_weights takes Q, R and R_delta, got {sorted(unknown)}.")
    given = given_bounds(dict(bounds or {}))
    band = settling_band(ref_run) if band is None else band

    def measure(name, controller, traj, times):
        settings = controller_settings(controller)
        honoured = honoured_bounds(settings)
        return closed_loop_metrics(
            traj,
            plant,
            name=name,
            **weights,
            bounds=dict(bounds or {}),
            band=band,
            time_per_step=float(np.mean(times)) if times else float("nan"),
            settings=settings,
            ignored_bounds=tuple(b for b in given if b not in honoured),
        )

    metrics = [measure(ref_name, ref, ref_run, ref_probe.times)] if mode == "closed-loop" else []
    rows = []
    for name, c in others.items():
        probe = Probe(plant, c, preview and mode == "closed-loop")
        if mode == "along":
            _answer_all(probe, ref_probe.questions)
            u_ref = np.array(ref_probe.answers[: len(probe.answers)])
            rows.append(_row(name, plant, geo, probe, u_ref, tolerance, None))
            continue
        run = None
        try:
            run = _closed_loop(plant, probe, x0, steps, y_ref, u_history, None, check_u=False, preview=probe.preview)
        except Stopped:
            pass
        k = len(probe.answers)
        if k:
            u_ref, _ = _ask_reference(plant, ref_name, ref, probe.questions)
            y_run = run.y if run is not None else np.array([q.x for q in probe.questions]) @ plant.C.T
            deviation = (
                _nanmax(np.linalg.norm(np.array(probe.answers) - ref_run.u[:k], axis=1)),
                _nanmax(np.linalg.norm(y_run - ref_run.y[: len(y_run)], axis=1)),
            )
        else:
            u_ref, deviation = np.zeros((0, plant.nu)), (float("nan"), float("nan"))
        rows.append(_row(name, plant, geo, probe, u_ref, tolerance, deviation))
        if run is not None:
            metrics.append(measure(name, c, run, probe.times))
    return _report(
        plant, ref_name, mode, steps, geo, tolerance, ref_time, rows, closed_loop=tuple(metrics), cost_weights=weights
    )
