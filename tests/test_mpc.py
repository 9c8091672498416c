"""The MPC controller in closed loop: bounds, soft and hard outputs, agreement, accuracy, plumbing.

Oracles: the other formulation (sparse vs condensed) with a second, exact
active-set solver (DAQP through qpsolvers, qpOASES through CasADi), and
brute-force rollouts of the plant through ``perfect_control.core.simulate``.
"""

from __future__ import annotations

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from perfect_control import (
    DimensionError,
    InfeasibleError,
    InvalidParameterError,
    Plant,
    SolverError,
    paper_example,
    simulate,
)
from perfect_control.mpc.controller import MPC, MPCPlan, choose_formulation
from perfect_control.mpc.problem import mpc_bounds, mpc_weights
from perfect_control.solvers import available_solvers, primal_tolerance

#: Tolerances of these tests, with the reason for each.
TOL = {
    # The adapters accept a constraint violation of this much relative to max(1, |Az|); |Az| <= 1 here.
    "bound": primal_tolerance("osqp").value,
    # The requirement for closed-loop agreement between formulations and solvers.
    "agreement": 1e-6,
    # The requirement for the package defaults against an exact active-set solution.
    "exact": 1e-6,
    # Prediction of the plan against a rollout of the plant: a few dozen products of O(1) numbers.
    "rollout": 1e-10,
}

#: The issue's accuracy example: paper example C, N = 20, cost ||y||^2 + 1e-3 ||u||^2, |u| <= 0.05.
ACCURACY_CASE = dict(horizon=20, Q=1.0, R=1e-3, R_delta=0.0, u_min=-0.05, u_max=0.05)
STEPS = 40


def disturbance(plant: Plant, steps: int = STEPS, scale: float = 5.0, seed: int = 4) -> np.ndarray:
    """A seeded state disturbance large enough that |u| <= 0.05 binds in about a third of the steps."""
    return np.random.default_rng(seed).normal(scale=scale, size=(steps, plant.n))


class Recorder:
    """Wraps a controller and keeps the states, histories and plans it was asked for."""

    def __init__(self, mpc: MPC) -> None:
        self.mpc = mpc
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []
        self.plans: list[MPCPlan] = []

    def control(self, x, u_past, y_ref):
        self.calls.append((np.array(x), np.array(u_past)))
        u = self.mpc.control(x, u_past, y_ref)
        self.plans.append(self.mpc.last_plan)
        return u


def active_share(u: np.ndarray, lo: float, hi: float) -> float:
    return float(np.mean(np.isclose(u, lo, atol=1e-9).any(axis=1) | np.isclose(u, hi, atol=1e-9).any(axis=1)))


def rates(traj) -> np.ndarray:
    prev = traj.u_history[0] if traj.u_history.shape[0] else np.zeros(traj.u.shape[1])
    return np.diff(np.vstack([prev, traj.u]), axis=0)


# --------------------------------------------------------------------------- bounds in closed loop
@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
@pytest.mark.parametrize("name", ["A", "C"])
def test_input_and_rate_bounds_hold_in_closed_loop(name, formulation):
    """|u| <= u_max and |du| <= du_max at every step (d = 1: the rate from the remembered input)."""
    plant, x0 = paper_example(name)
    u_max, du_max = (0.8, 0.3) if name == "A" else (0.05, 0.02)
    mpc = MPC(
        plant,
        8,
        Q=1,
        R=1e-3,
        R_delta=1e-3,
        u_min=-u_max,
        u_max=u_max,
        du_min=-du_max,
        du_max=du_max,
        formulation=formulation,
    )
    traj = simulate(plant, mpc, x0, STEPS, disturbance=disturbance(plant, scale=2.0 if name == "A" else 5.0))
    tol = TOL["bound"]
    assert np.abs(traj.u).max() <= u_max + tol
    assert np.abs(rates(traj)).max() <= du_max + tol
    # the test can fail: both bounds are reached
    assert np.isclose(np.abs(traj.u), u_max, atol=1e-7).any()
    assert np.isclose(np.abs(rates(traj)), du_max, atol=1e-7).any()


