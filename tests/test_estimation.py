"""Offset-free output feedback: the Kalman observer with a disturbance model, and simulate's disturbances and noise.

Oracles: the Riccati recursion iterated to convergence in numpy (for the
steady-state gain); the true disturbance (for the estimate); the state-feedback
controllers, which keep an offset, against the same controllers behind the
observer, which do not.
"""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control import DimensionError, InvalidParameterError, InvalidTypeError, PerfectControl, Plant, simulate
from perfect_control.core.estimation import KalmanObserver, OutputFeedback, augmented_plant
from perfect_control.core.random_plants import random_plant
from perfect_control.mpc.controller import MPC

TOL = {
    # The requirement for offset-free tracking; measured 5e-15 after 200 steps (slowest pole 0.85).
    "offset": 1e-8,
    # Riccati recursion against scipy's DARE: both converge to rounding on O(1) data.
    "riccati": 1e-9,
}
STEPS = 200
R_TARGET = np.array([1.0, -0.5])
DISTURBANCES = {
    "input": {"input_disturbance": np.array([0.3, -0.2])},
    "output": {"output_disturbance": np.array([0.2, 0.1])},
}


def _plant() -> Plant:
    return random_plant(np.random.default_rng(2), 3, 2, 2, delay=2, spectral_radius=0.8)


def _steady_offset(traj) -> float:
    return float(np.abs(traj.y[-10:] - R_TARGET).max())


@pytest.mark.parametrize("where", sorted(DISTURBANCES))
def test_state_feedback_keeps_an_offset_under_a_constant_unmeasured_disturbance(where):
    plant = _plant()
    for ctrl in (MPC(plant, 10), PerfectControl(plant)):
        traj = simulate(plant, ctrl, np.zeros(3), STEPS, y_ref=R_TARGET, **DISTURBANCES[where])
        assert _steady_offset(traj) > 0.05


@pytest.mark.parametrize("where", sorted(DISTURBANCES))
@pytest.mark.parametrize("model", ["output", "input"])
@pytest.mark.parametrize("kind", ["mpc", "law"])
def test_observer_removes_the_offset(where, model, kind):
    plant = _plant()
    obs = KalmanObserver(plant, model)
    ctrl = MPC(obs.augmented, 10) if kind == "mpc" else PerfectControl(obs.augmented)
    traj = simulate(plant, OutputFeedback(ctrl, obs), np.zeros(3), STEPS, y_ref=R_TARGET, **DISTURBANCES[where])
    assert _steady_offset(traj) <= TOL["offset"]


def test_the_input_model_estimates_the_input_disturbance():
    plant = _plant()
    obs = KalmanObserver(plant, "input")
    p = DISTURBANCES["input"]["input_disturbance"]
    loop = OutputFeedback(PerfectControl(obs.augmented), obs)
    simulate(plant, loop, np.zeros(3), STEPS, y_ref=R_TARGET, input_disturbance=p)
    assert np.abs(loop.estimate[3:] - p).max() <= 1e-8


def test_the_gain_is_the_limit_of_the_riccati_recursion():
    plant = _plant()
    obs = KalmanObserver(plant, "output", process_noise=0.01, disturbance_noise=0.5, measurement_noise=0.2)
    aug = obs.augmented
    W = np.diag([0.01] * 3 + [0.5] * 2)
    Rv = 0.2 * np.eye(2)
    P = np.eye(aug.n)
    for _ in range(5000):  # prior covariance: P+ = A (P - P C'(C P C' + R)^-1 C P) A' + W
        S = aug.C @ P @ aug.C.T + Rv
        P = aug.A @ (P - P @ aug.C.T @ np.linalg.solve(S, aug.C @ P)) @ aug.A.T + W
    L = P @ aug.C.T @ np.linalg.inv(aug.C @ P @ aug.C.T + Rv)
    assert np.abs(obs.covariance - P).max() <= TOL["riccati"]
    assert np.abs(obs.gain - L).max() <= TOL["riccati"]
    assert np.abs(obs.error_poles).max() < 1.0


def test_augmented_plants_have_the_disturbance_where_the_model_says():
    plant = _plant()
    out, inp = augmented_plant(plant, "output"), augmented_plant(plant, "input")
    x, p = np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.7])
    assert np.allclose(out.C @ np.r_[x, p], plant.C @ x + p) and np.allclose(out.A @ np.r_[x, p], np.r_[plant.A @ x, p])
    assert np.allclose(inp.A @ np.r_[x, p], np.r_[plant.A @ x + plant.B @ p, p])
    assert out.delay == inp.delay == plant.delay


def test_measurement_noise_is_seeded_and_has_the_given_size():
    plant = _plant()
    obs = KalmanObserver(plant)
    run = lambda seed: simulate(  # noqa: E731
        plant,
        OutputFeedback(MPC(obs.augmented, 5), obs),
        np.zeros(3),
        400,
        y_ref=R_TARGET,
        measurement_noise=0.05,
        seed=seed,
    )
    obs.reset()
    a = run(7)
    obs.reset()
    b = run(7)
    obs.reset()
    c = run(8)
    assert np.array_equal(a.y_measured, b.y_measured) and np.array_equal(a.u, b.u)
    assert not np.array_equal(a.y_measured, c.y_measured)
    v = a.y_measured - a.y
    assert 0.045 < v.std() < 0.055  # 802 draws: the sample std is within 10 % of 0.05 with margin
    assert a.y_measured.shape == a.y.shape


def test_without_extras_the_fast_loop_and_the_disturbed_loop_agree():
    plant = _plant()
    p0 = simulate(plant, PerfectControl(plant), np.ones(3), 30, y_ref=R_TARGET)
    p1 = simulate(plant, PerfectControl(plant), np.ones(3), 30, y_ref=R_TARGET, input_disturbance=np.zeros(2))
    assert np.array_equal(p0.u, p1.u) and np.array_equal(p0.x, p1.x)
    assert np.abs(p0.y - p1.y).max() <= 1e-14  # C x row by row against the matrix product: rounding


def test_output_disturbance_is_in_the_recorded_output():
    plant = _plant()
    py = np.array([0.2, 0.1])
    t = simulate(plant, PerfectControl(plant), np.zeros(3), 5, output_disturbance=py)
    assert np.allclose(t.y, t.x @ plant.C.T + py)


@pytest.mark.parametrize(
    "call, error, text",
    [
        (lambda p: KalmanObserver(p, "state"), InvalidParameterError, "disturbance"),
        (lambda p: KalmanObserver(p, measurement_noise=np.diag([1, 0])), InvalidParameterError, "measurement_noise"),
        (lambda p: OutputFeedback(PerfectControl(p), KalmanObserver(p)), InvalidParameterError, "augmented"),
        (lambda p: OutputFeedback(PerfectControl(p), "kalman"), InvalidTypeError, "observer"),
        (
            lambda p: simulate(p, PerfectControl(p), np.zeros(3), 5, input_disturbance=np.zeros((4, 2))),
            DimensionError,
            "input_disturbance",
        ),
    ],
)
def test_bad_input_is_refused_naming_the_argument(call, error, text):
    with pytest.raises(error, match=text):
        call(_plant())


def test_an_integrator_cannot_be_told_apart_from_an_output_disturbance():
    plant = Plant(np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]), 1)
    with pytest.raises(InvalidParameterError, match="pole at 1"):
        KalmanObserver(plant, "output")
    KalmanObserver(plant, "input")  # an input disturbance is observable through the integrator
