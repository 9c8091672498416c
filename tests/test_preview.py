"""Reference preview in closed loop: simulate hands a controller with a ``preview`` attribute y_ref(k+d .. k+d+P-1)."""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control import PerfectControl, paper_example, simulate
from perfect_control.core.random_plants import random_plant
from perfect_control.core.simulate import preview_length
from perfect_control.mpc.controller import MPC

STEP_AT, STEPS, N = 20, 40, 8


def _step_reference(ny: int) -> np.ndarray:
    r = np.zeros((STEPS + 1, ny))
    r[STEP_AT:] = 1.0
    return r


def _plant():
    return random_plant(np.random.default_rng(2), 3, 2, 2, delay=2, spectral_radius=0.8)


def test_inputs_move_before_a_step_known_in_advance():
    plant = _plant()
    r = _step_reference(plant.ny)
    with_preview = simulate(plant, MPC(plant, N, R=0.01), np.zeros(3), STEPS, y_ref=r)
    held = simulate(plant, MPC(plant, N, R=0.01), np.zeros(3), STEPS, y_ref=r, preview=False)
    first_seen = STEP_AT - plant.delay  # the step k at which y_ref(k+d) is the new value
    # Without preview nothing moves before the step reaches y_ref(k+d) (the loop starts at rest).
    assert np.abs(held.u[:first_seen]).max() == 0.0
    # With it the inputs move up to N-1 steps earlier ...
    early = np.abs(with_preview.u[:first_seen]).max(axis=1)
    assert early[first_seen - N + 1 :].min() > 1e-3 and np.abs(with_preview.u[: first_seen - N + 1]).max() == 0.0
    # ... and the tracking error after the step is smaller.
    err = lambda t: float(np.sum((t.y[plant.delay :] - t.y_ref[plant.delay :]) ** 2))  # noqa: E731
    assert err(with_preview) < 0.9 * err(held)


def test_the_loop_hands_the_preview_the_plan_would_be_given_by_hand():
    plant = _plant()
    r = _step_reference(plant.ny)
    traj = simulate(plant, MPC(plant, N, R=0.01), np.zeros(3), STEPS, y_ref=r)
    probe = MPC(plant, N, R=0.01)
    d = plant.delay
    for k in (10, 15, 30, 38):  # 38: the preview runs past the end of r, whose last row is held
        rows = [r[min(j, STEPS)] for j in range(k + d, k + d + N)]
        u_past = traj.u[k - d + 1 : k][::-1] if k >= d - 1 else None
        u = probe.plan(traj.x[k], u_past, np.array(rows)).u[0]
        assert np.abs(u - traj.u[k]).max() <= 1e-9


def test_a_callable_reference_is_evaluated_once_per_time():
    plant = _plant()
    calls: list[int] = []

    def ref(k):
        calls.append(k)
        return np.full(2, 1.0 if k >= STEP_AT else 0.0)

    simulate(plant, MPC(plant, N, R=0.01), np.zeros(3), STEPS, y_ref=ref)
    assert len(calls) == len(set(calls))
    assert max(calls) == STEPS - 1 + plant.delay + N - 1


@pytest.mark.parametrize("value, expected", [(5, 5), (0, 0), (True, 0), ("3", 0), (None, 0), (np.int64(2), 2)])
def test_preview_length_reads_only_a_positive_integer(value, expected):
    class C:
        preview = value

    assert preview_length(C()) == expected


def test_law_is_handed_the_vector_as_before():
    plant, _ = paper_example("A")
    law = PerfectControl(plant)
    assert preview_length(law) == 0
    r = np.ones((11, plant.ny))
    a = simulate(plant, law, np.zeros(plant.n), 10, y_ref=r)
    b = simulate(plant, law, np.zeros(plant.n), 10, y_ref=r, preview=False)
    assert np.array_equal(a.u, b.u)
