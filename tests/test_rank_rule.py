"""The rank rule of CB: relative to the data CB is computed from, one decision everywhere.

A realisation whose ``CB`` is zero in exact arithmetic (a Wood-Berry column realised by
python-control/slycot is one) has a computed ``CB`` of rounding, ``sigma ~ 1e-16``. A threshold
relative to ``sigma_max(CB)`` counts that as rank 2 and the law divides by it. The plant here
is built without slycot: ``C B = 0`` exactly, then an orthogonal change of coordinates, so the
computed ``C B`` is rounding only.
"""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control import MPC, OneStepQP, PerfectControl, Plant, paper_example, simulate
from perfect_control.core.inverses import cb_rank, rank_rule
from perfect_control.errors import InvalidParameterError, NonFiniteError

EPS = np.finfo(float).eps


def zero_cb_plant(seed: int = 0) -> Plant:
    """n = 4, nu = ny = 2, d = 1: ``C B = 0`` exactly, in coordinates rotated by a random orthogonal Q."""
    rng = np.random.default_rng(seed)
    A = 0.5 * rng.standard_normal((4, 4))
    B = np.vstack([np.eye(2), np.zeros((2, 2))])
    C = np.hstack([np.zeros((2, 2)), np.eye(2)])
    Q, _ = np.linalg.qr(rng.standard_normal((4, 4)))
    return Plant(Q.T @ A @ Q, Q.T @ B, C @ Q, delay=1, name="CB = 0 rotated")


@pytest.mark.parametrize("seed", range(5))
def test_a_cb_zero_to_rounding_has_rank_0_and_the_law_gives_zero(seed):
    plant = zero_cb_plant(seed)
    s = np.linalg.svd(plant.CB, compute_uv=False)
    assert 0 < s[0] < 1e-15  # rounding, not zero
    assert np.linalg.matrix_rank(plant.CB) == 2  # the relative rule (the old one) counts rounding as rank 2
    diag = plant.diagnose()
    assert diag.rank_CB == 0 and "zero to rounding" in diag.case and "u = 0" in diag.case
    # the threshold is the data's: max(ny, n, nu) eps ||C|| ||B||, numpy norms as the oracle
    expected = 4 * EPS * np.linalg.norm(plant.C, 2) * np.linalg.norm(plant.B, 2)
    assert diag.rank_tolerance_CB == pytest.approx(expected, rel=1e-12)
    assert diag.rank_rule_CB == "4 eps ||C|| ||B||"
    text = str(diag)
    assert "4 eps ||C|| ||B||" in text and "sigma_r+1" in text and "margin" in text
    law = PerfectControl(plant)
    assert law.rank_decision.rank == 0 and not law.inverse.any()
    traj = simulate(plant, law, np.ones(4), 12, y_ref=[1.0, -1.0])
    assert not traj.u.any() and np.isfinite(traj.x).all()  # old code: gains ~1e16, |u| ~ 1e16 and growing


def test_the_one_step_qp_and_mpc_take_the_same_decision():
    plant = zero_cb_plant(0)
    qp = OneStepQP(plant)
    assert qp.problem.rank == 0
    np.testing.assert_array_equal(qp.control(np.ones(4)), np.zeros(2))  # old code: |u| = 4e17
    with pytest.raises(InvalidParameterError, match="not strictly convex"):
        MPC(plant, 1, R=0.0, R_delta=0.0)  # old code accepted a Hessian of 1e-32 as positive definite


def test_tol_overrides_the_rule_everywhere():
    plant = zero_cb_plant(0)
    assert plant.diagnose(tol=1e-40).rank_CB == 2
    assert np.abs(PerfectControl(plant, tol=1e-40).inverse).max() > 1e15  # what the user asked for
    assert OneStepQP(plant, tol=1e-40).problem.rank == 2


def test_the_paper_examples_keep_their_ranks_with_a_wide_margin(example):
    _, plant, _ = example
    decision = cb_rank(plant.C, plant.B)
    assert decision.rank == 2 == np.linalg.matrix_rank(plant.CB)
    assert decision.sigma_above > 1e12 * decision.tolerance > 1e12 * decision.sigma_below


def test_rank_rule_refuses_an_overflowed_matrix():
    big = np.full((2, 2), 1e200)
    with pytest.raises(NonFiniteError, match="CB = C B holds NaN or inf"):
        cb_rank(big, big)
    with pytest.raises(NonFiniteError, match="overflowed"):
        rank_rule(np.array([[np.inf]]))
    decision = rank_rule(np.diag([1.0, 1e-20]), scale=1.0)
    assert decision.rank == 1 and decision.rule == "2 eps x data scale 1"
    assert decision.sigma_above == 1.0 and decision.sigma_below == 1e-20


def test_paper_example_c_diagnosis_reports_the_decision():
    plant, _ = paper_example("C")
    diag = plant.diagnose()
    assert diag.rank_rule_CB == "4 eps ||C|| ||B||"
    assert diag.sigma_above_tolerance == pytest.approx(diag.singular_values_CB[1])
    assert diag.sigma_below_tolerance == pytest.approx(diag.singular_values_CB[2])
