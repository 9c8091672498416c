"""The direct DAQP adapter (``solver="daqp"``) and the rule of ``solver="auto"``.

Oracles: an exhaustive active-set search with numpy (every inequality row
inactive / at its lower side / at its upper side, the KKT system of each
choice solved by ``numpy.linalg.solve``; the choice whose point is feasible
and whose multipliers have the right signs is the optimum of a strictly
convex QP), and OSQP as a second solver. Duals are checked in OSQP's sign
convention ``Pz + q + A'y = 0``, ``y_i > 0`` at an active upper side.
"""

from __future__ import annotations

import copy
import itertools
import pickle

import daqp
import numpy as np
import pytest
import scipy.sparse as sp

from perfect_control import MPC, OneStepQP, paper_example
from perfect_control.core.plant import Plant
from perfect_control.errors import InfeasibleError, InvalidParameterError, InvalidTypeError, SolverError
from perfect_control.mpc.formulation import choose_formulation
from perfect_control.mpc.problem import mpc_bounds, mpc_weights
from perfect_control.solvers import DAQP_MAX_VARIABLES, choose_solver, make_solver
from perfect_control.solvers.contract import QPProblem

#: Tolerances of this module, with the reason for each.
TOL = {
    # DAQP's answer solves the KKT system of its final working set: agreement with the exhaustive oracle
    # (the same system solved by numpy) is rounding on these well-conditioned QPs (seen: ~1e-15).
    "oracle": 1e-9,
    # OSQP, polished and checked by the package to an implied error of 1e-6 x max(1, ||z||).
    "second_solver": 1e-6,
    # A copy warm-starts from the carried working set of an exact active-set answer: the same KKT point.
    "copy": 1e-12,
}


