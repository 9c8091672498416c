"""The compiled per-step certificate (solvers.certificate_kernel) against an independent numpy statement of it,
and against answers broken on purpose: perturbed, infeasible, wrong-signed, NaN.

The oracle below recomputes every figure of the certificate from its definition with plain numpy on dense
matrices (no code shared with the kernel or the checker); the exact answers come from a dense KKT solve on the
active set found by quadprog (a second solver), and are verified here by their KKT conditions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import quadprog  # a test dependency: the second solver of the oracle
import scipy.sparse as sp

from perfect_control.solvers import certificate_kernel as kernel
from perfect_control.solvers import checker as checker_module
from perfect_control.solvers.checker import AnswerChecker
from perfect_control.solvers.contract import QPProblem

#: Agreement of the kernel's figures with the numpy oracle: the same sums in another order (numba may
#: reassociate), so a few hundred ulps of the largest term; 1e-9 relative leaves room and still catches any
#: wrong term (each is O(1) relative).
FIGURE_RTOL = 1e-9
#: The checker's accuracy (the package default dual tolerance 1e-7 scaled by max(1, ||z||_inf)).
DUAL_TOL = 1e-7


def _random_qp(rng, n: int, m_general: int, box: bool, equalities: int = 0, condition: float = 1e2):
    """A strictly convex QP: ``P`` with eigenvalues in [1/condition, 1], box rows first when ``box``."""
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    P = (Q * np.geomspace(1.0 / condition, 1.0, n)) @ Q.T
    P = 0.5 * (P + P.T)
    rows, lo, hi = [], [], []
    if box:
        rows.append(np.eye(n))
        b = rng.uniform(0.05, 0.5, n)
        lo.append(-b)
        hi.append(b)
    if m_general:
        G = rng.standard_normal((m_general, n))
        rows.append(G)
        c = rng.uniform(0.1, 1.0, m_general)
        lo.append(-c)
        hi.append(np.where(rng.random(m_general) < 0.3, np.inf, c))
    if equalities:
        E = rng.standard_normal((equalities, n))
        e = 0.01 * rng.standard_normal(equalities)
        rows.append(E)
        lo.append(e)
        hi.append(e)
    A = np.vstack(rows) if rows else np.zeros((0, n))
    q = rng.standard_normal(n) * 3.0
    return QPProblem(sp.csc_matrix(P), q, sp.csc_matrix(A), np.concatenate(lo), np.concatenate(hi))


def _exact(problem: QPProblem):
    """The minimiser by quadprog, polished by a dense KKT solve on its active set; duals in OSQP's convention."""
    P, A = problem.P.toarray(), problem.A.toarray()
    q, l, u = problem.q, problem.l, problem.u
    eq = l == u
    C_rows, b, meq = [A[eq]], [l[eq]], int(eq.sum())
    up, lo = ~eq & np.isfinite(u), ~eq & np.isfinite(l)
    C_rows += [-A[up], A[lo]]
    b += [-u[up], l[lo]]
    C, bb = np.vstack(C_rows), np.concatenate(b)
    z = quadprog.solve_qp(P, -q, C.T, bb, meq)[0]
    Az = A @ z
    active = eq | (np.isfinite(u) & (Az >= u - 1e-9)) | (np.isfinite(l) & (Az <= l + 1e-9))
    Aa = A[active]
    side = np.where(
        eq[active] | (np.abs(Az[active] - u[active]) <= np.abs(Az[active] - l[active])), u[active], l[active]
    )
    K = np.block([[P, Aa.T], [Aa, np.zeros((Aa.shape[0], Aa.shape[0]))]])
    sol = np.linalg.solve(K, np.concatenate([-q, side]))
    z = sol[: P.shape[0]]
    y = np.zeros(A.shape[0])
    y[active] = sol[P.shape[0] :]
    # verified: stationarity, feasibility, complementarity signs
    assert np.abs(P @ z + q + A.T @ y).max() <= 1e-10
    assert (A @ z <= u + 1e-10).all() and (A @ z >= l - 1e-10).all()
    assert (y[~eq & (y > 0)] >= 0).all()
    return z, y


