"""QP solver adapters behind one contract (:mod:`perfect_control.solvers.contract`).

``make_solver(name, problem)`` sets a solver up once for a problem's matrices;
``solver.solve(q, l, u)`` updates only vectors and returns a
:class:`~perfect_control.solvers.contract.QPSolution` with its
:class:`~perfect_control.solvers.contract.SolveRecord`, or raises
:class:`~perfect_control.errors.SolverError` (``InfeasibleError`` for
infeasible constraints) carrying the record.

Solver names:

- ``"osqp"``: OSQP's own Python API, ``update`` + warm start, a checked
  first pass at eps 1e-4 and the accurate settings when it is refused
  (:mod:`~perfect_control.solvers.osqp_solver`);
- ``"daqp"``: DAQP's own ``daqp.Model``, the dense Hessian factorised once,
  ``update`` of the changed vectors and the working set kept between solves
  (:mod:`~perfect_control.solvers.daqp_solver`);
- ``"auto"``: ``"daqp"`` for a small or medium QP with a positive definite
  Hessian, or a least-squares QP over a box whose factor is given
  (:mod:`~perfect_control.solvers.box_least_squares`), ``"osqp"`` otherwise
  (:func:`~perfect_control.solvers.selection.choose_solver`; the solver set up
  names itself in its records);
- ``"qpsolvers:<name>"``: a backend of qpsolvers, solved afresh each call
  (:mod:`~perfect_control.solvers.qpsolvers_solver`);
- ``"casadi:<plugin>"``: a CasADi conic plugin
  (:mod:`~perfect_control.solvers.casadi_solver`).

:func:`available_solvers` lists those usable here. :data:`PRIMAL_TOLERANCE`
and :data:`DUAL_TOLERANCE` are the accepted constraint violation and the
accepted error of ``z`` implied by the KKT residuals per solver (beyond them an
answer raises ``SolverError``; see
:class:`~perfect_control.solvers.checker.AnswerChecker` for how a residual is
turned into an error through the curvature of ``P``), and
:data:`EXPECTED_ACCURACY`
the accuracy the package expects of each solver on the small, well-scaled
one-step problems (``|u - u_law|_inf`` relative to ``max(1, |u_law|_inf)``),
each entry with its reason.
"""

from __future__ import annotations

from functools import cache

import qpsolvers

from .._validation import as_nonnegative_float, as_solver_options
from ..errors import InvalidParameterError, InvalidTypeError
from .box_least_squares import BoxLeastSquaresSolver, LeastSquaresFactor, is_box
from .casadi_solver import CasadiSolver, casadi_plugins
from .contract import (
    DEFAULT_DUAL_TOLERANCE,
    DEFAULT_PRIMAL_TOLERANCE,
    QPProblem,
    QPSolution,
    QPSolver,
    SolveRecord,
    Tolerance,
)
from .daqp_solver import DAQP_DEFAULTS, DAQPSolver
from .osqp_solver import OSQP_DEFAULTS, OSQP_FIRST_PASS, OSQPSolver
from .qpsolvers_solver import QpsolversSolver
from .selection import AUTO, DAQP_MAX_VARIABLES, SolverChoice, choose_solver

__all__ = [
    "make_solver",
    "available_solvers",
    "primal_tolerance",
    "dual_tolerance",
    "expected_accuracy",
    "PRIMAL_TOLERANCE",
    "DUAL_TOLERANCE",
    "EXPECTED_ACCURACY",
    "OSQP_DEFAULTS",
    "DAQP_DEFAULTS",
    "OSQP_FIRST_PASS",
    "AUTO",
    "DAQP_MAX_VARIABLES",
    "SolverChoice",
    "choose_solver",
    "LeastSquaresFactor",
    "QPProblem",
    "QPSolution",
    "QPSolver",
    "SolveRecord",
    "Tolerance",
]

#: Accepted constraint violation (relative to ``max(1, ||Az||_inf)``) per solver; others use the default.
PRIMAL_TOLERANCE: dict[str, Tolerance] = {
    "default": DEFAULT_PRIMAL_TOLERANCE,
}

