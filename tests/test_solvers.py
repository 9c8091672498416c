"""Solver adapters behind one contract, parametrised over every solver installed here.

The oracle for a generic strictly convex QP is an exhaustive active-set search
with numpy (every row inactive / at its lower side / at its upper side; the
KKT system of each choice solved by ``lstsq``; the feasible candidate of least
cost is the optimum). Duals are checked by stationarity ``Pz + q + A'y = 0``
in OSQP's sign convention.
"""

from __future__ import annotations

import importlib
import itertools
import math
import os
import re
import sys
import warnings

import numpy as np
import osqp
import pytest
import qpsolvers
import scipy.linalg as sla
import scipy.sparse as sp

from perfect_control import MPC, PerfectControl, paper_example
from perfect_control.core.random_plants import random_plant
from perfect_control.errors import InfeasibleError, InvalidParameterError, InvalidTypeError, SolverError
from perfect_control.mpc.problem import condensed_qp, mpc_bounds, mpc_weights
from perfect_control.qp.one_step_problem import FORMULATIONS, build_one_step_qp
from perfect_control.qp.prediction import PredictionModel
from perfect_control.solvers import (
    DUAL_TOLERANCE,
    EXPECTED_ACCURACY,
    OSQP_DEFAULTS,
    OSQP_FIRST_PASS,
    PRIMAL_TOLERANCE,
    available_solvers,
    checks,
    contract,
    expected_accuracy,
    make_solver,
    osqp_shim,
    qpsolvers_solver,
)
from perfect_control.solvers.backend import split_box_rows
from perfect_control.solvers.casadi_solver import _status_text
from perfect_control.solvers.checker import AnswerChecker
from perfect_control.solvers.checks import curvature, primal_violation
from perfect_control.solvers.contract import QPProblem, QPSolver, SolveRecord
from perfect_control.solvers.exit_codes import DAQP_EXIT_FLAGS, HPIPM_STATUS
from perfect_control.solvers.qpsolvers_solver import LSQR_BYPASS
from perfect_control.solvers.silence import silenced

SOLVERS = available_solvers()

#: Tolerances of this module, with the reason for each.
TOL = {
    # Stationarity of returned duals, relative to the size of the terms: every adapter checks the KKT
    # residual against 1e-6 before accepting an answer, so 1e-6 is what an accepted answer can show.
    "stationarity": 1e-6,
    # The oracle's own KKT solves on 3x3 O(1) data.
    "oracle": 1e-12,
    # The issues' requirement for MPC answers: agreement with an exact active-set solution (DAQP) to 1e-6.
    "mpc_agreement": 1e-6,
    # A point refined on its active set solves that KKT system to rounding: eps x cond(P) (1e8 here)
    # x |z| (0.05) ~ 1e-9, and DAQP's own answer is as exact; seen: 2e-11.
    "refined": 1e-8,
    # curvature() against an SVD route on a 6 x 6 matrix of O(1) entries: rounding.
    "curvature": 1e-10,
}


def _oracle(P, q, A, l, u):
    """Exact minimiser of a small strictly convex QP by enumerating active sets."""
    n, m = P.shape[0], A.shape[0]
    best, best_cost = None, np.inf
    choices = [((0,) if l[i] == u[i] else (0, 1, 2)) for i in range(m)]  # 0 free (or equality), 1 lower, 2 upper
    for pattern in itertools.product(*choices):
        rows, rhs = [], []
        for i, c in enumerate(pattern):
            if l[i] == u[i]:
                rows.append(i), rhs.append(l[i])
            elif c == 1 and np.isfinite(l[i]):
                rows.append(i), rhs.append(l[i])
            elif c == 2 and np.isfinite(u[i]):
                rows.append(i), rhs.append(u[i])
            elif c != 0:
                break
        else:
            E = A[rows]
            K = np.block([[P, E.T], [E, np.zeros((len(rows), len(rows)))]])
            z = np.linalg.lstsq(K, np.concatenate([-q, rhs]), rcond=None)[0][:n]
            if (A @ z >= l - 1e-12).all() and (A @ z <= u + 1e-12).all():
                cost = 0.5 * z @ P @ z + q @ z
                if cost < best_cost - 1e-14:
                    best, best_cost = z, cost
    return best


def _generic_qp(q=(-1.0, 2.0, -3.0)) -> QPProblem:
    """One equality, one two-sided general row, and a box: several constraints active at the optimum."""
    P = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    A = np.vstack([[1.0, 1.0, 1.0], [1.0, -1.0, 0.5], np.eye(3)])
    l = np.array([1.0, -0.5, -0.2, -0.2, -0.2])
    u = np.array([1.0, 0.2, 1.0, np.inf, 0.3])
    return QPProblem(sp.csc_matrix(P), np.array(q), sp.csc_matrix(A), l, u)


def _check_answer(name, problem, sol, q=None):
    P, A = problem.P.toarray(), problem.A.toarray()
    q = problem.q if q is None else q
    z_star = _oracle(P, q, A, problem.l, problem.u)
    acc = expected_accuracy(name).value
    np.testing.assert_allclose(sol.z, z_star, rtol=0, atol=acc * max(1.0, np.abs(z_star).max()))
    rec = sol.record
    assert isinstance(rec, SolveRecord) and rec.solver == name and rec.success
    assert rec.objective == pytest.approx(0.5 * z_star @ P @ z_star + q @ z_star, abs=acc)
    assert rec.primal_residual <= PRIMAL_TOLERANCE["default"].value
    assert rec.solve_time >= 0.0 and isinstance(rec.status, str) and rec.status
    assert rec.iterations is None or (isinstance(rec.iterations, int) and rec.iterations >= 0)
    if sol.dual is not None:
        y = sol.dual
        scale = max(1.0, np.abs(q).max(), np.abs(P @ sol.z).max(), np.abs(A.T @ y).max())
        assert np.abs(P @ sol.z + q + A.T @ y).max() <= TOL["stationarity"] * scale
        # OSQP's convention: y > 0 only at an active upper side, y < 0 only at an active lower side.
        Az = A @ sol.z
        assert np.all((y <= 1e-6) | (Az >= problem.u - 1e-6))
        assert np.all((y >= -1e-6) | (Az <= problem.l + 1e-6))