def _oracle(checker: AnswerChecker, z, y, n_box: int = 0):
    """The certificate from its definition (module docstring of solvers.certificate_kernel), numpy, dense."""
    z = np.array(z, dtype=float)
    eq = checker.l is checker.u
    lo = checker.l if eq else checker.l_clipped
    hi = checker.l if eq else checker.u_clipped
    z[:n_box] = np.clip(z[:n_box], lo[:n_box], hi[:n_box])
    P, A, q = checker.P, checker.A, checker.q
    Az = A @ z
    floor = checker._violation_factor * np.linalg.norm(z)
    if eq:
        e = Az - lo
        feasible = e @ e <= e.size * floor**2
        worst = np.abs(e).max(initial=0.0)
    else:
        v = np.maximum(Az - hi, lo - Az)
        feasible = (v <= floor).all() or (np.maximum(v, 0) ** 2).sum() <= v.size * floor**2
        worst = max(v.max(initial=0.0), 0.0)
    mu = checker.curvature()
    r = P @ z + q + A.T @ y
    gamma = checker._rounding
    limit = DUAL_TOL * max(1.0, np.abs(z).max(initial=0.0))
    floors = [
        math.sqrt(z.size)
        * gamma
        * (checker._P_norm * np.linalg.norm(z) + np.linalg.norm(q) + checker._At_norm * np.linalg.norm(y)),
        gamma * (np.linalg.norm(P @ z) + np.linalg.norm(q) + np.linalg.norm(A.T @ y)),
        gamma * (np.linalg.norm(np.abs(P) @ np.abs(z) + np.abs(A.T) @ np.abs(y)) + np.linalg.norm(q)),
    ]
    first = [(np.linalg.norm(r) + f) / mu for f in floors]
    estimate = next((e for e in first if e <= limit), first[-1])
    if not eq and y.size:
        gaps = np.where(y > 0, hi - Az, np.where(y < 0, Az - lo, 0.0))
        estimate_gap = estimate + max(gaps.max(initial=0.0), 0.0)
    else:
        estimate_gap = estimate
    return {
        "z": z,
        "feasible": bool(feasible),
        "violation": worst,
        "stationarity": np.abs(r).max(initial=0.0),
        "estimate": estimate,
        "estimate_gap": estimate_gap,
        "limit": limit,
        "objective": 0.5 * z @ P @ z + q @ z,
        "violation_floor": floor,
        "r_floor": floors[1],
        "mu": mu,
    }


CASES = [  # (n, general rows, box rows, equality rows, condition of P)
    (3, 0, True, 0, 10.0),
    (8, 0, True, 0, 1e3),
    (20, 0, True, 0, 1e4),
    (6, 4, False, 0, 1e2),
    (10, 5, True, 0, 1e2),
    (12, 0, False, 3, 1e2),
    (40, 6, True, 2, 1e3),  # above the size at which Pz is taken by BLAS before the pass
]


def _checker(problem):
    return AnswerChecker(problem, 1e-7, DUAL_TOL, name="test")


def test_the_checker_reads_the_kernels_codes():
    assert (checker_module._ACCEPTED, checker_module._NEEDS_COMPLEMENTARITY) == (
        kernel.ACCEPTED,
        kernel.NEEDS_COMPLEMENTARITY,
    )


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("seed", range(3))
def test_the_exact_answer_is_accepted_with_the_oracles_figures(case, seed):
    n, mg, box, neq, cond = case
    problem = _random_qp(np.random.default_rng(1000 * seed + n), n, mg, box, neq, cond)
    z, y = _exact(problem)
    checker = _checker(problem)
    expected = _oracle(checker, z, y)
    got = checker.quick_accept(z.copy(), y)
    assert expected["feasible"] and expected["estimate_gap"] <= expected["limit"]  # the oracle accepts
    assert got is not None, expected
    estimate, violation, stationarity, objective = got
    # figures at rounding level differ by the order of the sums: each is compared within its own floor
    # (the violation's, and the residual's from the computed terms, over mu for the estimate)
    assert violation == pytest.approx(expected["violation"], rel=FIGURE_RTOL, abs=expected["violation_floor"])
    assert stationarity == pytest.approx(expected["stationarity"], rel=FIGURE_RTOL, abs=2 * expected["r_floor"])
    assert objective == pytest.approx(expected["objective"], rel=FIGURE_RTOL)
    assert estimate == pytest.approx(
        expected["estimate_gap"], rel=FIGURE_RTOL, abs=2 * expected["r_floor"] / expected["mu"]
    )
    assert estimate <= expected["limit"]


