"""The CasADi prediction model against the numpy predictor (eq. 21) and a brute-force rollout.

Three independent routes to y(k+d), ..., y(k+d+N-1):

1. the CasADi function ``PredictionModel.function`` (symbolic rollout) and its
   Jacobians ``Phi``, ``H``, ``Gamma``;
2. the numpy predictor of the plant, ``Plant.free_response_matrices`` and
   ``Plant.free_response`` (eq. 21), plus the block formulas written out here
   with matrix powers;
3. the plant itself, stepped forward with ``Plant.step`` and with ``simulate``.
"""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control import PerfectControlError, Plant, PredictionModel, paper_example, simulate
from perfect_control.core.random_plants import random_plant
from perfect_control.errors import DimensionError, InvalidParameterError, NonFiniteError

#: Tolerances of this module, with the reason for each.
TOL = {
    # The same products of O(1) matrices formed in two orders (CasADi's SX graph vs numpy powers).
    "matrices": 1e-12,
    # Rollouts over up to d + N - 1 <= 12 steps of a plant with spectral radius <= 1: relative to max(1, |y|).
    "rollout": 1e-11,
}

HORIZONS = (1, 2, 4)

# (n, nu, ny, d): every shape relation (nu < ny, nu = ny, nu > ny), delays 1..5.
RANDOM_SHAPES = [(2, 3, 4, 1), (3, 3, 3, 2), (2, 4, 3, 3), (4, 2, 5, 4), (3, 5, 2, 5), (1, 1, 1, 2)]


def _paper_plants():
    return [paper_example(name)[0] for name in ("A", "B", "C")]


def _random_plants():
    return [
        random_plant(np.random.default_rng([31, i]), n, nu, ny, d) for i, (n, nu, ny, d) in enumerate(RANDOM_SHAPES)
    ]


PLANTS = _paper_plants() + _random_plants()
IDS = [p.name for p in PLANTS]


def _blocks(plant: Plant, N: int):
    """Phi, H, Gamma from matrix powers: the block formulas of the prediction module, written independently."""
    A, B, C, d, nu = plant.A, plant.B, plant.C, plant.delay, plant.nu
    pw = [np.linalg.matrix_power(A, k) for k in range(d + N + 1)]
    Phi = np.vstack([C @ pw[d + i] for i in range(N)])
    H = np.zeros((N * plant.ny, (d - 1) * nu))
    Gamma = np.zeros((N * plant.ny, N * nu))
    for i in range(N):
        rows = slice(i * plant.ny, (i + 1) * plant.ny)
        for p in range(1, d):
            H[rows, (p - 1) * nu : p * nu] = C @ pw[i + p] @ B
        for j in range(i + 1):
            Gamma[rows, j * nu : (j + 1) * nu] = C @ pw[i - j] @ B
    return Phi, H, Gamma


def _rollout(plant: Plant, x, u_past, U) -> np.ndarray:
    """Step the plant: inputs in time order u(k-d+1), ..., u(k-1), u(k), ..., u(k+N-1); return y(k+d..)."""
    d, N = plant.delay, U.shape[0]
    inputs = [u_past[p - 1] for p in range(d - 1, 0, -1)] + list(U)
    ys = []
    for j in range(d + N - 1):
        x = plant.step(x, inputs[j])  # x(k+j+1) = A x(k+j) + B u(k+j-d+1)
        if j + 1 >= d:
            ys.append(plant.output(x))
    return np.array(ys)


def _case(plant: Plant, N: int, seed: int):
    rng = np.random.default_rng([32, seed, N])
    x = 3 * rng.standard_normal(plant.n)
    u_past = rng.standard_normal((plant.delay - 1, plant.nu))
    U = rng.standard_normal((N, plant.nu))
    return x, u_past, U


@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_horizon_one_matrices_are_eq_21(plant):
    model = PredictionModel(plant, horizon=1)
    Phi, H = plant.free_response_matrices
    np.testing.assert_allclose(model.Phi, Phi, rtol=0, atol=TOL["matrices"])
    np.testing.assert_allclose(model.H, H, rtol=0, atol=TOL["matrices"])
    np.testing.assert_allclose(model.Gamma, plant.CB, rtol=0, atol=TOL["matrices"])