def test_rate_bound_for_delay_one_uses_the_remembered_or_given_input():
    plant, x0 = paper_example("A")  # d = 1
    mpc = MPC(plant, 4, R_delta=0.0, R=1e-3, du_min=-0.1, du_max=0.1)
    u0 = mpc.control(x0)
    assert np.abs(u0).max() <= 0.1 + TOL["bound"]  # from the initial memory u(-1) = 0
    p = mpc.plan(x0)  # plan uses the remembered u0 and does not change it
    assert np.abs(p.u[0] - u0).max() <= 0.1 + TOL["bound"] and np.array_equal(p.u_prev, u0)
    given = np.array([1.0, -1.0, 0.5])
    p = mpc.plan(x0, u_prev=given)
    assert np.array_equal(p.u_prev, given) and np.abs(p.u[0] - given).max() <= 0.1 + TOL["bound"]
    mpc.reset()
    assert not mpc.plan(x0).u_prev.any()
    plant_c, xc = paper_example("C")
    with pytest.raises(InvalidParameterError, match="u_past\\[0\\]"):
        MPC(plant_c, 3).plan(xc, u_prev=np.zeros(4))


def test_rate_bound_for_delay_three_starts_from_u_past0():
    plant, x0 = paper_example("C")
    u_hist = np.array([[0.3, -0.3, 0.2, 0.0], [0.0, 0.0, 0.0, 0.0]])
    mpc = MPC(plant, 5, R=1e-3, du_min=-0.01, du_max=0.01)
    traj = simulate(plant, mpc, x0, 10, u_history=u_hist)
    assert np.abs(traj.u[0] - u_hist[0]).max() <= 0.01 + TOL["bound"]
    assert np.abs(rates(traj)).max() <= 0.01 + TOL["bound"]


# --------------------------------------------------------------------------- output bounds
OUTPUT_CASE = dict(horizon=10, Q=1, R=1e-3, R_delta=0.0, u_min=-0.05, u_max=0.05, y_min=-0.05, y_max=0.05)


def test_soft_output_bounds_keep_the_loop_running_and_report_the_violation():
    """From 20 x0 the outputs cannot reach the band at once: the slacks give way, the loop goes on."""
    plant, x0 = paper_example("C")
    rec = Recorder(MPC(plant, **OUTPUT_CASE))
    traj = simulate(plant, rec, 20 * x0, 25)
    violations = np.array([p.output_violation for p in rec.plans])
    assert violations[0] > 0.1  # reported in the plan
    assert np.abs(traj.y[plant.delay : plant.delay + 3]).max() > 0.05  # and real in closed loop
    # once the band is reachable the soft bounds hold as hard ones (exact penalty)
    late = np.flatnonzero(violations == 0.0)
    assert late.size > 10
    assert np.abs(traj.y[late[0] + plant.delay :]).max() <= 0.05 + 1e-7
    assert rec.plans[0].violation.shape == (10, 3)


def test_last_record_is_the_record_of_the_last_solve_failed_ones_included():
    """As OneStepQP.last_record: the agreement report reads solver, status and iterations from it."""
    plant, x0 = paper_example("C")
    mpc = MPC(plant, **OUTPUT_CASE, output_constraints="hard")
    assert mpc.last_record is None
    mpc.control(0.01 * x0)
    good = mpc.last_plan
    # solver="auto" (the default) gives this small condensed QP to DAQP; the record names it
    assert mpc.last_record is good.record and mpc.last_record.success and mpc.last_record.solver == "daqp"
    with pytest.raises(InfeasibleError) as info:
        mpc.control(20 * x0)
    assert mpc.last_record is info.value.record and not mpc.last_record.success
    assert mpc.last_plan is good  # the plan of the last solve that succeeded
    mpc.reset()
    assert mpc.last_record is None and mpc.last_plan is None