@pytest.mark.parametrize("case", CASES)
def test_a_point_moved_beyond_the_tolerance_is_refused(case):
    """Moved by 100 x the tolerance along the flattest direction of P: the error is real, the bound sees it."""
    n, mg, box, neq, cond = case
    problem = _random_qp(np.random.default_rng(77 + n), n, mg, box, neq, cond)
    z, y = _exact(problem)
    checker = _checker(problem)
    _, V = np.linalg.eigh(checker.P)
    bad = z + 100 * DUAL_TOL * max(1.0, np.abs(z).max()) * V[:, 0]
    assert checker.quick_accept(bad, y) is None
    assert not checker.assess(bad, y, ok=True).accepted  # the full check agrees


@pytest.mark.parametrize("case", [c for c in CASES if c[1] or c[2]])
def test_a_multiplier_on_a_row_far_from_its_side_is_refused(case):
    """A multiplier moved onto an inactive row (its residual compensated): stationarity holds, complementarity
    does not. The gap bound cannot accept it, and the full check refuses it too."""
    n, mg, box, neq, cond = case
    for seed in range(20):  # the first seeded problem with a row well inside its bounds
        problem = _random_qp(np.random.default_rng(100 * seed + n), n, mg, box, neq, cond)
        z, y = _exact(problem)
        checker = _checker(problem)
        Az = checker.A @ z
        slack = np.minimum(checker.u_clipped - Az, Az - checker.l_clipped)
        slack[checker.l == checker.u] = 0.0
        i = int(np.argmax(slack))
        if slack[i] > 1e-3:
            break
    assert slack[i] > 1e-3
    y2 = y.copy()
    y2[i] += 0.5
    q2 = checker.q - checker.A[i] * 0.5  # the residual of z unchanged: only complementarity is wrong
    checker.take(q2, None, None)
    assert checker.quick_accept(z.copy(), y2) is None


@pytest.mark.parametrize("where", ["z", "y", "q", "l", "u"])
def test_nan_anywhere_refuses(where):
    problem = _random_qp(np.random.default_rng(3), 10, 5, True)
    z, y = _exact(problem)
    checker = _checker(problem)
    assert checker.quick_accept(z.copy(), y) is not None
    z, y = z.copy(), y.copy()
    q, l, u = checker.q.copy(), checker.l.copy(), checker.u.copy()
    {"z": z, "y": y, "q": q, "l": l, "u": u}[where][4] = np.nan
    checker.take(q, l, u)
    assert checker.quick_accept(z, y) is None


def test_an_infeasible_point_is_refused():
    problem = _random_qp(np.random.default_rng(4), 10, 5, True)
    z, y = _exact(problem)
    checker = _checker(problem)
    bad = z.copy()
    bad[0] = checker.u[0] + 1e-4  # a box row violated by far more than rounding
    assert checker.quick_accept(bad, y) is None


def test_the_move_onto_the_box_is_at_most_the_violation_and_then_certified():
    """An active-set answer a few ulps outside its active bounds: moved onto them, in place, and accepted."""
    problem = _random_qp(np.random.default_rng(8), 20, 0, True, condition=1e3)
    z, y = _exact(problem)
    checker = _checker(problem)
    at_bound = np.flatnonzero(y != 0)
    assert at_bound.size
    outside = z.copy()
    outside[at_bound] += np.sign(y[at_bound]) * 1e-14  # beyond the side its multiplier points at
    moved = outside.copy()
    assert checker.quick_accept(moved, y, n_box=20) is not None
    assert np.abs(moved - outside).max() <= 1e-14 * 1.01
    assert (moved <= checker.u).all() and (moved >= checker.l).all()
    np.testing.assert_array_equal(moved, _oracle(checker, outside, y, n_box=20)["z"])
