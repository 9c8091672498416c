"""The steady state of the law for a constant reference, and the target-calculation variant (issue #12, item 4)."""

import numpy as np
import pytest

from perfect_control import (
    PAPER_EXAMPLES,
    InvalidParameterError,
    PerfectControl,
    Plant,
    RankConditionError,
    SteadyState,
    paper_example,
    simulate,
    steady_state,
)
from perfect_control.core.steady_state import static_gain


def _counterexample():
    plant, x0 = paper_example("B")
    return Plant(plant.A, np.outer([1.0, 0.5], [0.5, -0.3, 0.8]), plant.C, plant.delay), x0


def _cases():
    cases = [(name, *paper_example(name)) for name in PAPER_EXAMPLES]
    return cases + [("counterexample", *_counterexample())]


CASES = _cases()
IDS = [c[0] for c in CASES]


def _reference(plant):
    return np.linspace(1.0, -1.0, plant.ny) + 0.3


@pytest.mark.parametrize("reference", ["paper", "steady-state"])
@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_the_steady_state_is_where_a_long_rollout_settles(case, reference):
    _, plant, x0 = case
    r = _reference(plant)
    run = simulate(plant, PerfectControl(plant, reference=reference), x0, 400, y_ref=r)
    s = steady_state(plant, r, reference=reference)
    assert isinstance(s, SteadyState) and s.stable and s.spectral_radius < 1
    np.testing.assert_allclose(run.x[-1], s.x, atol=1e-9)
    np.testing.assert_allclose(run.u[-1], s.u, atol=1e-9)
    np.testing.assert_allclose(run.y[-1], s.y, atol=1e-9)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_the_fixed_point_satisfies_the_plant_and_the_law(case):
    _, plant, _ = case
    r = _reference(plant)
    s = steady_state(plant, r)
    np.testing.assert_allclose(s.x, plant.A @ s.x + plant.B @ s.u, atol=1e-12)
    law = PerfectControl(plant)
    u_past = np.tile(s.u, (plant.delay - 1, 1))
    np.testing.assert_allclose(law.control(s.x, u_past, r), s.u, atol=1e-12)
    np.testing.assert_allclose(s.y, plant.C @ s.x, atol=1e-15)


@pytest.mark.parametrize("case", CASES[:3], ids=IDS[:3])
def test_rank_cb_equal_rank_c_settles_at_the_projection_from_k_d(case):
    _, plant, x0 = case
    r = _reference(plant)
    run = simulate(plant, PerfectControl(plant), x0, 10, y_ref=r)
    projection = plant.C @ np.linalg.pinv(plant.C) @ r
    np.testing.assert_allclose(run.y[plant.delay :], np.tile(projection, (11 - plant.delay, 1)), atol=1e-12)
    np.testing.assert_allclose(steady_state(plant, r).y, projection, atol=1e-12)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_the_target_variant_settles_at_the_best_constant_output(case):
    _, plant, x0 = case
    r = _reference(plant)
    G1 = static_gain(plant)
    best = G1 @ np.linalg.lstsq(G1, r, rcond=None)[0]
    run = simulate(plant, PerfectControl(plant, reference="steady-state"), x0, 400, y_ref=r)
    np.testing.assert_allclose(run.y[-1], best, atol=1e-9)
    np.testing.assert_allclose(run.u[-1], np.linalg.pinv(G1) @ r, atol=1e-9)


@pytest.mark.parametrize("case", CASES[:3], ids=IDS[:3])
def test_under_theorem_2_the_two_references_settle_at_the_same_output(case):
    _, plant, x0 = case
    assert np.linalg.matrix_rank(plant.B) == np.linalg.matrix_rank(plant.C) == plant.n
    assert np.abs(np.linalg.eigvals(plant.A) - 1).min() > 1e-3
    r = _reference(plant)
    paper = simulate(plant, PerfectControl(plant), x0, 400, y_ref=r)
    target = simulate(plant, PerfectControl(plant, reference="steady-state"), x0, 400, y_ref=r)
    np.testing.assert_allclose(paper.y[-1], target.y[-1], atol=1e-9)


def test_on_the_counterexample_the_target_variant_is_no_worse_than_the_paper_law():
    plant, x0 = _counterexample()
    assert np.linalg.matrix_rank(plant.CB) < np.linalg.matrix_rank(plant.C)
    r = _reference(plant)
    paper = simulate(plant, PerfectControl(plant), x0, 400, y_ref=r)
    target = simulate(plant, PerfectControl(plant, reference="steady-state"), x0, 400, y_ref=r)
    e_paper, e_target = np.linalg.norm(paper.y[-1] - r), np.linalg.norm(target.y[-1] - r)
    assert e_target <= e_paper + 1e-12
    assert e_paper - e_target > 1e-6  # the paper law's settled output is not the best constant one


def test_an_unstable_loop_has_a_fixed_point_that_is_not_reached():
    # transmission zero at 2: a control zero of every right inverse
    plant = Plant(np.diag([0.5, 0.2]), [[1.0], [1.0]], [[1.0, -1.2]], 1)
    s = steady_state(plant, [1.0])
    assert not s.stable
    assert s.spectral_radius == pytest.approx(2.0)
    np.testing.assert_allclose(s.x, plant.A @ s.x + plant.B @ s.u, atol=1e-12)
    np.testing.assert_allclose(s.y, [1.0], atol=1e-12)


def test_no_unique_steady_state_is_refused():
    # a control zero at 1: Phi = diag(1, 0)
    plant = Plant(np.diag([1.0, 0.5]), [[0.0], [1.0]], [[0.0, 1.0]], 1)
    with pytest.raises(InvalidParameterError, match="no unique steady state"):
        steady_state(plant, [1.0])
    with pytest.raises(RankConditionError, match="pole at 1"):
        PerfectControl(plant, reference="steady-state")
    with pytest.raises(RankConditionError, match="pole at 1"):
        steady_state(plant, [1.0], reference="steady-state")


def test_bad_input_is_refused():
    plant, _ = paper_example("B")
    with pytest.raises(InvalidParameterError, match="reference must be one of"):
        PerfectControl(plant, reference="target")
    with pytest.raises(InvalidParameterError, match="reference must be one of"):
        steady_state(plant, [1.0, 0.0, 0.0], reference="best")
    with pytest.raises(ValueError):
        steady_state(plant, [1.0, 0.0])  # wrong length
    with pytest.raises(ValueError):
        steady_state(plant, [np.nan, 0.0, 0.0])


def test_the_result_is_frozen_and_the_default_is_the_paper_law():
    plant, _ = paper_example("A")
    s = steady_state(plant, np.ones(plant.ny))
    with pytest.raises(AttributeError):
        s.stable = False
    law = PerfectControl(plant)
    assert law.reference == "paper"
    np.testing.assert_array_equal(law.reference_gain, law.inverse)
