"""The MPC QP builders (condensed and sparse) against brute-force rollouts and an exact QP solver.

No solver of the package is used here: the QP data are checked against
``perfect_control.core.simulate`` rollouts of the plant (cost, constraints) and
solved directly with qpsolvers' DAQP (an exact active-set method) as oracle.
"""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
from conftest import rng_for
from hypothesis import given, settings
from hypothesis import strategies as st

from perfect_control import DimensionError, InvalidParameterError, NonFiniteError, paper_example, simulate
from perfect_control.core.random_plants import random_plant
from perfect_control.mpc.problem import condensed_qp, mpc_bounds, mpc_weights, sparse_qp
from perfect_control.qp.prediction import PredictionModel

#: Tolerances of these tests, with the reason for each.
TOL = {
    # QP objective minus brute-force cost is a constant of theta: sums of O(10^2) products of O(1..10) numbers.
    "objective": 1e-9,
    # Constraint rows against rollout quantities: a few products of O(1) numbers.
    "rows": 1e-11,
    # DAQP solves the KKT system of the final active set exactly; both formulations then agree to rounding.
    "formulations": 1e-8,
}


class OpenLoop:
    """Plays a fixed input sequence (zeros after its end), ignoring the state: the brute-force rollout."""

    def __init__(self, U: np.ndarray) -> None:
        self.U = U
        self.k = 0

    def control(self, x, u_past, y_ref):
        u = self.U[self.k] if self.k < len(self.U) else np.zeros(self.U.shape[1])
        self.k += 1
        return u


def rollout_outputs(plant, x, u_past, U):
    """y(k+d), ..., y(k+d+N-1) by simulating the plant with the inputs U (time-major)."""
    N, d = U.shape[0], plant.delay
    traj = simulate(plant, OpenLoop(U), x, steps=N + d - 1, u_history=u_past)
    return traj.y[d : d + N]


def brute_cost(plant, weights, x, u_past, U, Yref, u_prev):
    Y = rollout_outputs(plant, x, u_past, U)
    E = Y - Yref
    dU = np.diff(np.vstack([u_prev, U]), axis=0)
    return (
        sum(e @ weights.Q @ e for e in E) + sum(u @ weights.R @ u for u in U) + sum(v @ weights.R_delta @ v for v in dU)
    )


def case(seed: int, N: int, delay: int):
    rng = rng_for(seed, N, delay)
    plant = random_plant(rng, n=3, nu=2, ny=2, delay=delay)
    x = rng.standard_normal(plant.n)
    u_past = rng.standard_normal((delay - 1, plant.nu))
    Yref = rng.standard_normal((N, plant.ny))
    u_prev = u_past[0] if delay > 1 else rng.standard_normal(plant.nu)
    return rng, plant, x, u_past, Yref, u_prev


def both(plant, N, weights, bounds):
    return condensed_qp(PredictionModel(plant, N), weights, bounds), sparse_qp(plant, N, weights, bounds)


def sparse_states(plant, x, u_past, U):
    """X = [x(k+d); ...; x(k+d+N-1)] by rollout, to complete a sparse z from U."""
    N, d = U.shape[0], plant.delay
    traj = simulate(plant, OpenLoop(U), x, steps=N + d - 1, u_history=u_past)
    return traj.x[d : d + N].reshape(-1)


def oracle_solve(qp, theta):
    """Solve ``l <= A z <= u`` with DAQP through qpsolvers (dense), an independent exact solver."""
    return solve_vectors(qp, *qp.vectors(theta))


def solve_vectors(qp, q, lo, hi):
    A, P = qp.problem.A.toarray(), qp.problem.P.toarray()
    eq = lo == hi
    up = np.isfinite(hi) & ~eq
    dn = np.isfinite(lo) & ~eq
    G = np.vstack([A[up], -A[dn]])
    h = np.concatenate([hi[up], -lo[dn]])
    z = qpsolvers.solve_qp(
        P,
        q,
        G if h.size else None,
        h if h.size else None,
        A[eq] if eq.any() else None,
        hi[eq] if eq.any() else None,
        solver="daqp",
    )
    assert z is not None
    return z


