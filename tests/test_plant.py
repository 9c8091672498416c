"""Plant: validation at construction, free response (eq. 21), step, augmented realisation."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rng_for

from perfect_control import (
    DimensionError,
    InvalidParameterError,
    InvalidTypeError,
    NonFiniteError,
    PerfectControlError,
    Plant,
)
from perfect_control.core.random_plants import random_plant

A2 = np.eye(2) * 0.5
B2 = np.ones((2, 3))
C2 = np.ones((4, 2))


def test_sizes_and_readonly_matrices():
    p = Plant(A2, B2, C2, delay=2)
    assert (p.n, p.nu, p.ny, p.delay) == (2, 3, 4, 2)
    with pytest.raises(ValueError):
        p.A[0, 0] = 1.0
    assert "n=2" in repr(p)


@pytest.mark.parametrize(
    "kwargs,err,words",
    [
        (dict(A=np.ones((2, 3))), DimensionError, ["A", "square", "(2, 3)"]),
        (dict(A=np.ones(2)), DimensionError, ["A", "2-D"]),
        (dict(B=np.ones((3, 3))), DimensionError, ["B", "(2, nu", "(3, 3)", "transpose"]),
        (dict(C=np.ones((4, 3))), DimensionError, ["C", "(ny", "(4, 3)"]),
        (dict(C=np.ones((2, 4))), DimensionError, ["C", "(2, 4)"]),
        (dict(A=[[np.nan, 0], [0, 1]]), NonFiniteError, ["A", "finite", "[0, 0]"]),
        (dict(B=[[np.inf, 0, 0], [0, 1, 0]]), NonFiniteError, ["B", "finite"]),
        (dict(A=[[1j, 0], [0, 1]]), InvalidTypeError, ["A", "complex"]),
        (dict(A=[["a", "b"], ["c", "d"]]), InvalidTypeError, ["A", "real numbers"]),
        (dict(A=[[1, 2], [3]]), InvalidTypeError, ["A", "rectangular"]),
        (dict(delay=0), InvalidParameterError, ["delay", ">= 1", "0"]),
        (dict(delay=2.0), InvalidParameterError, ["delay", "integer", "float"]),
        (dict(delay=True), InvalidParameterError, ["delay"]),
        (dict(delay=-3), InvalidParameterError, ["delay"]),
    ],
)
def test_bad_construction_gets_a_clear_error_of_the_family(kwargs, err, words):
    args = dict(A=A2, B=B2, C=C2, delay=1) | kwargs
    with pytest.raises(err) as info:
        Plant(**args)
    assert isinstance(info.value, PerfectControlError)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


def test_numpy_integer_delay_is_accepted():
    assert Plant(A2, B2, C2, delay=np.int64(3)).delay == 3


def _rollout_free_response(plant, x, u_past):
    """Brute force: run the plant d steps with u(k) = 0 and the given past inputs, read y(k+d)."""
    d = plant.delay
    inputs = list(u_past[::-1]) + [np.zeros(plant.nu)]  # u(k-d+1), ..., u(k-1), u(k)
    for j in range(d):
        x = plant.step(x, inputs[j])
    return plant.output(x)


@pytest.mark.parametrize("d", [1, 2, 3, 5])
def test_free_response_equals_brute_force_rollout(d):
    rng = rng_for(d)
    plant = random_plant(rng, 3, 2, 4, d)
    x = rng.standard_normal(3)
    u_past = rng.standard_normal((d - 1, 2))
    f = plant.free_response(x, u_past)
    assert np.allclose(f, _rollout_free_response(plant, x, u_past), atol=1e-12)
    # u_past None means zero history
    assert np.allclose(plant.free_response(x), _rollout_free_response(plant, x, np.zeros((d - 1, 2))))


def test_bad_states_and_histories_are_refused():
    p = Plant(A2, B2, C2, delay=3)
    with pytest.raises(DimensionError, match="length 2"):
        p.free_response(np.ones(3))
    with pytest.raises(NonFiniteError):
        p.free_response([np.nan, 0.0])
    with pytest.raises(DimensionError, match=r"\(2, 3\)"):
        p.free_response(np.ones(2), np.ones((3, 3)))
    with pytest.raises(DimensionError):
        p.free_response(np.ones(2), np.ones((3, 2)))  # transposed history
    with pytest.raises(DimensionError):
        p.step(np.ones(2), np.ones(2))
    with pytest.raises(InvalidTypeError):
        p.output("xx")


@pytest.mark.parametrize("d", [1, 2, 4])
def test_augmented_realisation_has_the_same_input_output_behaviour(d):
    rng = rng_for(10 + d)
    plant = random_plant(rng, 3, 2, 2, d)
    aug = plant.augmented()
    assert aug.delay == 1 and aug.n == 3 + (d - 1) * 2
    x = rng.standard_normal(3)
    hist = rng.standard_normal((d - 1, 2))
    z = plant.augmented_state(x, hist)
    inputs = list(hist[::-1])  # u(-d+1) ... u(-1)
    for k in range(8):
        u = rng.standard_normal(2)
        inputs.append(u)
        assert np.allclose(aug.output(z), plant.output(x), atol=1e-12)
        x = plant.step(x, inputs[k])  # u(k-d+1)
        z = aug.step(z, u)
    assert np.allclose(z[:3], x, atol=1e-12)