#: Accepted error of ``z`` implied by the KKT residuals (relative to ``max(1, ||z||_inf)``; without
#: curvature, the relative stationarity / complementarity residual) per solver; others use the default.
DUAL_TOLERANCE: dict[str, Tolerance] = {
    "default": DEFAULT_DUAL_TOLERANCE,
}

_EXACT = "active-set solver: the answer solves the KKT system of the final active set, exact to rounding"
_POLISHED = "ADMM at eps 1e-10 followed by polishing (reduced KKT solve): exact to rounding when polishing succeeds"
_IPM = "interior point at tolerances ~1e-10: the answer approaches the solution to about the stopping tolerance"

#: Expected ``|u - u_law|_inf / max(1, |u_law|_inf)`` on the one-step min-norm problem, with the reason.
EXPECTED_ACCURACY: dict[str, Tolerance] = {
    "osqp": Tolerance(
        1e-7,
        "ADMM to eps 1e-4 then polishing, the point checked (else ADMM to eps 1e-10 and polishing): exact to "
        "rounding when polishing succeeds, which the checks verify",
    ),
    "qpsolvers:osqp": Tolerance(1e-7, _POLISHED + " (same OSQP, solved from scratch)"),
    "casadi:osqp": Tolerance(1e-7, _POLISHED + " (CasADi's bundled OSQP)"),
    "daqp": Tolerance(1e-9, _EXACT + " (DAQP's own Model, warm started from the last working set)"),
    "qpsolvers:daqp": Tolerance(1e-9, _EXACT),
    "casadi:daqp": Tolerance(1e-9, _EXACT),
    "qpsolvers:quadprog": Tolerance(1e-9, _EXACT + " (Goldfarb-Idnani dual method)"),
    "casadi:qpoases": Tolerance(1e-9, _EXACT + " (online active set)"),
    "casadi:qrqp": Tolerance(1e-9, _EXACT + " (CasADi's QR-based active set)"),
    "qpsolvers:highs": Tolerance(1e-8, "HiGHS QP active-set method with feasibility tolerances 1e-10"),
    "casadi:highs": Tolerance(1e-8, "HiGHS QP active-set method with feasibility tolerances 1e-10"),
    "qpsolvers:proxqp": Tolerance(1e-7, "proximal augmented Lagrangian at eps_abs 1e-10, no polishing step"),
    "casadi:proxqp": Tolerance(1e-7, "proximal augmented Lagrangian at eps_abs 1e-10, no polishing step"),
    "qpsolvers:clarabel": Tolerance(1e-7, _IPM),
    "qpsolvers:piqp": Tolerance(1e-7, _IPM + " (proximal interior point)"),
    "casadi:hpipm": Tolerance(1e-7, _IPM + " (HPIPM, the QP as one stage)"),
    "qpsolvers:scs": Tolerance(1e-7, "conic operator splitting (SCS) at eps 1e-10, no polishing: ~1e-9 here"),
}

_UNLISTED = Tolerance(1e-6, "solver not characterised here: a loose default; add an entry once measured")


def primal_tolerance(name: str) -> Tolerance:
    """The accepted constraint violation for solver ``name`` (see :data:`PRIMAL_TOLERANCE`)."""
    return PRIMAL_TOLERANCE.get(name, PRIMAL_TOLERANCE["default"])


def dual_tolerance(name: str) -> Tolerance:
    """The accepted KKT residual for solver ``name`` (see :data:`DUAL_TOLERANCE`)."""
    return DUAL_TOLERANCE.get(name, DUAL_TOLERANCE["default"])


def expected_accuracy(name: str) -> Tolerance:
    """The expected agreement of solver ``name`` with the law (see :data:`EXPECTED_ACCURACY`)."""
    return EXPECTED_ACCURACY.get(name, _UNLISTED)


@cache
def _available() -> tuple[str, ...]:
    names = ["osqp", "daqp"]
    names += [f"qpsolvers:{s}" for s in sorted(qpsolvers.available_solvers)]
    names += [f"casadi:{p}" for p in casadi_plugins()]
    return tuple(names)


