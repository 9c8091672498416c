"""simulate(): the paper's delay semantics, references, disturbances and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rng_for

from perfect_control import (
    DimensionError,
    InvalidParameterError,
    InvalidTypeError,
    NonFiniteError,
    PerfectControl,
    simulate,
)
from perfect_control.core.random_plants import random_plant


class Recorder:
    """An open-loop controller that plays preset inputs and records what it was given."""

    def __init__(self, inputs):
        self.inputs = inputs
        self.seen = []

    def control(self, x, u_past, y_ref):
        k = len(self.seen)
        self.seen.append((np.array(x), np.array(u_past), None if y_ref is None else np.array(y_ref)))
        return self.inputs[k]


@pytest.mark.parametrize("d", [1, 2, 4])
def test_delay_semantics_against_a_hand_rollout(d):
    rng = rng_for(d, 1)
    plant = random_plant(rng, 3, 2, 2, d)
    steps = 7
    inputs = rng.standard_normal((steps, 2))
    hist = rng.standard_normal((d - 1, 2))  # u(-1), ..., u(-d+1)
    w = rng.standard_normal((steps, 3))
    x0 = rng.standard_normal(3)
    ctrl = Recorder(inputs)
    traj = simulate(plant, ctrl, x0, steps, u_history=hist, disturbance=w)

    def u_at(j):  # u(j) for any j >= -d+1
        return inputs[j] if j >= 0 else hist[-j - 1]

    x = x0.copy()
    for k in range(steps):
        assert np.allclose(traj.x[k], x)
        expected_past = np.array([u_at(k - p) for p in range(1, d)]).reshape(d - 1, 2)
        assert np.allclose(ctrl.seen[k][1], expected_past)  # newest first
        x = plant.A @ x + plant.B @ u_at(k - d + 1) + w[k]
    assert np.allclose(traj.x[steps], x)
    assert np.allclose(traj.y, traj.x @ plant.C.T)
    assert traj.x.shape == (steps + 1, 3) and traj.u.shape == (steps, 2) and traj.y.shape == (steps + 1, 2)
    assert np.array_equal(traj.u, inputs)


def test_reference_forms_and_the_reference_the_controller_sees():
    plant = random_plant(rng_for(5), 2, 2, 2, delay=3)
    steps = 5
    ref_fn = lambda k: np.array([k, -k], dtype=float)  # noqa: E731
    table = np.array([ref_fn(k) for k in range(steps + 1)])
    for y_ref in (ref_fn, table):
        ctrl = Recorder(np.zeros((steps, 2)))
        traj = simulate(plant, ctrl, np.zeros(2), steps, y_ref=y_ref)
        assert np.allclose(traj.y_ref, table)
        given = np.array([s[2] for s in ctrl.seen])
        if y_ref is ref_fn:
            assert np.allclose(given, [ref_fn(k + 3) for k in range(steps)])  # y_ref(k+d)
        else:  # beyond the table the last row is held
            assert np.allclose(given, [table[min(k + 3, steps)] for k in range(steps)])
    traj = simulate(plant, Recorder(np.zeros((steps, 2))), np.zeros(2), steps, y_ref=[1.0, 2.0])
    assert np.allclose(traj.y_ref, [[1.0, 2.0]] * (steps + 1))
    traj = simulate(plant, Recorder(np.zeros((steps, 2))), np.zeros(2), steps)
    assert np.array_equal(traj.y_ref, np.zeros((steps + 1, 2)))


def test_callable_disturbance_equals_array_disturbance():
    rng = rng_for(6)
    plant = random_plant(rng, 3, 2, 2, delay=2)
    w = rng.standard_normal((6, 3))
    law = PerfectControl(plant)
    a = simulate(plant, law, np.ones(3), 6, disturbance=w)
    b = simulate(plant, law, np.ones(3), 6, disturbance=lambda k: w[k])
    assert np.array_equal(a.x, b.x)
    c = simulate(plant, law, np.ones(3), 6)
    assert not np.allclose(a.x, c.x)


def test_user_history_array_is_not_frozen_by_simulate():
    plant = random_plant(rng_for(8), 2, 2, 2, delay=2)
    hist = np.zeros((1, 2))
    simulate(plant, PerfectControl(plant), np.ones(2), 3, u_history=hist)
    hist[0, 0] = 1.0  # still writeable


class BadController:
    def __init__(self, out):
        self.out = out

    def control(self, x, u_past, y_ref):
        return self.out


@pytest.mark.parametrize(
    "kwargs,err,words",
    [
        (dict(steps=0), InvalidParameterError, ["steps"]),
        (dict(steps=2.5), InvalidParameterError, ["steps"]),
        (dict(x0=np.ones(3)), DimensionError, ["x", "length 2"]),
        (dict(x0=[np.nan, 0.0]), NonFiniteError, ["x"]),
        (dict(y_ref=np.ones(3)), DimensionError, ["y_ref"]),
        (dict(y_ref=np.ones((3, 2))), DimensionError, ["y_ref", "steps + 1"]),
        (dict(y_ref=np.full((6, 2), np.nan)), NonFiniteError, ["y_ref"]),
        (dict(y_ref=lambda k: np.ones(5)), DimensionError, ["y_ref(", "length 2"]),
        (dict(u_history=np.ones((2, 2))), DimensionError, ["u_history", "(1, 2)"]),
        (dict(disturbance=np.ones((5, 3))), DimensionError, ["disturbance", "(5, 2)"]),
        (dict(disturbance=lambda k: [np.inf, 0]), NonFiniteError, ["disturbance"]),
        (dict(controller=BadController(np.ones(3))), DimensionError, ["u(0)", "BadController"]),
        (dict(controller=BadController(np.array([np.nan, 0.0]))), NonFiniteError, ["u(0)"]),
        (dict(controller=object()), InvalidTypeError, ["control(x, u_past, y_ref)"]),
        (dict(plant="paper-c"), InvalidTypeError, ["Plant"]),
    ],
)
def test_bad_simulation_input(kwargs, err, words):
    plant = random_plant(rng_for(9), 2, 2, 2, delay=2)
    args = dict(plant=plant, controller=PerfectControl(plant), x0=np.ones(2), steps=5) | kwargs
    with pytest.raises(err) as info:
        simulate(**args)
    for w_ in words:
        assert w_ in str(info.value), (w_, str(info.value))


@pytest.mark.parametrize("d", [1, 3])
def test_simulate_batch_equals_looping_simulate(d):
    from perfect_control.core.simulate import simulate_batch

    rng = rng_for(d, 42)
    plant = random_plant(rng, 3, 4, 2, d)
    law = PerfectControl(plant)
    X0 = rng.standard_normal((5, 3))
    hist = rng.standard_normal((5, d - 1, 4))
    y_ref = np.array([0.5, -1.0])
    batch = simulate_batch(plant, law, X0, 8, y_ref=y_ref, u_history=hist)
    assert batch.x.shape == (5, 9, 3) and batch.u.shape == (5, 8, 4) and batch.y.shape == (5, 9, 2)
    for i in range(5):
        one = simulate(plant, law, X0[i], 8, y_ref=y_ref, u_history=hist[i])
        assert np.allclose(batch.x[i], one.x, atol=1e-12)
        assert np.allclose(batch.u[i], one.u, atol=1e-12)
        assert np.allclose(batch.run(i).y, one.y, atol=1e-12)


def test_simulate_batch_refuses_nonlinear_controllers_and_bad_shapes():
    from perfect_control.core.simulate import simulate_batch

    plant = random_plant(rng_for(1), 2, 2, 2, 2)
    with pytest.raises(InvalidTypeError, match="linear law"):
        simulate_batch(plant, Recorder(np.zeros((3, 2))), np.zeros((4, 2)), 3)
    law = PerfectControl(plant)
    with pytest.raises(DimensionError, match="batch"):
        simulate_batch(plant, law, np.zeros((4, 3)), 3)
    with pytest.raises(DimensionError, match="u_history"):
        simulate_batch(plant, law, np.zeros((4, 2)), 3, u_history=np.zeros((3, 1, 2)))
    with pytest.raises(NonFiniteError):
        simulate_batch(plant, law, np.full((4, 2), np.nan), 3)


def _unstable():
    from perfect_control import Plant

    return Plant(np.diag([1e30, 1e30]), [[1.0], [0.0]], [[1.0, 0.0]], 1)  # x2 grows by 1e30 a step: inf at k = 11


class _Blind:
    """A controller that takes any state, infinite ones included."""

    def control(self, x, u_past, y_ref):
        return np.zeros(1)


class _Wrapper:
    """A private wrapper that says what it wraps, as the console script's step counter does."""

    def __init__(self, inner):
        self.__wrapped__ = inner

    def control(self, x, u_past, y_ref):
        return self.__wrapped__.control(x, u_past, y_ref)