@pytest.mark.parametrize("name", SOLVERS)
def test_generic_qp_matches_the_active_set_oracle(name):
    problem = _generic_qp()
    sol = make_solver(name, problem).solve()
    _check_answer(name, problem, sol)


@pytest.mark.parametrize("name", SOLVERS)
def test_only_vectors_change_between_solves(name):
    problem = _generic_qp()
    solver = make_solver(name, problem)
    _check_answer(name, problem, solver.solve())
    q2 = np.array([2.0, -1.0, 0.5])
    _check_answer(name, problem, solver.solve(q=q2), q=q2)
    _check_answer(name, problem, solver.solve(), q=q2)  # None keeps the last vectors
    l3, u3 = problem.l.copy(), problem.u.copy()
    l3[0] = u3[0] = 0.6  # move the equality
    sol = solver.solve(q=problem.q, l=l3, u=u3)
    moved = QPProblem(problem.P, problem.q, problem.A, l3, u3)
    _check_answer(name, moved, sol)


@pytest.mark.parametrize("name", SOLVERS)
def test_infeasible_constraints_raise_with_a_record(name):
    p = _generic_qp()
    l, u = p.l.copy(), p.u.copy()
    l[0] = u[0] = 5.0  # z1 + z2 + z3 = 5 with every z_i <= 1 or 0.3 (z2 unbounded above, but row 2 caps it)
    u[3] = 1.0
    solver = make_solver(name, QPProblem(p.P, p.q, p.A, l, u))
    with pytest.raises(SolverError) as info:
        solver.solve()
    record = info.value.record
    assert isinstance(record, SolveRecord) and not record.success and record.solver == name
    assert name in str(info.value)
    if name in CERTIFIES_INFEASIBILITY:
        assert isinstance(info.value, InfeasibleError), f"{name}: {info.value}"
    else:
        assert not isinstance(info.value, InfeasibleError), f"{name} certifies infeasibility now: list it"


#: Solvers whose report of infeasible constraints the adapters can read (InfeasibleError), and how.
CERTIFIES_INFEASIBILITY = {
    "osqp": "status 'primal infeasible' (ADMM's certificate)",
    "qpsolvers:osqp": "the same OSQP status through qpsolvers",
    "casadi:osqp": "the same OSQP status through CasADi",
    "qpsolvers:clarabel": "interior point with a homogeneous embedding: 'PrimalInfeasible'",
    "qpsolvers:proxqp": "'PROXQP_PRIMAL_INFEASIBLE'",
    "casadi:proxqp": "'PROXQP_PRIMAL_INFEASIBLE'",
    "qpsolvers:piqp": "'PIQP_PRIMAL_INFEASIBLE'",
    "qpsolvers:scs": "SCS exit flag -2, 'infeasible'",
    "daqp": "DAQP exit flag -1, read from daqp.Model's solve",
    "qpsolvers:daqp": "DAQP exit flag -1 (qpsolvers drops it; the adapter asks daqp.solve for it)",
    "casadi:daqp": "DAQP exit flag -1 (CasADi 3.8 reports only the bare number)",
    "casadi:qpoases": "'Initial QP could not be solved due to infeasibility!'",
    "casadi:highs": "HiGHS model status 'Infeasible'",
    # Not certified: qpsolvers:highs (qpsolvers passes no model status), qpsolvers:quadprog (qpsolvers
    # swallows quadprog's 'constraints are inconsistent'), casadi:qrqp (fails to find a search direction),
    # casadi:hpipm (an interior point without infeasibility detection: 'minimum step length reached').
}


@pytest.mark.parametrize("name", SOLVERS)
def test_solvers_print_nothing_even_when_refusing(name, capfd):
    """Every one-step formulation of example C, the refused ones included: nothing on stdout or stderr."""
    plant, x0 = paper_example("C")
    p = np.concatenate([x0, np.ones(8), [1.0, -1.0, 0.5]])
    outcomes = []
    for formulation in FORMULATIONS:
        for kw in ({}, {"u_min": -0.2, "u_max": 0.2}):
            for stage in build_one_step_qp(plant, formulation, **kw).stages:
                try:
                    solver = make_solver(name, stage.problem)
                    solver.solve(*stage.vectors(p if stage.q_map.shape[1] == p.size else np.full(4, 0.1)))
                    outcomes.append("ok")
                except SolverError as exc:  # a refusal is reported, by name, with its record
                    assert name in str(exc)
                    outcomes.append("refused")
    out, err = capfd.readouterr()
    assert out == "" and err == "", f"{name} printed: {out!r} {err!r}"
    assert "ok" in outcomes


def test_verbose_osqp_prints_its_log(capfd):
    make_solver("osqp", _generic_qp(), verbose=True).solve()
    out, _ = capfd.readouterr()
    assert "OSQP" in out


def test_an_inaccurate_answer_is_refused_not_returned():
    problem = _generic_qp()
    loose = {"eps_abs": 1e-2, "eps_rel": 1e-2, "polishing": False, "max_iter": 25}
    with pytest.raises(SolverError, match="inaccurate") as info:
        make_solver("osqp", problem, loose).solve()
    assert info.value.record.status.startswith("solved")  # OSQP itself was content
    assert not info.value.record.success


