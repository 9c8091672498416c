"""Terminal cost of the MPC: a matrix that replaces Q at the last step, and the LQR (DARE) state weight.

Oracles: cvxpy (Clarabel) on OSQP's quadcopter example written as OSQP
writes it (states x_0..x_N, QN on x_N); a direct solve of the normal
equations built from brute-force rollouts of the plant (numpy, no package
maps); the infinite-horizon LQR gain of scipy's DARE.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from perfect_control import DimensionError, InvalidParameterError, Plant, simulate
from perfect_control.core.random_plants import random_plant
from perfect_control.mpc.controller import MPC
from perfect_control.mpc.examples import osqp_quadcopter
from perfect_control.mpc.terminal import steady_state_map

cp = pytest.importorskip("cvxpy")

TOL = {
    # Clarabel at gap/feasibility tolerance 1e-12 against the package's OSQP (polished); the condensed
    # QP's Hessian has condition ~1e6 here, measured difference 9e-10. The issue asks for 1e-8.
    "quadcopter": 1e-8,
    # Unconstrained: one linear solve each side on O(1) data; measured <= 1e-12.
    "kkt": 1e-8,
}

QUAD_QN = 10.0 * np.diag([0.0, 0.0, 10.0, 10.0, 10.0, 10.0, 0.0, 0.0, 0.0, 5.0, 5.0, 5.0]) + np.eye(12)


def _cvxpy_quadcopter_first_move(ex, QN, x0) -> np.ndarray:
    """OSQP's quadcopter problem as its example poses it, in cvxpy."""
    s, A, B = ex.settings, ex.plant.A, ex.plant.B
    N = s["horizon"]
    x = cp.Variable((N + 1, 12))
    u = cp.Variable((N, 4))
    xr = ex.y_ref
    lo, hi = s["y_min"], s["y_max"]
    fin_lo, fin_hi = np.isfinite(lo), np.isfinite(hi)
    cons = [x[0] == x0]
    obj = 0
    for k in range(N):
        obj += cp.quad_form(x[k] - xr, s["Q"]) + cp.quad_form(u[k], s["R"])
        cons += [x[k + 1] == A @ x[k] + B @ u[k], u[k] >= s["u_min"], u[k] <= s["u_max"]]
        cons += [x[k + 1][fin_lo] >= lo[fin_lo], x[k + 1][fin_hi] <= hi[fin_hi]]
    obj += cp.quad_form(x[N] - xr, QN)
    cp.Problem(cp.Minimize(obj), cons).solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return np.asarray(u.value[0])


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_quadcopter_with_terminal_weight_matches_cvxpy_in_closed_loop(formulation):
    ex = osqp_quadcopter(QUAD_QN)
    s = dict(ex.settings)
    mpc = MPC(ex.plant, s.pop("horizon"), formulation=formulation, **s)
    traj = simulate(ex.plant, mpc, ex.x0, 12, y_ref=ex.y_ref)
    errs = [np.abs(_cvxpy_quadcopter_first_move(ex, QUAD_QN, traj.x[k]) - traj.u[k]).max() for k in range(12)]
    assert max(errs) <= TOL["quadcopter"], errs
    # The input bounds are active on the way up: the example tests the constrained path.
    s = ex.settings
    assert min(np.abs(traj.u - s["u_min"]).min(), np.abs(traj.u - s["u_max"]).min()) <= 1e-7
    # And the terminal weight matters: the example's QN = Q gives other inputs.
    same = osqp_quadcopter()
    s2 = dict(same.settings)
    other = simulate(same.plant, MPC(same.plant, s2.pop("horizon"), **s2), same.x0, 12, y_ref=same.y_ref)
    assert np.abs(other.u - traj.u).max() > 1e-3


def _rollout_normal_equations(plant: Plant, N: int, Q, R, QN, x, u_past, r):
    """min_U sum_{i<N-1} |y_i - r|_Q^2 + |y_{N-1} - r|_QN^2 + sum |u_i|_R^2 by rollouts (R_delta = 0)."""
    nu = plant.nu
    d = plant.delay

    def outputs(U):
        xs = np.array(x, dtype=float)
        inputs = list(u_past[::-1]) + list(U.reshape(N, nu))  # u(k-d+1) ... u(k+N-1)
        ys = []
        for j in range(d + N - 1):
            xs = plant.A @ xs + plant.B @ inputs[j]
            if j >= d - 1:
                ys.append(plant.C @ xs)
        return np.concatenate(ys)

    y0 = outputs(np.zeros(N * nu))
    G = np.column_stack([outputs(e) - y0 for e in np.eye(N * nu)])
    W = np.kron(np.eye(N), Q)
    W[-plant.ny :, -plant.ny :] = QN
    Rb = np.kron(np.eye(N), R)
    e0 = y0 - np.tile(r, N)
    U = np.linalg.solve(G.T @ W @ G + Rb, -G.T @ W @ e0)
    return U.reshape(N, nu), float(e0 @ W @ e0)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_matrix_terminal_weight_matches_rollout_normal_equations_on_a_delayed_plant(formulation):
    rng = np.random.default_rng(3)
    plant = random_plant(rng, 4, 2, 2, delay=2)
    Q, R, QN = np.diag([1.0, 2.0]), 0.05 * np.eye(2), np.array([[30.0, 4.0], [4.0, 10.0]])
    mpc = MPC(plant, 5, Q=Q, R=R, R_delta=0.0, terminal_weight=QN, formulation=formulation)
    x, up, r = rng.normal(size=4), rng.normal(size=(1, 2)), np.array([0.5, -1.0])
    plan = mpc.plan(x, up, r)
    U, _ = _rollout_normal_equations(plant, 5, Q, R, QN, x, up, r)
    assert np.abs(plan.u - U).max() <= TOL["kkt"]
    # The plan's cost uses QN at the last step: recompute from its own prediction.
    e = plan.y - r
    J = sum(e[i] @ Q @ e[i] for i in range(4)) + e[4] @ QN @ e[4] + sum(u @ R @ u for u in plan.u)
    assert plan.cost == pytest.approx(J, rel=1e-12)


