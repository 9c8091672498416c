"""MPC and the paper's law: the N = 1 Tikhonov limit with its bound, the exact minimum-norm limit,
and longer horizons in closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control import PerfectControl, paper_example, simulate
from perfect_control.mpc.relations import (
    closed_loop_cost,
    compare_horizons,
    minimum_norm_limit,
    settling_step,
    tikhonov_bound,
    tikhonov_input,
    tikhonov_mpc,
)

#: Tolerances of these tests, with the reason for each.
TOL = {
    # The MPC QP (OSQP, package defaults) against the closed-form Tikhonov input: measured <= 1e-10 for
    # eps >= 1e-6 (the adapter's tolerances are 1e-10 and its answer is refined on the KKT system).
    "tikhonov_qp": 1e-8,
    # The minimum-norm one-step QP against the law: the exact formulation's tolerance.
    "min_norm": 1e-7,
}

EPSILONS = [1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6]


def law_states(plant, x0, y_ref, steps=6):
    """States, histories and references along the law's own closed loop (the data the limit is taken at)."""
    traj = simulate(plant, PerfectControl(plant), x0, steps, y_ref=y_ref)
    d = plant.delay
    inputs = np.vstack([np.zeros((d - 1, plant.nu)), traj.u])
    return [(traj.x[k], inputs[k : k + d - 1][::-1], y_ref) for k in range(steps)]


@pytest.mark.parametrize("name", ["A", "B", "C"])
@pytest.mark.parametrize("y_ref", [None, "nonzero"])
def test_one_step_mpc_tends_to_the_law_within_the_tikhonov_bound(name, y_ref):
    """N = 1, Q = I, R = eps I: ||u_mpc - u_law|| <= eps ||r|| / sigma_r^3, and the error is linear in eps."""
    plant, x0 = paper_example(name)
    ref = None if y_ref is None else np.linspace(-0.5, 0.5, plant.ny)
    law = PerfectControl(plant)
    states = law_states(plant, x0, ref)
    errors = []
    for eps in EPSILONS:
        mpc = tikhonov_mpc(plant, eps)
        worst = 0.0
        for x, u_past, r in states:
            u = mpc.control(x, u_past, r)
            assert np.linalg.norm(u - tikhonov_input(plant, eps, x, u_past, r)) <= TOL["tikhonov_qp"]
            err = np.linalg.norm(u - law.control(x, u_past, r))
            assert err <= tikhonov_bound(plant, eps, x, u_past, r) + TOL["tikhonov_qp"], (eps, err)
            worst = max(worst, err)
        errors.append(worst)
    errors = np.array(errors)
    # linear in eps where the bound is far above solver accuracy: each decade of eps, a decade of error
    ratios = errors[3:] / errors[2:-1]  # eps = 1e-3 ... 1e-6, where eps << sigma_r^2 on all three examples
    assert np.all((ratios > 0.08) & (ratios < 0.12)), ratios
    # and the bound is not vacuous: the worst error is a sizeable share of it (measured 0.2 to 0.4)
    bound = max(tikhonov_bound(plant, EPSILONS[2], x, u_past, r) for x, u_past, r in states)
    assert errors[2] >= 0.05 * bound, errors[2] / bound


def test_tikhonov_closed_form_matches_normal_equations():
    plant, x0 = paper_example("C")
    M, eps = plant.CB, 1e-3
    r = -plant.free_response(x0)
    assert np.allclose(tikhonov_input(plant, eps, x0), np.linalg.solve(M.T @ M + eps * np.eye(4), M.T @ r), atol=1e-12)


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_minimum_norm_tie_break_gives_the_law_exactly(name):
    """R = 0 with the minimum-norm tie-break (the one-step min-norm QP): the law over a closed loop."""
    plant, x0 = paper_example(name)
    y_ref = np.linspace(0.2, -0.3, plant.ny)
    law = simulate(plant, PerfectControl(plant), x0, 10, y_ref=y_ref)
    qp = simulate(plant, minimum_norm_limit(plant), x0, 10, y_ref=y_ref)
    assert np.abs(qp.u - law.u).max() <= TOL["min_norm"]
    # the Tikhonov MPC approaches the same input from the regularised side
    mpc = tikhonov_mpc(plant, 1e-6)
    x, u_past, r = law_states(plant, x0, y_ref, 1)[0]
    u_exact = minimum_norm_limit(plant).control(x, u_past, r)
    gap = np.linalg.norm(mpc.control(x, u_past, r) - u_exact)
    assert gap <= tikhonov_bound(plant, 1e-6, x, u_past, r) + TOL["min_norm"]


def test_longer_horizon_trades_deadbeat_for_lower_energy():
    """Example C, y_ref = 0, R = 1: the law is deadbeat at d; MPC spends less input energy and has a
    lower closed-loop cost J, paying with a small output error after d."""
    plant, x0 = paper_example("C")
    study = compare_horizons(plant, x0, [1, 5, 20], 20, Q=1.0, R=1.0, R_delta=0.0)
    law, mpc20 = study.row("law"), study.row("MPC N=20")
    assert law.settling_step == plant.delay and law.output_cost <= 1e-20
    assert mpc20.energy < 0.7 * law.energy
    assert mpc20.cost < law.cost
    assert mpc20.output_cost > law.output_cost
    assert mpc20.max_abs_u < law.max_abs_u
    text = study.format()
    assert "MPC N=20" in text and "law" in text and len(study.rows) == 4


def test_horizon_matters_on_a_slow_plant():
    """A seeded slow random plant (spectral radius 0.97): J and the settling step fall with N; the law's
    inputs diverge (its inverse is internally unstable), MPC's stay bounded."""
    from perfect_control.core.random_plants import random_plant

    rng = np.random.default_rng(1)
    plant = random_plant(rng, 4, 2, 2, delay=2, spectral_radius=0.97)
    study = compare_horizons(plant, rng.normal(size=4), [1, 5, 20], 60, R=0.1)
    J = [study.row(f"MPC N={N}").cost for N in (1, 5, 20)]
    assert J[2] <= J[1] <= J[0]
    assert study.row("MPC N=20").settling_step < study.row("MPC N=1").settling_step
    assert study.row("law").max_abs_u > 100 * study.row("MPC N=20").max_abs_u


def test_closed_loop_cost_and_settling_step():
    plant, x0 = paper_example("B")
    traj = simulate(plant, PerfectControl(plant), x0, 8)
    c = closed_loop_cost(traj, plant, Q=2.0, R=0.5, R_delta=0.25)
    du = np.diff(np.vstack([traj.u_history[0], traj.u]), axis=0)
    assert np.isclose(c["output"], 2 * np.sum(traj.y**2))
    assert np.isclose(c["input"], 0.5 * np.sum(traj.u**2)) and np.isclose(c["rate"], 0.25 * np.sum(du**2))
    assert np.isclose(c["total"], c["output"] + c["input"] + c["rate"])
    assert settling_step(traj.y) == plant.delay
    assert settling_step(np.ones((5, 2))) == 0