@pytest.mark.parametrize("solver", ["osqp", "casadi:qpoases", "qpsolvers:clarabel"])
def test_infeasible_hard_output_bounds_raise_infeasible_error_with_status(solver):
    if solver not in available_solvers():
        pytest.skip(f"{solver} is not installed")
    plant, x0 = paper_example("C")
    for formulation in ("condensed", "sparse"):
        mpc = MPC(plant, **OUTPUT_CASE, output_constraints="hard", formulation=formulation, solver=solver)
        with pytest.raises(InfeasibleError) as info:
            mpc.control(20 * x0)
        err = info.value
        assert isinstance(err, SolverError)
        assert "infeasib" in err.status.lower() and err.record is not None and not err.record.success
        assert "soft" in str(err)
    # the same bounds are feasible from a small state, and met
    mpc = MPC(plant, **OUTPUT_CASE, output_constraints="hard")
    traj = simulate(plant, mpc, 0.01 * x0, 10)
    assert np.abs(traj.y[plant.delay :]).max() <= 0.05 + TOL["bound"]


def test_infeasible_input_rate_combination_raises():
    """|u| <= 0.1 but every rate >= 0.2 from u(k-1) = 0: no input sequence exists."""
    plant, x0 = paper_example("C")
    mpc = MPC(plant, 3, u_min=-0.1, u_max=0.1, du_min=0.2, du_max=0.3)
    with pytest.raises(InfeasibleError, match="rate bounds"):
        mpc.control(x0)


# --------------------------------------------------------------------------- agreement
def _run(plant, x0, dist, **kw):
    mpc = MPC(plant, **kw)
    return simulate(plant, mpc, x0, STEPS, disturbance=dist), mpc


@pytest.mark.parametrize(
    "extra",
    [
        {},
        dict(R_delta=0.05, du_min=-0.03, du_max=0.03, y_min=-0.3, y_max=0.3),  # all constraint kinds, soft outputs
    ],
    ids=["input-bounds", "rate-and-soft-output-bounds"],
)
def test_constrained_closed_loop_agrees_across_formulations_and_solvers(extra):
    """Example C with active input bounds, a whole run: the default (OSQP, auto formulation) against
    the condensed QP by DAQP and the sparse QP by qpOASES, and the other formulation by OSQP."""
    plant, x0 = paper_example("C")
    dist = disturbance(plant)
    case = {**ACCURACY_CASE, **extra}
    ref, default = _run(plant, x0, dist, **case)
    binding = active_share(ref.u, -0.05, 0.05)
    if "du_max" in case:
        binding = max(binding, active_share(rates(ref), -0.03, 0.03))
    assert binding >= 0.2, "the bounds must be active in a good share of steps"
    other = "condensed" if default.formulation == "sparse" else "sparse"
    runs = {
        (other, "osqp"): dict(formulation=other),
        ("condensed", "qpsolvers:daqp"): dict(formulation="condensed", solver="qpsolvers:daqp"),
    }
    if "casadi:qpoases" in available_solvers():
        runs[("sparse", "casadi:qpoases")] = dict(formulation="sparse", solver="casadi:qpoases")
    for key, kw in runs.items():
        traj, _ = _run(plant, x0, dist, **case, **kw)
        du, dy = np.abs(traj.u - ref.u).max(), np.abs(traj.y - ref.y).max()
        assert du <= TOL["agreement"] and dy <= TOL["agreement"], (key, du, dy)


def test_package_defaults_are_exact_where_osqp_stock_defaults_are_not():
    """The issue's example: OSQP at its stock settings is off by ~3e-2 with |u| <= 0.05; the package's
    defaults (both formulations) agree with DAQP's exact active-set solution to 1e-6 at every step."""
    plant, x0 = paper_example("C")
    oracle = Recorder(MPC(plant, **ACCURACY_CASE, formulation="condensed", solver="qpsolvers:daqp"))
    simulate(plant, oracle, x0, STEPS, disturbance=disturbance(plant))
    exact = np.array([p.u for p in oracle.plans])
    assert np.mean([np.isclose(np.abs(U), 0.05, atol=1e-9).any() for U in exact]) >= 0.2
    for formulation in ("condensed", "sparse"):
        mpc = MPC(plant, **ACCURACY_CASE, formulation=formulation)
        qp = mpc.qp
        stock = osqp.OSQP()  # OSQP's own defaults (eps 1e-3, no polishing), on the very same QP
        stock.setup(
            sp.triu(qp.problem.P, format="csc"), qp.problem.q, qp.problem.A, qp.problem.l, qp.problem.u, verbose=False
        )
        err_pkg = err_stock = 0.0
        for (x, u_past), U in zip(oracle.calls, exact):
            err_pkg = max(err_pkg, np.abs(mpc.plan(x, u_past).u - U).max())
            q, lo, hi = qp.vectors(qp.theta(x, u_past, np.zeros((20, 3)), u_past[0]))
            stock.update(q=q, l=lo, u=hi)
            err_stock = max(err_stock, np.abs(qp.inputs(stock.solve(raise_error=False).x) - U).max())
        assert err_pkg <= TOL["exact"], (formulation, err_pkg)
        assert err_stock > 1e-2, (formulation, err_stock)  # so this test could fail on accuracy