@pytest.mark.parametrize("delay", [1, 3])
@pytest.mark.parametrize("N", [1, 4])
def test_objective_is_the_mpc_cost_up_to_a_constant(N, delay):
    """1/2 z'Pz + q'z - J(U) is the same for every U: P and q encode exactly the stated cost."""
    rng, plant, x, u_past, Yref, u_prev = case(0, N, delay)
    w = mpc_weights(plant, Q=np.diag([1.0, 3.0]), R=[[0.5, 0.1], [0.1, 0.2]], R_delta=0.7)
    b = mpc_bounds(plant)
    for qp in both(plant, N, w, b):
        theta = qp.theta(x, u_past, Yref, u_prev)
        q, _, _ = qp.vectors(theta)
        P = qp.problem.P.toarray()
        gaps = []
        for _ in range(4):
            U = rng.standard_normal((N, plant.nu))
            z = U.reshape(-1)
            if qp.formulation == "sparse":
                z = np.concatenate([z, sparse_states(plant, x, u_past, U)])
            obj = 0.5 * z @ P @ z + q @ z
            gaps.append(obj - brute_cost(plant, w, x, u_past, U, Yref, u_prev))
            assert np.allclose(qp.outputs(theta, z), rollout_outputs(plant, x, u_past, U), atol=TOL["rows"])
        assert np.ptp(gaps) <= TOL["objective"] * max(1.0, abs(gaps[0])), (qp.formulation, gaps)
        assert np.allclose(P, P.T)


@pytest.mark.parametrize("delay", [1, 2])
def test_constraint_rows_are_the_bounded_quantities(delay):
    """Each bound row measures u, u(k+i) - u(k+i-1) or y against its bound, also for the sparse states."""
    N = 3
    rng, plant, x, u_past, Yref, u_prev = case(1, N, delay)
    w = mpc_weights(plant)
    b = mpc_bounds(
        plant,
        u_min=-0.3,
        u_max=[0.4, np.inf],
        du_min=-0.2,
        du_max=0.25,
        y_min=[-1, -np.inf],
        y_max=0.8,
        output_constraints="hard",
    )
    U = rng.standard_normal((N, plant.nu))
    Y = rollout_outputs(plant, x, u_past, U)
    dU = np.diff(np.vstack([u_prev, U]), axis=0)
    for qp in both(plant, N, w, b):
        theta = qp.theta(x, u_past, Yref, u_prev)
        _, lo, hi = qp.vectors(theta)
        z = U.reshape(-1)
        if qp.formulation == "sparse":
            z = np.concatenate([z, sparse_states(plant, x, u_past, U)])
        Az = qp.problem.A @ z
        # rows in order: [dynamics], inputs (both, since input 0 and 1 are bounded), rates, outputs
        start = N * plant.n if qp.formulation == "sparse" else 0
        if start:  # dynamics hold with equality for the rolled-out states
            assert np.allclose(Az[:start], lo[:start], atol=TOL["rows"])
            assert np.array_equal(lo[:start], hi[:start])
        rows = slice(start, start + N * 2)
        assert np.allclose(Az[rows], U.reshape(-1), atol=TOL["rows"])
        assert np.allclose(lo[rows], np.tile([-0.3, -0.3], N)) and np.allclose(hi[rows], np.tile([0.4, np.inf], N))
        rows = slice(rows.stop, rows.stop + N * 2)
        assert np.allclose(Az[rows] - lo[rows], dU.reshape(-1) + 0.2, atol=TOL["rows"])
        assert np.allclose(hi[rows] - Az[rows], 0.25 - dU.reshape(-1), atol=TOL["rows"])
        rows = slice(rows.stop, rows.stop + N * 2)
        assert np.allclose(Az[rows] - lo[rows], (Y - [-1, -np.inf]).reshape(-1), atol=TOL["rows"])
        assert np.allclose(hi[rows] - Az[rows], (0.8 - Y).reshape(-1), atol=TOL["rows"])
        assert rows.stop == qp.problem.n_constraints


