"""A checker that keeps a large sparse problem sparse: the same verdicts, no dense copy of P or A.

OSQP's checker held dense copies of ``P`` and ``A`` (about 1.15 GB for the sparse MPC of the speed
grid's random (20, 30, 25) plant at N = 100) and multiplied densely per step. Asked to keep the
problem sparse (:class:`~perfect_control.solvers.osqp_solver.OSQPSolver` asks), it keeps CSR
matrices when dense copies would be large. Oracles: quadprog on the QP, the dense checker's
verdicts on the same answers, and a condensed MPC solved by DAQP (another formulation and solver).
"""

from __future__ import annotations

import numpy as np
import pytest
import quadprog
import scipy.sparse as sp

from perfect_control import MPC
from perfect_control.core.random_plants import random_plant
from perfect_control.solvers import checks, make_solver
from perfect_control.solvers.checker import AnswerChecker
from perfect_control.solvers.contract import QPProblem


def _sparse_qp(n=80, seed=0):
    """A banded positive definite P, sparse general rows and a box: the shape of a sparse MPC's QP."""
    rng = np.random.default_rng(seed)
    P = sp.diags([4.0 + rng.random(n), -np.ones(n - 1), -np.ones(n - 1)], [0, -1, 1], format="csc")
    G = sp.random(n // 2, n, density=0.05, random_state=seed, format="csr") + sp.eye(n // 2, n, format="csr")
    A = sp.vstack([G, sp.identity(n)], format="csc")
    m = A.shape[0]
    l = np.concatenate([-0.5 * np.ones(n // 2), -0.3 * np.ones(n)])
    u = np.concatenate([0.5 * np.ones(n // 2), 0.3 * np.ones(n)])
    l[:3] = u[:3] = 0.1  # a few equality rows
    q = 3.0 * rng.standard_normal(n)
    assert m == n // 2 + n
    return QPProblem(P, q, A, l, u)


def _quadprog(problem):
    P, A = problem.P.toarray(), problem.A.toarray()
    eq = problem.l == problem.u
    C = np.vstack([A[eq], A[~eq], -A[~eq]]).T
    b = np.concatenate([problem.l[eq], problem.l[~eq], -problem.u[~eq]])
    return quadprog.solve_qp(P, -problem.q, C, b, meq=int(eq.sum()))[0]


def _forced_sparse(monkeypatch):
    monkeypatch.setattr(checks, "SPARSE_COPY_MIN", 0)


def test_a_checker_kept_sparse_holds_no_dense_matrix(monkeypatch):
    _forced_sparse(monkeypatch)
    problem = _sparse_qp()
    checker = AnswerChecker(problem, 1e-7, name="test", keep_sparse=True)
    n, m = problem.n_variables, problem.n_constraints
    assert checker.sparse and sp.issparse(checker.P) and sp.issparse(checker.A)
    solver = make_solver("osqp", problem)
    solver.solve()  # the checks ran (and refinements, if any)
    for owner in (solver.checker, solver.checker._refiner):
        for name in getattr(owner, "__slots__", ()) or vars(owner):
            value = getattr(owner, name, None)
            if isinstance(value, np.ndarray):
                assert value.size <= 2 * (n + m), (name, value.shape)  # vectors only, no n x n or m x n block
    assert not AnswerChecker(problem, 1e-7, name="test").sparse  # only when asked: DAQP's stays dense


def test_the_sparse_checker_judges_answers_as_the_dense_one_does(monkeypatch):
    problem = _sparse_qp()
    dense = AnswerChecker(problem, 1e-7, name="dense")
    _forced_sparse(monkeypatch)
    sparse = AnswerChecker(problem, 1e-7, name="sparse", keep_sparse=True)
    assert sparse.sparse and not dense.sparse
    sol = make_solver("osqp", problem).solve()
    z_qp = _quadprog(problem)
    assert np.abs(sol.z - z_qp).max() <= max(sol.record.error_estimate, 1e-9)  # the estimate covers the error
    rng = np.random.default_rng(3)
    cases = {
        "answer": (sol.z, sol.dual, True),
        "moved 1e-3": (sol.z + 1e-3 * rng.standard_normal(sol.z.size), sol.dual, False),
        "wrong-sign multipliers": (sol.z, -sol.dual, False),
        "NaN": (np.where(np.arange(sol.z.size) == 5, np.nan, sol.z), sol.dual, False),
    }
    for name, (z, y, accepted) in cases.items():
        a, b = dense.assess(z, y, ok=True), sparse.assess(z, y, ok=True)
        assert a.accepted is b.accepted is accepted, name
        if accepted:
            # the same formula; at rounding level (~1e-14 here) the products' summation order shows
            np.testing.assert_allclose(b.error_estimate, a.error_estimate, rtol=1e-6, atol=1e-12)
            np.testing.assert_allclose(b.stationarity, a.stationarity, rtol=1e-6, atol=1e-12)
            assert sparse.quick_accept(z, y) is not None or b.refined is a.refined
        else:
            assert sparse.quick_accept(z, y) is None, name


@pytest.mark.parametrize("steps", [4])
def test_a_large_sparse_mpc_on_osqp_is_kept_sparse_and_agrees_with_the_condensed_daqp_mpc(steps):
    plant = random_plant(np.random.default_rng(20240606), 20, 30, 25, delay=4)  # the speed grid's plant
    kw = dict(Q=1.0, R=1e-3, R_delta=0.0, u_min=-0.5, u_max=0.5)
    sparse = MPC(plant, 50, formulation="sparse", solver="osqp", **kw)
    assert sparse.solver.checker.sparse  # 2500 variables, 2500 rows: dense copies of 12.5 million entries
    condensed = MPC(plant, 50, formulation="condensed", solver="daqp", **kw)
    x, hist = np.zeros(plant.n), np.zeros((plant.delay - 1, plant.nu))
    rng = np.random.default_rng(4)
    for _ in range(steps):
        u_s, u_c = sparse.control(x, hist), condensed.control(x, hist)
        np.testing.assert_allclose(u_s, u_c, atol=1e-6)  # the MPC accuracy bar (benchmarks/speed_grid.py)
        x = plant.A @ x + plant.B @ hist[-1] + rng.standard_normal(plant.n)
        hist = np.vstack([hist[1:], u_c])
