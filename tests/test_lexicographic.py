"""Stage 2 of the bounded minimum-norm pair from stage 1's active set (qp.lexicographic), and accept_point.

Oracles, none of which uses the package's solvers or certificate:

- the exhaustive search of ``tests/test_box_least_squares.py`` over the ``3^nu``
  patterns (free, at the lower, at the upper bound; the free inputs by numpy
  ``pinv``): the shortest candidate with the optimal residual is the
  lexicographic solution;
- a KKT check of stage 2 written here: ``u + y_box + G' y_G = 0`` and every
  box multiplier pointing at its side.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from test_box_least_squares import CASES as BOX_CASES
from test_box_least_squares import _brute_force, _plant, _residuals

from perfect_control import OneStepQP
from perfect_control.errors import InvalidParameterError
from perfect_control.qp import lexicographic
from perfect_control.qp.lexicographic import PASSES, SOURCE, SecondStageOnActiveSet
from perfect_control.qp.one_step_problem import build_one_step_qp
from perfect_control.solvers import make_solver

#: Tolerances of this module, with their reasons.
TOL = {
    # The closed form is one Cholesky solve of G_f G_f' (or G_f' G_f) on well-scaled plants (cond(CB) <= 1e3,
    # |u| <= 10): exact to rounding (seen <= 4e-12 against the oracle's pinv); 1e-9 leaves room for the
    # squared conditioning of the Gram matrix, far below the package's bar of 1e-6.
    "lexicographic": 1e-9,
    # The KKT residuals of the closed form: rounding of a few products of size |u|.
    "kkt": 1e-10,
}


#: Rank-deficient plants (rank CB < nu): the lexicographic pair, every shape; the first five are those of
#: tests/test_box_least_squares.py (its square full-rank plant has no stage 2).
CASES = [c for c in BOX_CASES if c[0] != "square, full rank"] + [("wide, nu = 6, rank 3", _plant(7, 6, 6, 4, rank=3))]


def _box(plant, steps, share, seed):
    """An asymmetric box at ``share`` of the largest unbounded input, input 0 without an upper side, and the last
    input fixed (``lo = hi``) on one plant in two."""
    rng = np.random.default_rng(seed)
    span = max(np.abs(np.linalg.pinv(plant.CB) @ r).max() for _, r in steps)
    lo = -share * span * rng.uniform(0.5, 1.5, plant.nu)
    hi = share * span * rng.uniform(0.5, 1.5, plant.nu)
    hi[0] = np.inf
    if seed % 2:
        lo[-1] = hi[-1] = 0.3 * hi[-1]
    return lo, hi


def _used(qp) -> bool:
    return SOURCE in qp.last_records[1].status


@pytest.mark.parametrize(("label", "plant"), CASES, ids=[c[0] for c in CASES])
def test_every_answer_is_the_lexicographic_solution_and_most_come_from_the_closed_form(label, plant):
    steps = _residuals(plant, 15, seed=21)
    M = plant.CB
    used = total = 0
    for share, seed in ((0.1, 1), (0.3, 2), (0.6, 3)):
        lo, hi = _box(plant, steps, share, seed)
        qp = OneStepQP(plant, u_min=lo, u_max=hi)
        assert isinstance(qp._second_stage, SecondStageOnActiveSet)
        for args, r in steps:
            u = qp.control(*args)
            u_star, _ = _brute_force(M, r, lo, hi)
            assert np.abs(u - u_star).max() <= TOL["lexicographic"] * max(1.0, np.abs(u_star).max()), (label, share)
            assert (u >= lo).all() and (u <= hi).all()
            second = qp.last_records[1]
            assert second.success and second.error_estimate <= 1e-6 * max(1.0, np.abs(u).max())
            if _used(qp):
                assert 1 <= second.iterations <= PASSES and second.solver == "daqp"
                used += 1
            total += 1
    assert used >= 0.6 * total, f"{label}: the closed form was certified in {used} of {total} steps"


def _stage2(plant, lo, hi):
    """The min-norm problem, its two solvers and the stage-2 closed form, as OneStepQP builds them."""
    problem = build_one_step_qp(plant, "min-norm", u_min=lo, u_max=hi)
    first = make_solver("auto", problem.stages[0].problem, least_squares=problem.least_squares_factor)
    second = make_solver("auto", problem.stages[1].problem)
    return problem, first, second, SecondStageOnActiveSet(problem, first, second)


def _kkt(problem, z, y, c):
    """Stage 2's KKT residuals at ``(z, y)``: stationarity, equality rows, wrong-signed box multipliers, box."""
    nu = z.size
    G = problem.G
    y_box, y_G = y[:nu], y[nu:]
    lo, hi = problem.u_min, problem.u_max
    upper, lower = np.isclose(z, hi, rtol=0, atol=1e-12), np.isclose(z, lo, rtol=0, atol=1e-12)
    wrong = np.where(upper & ~lower, np.maximum(-y_box, 0), 0) + np.where(lower & ~upper, np.maximum(y_box, 0), 0)
    wrong += np.where(~upper & ~lower, np.abs(y_box), 0)
    box = np.maximum(np.maximum(z - hi, lo - z), 0).max()
    return np.abs(z + y_box + G.T @ y_G).max(), np.abs(G @ z - c).max(), wrong.max(), box