def test_osqp_at_its_own_defaults_misses_the_requirement_and_the_adapter_refines_it():
    """Why OSQP_DEFAULTS are tight: OSQP's factory settings (eps 1e-3, no polishing) on the min-norm QP of C.

    The adapter refuses that answer (its residual implies an error far above the tolerance) and solves
    the KKT system of the active set the answer indicates instead; the status says so.
    """
    plant, x0 = paper_example("C")
    u_past, y_ref = np.ones((2, 4)), np.array([1.0, -1.0, 0.5])
    stage = build_one_step_qp(plant, "min-norm").stages[0]
    q, l, u = stage.vectors(np.concatenate([x0, u_past.reshape(-1), y_ref]))
    u_law = PerfectControl(plant).control(x0, u_past, y_ref)
    factory = osqp.OSQP()
    factory.setup(sp.triu(stage.problem.P, format="csc"), q, stage.problem.A, l, u, verbose=False)
    with silenced():
        rough = factory.solve(raise_error=False)
    assert rough.info.status == "solved"
    assert np.abs(rough.x - u_law).max() > 1e-6  # seen: 9e-5, a thousand times the 1e-7 requirement
    factory_settings = {"eps_abs": 1e-3, "eps_rel": 1e-3, "polishing": False, "eps_prim_inf": 1e-4}
    rescued = make_solver("osqp", stage.problem, factory_settings).solve(q=q, l=l, u=u)
    assert "refined on its active set" in rescued.record.status and rescued.record.success
    assert np.abs(rescued.z - u_law).max() <= 1e-7
    tight = make_solver("osqp", stage.problem).solve(q=q, l=l, u=u)
    assert np.abs(tight.z - u_law).max() <= 1e-7
    assert "refined on its active set" not in tight.record.status  # the defaults need no rescue here
    assert OSQP_DEFAULTS["eps_abs"] <= 1e-9 and OSQP_DEFAULTS["polishing"]


def test_an_answer_that_cannot_be_recovered_raises_with_the_attempts_and_the_failed_check(monkeypatch):
    """With the refinement disabled, OSQP's factory-settings answer survives neither check nor cold re-solve."""
    plant, x0 = paper_example("C")
    stage = build_one_step_qp(plant, "min-norm").stages[0]
    q, l, u = stage.vectors(np.concatenate([x0, np.ones(8), [1.0, -1.0, 0.5]]))
    factory_settings = {"eps_abs": 1e-3, "eps_rel": 1e-3, "polishing": False, "eps_prim_inf": 1e-4}
    solver = make_solver("osqp", stage.problem, factory_settings)
    monkeypatch.setattr(solver.checker, "refine", lambda z, y: None)
    with pytest.raises(SolverError, match="inaccurate") as info:
        solver.solve(q=q, l=l, u=u)
    record = info.value.record
    assert not record.success and record.status.startswith("solved")  # OSQP itself was content
    assert "re-solved cold" in record.status or "neither" in record.status
    # the failed check, named with its numbers (here: ADMM stopped 9e-5 outside the equality rows)
    assert re.match(r"constraint violation [0-9.e+-]+ > tolerance 1e-07", record.rejection), record.rejection
    assert record.rejection in str(info.value)


def test_nonconvex_problem_is_refused():
    p = _generic_qp()
    negative = QPProblem(-p.P, p.q, p.A, p.l, p.u)
    with pytest.raises(SolverError):
        make_solver("osqp", negative).solve()


@pytest.mark.parametrize("name", ["gurobi", "qpsolvers:nope", "casadi:nope", "qpsolvers:", "casadi", "OSQP"])
def test_unknown_solver_names_are_refused_with_the_list(name):
    with pytest.raises(InvalidParameterError) as info:
        make_solver(name, _generic_qp())
    assert isinstance(info.value, ValueError)
    assert "osqp" in str(info.value)


def test_bad_arguments_are_refused():
    with pytest.raises(InvalidTypeError):
        make_solver(3, _generic_qp())  # type: ignore[arg-type]
    with pytest.raises(InvalidTypeError):
        make_solver("osqp", "problem")  # type: ignore[arg-type]
    with pytest.raises(InvalidParameterError, match="refused the options"):
        make_solver("osqp", _generic_qp(), {"no_such_setting": 1})


def test_available_solvers_and_tables():
    assert SOLVERS[0] == "osqp"
    assert all(s in ("osqp", "daqp") or s.split(":")[0] in ("qpsolvers", "casadi") for s in SOLVERS)
    assert "qpsolvers:osqp" in SOLVERS  # a test dependency: qpsolvers with OSQP is always there
    for name in SOLVERS:  # every installed solver is characterised, none falls back to the loose default
        assert name in EXPECTED_ACCURACY, f"add {name} to EXPECTED_ACCURACY with a reason"
    for table in (EXPECTED_ACCURACY, PRIMAL_TOLERANCE, DUAL_TOLERANCE):
        for key, tol in table.items():
            assert 0 < tol.value < 1e-3 and len(tol.reason) > 20, key


def test_tolerance_options_are_the_adapters_own():
    problem = _generic_qp()
    strict = make_solver("osqp", problem, {"primal_tolerance": 0.0, "dual_tolerance": 1e-3})
    assert strict.primal_tolerance == 0.0 and strict.dual_tolerance == 1e-3
    loose = {"eps_abs": 1e-4, "eps_rel": 1e-4, "polishing": False, "primal_tolerance": 1e-2, "dual_tolerance": 1e-2}
    sol = make_solver("osqp", problem, loose).solve()  # accepted because the caller asked for that little
    assert sol.record.success


def test_split_box_rows():
    A = sp.csc_matrix(np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 1.0], [1.0, 1.0, 0], [0, 0, 1.0], [0, 1.0, 0]]))
    rows, vars_, general = split_box_rows(A)
    np.testing.assert_array_equal(rows, [0, 2, 5])
    np.testing.assert_array_equal(vars_, [0, 2, 1])
    np.testing.assert_array_equal(general, [1, 3, 4])  # a scaled row, a general row, a second bound on z3


