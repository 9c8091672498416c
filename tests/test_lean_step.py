"""The short MPC step (mpc.lean_step): the same inputs, plans and records as the full plan, built lazily.

Oracle: a second controller with the same settings driven through :meth:`MPC.plan` with arguments that
the short path does not take (lists), which runs the general per-step code; and a brute-force rollout
of the plant for the closed loop.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

import perfect_control as pc
from perfect_control.core.random_plants import random_plant
from perfect_control.errors import DimensionError, NonFiniteError, SolverError
from perfect_control.mpc.controller import MPC

#: The two paths compute q in a different order of sums: inputs agree to rounding of the QP's data over
#: its curvature, far below the package's accuracy 1e-7 (x max(1, |u|)).
PATH_TOL = 1e-9


def _plants():
    c, _ = pc.paper_example("C")
    yield "paper C, d = 3", c
    yield "paper C, d = 1", pc.Plant(c.A, c.B, c.C, 1)
    yield "random (6, 3, 2), d = 2", random_plant(np.random.default_rng(11), 6, 3, 2, delay=2)


@pytest.mark.parametrize("label, plant", list(_plants()))
@pytest.mark.parametrize("solver", ["auto", "osqp"])
def test_the_short_step_gives_the_inputs_and_plans_of_the_full_one(label, plant, solver):
    kw = dict(Q=1.0, R=1e-3, u_min=-0.05, u_max=0.05, solver=solver)
    short, full = MPC(plant, 8, **kw), MPC(plant, 8, **kw)
    assert short._lean is not None  # input bounds only: the short step applies
    rng = np.random.default_rng(3)
    x, hist = rng.standard_normal(plant.n), np.zeros((plant.delay - 1, plant.nu))
    u_prev = np.zeros(plant.nu)
    active = 0
    for k in range(15):
        y_ref = 0.1 * np.ones(plant.ny) if k % 2 else None
        u = short.control(x, hist, y_ref)
        plan = full.plan(
            x.tolist(),
            hist.tolist(),
            None if y_ref is None else y_ref.tolist(),
            u_prev=u_prev if plant.delay == 1 else None,
        )
        assert np.abs(u - plan.u[0]).max() <= PATH_TOL * max(1.0, np.abs(u).max()), k
        lazy = short.last_plan  # built now, from the step's data
        assert np.abs(lazy.u - plan.u).max() <= PATH_TOL
        assert np.abs(lazy.y - plan.y).max() <= PATH_TOL * max(1.0, np.abs(plan.y).max())
        assert lazy.cost == pytest.approx(plan.cost, rel=1e-9, abs=1e-12)
        assert lazy.record is short.last_record and short.last_record.success
        assert lazy.record.solver == plan.record.solver
        active += int(np.isclose(np.abs(u).max(), 0.05))
        u_prev = u
        x = plant.A @ x + plant.B @ (hist[-1] if plant.delay > 1 else u) + 0.3 * rng.standard_normal(plant.n)
        if plant.delay > 1:
            hist = np.vstack([u, hist[:-1]])
    assert active >= 3  # the bounds were met: the certificate's move onto the box was exercised


def test_the_short_step_is_only_taken_where_the_constraints_are_constant():
    plant, _ = pc.paper_example("C")
    assert MPC(plant, 5, u_min=-1, u_max=1)._lean is not None
    assert MPC(plant, 5, du_min=-0.1, du_max=0.1)._lean is None  # rows shift with u(k-1)
    assert MPC(plant, 5, y_min=-1, y_max=1, output_constraints="hard")._lean is None
    assert MPC(plant, 5, u_ref=np.ones(plant.nu) * 0.01)._lean is None


def test_bad_arguments_still_get_the_full_checks():
    plant, _ = pc.paper_example("C")
    mpc = MPC(plant, 5, u_min=-1, u_max=1)
    x = np.zeros(plant.n)
    x[0] = np.nan
    with pytest.raises(NonFiniteError):
        mpc.control(x, np.zeros((plant.delay - 1, plant.nu)))
    with pytest.raises(DimensionError):
        mpc.control(np.zeros(plant.n + 1), np.zeros((plant.delay - 1, plant.nu)))


def test_a_refused_short_step_keeps_the_last_good_plan_and_the_errors_record():
    plant, x0 = pc.paper_example("C")
    mpc = MPC(plant, 5, R=1e-3, u_min=-0.05, u_max=0.05)
    hist = np.zeros((plant.delay - 1, plant.nu))
    u0 = mpc.control(x0, hist)
    good = mpc.last_record
    failing = copy.deepcopy(mpc)
    record = pc.SolveRecord("daqp", "refused for the test", False, 1, 0.0, 0.0, 0.0, 0.0)

    def refuse(q, q_norm=None):
        raise SolverError("refused for the test", record)

    failing.solver.solve_linear_term = refuse
    with pytest.raises(SolverError, match="refused for the test"):
        failing.control(x0, hist)
    assert failing.last_record is record
    np.testing.assert_array_equal(failing.last_plan.u[0], u0)  # the last successful plan
    assert good.success and mpc.last_plan.record is good


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copy_taken_between_short_steps_carries_the_pending_plan(how):
    plant, x0 = pc.paper_example("C")
    mpc = MPC(plant, 6, R=1e-3, u_min=-0.05, u_max=0.05)
    hist = np.zeros((plant.delay - 1, plant.nu))
    mpc.control(x0, hist)
    clone = copy.deepcopy(mpc) if how == "deepcopy" else pickle.loads(pickle.dumps(mpc))
    np.testing.assert_array_equal(clone.last_plan.u, mpc.last_plan.u)
    assert clone.last_record.objective == mpc.last_record.objective


def test_the_closed_loop_of_the_short_step_is_the_plants_own():
    """simulate() with the short step against a brute-force rollout x(k+1) = A x(k) + B u(k-d+1)."""
    plant, x0 = pc.paper_example("C")
    mpc = MPC(plant, 10, R=1e-3, u_min=-0.05, u_max=0.05)
    traj = pc.simulate(plant, mpc, x0, 20)
    x, pending = x0.copy(), [np.zeros(plant.nu)] * (plant.delay - 1)
    for k in range(20):
        np.testing.assert_allclose(traj.x[k], x, atol=1e-12)
        pending.append(traj.u[k])
        x = plant.A @ x + plant.B @ pending.pop(0)


@pytest.mark.parametrize("with_reference", [False, True])
def test_the_numpy_products_of_large_maps_give_the_inputs_of_the_full_step(monkeypatch, with_reference):
    """Above COMPILED_MAX the short step takes numpy's products by blocks; forced here on a small plant."""
    from perfect_control.mpc import lean_step

    monkeypatch.setattr(lean_step, "COMPILED_MAX", 0)
    plant = random_plant(np.random.default_rng(11), 6, 3, 2, delay=2)
    kw = dict(Q=1.0, R=1e-3, R_delta=0.1, u_min=-0.05, u_max=0.05)  # R_delta: u(k-1)'s block is not zero
    short, full = MPC(plant, 8, **kw), MPC(plant, 8, **kw)
    assert short._lean is not None and short._lean._kernel is None and short._lean._use_prev
    rng = np.random.default_rng(4)
    x, hist = rng.standard_normal(plant.n), np.zeros((plant.delay - 1, plant.nu))
    y_ref = 0.2 * np.ones(plant.ny) if with_reference else None
    for k in range(10):
        u = short.control(x, hist, y_ref)
        plan = full.plan(x.tolist(), hist.tolist(), None if y_ref is None else y_ref.tolist())
        assert np.abs(u - plan.u[0]).max() <= PATH_TOL * max(1.0, np.abs(u).max()), k
        x = plant.A @ x + plant.B @ hist[-1] + 0.3 * rng.standard_normal(plant.n)
        hist = np.vstack([u, hist[:-1]])
