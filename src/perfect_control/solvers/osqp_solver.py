"""OSQP through its own Python API: set up once, ``update`` q/l/u per step, warm started.

Per step the adapter calls OSQP through :mod:`~perfect_control.solvers.osqp_shim`:
the compiled solver object that ``osqp.OSQP`` wraps when the installed osqp
is laid out as expected, its public ``update``/``solve`` otherwise (both
paths give the same answers and records).

Two passes
    Every solve first runs ADMM at loose tolerances (:data:`OSQP_FIRST_PASS`:
    ``eps_abs = eps_rel = 1e-4``, termination checked every 5 iterations) and
    polishes. When polishing finds the active set the point is exact to
    rounding, however early ADMM stopped; whether it did is decided by the
    checks of :class:`~perfect_control.solvers.checker.AnswerChecker` (primal
    violation, stationarity *and* complementarity, judged against the
    curvature), not by OSQP's status. A refused first-pass answer is solved
    again, warm started from where ADMM stopped, at the accurate settings
    (:data:`OSQP_DEFAULTS`), with the recovery steps below; the record's
    status then ends with ``"at the accurate settings, the first pass being
    refused (<the failed check>)"``, and its iterations and time count both
    passes. Whenever polishing finds the active set after the early stop,
    the ADMM iterations up to the accurate tolerances are saved and the
    answer is the same. Options that set ``eps_abs`` or ``eps_rel`` (the
    caller chose the accuracy) or turn polishing off, or
    ``"first_pass": False``, run one pass.

Accurate settings (:data:`OSQP_DEFAULTS`) and why:

- ``eps_abs = eps_rel = 1e-10``: OSQP's defaults (1e-3) are an ADMM stopping
  rule, not an accuracy; on weakly curved problems (a small Tikhonov or MPC
  input weight) the default answer is far from the minimiser. The tight
  values make ADMM stop only near the solution, where polishing can find the
  active set.
- ``polishing = True``, ``polish_refine_iter = 10``: polishing solves the
  reduced KKT system of the guessed active set, which makes the answer exact
  to rounding (~1e-15) whenever it succeeds; ten refinement steps remove the
  bias of its ``delta`` regularisation.
- ``max_iter = 100_000``: tight tolerances need more iterations on badly
  scaled problems.
- ``check_termination = 25``: OSQP's own default, stated so that the
  accurate pass restores it after the first pass's 5.
- ``eps_prim_inf = eps_dual_inf = 1e-10``: infeasibility certificates at
  OSQP's defaults (1e-4) fire falsely on weakly curved problems.
- ``verbose = False``, ``warm_starting = True``.

What OSQP's status does not guarantee, and what the adapter does about it
    *ADMM's accuracy is relative to the curvature.* When polishing fails (its
    guessed active set is wrong) the answer is ADMM's, whose stationarity
    residual means an error ``~ residual / lambda_min(P)``. *OSQP 1.x also
    accepts a worse polish:* its success test passes a polished point whose
    primal residual went down while ADMM's dual residual was below its
    tolerance, without looking at the polished dual residual, so the status
    can say "solved" while the polished dual residual grew. The checks of
    :class:`~perfect_control.solvers.checker.AnswerChecker` judge the point,
    not the status: the residual against the curvature. Before raising, the
    adapter (only then, so an accepted step costs nothing extra)

    1. solves the KKT system of the active set that the answer's duals
       indicate, correcting the set until the point is primal and dual
       feasible (:func:`~perfect_control.solvers.kkt.refine_on_active_set`),
       and keeps it if the checks pass (status ``"...; refined on its active set"``);
    2. otherwise re-solves cold (ADMM from zero, which sometimes finds what a
       warm start missed) and, if needed, refines that answer the same way;
    3. otherwise raises :class:`~perfect_control.errors.SolverError` with the
       record and the failed checks.

    An accepted refined answer also warm starts the next solve.

    *No active set.* When no constraint is active OSQP skips polishing
    (status ``2``) and the answer keeps ADMM's accuracy. The adapter then
    does what polishing would do for an empty active set: one Newton step
    ``x <- x - P^+ (P x + q)`` (``P^+`` formed once at setup), kept only if
    the point stays feasible; the status says so.

A solve is judged from the point OSQP returns, never from OSQP's report of
it: the violation and the stationarity residual are computed from ``x``,
``y`` and the current data (a few matrix-vector products per step,
:meth:`~perfect_control.solvers.checker.AnswerChecker.quick_accept`). OSQP's
``prim_res`` and ``dual_res`` describe the point it computed, which is not
always the point it returns (a failed update leaves the previous problem's
answer), so they prove nothing about the answer.

Data OSQP cannot represent
    OSQP reads a bound of magnitude ``OSQP_INFTY = 1e30`` or more as an
    absent side and refuses a vector update with ``l > u``, printing an
    error and keeping the *previous* vectors, so that the next solve returns
    the previous step's answer with status "solved". Bounds are clipped at
    ``±1e30`` only on their absent side; a lower side at or above ``1e30``,
    an upper side at or below ``-1e30`` (e.g. an equality row ``l = u = 1e32``
    from a state of ``1e32``), and NaN or inf in ``q`` are refused with
    :class:`~perfect_control.errors.SolverError` naming the entry, and so is
    any update OSQP reports as failed. The check costs nothing per step: it
    reads OSQP's exit code of the update and looks at the data only when it
    is not zero.
"""