def test_primal_violation():
    A = np.array([[1.0, 0.0], [0.0, 1.0]])
    assert primal_violation(A, np.array([0.5, 2.0]), np.array([0.0, -np.inf]), np.array([1.0, 1.5])) == 0.5
    assert primal_violation(A, np.array([0.5, 0.0]), np.array([0.0, -np.inf]), np.array([1.0, 1.5])) == 0.0
    assert np.isnan(primal_violation(A, np.array([np.nan, 0.0]), np.zeros(2), np.ones(2)))
    assert np.isnan(primal_violation(np.zeros((0, 2)), np.array([np.nan, 0.0]), np.zeros(0), np.zeros(0)))


def test_silenced_swallows_c_and_python_output(capfd):
    with silenced():
        os.write(1, b"from C on fd 1\n")
        os.write(2, b"from C on fd 2\n")
        print("from Python")
        print("to stderr", file=sys.stderr)
    with silenced(False):
        print("kept")
    out, err = capfd.readouterr()
    assert out == "kept\n" and err == ""


# ------------------------------------------------------------------ a residual is judged by the error it implies
class _Fixed(QPSolver):
    """An adapter whose 'solver' returns a given point, duals and status: the checks on their own."""

    name = "fixed"

    def __init__(self, problem: QPProblem, z, y=None, ok: bool = True, status: str = "solved"):
        self.checker = AnswerChecker(problem, PRIMAL_TOLERANCE["default"].value, name=self.name)
        self.answer = np.asarray(z, dtype=float), None if y is None else np.asarray(y, dtype=float), ok, status

    def solve(self, q=None, l=None, u=None):
        self.checker.take(q, l, u)
        z, y, ok, status = self.answer
        return self.checker.finish(z, y, status=status, ok=ok, iterations=3, solve_time=0.0)

    @property
    def _A_ineq(self):  # the checker's block of inequality rows, as the tests inspect it
        return self.checker._A_ineq

    def _complementarity(self, z, y, mu):
        return self.checker._complementarity(z, y, mu)


#: Eigenvectors of the ill-conditioned 2 x 2 QP below: weak (curvature 1e-3) and stiff (1e3).
_V = np.array([[0.6, -0.8], [0.8, 0.6]])


def _ill_conditioned_2x2() -> tuple[QPProblem, np.ndarray]:
    """``P = V diag(1e-3, 1e3) V'``, ``||q|| = 50``, one inactive bound; returns the QP and ``z* = -P^-1 q``."""
    P = _V @ np.diag([1e-3, 1e3]) @ _V.T
    q = np.array([40.0, -30.0])  # = -50 x the stiff eigenvector, so z* = 0.05 x that vector
    problem = QPProblem(sp.csc_matrix(P), q, sp.csc_matrix([[1.0, 0.0]]), np.array([-1.0]), np.array([1.0]))
    return problem, 0.05 * _V[:, 1]


def test_a_small_residual_along_a_weak_direction_is_refused_by_the_error_it_implies():
    """The finding: a stationarity residual of 1e-7 is 'small' against ||q|| = 50, but on a curvature of
    1e-3 it means an error of 1e-4. The relative test used to accept it; the error estimate refuses it."""
    problem, z_star = _ill_conditioned_2x2()
    delta = 1e-4 * _V[:, 0]  # along the weak eigenvector: residual P delta = 1e-7
    with pytest.raises(SolverError, match="inaccurate") as info:
        _Fixed(problem, z_star + delta, y=[0.0]).solve()
    record = info.value.record
    assert not record.success and record.status == "solved"
    assert record.dual_residual == pytest.approx(1e-3 * np.abs(delta).max(), rel=1e-6)
    # the bound ||r|| / mu = 1e-4 is above the tolerance, so the error was measured: |delta|_inf
    assert record.error_estimate == pytest.approx(np.abs(delta).max(), rel=1e-6)
    pattern = (
        r"distance 8e-05 to the KKT point of its active set, plus that point's own error bound [0-9.e+-]+, "
        r"> tolerance 1e-06 .*curvature mu = 0.001"
    )
    assert re.match(pattern, record.rejection), record.rejection
    assert record.rejection in str(info.value)
    small = _Fixed(problem, z_star + 1e-7 * _V[:, 0], y=[0.0]).solve()  # error 1e-7: within the tolerance
    assert small.record.success
    # the bound ||r||_2 / mu, exact along this direction, plus the rounding floor of r = Pz + q with
    # |q| = 50 on mu = 1e-3: sqrt(2) sqrt(k) eps (||P|| ||z|| + ||q||) / mu ~ 5e-11
    assert 0.999e-7 <= small.record.error_estimate <= 1e-7 + 1e-10


def test_a_residual_along_a_stiff_direction_is_measured_against_the_kkt_point_not_refused():
    """The worst-direction bound ||r|| / mu (here 1e-4) is not the error when r lies along a stiff
    direction: the check then measures the distance to the KKT point of the active set (here 1e-10)."""
    problem, z_star = _ill_conditioned_2x2()
    z = z_star + 1e-10 * _V[:, 1]  # residual 1e3 x 1e-10 = 1e-7, as above, but the error is 1e-10
    sol = _Fixed(problem, z, y=[0.0]).solve()
    assert sol.record.success and np.array_equal(sol.z, z)  # the solver's own answer is returned, unaltered
    # the distance to the KKT point, |z - z*|_inf = 1e-10 x 0.8, plus that point's own error bound: its
    # rounding floor sqrt(nz) sqrt(k) eps (||P|| ||z|| + ||q||) / mu ~ 5e-11 on this condition-1e6 problem
    distance = 1e-10 * np.abs(_V[:, 1]).max()
    assert 0.95 * distance <= sol.record.error_estimate <= distance + 1e-10