@pytest.mark.parametrize("N", HORIZONS)
@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_condensed_matrices_match_block_formulas(plant, N):
    model = PredictionModel(plant, horizon=N)
    Phi, H, Gamma = _blocks(plant, N)
    assert model.Phi.shape == (N * plant.ny, plant.n)
    assert model.H.shape == (N * plant.ny, (plant.delay - 1) * plant.nu)
    assert model.Gamma.shape == (N * plant.ny, N * plant.nu)
    np.testing.assert_allclose(model.Phi, Phi, rtol=0, atol=TOL["matrices"])
    np.testing.assert_allclose(model.H, H, rtol=0, atol=TOL["matrices"])
    np.testing.assert_allclose(model.Gamma, Gamma, rtol=0, atol=TOL["matrices"])
    # Gamma is block lower triangular: u(k+j) cannot move y(k+d+i) for j > i.
    for i in range(N):
        assert not model.Gamma[i * plant.ny : (i + 1) * plant.ny, (i + 1) * plant.nu :].any()


@pytest.mark.parametrize("N", HORIZONS)
@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_prediction_equals_plant_rollout(plant, N):
    model = PredictionModel(plant, horizon=N)
    for seed in range(3):
        x, u_past, U = _case(plant, N, seed)
        y_casadi = model.predict(x, u_past, U)
        y_rollout = _rollout(plant, x, u_past, U)
        y_condensed = (model.Phi @ x + model.H @ u_past.reshape(-1) + model.Gamma @ U.reshape(-1)).reshape(N, -1)
        scale = max(1.0, np.abs(y_rollout).max())
        assert y_casadi.shape == (N, plant.ny)
        np.testing.assert_allclose(y_casadi, y_rollout, rtol=0, atol=TOL["rollout"] * scale)
        np.testing.assert_allclose(y_condensed, y_rollout, rtol=0, atol=TOL["rollout"] * scale)


@pytest.mark.parametrize("N", HORIZONS)
@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_free_response_is_numpy_predictor_and_zero_input_rollout(plant, N):
    model = PredictionModel(plant, horizon=N)
    x, u_past, _ = _case(plant, N, 7)
    f = model.free_response(x, u_past)
    zero = _rollout(plant, x, u_past, np.zeros((N, plant.nu))).reshape(-1)
    np.testing.assert_allclose(f, zero, rtol=0, atol=TOL["rollout"] * max(1.0, np.abs(zero).max()))
    # First block: eq. (21), f(k) = C (A^d x + sum_p A^p B u(k-p)).
    np.testing.assert_allclose(f[: plant.ny], plant.free_response(x, u_past), rtol=0, atol=TOL["rollout"])
    np.testing.assert_allclose(model.predict(x, u_past).reshape(-1), f, rtol=0, atol=TOL["rollout"])


@pytest.mark.parametrize("plant", _paper_plants() + _random_plants()[:3], ids=IDS[:6])
def test_prediction_equals_closed_loop_simulation(plant):
    """``simulate`` replaying a fixed input sequence after a history: y(k+d+i) from the trajectory."""
    N = 4
    x0, u_history, U = _case(plant, N, 11)

    class Replay:
        k = 0

        def control(self, x, u_past, y_ref):
            u = U[self.k] if self.k < N else np.zeros(plant.nu)
            self.k += 1
            return u

    traj = simulate(plant, Replay(), x0, steps=N + plant.delay, u_history=u_history)
    y = PredictionModel(plant, horizon=N).predict(x0, u_history, U)
    d = plant.delay
    np.testing.assert_allclose(y, traj.y[d : d + N], rtol=0, atol=TOL["rollout"] * max(1.0, np.abs(y).max()))


def test_function_signature_and_names():
    plant, _ = paper_example("C")
    model = PredictionModel(plant, horizon=3)
    f = model.function
    assert f.name() == "predict"
    assert [f.name_in(i) for i in range(f.n_in())] == ["x", "u_past", "u_future"]
    assert f.name_out(0) == "y"
    assert (f.size1_in(0), f.size1_in(1), f.size1_in(2), f.size1_out(0)) == (2, 8, 12, 9)
    for m in (model.Phi, model.H, model.Gamma):
        assert not m.flags.writeable