from __future__ import annotations

import contextlib
import io
import math
import numbers
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from ..core._blas import single_threaded_blas
from ..errors import InvalidParameterError, InvalidTypeError, SolverError
from .checker import AnswerChecker, Assessment
from .checks import primal_violation
from .contract import BOUND_CLIP, QPProblem, QPSolution, QPSolver, fast_record
from .kkt import KKTPoint
from .osqp_shim import PublicCalls, osqp_calls, setting_kinds
from .silence import silenced

__all__ = ["OSQP_DEFAULTS", "OSQP_FIRST_PASS", "OSQPSolver"]

#: The settings every OSQP solve uses unless overridden (see the module docstring).
OSQP_DEFAULTS: dict[str, Any] = {
    "eps_abs": 1e-10,
    "eps_rel": 1e-10,
    "eps_prim_inf": 1e-10,
    "eps_dual_inf": 1e-10,
    "polishing": True,
    "polish_refine_iter": 10,
    "max_iter": 100_000,
    "check_termination": 25,
    "warm_starting": True,
    "verbose": False,
}

#: What the first pass of every solve overrides in :data:`OSQP_DEFAULTS` (see the module docstring): ADMM
#: stops early and polishing, verified by the checks, supplies the accuracy; ``check_termination = 5``
#: (OSQP: 25) so that it stops soon after reaching that; three refinement steps of the polish (OSQP's own
#: default) instead of ten: the checks, not the count, decide whether the point is accurate.
OSQP_FIRST_PASS: dict[str, Any] = {"eps_abs": 1e-4, "eps_rel": 1e-4, "check_termination": 5, "polish_refine_iter": 3}

