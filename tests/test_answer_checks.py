"""An answer is judged from the point returned, and anything not finite refuses it.

- OSQP refuses an update it cannot represent and keeps the previous vectors: the adapter raises
  (it used to return the previous step's answer, status "solved", error estimate 6.5e-18).
- The per-step acceptance computes its residuals from the returned point: a point moved by 1e-3
  with OSQP's own report of the unmoved one is not accepted.
- NaN in any input of the checks refuses; an accepted answer always carries a finite error
  estimate (a singular Hessian's answer used to be accepted with estimate NaN).
- A violation within the primal tolerance is not free: through an ill-conditioned active row it
  moved a bounded stage's answer by 2e-5 (estimate 3e-10); its effect is bounded or measured.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from perfect_control import OneStepQP, PerfectControl, paper_example
from perfect_control.errors import NonFiniteError, SolverError
from perfect_control.solvers import checks, make_solver, osqp_shim
from perfect_control.solvers.checker import AnswerChecker
from perfect_control.solvers.contract import QPProblem

H0 = np.zeros((2, 4))  # example C's u_past (d = 3, nu = 4)


# ------------------------------------------------------------------ item: data OSQP cannot represent
@pytest.mark.parametrize("compiled", [True, False])
def test_data_beyond_osqps_infinity_is_refused_not_answered_by_the_previous_step(monkeypatch, compiled):
    if not compiled:
        monkeypatch.setattr(osqp_shim, "VERSION_SUPPORTED", False)  # the public OSQP.update path
    plant, _ = paper_example("C")
    qp, law = OneStepQP(plant, solver="osqp"), PerfectControl(plant)
    first = qp.control([1.0, 2.0], H0)
    with pytest.raises(SolverError, match=r"beyond OSQP's infinity .*rescale the plant's units") as info:
        qp.control([1e32, -7e31], H0)  # the law's input is ~1e30: the equality rows are beyond 1e30
    assert "kept the previous problem" in str(info.value)
    assert qp.solvers[0]._calls.direct is compiled
    # the next representable step is answered, for its own data (every vector is sent again)
    again = qp.control([1.0, 2.0], H0)
    np.testing.assert_allclose(again, law.control([1.0, 2.0], H0), atol=1e-12)
    np.testing.assert_allclose(again, first, atol=1e-12)


def _generic_qp() -> QPProblem:
    P = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    A = np.vstack([[1.0, 1.0, 1.0], [1.0, -1.0, 0.5], np.eye(3)])
    l = np.array([1.0, -0.5, -0.2, -0.2, -0.2])
    u = np.array([1.0, 0.2, 1.0, np.inf, 0.3])
    return QPProblem(sp.csc_matrix(P), np.array([-1.0, 2.0, -3.0]), sp.csc_matrix(A), l, u)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_refused_update_raises_naming_the_cause(monkeypatch, compiled):
    if not compiled:
        monkeypatch.setattr(osqp_shim, "VERSION_SUPPORTED", False)
    problem = _generic_qp()
    solver = make_solver("osqp", problem)
    good = solver.solve()
    l, u = problem.l.copy(), problem.u.copy()
    l[1], u[1] = 0.5, 0.2  # l > u: solve() does not validate, OSQP refuses
    with pytest.raises(SolverError, match=r"update of the vectors failed \(it validates l <= u\)"):
        solver.solve(l=l, u=u)
    with pytest.raises(SolverError, match=r"q\[0\] = nan is not finite"):
        solver.solve(q=np.array([np.nan, 0.0, 0.0]), l=problem.l, u=problem.u)
    back = solver.solve(q=problem.q, l=problem.l, u=problem.u)
    np.testing.assert_allclose(back.z, good.z, atol=1e-12)


# ------------------------------------------------------------------ item: residuals from the returned point
class _Shifted:
    """OSQP's calls, but the point handed back is moved by ``delta`` while OSQP's info (its residuals) stays."""

    direct = True

    def __init__(self, calls, delta: float) -> None:
        self._calls, self.delta = calls, delta

    def update(self, **vectors):
        return self._calls.update(**vectors)

    def solve(self):
        self._calls.solve()

    def result(self):
        x, y, info = self._calls.result()
        return x + self.delta, y, info


def test_a_shifted_point_with_osqps_report_kept_is_not_accepted():
    plant, x0 = paper_example("C")
    law = PerfectControl(plant)
    qp = OneStepQP(plant, solver="osqp")
    solver = qp.solvers[0]
    solver._calls = _Shifted(solver._calls, 1e-3)
    u = qp.control(x0, H0)
    record = qp.last_record
    # old code: the shifted point returned, status "solved", OSQP's residuals as the record's
    assert np.abs(u - law.control(x0, H0)).max() <= 1e-12
    assert record.status != "solved" and "refined on its active set" in record.status
    assert record.error_estimate <= 1e-6
    shifted = solver._calls._calls.result()[0] + 1e-3
    y = solver._calls._calls.result()[1]
    assert solver.checker.quick_accept(shifted, y) is None  # the cheap path refuses it from the point
    assert not solver.checker.assess(shifted, y, ok=True).accepted


def test_the_per_step_record_is_computed_from_the_point():
    plant, x0 = paper_example("C")
    qp = OneStepQP(plant)
    u = qp.control(x0, H0)
    rec, checker = qp.last_record, qp.solvers[0].checker
    Az = checker.A @ u
    assert rec.primal_residual == pytest.approx(np.abs(Az - checker.l).max(), abs=1e-18)
    assert rec.objective == pytest.approx(0.5 * u @ u, rel=1e-12)
    assert math.isfinite(rec.error_estimate) and rec.error_estimate <= 1e-6


# ------------------------------------------------------------------ item: NaN anywhere refuses
def _checker(problem=None) -> AnswerChecker:
    return AnswerChecker(problem or _generic_qp(), 1e-7, name="test")


def _exact(problem: QPProblem):
    sol = make_solver("qpsolvers:daqp", problem).solve() if "qpsolvers:daqp" in _solvers() else None
    if sol is None:
        sol = make_solver("osqp", problem).solve()
    return sol.z, sol.dual


def _solvers():
    from perfect_control.solvers import available_solvers

    return available_solvers()


@pytest.mark.parametrize("where", ["z", "y", "q", "l", "u"])
def test_nan_in_each_input_of_the_answer_checks_refuses(where):
    problem = _generic_qp()
    z, y = _exact(problem)
    checker = _checker(problem)
    assert checker.assess(z, y, ok=True).accepted  # the exact answer passes
    z, y = z.copy(), y.copy()
    q, l, u = problem.q.copy(), problem.l.copy(), problem.u.copy()
    {"z": z, "y": y, "q": q, "l": l, "u": u}[where][1] = np.nan
    checker.take(q, l, u)
    assert checker.quick_accept(z, y) is None
    verdict = checker.assess(z, y, ok=True)
    assert not verdict.accepted, where
    with pytest.raises(SolverError):
        checker.finish(z, y, status="solved", ok=True, iterations=1, solve_time=0.0)


@pytest.mark.parametrize("part", ["P", "A", "q", "l"])
def test_nan_in_the_problem_is_refused_at_setup(part):
    problem = _generic_qp()
    P, A, q, l = problem.P.copy(), problem.A.copy(), problem.q.copy(), problem.l.copy()
    if part == "P":
        P.data[0] = np.nan
    elif part == "A":
        A.data[0] = np.inf
    elif part == "q":
        q[0] = np.inf
    else:
        l[0] = np.nan
    bad = QPProblem(P, q, A, l, problem.u)
    for name in ("osqp", *[s for s in _solvers() if s in ("qpsolvers:daqp", "casadi:qpoases")]):
        with pytest.raises(NonFiniteError, match=f"problem's {part} holds"):
            make_solver(name, bad)


def test_the_pure_checks_propagate_nan_from_each_input():
    problem = _generic_qp()
    z, y = _exact(problem)
    P, A = problem.P.toarray(), problem.A.toarray()
    q, l, u = problem.q, problem.l, problem.u

    def with_nan(a):
        a = np.array(a, dtype=float)
        a.flat[0] = np.nan
        return a

    # primal_violation(A, z, l, u)
    for args in [(with_nan(A), z, l, u), (A, with_nan(z), l, u), (A, z, with_nan(l), u), (A, z, l, with_nan(u))]:
        assert math.isnan(checks.primal_violation(*args))
    # kkt_residuals(P, q, A, l, u, z, y): a NaN in the stationarity or in the complementarity
    base = (P, q, A, l, u, z, y)
    for i in range(7):
        args = list(base)
        args[i] = with_nan(args[i])
        stat, _, comp, _ = checks.kkt_residuals(*args)
        assert math.isnan(stat) or math.isnan(comp), i
    # complementarity_term(A, l, u, row_norms, z, y, mu): it reads the side each multiplier points at (the
    # violation check reads both), so the NaN bound is put on that side of row 0
    norms = np.linalg.norm(A, axis=1)
    lc, uc = np.maximum(l, -1e30), np.minimum(u, 1e30)
    for sign, side in ((-1.0, 1), (1.0, 2)):
        yy = np.abs(y) + 0.1
        yy[0] *= sign
        cbase = (A, lc, uc, norms, z, yy, 1.0)
        for i in (0, side, 3, 4, 5):
            args = list(cbase)
            args[i] = with_nan(args[i])
            assert math.isnan(checks.complementarity_term(*args)), (i, sign)
    # stationarity_error, residual_floor, violation_effect
    for i in (0, 1, 2, 3, 4):
        args = [P, q, A, z, y]
        args[i] = with_nan(args[i])
        assert all(math.isnan(v) for v in checks.stationarity_error(*args, 1e-16)), i
    assert math.isnan(checks.residual_floor(with_nan(z), q, y, 1e-16, 1.0, 1.0))
    assert math.isnan(checks.violation_effect(A, l, u, with_nan(z), 1e-9, 1e-7, 1.0))


def test_an_answer_without_duals_is_refused():
    problem = _generic_qp()
    z, _ = _exact(problem)
    verdict = _checker(problem).assess(z, None, ok=True)
    assert not verdict.accepted and "no duals" in verdict.failures[0]


# ------------------------------------------------------------------ a singular Hessian gets a finite estimate
def _least_squares_qp():
    """min 1/2 ||M z - r||^2 with M = [1, 1] (rank 1): every minimiser has z1 + z2 = r = 2."""
    M = np.array([[1.0, 1.0]])
    P = M.T @ M
    return QPProblem(sp.csc_matrix(P), -(M.T @ [2.0]), sp.csc_matrix((0, 2)), np.zeros(0), np.zeros(0)), M


def test_a_singular_hessians_answer_is_judged_by_the_part_every_minimiser_shares():
    problem, M = _least_squares_qp()
    checker = _checker(problem)
    along_kernel = checker.assess(np.array([3.0, -1.0]), np.zeros(0), ok=True)  # another minimiser
    assert along_kernel.accepted and math.isfinite(along_kernel.error_estimate)  # old code: estimate NaN
    assert along_kernel.error_estimate <= 1e-14
    # M z off by 1.8e-6: the relative residual test passes it (r = 1.8e-6 <= 1e-6 x max(1, ||q||) = 2e-6; old
    # code: accepted, estimate NaN), the shared part is off by 1.27e-6 > 1e-6
    off = checker.assess(np.array([1.0 + 9e-7, 1.0 + 9e-7]), np.zeros(0), ok=True)
    assert not off.accepted and "shared by every minimiser" in off.failures[0], off.failures
    # the bound ||r|| / mu_plus of the estimate against the true error of the shared part (numpy oracle)
    z = np.array([1.0 + 1e-7, 1.0])
    err = abs(M @ z - 2.0)[0] / np.linalg.norm(M)  # the distance along range(M')
    verdict = checker.assess(z, np.zeros(0), ok=True)
    assert verdict.accepted and err * (1 - 1e-9) <= verdict.error_estimate <= 1.01 * err


def test_a_bounded_singular_stage_is_measured_against_its_kkt_point():
    """Box rows make the bound ||r|| / mu_plus invalid; the distance to the verified KKT point decides."""
    problem, M = _least_squares_qp()
    boxed = QPProblem(problem.P, problem.q, sp.csc_matrix(np.eye(2)), np.array([-0.5, -0.5]), np.array([0.5, 2.0]))
    checker = _checker(boxed)
    # minimisers: z1 + z2 = 2 within the box, e.g. (0.5, 1.5), (0, 2); the multiplier of no row is needed
    ok = checker.assess(np.array([0.25, 1.75]), np.zeros(2), ok=True)
    assert ok.accepted and ok.refined and math.isfinite(ok.error_estimate)
    bad = checker.assess(np.array([0.25, 1.75 - 3e-5]), np.zeros(2), ok=True)
    assert not bad.accepted  # old code: the relative residual test accepted it, estimate NaN


def test_a_violation_within_tolerance_through_a_small_active_coefficient_is_not_free():
    """min 1/2 ||z||^2, rows [1, 0.001] z = 1 and z1 = 0: z* = (0, 1000). A point that violates both rows by
    5e-8 (within the primal tolerance 1e-7) is off by 5e-5 in z2, whatever its (zero) residual says."""
    A = np.array([[1.0, 1e-3], [1.0, 0.0]])
    b = np.array([1.0, 0.0])
    problem = QPProblem(sp.csc_matrix(np.eye(2)), np.zeros(2), sp.csc_matrix(A), b, b.copy())
    z_star = np.array([0.0, 1000.0])
    y_star = -np.linalg.solve(A.T, z_star)  # P z + A'y = 0
    z = np.array([5e-8, 1000.0 + 5e-5])  # A z - b = (1e-7, 5e-8): within 1e-7 x max(1, |Az|)
    y = -np.linalg.solve(A.T, z)  # stationary: residual 0
    checker = _checker(problem)
    assert checker.assess(z_star, y_star, ok=True).accepted
    verdict = checker.assess(z, y, ok=True)
    assert verdict.error_estimate >= 4e-5 or not verdict.accepted  # old code: accepted, estimate ~1e-16
    limit = 1e-6 * 1000.0
    assert (verdict.error_estimate <= limit) == verdict.accepted
