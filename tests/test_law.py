"""PerfectControl on the paper's examples, against the theorems and independent oracles."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TOL, rng_for

from perfect_control import (
    DimensionError,
    InvalidParameterError,
    InvalidTypeError,
    NonFiniteError,
    PerfectControl,
    Plant,
    RankConditionError,
    simulate,
)
from perfect_control.core.random_plants import random_plant

STEPS = 15


def _pole_tolerance(law: PerfectControl) -> float:
    """A nilpotent matrix with Jordan blocks of size <= m has computed eigenvalues of size
    ~ (eps ||A_cl||)^(1/m) (backward-stable eigen-solver + Lidskii perturbation); 10x margin."""
    Acl = law.closed_loop_matrix()
    m = law.deadbeat_steps()
    assert m is not None
    return 10 * (Acl.shape[0] * np.finfo(float).eps * max(1.0, np.linalg.norm(Acl, 2))) ** (1.0 / m)


def test_zero_reference_is_deadbeat_after_d_steps(example):
    name, plant, x0 = example
    d = plant.delay
    law = PerfectControl(plant)
    traj = simulate(plant, law, x0, STEPS)
    # y(k) = 0 and x(k) = 0 for k >= d (Theorems 2 and 4)
    assert np.abs(traj.y[d:]).max() <= TOL["deadbeat"]
    assert np.abs(traj.x[d:]).max() <= TOL["deadbeat"]
    # the first d outputs are the plant's free evolution, untouched by the control (zero history)
    free = [plant.C @ np.linalg.matrix_power(plant.A, j) @ x0 for j in range(d)]
    assert np.allclose(traj.y[:d], free, atol=1e-14)
    # closed-loop poles at the origin; the augmented loop is nilpotent
    assert np.abs(law.closed_loop_poles()).max() <= _pole_tolerance(law)
    assert law.deadbeat_steps() is not None
    assert law.closed_loop_poles().shape == (plant.n + (d - 1) * plant.nu,)


def test_first_control_is_minus_pinv_times_free_response(example):
    """u(0) = -(CB)^+ f(0), with f(0) the free response of eq. (21) and numpy's pinv as oracle."""
    _, plant, x0 = example
    law = PerfectControl(plant)
    u0 = law.control(x0, np.zeros((plant.delay - 1, plant.nu)))
    assert np.allclose(u0, -np.linalg.pinv(plant.CB) @ plant.free_response(x0), atol=1e-12)


def test_constant_reference_settles_at_its_projection_not_at_itself(example):
    name, plant, x0 = example
    d = plant.delay
    law = PerfectControl(plant)
    y_ref = np.array([1.0, -2.0, 0.5, 3.0][: plant.ny])
    traj = simulate(plant, law, x0, STEPS, y_ref=y_ref)
    # independent projector onto range(C): C C^+ with numpy's pinv
    projection = plant.C @ np.linalg.pinv(plant.C) @ y_ref
    assert np.abs(traj.y[d:] - projection).max() <= 1e-12
    # Theorem 1: the reference itself is not reached
    assert np.abs(traj.y[d:] - y_ref).max() > 1e-3
    # x(k+d) = C_0^L y_ref (the settled state under the theorem conditions)
    assert np.allclose(traj.x[d:], np.linalg.pinv(plant.C) @ y_ref, atol=1e-12)
    assert np.allclose(traj.y_ref, np.tile(y_ref, (STEPS + 1, 1)))


def test_d1_closed_loop_matrix_is_theorem_3():
    rng = rng_for(1)
    plant = random_plant(rng, 3, 4, 5, 1)
    law = PerfectControl(plant)
    A, B, C = plant.A, plant.B, plant.C
    expected = A - B @ np.linalg.pinv(C @ B) @ C @ A
    assert np.allclose(law.closed_loop_matrix(), expected, atol=1e-12)


def test_closed_loop_matrix_predicts_the_simulation():
    """The augmented closed loop z(k+1) = A_cl z(k) reproduces simulate() with a non-trivial history."""
    rng = rng_for(2)
    plant = random_plant(rng, 3, 2, 2, delay=3, rank_B=1)
    law = PerfectControl(plant)
    x0, hist = rng.standard_normal(3), rng.standard_normal((2, 2))
    traj = simulate(plant, law, x0, 6, u_history=hist)
    z = plant.augmented_state(x0, hist)
    Acl = law.closed_loop_matrix()
    for k in range(6):
        assert np.allclose(z[:3], traj.x[k], atol=1e-11)
        z = Acl @ z