_isfinite = math.isfinite
_SOLVED = osqp.SolverStatus.OSQP_SOLVED
_UNSOLVED = osqp.SolverStatus.OSQP_UNSOLVED
_ANSWERED = (_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE, osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
_PRIMAL_INFEASIBLE = (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)
# OSQP 1.x polish status: 1 success, 0 not performed, -1 failed, -2 linear-system error, 2 no active set.
_POLISH_TEXT = {
    1: "",
    0: " (not polished)",
    -1: " (polish unsuccessful)",
    -2: " (polish failed)",
    2: " (no active set)",
}
_NO_ACTIVE_SET = 2
_POLISHED = 1
#: Largest problem for which the dense ``P^+`` of the empty-active-set refinement is formed at setup.
_REFINE_MAX_VARIABLES = 2000


#: OSQP's numeric settings and their kinds, for the check of option types.
_SETTING_KINDS = setting_kinds()


def _check_option_types(options: dict, name: str) -> None:
    """Refuse an OSQP option of the wrong type, naming it (OSQP's own error names none)."""
    for key, value in options.items():
        kind = _SETTING_KINDS.get(key)
        if kind == "float" and (isinstance(value, bool) or not isinstance(value, numbers.Real)):
            raise InvalidTypeError(
                f"{name}: the option {key!r} must be a number, got {value!r} of type {type(value).__name__}."
            )
        if kind == "int" and not isinstance(value, numbers.Integral):  # bool is one: OSQP's flags are ints
            raise InvalidTypeError(
                f"{name}: the option {key!r} must be an integer (True/False for a flag), got {value!r} of type "
                f"{type(value).__name__}."
            )


@dataclass(frozen=True)
class _Pass:
    """One OSQP run, checked: the point, what happened, and the verdict of the checks."""

    x: np.ndarray
    y: np.ndarray
    status: str
    solved: bool
    infeasible: bool
    iterations: int
    objective: float | None
    assessment: Assessment
    elapsed: float
    raw: dict


class OSQPSolver(QPSolver):
    """A QP solved by OSQP, set up once; :meth:`solve` updates only vectors.

    Parameters
    ----------
    problem:
        The QP; ``P`` is passed as its upper triangle, as OSQP reads it.
    options:
        OSQP settings overriding :data:`OSQP_DEFAULTS` (e.g. ``{"eps_abs": 1e-6}``,
        which also turns the first pass off, as ``{"polishing": False}`` does), and the adapter's own
        ``"first_pass"`` (bool, default ``True``; see the module docstring).
    primal_tolerance, dual_tolerance:
        Accepted constraint violation and implied error, see
        :class:`~perfect_control.solvers.checker.AnswerChecker`.
    verbose:
        Let OSQP print its log.

    Attributes
    ----------
    name: the name given to :func:`~perfect_control.solvers.make_solver`.
    problem: the problem the solver was set up with (its matrices are fixed).
    primal_tolerance, dual_tolerance: the tolerances of its checks.
    verbose: whether OSQP may print.
    checker: the :class:`~perfect_control.solvers.checker.AnswerChecker` that judges each answer.
    settings: the accurate settings (:data:`OSQP_DEFAULTS` and the options).
    first_pass: what the first pass of each solve overrides in them, ``None`` without one.
    """

    def __init__(
        self,
        problem: QPProblem,
        options: dict | None = None,
        *,
        primal_tolerance: float,
        dual_tolerance: float | None = None,
        verbose: bool = False,
        name: str = "osqp",
    ) -> None:
        self.name = name
        self.problem = problem
        self.verbose = bool(verbose)
        self.checker = checker = AnswerChecker(problem, primal_tolerance, dual_tolerance, name=name, keep_sparse=True)
        options = dict(options or {})
        first_pass = options.pop("first_pass", True)
        if not isinstance(first_pass, bool):
            raise InvalidParameterError(
                f"the option 'first_pass' must be True or False, got {first_pass!r}. False runs one pass "
                "at the accurate settings."
            )
        _check_option_types(options, name)
        settings = {**OSQP_DEFAULTS, **options, "verbose": bool(verbose)}
        self.settings = settings
        chose_accuracy = "eps_abs" in options or "eps_rel" in options
        self.first_pass = (  # without polishing an early-stopped ADMM point is ADMM's: no first pass then
            {k: v for k, v in OSQP_FIRST_PASS.items() if k not in options}
            if first_pass and not chose_accuracy and settings["polishing"]
            else None
        )
        self._accurate = {k: settings[k] for k in self.first_pass or ()}
        self._own_residual = not settings.get("scaled_termination", False)
        self._resend = False  # after a refused update: send every vector again, so that OSQP holds the checker's
        try:
            self._set_up()
        except ValueError as exc:  # unknown setting names
            raise InvalidParameterError(f"OSQP refused the options {options!r}: {exc}") from None
        except osqp.OSQPException as exc:  # a setting out of range, or e.g. a non-convex P
            reason = "; ".join(line.strip().rstrip(".") for line in self._setup_said.splitlines() if "ERROR" in line)
            if "settings validation" in reason.lower() or "validate_settings" in reason:
                raise InvalidParameterError(
                    f"OSQP refused the options {options!r}: {reason or exc.args}. See OSQP's documentation of "
                    "its settings for the allowed ranges."
                ) from None
            raise SolverError(f"{name} refused the problem at setup (OSQP error {exc.args}: {reason}).") from None
        n = problem.n_variables
        self._P_pinv = None
        if 0 < n <= _REFINE_MAX_VARIABLES:  # one eigendecomposition: P^+ and, without equality rows, mu
            P = problem.P.toarray()  # (the checker may keep P sparse)
            with single_threaded_blas():  # up to 2000 rows, at construction: see core._blas
                w, V = np.linalg.eigh(0.5 * (P + P.T))
            keep = np.abs(w) > n * np.finfo(np.float64).eps * np.abs(w).max(initial=0.0)
            self._P_pinv = (V * np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)) @ V.T
            checker.seed_curvature(w)

    def _set_up(self) -> None:
        """OSQP's workspace for the problem with the checker's current vectors, at the first-pass settings."""
        checker, problem = self.checker, self.problem
        self._osqp = osqp.OSQP()
        self._quiet = silenced(not self.verbose, fds=())  # OSQP's Python build prints through sys.stdout
        said = io.StringIO()  # what OSQP prints about a refused setup: the reason, which its exception lacks
        quiet_reason = contextlib.redirect_stdout(said) if not self.verbose else contextlib.nullcontext()
        try:
            with silenced(not self.verbose), quiet_reason:
                self._osqp.setup(
                    sp.triu(problem.P, format="csc"),
                    checker.q,
                    sp.csc_matrix(problem.A),
                    checker.l,
                    checker.u,
                    **{**self.settings, **(self.first_pass or {})},
                )
        finally:
            self._setup_said = said.getvalue()
        self._calls = osqp_calls(self._osqp)  # the per-step calls (compiled object or public API)

    # ------------------------------------------------------------ copies and pickles
    _handles = ("_osqp", "_calls", "_quiet")

    def _warm_point(self) -> tuple | None:
        """OSQP's last answer ``(x, y)``, ``"cold"`` after a solve without one, ``None`` before any solve.

        This is OSQP's own solution, which after a step refined by the adapter (a Newton step, a KKT
        solve) is the point before the refinement; a copy warm starts from it.
        """
        if isinstance(self._calls, PublicCalls) and self._calls.last is None:
            return None
        x, y, info = self._calls.result()
        if info.status_val == _UNSOLVED:
            return None
        if info.status_val in _ANSWERED and np.isfinite(x).all() and np.isfinite(y).all():
            return np.array(x), np.array(y)
        return "cold"

    def _restore(self, point) -> str:
        """OSQP set up again with the current vectors; warm started from the carried answer, if any."""
        self._set_up()
        if point is None:  # the original had not solved yet: the copy is what it is
            return ""
        if isinstance(point, str):
            return f"{self.name} set up again by a copy or unpickling: cold start (the last solve gave no answer)"
        self._osqp.warm_start(x=point[0], y=point[1])
        return (
            f"{self.name} set up again by a copy or unpickling: warm started from the last answer "
            "(ADMM's step size, scaling and iterates restarted)"
        )

    def solve(self, q=None, l=None, u=None) -> QPSolution:
        """Update the given vectors (OSQP ``update``), solve warm started from the last answer.

        First at the first-pass settings; if the checks refuse that answer, again at the accurate ones.
        """
        checker = self.checker
        checker.take(q, l, u)
        x, y, info, elapsed = self._run((q, l, u) if q is not None or l is not None or u is not None else None)
        polish = info.status_polish
        if info.status_val == _SOLVED and polish != _NO_ACTIVE_SET:  # (without an active set: the Newton step)
            t0 = time.perf_counter()
            accepted = checker.quick_accept(x, y)  # from the point: OSQP's own residuals are not evidence
            if accepted is not None:  # the per-step path: a point that the cheap bound accepts
                estimate, violation, stationarity, objective = accepted
                record = fast_record(
                    self.name,
                    info.status if polish == _POLISHED else info.status + _POLISH_TEXT.get(polish, ""),
                    True,
                    info.iter,
                    objective,
                    violation,
                    stationarity,
                    elapsed + (time.perf_counter() - t0),
                    {"status_val": int(_SOLVED), "status_polish": int(polish)},
                    estimate,
                    "",
                )
                return QPSolution(x, y, record)
        first = self.first_pass
        if first is None:
            return self._hand_over(self._checked(x, y, info, elapsed, final=True))
        trial = self._checked(x, y, info, elapsed, final=False)
        if (trial.solved and trial.assessment.accepted) or trial.infeasible:  # a certificate is one at any eps
            return self._hand_over(trial)
        self._osqp.update_settings(**self._accurate)
        try:  # warm started from where the first pass stopped
            final = self._checked(*self._run(), final=True)
        finally:
            self._osqp.update_settings(**first)
        why = trial.assessment.failures[0] if trial.assessment.failures else f"status {trial.status!r}"
        return self._hand_over(
            replace(
                final,
                status=f"{final.status}; at the accurate settings, the first pass being refused ({why})",
                iterations=trial.iterations + final.iterations,
                elapsed=trial.elapsed + final.elapsed,
            )
        )

    def _update(self, q, l, u) -> None:
        """Hand OSQP the new vectors (the checker's clipped bounds); raise if OSQP refuses them.

        OSQP refuses an update it cannot represent (see the module docstring)
        with a non-zero exit code and keeps its previous vectors; the checker
        already holds the new ones, so the next update sends every vector.
        """
        checker = self.checker
        if self._resend:
            q, l, u = checker.q, checker.l, checker.u
        if q is not None and not _isfinite(q.dot(q)) and not np.isfinite(q).all():  # OSQP does not check q
            self._resend = True
            raise SolverError(f"{self.name} refused the data of this solve: {self._unrepresentable()}")
        code = self._calls.update(
            q=q, l=None if l is None else checker.l_clipped, u=None if u is None else checker.u_clipped
        )
        self._resend = bool(code)
        if code:
            raise SolverError(f"{self.name} refused the data of this solve: {self._unrepresentable()}")

    def _unrepresentable(self) -> str:
        """Why OSQP refused the checker's current vectors, naming the first bad entry."""
        checker = self.checker
        q, l, u = checker.q, checker.l, checker.u
        bad_q = ~np.isfinite(q)
        if bad_q.any():
            i = int(np.flatnonzero(bad_q)[0])
            return (
                f"q[{i}] = {q[i]} is not finite (the step's data overflowed: rescale the plant's units). "
                "OSQP kept the previous problem, whose answer is not this one's."
            )
        with np.errstate(invalid="ignore"):
            low = ~(l < BOUND_CLIP)  # a lower side OSQP cannot hold (NaN too)
            high = ~(u > -BOUND_CLIP)
        for name, mask, vec in (("l", low, l), ("u", high, u)):
            if mask.any():
                i = int(np.flatnonzero(mask)[0])
                side = "lower" if name == "l" else "upper"
                return (
                    f"the {side} bound {name}[{i}] = {vec[i]:.3g} lies beyond OSQP's infinity ±{BOUND_CLIP:.0e}, "
                    f"where OSQP reads a bound as absent (l = {l[i]:.3g}, u = {u[i]:.3g}), so it cannot represent "
                    "this problem; the data are too large (e.g. a state of that size): rescale the plant's units. "
                    "OSQP kept the previous problem, whose answer is not this one's."
                )
        return (
            "OSQP's update of the vectors failed (it validates l <= u); it kept the previous problem, whose answer "
            "is not this one's."
        )

    def _run(self, vectors: tuple | None = None) -> tuple[np.ndarray, np.ndarray, Any, float]:
        """One OSQP solve from its current state, after the update of ``vectors`` (``(q, l, u)``, ``None`` for
        none): ``(x, y, info, seconds)``."""
        calls = self._calls
        with self._quiet:  # OSQP's polish prints even with verbose=False, and so does a refused update
            if vectors is not None or self._resend:
                self._update(*(vectors or (None, None, None)))
            t0 = time.perf_counter()
            try:
                calls.solve()
            except Exception as exc:  # noqa: BLE001 - OSQP's own exception, or a library's below it: a failed solve
                nan = np.full(self.checker.q.size, np.nan)
                status = f"error: {type(exc).__name__}: {exc}"
                self.checker.finish(nan, None, status=status, ok=False, iterations=None, solve_time=0.0, raw=exc)
            elapsed = time.perf_counter() - t0
        x, y, info = calls.result()
        return x, y, info, elapsed

    def _checked(self, x: np.ndarray, y: np.ndarray, info, elapsed: float, *, final: bool) -> _Pass:
        """Read OSQP's info, finish an unpolished optimum, check; on the final pass, recover a refused answer."""
        status_val, polish = info.status_val, info.status_polish
        solved = status_val == _SOLVED
        status = info.status + _POLISH_TEXT.get(polish, "") if solved else info.status
        objective = None  # computed from the returned point
        iterations = info.iter
        checker = self.checker
        if solved and polish == _NO_ACTIVE_SET and self._P_pinv is not None:
            # OSQP skips polishing when no constraint is active, leaving ADMM's accuracy, ~eps_abs / lambda_min(P).
            # Finish what polishing would do for an empty active set: one Newton step on P x = -q (P^+ keeps
            # any ker P component, so a singular P keeps *a* minimiser).
            refined = x - self._P_pinv @ (checker.P @ x + checker.q)
            if primal_violation(checker.A, refined, checker.l, checker.u) <= checker.primal_tolerance:
                x, status = refined, status[:-1] + ", refined by a Newton step)"
        t0 = time.perf_counter()
        assessment = checker.assess(x, y, ok=solved, refine=final)
        found = self._adopt(assessment.kkt_point)  # the checks measured x against it: take the exact point
        if found is not None:
            x, y, what, assessment = found
            status, objective = f"{status}; {what}", None
        elif final and solved and not assessment.accepted:
            x, y, status, iterations, assessment = self._recover(x, y, status, iterations, assessment)
            objective = None
        elapsed += time.perf_counter() - t0
        raw = {"status_val": int(status_val), "status_polish": int(polish)}  # plain ints, as OSQP documents them
        return _Pass(
            x, y, status, solved, status_val in _PRIMAL_INFEASIBLE, iterations, objective, assessment, elapsed, raw
        )

    def _hand_over(self, p: _Pass) -> QPSolution:
        """The record of a pass, raised as an error or returned (see :meth:`AnswerChecker.finish`)."""
        return self.checker.finish(
            p.x,
            p.y,
            status=p.status,
            ok=p.solved,
            iterations=p.iterations,
            solve_time=p.elapsed,
            objective=p.objective,
            infeasible=p.infeasible,
            raw=p.raw,
            assessment=p.assessment,
        )

    def _recover(self, x, y, status: str, iterations: int, assessment: Assessment):
        """A refused "solved" answer: refine it on its active set, else re-solve cold (and refine that).

        Returns ``(x, y, status, iterations, assessment)`` of the first
        answer the checks accept, or of the original answer (with the
        attempts in the status) when none is.
        """
        checker = self.checker
        if not assessment.refined:  # the checks did not already try (and fail) to find its KKT point
            found = self._adopt(checker.refine(x, y))
            if found is not None:
                return found[0], found[1], f"{status}; {found[2]}", iterations, found[3]
        self._osqp.warm_start(x=np.zeros(checker.q.size), y=np.zeros(checker.l.size))
        x_c, y_c, info, _ = self._run()
        iterations += info.iter
        if info.status_val == _SOLVED:
            cold = f"{status}; re-solved cold: {info.status}{_POLISH_TEXT.get(info.status_polish, '')}"
            checked = checker.assess(x_c, y_c, ok=True)
            found = self._adopt(checked.kkt_point)
            if found is None and checked.accepted:
                return x_c, y_c, cold, iterations, checked
            if found is None and not checked.refined:
                found = self._adopt(checker.refine(x_c, y_c))
            if found is not None:
                return found[0], found[1], f"{cold}, {found[2]}", iterations, found[3]
        tried = "; neither a refinement on its active set nor a cold re-solve gave an accurate answer"
        return x, y, status + tried, iterations, assessment

    def _adopt(self, point: KKTPoint | None):
        """``(z, y, what was done, assessment)`` for a KKT point of
        :func:`~perfect_control.solvers.kkt.refine_on_active_set` that the checks accept
        (it then also warm starts the next solve); ``None`` for no point or a refused one."""
        if point is None:
            return None
        z_r, y_r, solves = point
        checked = self.checker.assess(z_r, y_r, ok=True)
        if not checked.accepted:
            return None
        self._osqp.warm_start(x=z_r, y=y_r)
        what = f"refined on its active set ({solves} KKT solve{'' if solves == 1 else 's'})"
        return z_r, y_r, what, checked
