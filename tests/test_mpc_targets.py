"""Input targets of MPC: ``u_ref`` in the cost ``||u - u_ref||^2_R`` and the steady-state target of the reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from perfect_control import MPC, InvalidParameterError, Plant, simulate
from perfect_control.mpc.targets import as_input_target, steady_state_target

STEPS = 80


def _plant() -> Plant:
    """Stable, two inputs, two outputs, d = 2, a DC gain that is invertible (every constant output reachable)."""
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    B = np.array([[1.0, 0.0], [0.5, 1.0]])
    return Plant(A, B, np.eye(2), 2, name="targets")


def _offset(traj) -> float:
    return float(np.abs(traj.output_error[-10:]).mean())


def test_steady_state_target_removes_the_offset_that_r_leaves():
    plant, r = _plant(), np.array([1.0, -0.5])
    plain = simulate(plant, MPC(plant, 10, R=0.1, R_delta=0.0), np.zeros(2), STEPS, y_ref=r)
    target = simulate(plant, MPC(plant, 10, R=0.1, R_delta=0.0, target="steady-state"), np.zeros(2), STEPS, y_ref=r)
    assert _offset(plain) > 1e-3  # R > 0 without a target trades output error for input size
    assert _offset(target) < 1e-8
    x_s, u_s = steady_state_target(plant, r)
    assert np.allclose(plant.A @ x_s + plant.B @ u_s, x_s, atol=1e-12) and np.allclose(plant.C @ x_s, r, atol=1e-12)
    assert np.allclose(target.u[-1], u_s, atol=1e-6)


def test_given_u_ref_enters_the_cost_and_the_plan():
    plant, r = _plant(), np.array([1.0, -0.5])
    _, u_s = steady_state_target(plant, r)
    mpc = MPC(plant, 10, R=0.1, R_delta=0.0, u_ref=u_s)
    assert _offset(simulate(plant, mpc, np.zeros(2), STEPS, y_ref=r)) < 1e-8  # the same target, given
    plan = MPC(plant, 4, R=0.1, R_delta=0.0).plan(np.zeros(2), None, r, u_ref=u_s)
    assert np.allclose(plan.u_target, np.tile(u_s, (4, 1)))
    # the cost of the plan counts ||u - u_ref||_R: by hand from its inputs and outputs
    e = plan.y - plan.y_ref
    du = plan.u - u_s
    assert plan.cost == pytest.approx(float(np.sum(e * e) + 0.1 * np.sum(du * du)), rel=1e-9)
    assert MPC(plant, 3, u_ref=u_s).settings()["u_ref"] == np.tile(u_s, (3, 1)).tolist()


def test_target_outside_the_bounded_reachable_set_is_the_best_bounded_steady_state():
    plant, r = _plant(), np.array([5.0, -3.0])
    lo, hi = -0.3 * np.ones(2), 0.3 * np.ones(2)
    _, u_s = steady_state_target(plant, r, u_min=lo, u_max=hi)
    G = plant.C @ np.linalg.solve(np.eye(2) - plant.A, plant.B)
    ref = lsq_linear(G, r, bounds=(lo, hi)).x  # scipy's default method, an independent solve
    assert np.allclose(u_s, ref, atol=1e-8)
    assert np.all(u_s >= lo - 1e-12) and np.all(u_s <= hi + 1e-12)
    assert np.linalg.norm(G @ u_s - r) <= np.linalg.norm(G @ np.clip(np.linalg.solve(G, r), lo, hi) - r) + 1e-12
    mpc = MPC(plant, 10, R=0.1, R_delta=0.0, target="steady-state", u_min=lo, u_max=hi)
    traj = simulate(plant, mpc, np.zeros(2), STEPS, y_ref=r)
    assert np.all(np.abs(traj.u) <= 0.3 + 1e-7)


def test_bad_targets_are_refused():
    plant = _plant()
    with pytest.raises(InvalidParameterError):
        MPC(plant, 3, target="zero")
    with pytest.raises(InvalidParameterError):
        MPC(plant, 3, target="steady-state", u_ref=[0.0, 0.0])
    with pytest.raises(InvalidParameterError):
        as_input_target([1.0, 2.0, 3.0], 2, 4)
    assert as_input_target([[1.0, 2.0]], 2, 3).shape == (3, 2)
    integrator = Plant([[1.0]], [[1.0]], [[1.0]], 1)
    with pytest.raises(InvalidParameterError, match="pole at 1"):
        steady_state_target(integrator, [1.0], u_min=-1.0, u_max=1.0)
    x_s, u_s = steady_state_target(integrator, [2.0])
    assert np.allclose(x_s, [2.0]) and np.allclose(u_s, [0.0], atol=1e-12)


# --------------------------------------------------------------------------- callable u_ref
def test_callable_u_ref_is_the_preview_of_its_values():
    """A callable ``j -> u_ref(j)`` gives the same plans as the preview array of its values at k, ..., k+N-1,
    with k the number of control calls (the loop's time inside simulate)."""
    from perfect_control.core.examples import paper_example

    plant, x0 = paper_example("C")
    N, steps = 4, 6

    def u_ref(j):
        return 0.01 * np.array([1.0, -1.0, 0.5, 0.0]) * (1 + j)

    table = np.array([u_ref(j) for j in range(steps + N)])
    with_fn = MPC(plant, N, R=0.1, u_ref=u_ref)
    assert with_fn.settings()["u_ref"].startswith("callable")
    traj = simulate(plant, with_fn, x0, steps, y_ref=np.ones(plant.ny))
    assert with_fn.k == steps
    by_array = MPC(plant, N, R=0.1)
    for k in range(steps):  # the preview array of each step, passed per call
        xk, up = traj.x[k], np.vstack([np.zeros((plant.delay - 1, plant.nu)), traj.u])[k : k + plant.delay - 1][::-1]
        u = by_array.control(xk, up, np.ones(plant.ny), u_ref=table[k : k + N])
        np.testing.assert_allclose(traj.u[k], u, atol=1e-7)
    # k explicit in plan, and a callable per call
    plan = MPC(plant, N, R=0.1).plan(x0, None, None, u_ref=u_ref, k=3)
    np.testing.assert_allclose(plan.u_target, table[3 : 3 + N])
    with_fn.reset()
    assert with_fn.k == 0


def test_callable_u_ref_with_a_wrong_shape_is_refused():
    from perfect_control.core.examples import paper_example

    plant, _ = paper_example("C")
    with pytest.raises(InvalidParameterError, match=r"u_ref\(0\)"):
        MPC(plant, 3, R=0.1, u_ref=lambda j: np.zeros(2))