# --------------------------------------------------------------------------- the plan
def test_plan_predicts_what_the_plant_does_and_reports_its_cost():
    plant, x0 = paper_example("C")
    u_past = np.array([[0.02, -0.01, 0.0, 0.01], [0.01, 0.0, -0.02, 0.0]])
    preview = np.linspace(0.0, 0.1, 6)[:, None] * np.ones(3)
    mpc = MPC(plant, 6, Q=[1, 2, 3], R=1e-2, R_delta=0.1, u_min=-0.1, u_max=0.1)
    p = mpc.plan(x0, u_past, preview)
    assert p.u.shape == (6, 4) and p.y.shape == (6, 3) and p.horizon == 6
    assert p.record.success and p.formulation == mpc.formulation
    # open-loop rollout of the planned inputs: y(k+d+i) = plan.y[i]
    inputs = list(p.u) + [np.zeros(4)] * (plant.delay - 1)

    class Play:
        k = 0

        def control(self, x, up, r):
            Play.k += 1
            return inputs[Play.k - 1]

    traj = simulate(plant, Play(), x0, 6 + plant.delay - 1, u_history=u_past)
    assert np.abs(traj.y[plant.delay : plant.delay + 6] - p.y).max() <= TOL["rollout"]
    du = np.diff(np.vstack([u_past[0], p.u]), axis=0)
    e = p.y - preview
    J = np.sum(e**2 * [1, 2, 3]) + 1e-2 * np.sum(p.u**2) + 0.1 * np.sum(du**2)
    assert np.isclose(p.cost, J, rtol=1e-12)
    assert p.output_violation == 0.0
    with pytest.raises(AttributeError):
        p.u = None  # frozen


def test_reference_vector_is_held_and_a_short_preview_holds_its_last_row():
    plant, x0 = paper_example("B")
    mpc = MPC(plant, 4, R=1e-3)
    r = np.array([0.1, -0.2, 0.3])
    assert np.array_equal(mpc.plan(x0, None, r).y_ref, np.tile(r, (4, 1)))
    short = np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]])
    assert np.array_equal(mpc.plan(x0, None, short).y_ref[1:], np.tile([0.1, 0.1, 0.1], (3, 1)))
    long = np.arange(30.0).reshape(10, 3)
    assert np.array_equal(mpc.plan(x0, None, long).y_ref, long[:4])
    assert np.array_equal(mpc.plan(x0, None, r.reshape(3, 1)).y_ref, np.tile(r, (4, 1)))
    for bad in ([1.0, 2.0], np.zeros((4, 2)), np.zeros((0, 3)), np.zeros((2, 3, 1))):
        with pytest.raises(DimensionError, match="y_ref"):
            mpc.plan(x0, None, bad)


def test_tracks_a_reachable_reference():
    """A plant with rank CB = ny: a constant reference is reached; offset-free for R = 0."""
    plant = Plant([[0.9, 0.1], [0.0, 0.8]], [[1.0, 0.0], [0.0, 1.0]], np.eye(2), delay=2)
    mpc = MPC(plant, 10, R=0.0, R_delta=0.01)
    traj = simulate(plant, mpc, [0.0, 0.0], 60, y_ref=[1.0, -0.5])
    assert np.abs(traj.y[-1] - [1.0, -0.5]).max() <= 1e-6


# --------------------------------------------------------------------------- construction
def test_singular_input_hessian_is_refused():
    plant, _ = paper_example("C")  # rank CB = 2 < nu = 4
    with pytest.raises(InvalidParameterError, match="not strictly convex"):
        MPC(plant, 1, R=0.0, R_delta=0.0)
    MPC(plant, 1, R=0.0, R_delta=1e-6)  # any positive rate weight makes it unique


