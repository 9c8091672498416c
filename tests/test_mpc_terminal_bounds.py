"""Terminal output bounds ``terminal_y_min``, ``terminal_y_max`` on ``y(k+d+N-1)``.

Oracle: cvxpy (Clarabel) on the same MPC problem written from ``A, B, C`` by a
rollout of the plant, independently of the package's QP builders.
"""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control.core.plant import Plant
from perfect_control.errors import InvalidParameterError, PerfectControlError
from perfect_control.mpc.controller import MPC

cp = pytest.importorskip("cvxpy")

TOL = {
    # The package's OSQP answers against Clarabel's interior point at its tight tolerances.
    "oracle": 1e-6,
}

A = np.array([[0.9, 0.2, 0.0], [0.0, 0.8, 0.1], [0.0, 0.0, 0.7]])
B = np.array([[0.0, 0.1], [1.0, 0.0], [0.3, 1.0]])
C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
PLANT = Plant(A, B, C, 2, name="small")
N = 6
SETTINGS = dict(Q=1.0, R=0.01, R_delta=0.1, u_min=-1.0, u_max=1.0)
X0, U_PAST, R_REF = np.array([0.5, -0.2, 0.1]), np.array([[0.2, -0.1]]), np.array([1.0, -0.5])


def cvxpy_plan(t_min=None, t_max=None, y_max=None) -> tuple[np.ndarray, np.ndarray]:
    """The planned inputs and predicted outputs, by cvxpy over a rollout ``x(k+1) = A x + B u(k-d+1)``."""
    U = cp.Variable((N, 2))
    x = A @ (A @ X0 + B @ U_PAST[0])  # x(k+2) without u(k), d = 2
    cost, cons, prev, ys = 0, [U >= -1.0, U <= 1.0], U_PAST[0], []
    for i in range(N):
        x = x + B @ U[i] if i == 0 else A @ x + B @ U[i]
        y = C @ x
        ys.append(y)
        cost += cp.sum_squares(y - R_REF) + 0.01 * cp.sum_squares(U[i]) + 0.1 * cp.sum_squares(U[i] - prev)
        prev = U[i]
        if y_max is not None:
            cons.append(y <= y_max)
    if t_min is not None:
        cons.append(ys[-1] >= t_min)
    if t_max is not None:
        cons.append(ys[-1] <= t_max)
    cp.Problem(cp.Minimize(cost), cons).solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return U.value, np.array([[float(v) for v in y.value] for y in ys])


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
@pytest.mark.parametrize("constraints", ["hard", "soft"])
def test_active_terminal_bound_matches_cvxpy(formulation, constraints):
    free_u, free_y = cvxpy_plan()
    t_max = np.array([0.3, np.inf])
    assert free_y[-1, 0] > t_max[0] + 0.1  # the bound is active: it moves the plan
    u_ref, y_ref = cvxpy_plan(t_max=t_max)
    mpc = MPC(PLANT, N, **SETTINGS, terminal_y_max=t_max, formulation=formulation, output_constraints=constraints)
    plan = mpc.plan(X0, U_PAST, R_REF)
    np.testing.assert_allclose(plan.u, u_ref, atol=TOL["oracle"])
    assert plan.y[-1, 0] <= t_max[0] + TOL["oracle"]
    assert abs(plan.y[-1, 0] - t_max[0]) <= TOL["oracle"]  # active
    assert plan.output_violation <= TOL["oracle"]
    assert np.abs(plan.u - free_u).max() > 1e-2


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_terminal_bounds_tighten_the_stage_bounds_at_the_last_step(formulation):
    y_max = np.array([2.0, 2.0])
    t_min, t_max = np.array([-np.inf, -0.45]), np.array([0.3, 2.0])
    u_ref, _ = cvxpy_plan(t_min=t_min, t_max=t_max, y_max=y_max)
    mpc = MPC(
        PLANT,
        N,
        **SETTINGS,
        y_max=y_max,
        terminal_y_min=t_min,
        terminal_y_max=t_max,
        output_constraints="hard",
        formulation=formulation,
    )
    np.testing.assert_allclose(mpc.plan(X0, U_PAST, R_REF).u, u_ref, atol=TOL["oracle"])


def test_unreachable_terminal_bound_is_softened_or_refused():
    t_min = np.array([50.0, -np.inf])  # out of reach with |u| <= 1
    soft = MPC(PLANT, N, **SETTINGS, terminal_y_min=t_min).plan(X0, U_PAST, R_REF)
    assert soft.violation[-1, 0] > 1.0 and np.all(soft.violation[:-1] == 0.0)
    with pytest.raises(PerfectControlError):
        MPC(PLANT, N, **SETTINGS, terminal_y_min=t_min, output_constraints="hard").plan(X0, U_PAST, R_REF)


def test_terminal_bounds_are_validated_and_reported():
    with pytest.raises(InvalidParameterError, match="terminal"):
        MPC(PLANT, N, y_max=0.0, terminal_y_min=1.0)
    with pytest.raises(PerfectControlError, match="terminal_y_max"):
        MPC(PLANT, N, terminal_y_max=[1.0, 2.0, 3.0])
    with pytest.raises(PerfectControlError, match="terminal_y_"):
        MPC(PLANT, N, terminal_y_min=1.0, terminal_y_max=0.0)
    settings = MPC(PLANT, N, terminal_y_max=[0.5, np.inf]).settings()
    assert settings["terminal_y_max"] == [0.5, None] and settings["terminal_y_min"] == [None, None]
    assert MPC(PLANT, N).settings()["terminal_y_max"] is None
