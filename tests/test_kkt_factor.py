"""The KKT factor kept across steps, and the per-step certificate that measures an answer with it.

On a large, ill-conditioned condensed MPC (``||P|| / mu ~ 1e8``) the residual bound ``||r|| / mu``
refused nearly every DAQP answer, and each refused answer was measured against a KKT point found by
a dense LU of the whole KKT system (22 of 34 ms a step). The measurement now uses ``P^{-1}``, kept
across steps (:class:`~perfect_control.solvers.kkt.KKTFactor`): the same certificate (the distance to
a verified KKT point plus that point's own residual bound), a few products instead of a factorisation.

Oracles: numpy's dense solve of the full KKT matrix, quadprog on the QP, and perturbations whose
size is known by construction.
"""

from __future__ import annotations

import numpy as np
import pytest
import quadprog
import scipy.sparse as sp

from perfect_control.errors import SolverError
from perfect_control.solvers import make_solver
from perfect_control.solvers.checker import AnswerChecker
from perfect_control.solvers.contract import QPProblem
from perfect_control.solvers.kkt import KKTFactor, refine_on_active_set

DUAL_TOL = 1e-6  # the package's default dual tolerance: the limit the certificates are held to


def _kkt_oracle(P, q, A, rows, b):
    """``[z; y_a]`` of the KKT system, by numpy's dense solve of the whole matrix."""
    k = len(rows)
    Aa = A[rows]
    K = np.block([[P, Aa.T], [Aa, np.zeros((k, k))]])
    return np.linalg.solve(K, np.concatenate([-q, b]))


def _pd(n, seed, cond=1e3):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return (Q * np.geomspace(1.0, cond, n)) @ Q.T


@pytest.mark.parametrize("unit_rows", [True, False])
def test_the_factor_solves_the_kkt_system_of_any_rows_as_a_dense_solve_does(unit_rows):
    n, rng = 40, np.random.default_rng(1)
    P, q = _pd(n, 2), rng.standard_normal(n)
    A = np.eye(n) if unit_rows else rng.standard_normal((25, n))
    factor = KKTFactor.of(P, sp.csr_matrix(A))
    assert (factor.cols is not None) is unit_rows
    for rows in (np.arange(0), np.array([3]), np.array([0, 4, 9, 17, 20])):
        b = rng.standard_normal(rows.size)
        want = _kkt_oracle(P, q, A, rows, b)
        for start in (np.zeros(n + rows.size), want + 1e-3 * rng.standard_normal(n + rows.size)):
            got = factor.solve(q, rows, b, start[:n], start[n:])
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * max(1.0, np.abs(want).max()))


def test_the_factor_is_refused_for_a_singular_or_indefinite_p_and_dependent_rows():
    n = 10
    P = _pd(n, 3)
    singular = P - np.linalg.eigvalsh(P)[0] * np.eye(n)  # smallest eigenvalue moved to 0
    assert KKTFactor.of(singular, sp.identity(n, format="csr")) is None
    assert KKTFactor.of(-P, sp.identity(n, format="csr")) is None
    A = np.vstack([np.eye(n), np.eye(n)[:1]])  # row 10 repeats row 0
    factor = KKTFactor.of(P, sp.csr_matrix(A))
    assert factor.solve(np.ones(n), np.array([0, 10]), np.array([0.5, 0.5]), np.zeros(n), np.zeros(2)) is None


def test_refinement_with_the_factor_falls_back_on_dependent_rows_and_finds_the_minimiser():
    n = 8
    P, q = _pd(n, 4), np.random.default_rng(5).standard_normal(n) * 5
    A = np.vstack([np.eye(n), np.eye(n)[:2]])  # rows 8, 9 repeat rows 0, 1: S singular when both are active
    l, u = -0.1 * np.ones(n + 2), 0.1 * np.ones(n + 2)
    z_qp = quadprog.solve_qp(P, -q, np.vstack([A, -A]).T, np.concatenate([l, -u]))[0]
    at = np.concatenate([z_qp, z_qp[:2]])
    y = np.where(at >= 0.1 - 1e-9, 1.0, np.where(at <= -0.1 + 1e-9, -1.0, 0.0))  # quadprog's set, ...
    assert y[0] != 0 and y[8] != 0  # ... with both copies of row 0 active: S is singular
    start = z_qp + 1e-3 * np.random.default_rng(6).standard_normal(n)
    factor = KKTFactor.of(P, sp.csr_matrix(A))
    rows = np.flatnonzero(y)
    assert factor.solve(q, rows, np.sign(y[rows]) * 0.1, start, y[rows]) is None
    point = refine_on_active_set(P, q, A, l, u, start, y, primal_tolerance=1e-9, dual_tolerance=1e-9, factor=factor)
    assert point is not None
    np.testing.assert_allclose(point.z, z_qp, atol=1e-9)


# ------------------------------------------------------------------ the per-step certificate
def _box_qp(n=300, seed=6, top=30.0):
    """A condensed-MPC-like box QP: P = 2 (M'M + R I) with R = 1e-3 and an ill-conditioned M (cond(P) ~ 1e6)."""
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    M = (Q * np.geomspace(1e-3, top, n)) @ Q.T
    P = 2.0 * (M.T @ M + 1e-3 * np.eye(n))
    q = P @ (2.0 * rng.standard_normal(n))
    l, u = -np.ones(n), np.ones(n)
    z = quadprog.solve_qp(P, -q, np.vstack([np.eye(n), -np.eye(n)]).T, np.concatenate([l, -u]))[0]
    lower, upper = z <= l + 1e-9, z >= u - 1e-9
    rows = np.flatnonzero(lower | upper)
    sol = _kkt_oracle(P, q, np.eye(n), rows, np.where(lower, l, u)[rows])  # the exact point of quadprog's set
    z_star, y_star = sol[:n], np.zeros(n)
    y_star[rows] = sol[n:]
    problem = QPProblem(sp.csc_matrix(P), q, sp.identity(n, format="csc"), l, u)
    return problem, z_star, y_star, ~(lower | upper)