@pytest.mark.parametrize(("label", "plant"), CASES[1:4], ids=[c[0] for c in CASES[1:4]])
def test_the_kernel_corrects_any_starting_active_set_or_says_it_could_not(label, plant):
    steps = _residuals(plant, 10, seed=22)
    lo, hi = _box(plant, steps, 0.2, 4)
    problem, first, second, closed = _stage2(plant, lo, hi)
    stage = problem.stages[0]
    kernel = lexicographic._solve or lexicographic._load_kernel()
    nu, settled = plant.nu, 0
    for args, r in steps:  # (from a start far from the solution the iteration may give up: then it says so)
        p = np.concatenate([args[0], np.reshape(args[1], -1), args[2]])
        sol = first.solve(stage.updates(p)[0])
        u_star, _ = _brute_force(plant.CB, r, lo, hi)
        for start in (np.zeros(nu), np.ones(nu), -np.ones(nu), first.active_set):
            z, y, c = np.empty(nu), np.empty(closed._m), np.empty(closed._m - nu)
            code, visited = kernel(sol.z, sol.dual, closed._GK, closed._box, start, closed._tolerances, PASSES, z, y, c)
            assert 1 <= visited <= PASSES and code in (0, 1, 2, 3)
            if code == 0:  # settled: it is the lexicographic solution, with multipliers that prove it
                settled += start is first.active_set
                assert np.abs(z - u_star).max() <= TOL["lexicographic"] * max(1.0, np.abs(u_star).max())
                stationarity, equality, wrong, box = _kkt(problem, z, y, c)
                scale = max(1.0, np.abs(z).max(), np.abs(y).max())
                assert stationarity <= TOL["kkt"] * scale and equality <= TOL["kkt"] * scale
                assert wrong <= 1e-6 * scale and box <= 1e-7 * max(1.0, np.abs(z).max())
        assert np.array_equal(np.sign(first.active_set), first.active_set)  # the start is not modified
    assert settled >= 0.7 * len(steps)  # from stage 1's active set: most steps