def test_a_stationary_point_with_a_wrong_signed_multiplier_is_refused_even_with_a_zero_residual():
    """A polish on a wrongly guessed active set gives a point whose stationarity residual is at rounding
    level (OSQP reports it as such) but whose multiplier points at the wrong side: here z = 2 held at its
    upper bound by y = -1 for min 1/2 (z - 1)^2, whose minimiser z* = 1 is interior. The complementarity
    term of the estimate (drop the multiplier: |y| ||a|| / mu = 1) refuses it; the residual alone would not
    (before the term was added to the per-step path, this point was accepted)."""
    problem = QPProblem(
        sp.csc_matrix([[1.0]]), np.array([-1.0]), sp.csc_matrix([[1.0]]), np.array([-5.0]), np.array([2.0])
    )
    z, y = np.array([2.0]), np.array([-1.0])
    assert problem.P @ z + problem.q + problem.A.T @ y == pytest.approx(0.0)  # stationary, feasible
    with pytest.raises(SolverError, match="inaccurate") as info:
        _Fixed(problem, z, y).solve()
    record = info.value.record
    # the bound (1) exceeded the tolerance, so the error was measured: the KKT point of the corrected
    # active set is z* = 1, at distance 1, the true error
    assert record.error_estimate == pytest.approx(1.0)
    assert record.rejection.startswith("distance 1 to the KKT point"), record.rejection
    right = _Fixed(problem, [1.0], [0.0]).solve()  # the minimiser, no multiplier
    assert right.record.success and right.record.error_estimate <= 1e-15  # the rounding floor of r only


def test_the_complementarity_term_is_the_same_for_dense_and_large_sparse_constraint_blocks():
    """The per-step check multiplies a large sparse block of A as CSR; its term must be the formula's
    max_i min(|y_i| ||a_i|| / mu, g_i, sqrt(|y_i| g_i / mu)), computed here densely from scratch."""
    rng = np.random.default_rng(11)
    n, m = 200, 300
    A = sp.random(m, n, density=0.02, random_state=3, format="csc") + sp.eye(m, n, format="csc")
    z = rng.standard_normal(n)
    Az = A @ z
    l, u = Az - rng.uniform(0, 1e-3, m), Az + rng.uniform(0, 1e-3, m)
    u[:20] = np.inf  # absent sides: a multiplier there costs its whole weight
    y = rng.standard_normal(m) * (rng.uniform(size=m) < 0.3)
    problem = QPProblem(sp.eye(n, format="csc"), np.zeros(n), A, l, u)
    solver = _Fixed(problem, z, y)
    mu = 0.5
    gap = np.where(y > 0, u - Az, np.where(y < 0, Az - l, 0.0))
    norms = np.linalg.norm(A.toarray(), axis=1)
    with np.errstate(invalid="ignore"):
        terms = np.minimum(np.minimum(np.abs(y) * norms / mu, gap), np.sqrt(np.abs(y) * gap / mu))
    expected = float(np.nanmax(np.where(y != 0, terms, 0.0)))
    assert isinstance(solver._A_ineq, sp.csr_matrix)  # the CSR branch is the one exercised
    assert solver._complementarity(z, y, mu) == pytest.approx(expected, rel=1e-12)
    dense = _Fixed(QPProblem(problem.P, problem.q, A[:50], l[:50], u[:50]), z, y[:50])
    assert isinstance(dense._A_ineq, np.ndarray)  # a small block stays dense, same formula
    assert dense._complementarity(z, y[:50], mu) == pytest.approx(
        float(np.nanmax(np.where(y[:50] != 0, terms[:50], 0.0))), rel=1e-12
    )


def test_a_failed_solve_names_every_failed_check_with_its_numbers():
    """'failed: status Optimal' said nothing: the solver's own verdict and the checks are both named."""
    problem, _ = _ill_conditioned_2x2()
    with pytest.raises(SolverError) as info:
        _Fixed(problem, [5.0, 0.0], ok=False, status="Optimal").solve()
    message = str(info.value)
    assert "the solver reports no success (status 'Optimal' after 3 iterations)" in message
    assert re.search(r"constraint violation 4 > tolerance 1e-07 x max\(1, \|\|Az\|\|_inf\) = 5e-07", message)
    assert info.value.record.rejection in message


@pytest.mark.parametrize("name", ["qpsolvers:highs", "casadi:highs"])
def test_highs_refusals_name_the_check_and_its_numbers(name):
    """HiGHS on the bounded one-step QP of example B with a tight dual tolerance: the message says which
    check failed and by how much, not only HiGHS's own (fine) status."""
    if name not in SOLVERS:
        pytest.skip(f"{name} is not installed")
    plant, x0 = paper_example("B")
    stage = build_one_step_qp(plant, "tikhonov").stages[0]
    q, l, u = stage.vectors(np.concatenate([x0, np.zeros(stage.q_map.shape[1] - x0.size)]))
    with pytest.raises(SolverError) as info:
        make_solver(name, stage.problem, {"dual_tolerance": 1e-9}).solve(q=q, l=l, u=u)
    record = info.value.record
    assert record.status in ("solved", "Optimal")  # HiGHS itself was content
    assert re.match(
        r"(estimated error of z|distance) [0-9.e+-]+ (to the KKT point of its active set, plus that point's own "
        r"error bound [0-9.e+-]+, )?> tolerance 1e-09",
        record.rejection,
    ), record.rejection
    assert record.rejection in str(info.value)