def available_solvers() -> list[str]:
    """Names accepted by :func:`make_solver` here: ``"osqp"``, ``"daqp"``, ``"qpsolvers:*"``, ``"casadi:*"``
    (and ``"auto"``, which picks one of the first two)."""
    return list(_available())


def make_solver(
    name: str,
    problem: QPProblem,
    options: dict | None = None,
    verbose: bool = False,
    *,
    least_squares: LeastSquaresFactor | None = None,
) -> QPSolver:
    """Set a solver up once for ``problem``'s matrices.

    Parameters
    ----------
    name:
        ``"osqp"``, ``"daqp"``, ``"qpsolvers:<backend>"`` or ``"casadi:<plugin>"``; see
        :func:`available_solvers`. ``"auto"`` picks ``"daqp"`` or ``"osqp"`` for this problem
        (:func:`~perfect_control.solvers.selection.choose_solver`); it takes no solver options
        beyond the two tolerances.
    problem:
        The QP; its ``P`` and ``A`` are fixed from now on, its vectors are
        the starting ones (``solve(q, l, u)`` replaces them).
    options:
        Solver options merged over the package's accurate defaults. The keys
        ``"primal_tolerance"`` and ``"dual_tolerance"`` (floats) are the
        adapter's own: the accepted constraint violation and the accepted
        error implied by the KKT residuals
        (see :class:`~perfect_control.solvers.checker.AnswerChecker`; defaults
        :data:`PRIMAL_TOLERANCE`, :data:`DUAL_TOLERANCE`).
    verbose:
        Let the solver print; by default nothing is printed.
    least_squares:
        For a least-squares QP over a box (``P = M^T M``, ``A = I``): the
        factor ``M`` and its rank tolerance. ``"auto"`` then gives a singular
        such QP to ``"daqp"`` as well, and ``"daqp"`` is the
        :class:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver`
        (DAQP certified on its active set through ``M``); other solvers ignore it.

    Raises
    ------
    InvalidParameterError
        Unknown or unavailable solver name, options the solver refuses (an
        unknown name or a value out of range, named; refused here, not at the
        first solve), or a ``primal_tolerance``/``dual_tolerance`` that is not
        a number >= 0.
    InvalidTypeError
        An option value of the wrong type (e.g. OSQP's ``max_iter=1.5``).
    NonFiniteError
        NaN or inf in the problem's matrices or ``q``, NaN in its bounds.
    SolverError
        The solver refused the problem at setup (e.g. a non-convex ``P``).
    """
    if not isinstance(name, str):
        raise InvalidTypeError(f"solver name must be a string such as 'osqp', got {type(name).__name__}.")
    if not isinstance(problem, QPProblem):
        raise InvalidTypeError(f"problem must be a QPProblem, got {type(problem).__name__}.")
    opts = as_solver_options(options, "options")
    tols = {
        key: as_nonnegative_float(opts.pop(key, default(name).value), f"the option {key!r}")
        for key, default in (("primal_tolerance", primal_tolerance), ("dual_tolerance", dual_tolerance))
    }
    tols["verbose"] = verbose
    family, _, backend = name.partition(":")
    if name == AUTO:
        if opts:
            raise InvalidParameterError(
                f"solver 'auto' takes no solver options ({', '.join(map(repr, opts))} given): they belong to one "
                "solver; name it (solver='osqp' or 'daqp') to pass its options."
            )
        name = choose_solver(problem, least_squares).name
    if name == "osqp":
        return OSQPSolver(problem, opts, **tols)
    if name == "daqp" and least_squares is not None and is_box(problem):
        return BoxLeastSquaresSolver(problem, least_squares, opts, **tols)
    if name == "daqp":
        return DAQPSolver(problem, opts, **tols)
    if family == "qpsolvers" and backend:
        return QpsolversSolver(backend, problem, opts, **tols)
    if family == "casadi" and backend:
        return CasadiSolver(backend, problem, opts, **tols)
    raise InvalidParameterError(
        f"unknown solver {name!r}; use 'osqp', 'daqp', 'qpsolvers:<name>' or 'casadi:<plugin>'. "
        f"Available here: {', '.join(available_solvers())}."
    )