def test_a_pair_that_is_not_the_solution_is_refused_and_the_solver_then_solves_the_stage():
    plant = CASES[1][1]
    steps = _residuals(plant, 8, seed=23)
    lo, hi = _box(plant, steps, 0.15, 2)
    problem, first, second, closed = _stage2(plant, lo, hi)
    stage1, stage2 = problem.stages
    kernel = lexicographic._solve or lexicographic._load_kernel()
    nu, rows = plant.nu, slice(plant.nu, None)
    broken = 0
    for args, r in steps:
        p = np.concatenate([args[0], np.reshape(args[1], -1), args[2]])
        sol = first.solve(stage1.updates(p)[0])
        z, y, c = np.empty(nu), np.empty(closed._m), np.empty(closed._m - nu)
        code, _ = kernel(sol.z, sol.dual, closed._GK, closed._box, first.active_set, closed._tolerances, 6, z, y, c)
        if code:
            continue
        u_star, _ = _brute_force(plant.CB, r, lo, hi)
        active = np.flatnonzero(y[:nu])
        spoilt = [(z + 1e-3 * np.eye(nu)[0], y, "moved off the stationary point")]
        spoilt.append((np.where(np.arange(nu) == 1, hi[1] + 1e-3, z), y, "out of the box"))
        if active.size:  # a multiplier pointing away from its side
            flipped = y.copy()
            flipped[active[0]] *= -1
            spoilt.append((z, flipped, "a multiplier pointing away"))
        for zz, yy, why in spoilt:
            assert second.accept_point(zz.copy(), yy, source="test", equalities=(rows, c)) is None, why
            broken += 1
        # the solver's own solve afterwards: everything sent again, the right answer
        u2 = np.maximum(np.minimum(sol.z, hi), lo)
        answer = second.solve(*stage2.updates(u2))
        assert "not called" not in answer.record.status
        assert np.abs(answer.z - u_star).max() <= TOL["lexicographic"] * max(1.0, np.abs(u_star).max())
        ok = second.accept_point(z, y, source="test", equalities=(rows, c), iterations=3)
        assert ok is not None and ok.record.iterations == 3 and ok.record.status.startswith("optimal (test;")
    assert broken >= 2 * len(steps)


def test_take_equalities_refuses_what_it_cannot_take_and_keeps_the_curvature():
    plant = CASES[2][1]
    steps = _residuals(plant, 2, seed=24)
    lo, hi = _box(plant, steps, 0.2, 2)
    problem, _, second, _ = _stage2(plant, lo, hi)
    checker = second.checker
    nu, m = plant.nu, problem.stages[1].problem.n_constraints
    mu = checker.curvature()
    values = np.arange(1.0, m - nu + 1)
    caller_l = checker.l
    assert checker.take_equalities(slice(nu, m), values)
    assert np.array_equal(checker.l[nu:], values) and np.array_equal(checker.u_clipped[nu:], values)
    assert checker.curvature() == mu and not checker._bounds_changed
    assert checker.l is not caller_l  # the caller's array is copied, never written
    assert not checker.take_equalities(slice(nu, m), np.full(m - nu, np.nan))
    assert not checker.take_equalities(slice(nu, m), np.full(m - nu, 2e30))
    assert not checker.take_equalities(slice(0, nu), values[:nu] if m - nu >= nu else np.zeros(nu)) or np.all(
        lo == hi
    )  # the box rows are no equalities (unless every input is fixed)


def test_the_closed_form_is_only_for_auto_and_min_norm():
    plant = CASES[1][1]
    lo, hi = -np.ones(plant.nu), np.ones(plant.nu)
    assert OneStepQP(plant, u_min=lo, u_max=hi)._second_stage is not None
    for kwargs in ({"solver": "daqp"}, {"solver": "osqp"}, {"formulation": "normal-equations"}):
        assert OneStepQP(plant, u_min=lo, u_max=hi, **kwargs)._second_stage is None, kwargs
    assert OneStepQP(CASES[0][1], u_min=lo[:4], u_max=hi[:4])._second_stage is not None
    problem = build_one_step_qp(plant, "normal-equations", u_min=lo, u_max=hi)
    first = make_solver("auto", problem.stages[0].problem, least_squares=problem.least_squares_factor)
    with pytest.raises(InvalidParameterError, match="min-norm"):
        SecondStageOnActiveSet(problem, first, make_solver("auto", problem.stages[1].problem))


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copy_continues_with_its_own_solvers(how):
    plant = CASES[2][1]
    steps = _residuals(plant, 12, seed=25)
    lo, hi = _box(plant, steps, 0.2, 2)
    qp = OneStepQP(plant, u_min=lo, u_max=hi)
    for args, _ in steps[:4]:
        qp.control(*args)
    clone = copy.deepcopy(qp) if how == "deepcopy" else pickle.loads(pickle.dumps(qp))
    assert clone._second_stage.first is clone.solvers[0] and clone._second_stage.second is clone.solvers[1]
    for args, r in steps[4:]:
        a, b = qp.control(*args), clone.control(*args)
        u_star, _ = _brute_force(plant.CB, r, lo, hi)
        for u in (a, b):
            assert np.abs(u - u_star).max() <= TOL["lexicographic"] * max(1.0, np.abs(u_star).max())