@pytest.mark.parametrize(
    "kwargs, text",
    [
        (dict(horizon=0), "horizon"),
        (dict(horizon=2.0), "horizon"),
        (dict(horizon=3, formulation="dense"), "formulation"),
        (dict(horizon=3, solver="nosuch"), "unknown solver"),
        (dict(horizon=3, u_min=1, u_max=0), "must not exceed"),
        (dict(horizon=3, Q=-1), "Q"),
    ],
)
def test_bad_construction_is_refused(kwargs, text):
    plant, _ = paper_example("C")
    with pytest.raises(InvalidParameterError, match=text):
        MPC(plant, **kwargs)


def test_auto_rule_prefers_fewer_nonzeros():
    plant, _ = paper_example("C")
    w, b = mpc_weights(plant, R=1e-3), mpc_bounds(plant, u_min=-1, u_max=1)
    assert choose_formulation(plant, 1, w, b)[0] == "condensed"
    assert choose_formulation(plant, 20, w, b)[0] == "sparse"
    big = Plant(0.5 * np.eye(12), np.ones((12, 2)), np.ones((1, 12)))  # many states, few inputs
    assert choose_formulation(big, 10, mpc_weights(big), mpc_bounds(big))[0] == "condensed"
    assert MPC(plant, 20, R=1e-3, solver="osqp").formulation == "sparse"  # the OSQP model's choice


def test_solver_is_set_up_once_and_only_vectors_are_updated(monkeypatch):
    """One make_solver per QP at construction (one OSQP setup each), then only solve(q=, l=, u=)."""
    import perfect_control.solvers as solvers

    made, solves, setups = [], [], []
    real_make, real_setup = solvers.make_solver, osqp.OSQP.setup

    def spy_make(name, problem, options=None, verbose=False):
        solver = real_make(name, problem, options, verbose)
        made.append(solver)
        real_solve = solver.solve

        def spy_solve(*args, **kwargs):
            solves.append((args, sorted(kwargs)))
            return real_solve(*args, **kwargs)

        solver.solve = spy_solve
        return solver

    def spy_setup(self, *a, **k):
        setups.append(k.get("warm_starting"))
        return real_setup(self, *a, **k)

    monkeypatch.setattr(solvers, "make_solver", spy_make)
    monkeypatch.setattr(osqp.OSQP, "setup", spy_setup)
    plant, x0 = paper_example("C")
    mpc = MPC(plant, 10, R=1e-3, u_min=-0.05, u_max=0.05, solver="osqp")
    simulate(plant, mpc, x0, 12)
    assert len(made) == 1 and setups == [True]  # set up once, warm started
    # input bounds only: l and u never change, and the short step (mpc.lean_step) passes q alone
    assert len(solves) == 12 and all(kw == ["q"] and not a for a, kw in solves)
    # prioritised soft output bounds: two QPs, each set up once; one solve a step while the hard
    # problem is feasible (soft_stages="auto"), two with soft_stages="always"
    for stages, per_step in (("auto", 1), ("always", 2)):
        made.clear(), solves.clear(), setups.clear()
        soft = MPC(plant, 10, R=1e-3, u_min=-0.05, u_max=0.05, y_min=-1, y_max=1, soft_stages=stages, solver="osqp")
        simulate(plant, soft, x0, 12)
        assert len(made) == 2 and len(setups) == 2 and len(solves) == 12 * per_step


def test_solvers_print_nothing(capfd):
    plant, x0 = paper_example("C")
    solvers = [s for s in ("osqp", "qpsolvers:daqp", "casadi:qpoases", "casadi:osqp") if s in available_solvers()]
    for solver in solvers:
        for formulation in ("condensed", "sparse"):
            mpc = MPC(
                plant, 5, R=1e-3, u_min=-0.05, u_max=0.05, y_min=-1, y_max=1, formulation=formulation, solver=solver
            )
            simulate(plant, mpc, x0, 4)
            hard = MPC(plant, **OUTPUT_CASE, output_constraints="hard", formulation=formulation, solver=solver)
            with pytest.raises(SolverError):
                hard.control(20 * x0)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
