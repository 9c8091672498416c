"""Stage 2 of the bounded minimum-norm pair from the active set of stage 1: solved in closed form, certified.

With bounds, the minimum-norm one-step QP is a lexicographic pair
(:mod:`~perfect_control.qp.one_step_problem`): stage 1 finds ``u*``, a
minimiser of ``||M u - r||`` over the box ``lo <= u <= hi``, and stage 2

.. math::  \\min_u \\tfrac12 \\|u\\|^2 \\quad \\text{s.t.} \\quad lo \\le u \\le hi, \\quad G u = G u^*

(``G`` the full-row-rank skeleton factor of ``M = F G``). Stage 2 is
strictly convex, and on a given active set its minimiser and multipliers are
one ``r x r`` Cholesky solve (:func:`~perfect_control.qp.lexicographic_kernel.second_stage`
states the formulas). Stage 1's solver,
:class:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver`,
says which active set certified its answer
(:attr:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver.active_set`).
Its variables with a non-zero gradient stay at their sides in stage 2 (every
minimiser of stage 1 has them there), but a variable free in stage 1 can
meet a side once the norm is minimised, and a degenerate one (zero gradient)
can leave it; :class:`SecondStageOnActiveSet` starts from that active set and
corrects it by a primal-dual active-set iteration, in one compiled call of
at most :data:`PASSES` active sets.

The iteration's tests only steer. The pair it settles on is handed to stage
2's solver, which certifies it on its own problem as it certifies its own
answers (:meth:`~perfect_control.solvers.contract.QPSolver.accept_point`: in
the box and ``G u = G u*`` to the primal tolerance, the error the KKT
residuals imply within the dual tolerance, every multiplier pointing at its
side). A pair not settled within :data:`PASSES`, a free set on which
``G_f`` has not full row rank (the multiplier is then not unique), or a pair
the solver's test refuses goes to stage 2's solver, which solves the stage.
Used by :class:`~perfect_control.qp.one_step.OneStepQP` with ``solver="auto"``
and the ``"min-norm"`` formulation.
"""

from __future__ import annotations

import numpy as np

from ..errors import InvalidParameterError
from ..solvers.box_least_squares import BoxLeastSquaresSolver
from ..solvers.contract import QPSolution, QPSolver
from .one_step_problem import OneStepProblem

__all__ = ["PASSES", "SOURCE", "SecondStageOnActiveSet"]

#: Active sets the iteration may visit before it gives up (stage 2's solver then solves the stage).
PASSES = 6
#: What the record of an accepted pair names as its source.
SOURCE = "the minimum-norm point on an active set corrected from stage 1's"

_empty = np.empty
_solve = None  # lexicographic_kernel.second_stage, imported at the first step (numba's import is slow)


def _load_kernel():
    global _solve
    from .lexicographic_kernel import second_stage

    _solve = second_stage
    return second_stage


class SecondStageOnActiveSet:
    """Stage 2 of a bounded ``"min-norm"`` pair from stage 1's certified active set (see the module docstring).

    Parameters
    ----------
    problem:
        A lexicographic ``"min-norm"`` :class:`~perfect_control.qp.one_step_problem.OneStepProblem`
        (stage 2's rows: the box ``I``, then ``G``).
    first:
        Stage 1's solver; its :attr:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver.active_set`
        starts the iteration.
    second:
        Stage 2's solver, which certifies the pair (and solves the stage when it is not accepted).

    Raises
    ------
    InvalidParameterError
        ``problem`` is not a lexicographic ``"min-norm"`` problem in the package's layout.
    """

    def __init__(self, problem: OneStepProblem, first: BoxLeastSquaresSolver, second: QPSolver) -> None:
        nu = problem.M.shape[1]
        A = problem.stages[1].problem.A.toarray() if problem.lexicographic else np.zeros((0, nu))
        G = np.asarray(problem.G, dtype=np.float64)
        if problem.formulation != "min-norm" or not np.array_equal(A, np.vstack([np.eye(nu), G])):
            raise InvalidParameterError(
                "the second stage on an active set needs a lexicographic 'min-norm' one-step problem whose stage 2 "
                "has the rows [I; G] (the package's layout)."
            )
        K = np.linalg.solve(G @ G.T, G)  # w = (G G')^{-1} G g solves G'w = g
        self._GK = np.ascontiguousarray(np.vstack([G, K]))
        self._box = np.ascontiguousarray(np.vstack([problem.u_min, problem.u_max]), dtype=np.float64)
        self._rows = slice(nu, nu + G.shape[0])  # stage 2's equality rows
        self._nu, self._m = nu, nu + G.shape[0]
        self._c = np.empty(G.shape[0])  # G u*, copied by the checker (take_equalities)
        self.first, self.second = first, second
        checker = second.checker
        self._tolerances = np.array([checker.primal_tolerance, checker.dual_tolerance])

    def __call__(self, z1: np.ndarray, dual: np.ndarray) -> QPSolution | None:
        """Stage 2's answer for stage 1's point ``z1`` (``u* = clip(z1, lo, hi)``) and multipliers ``dual`` if
        the iteration settles and the pair is certified, else ``None`` (stage 2's solver then solves the
        stage). The answer's input is in the box exactly."""
        signs = self.first.active_set
        if signs is None:
            return None
        solve = _solve if _solve is not None else _load_kernel()
        z, y, c = _empty(self._nu), _empty(self._m), self._c  # z, y: the answer's own; c: scratch
        code, visited = solve(z1, dual, self._GK, self._box, signs, self._tolerances, PASSES, z, y, c)
        if code:
            return None
        # l = u = G u* on the equality rows; the record's iterations: the active sets visited
        return self.second.accept_point(z, y, source=SOURCE, equalities=(self._rows, c), iterations=visited)