def test_full_row_rank_plant_tracks_any_reference_with_any_right_inverse():
    rng = rng_for(3)
    plant = random_plant(rng, 4, 5, 3, delay=2)  # rank CB = 3 = ny
    M = plant.CB
    W = np.diag(rng.uniform(0.5, 2.0, size=5))
    X = W @ M.T @ np.linalg.inv(M @ W @ M.T)  # a weighted right inverse, not M^+
    y_ref = np.array([1.0, -1.0, 2.0])
    for inverse in ("pinv", "min-norm-right", X):
        law = PerfectControl(plant, inverse=inverse)
        traj = simulate(plant, law, rng.standard_normal(4), 10, y_ref=y_ref)
        assert np.abs(traj.y[2:] - y_ref).max() <= 1e-10
    assert not np.allclose(PerfectControl(plant, inverse=X).inverse, np.linalg.pinv(M))


def test_right_inverse_refused_for_rank_deficient_or_wrong_matrix(example):
    _, plant, _ = example
    with pytest.raises(RankConditionError, match="rank CB"):
        PerfectControl(plant, inverse="min-norm-right")
    # a least-squares inverse of the rank-deficient CB is accepted (numpy's pinv is one); a non-inverse is refused
    law = PerfectControl(plant, inverse=np.linalg.pinv(plant.CB))
    assert np.allclose(law.inverse, PerfectControl(plant).inverse, atol=1e-12)
    with pytest.raises(RankConditionError, match="not a least-squares inverse"):
        PerfectControl(plant, inverse=np.ones((plant.nu, plant.ny)))
    good = random_plant(rng_for(4), 3, 3, 2)
    with pytest.raises(RankConditionError, match="not a right inverse"):
        PerfectControl(good, inverse=np.ones((3, 2)))
    with pytest.raises(DimensionError):
        PerfectControl(good, inverse=np.ones((2, 3)))
    with pytest.raises(InvalidParameterError, match="inverse must be one of"):
        PerfectControl(good, inverse="svd")


def test_control_refuses_bad_input(example):
    _, plant, x0 = example
    law = PerfectControl(plant)
    d, nu = plant.delay, plant.nu
    with pytest.raises(DimensionError, match="length 2"):
        law.control(np.ones(3), np.zeros((d - 1, nu)))
    with pytest.raises(NonFiniteError):
        law.control(np.array([np.nan, 1.0]), np.zeros((d - 1, nu)))
    with pytest.raises(NonFiniteError):
        law.control(np.array([np.inf, 1.0]), np.zeros((d - 1, nu)))
    with pytest.raises(DimensionError):
        law.control(x0, np.zeros((d, nu)))
    with pytest.raises(DimensionError):
        law.control(x0, np.zeros((d - 1, nu + 1)))
    with pytest.raises(DimensionError, match=f"length {plant.ny}"):
        law.control(x0, np.zeros((d - 1, nu)), y_ref=np.ones(plant.ny + 1))
    with pytest.raises(InvalidTypeError, match="Plant"):
        PerfectControl("not a plant")


def test_control_does_not_keep_references_to_its_buffer():
    plant = Plant(np.eye(2), np.eye(2), np.eye(2), delay=2)
    law = PerfectControl(plant)
    u1 = law.control([1.0, 0.0], [[0.0, 0.0]])
    u2 = law.control([0.0, 1.0], [[0.0, 0.0]])
    assert not np.allclose(u1, u2)


def test_predicted_output_matches_error_formula(example):
    """y(k+d) - y_ref = (I - M M^+)(f - y_ref), with numpy's pinv as oracle."""
    _, plant, x0 = example
    law = PerfectControl(plant)
    rng = rng_for(9)
    u_past = rng.standard_normal((plant.delay - 1, plant.nu))
    y_ref = rng.standard_normal(plant.ny)
    M = plant.CB
    f = plant.free_response(x0, u_past)
    expected = (np.eye(plant.ny) - M @ np.linalg.pinv(M)) @ (f - y_ref)
    assert np.allclose(law.predicted_output(x0, u_past, y_ref) - y_ref, expected, atol=1e-10)


def test_deadbeat_steps_none_for_a_non_nilpotent_loop():
    plant = Plant([[0.5, 0.0], [0.0, 0.9]], [[1.0], [0.0]], [[1.0, 0.0]], delay=1)
    law = PerfectControl(plant)
    assert law.deadbeat_steps() is None
    assert np.isclose(np.abs(law.closed_loop_poles()).max(), 0.9)


def test_control_accepts_lists_and_column_vectors_like_arrays(example):
    """The fast path (plain float arrays) and the validating path (anything else) agree."""
    _, plant, x0 = example
    law = PerfectControl(plant)
    d, nu = plant.delay, plant.nu
    hist = np.arange((d - 1) * nu, dtype=float).reshape(d - 1, nu)
    y_ref = np.linspace(-1, 1, plant.ny)
    fast = law.control(x0, hist, y_ref)
    slow = law.control(list(x0), hist.tolist(), y_ref.reshape(-1, 1))
    ints = law.control(x0.astype(int), hist.astype(int), y_ref)
    assert np.array_equal(fast, slow)
    assert np.allclose(ints, law.control(np.trunc(x0), np.trunc(hist), y_ref))
    with pytest.raises(InvalidTypeError):
        law.control(x0 + 0j, hist, y_ref)