def test_curvature_is_the_smallest_eigenvalue_of_p_on_the_free_directions(monkeypatch):
    rng = np.random.default_rng(7)
    M = rng.standard_normal((6, 6))
    P = M @ M.T + 1e-2 * np.eye(6)
    A_eq = rng.standard_normal((2, 6))
    Z = sla.null_space(A_eq)  # an SVD: another route to ker A_eq than curvature()'s pivoted QR
    mu = np.linalg.eigvalsh(Z.T @ P @ Z)[0]
    assert curvature(P, A_eq) == pytest.approx(mu, rel=TOL["curvature"])
    assert curvature(P, np.vstack([A_eq, 2.0 * A_eq[0]])) == pytest.approx(mu, rel=TOL["curvature"])  # dependent
    assert curvature(P) == pytest.approx(np.linalg.eigvalsh(P)[0], rel=TOL["curvature"])
    assert curvature(P, A_eq) >= curvature(P)  # equality rows only remove directions
    singular = np.diag([0.0, 1.0, 2.0])
    assert curvature(singular) == 0.0  # the minimiser is not unique: no error bound
    assert curvature(singular, np.array([[1.0, 0.0, 0.0]])) == pytest.approx(1.0)  # pinned by the row
    assert curvature(singular, np.eye(3)) == math.inf  # no free direction
    monkeypatch.setattr(checks, "CURVATURE_MAX_VARIABLES", 2)
    assert math.isnan(curvature(singular))  # too large: not computed


def _ill_conditioned_mpc():
    """The condensed MPC QP of a random plant n = 10, nu = 12, ny = 11, d = 2, N = 10 with the benchmarks'
    cost ||y||^2 + 1e-3 ||u||^2 and |u| <= 0.05 (Hessian condition ~1e7, curvature 2e-3), and a generator
    of step data."""
    rng = np.random.default_rng(20)
    plant = random_plant(rng, 10, 12, 11, delay=2)
    N = 10
    qp = condensed_qp(PredictionModel(plant, N), mpc_weights(plant, 1.0, 1e-3, 0.0), mpc_bounds(plant, -0.05, 0.05))
    zero_ref = np.zeros((N, plant.ny))

    def vectors():
        x, u_past = 0.3 * rng.standard_normal(plant.n), 0.02 * rng.standard_normal((1, plant.nu))
        return qp.vectors(qp.theta(x, u_past, zero_ref, u_past[0]))

    return qp, vectors


def test_osqp_solved_but_inaccurate_on_an_ill_conditioned_mpc_is_refined_to_the_exact_answer():
    """The finding: OSQP at the package's settings says 'solved' (polish successful) and is 4e-6 off DAQP's
    exact answer, its dual residual 1e-8 being 'small'; the adapter refuses that point and returns the
    KKT point of its active set instead."""
    qp, vectors = _ill_conditioned_mpc()
    q, l, u = vectors()
    problem = QPProblem(qp.problem.P, q, qp.problem.A, l, u)  # set up with the step's data, as a bare loop
    exact = make_solver("qpsolvers:daqp", problem).solve()
    bare = osqp.OSQP()
    bare.setup(sp.triu(problem.P, format="csc"), q, problem.A, l, u, **OSQP_DEFAULTS)
    with silenced():
        raw = bare.solve(raise_error=False)
    assert raw.info.status == "solved"
    assert np.abs(raw.x - exact.z).max() > TOL["mpc_agreement"]  # seen: 4.0e-6, polished, dual_res 1e-8
    sol = make_solver("osqp", problem).solve()
    assert np.abs(sol.z - exact.z).max() <= TOL["refined"]
    assert sol.record.success and "refined on its active set" in sol.record.status
    assert sol.record.error_estimate <= DUAL_TOLERANCE["default"].value


def test_absent_bounds_are_clipped_where_osqp_clips_them():
    """The adapter hands OSQP the bounds clipped at BOUND_CLIP, as OSQP's own update clips at OSQP_INFTY."""
    assert contract.BOUND_CLIP == float(osqp.constant("OSQP_INFTY"))


def test_osqp_runs_a_first_pass_unless_the_caller_chose_the_accuracy():
    problem = _generic_qp()
    assert make_solver("osqp", problem).first_pass == OSQP_FIRST_PASS
    assert OSQP_FIRST_PASS["eps_abs"] > OSQP_DEFAULTS["eps_abs"]  # a first pass is a cheaper one
    for options in ({"first_pass": False}, {"eps_abs": 1e-6}, {"eps_rel": 1e-8}, {"polishing": False}):
        assert make_solver("osqp", problem, options).first_pass is None, options
    partial = make_solver("osqp", problem, {"check_termination": 10})  # the caller's value holds in both passes
    assert "check_termination" not in partial.first_pass and partial.settings["check_termination"] == 10
    with pytest.raises(InvalidParameterError, match="first_pass"):
        make_solver("osqp", problem, {"first_pass": "yes"})


def test_a_refused_first_pass_is_solved_again_at_the_accurate_settings():
    """On the ill-conditioned MPC QP (curvature 2e-3) ADMM stopped at eps 1e-4 leaves a point the checks
    refuse; the adapter solves again, warm started, at the accurate settings, and says so. The answer
    matches DAQP's exact one as closely as a single accurate pass does."""
    qp, vectors = _ill_conditioned_mpc()
    q, l, u = vectors()
    problem = QPProblem(qp.problem.P, q, qp.problem.A, l, u)
    exact = make_solver("qpsolvers:daqp", problem).solve()
    two = make_solver("osqp", problem).solve()
    one = make_solver("osqp", problem, {"first_pass": False}).solve()
    assert "at the accurate settings, the first pass being refused" in two.record.status, two.record.status
    assert "first pass" not in one.record.status
    for sol in (two, one):
        assert sol.record.success and np.abs(sol.z - exact.z).max() <= TOL["refined"]


