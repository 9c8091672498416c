"""The shared part of the adapters to libraries with many backends (qpsolvers, CasADi's conic plugins).

Such libraries take simple bounds on single variables (``lb <= z <= ub``)
apart from general rows; :func:`split_box_rows` finds those rows of ``A``
and :class:`BackendSolver` maps vectors and duals between the two forms.
"""

from __future__ import annotations

from abc import abstractmethod

import numpy as np
import scipy.sparse as sp

from ..errors import InvalidParameterError
from .checker import AnswerChecker
from .contract import QPProblem, QPSolver

__all__ = ["split_box_rows", "BackendSolver"]


def split_box_rows(A: sp.spmatrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split the rows of ``A`` into simple bounds on single variables and general rows.

    A row with exactly one non-zero, equal to 1, bounds one variable
    (``l_i <= z_j <= u_i``); solvers with a separate box (``lb <= z <= ub``)
    handle those better. Only the first such row of each variable is taken.

    Returns
    -------
    box_rows, box_vars, general_rows:
        Row indices of the bound rows, the variable each bounds, and the
        indices of the remaining rows.
    """
    A = sp.csr_matrix(A)
    box_rows: list[int] = []
    box_vars: list[int] = []
    taken: set[int] = set()
    for i in range(A.shape[0]):
        start, stop = A.indptr[i], A.indptr[i + 1]
        data = A.data[start:stop]
        nonzero = data != 0
        if np.count_nonzero(nonzero) == 1 and data[nonzero][0] == 1.0:
            j = int(A.indices[start:stop][nonzero][0])
            if j not in taken:
                taken.add(j)
                box_rows.append(i)
                box_vars.append(j)
    general = np.setdiff1d(np.arange(A.shape[0]), np.asarray(box_rows, dtype=int))
    return np.asarray(box_rows, dtype=int), np.asarray(box_vars, dtype=int), general


class BackendSolver(QPSolver):
    """An adapter to one backend of a library with many (``"qpsolvers:<name>"``, ``"casadi:<plugin>"``).

    Checks that the backend is available, names the solver
    ``"<family>:<backend>"``, sets up its
    :class:`~perfect_control.solvers.checker.AnswerChecker` (:attr:`checker`,
    which also holds the current vectors), splits the rows of ``A`` into
    bounds on single variables (the library's ``lb <= z <= ub``) and general
    rows (:func:`split_box_rows`), then calls the subclass's :meth:`_setup`
    with the options. :meth:`_box_bounds` and :meth:`_duals` map vectors
    between the two forms.

    Subclasses set :attr:`family`, :attr:`whole_rows` and implement
    :meth:`available`, :meth:`_setup` and :meth:`solve` (which hands the
    vectors to ``checker.take`` first and the answer to ``checker.finish``
    last).

    Parameters
    ----------
    backend:
        The backend's name within the family, one of :meth:`available`.
    problem:
        The QP (``P`` full symmetric).
    options:
        Backend options, merged by :meth:`_setup` over the package's defaults.
    primal_tolerance, dual_tolerance:
        See :class:`~perfect_control.solvers.checker.AnswerChecker`.
    verbose:
        Let the backend print.
    """

    #: The prefix of the solver names: ``"qpsolvers"`` or ``"casadi"``.
    family: str = ""
    #: Backends whose bound rows stay general rows (a backend that mishandles a separate box).
    whole_rows: frozenset[str] = frozenset()

    def __init__(
        self,
        backend: str,
        problem: QPProblem,
        options: dict | None = None,
        *,
        primal_tolerance: float,
        dual_tolerance: float | None = None,
        verbose: bool = False,
    ) -> None:
        available = self.available()
        if backend not in available:
            raise InvalidParameterError(
                f"{self.family} has no usable solver {backend!r} here; available: {', '.join(available)}."
            )
        self.name = f"{self.family}:{backend}"
        self.problem = problem
        self.verbose = bool(verbose)
        self.checker = AnswerChecker(problem, primal_tolerance, dual_tolerance, name=self.name)
        self.backend = backend
        if backend in self.whole_rows:
            empty = np.zeros(0, dtype=int)
            self._box_rows, self._box_vars, self._general = empty, empty, np.arange(problem.n_constraints)
        else:
            self._box_rows, self._box_vars, self._general = split_box_rows(problem.A)
        self._A_general = sp.csr_matrix(problem.A)[self._general]
        self._setup(dict(options or {}))

    @classmethod
    @abstractmethod
    def available(cls) -> tuple[str, ...]:
        """The backends usable here."""

    @abstractmethod
    def _setup(self, options: dict) -> None:
        """Set the backend up for :attr:`problem` (matrices fixed from now on)."""

    def _box_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lb, ub)`` over all variables from the current ``l``, ``u`` (``-inf``/``inf`` where unbounded)."""
        checker = self.checker
        n = checker.q.size
        lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
        lb[self._box_vars] = checker.l[self._box_rows]
        ub[self._box_vars] = checker.u[self._box_rows]
        return lb, ub

    def _duals(self, general: np.ndarray, box: np.ndarray | None) -> np.ndarray:
        """Duals of all rows from those of the general rows and the per-variable box duals (OSQP's signs)."""
        y = np.zeros(self.checker.l.size)
        y[self._general] = general
        if box is not None and self._box_rows.size:
            y[self._box_rows] = np.asarray(box)[self._box_vars]
        return y