def test_vectors_never_give_lower_above_upper():
    """Equality rows get l and u from separate rows of one product; they must stay exactly equal
    (OSQP refuses an update with l > u by one ulp and keeps the old vectors)."""
    N = 6
    rng, plant, x, u_past, Yref, u_prev = case(2, N, 3)
    qp = sparse_qp(plant, N, mpc_weights(plant), mpc_bounds(plant, du_min=0.1, du_max=0.1))
    for _ in range(50):
        theta = qp.theta(
            rng.standard_normal(plant.n) * 7, rng.standard_normal(u_past.shape), Yref, rng.standard_normal(2)
        )
        _, lo, hi = qp.vectors(theta)
        assert (lo <= hi).all()
        eq = np.r_[0 : N * plant.n]
        assert np.array_equal(lo[eq], hi[eq])


@pytest.mark.parametrize("soft", [False, True])
def test_condensed_and_sparse_have_the_same_minimiser_with_active_bounds(soft):
    """Paper example C, N = 8, bounds that bind: both formulations give the same U and predicted Y (DAQP)."""
    plant, x0 = paper_example("C")
    N = 8
    w = mpc_weights(plant, Q=1, R=1e-3, R_delta=0.05)
    b = mpc_bounds(
        plant,
        u_min=-0.05,
        u_max=0.05,
        du_min=-0.03,
        du_max=0.03,
        y_min=-0.5,
        y_max=0.5,
        output_constraints="soft" if soft else "hard",
        soft_weight=1e4,
    )
    u_past = np.array([[0.01, -0.02, 0.0, 0.03], [0.0, 0.01, 0.02, 0.0]])
    x = np.array([0.4, -0.3]) if not soft else 5 * x0  # hard output bounds need a feasible start
    theta_args = (x, u_past, np.full((N, 3), 0.1), u_past[0])
    sols = []
    for qp in both(plant, N, w, b):
        theta = qp.theta(*theta_args)
        z = oracle_solve(qp, theta)
        sols.append((qp.inputs(z), qp.outputs(theta, z)))
    (Uc, Yc), (Us, Ys) = sols
    assert np.abs(Uc - Us).max() <= TOL["formulations"]
    assert np.abs(Yc - Ys).max() <= TOL["formulations"]
    active = np.isclose(np.abs(Uc), 0.05, atol=1e-9).sum()
    assert active >= 1, "the test needs an active input bound"
    if soft:  # from 5 x0 the first outputs cannot reach the band: slacks in use
        viol = np.maximum(0, np.maximum(Yc - 0.5, -0.5 - Yc))
        assert viol.max() > 1e-3


