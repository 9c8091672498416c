"""diagnose(): ranks, case, theorem conditions, controllability, projector."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rng_for

from perfect_control import PAPER_EXAMPLES, InvalidParameterError, PerfectControl, Plant, paper_example, simulate
from perfect_control.core.random_plants import rank_deficient_plant, theorem_plant


def test_paper_examples_are_the_non_full_rank_theorem_case(example):
    name, plant, _ = example
    diag = plant.diagnose()
    assert (diag.rank_B, diag.rank_C, diag.rank_CB) == (2, 2, 2)
    assert diag.rank_CB == np.linalg.matrix_rank(plant.CB)
    assert not diag.full_rank and not diag.output_tracking
    assert diag.theorem_conditions and diag.deadbeat_guaranteed and diag.controllable
    assert np.allclose(diag.singular_values_CB, np.linalg.svd(plant.CB, compute_uv=False))
    assert diag.singular_values_CB[-1] < diag.rank_tolerance_CB < diag.singular_values_CB[1]
    assert np.allclose(diag.output_projector, plant.C @ np.linalg.pinv(plant.C), atol=1e-12)
    text = str(diag)
    assert "non-full rank" in text and "Theorem 2" in text and "yes" in text
    with pytest.raises(AttributeError):
        diag.rank_CB = 3  # frozen


def test_paper_example_sizes_and_names():
    sizes = {n: (p.nu, p.ny, p.delay) for n in PAPER_EXAMPLES for p, _ in [paper_example(n)]}
    assert sizes == {"A": (3, 4, 1), "B": (3, 3, 2), "C": (4, 3, 3)}
    plant, x0 = paper_example("paper-c")
    assert plant.name == "paper-c" and "nu = 4 > ny = 3" in plant.description
    assert np.array_equal(x0, [8.0, -6.0])
    with pytest.raises(InvalidParameterError, match="choose one of A, B, C"):
        paper_example("D")


def test_full_rank_right_invertible_case():
    plant = theorem_plant(rng_for(1), 3, 4, 3)
    diag = plant.diagnose()
    assert diag.full_rank and diag.output_tracking and diag.theorem_conditions
    assert "right-invertible" in diag.case
    assert np.allclose(diag.output_projector, np.eye(3))


def test_full_column_rank_case_is_not_tracking():
    rng = rng_for(2)
    plant = Plant(rng.standard_normal((4, 4)) * 0.3, rng.standard_normal((4, 2)), rng.standard_normal((3, 4)))
    diag = plant.diagnose()
    assert diag.full_rank and not diag.output_tracking
    assert "not right-invertible" in diag.case


def test_rank_deficient_plant_outside_theorem():
    plant = rank_deficient_plant(rng_for(3), 4, 3, 5, delay=2)
    diag = plant.diagnose()
    assert diag.rank_CB == 2 < min(plant.nu, plant.ny)
    assert not diag.theorem_conditions and not diag.deadbeat_guaranteed


def test_uncontrollable_plant_is_flagged():
    plant = Plant(np.diag([0.5, 0.7]), [[1.0], [0.0]], np.eye(2))
    assert not plant.diagnose().controllable


def test_tolerance_override_moves_the_rank_decision():
    plant = Plant(np.eye(2) * 0.5, np.diag([1.0, 1e-9]), np.eye(2))
    assert plant.diagnose().rank_CB == 2
    diag = plant.diagnose(tol=1e-6)
    assert diag.rank_CB == 1 and diag.rank_tolerance_CB == 1e-6 and not diag.full_rank


def test_rank_decision_margin_flags_close_calls():
    clear = Plant(np.eye(2) * 0.5, np.diag([1.0, 0.0]), np.eye(2)).diagnose()
    assert clear.rank_CB == 1 and clear.rank_decision_margin > 1e10  # an exact zero: 1 / tol
    tol = 2 * np.finfo(float).eps  # the default threshold for a 2 x 2 CB with sigma_max = 1
    close = Plant(np.eye(2) * 0.5, np.diag([1.0, 1.5 * tol]), np.eye(2)).diagnose()
    assert close.rank_CB == 2 and 1.0 < close.rank_decision_margin < 2.0
    assert "close call" in str(close) and "close call" not in str(clear)


def test_a_constant_reference_settles_at_its_projection_only_when_rank_cb_equals_rank_c():
    """The counterexample: example B's A and C with a rank-1 B, rank CB = 1 < rank C = 2.

    y(k+d) = M M^+ y_ref + (I - M M^+) f(k): the second term stays when range(CB) != range(C). A long
    rollout (the loop's poles are inside 0.02, so 400 steps settle to rounding) is the oracle.
    """
    base, x0 = paper_example("B")
    plant = Plant(base.A, np.outer([1.0, 0.5], [0.5, -0.3, 0.8]), base.C, base.delay)
    diag = plant.diagnose()
    assert (diag.rank_C, diag.rank_CB) == (2, 1) and not diag.settles_at_projection
    assert "not in general (rank CB < rank C)" in str(diag)
    y_ref = np.ones(3)
    traj = simulate(plant, PerfectControl(plant), x0, 400, y_ref=y_ref)
    settled = traj.y[-1]
    assert np.abs(traj.y[-1] - traj.y[-2]).max() <= 1e-12  # it has settled
    onto_C = plant.C @ np.linalg.pinv(plant.C) @ y_ref  # numpy's pinv as the oracle of both projectors
    onto_CB = plant.CB @ np.linalg.pinv(plant.CB) @ y_ref
    assert np.linalg.norm(settled - onto_C) > 1.0  # seen: 1.69
    assert np.linalg.norm(settled - onto_CB) > 4e-3  # seen: 4.2e-3
    for name in PAPER_EXAMPLES:  # rank CB = rank C = 2: the projection holds (tests/test_law.py checks it)
        assert paper_example(name)[0].diagnose().settles_at_projection