@pytest.mark.parametrize("controller", [PerfectControl(_unstable()), _Blind(), _Wrapper(_Blind())])
def test_a_diverging_run_names_the_step_where_the_state_became_non_finite(controller, recwarn):
    with pytest.raises(NonFiniteError) as info:
        simulate(_unstable(), controller, [1.0, 1.0], 30)
    message = str(info.value)
    assert "diverged" in message and "non-finite at step 11" in message and "= inf" in message
    assert "max |x(10)| = 1e+300" in message
    name = type(getattr(controller, "__wrapped__", controller)).__name__
    assert f"controller {name}." in message and "_Wrapper" not in message
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]  # the error says it all


def test_a_wrapped_controller_is_named_by_what_it_wraps():
    plant = random_plant(rng_for(9), 2, 2, 2, delay=2)
    with pytest.raises(DimensionError, match="The controller BadController returned it at step 0"):
        simulate(plant, _Wrapper(BadController(np.ones(3))), np.ones(2), 5)


#: The batch loop and ``simulate`` form the same products in different orders (a matrix product over the
#: batch against one matrix-vector product per run): rounding only, relative to each array's largest entry.
BATCH_RTOL = 1e-12

# (n, nu, ny, d, rank CB or None for full, seed): seeds whose law loop is stable, so that the rounding
# of the two orders stays at rounding level over the run (an unstable loop amplifies it by its growth).
BATCH_CASES = [
    (6, 3, 3, 1, None, 0),
    (5, 2, 4, 2, None, 1),
    (8, 4, 3, 3, None, 8),
    (7, 4, 4, 4, 2, 1),  # rank-deficient CB
    (4, 5, 3, 5, None, 2),  # more inputs than outputs
]


