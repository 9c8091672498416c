"""Prioritised soft output bounds spend one QP on a step whose hard problem is feasible, two otherwise.

Oracle: the two-stage path at every step (``soft_stages="always"``), the
solution this package returned before the one-QP path existed, and the
hard-bounded MPC (``output_constraints="hard"``) where it is feasible.
"""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control import InvalidParameterError, paper_example, simulate
from perfect_control.mpc.controller import MPC

#: Closed-loop agreement of the two paths: both solve to the package's accurate OSQP defaults, and the
#: two-stage path widens the bounds by at most 1e-6 relative (RELAX_RELATIVE); measured ~1e-9.
AGREEMENT = 1e-6
OUTPUT_CASE = dict(horizon=10, Q=1, R=1e-3, R_delta=0.0, u_min=-0.05, u_max=0.05, y_min=-0.05, y_max=0.05)


def test_one_qp_while_feasible_two_when_not_and_the_same_loop():
    plant, x0 = paper_example("C")
    auto = MPC(plant, **OUTPUT_CASE)
    always = MPC(plant, **OUTPUT_CASE, soft_stages="always")
    a = simulate(plant, auto, 20 * x0, 25)
    b = simulate(plant, always, 20 * x0, 25)
    assert np.abs(a.u - b.u).max() <= AGREEMENT and np.abs(a.y - b.y).max() <= AGREEMENT
    one, two = auto.soft_counts["one_qp"], auto.soft_counts["two_qp"]
    assert one + two == 25 and two >= 1 and one >= 10  # infeasible at first, feasible later
    assert always.soft_counts == {"one_qp": 0, "two_qp": 25}


def test_feasible_steps_return_the_hard_solution():
    plant, x0 = paper_example("C")
    soft = MPC(plant, **OUTPUT_CASE)
    hard = MPC(plant, **OUTPUT_CASE, output_constraints="hard")
    a = simulate(plant, soft, x0, 15)
    b = simulate(plant, hard, x0, 15)
    assert soft.soft_counts["two_qp"] == 0
    assert np.abs(a.u - b.u).max() <= AGREEMENT
    assert soft.last_plan.violation_record is None


def test_bad_soft_stages_is_refused():
    plant, _ = paper_example("C")
    with pytest.raises(InvalidParameterError, match="soft_stages"):
        MPC(plant, 5, soft_stages="sometimes")