def _weak_and_stiff_perturbation(problem, free, size):
    """A move of the free variables along the stiffest direction of P on them: ||P dz|| / mu ~ 1e6 ||dz||."""
    P = problem.P.toarray()[np.ix_(free, free)]
    _, V = np.linalg.eigh(P)
    dz = np.zeros(problem.n_variables)
    dz[free] = size * V[:, -1] / np.abs(V[:, -1]).max()
    return dz


def test_an_answer_the_bound_refuses_is_certified_by_its_measured_error_and_the_estimate_covers_the_error():
    problem, z_star, y_star, free = _box_qp()
    checker = AnswerChecker(problem, 1e-7, name="test")
    assert checker._refiner.factor is None
    z = z_star + _weak_and_stiff_perturbation(problem, free, 1e-8)  # off by 1e-8, residual bound ~1e-3
    mu = checker.curvature()
    r = problem.P @ z + problem.q + y_star
    assert np.linalg.norm(r) / mu > 100 * DUAL_TOL * max(1.0, np.abs(z).max())  # the bound alone refuses
    for step in range(4):  # as an adapter does: the quick path, then assess if it refuses
        factor = bool(checker._refiner.factor)  # built at the second refinement, by assess
        accepted = checker.quick_accept(z, y_star)
        if not factor:  # no factor yet: the answer goes to assess, which measures it by a dense KKT solve
            assert accepted is None and step < 2
            assessment = checker.assess(z, y_star, ok=True)
            assert assessment.accepted and assessment.refined
            estimate = assessment.error_estimate
        else:  # the quick path measures it with the factor kept
            assert accepted is not None
            estimate = accepted[0]
        assert np.abs(z - z_star).max() <= estimate <= DUAL_TOL * max(1.0, np.abs(z).max())
    assert checker._refiner.factor


def test_a_point_off_beyond_the_tolerance_is_refused_by_the_measured_path():
    problem, z_star, y_star, free = _box_qp()
    checker = AnswerChecker(problem, 1e-7, name="test")
    checker.refine(z_star, y_star)
    checker.refine(z_star, y_star)  # the factor is built
    assert checker._refiner.factor
    z = z_star + _weak_and_stiff_perturbation(problem, free, 1e-4)  # off by 1e-4 (oracle: by construction)
    assert checker.quick_accept(z, y_star) is None
    assessment = checker.assess(z, y_star, ok=True)
    assert not assessment.accepted and assessment.error_estimate >= 0.5e-4
    with pytest.raises(SolverError, match="distance"):
        checker.finish(z, y_star, status="optimal", ok=True, iterations=1, solve_time=0.0)


def test_the_minimiser_of_a_wrong_working_set_is_refused():
    """A row held at its bound with a multiplier of the wrong sign: a KKT point of the wrong set, not the minimiser."""
    problem, z_star, y_star, free = _box_qp()
    P, q, n = problem.P.toarray(), problem.q, problem.n_variables
    j = int(np.flatnonzero(free)[np.argmax(z_star[free])])  # the free variable nearest its upper bound...
    rows = np.append(np.flatnonzero(~free), j)
    b = np.where(z_star > 0, 1.0, -1.0)[rows]
    b[-1] = -1.0  # ...held at its lower bound instead
    sol = _kkt_oracle(P, q, np.eye(n), rows, b)
    z_w, y_w = sol[:n], np.zeros(n)
    y_w[rows] = sol[n:]
    assert y_w[j] > 0 and np.abs(z_w - z_star).max() > 1e-2  # the wrong sign, and far from the minimiser
    checker = AnswerChecker(problem, 1e-7, name="test")
    for _ in range(3):  # before and after the factor is built
        assert checker.quick_accept(z_w, y_w) is None
        assert not checker.assess(z_w, y_w, ok=True).accepted


def test_nan_in_the_answer_is_refused_with_the_factor_kept():
    problem, z_star, y_star, free = _box_qp()
    checker = AnswerChecker(problem, 1e-7, name="test")
    checker.refine(z_star, y_star)
    checker.refine(z_star, y_star)
    assert checker._refiner.factor
    for bad_z, bad_y in ((np.where(free, np.nan, z_star), y_star), (z_star, np.where(free, y_star, np.nan))):
        assert checker.quick_accept(bad_z, bad_y) is None
        assert not checker.assess(bad_z, bad_y, ok=True).accepted


def test_daqp_answers_on_the_box_qp_agree_with_quadprog_within_their_estimate_step_after_step():
    problem, z_star, _, _ = _box_qp()
    solver = make_solver("daqp", problem)
    rng = np.random.default_rng(7)
    P = problem.P.toarray()
    for step in range(4):
        q = problem.q + (0.0 if step == 0 else 0.3) * (P @ rng.standard_normal(problem.n_variables))
        z_qp = quadprog.solve_qp(P, -q, np.vstack([np.eye(q.size), -np.eye(q.size)]).T, -np.ones(2 * q.size))[0]
        sol = solver.solve(q=q)
        assert sol.record.success
        assert np.abs(sol.z - z_qp).max() <= sol.record.error_estimate + 1e-9  # the estimate covers the error
        assert np.abs(sol.z - z_qp).max() <= DUAL_TOL