def _random_qp(seed: int, n: int = 5) -> QPProblem:
    """A strictly convex QP with simple bounds on some variables (out of order, one of them twice), general
    inequality rows, one equality row, and an absent side: every mapping of the adapter is used."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    P = M @ M.T + 0.5 * np.eye(n)
    q = 3.0 * rng.standard_normal(n)
    box_vars = [3, 1, 3]  # z_3 bounded twice: the second row stays a general row
    rows, lo, hi = [], [], []
    for j in box_vars:
        e = np.zeros(n)
        e[j] = 1.0
        rows.append(e)
        lo.append(-0.4 - rng.random())
        hi.append(0.3 + rng.random())
    for _ in range(2):  # general inequalities, one with an absent lower side
        rows.append(rng.standard_normal(n))
        lo.append(-np.inf if len(rows) == 4 else -1.0)
        hi.append(0.5)
    rows.append(rng.standard_normal(n))  # an equality row
    lo.append(0.2)
    hi.append(0.2)
    A = np.array(rows)
    return QPProblem(sp.csc_matrix(P), q, sp.csc_matrix(A), np.array(lo), np.array(hi))


def _oracle(problem: QPProblem) -> tuple[np.ndarray, np.ndarray]:
    """The optimum ``(z, y)`` by exhaustive search over the active sets (numpy KKT solves)."""
    P, A = problem.P.toarray(), problem.A.toarray()
    q, lo, hi = problem.q, problem.l, problem.u
    n, m = P.shape[0], A.shape[0]
    choices = [("eq",) if lo[i] == hi[i] else ("free", "lower", "upper") for i in range(m)]
    best = None
    for pick in itertools.product(*choices):
        active = [i for i in range(m) if pick[i] != "free"]
        side = {i: (hi[i] if pick[i] == "upper" else lo[i]) for i in active}
        if not all(np.isfinite(v) for v in side.values()):  # an absent side cannot be active
            continue
        Aa = A[active]
        b = np.array([side[i] for i in active])
        K = np.block([[P, Aa.T], [Aa, np.zeros((len(active), len(active)))]])
        try:
            sol = np.linalg.solve(K, np.concatenate([-q, b]))
        except np.linalg.LinAlgError:
            continue
        z, ya = sol[:n], sol[n:]
        Az = A @ z
        if (Az < lo - 1e-9).any() or (Az > hi + 1e-9).any():
            continue
        y = np.zeros(m)
        y[active] = ya
        signs_ok = all(
            (pick[i] == "eq") or (pick[i] == "upper" and y[i] >= -1e-9) or (pick[i] == "lower" and y[i] <= 1e-9)
            for i in active
        )
        if signs_ok:
            cost = 0.5 * z @ P @ z + q @ z
            if best is None or cost < best[0] - 1e-12:
                best = (cost, z, y)
    assert best is not None, "the oracle found no KKT point"
    return best[1], best[2]


@pytest.mark.parametrize("seed", range(6))
def test_daqp_agrees_with_the_exhaustive_oracle_and_osqp(seed):
    problem = _random_qp(seed)
    z_star, y_star = _oracle(problem)
    sol = make_solver("daqp", problem).solve()
    assert sol.record.solver == "daqp" and sol.record.success and sol.record.status == "optimal"
    assert np.abs(sol.z - z_star).max() <= TOL["oracle"]
    assert np.abs(sol.dual - y_star).max() <= TOL["oracle"] * max(1.0, np.abs(y_star).max())
    P, A = problem.P.toarray(), problem.A.toarray()
    assert np.abs(P @ sol.z + problem.q + A.T @ sol.dual).max() <= TOL["oracle"]  # stationarity, OSQP's signs
    assert np.isclose(sol.record.objective, 0.5 * z_star @ P @ z_star + problem.q @ z_star, rtol=1e-9, atol=1e-12)
    other = make_solver("osqp", problem).solve()
    assert np.abs(sol.z - other.z).max() <= TOL["second_solver"] * max(1.0, np.abs(z_star).max())


def test_daqp_follows_changing_vectors_and_equality_patterns():
    """Per step only the vectors change; a row that becomes an equality (and back) is followed, warm or cold."""
    problem = _random_qp(11)
    solver = make_solver("daqp", problem)
    rng = np.random.default_rng(3)
    for step in range(12):
        q = problem.q + rng.standard_normal(problem.q.size)
        lo, hi = problem.l.copy(), problem.u.copy()
        if step % 3 == 1:  # the general row 3 pinned to an equality, this step only
            lo[3] = hi[3] = 0.1
        moved = QPProblem(problem.P, q, problem.A, lo, hi)
        z_star, _ = _oracle(moved)
        sol = solver.solve(q=q, l=lo, u=hi)
        assert np.abs(sol.z - z_star).max() <= TOL["oracle"], step


def test_daqp_warm_start_keeps_the_working_set():
    """Solving the same data again from the kept working set takes at most one iteration (a cold start takes more)."""
    problem = _random_qp(2)
    solver = make_solver("daqp", problem)
    first = solver.solve()
    again = solver.solve(q=problem.q.copy())
    assert first.record.iterations > 1 and again.record.iterations <= 1
    assert np.abs(first.z - again.z).max() <= TOL["oracle"]


def test_infeasible_and_failed_solves_raise_with_daqps_exit_flag():
    problem = _random_qp(0)
    lo, hi = problem.l.copy(), problem.u.copy()
    lo[0], hi[0] = -0.1, 0.1
    lo[2], hi[2] = 7.0, 8.0  # z_3 in [-0.1, 0.1] (row 0) and in [7, 8] (row 2): no point
    solver = make_solver("daqp", QPProblem(problem.P, problem.q, problem.A, lo, hi))
    with pytest.raises(InfeasibleError) as info:
        solver.solve()
    record = info.value.record
    assert record.solver == "daqp" and not record.success and "exit flag -1" in record.status
    assert record.raw["exitflag"] == -1
    # the iteration limit: DAQP's flag -4, a plain SolverError naming it
    limited = make_solver("daqp", _random_qp(1), {"iter_limit": 1})
    with pytest.raises(SolverError) as info:
        limited.solve()
    assert not isinstance(info.value, InfeasibleError) and "exit flag -4" in info.value.record.status
    # vectors DAQP cannot hold (l > u) and a NaN q are refused by name, and the next good solve is right
    solver = make_solver("daqp", problem)
    bad_l = problem.l.copy()
    bad_l[4] = 10.0
    with pytest.raises(SolverError, match="l <= u"):
        solver.solve(l=bad_l)
    with pytest.raises(SolverError, match="NaN"):
        solver.solve(q=np.full(problem.q.size, np.nan))
    assert np.abs(solver.solve(q=problem.q, l=problem.l).z - _oracle(problem)[0]).max() <= TOL["oracle"]


def test_an_inaccurate_point_is_refused():
    """The checks judge the point, not DAQP's flag: a corrupted point (flag 1) is refused, by the checker
    and by the adapter."""
    problem = _random_qp(4)
    solver = make_solver("daqp", problem)
    good = solver.solve()
    bad = good.z + 1e-4
    assert solver.checker.quick_accept(bad, good.dual) is None
    assert not solver.checker.assess(bad, good.dual, ok=True).accepted

    class Corrupted:  # DAQP's model, answering 1e-4 off with the optimal flag
        def __init__(self, model):
            self.model = model

        def update(self, **kw):
            return self.model.update(**kw)

        def solve(self):
            z, fval, flag, info = self.model.solve()
            return z + 1e-4, fval, flag, info

    solver._model = Corrupted(solver._model)
    with pytest.raises(SolverError, match="inaccurate") as info:
        solver.solve(q=problem.q.copy())
    assert not info.value.record.success and info.value.record.rejection


def test_options_are_checked_by_name_and_type():
    problem = _random_qp(0)
    with pytest.raises(InvalidParameterError, match="no setting"):
        make_solver("daqp", problem, {"tolerance": 1e-9})
    with pytest.raises(InvalidTypeError):
        make_solver("daqp", problem, {"iter_limit": 1.5})
    with pytest.raises(InvalidParameterError):
        make_solver("daqp", problem, {"primal_tol": -1.0})
    with pytest.raises(InvalidParameterError, match="no solver options"):
        make_solver("auto", problem, {"eps_abs": 1e-6})
    assert make_solver("daqp", problem, {"primal_tol": 1e-9}).settings["primal_tol"] == 1e-9


def test_daqp_prints_nothing(capfd):
    problem = _random_qp(5)
    make_solver("daqp", problem).solve()
    with pytest.raises(SolverError):
        make_solver("daqp", problem, {"iter_limit": 1}).solve()
    out, err = capfd.readouterr()
    assert out == "" and err == ""


# ------------------------------------------------------------ the rule of solver="auto"
def test_auto_picks_daqp_for_small_definite_and_osqp_otherwise():
    problem = _random_qp(0)
    assert choose_solver(problem).name == "daqp" and make_solver("auto", problem).name == "daqp"
    singular = QPProblem(sp.csc_matrix(np.diag([1.0, 1.0, 0.0, 1.0, 1.0])), problem.q, problem.A, problem.l, problem.u)
    assert choose_solver(singular).name == "osqp" and "semidefinite" in choose_solver(singular).reason
    assert DAQP_MAX_VARIABLES == 3000  # measured: benchmarks/speed_grid.py's (20, 30, 25) cells, see selection.py
    for n, name in ((2000, "daqp"), (DAQP_MAX_VARIABLES, "daqp"), (DAQP_MAX_VARIABLES + 1, "osqp")):
        eye = sp.identity(n, format="csc")
        assert choose_solver(QPProblem(2.0 * eye, np.ones(n), eye, -np.ones(n), np.ones(n))).name == name


def test_auto_in_mpc_and_one_step_qp_by_size_and_structure():
    plant, x0 = paper_example("C")
    w, b = mpc_weights(plant, R=1e-3), mpc_bounds(plant, u_min=-1, u_max=1)
    for N in (1, 5, 20, 100, 500):  # N nu <= 3000: condensed, DAQP (the OSQP model would take sparse from N = 20)
        assert choose_formulation(plant, N, w, b, solver="auto")[0] == "condensed"
    assert choose_formulation(plant, 20, w, b, solver="osqp")[0] == "sparse"
    mpc = MPC(plant, 20, R=1e-3, u_min=-0.1, u_max=0.1)
    assert (mpc.formulation, mpc.solver.name) == ("condensed", "daqp")
    assert mpc.settings()["solver"] == "auto" and mpc.settings()["solvers"] == {"cost": "daqp"}
    assert "solver='auto' (daqp)" in repr(mpc)
    mpc.control(x0)
    assert mpc.last_record.solver == "daqp"
    # prioritised soft output bounds: the least-violation stage's Hessian is singular, so OSQP
    soft = MPC(plant, 10, R=1e-3, u_min=-0.1, u_max=0.1, y_min=-1, y_max=1)
    assert soft.settings()["solvers"] == {"cost": "daqp", "least_violation": "osqp"}
    # beyond DAQP_MAX_VARIABLES inputs: the OSQP model decides, and OSQP solves
    N = DAQP_MAX_VARIABLES // plant.nu + 1
    large = MPC(plant, N, R=1e-3, u_min=-0.1, u_max=0.1)
    assert (large.formulation, large.solver.name) == ("sparse", "osqp")
    # one-step QP: DAQP where the stage's Hessian is definite and on the singular least-squares stage over the
    # box (certified through CB); OSQP on the unbounded least-squares QP (singular, no box)
    assert OneStepQP(plant).solver_names == ("daqp",)
    assert OneStepQP(plant, "least-squares").solver_names == ("osqp",)
    assert OneStepQP(plant, u_min=-0.2, u_max=0.2).solver_names == ("daqp", "daqp")
    assert type(OneStepQP(plant, u_min=-0.2, u_max=0.2).solvers[0]).__name__ == "BoxLeastSquaresSolver"
    assert OneStepQP(plant, "least-squares", u_min=-0.2, u_max=0.2).solver_names == ("daqp",)
    assert OneStepQP(plant, solver="osqp").solver_names == ("osqp",)


def test_mpc_daqp_is_set_up_once_and_only_vectors_are_updated(monkeypatch):
    setups = []
    real = daqp.Model.setup

    class Spy(daqp.Model):
        def setup(self, *a, **k):
            setups.append(1)
            return real(self, *a, **k)

    import perfect_control.solvers.daqp_solver as adapter

    monkeypatch.setattr(adapter.daqp, "Model", Spy)
    plant, x0 = paper_example("C")
    mpc = MPC(plant, 10, R=1e-3, u_min=-0.05, u_max=0.05, solver="daqp")
    x, hist = np.array(x0, dtype=float), np.zeros((plant.delay - 1, plant.nu))
    for _ in range(8):
        u = mpc.control(x, hist)
        x = plant.A @ x + plant.B @ hist[-1]
        hist = np.vstack([u, hist[:-1]])
    assert len(setups) == 1


# ------------------------------------------------------------ the default MPC against the OSQP one
@pytest.mark.parametrize("d", [1, 3])
def test_default_mpc_gives_the_inputs_of_the_osqp_mpc(d):
    """Closed loop with active bounds: the default (auto: condensed DAQP) and OSQP agree to the checked accuracy."""
    base, x0 = paper_example("C")
    plant = Plant(base.A, base.B, base.C, d)
    kw = dict(Q=1.0, R=1e-3, R_delta=0.0, u_min=-0.02, u_max=0.02)
    auto, ref = MPC(plant, 20, **kw), MPC(plant, 20, solver="osqp", **kw)
    rng = np.random.default_rng(1)
    x, hist = np.array(x0, dtype=float), np.zeros((d - 1, plant.nu))
    active = 0
    for _ in range(25):
        ua, ur = auto.control(x, hist), ref.control(x, hist)
        assert np.abs(ua - ur).max() <= TOL["second_solver"]
        active += bool(np.any(np.abs(ua) >= 0.02 * (1 - 1e-9)))
        applied = hist[-1] if d > 1 else ua
        x = plant.A @ x + plant.B @ applied + 6.0 * rng.standard_normal(plant.n)
        if d > 1:
            hist = np.vstack([ua, hist[:-1]])
    assert active >= 10 and auto.last_record.solver == "daqp"


# ------------------------------------------------------------ copies and pickles
@pytest.mark.parametrize("solver", ["daqp", "auto"])
@pytest.mark.parametrize("mode", ["pickle", "deepcopy", "copy"])
def test_copies_of_a_daqp_mpc_continue_with_the_same_inputs(solver, mode):
    clone_of = {"pickle": lambda o: pickle.loads(pickle.dumps(o)), "deepcopy": copy.deepcopy, "copy": copy.copy}[mode]
    plant, x0 = paper_example("C")
    mpc = MPC(plant, 10, R=1e-3, u_min=-0.05, u_max=0.05, solver=solver)
    x, hist = np.array(x0, dtype=float), np.zeros((plant.delay - 1, plant.nu))
    mpc.control(x, hist)
    clone = clone_of(mpc)
    assert clone.solver is not mpc.solver and clone.solver.name == "daqp"
    rng = np.random.default_rng(2)
    for step in range(6):
        x = x + 0.5 * rng.standard_normal(plant.n)
        u, uc = mpc.control(x, hist), clone.control(x, hist)
        assert np.abs(u - uc).max() <= TOL["copy"], step
        if step == 0:
            assert "set up again" in clone.last_record.status  # the restore is said, on the first solve only
        else:
            assert clone.last_record.status == "optimal"


def test_data_beyond_daqps_infinity_is_refused_by_name_and_the_next_step_is_right():
    """A one-step QP whose equality rows are ~1e30 (DAQP's infinity): refused, not called infeasible or answered."""
    plant, _ = paper_example("C")
    qp = OneStepQP(plant, solver="daqp")
    history = np.zeros((plant.delay - 1, plant.nu))
    first = qp.control([1.0, 2.0], history)
    with pytest.raises(SolverError, match="beyond DAQP's infinity") as info:
        qp.control([1e32, -7e31], history)
    assert not isinstance(info.value, InfeasibleError)
    assert np.abs(qp.control([1.0, 2.0], history) - first).max() <= TOL["oracle"]