def test_delay_one_has_no_history_block():
    plant, x0 = paper_example("A")
    model = PredictionModel(plant, horizon=2)
    assert model.H.shape == (2 * plant.ny, 0)
    np.testing.assert_allclose(model.free_response(x0), model.Phi @ x0, rtol=0, atol=TOL["matrices"])


@pytest.mark.parametrize("horizon", [0, -1, 1.5, "2", True])
def test_bad_horizon_is_refused(horizon):
    plant, _ = paper_example("B")
    with pytest.raises(InvalidParameterError):
        PredictionModel(plant, horizon=horizon)


def test_bad_inputs_are_refused():
    plant, x0 = paper_example("B")
    model = PredictionModel(plant, horizon=2)
    with pytest.raises(DimensionError):
        model.predict(x0, None, np.zeros((3, plant.nu)))
    with pytest.raises(NonFiniteError):
        model.predict(x0, None, np.full((2, plant.nu), np.nan))
    with pytest.raises(DimensionError):
        model.predict(np.zeros(3))
    with pytest.raises(DimensionError):
        model.free_response(x0, np.zeros((2, plant.nu)))
    with pytest.raises(PerfectControlError):
        PredictionModel("not a plant")  # type: ignore[arg-type]


# Larger plants for the blocked construction of Phi, H, Gamma (longer horizons, every delay case).
LARGE_CASES = [(12, 4, 3, 1, 25), (20, 6, 5, 3, 30), (8, 3, 6, 4, 40)]


def _casadi_horizon_jacobians(model: PredictionModel):
    """The old route, kept as the oracle: the symbolic Jacobian of the whole rolled-out CasADi graph."""
    import casadi as ca

    f = model.function
    x, up, U = f.mx_in()
    (y,) = f.call([x, up, U])
    jac = ca.Function("oracle", [x, up, U], [ca.jacobian(y, x), ca.jacobian(y, up), ca.jacobian(y, U)])
    zeros = [np.zeros(s.numel()) for s in (x, up, U)]
    return [np.array(ca.DM(m).full()).reshape(y.numel(), s.numel()) for m, s in zip(jac(*zeros), (x, up, U))]


@pytest.mark.parametrize("n, nu, ny, d, N", LARGE_CASES)
def test_blocked_matrices_match_casadi_horizon_jacobian_and_rollout(n, nu, ny, d, N):
    """The blocked numpy stacking against the CasADi Jacobian of the whole horizon, the CasADi rollout
    (``predict``) on random inputs, and a brute-force rollout of the plant."""
    plant = random_plant(np.random.default_rng([33, n, d]), n, nu, ny, d, spectral_radius=0.95)
    model = PredictionModel(plant, horizon=N)
    for mine, oracle in zip((model.Phi, model.H, model.Gamma), _casadi_horizon_jacobians(model)):
        assert mine.shape == oracle.shape
        np.testing.assert_allclose(
            mine, oracle, rtol=0, atol=TOL["matrices"] * max(1.0, np.abs(oracle).max(initial=0.0))
        )
    for seed in range(3):
        x, u_past, U = _case(plant, N, 100 + seed)
        y_matrices = (model.Phi @ x + model.H @ u_past.reshape(-1) + model.Gamma @ U.reshape(-1)).reshape(N, ny)
        y_rollout = _rollout(plant, x, u_past, U)
        scale = max(1.0, np.abs(y_rollout).max())
        np.testing.assert_allclose(model.predict(x, u_past, U), y_matrices, rtol=0, atol=TOL["rollout"] * scale)
        np.testing.assert_allclose(y_matrices, y_rollout, rtol=0, atol=TOL["rollout"] * scale)


def test_step_matrices_are_the_plant_matrices():
    """The one-step Jacobians of the CasADi model are A, B, C exactly (the step is linear)."""
    plant = random_plant(np.random.default_rng(34), 5, 2, 3, 2)
    A, B, C = PredictionModel(plant, horizon=3).step_matrices
    np.testing.assert_array_equal(A, plant.A)
    np.testing.assert_array_equal(B, plant.B)
    np.testing.assert_array_equal(C, plant.C)
