"""A controller built on a model, run on another plant: perfect_control.analysis.mismatch.

Oracles: brute-force rollouts of the true plant under the controller (``simulate`` and a loop written
here), MPC's own QP, a truncated series for the Lyapunov solution, numpy's eigenvalues against the
closed forms of the module docstring (scalar mismatch and noise gain under Theorem 2).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from perfect_control import MPC, PerfectControl, Plant, least_squares_inverse, paper_example, simulate, simulate_batch
from perfect_control.analysis.mismatch import (
    LinearFeedback,
    closed_loop_matrix,
    linear_feedback,
    mpc_feedback,
    noise_gain,
    noise_rollout,
    spectral_radius,
    steady_output,
)
from perfect_control.core.random_plants import random_plant, theorem_plant
from perfect_control.errors import DimensionError, InvalidParameterError, InvalidTypeError, RankConditionError
from perfect_control.solvers import EXPECTED_ACCURACY

#: A rollout of a linear loop against its matrix power: the same products in another order (rounding).
ROLLOUT_RTOL = 1e-9
#: MPC's QP (OSQP, polished) against the closed-form unconstrained minimiser: the solver's accepted error.
MPC_ATOL = EXPECTED_ACCURACY["osqp"].value
#: Lyapunov solution against a closed form or a series truncated where rho^(2k) < 1e-18: rounding.
GAIN_RTOL = 1e-9
#: Poles against the closed form: simple poles to rounding; zero poles of Jordan blocks of size <= 2 spread
#: by about sqrt(eps ||A_cl||) = 1e-8.
POLE_TOL = 1e-6


def _perturbed(plant: Plant, rng, eps: float) -> Plant:
    A = plant.A * (1 + eps * rng.standard_normal(plant.A.shape))
    B = plant.B * (1 + eps * rng.standard_normal(plant.B.shape))
    return Plant(A, B, plant.C, plant.delay)


def _stable_true_plant(model: Plant, feedback: LinearFeedback, rng, eps: float = 0.1) -> Plant:
    for _ in range(100):
        true = _perturbed(model, rng, eps)
        if spectral_radius(feedback, true) < 0.95:
            return true
    raise AssertionError("no stable perturbation found")


PLANTS = [
    ("paper-a", lambda rng: paper_example("A")[0]),
    ("paper-c", lambda rng: paper_example("C")[0]),
    ("square d=2", lambda rng: random_plant(rng, 3, 2, 2, delay=2, spectral_radius=0.8)),
    ("wide d=3", lambda rng: random_plant(rng, 3, 3, 2, delay=3, spectral_radius=0.7)),
]


@pytest.mark.parametrize(("label", "make"), PLANTS, ids=[p[0] for p in PLANTS])
def test_the_true_closed_loop_is_the_rollout_of_the_model_law_on_the_true_plant(label, make):
    rng = np.random.default_rng(5)
    model = make(rng)
    law = PerfectControl(model)
    f = linear_feedback(law)
    true = _perturbed(model, rng, 0.2)
    x0, hist = rng.standard_normal(model.n), rng.standard_normal((model.delay - 1, model.nu))
    steps = 12
    traj = simulate(true, law, x0, steps, u_history=hist if model.delay > 1 else None)
    Acl = closed_loop_matrix(f, true)
    z = true.augmented_state(x0, hist)
    for k in range(steps):
        np.testing.assert_allclose(traj.x[k], z[: model.n], rtol=ROLLOUT_RTOL, atol=ROLLOUT_RTOL * np.abs(z).max())
        np.testing.assert_allclose(traj.u[k], -f.K @ z, rtol=ROLLOUT_RTOL, atol=ROLLOUT_RTOL * np.abs(z).max())
        z = Acl @ z
    # on the model itself it is the law's own closed loop
    np.testing.assert_array_equal(closed_loop_matrix(f), law.closed_loop_matrix())


def test_a_linear_feedback_is_a_controller_simulate_batch_runs():
    rng = np.random.default_rng(2)
    model = random_plant(rng, 3, 2, 2, delay=2, spectral_radius=0.8)
    law = PerfectControl(model)
    f = linear_feedback(law)
    x, up, r = rng.standard_normal(3), rng.standard_normal((1, 2)), rng.standard_normal(2)
    np.testing.assert_allclose(f.control(x, up, r), law.control(x, up, r), rtol=1e-13, atol=1e-13)
    true = _perturbed(model, rng, 0.1)
    x0s = rng.standard_normal((4, 3))
    batch = simulate_batch(true, f, x0s, 6, y_ref=r)
    one = simulate(true, law, x0s[2], 6, y_ref=r)
    np.testing.assert_allclose(batch.x[2], one.x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_unconstrained_mpc_gain_equals_the_qp_controller(delay):
    rng = np.random.default_rng(delay)
    plant = random_plant(rng, 3, 2, 2, delay=delay, spectral_radius=0.9)
    mpc = MPC(plant, 4, Q=1.0, R=0.05, R_delta=0.0)
    f = linear_feedback(mpc)
    for _ in range(4):
        x, r = rng.standard_normal(3), rng.standard_normal(2)
        up = rng.standard_normal((delay - 1, 2)) if delay > 1 else None
        u_qp = mpc.control(x, up, r)
        np.testing.assert_allclose(f.control(x, up, r), u_qp, atol=MPC_ATOL * max(1.0, np.abs(u_qp).max()))


def test_linear_feedback_refuses_what_is_not_a_static_linear_feedback():
    plant, _ = paper_example("B")
    with pytest.raises(InvalidParameterError, match="u_min.*Build it with R_delta=0"):
        linear_feedback(MPC(plant, 3, R=0.1, R_delta=0.0, u_min=-1, u_max=1))
    with pytest.raises(InvalidParameterError, match="R_delta != 0"):
        linear_feedback(MPC(plant, 3, R=0.1))
    with pytest.raises(InvalidTypeError, match="PerfectControl or an MPC"):
        linear_feedback(object())
    with pytest.raises(RankConditionError, match="not positive definite"):
        mpc_feedback(plant, 2, np.eye(plant.ny), np.zeros((plant.nu, plant.nu)))  # rank CB = 2 < nu = 3
    f = linear_feedback(PerfectControl(plant))
    other = random_plant(np.random.default_rng(0), 2, 3, 3, delay=1)
    with pytest.raises(DimensionError, match="sizes and delay"):
        closed_loop_matrix(f, other)
    with pytest.raises(DimensionError, match="K must have shape"):
        LinearFeedback(plant, np.zeros((3, 2)), np.zeros((3, 3)))


def test_steady_output_is_where_a_long_rollout_settles():
    rng = np.random.default_rng(3)
    model, x0 = paper_example("C")
    f = linear_feedback(PerfectControl(model))
    true = _stable_true_plant(model, f, rng)
    r = np.array([1.0, -0.5, 0.25])
    traj = simulate(true, f, x0, 400, y_ref=r)
    np.testing.assert_allclose(steady_output(f, r, true), traj.y[-1], rtol=1e-10, atol=1e-12)
    # nominal, Theorem 2: the projection of y_ref onto range(C) (Theorem 1)
    np.testing.assert_allclose(steady_output(f, r), model.C @ np.linalg.pinv(model.C) @ r, atol=1e-12)
    unstable = Plant(model.A, 60.0 * model.B, model.C, model.delay)  # delta = 59 > rho(A)^-3 = 49
    with pytest.raises(RankConditionError, match="not stable"):
        steady_output(f, r, unstable)


def _series_gain(Acl: np.ndarray, N: np.ndarray, Cz: np.ndarray) -> float:
    """``sum_k ||C_z A_cl^k N||_F^2``, truncated where the terms fall below 1e-18 of the sum."""
    total, P = 0.0, N
    for k in range(20000):
        term = float(np.linalg.norm(Cz @ P) ** 2)
        total += term
        if k > Acl.shape[0] and term <= 1e-18 * total:  # past the delay line's first zero terms
            return total
        P = Acl @ P
    raise AssertionError("the series did not converge")


def test_noise_gain_is_the_lyapunov_sum_of_the_true_loop():
    rng = np.random.default_rng(8)
    model = random_plant(rng, 3, 3, 2, delay=2, spectral_radius=0.8)
    mpc = linear_feedback(MPC(model, 5, R=0.1, R_delta=0.0))
    true = _stable_true_plant(model, mpc, rng)
    aug = true.augmented()
    Acl = aug.A - aug.B @ mpc.K
    N = -aug.B @ mpc.K[:, : model.n]
    assert noise_gain(mpc, true) == pytest.approx(_series_gain(Acl, N, aug.C), rel=GAIN_RTOL)
    unstable = linear_feedback(PerfectControl(paper_example("A")[0]))
    assert noise_gain(unstable, Plant(unstable.model.A, 5.0 * unstable.model.B, unstable.model.C, 1)) == np.inf
    with pytest.raises(RankConditionError, match="rank C = n"):
        noise_gain(mpc, noise="output")  # C is 2 x 3
    with pytest.raises(InvalidParameterError, match="noise must be one of"):
        noise_gain(mpc, noise="process")


THEOREM_PLANTS = [
    ("paper-a", lambda rng: paper_example("A")[0]),
    ("paper-b", lambda rng: paper_example("B")[0]),
    ("paper-c", lambda rng: paper_example("C")[0]),
    ("theorem n=2 nu=3 ny=2 d=2", lambda rng: theorem_plant(rng, 2, 3, 2, delay=2)),
    ("theorem n=2 nu=4 ny=3 d=3", lambda rng: theorem_plant(rng, 2, 4, 3, delay=3)),
]


@pytest.mark.parametrize(("label", "make"), THEOREM_PLANTS, ids=[p[0] for p in THEOREM_PLANTS])
def test_noise_gain_under_theorem_2_is_the_norm_of_C_A_to_the_d(label, make):
    plant = make(np.random.default_rng(4))
    assert plant.diagnose().theorem_conditions
    F = plant.C @ np.linalg.matrix_power(plant.A, plant.delay)
    W = np.random.default_rng(9).standard_normal((plant.nu, plant.ny))
    for X in ("pinv", least_squares_inverse(plant.CB, W)):
        f = linear_feedback(PerfectControl(plant, inverse=X))
        assert noise_gain(f, noise="state") == pytest.approx(np.linalg.norm(F) ** 2, rel=GAIN_RTOL)
        Fy = F @ np.linalg.pinv(plant.C)
        assert noise_gain(f, noise="output") == pytest.approx(np.linalg.norm(Fy) ** 2, rel=GAIN_RTOL)


@pytest.mark.parametrize(("label", "make"), THEOREM_PLANTS, ids=[p[0] for p in THEOREM_PLANTS])
def test_scalar_mismatch_poles_under_theorem_2_are_the_roots_of_minus_delta_A_to_the_d(label, make):
    plant = make(np.random.default_rng(4))
    d, n, nu = plant.delay, plant.n, plant.nu
    f = linear_feedback(PerfectControl(plant))
    mu = np.linalg.eigvals(plant.A)
    for delta in (-0.9, -0.2, 0.05, 0.7, 3.0):
        got = np.linalg.eigvals(closed_loop_matrix(f, Plant(plant.A, (1 + delta) * plant.B, plant.C, d)))
        # lambda^d = -delta mu^d: the d roots of (-delta mu^d), n d of them, and (d-1)(nu-n) zeros
        want = np.concatenate(
            [np.roots([1.0] + [0.0] * (d - 1) + [delta * m**d]) for m in mu] + [np.zeros((d - 1) * (nu - n))]
        )
        cost = np.abs(got[:, None] - want[None, :])
        rows, cols = linear_sum_assignment(cost)
        assert cost[rows, cols].max() <= POLE_TOL, (delta, got, want)
        assert spectral_radius(f, Plant(plant.A, (1 + delta) * plant.B, plant.C, d)) == pytest.approx(
            abs(delta) ** (1 / d) * np.abs(mu).max(), abs=POLE_TOL
        )


@pytest.mark.parametrize("noise", ["state", "output"])
def test_noise_rollout_is_the_brute_force_loop_with_noisy_measurements(noise):
    model, _ = paper_example("B")
    f = linear_feedback(PerfectControl(model))
    true = _perturbed(model, np.random.default_rng(1), 0.05)
    steps, runs = 15, 3
    got = noise_rollout(f, true, steps, runs, np.random.default_rng(7), noise=noise, sigma=0.3)
    v = 0.3 * np.random.default_rng(7).standard_normal((steps, runs, model.n if noise == "state" else model.ny))
    Cp = np.linalg.pinv(model.C)
    for j in range(runs):
        x, hist = np.zeros(model.n), [np.zeros(model.nu)] * (model.delay - 1)  # newest first
        ys = [true.C @ x]
        for k in range(steps):
            seen = x + v[k, j] if noise == "state" else Cp @ (true.C @ x + v[k, j])
            u = f.control(seen, np.array(hist))
            x = true.A @ x + true.B @ (hist[-1] if hist else u)
            hist = [u, *hist[:-1]] if hist else []
            ys.append(true.C @ x)
        np.testing.assert_allclose(got[:, j], np.array(ys), rtol=1e-10, atol=1e-12)
