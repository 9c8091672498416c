"""The rule of ``solver="auto"``: an active-set solver (DAQP) for small and medium dense QPs, OSQP otherwise.

The per-step cost of the two solvers scales differently. DAQP keeps the
factorisation of the dense Hessian and the working set between solves: a step
whose active set changes by a few rows costs a few rank-one updates of a dense
factor, ``O(nz^2)`` each, and its answer is exact on its working set, which
the package certifies in a few matrix-vector products. OSQP factorises the
sparse KKT matrix once and runs ADMM iterations plus a polish per step, which
pays only when the QP is large and sparse. The rule
(:func:`choose_solver`) therefore gives a QP to ``"daqp"`` when

- it has at most :data:`DAQP_MAX_VARIABLES` variables (a dense ``nz x nz``
  Hessian the active-set updates work on), and
- its Hessian is positive definite (a Cholesky factorisation of ``P``
  succeeds and its smallest pivot is above rounding, ``nz eps ||P||``):
  DAQP needs that for a unique answer; on a positive semidefinite Hessian
  (a one-step QP's least-squares stage, the least-violation stage of
  prioritised soft output bounds) its proximal iterations can report an
  unbounded problem, and the checks can then certify only the part of the
  answer every minimiser shares;

and to ``"osqp"`` otherwise, with one exception: a least-squares QP over a
box (``P = M^T M``, ``A = I``) whose factor ``M`` is given
(:class:`~perfect_control.solvers.box_least_squares.LeastSquaresFactor`, as
the bounded one-step QP's first stage passes it) goes to ``"daqp"`` even when
``P`` is singular: DAQP's proximal iterations solve it, and
:class:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver`
certifies the part of the answer every minimiser shares on its active set,
through the columns of ``M``, in a few matrix-vector products (OSQP plus a
KKT solve per step cost 30 times a raw DAQP loop there). Each choice comes with its reason
(:class:`SolverChoice`), which controllers put in their :meth:`settings`
and records carry as their ``solver``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .box_least_squares import LeastSquaresFactor, is_box
from .contract import QPProblem

__all__ = ["AUTO", "DAQP_MAX_VARIABLES", "SolverChoice", "choose_solver"]

#: The name that asks for the rule.
AUTO = "auto"

#: Largest QP (variables) given to DAQP by ``solver="auto"``: a dense Hessian of 9 10^6 entries (72 MB), the
#: size of a condensed MPC with N nu = 3000 (e.g. N = 100, nu = 30); beyond it a sparse formulation with
#: OSQP scales better. Measured on the speed grid's random (20, 30, 25) plant (benchmarks/speed_grid.py,
#: 2026-12-23): the condensed QP on DAQP took 4.9 ms a step at 1500 variables (N = 50; the sparse QP on
#: OSQP 12.4 ms) and 25 ms at 3000 (N = 100; OSQP sparse ~220 ms, a bare OSQP loop 39 ms), within 1.3x of
#: a raw DAQP loop; its price is DAQP's set-up, ~26 s at 3000 variables (the sparse QP's, under 1 s).
DAQP_MAX_VARIABLES = 3000


@dataclass(frozen=True)
class SolverChoice:
    """The solver ``solver="auto"`` picked for one QP, and why."""

    name: str
    reason: str


def _positive_definite(P: np.ndarray) -> bool:
    """Whether a Cholesky factorisation of the symmetric ``P`` succeeds with pivots above rounding."""
    n = P.shape[0]
    if n == 0:
        return True
    H = 0.5 * (P + P.T)
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return False
    scale = float(np.abs(H).sum(axis=1).max())
    return bool(np.diag(L).min() ** 2 > n * np.finfo(np.float64).eps * scale)


def choose_solver(problem: QPProblem, least_squares: LeastSquaresFactor | None = None) -> SolverChoice:
    """The solver for ``problem`` by the rule of the module docstring: ``"daqp"`` or ``"osqp"``.

    ``least_squares``: the factor ``M`` of ``P = M^T M`` when the problem is a least-squares QP.
    """
    n = problem.n_variables
    if n > DAQP_MAX_VARIABLES:
        return SolverChoice("osqp", f"{n} variables > {DAQP_MAX_VARIABLES}: a sparse solver scales better")
    if not _positive_definite(problem.P.toarray()):
        if least_squares is not None and is_box(problem):
            return SolverChoice(
                "daqp",
                f"{n} variables <= {DAQP_MAX_VARIABLES}, least squares over a box with its factor M (singular "
                "Hessian M'M): DAQP's proximal iterations, certified on the active set through M",
            )
        return SolverChoice("osqp", "the Hessian is only positive semidefinite: DAQP needs it positive definite")
    return SolverChoice("daqp", f"{n} variables <= {DAQP_MAX_VARIABLES}, positive definite Hessian: active set")