def test_soft_bounds_are_exact_when_the_hard_problem_is_feasible():
    """Exact penalty: with rho large enough the soft QP returns the hard QP's minimiser."""
    plant, _ = paper_example("C")
    N = 6
    w = mpc_weights(plant, Q=1, R=1e-2, R_delta=0)
    x, u_past = np.array([0.5, -0.4]), np.zeros((2, 4))
    kw = dict(u_min=-0.2, u_max=0.2, y_min=-0.02, y_max=0.02)
    hard = condensed_qp(PredictionModel(plant, N), w, mpc_bounds(plant, **kw, output_constraints="hard"))
    soft = condensed_qp(PredictionModel(plant, N), w, mpc_bounds(plant, **kw, soft_weight=1e4))
    assert (hard.variant, soft.variant) == ("hard", "penalty")
    zh = oracle_solve(hard, hard.theta(x, u_past, np.full((N, 3), 0.05), np.zeros(4)))
    zs = oracle_solve(soft, soft.theta(x, u_past, np.full((N, 3), 0.05), np.zeros(4)))
    Yh = hard.outputs(hard.theta(x, u_past, np.full((N, 3), 0.05), np.zeros(4)), zh)
    assert np.isclose(np.abs(Yh).max(), 0.02, atol=1e-9), "an output bound should be active"
    assert np.abs(hard.inputs(zh) - soft.inputs(zs)).max() <= TOL["formulations"]
    assert np.abs(zs[-soft.n_slack :]).max() <= TOL["formulations"]


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_prioritised_soft_bounds_are_the_limit_of_the_penalty(formulation):
    """Stage 1 (variant "violation") finds the least violation s*; stage 2 (the hard QP widened by s*)
    the best input among those: the limit rho -> inf of the penalty rho (s + s^2)."""
    plant, x0 = paper_example("C")
    N = 6
    w = mpc_weights(plant, Q=1, R=1e-2, R_delta=0.01)
    kw = dict(u_min=-0.05, u_max=0.05, y_min=-0.3, y_max=0.3)

    def build(b, variant=None):
        if formulation == "condensed":
            return condensed_qp(PredictionModel(plant, N), w, b, variant)
        return sparse_qp(plant, N, w, b, variant)

    prio = mpc_bounds(plant, **kw)  # soft_weight = inf by default
    stage1, stage2 = build(prio, "violation"), build(prio)
    assert (stage1.variant, stage2.variant) == ("violation", "hard")
    args = (5 * x0, np.zeros((2, 4)), np.zeros((N, 3)), np.zeros(4))
    s_star = np.maximum(stage1.slacks(oracle_solve(stage1, stage1.theta(*args))), 0.0)
    assert s_star.max() > 0.1, "the test needs a violated output bound"
    theta = stage2.theta(*args)
    q, lo, hi = stage2.vectors(theta)
    stage2.relaxed(lo, hi, s_star + 1e-9)
    z2 = solve_vectors(stage2, q, lo, hi)
    penalty = build(mpc_bounds(plant, **kw, soft_weight=1e6))
    zp = oracle_solve(penalty, penalty.theta(*args))
    assert np.abs(penalty.slacks(zp) - s_star).max() <= 1e-5  # O(1 / rho)
    assert np.abs(penalty.inputs(zp) - stage2.inputs(z2)).max() <= 1e-4
    viol = np.maximum(0, np.abs(stage2.outputs(theta, z2)) - 0.3).reshape(-1)
    assert np.abs(viol - s_star).max() <= 1e-8  # stage 2 uses exactly the least violation


def test_unconstrained_minimiser_is_the_normal_equations_solution():
    """No bounds: the QP minimiser solves the stacked least-squares problem built from a rollout."""
    N, delay = 5, 2
    rng, plant, x, u_past, Yref, u_prev = case(3, N, delay)
    w = mpc_weights(plant, Q=2.0, R=0.1, R_delta=0.3)
    qp = condensed_qp(PredictionModel(plant, N), w, mpc_bounds(plant))
    theta = qp.theta(x, u_past, Yref, u_prev)
    q, _, _ = qp.vectors(theta)
    U_qp = np.linalg.solve(qp.problem.P.toarray(), -q).reshape(N, plant.nu)
    # Oracle: Gamma column by column from rollouts, then lstsq of the weighted stack.
    f = rollout_outputs(plant, x, u_past, np.zeros((N, plant.nu))).reshape(-1)
    Gam = np.column_stack(
        [
            rollout_outputs(plant, np.zeros(plant.n), np.zeros_like(u_past), e.reshape(N, plant.nu)).reshape(-1)
            for e in np.eye(N * plant.nu)
        ]
    )
    D = np.eye(N * plant.nu) - np.eye(N * plant.nu, k=-plant.nu)
    e0 = np.concatenate([u_prev, np.zeros((N - 1) * plant.nu)])
    M = np.vstack([np.sqrt(2.0) * Gam, np.sqrt(0.1) * np.eye(N * plant.nu), np.sqrt(0.3) * D])
    rhs = np.concatenate([np.sqrt(2.0) * (Yref.reshape(-1) - f), np.zeros(N * plant.nu), np.sqrt(0.3) * e0])
    U_ls = np.linalg.lstsq(M, rhs, rcond=None)[0].reshape(N, plant.nu)
    assert np.abs(U_qp - U_ls).max() <= 1e-9


# --------------------------------------------------------------------------- validation
def test_weights_accept_scalars_vectors_matrices():
    plant, _ = paper_example("C")
    w = mpc_weights(plant, Q=2, R=[1, 2, 3, 4], R_delta=np.eye(4))
    assert np.array_equal(w.Q, 2 * np.eye(3)) and np.array_equal(np.diag(w.R), [1, 2, 3, 4])
    d = mpc_weights(plant)
    assert np.array_equal(d.Q, np.eye(3)) and not d.R.any() and np.array_equal(d.R_delta, 0.1 * np.eye(4))


