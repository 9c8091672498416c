"""Copies and pickles of every controller and result: the copy behaves as the original (issue #18).

Every controller and result type goes through ``pickle``, ``cloudpickle``, ``copy.deepcopy`` and
``copy.copy``, fresh and after a few steps, on the paper's plants and a seeded random family; then copy
and original answer the same seeded random states. The law must agree to the last bit. A QP or MPC
copy must agree to the last bit too wherever its solvers say they continue exactly
(``solver.restored == ""``); where a solver restarted (OSQP's ADMM state cannot be carried), the status
of the copy's first record says so and the inputs agree within the solver's stated accuracy
(:func:`perfect_control.solvers.expected_accuracy`, a table entry with its reason).
"""

from __future__ import annotations

import copy
import pickle
from dataclasses import fields

import cloudpickle
import numpy as np
import pytest

from perfect_control import MPC, OneStepQP, PerfectControl, available_solvers, paper_example, simulate
from perfect_control.core.random_plants import random_plant, rank_deficient_plant
from perfect_control.errors import InfeasibleError, SolverError
from perfect_control.solvers import expected_accuracy
from perfect_control.solvers.contract import SolveRecord

MODES = {
    "pickle": lambda obj: pickle.loads(pickle.dumps(obj)),
    "cloudpickle": lambda obj: cloudpickle.loads(cloudpickle.dumps(obj)),
    "deepcopy": copy.deepcopy,
    "copy": copy.copy,
}

#: Steps taken before copying in the "after steps" phase, and seeded states compared afterwards.
STEPS_BEFORE, STATES_AFTER = 3, 4


def _plants():
    plants = {k: paper_example(k)[0] for k in "ABC"}
    plants["random-d1"] = random_plant(np.random.default_rng(18), 3, 3, 2, delay=1)
    plants["random-deficient-d2"] = rank_deficient_plant(np.random.default_rng(19), 3, 3, 3, delay=2)
    return plants


PLANTS = _plants()
HAS_CASADI_DAQP = "casadi:daqp" in available_solvers()


def _weighted_right_inverse(plant):
    """``X = W M' (M W M')^-1`` with ``W = diag(1..nu)``: a right inverse other than ``M^+``, when rank M = ny."""
    M = plant.CB
    if np.linalg.matrix_rank(M) < plant.ny:
        return None
    W = np.diag(np.arange(1.0, plant.nu + 1))
    return W @ M.T @ np.linalg.inv(M @ W @ M.T)


def _law_right(plant):
    return PerfectControl(plant, inverse=_weighted_right_inverse(plant))


def _casadi(make):
    def build(plant):
        if not HAS_CASADI_DAQP:
            pytest.skip("casadi:daqp is not available here")
        return make(plant)

    return build


#: name -> builder. Bounded one-step problems: the lexicographic "min-norm" pair where the solver solves
#: its singular first stage; CasADi's DAQP does not (exit flag 0 on a singular Hessian), so "tikhonov".
CONTROLLERS = {
    "law": lambda p: PerfectControl(p),
    "law-right-inverse": _law_right,
    "onestep-osqp": lambda p: OneStepQP(p, solver="osqp"),
    "onestep-osqp-bounded": lambda p: OneStepQP(p, solver="osqp", u_min=-0.5, u_max=0.5),
    "onestep-qpsolvers:daqp": lambda p: OneStepQP(p, solver="qpsolvers:daqp"),
    "onestep-qpsolvers:daqp-bounded": lambda p: OneStepQP(p, solver="qpsolvers:daqp", u_min=-0.5, u_max=0.5),
    "onestep-casadi:daqp": _casadi(lambda p: OneStepQP(p, solver="casadi:daqp")),
    "onestep-casadi:daqp-bounded": _casadi(
        lambda p: OneStepQP(p, formulation="tikhonov", solver="casadi:daqp", u_min=-0.5, u_max=0.5)
    ),
    "mpc-osqp-sparse": lambda p: MPC(p, 3, R=1e-3, u_min=-1, u_max=1, formulation="sparse"),
    "mpc-osqp-condensed": lambda p: MPC(p, 3, R=1e-3, u_min=-1, u_max=1, y_max=0.5, formulation="condensed"),
    "mpc-qpsolvers:daqp": lambda p: MPC(p, 3, R=1e-3, u_min=-1, u_max=1, solver="qpsolvers:daqp"),
}