def test_the_first_pass_cuts_the_iterations_of_example_c_mpc_with_the_same_inputs():
    """The reason for the first pass, as a count (not a timing): example C's MPC (N = 20, R = 1e-3,
    |u| <= 0.05) over a disturbed closed loop needs far fewer OSQP iterations, and every input agrees
    with the one-pass controller (both are checked against the same tolerance)."""
    plant, x0 = paper_example("C")
    rng = np.random.default_rng(4)
    kwargs = dict(Q=1.0, R=1e-3, R_delta=0.0, u_min=-0.05, u_max=0.05, formulation="sparse", solver="osqp")
    two, one = MPC(plant, 20, **kwargs), MPC(plant, 20, solver_options={"first_pass": False}, **kwargs)
    counts = {"two": 0, "one": 0}
    x, u_hist = np.array(x0, dtype=float), np.zeros((plant.delay - 1, plant.nu))
    at_bound = 0
    for _ in range(30):
        u2, u1 = two.control(x, u_hist), one.control(x, u_hist)
        counts["two"] += two.last_record.iterations
        counts["one"] += one.last_record.iterations
        assert np.abs(u2 - u1).max() <= TOL["mpc_agreement"]
        at_bound += bool(np.any(np.abs(u1) >= 0.05 * (1 - 1e-9)))
        x = plant.A @ x + plant.B @ u_hist[-1] + 6.0 * rng.standard_normal(plant.n)
        u_hist = np.vstack([u1[None, :], u_hist[:-1]])
    assert at_bound >= 5  # the bounds are active in a good share of the steps
    assert counts["two"] < 0.6 * counts["one"], counts  # seen: 38 against 182 per step


def test_the_public_osqp_path_gives_the_same_answers_and_records(monkeypatch):
    """Per step the adapter calls the compiled object inside osqp.OSQP (osqp_shim); where the shim's version
    guard refuses it, OSQP's public update/solve. Both paths: same answers, same records, refinement and
    errors included."""
    generic = _generic_qp()
    l_inf, u_inf = generic.l.copy(), generic.u.copy()
    l_inf[0] = u_inf[0] = 5.0  # infeasible, as in test_infeasible_constraints_raise_with_a_record
    u_inf[3] = 1.0
    wide = QPProblem(generic.P, generic.q, generic.A, np.full(5, -10.0), np.full(5, 10.0))  # no active set
    mpc, vectors = _ill_conditioned_mpc()
    mpc_steps = [dict(zip("qlu", vectors())) for _ in range(2)]
    cases = [
        (
            generic,
            [{}, {"q": np.array([2.0, -1.0, 0.5])}, {}, {"l": l_inf, "u": u_inf}, {"l": generic.l, "u": generic.u}],
        ),
        (wide, [{}, {"q": np.array([0.3, 0.2, -0.1])}]),
        (mpc.problem, mpc_steps),
    ]
    statuses = []
    for problem, steps in cases:
        fast = make_solver("osqp", problem)
        with monkeypatch.context() as patch:
            patch.setattr(osqp_shim, "VERSION_SUPPORTED", False)  # the shim's switch: an osqp it does not know
            public = make_solver("osqp", problem)
        assert fast._calls.direct  # the compiled path is really the one exercised by `fast`
        assert not public._calls.direct
        for step in steps:
            outcomes = []
            for solver in (fast, public):
                try:
                    sol = solver.solve(**step)
                    outcomes.append((sol.z, sol.dual, sol.record, None))
                except SolverError as exc:
                    outcomes.append((None, None, exc.record, type(exc)))
            (z1, y1, r1, e1), (z2, y2, r2, e2) = outcomes
            assert e1 is e2
            if z1 is not None:
                np.testing.assert_array_equal(z1, z2)
                np.testing.assert_array_equal(y1, y2)
            for field in ("status", "success", "iterations", "rejection", "raw"):
                assert getattr(r1, field) == getattr(r2, field), field
            for field in ("objective", "primal_residual", "dual_residual", "error_estimate"):
                a, b = getattr(r1, field), getattr(r2, field)
                assert a == b or (math.isnan(a) and math.isnan(b)), field
            statuses.append(r1.status)
    assert any("refined by a Newton step" in s for s in statuses)
    assert any("primal infeasible" in s for s in statuses)


def test_the_osqp_shim_guards_the_compiled_path_by_version_and_layout(monkeypatch):
    """The compiled object is used only for the osqp major version the shim knows, and only when the object
    has the calls the adapter makes; otherwise the public OSQP.update/solve."""
    assert osqp_shim._major("1.1.3") == 1 and osqp_shim._major("2.0.0rc1") == 2 and osqp_shim._major("dev") is None
    assert osqp_shim.VERSION_SUPPORTED == (osqp_shim._major(osqp.__version__) == osqp_shim.SUPPORTED_MAJOR)
    problem = _generic_qp()
    bare = osqp.OSQP()
    assert isinstance(osqp_shim.osqp_calls(bare), osqp_shim.PublicCalls)  # not set up: no compiled object yet
    bare.setup(sp.triu(problem.P, format="csc"), problem.q, problem.A, problem.l, problem.u, **OSQP_DEFAULTS)
    assert isinstance(osqp_shim.osqp_calls(bare), osqp_shim.CompiledCalls)
    monkeypatch.setattr(osqp_shim, "VERSION_SUPPORTED", False)
    assert isinstance(osqp_shim.osqp_calls(bare), osqp_shim.PublicCalls)