@pytest.mark.parametrize("N", [1, 3, 8])
@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_lqr_terminal_weight_gives_the_infinite_horizon_lqr_at_every_horizon(N, formulation):
    rng = np.random.default_rng(11)
    plant = random_plant(rng, 4, 2, 3, delay=1, spectral_radius=1.05)  # open-loop unstable
    Q, R = np.eye(3), 0.3 * np.eye(2)
    P = solve_discrete_are(plant.A, plant.B, plant.C.T @ Q @ plant.C, R)
    K = np.linalg.solve(R + plant.B.T @ P @ plant.B, plant.B.T @ P @ plant.A)
    mpc = MPC(plant, N, Q=Q, R=R, R_delta=0.0, terminal_weight="lqr", formulation=formulation)
    assert np.allclose(mpc.weights.P_N, P, rtol=1e-10, atol=1e-10)
    for _ in range(3):
        x = rng.normal(size=4)
        assert np.abs(mpc.plan(x, None, None).u[0] + K @ x).max() <= TOL["kkt"]
    # Without it the short horizon is not the LQR (the test can fail).
    if N == 1:
        plain = MPC(plant, N, Q=Q, R=R, R_delta=0.0, formulation=formulation)
        assert np.abs(plain.plan(x, None, None).u[0] + K @ x).max() > 1e-3


def test_lqr_terminal_cost_is_on_the_last_state_minus_the_steady_state_of_the_reference():
    rng = np.random.default_rng(5)
    plant = random_plant(rng, 3, 2, 2, delay=2)
    Mx, Mu = steady_state_map(plant)
    r = np.array([1.0, -0.5])
    x_s, u_s = Mx @ r, Mu @ r
    assert np.allclose(plant.A @ x_s + plant.B @ u_s, x_s) and np.allclose(plant.C @ x_s, r)
    mpc = MPC(plant, 4, Q=1.0, R=0.1, R_delta=0.0, terminal_weight="lqr")
    x, up = rng.normal(size=3), rng.normal(size=(1, 2))
    plan = mpc.plan(x, up, r)
    # The last predicted state by rollout of the plan's inputs (u(k-1) from u_past, then the plan).
    xs = x.copy()
    for u in [up[0], *plan.u]:
        xs = plant.A @ xs + plant.B @ u
    dev = xs - x_s
    e = plan.y - r
    W = mpc.weights
    J = sum(e[i] @ W.Q @ e[i] for i in range(3)) + dev @ W.P_N @ dev + sum(u @ W.R @ u for u in plan.u)
    assert plan.cost == pytest.approx(J, rel=1e-10)


@pytest.mark.parametrize(
    "value, error, text",
    [
        ("lqrr", InvalidParameterError, "terminal_weight"),
        (np.eye(3), DimensionError, "terminal_weight"),
        (-1.0, InvalidParameterError, "terminal_weight"),
    ],
)
def test_bad_terminal_weight_is_refused_naming_the_argument(value, error, text):
    plant = random_plant(np.random.default_rng(0), 3, 2, 2)
    with pytest.raises(error, match=text):
        MPC(plant, 3, terminal_weight=value)


def test_lqr_terminal_weight_without_a_stabilising_solution_is_refused():
    # An unstable mode the input cannot reach: (A, B) is not stabilisable.
    plant = Plant(np.diag([1.5, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), 1)
    with pytest.raises(InvalidParameterError, match="terminal_weight='lqr'"):
        MPC(plant, 3, R=1.0, terminal_weight="lqr")


def test_repr_and_settings_show_every_weight_and_the_horizon():
    ex = osqp_quadcopter(QUAD_QN)
    s = dict(ex.settings)
    mpc = MPC(ex.plant, s.pop("horizon"), **s)
    text = repr(mpc)
    for part in ("horizon=10", "Q=diag[0, 0, 10,", "R=0.1 I", "R_delta=0,", "terminal_weight=diag[1, 1, 101,"):
        assert part in text, (part, text)
    rec = mpc.settings()
    assert rec["horizon"] == 10 and rec["terminal_weight"] == "matrix" and np.array_equal(rec["Q_N"], QUAD_QN)
    assert rec["R_delta"] == np.zeros((4, 4)).tolist() and rec["du_min"] == [None] * 4
    assert rec["u_min"] == pytest.approx(list(np.full(4, 9.6 - 10.5916)))
    plain = MPC(ex.plant, 3)
    assert "R_delta=0.1 I" in repr(plain) and "terminal_weight=Q" in repr(plain) and "R=0," in repr(plain)
    assert "terminal_weight='lqr'" in repr(MPC(ex.plant, 3, R=0.1, terminal_weight="lqr"))