def _solvers(ctrl) -> list:
    if isinstance(ctrl, OneStepQP):
        return list(ctrl.solvers)
    if isinstance(ctrl, MPC):
        return [s for s in (ctrl.solver, ctrl.violation_solver) if s is not None]
    return []


def _states(plant, seed: int, count: int):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        x = rng.standard_normal(plant.n)
        u_past = rng.standard_normal((plant.delay - 1, plant.nu))
        y_ref = 0.5 * rng.standard_normal(plant.ny)
        yield x, u_past, y_ref


def _records(ctrl) -> tuple:
    if isinstance(ctrl, OneStepQP):
        return ctrl.last_records
    if isinstance(ctrl, MPC) and ctrl.last_record is not None:
        return (ctrl.last_record,)
    return ()


def _control(ctrl, x, u_past, y_ref):
    """The input, or the refusal: a copy must refuse where the original does (the same checks, the same data)."""
    try:
        return ctrl.control(x, u_past, y_ref), None
    except SolverError as exc:
        return None, exc


def _same_record(a: SolveRecord, b: SolveRecord, *, status: str | None = None) -> None:
    """Every field alike but the wall time and the raw object (a backend's result, compared by identity)."""
    for f in fields(SolveRecord):
        if f.name in ("solve_time", "raw"):
            continue
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if f.name == "status" and status is not None:
            va = status
        assert va == vb or (va != va and vb != vb), (f.name, va, vb)


def _tolerance(ctrl) -> float:
    """The stated accuracy of the controller's solver (relative to max(1, |u|))."""
    return expected_accuracy(ctrl.solver_name).value


#: (plant, controller) pairs: a user right inverse exists only where rank CB = ny, so the law with one is
#: paired with those plants only (the others have none to pass: PerfectControl refuses it, tested elsewhere).
PAIRS = [
    (plant_name, controller)
    for plant_name in PLANTS
    for controller in CONTROLLERS
    if controller != "law-right-inverse" or _weighted_right_inverse(PLANTS[plant_name]) is not None
]


@pytest.mark.parametrize("phase", ["fresh", "after-steps"])
@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("plant_name,controller", PAIRS)
def test_copy_answers_as_the_original(plant_name, controller, mode, phase):
    plant = PLANTS[plant_name]
    ctrl = CONTROLLERS[controller](plant)
    seed = 1000 * list(PLANTS).index(plant_name) + list(CONTROLLERS).index(controller)
    if phase == "after-steps":
        for x, u_past, y_ref in _states(plant, seed, STEPS_BEFORE):
            _control(ctrl, x, u_past, y_ref)  # a refused step is part of the history too
    history = list(getattr(ctrl, "history", ()))
    before = _records(ctrl)
    plan = getattr(ctrl, "last_plan", None)

    clone = MODES[mode](ctrl)

    # Independent: no step buffer, solver or warm start shared (copy.copy included).
    assert clone is not ctrl
    if hasattr(ctrl, "_inputs"):
        assert clone._inputs is not ctrl._inputs
    for a, b in zip(_solvers(ctrl), _solvers(clone)):
        assert a is not b and a.checker is not b.checker
    # Carried as data.
    if isinstance(ctrl, OneStepQP):
        assert len(clone.history) == len(history)
        for ra, rb in zip(history, clone.history):
            for a, b in zip(ra, rb):
                _same_record(a, b)
    for a, b in zip(before, _records(clone)):
        _same_record(a, b)
    if isinstance(ctrl, MPC):
        np.testing.assert_array_equal(clone._u_last, ctrl._u_last)  # u(k-1) remembered for d = 1
        if plan is not None:
            np.testing.assert_array_equal(clone.last_plan.u, plan.u)
            np.testing.assert_array_equal(clone.last_plan.y, plan.y)
            assert clone.last_plan.cost == plan.cost

    notes = [s.restored for s in _solvers(clone)]
    exact = not any(notes)
    if phase == "fresh":
        assert exact, notes  # nothing to carry: a copy of a fresh controller is a fresh controller
    if isinstance(ctrl, PerfectControl):
        assert exact

    tol = _tolerance(ctrl) if not exact else 0.0
    for k, (x, u_past, y_ref) in enumerate(_states(plant, seed + 500, STATES_AFTER)):
        u_orig, err_orig = _control(ctrl, x, u_past, y_ref)
        u_copy, err_copy = _control(clone, x, u_past, y_ref)
        if err_orig is not None or err_copy is not None:  # a step the solver's checks refuse
            assert type(err_copy) is type(err_orig), (err_orig, err_copy)
            if exact:
                _same_record(err_orig.record, err_copy.record)
            continue
        if exact:
            assert np.array_equal(u_copy, u_orig), (k, u_copy - u_orig)
        else:
            scale = max(1.0, float(np.abs(u_orig).max()))
            assert np.abs(u_copy - u_orig).max() <= tol * scale, (k, np.abs(u_copy - u_orig).max(), tol)
        for i, (a, b) in enumerate(zip(_records(ctrl), _records(clone))):
            if exact:
                _same_record(a, b)
            elif k == 0 and notes[min(i, len(notes) - 1)]:
                assert b.status.endswith("; " + notes[min(i, len(notes) - 1)]), b.status
            else:
                assert b.success and "copy or unpickling" not in b.status
    if isinstance(ctrl, MPC) and plant.delay == 1:  # the remembered u(k-1) moves on with each control()
        assert np.abs(clone._u_last - ctrl._u_last).max() <= tol * max(1.0, float(np.abs(ctrl._u_last).max()))