@pytest.mark.parametrize(
    "kwargs, error, text",
    [
        (dict(Q=-1.0), InvalidParameterError, ">= 0"),
        (dict(Q=[[1, 2, 0], [0, 1, 0], [0, 0, 1]]), InvalidParameterError, "symmetric"),
        (dict(Q=[[1, 2, 0], [2, 1, 0], [0, 0, 1]]), InvalidParameterError, "semidefinite"),
        (dict(R=[1, 2]), DimensionError, "length 4"),
        (dict(R=[1, -2, 3, 4]), InvalidParameterError, ">= 0"),
        (dict(R_delta=np.eye(3)), DimensionError, "(4, 4)"),
        (dict(R=np.full((4, 4), np.nan)), NonFiniteError, "finite"),
    ],
)
def test_bad_weights_are_refused(kwargs, error, text):
    plant, _ = paper_example("C")
    with pytest.raises(error, match=None) as info:
        mpc_weights(plant, **kwargs)
    assert text in str(info.value)


@pytest.mark.parametrize(
    "kwargs, error, text",
    [
        (dict(u_min=0.1, u_max=-0.1), InvalidParameterError, "must not exceed"),
        (dict(u_min=[0, 0, 0]), DimensionError, "length 4"),
        (dict(du_max=np.nan), NonFiniteError, "NaN"),
        (dict(u_min=np.inf), InvalidParameterError, "no value can satisfy"),
        (dict(y_max=-np.inf), InvalidParameterError, "no value can satisfy"),
        (dict(output_constraints="maybe"), InvalidParameterError, "output_constraints"),
        (dict(soft_weight=0.0), InvalidParameterError, "soft_weight"),
        (dict(soft_weight=-np.inf), InvalidParameterError, "soft_weight"),
        (dict(y_min="low"), Exception, "string"),
    ],
)
def test_bad_bounds_are_refused(kwargs, error, text):
    plant, _ = paper_example("C")
    with pytest.raises(error) as info:
        mpc_bounds(plant, **kwargs)
    assert text in str(info.value)


def test_infinite_bounds_mean_absent_and_add_no_rows():
    plant, _ = paper_example("C")
    w = mpc_weights(plant)
    qp = condensed_qp(PredictionModel(plant, 3), w, mpc_bounds(plant, u_min=-np.inf, u_max=[np.inf] * 4, y_max=None))
    assert qp.problem.n_constraints == 0
    qp = condensed_qp(PredictionModel(plant, 3), w, mpc_bounds(plant, u_max=[np.inf, 1, np.inf, np.inf]))
    assert qp.problem.n_constraints == 3  # one bounded input over three steps


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    shape=st.sampled_from([(2, 1, 1), (3, 2, 2), (4, 3, 2), (3, 2, 3)]),
    delay=st.integers(1, 4),
    N=st.integers(1, 6),
)
def test_formulations_agree_on_random_plants(seed, shape, delay, N):
    """Random plants, weights, active bounds of every kind: condensed and sparse QPs share the minimiser."""
    rng = rng_for(seed, *shape, delay, N)
    n, nu, ny = shape
    plant = random_plant(rng, n, nu, ny, delay=delay)
    w = mpc_weights(plant, Q=rng.uniform(0.5, 2.0, ny), R=rng.uniform(1e-3, 1e-1), R_delta=rng.uniform(0, 0.1))
    b = mpc_bounds(plant, u_min=-0.3, u_max=0.3, du_min=-0.2, du_max=0.2, y_min=-0.5, y_max=0.5, soft_weight=1e3)
    x = 2 * rng.standard_normal(n)
    u_past = 0.1 * rng.standard_normal((delay - 1, nu))
    args = (x, u_past, rng.standard_normal((N, ny)), u_past[0] if delay > 1 else np.zeros(nu))
    cq, sq = both(plant, N, w, b)
    zc, zs = oracle_solve(cq, cq.theta(*args)), oracle_solve(sq, sq.theta(*args))
    scale = max(1.0, np.abs(cq.inputs(zc)).max())
    assert np.abs(cq.inputs(zc) - sq.inputs(zs)).max() <= 1e-7 * scale
