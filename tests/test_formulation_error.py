"""The formulation's own error, reported apart from the solver's, and never called the law's.

The normal equations ``M'M u = M'r`` are solved as posed: a solver's error estimate (of the QP
as posed) can be 0 while the answer is far from the law, because ``M'M`` squares cond(CB). The
oracle is the law (numpy pinv through the skeleton factors) and numpy's Tikhonov solve.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import near_singular_plant

from perfect_control import OneStepQP, PerfectControl, Plant, compare_at_states, paper_example
from perfect_control.analysis.verdicts import AGREES, FORMULATION_LOSES_ACCURACY, AgreementTolerance
from perfect_control.errors import SolverError
from perfect_control.qp.one_step_problem import FORMULATION_ERROR
from perfect_control.solvers import available_solvers

#: A solver that accepts the near-singular normal equations here (OSQP and DAQP refuse them, by name).
NE_SOLVERS = [s for s in ("casadi:qpoases", "qpsolvers:clarabel") if s in available_solvers()]


def _states(plant: Plant, count: int = 6):
    rng = np.random.default_rng(5)
    return [(rng.standard_normal(plant.n), None, rng.standard_normal(plant.ny)) for _ in range(count)]


@pytest.mark.parametrize("solver", NE_SOLVERS)
def test_normal_equations_report_a_formulation_error_the_solver_estimate_does_not_see(solver):
    plant = near_singular_plant()
    law = PerfectControl(plant)
    qp = OneStepQP(plant, "normal-equations", solver)
    worst, seen = 0.0, []
    for x, _, y_ref in _states(plant):
        u = qp.control(x, None, y_ref)
        step = qp.last_step
        error = np.linalg.norm(u - law.control(x, None, y_ref))
        assert step.u is u and step.records == qp.last_records
        assert error <= step.formulation_error_bound + step.error_estimate  # the bound holds (numpy oracle)
        seen.append((error, step.error_estimate, step.formulation_error_bound))
        worst = max(worst, error)
    # the solver certifies its QP to ~0 while the answer is off the law by far more than that
    assert max(e for _, e, _ in seen) <= 1e-9 < worst
    assert step.formulation_bound_reason == FORMULATION_ERROR["normal-equations"]


def test_the_exact_formulation_has_no_formulation_error_and_the_paper_plants_have_a_tiny_one(example):
    _, plant, x0 = example
    for formulation, most in (("min-norm", 0.0), ("normal-equations", 1e-12), ("least-squares", 1e-12)):
        qp = OneStepQP(plant, formulation)
        qp.control(x0, None, np.ones(plant.ny))
        assert 0.0 <= qp.last_step.formulation_error_bound <= most, formulation


def test_tikhonovs_bound_covers_its_bias_and_stays_below_the_documented_one():
    plant, x0 = paper_example("C")
    eps = 1e-3
    qp = OneStepQP(plant, "tikhonov", eps=eps)
    u = qp.control(x0, None, np.ones(3))
    M = plant.CB
    r = np.ones(3) - plant.free_response(x0)
    exact = np.linalg.solve(M.T @ M + eps * np.eye(4), M.T @ r)  # numpy's Tikhonov solve
    bias = np.linalg.norm(exact - np.linalg.pinv(M) @ r)
    sigma_r = np.linalg.svd(M, compute_uv=False)[1]
    bound = qp.last_step.formulation_error_bound
    assert bias <= bound <= 1.01 * eps * np.linalg.norm(r) / sigma_r**3
    assert np.linalg.norm(u - exact) <= 1e-6  # the solver's part is small: the bound is the formulation's


@pytest.mark.parametrize("solver", NE_SOLVERS)
def test_an_answer_beyond_its_formulation_bound_is_never_said_to_agree(solver):
    plant = near_singular_plant()
    qp = OneStepQP(plant, "normal-equations", solver)
    states = _states(plant)
    loose = AgreementTolerance(u_atol=1e-3, reason="loose enough for the measured difference")
    report = compare_at_states(plant, {"ne": qp, "mn": OneStepQP(plant, "min-norm", "osqp")}, states, tolerance=loose)
    ne, mn = report["ne"], report["mn"]
    assert ne.max_du <= 1e-3  # measured within the tolerance: old code called it "agrees"
    assert ne.formulation_error_bound > 1e-3
    assert ne.verdict == FORMULATION_LOSES_ACCURACY
    assert ne.note == f"formulation loses accuracy: bound {ne.formulation_error_bound:.2g} > tolerance 0.001"
    assert ne.note in str(report)
    assert mn.verdict == AGREES and mn.formulation_error_bound == 0.0 and not mn.note


def test_osqp_refuses_the_near_singular_normal_equations_by_name():
    plant = near_singular_plant()
    x, _, y_ref = _states(plant)[0]
    with pytest.raises(SolverError, match="osqp"):
        OneStepQP(plant, "normal-equations", "osqp").control(x, None, y_ref)


def test_a_disagreement_within_the_formulations_bound_is_the_formulations_and_beyond_it_stays_one():
    tol = AgreementTolerance(u_atol=1e-7, reason="the exact formulations' tolerance")
    within, beyond = (
        tol.formulation_verdict("disagrees", 1e-3, 1.0, 1e-5),
        tol.formulation_verdict("disagrees", 1e-3, 1.0, 1e-2),
    )
    assert within == (FORMULATION_LOSES_ACCURACY, "formulation loses accuracy: bound 0.001 > tolerance 1e-07")
    assert beyond == ("disagrees", within[1])  # the bound does not explain it: still a disagreement
    assert tol.formulation_verdict("disagrees", 1e-3, 1.0)[0] == "disagrees"  # NaN max_du refuses
    assert tol.formulation_verdict("disagrees", 1e-9, 1.0, 1e-5) == ("disagrees", "")  # bound within tolerance