def test_osqp_copy_after_steps_says_it_restarted():
    plant, x0 = paper_example("C")
    ctrl = OneStepQP(plant, solver="osqp")
    ctrl.control(x0)
    clone = pickle.loads(pickle.dumps(ctrl))
    (solver,) = clone.solvers
    assert "warm started from the last answer" in solver.restored
    assert "ADMM's step size, scaling and iterates restarted" in solver.restored
    clone.control(x0)
    assert clone.last_record.status.endswith(solver.restored)
    clone.control(x0)
    assert solver.restored not in clone.last_record.status  # only the first solve after the restore
    assert solver.restored  # the attribute keeps saying how the solver was made
    # a copy of a copy not solved since carries the same point and says the same
    again = pickle.loads(pickle.dumps(pickle.loads(pickle.dumps(ctrl))))
    assert again.solvers[0].restored == solver.restored


# ------------------------------------------------------------------ results
def _results():
    plant, x0 = paper_example("C")
    one = OneStepQP(plant, solver="qpsolvers:daqp", u_min=-0.5, u_max=0.5)
    one.control(x0)
    mpc = MPC(plant, 3, R=1e-3, u_min=-1, u_max=1, y_max=0.5)
    plan = mpc.plan(x0)
    solution = mpc.solver.solve()
    trajectory = simulate(plant, PerfectControl(plant), x0, 5)
    failed = SolveRecord("qpsolvers:x", "error", False, None, float("nan"), 0.0, 0.0, 0.0, raw=ValueError("boom"))
    return {
        "record": one.last_record,
        "record-osqp": plan.record,
        "record-with-exception": failed,
        "solution": solution,
        "plan": plan,
        "trajectory": trajectory,
    }


@pytest.mark.parametrize("mode", list(MODES))
def test_results_round_trip(mode):
    results = _results()
    for name, obj in results.items():
        clone = MODES[mode](obj)
        if name == "record-with-exception":
            _same_record(obj, clone)
            assert clone.raw == {"error": "ValueError", "message": "boom"} or clone.raw is obj.raw
        elif name.startswith("record"):
            assert clone == obj or all(
                getattr(clone, f.name) == getattr(obj, f.name) for f in fields(SolveRecord) if f.name != "raw"
            )
        elif name == "solution":
            np.testing.assert_array_equal(clone.z, obj.z)
            np.testing.assert_array_equal(clone.dual, obj.dual)
            _same_record(obj.record, clone.record)
        elif name == "plan":  # y, cost computed lazily after the round trip, and the cached ones carried
            np.testing.assert_array_equal(clone.u, obj.u)
            np.testing.assert_array_equal(clone.y, obj.y)
            assert clone.cost == obj.cost
            assert clone.output_violation == obj.output_violation
            warm = MODES[mode](obj)  # now with y, cost computed on the original before copying
            np.testing.assert_array_equal(warm.y, obj.y)
            assert warm.cost == obj.cost
        else:
            for f in ("x", "u", "y", "y_ref", "u_history"):
                np.testing.assert_array_equal(getattr(clone, f), getattr(obj, f))
            assert clone.delay == obj.delay