def test_the_osqp_shim_paths_give_identical_solutions():
    """The two paths of osqp_shim on twin OSQP objects: the same x, y and info after each update and solve."""
    mpc, vectors = _ill_conditioned_mpc()
    generic = _generic_qp()
    cases = [
        (generic, [(generic.q, generic.l, generic.u), (np.array([2.0, -1.0, 0.5]), None, None)]),
        (mpc.problem, [vectors() for _ in range(3)]),
    ]
    for problem, steps in cases:
        twins = []
        for _ in range(2):
            solver = osqp.OSQP()
            solver.setup(sp.triu(problem.P, format="csc"), problem.q, problem.A, problem.l, problem.u, **OSQP_DEFAULTS)
            twins.append(solver)
        compiled, public = osqp_shim.osqp_calls(twins[0]), osqp_shim.PublicCalls(twins[1])
        assert compiled.direct and not public.direct
        for q, l, u in steps:
            clip = contract.BOUND_CLIP
            l = None if l is None else np.maximum(l, -clip)
            u = None if u is None else np.minimum(u, clip)
            results = []
            for calls in (compiled, public):
                calls.update(q=q, l=l, u=u)
                with silenced():
                    calls.solve()
                results.append(calls.result())
            (x1, y1, info1), (x2, y2, info2) = results
            np.testing.assert_array_equal(x1, x2)
            np.testing.assert_array_equal(y1, y2)
            for field in ("status", "status_val", "status_polish", "iter", "obj_val", "prim_res", "dual_res"):
                assert getattr(info1, field) == getattr(info2, field), field


# ------------------------------------------------------------------ solvers' own reports
def test_daqp_and_hpipm_exit_codes_are_spelled_out_and_infeasibility_is_certified():
    text, infeasible = _status_text("daqp", "-1", "SOLVER_RET_UNKNOWN", False)
    assert infeasible and "daqp exit flag -1 (infeasible)" in text
    text, infeasible = _status_text("daqp", "-4", "SOLVER_RET_LIMITED", False)
    assert not infeasible and "iteration limit" in text and "SOLVER_RET_LIMITED" in text
    text, infeasible = _status_text("hpipm", "4", "SOLVER_RET_UNKNOWN", False)
    assert infeasible and "inconsistent equality constraints" in text
    text, infeasible = _status_text("hpipm", "2", "SOLVER_RET_UNKNOWN", False)
    assert not infeasible and "minimum step length" in text  # not a certificate
    text, infeasible = _status_text("highs", "Optimal", "SOLVER_RET_UNKNOWN", False)
    assert not infeasible and text == "Optimal (CasADi reports no success: SOLVER_RET_UNKNOWN)"
    assert _status_text("highs", "Infeasible", "SOLVER_RET_UNKNOWN", False)[1]
    assert not _status_text("daqp", "1", "SOLVER_RET_SUCCESS", True)[1]  # a success never is
    assert set(DAQP_EXIT_FLAGS) >= {2, 1, -1, -2, -3, -4, -5, -6} and set(HPIPM_STATUS) == {0, 1, 2, 3, 4}


def _unconstrained_problems():
    P, q = np.diag([2.0, 4.0, 1.0]), np.array([1.0, -1.0, 0.5])
    no_rows = QPProblem(sp.csc_matrix(P), q, sp.csc_matrix((0, 3)), np.zeros(0), np.zeros(0))
    free_rows = QPProblem(
        sp.csc_matrix(P), q, sp.csc_matrix([[1.0, 1.0, 0.0]]), np.array([-np.inf]), np.array([np.inf])
    )
    return (no_rows, free_rows), -q / np.diag(P)


@pytest.mark.parametrize("backend", sorted(LSQR_BYPASS & set(qpsolvers.available_solvers)))
def test_unconstrained_qps_are_solved_by_the_named_backend_not_scipys_lsqr(backend, monkeypatch, capfd):
    """qpsolvers hands an unconstrained QP to SciPy's LSQR instead of these backends; the adapter makes the
    named backend run (its LSQR fallback is made to fail here), and nothing reaches the console."""

    def lsqr_called(problem):
        raise AssertionError(f"qpsolvers used SciPy's LSQR instead of {backend}")

    monkeypatch.setattr(importlib.import_module(f"qpsolvers.solvers.{backend}_"), "solve_unconstrained", lsqr_called)
    problems, z_star = _unconstrained_problems()
    for problem in problems:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a warning reaching the user fails the test
            sol = make_solver(f"qpsolvers:{backend}", problem).solve()
        np.testing.assert_allclose(sol.z, z_star, rtol=0, atol=expected_accuracy(f"qpsolvers:{backend}").value)
        assert "LSQR" not in sol.record.status and sol.record.success
        assert np.isfinite(sol.record.error_estimate)  # judged: no rows means no duals are needed
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_an_lsqr_answer_is_labelled_as_such(monkeypatch, capfd):
    """Should qpsolvers bypass a backend the adapter does not know of, the record says who solved."""
    if "clarabel" not in qpsolvers.available_solvers:
        pytest.skip("clarabel is not installed")
    monkeypatch.setattr(qpsolvers_solver, "LSQR_BYPASS", frozenset())
    problems, z_star = _unconstrained_problems()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            sol = make_solver("qpsolvers:clarabel", problems[0]).solve()
        except SolverError as exc:  # LSQR's accuracy (1e-6 by default) may not pass the checks
            sol = None
            record = exc.record
    record = sol.record if sol is not None else record
    assert record.status.startswith("solved by SciPy LSQR (qpsolvers bypasses clarabel for unconstrained QPs)")
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_osqp_records_keep_its_status_codes_as_plain_ints_on_every_path():
    """OSQP 1.x reports ``status_val`` as an IntEnum on one path and an int on the other; records hold ints."""
    from perfect_control import MPC, OneStepQP, paper_example

    plant, x0 = paper_example("C")
    runs = [
        OneStepQP(plant, solver="osqp"),
        OneStepQP(plant, u_min=-0.01, u_max=0.01, solver="osqp"),
        MPC(plant, horizon=5, solver="osqp"),
    ]
    for controller in runs:
        controller.control(x0)
        records = getattr(controller, "last_records", None) or [controller.last_record]
        for record in records:
            assert {type(v) for v in record.raw.values()} == {int}, record.raw