@pytest.mark.parametrize("n, nu, ny, d, rank, seed", BATCH_CASES)
def test_simulate_batch_equals_loop_on_random_plants(n, nu, ny, d, rank, seed):
    """Random plants (delays 1..5, rank-deficient CB), per-run histories and a time-varying reference."""
    from perfect_control.core.random_plants import rank_deficient_plant
    from perfect_control.core.simulate import simulate_batch

    rng = np.random.default_rng([51, seed])
    if rank is None:
        plant = random_plant(rng, n, nu, ny, d, spectral_radius=0.95)
    else:
        plant = rank_deficient_plant(rng, n, nu, ny, d, rank=rank)
    assert plant.diagnose().rank_CB == (min(n, nu, ny) if rank is None else rank)
    law = PerfectControl(plant)
    assert np.abs(law.closed_loop_poles()).max() < 0.97  # a stable loop: see BATCH_CASES
    steps, batch = 30, 7
    X0 = rng.standard_normal((batch, n))
    hist = rng.standard_normal((batch, d - 1, nu))
    y_ref = rng.standard_normal((steps + 1, ny))
    bt = simulate_batch(plant, law, X0, steps, y_ref=y_ref, u_history=hist)
    loops = [simulate(plant, law, X0[i], steps, y_ref=y_ref, u_history=hist[i]) for i in range(batch)]
    for name in ("x", "u", "y"):
        ref = np.stack([getattr(t, name) for t in loops])
        got = getattr(bt, name)
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, rtol=0, atol=BATCH_RTOL * np.abs(ref).max())
    np.testing.assert_array_equal(bt.y_ref, loops[0].y_ref)