def test_failed_record_travels_with_a_summary_of_its_exception():
    record = SolveRecord("s", "error", False, None, float("nan"), 0.0, 0.0, 0.0, raw=SolverError("no"))
    clone = pickle.loads(pickle.dumps(record))
    assert clone.raw == {"error": "SolverError", "message": "no"}
    assert clone.status == record.status and clone.rejection == record.rejection


# ------------------------------------------------------------------ parallel runs
def _run(ctrl, plant, x0, steps):
    return simulate(plant, ctrl, x0, steps)


def _shipped_controllers():
    """Pre-built controllers to ship to workers, whether each copies exactly, and the serial runs."""
    plant, x0 = paper_example("C")
    stepped = OneStepQP(plant)
    stepped.control(x0)  # shipped with a warm start: the worker's OSQP restarts from it
    controllers = [
        PerfectControl(plant),
        OneStepQP(plant),
        stepped,
        OneStepQP(plant, solver="qpsolvers:daqp", u_min=-0.5, u_max=0.5),
        MPC(plant, 3, R=1e-3, u_min=-1, u_max=1),
    ]
    exact = [True, True, False, True, True]  # fresh controllers and stateless solvers copy exactly
    shipped = [copy.deepcopy(c) for c in controllers]  # the serial run must not move the shipped ones
    serial = [_run(c, plant, x0, PARALLEL_STEPS) for c in controllers]
    return plant, x0, controllers, exact, shipped, serial


PARALLEL_STEPS = 15


def _same_closed_loops(controllers, exact, serial, parallel) -> None:
    for ctrl, same, a, b in zip(controllers, exact, serial, parallel):
        if same:
            np.testing.assert_array_equal(b.u, a.u)
            np.testing.assert_array_equal(b.x, a.x)
        else:
            tol = expected_accuracy(ctrl.solver_name).value
            assert np.abs(b.u - a.u).max() <= tol * max(1.0, float(np.abs(a.u).max()))


def test_joblib_loky_over_prebuilt_controllers_matches_the_serial_run():
    joblib = pytest.importorskip("joblib")
    plant, x0, controllers, exact, shipped, serial = _shipped_controllers()
    parallel = joblib.Parallel(n_jobs=2, backend="loky")(
        joblib.delayed(_run)(c, plant, x0, PARALLEL_STEPS) for c in shipped
    )
    _same_closed_loops(controllers, exact, serial, parallel)


def test_dask_local_cluster_over_prebuilt_controllers_matches_the_serial_run():
    distributed = pytest.importorskip("distributed")
    plant, x0, controllers, exact, shipped, serial = _shipped_controllers()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            futures = [client.submit(_run, c, plant, x0, PARALLEL_STEPS, pure=False) for c in shipped]
            parallel = client.gather(futures)
    _same_closed_loops(controllers, exact, serial, parallel)


@pytest.mark.parametrize("mode", ["pickle", "cloudpickle", "deepcopy"])
def test_a_solver_error_arrives_with_its_record(mode):
    """An error raised in a worker must keep what the solver said: its record and its status."""
    record = SolveRecord("osqp", "primal infeasible", False, 7, 0.0, 1.0, 0.0, 0.0, None, 0.0, "infeasible")
    for cls in (SolverError, InfeasibleError):
        err = MODES[mode](cls("osqp: the constraints admit no solution", record))
        assert type(err) is cls and str(err) == "osqp: the constraints admit no solution"
        assert err.record == record and err.status == "primal infeasible"


@pytest.mark.parametrize("mode", list(MODES))
def test_arrays_stay_read_only_in_a_copy(mode):
    """A copied plant or law whose matrices could be changed in place would disagree with its cached products."""
    plant, _ = paper_example("C")
    assert plant.CB.shape == (3, 4)  # computed (and cached) before copying: the copy carries it
    law = MODES[mode](PerfectControl(plant))
    for arr in (law.plant.A, law.plant.B, law.plant.C, law.plant.CB, law.inverse, law.gain):
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr[0, 0] = 1.0
