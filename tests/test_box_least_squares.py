"""The least-squares stage over a box by DAQP, certified on its active set, and the bounded one-step QP built on it.

Oracles, none of which uses a QP solver or the package's certificate:

- an exhaustive search over the ``3^nu`` patterns (each input free, at its lower
  or at its upper bound), the free inputs the minimum-norm least-squares
  solution of their columns (numpy ``pinv``): the smallest residual among the
  feasible candidates is the optimum of stage 1, and the shortest candidate
  reaching it is the lexicographic solution (on its free set it is
  ``M_f^+ (r - M_a b_a)``, so it is among the candidates);
- ``scipy.optimize.lsq_linear`` (bounded least squares, ``"trf"``) for the
  optimal residual of stage 1 on a plant too large for the search;
- a KKT check written here: multipliers ``-M'(Mu - r)`` on the inputs at a bound
  pointing outwards, zero gradient on the free ones.
"""

from __future__ import annotations

import copy
import itertools
import pickle

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from perfect_control import OneStepQP, Plant
from perfect_control.core.random_plants import random_plant
from perfect_control.errors import InvalidParameterError, SolverError
from perfect_control.qp.one_step_problem import build_one_step_qp
from perfect_control.solvers import QPProblem, make_solver
from perfect_control.solvers import box_least_squares as bls
from perfect_control.solvers.box_least_squares import BoxLeastSquaresSolver, LeastSquaresFactor, is_box
from perfect_control.solvers.selection import choose_solver

#: Tolerances of this module, with their reasons.
TOL = {
    # The answer is the KKT point of its active set computed through the SVD of CB's columns: exact to
    # rounding on these well-scaled plants (|u| <= 10, cond(CB) <= 1e3); the oracle's pinv the same. 1e-9
    # leaves three orders above what was seen (<= 3e-12), and is far below the package's bar of 1e-6.
    "lexicographic": 1e-9,
    # Ties between candidates of the exhaustive search: residuals within this (relative) are one optimum.
    "tie": 1e-10,
    # lsq_linear ("trf", tol 1e-12) reaches the optimal residual to about its tolerance times the scale.
    "residual": 1e-8,
}


def _plant(seed: int, n: int, nu: int, ny: int, rank: int | None = None) -> Plant:
    """A seeded random plant; ``rank``: ``rank CB`` by a rank-``rank`` input matrix ``B``."""
    return random_plant(np.random.default_rng(seed), n, nu, ny, delay=1 + seed % 3, rank_B=rank)


#: (label, plant): every shape and rank case. "rank deficient" cases have rank CB < min(ny, nu).
CASES = [
    ("wide ny < nu, full row rank", _plant(1, 5, 4, 2)),
    ("wide ny < nu, rank deficient", _plant(2, 5, 4, 3, rank=2)),
    ("square, rank deficient", _plant(3, 6, 4, 4, rank=2)),
    ("tall ny > nu, rank deficient", _plant(4, 6, 3, 5, rank=2)),
    ("tall ny > nu, rank 1", _plant(5, 4, 3, 4, rank=1)),
    ("square, full rank", _plant(6, 5, 3, 3)),
]


def _brute_force(M, r, lo, hi):
    """The lexicographic solution and the optimal residual, by the exhaustive search of the module docstring."""
    nu = M.shape[1]
    candidates = []
    for pattern in itertools.product((0, 1, 2), repeat=nu):
        fixed = np.array(pattern) != 0
        u = np.where(np.array(pattern) == 1, lo, np.where(np.array(pattern) == 2, hi, 0.0))
        if not np.isfinite(u[fixed]).all():
            continue
        if (~fixed).any():
            u[~fixed] = np.linalg.pinv(M[:, ~fixed]) @ (r - M[:, fixed] @ u[fixed])
        if (u >= lo - 1e-12).all() and (u <= hi + 1e-12).all():
            candidates.append((float(np.linalg.norm(M @ u - r)), u))
    best = min(c[0] for c in candidates)
    optimal = [u for res, u in candidates if res <= best + TOL["tie"] * max(1.0, best)]
    return min(optimal, key=lambda u: u @ u), best


def _residuals(plant: Plant, count: int, seed: int):
    """Seeded ``(x, u_past, y_ref)`` and the one-step residual ``r = y_ref - f`` of each."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        x, u_past, y_ref = rng.standard_normal(plant.n), rng.standard_normal((plant.delay - 1, plant.nu)), None
        y_ref = rng.standard_normal(plant.ny)
        out.append(((x, u_past, y_ref), y_ref - plant.free_response(x, u_past)))
    return out


def _box(plant: Plant, residuals, share: float):
    """A box at ``share`` of the largest unbounded input, one side missing on input 0 (as the users may give)."""
    span = max(np.abs(np.linalg.pinv(plant.CB) @ r).max() for _, r in residuals)
    lo, hi = -share * span * np.ones(plant.nu), share * span * np.ones(plant.nu)
    hi[0] = np.inf
    return lo, hi


@pytest.mark.parametrize(("label", "plant"), CASES, ids=[c[0] for c in CASES])
def test_bounded_one_step_is_the_lexicographic_solution_of_the_exhaustive_search(label, plant):
    steps = _residuals(plant, 12, seed=11)
    M = plant.CB
    bound_hits = 0
    for share in (0.1, 0.3):
        lo, hi = _box(plant, steps, share)
        qp = OneStepQP(plant, u_min=lo, u_max=hi)
        rank = np.linalg.matrix_rank(M)
        if rank < plant.nu:  # the singular stage goes to the certified DAQP stage, not to OSQP
            assert type(qp.solvers[0]) is BoxLeastSquaresSolver and qp.solver_names[0] == "daqp"
        for args, r in steps:
            u = qp.control(*args)
            u_star, best = _brute_force(M, r, lo, hi)
            assert np.abs(u - u_star).max() <= TOL["lexicographic"] * max(1.0, np.abs(u_star).max()), (label, share)
            assert (u >= lo).all() and (u <= hi).all()
            bound_hits += bool(np.isclose(u_star, lo).any() or np.isclose(u_star, hi).any())
            first = qp.last_records[0]
            assert first.success and first.error_estimate <= 1e-6 * max(1.0, np.abs(u).max())
    assert bound_hits >= len(steps)  # the bounds bind in at least half of the steps


@pytest.mark.parametrize(("label", "plant"), [c for c in CASES if "deficient" in c[0] or "rank 1" in c[0]])
def test_the_first_stage_alone_reaches_the_optimal_residual_and_its_bound_covers_the_shared_part(label, plant):
    steps = _residuals(plant, 10, seed=12)
    lo, hi = _box(plant, steps, 0.2)
    problem = build_one_step_qp(plant, "least-squares", u_min=lo, u_max=hi)
    stage = problem.stages[0]
    solver = make_solver("auto", stage.problem, least_squares=problem.least_squares_factor)
    assert isinstance(solver, BoxLeastSquaresSolver)
    M = plant.CB
    _, s, Vt = np.linalg.svd(M)
    Vr = Vt[: problem.rank].T
    for args, r in steps:
        q, _, _ = stage.updates(plant_parameter(plant, *args))
        sol = solver.solve(q)
        u_star, best = _brute_force(M, r, lo, hi)
        assert np.linalg.norm(M @ sol.z - r) <= best + TOL["residual"] * max(1.0, best)
        # the part every minimiser shares is u*'s; the record's estimate bounds the distance (plus the oracle's
        # own rounding, 1e-12 here)
        shared = np.abs(Vr @ (Vr.T @ (sol.z - u_star))).max()
        assert shared <= sol.record.error_estimate + 1e-12
        # exact on its active set: what is left is the rounding floor of g over the curvature of the face
        # (seen: 9e-9 at |u| = 30, cond(CB) ~ 1e2), far inside the package's 1e-6
        assert sol.record.error_estimate <= 1e-8 * max(1.0, np.abs(sol.z).max())


def plant_parameter(plant: Plant, x, u_past, y_ref) -> np.ndarray:
    """``p = [x; vec(u_past); y_ref]``, the stage-1 parameter (u_past newest first, as the controllers take it)."""
    return np.concatenate([x, np.reshape(u_past, -1), y_ref])


def test_a_larger_rank_deficient_plant_is_solved_at_every_step_and_meets_an_independent_kkt_check():
    # n = 20, nu = 30, ny = 25, rank CB = 20 (the speed grid's largest plant): OSQP's stage 1 failed here
    plant = random_plant(np.random.default_rng(20240606), 20, 30, 25, delay=4)
    M = plant.CB
    steps = _residuals(plant, 20, seed=5)
    span = max(np.abs(np.linalg.pinv(M) @ r).max() for _, r in steps)
    b = 0.25 * span
    qp = OneStepQP(plant, u_min=-b, u_max=b)
    assert type(qp.solvers[0]) is BoxLeastSquaresSolver
    for args, r in steps:
        u = qp.control(*args)
        u1 = qp.solvers[0]  # noqa: F841 (the stage-1 solver; its answer is checked through the records below)
        ref = lsq_linear(M, r, bounds=(-b, b), method="trf", tol=1e-12, lsq_solver="exact")
        res = np.linalg.norm(M @ u - r)
        assert res <= np.linalg.norm(M @ ref.x - r) + TOL["residual"] * max(1.0, res)  # never worse than a solve
        # KKT of stage 1 at the final answer: the gradient vanishes on the free inputs, points outwards at a bound
        g = M.T @ (M @ u - r)
        upper, lower = u >= b * (1 - 1e-12), u <= -b * (1 - 1e-12)
        free = ~(upper | lower)
        scale = np.abs(M.T).sum(axis=1).max() * (np.abs(M).sum(axis=1).max() * b + np.abs(r).max())
        assert np.abs(g[free]).max(initial=0.0) <= 1e-9 * scale
        assert (g[upper] <= 1e-9 * scale).all() and (g[lower] >= -1e-9 * scale).all()


def _stage_solver(plant, lo, hi):
    problem = build_one_step_qp(plant, "min-norm", u_min=lo, u_max=hi)
    return (
        problem,
        problem.stages[0],
        make_solver("daqp", problem.stages[0].problem, least_squares=problem.least_squares_factor),
    )


def test_the_certificate_refuses_a_wrong_active_set_and_the_general_checks_take_over(monkeypatch):
    plant = CASES[1][1]
    steps = _residuals(plant, 6, seed=13)
    lo, hi = _box(plant, steps, 0.1)
    problem, stage, solver = _stage_solver(plant, lo, hi)
    monkeypatch.setattr(bls, "_CORRECTIONS", 0)  # judge the active set as given
    refused = 0
    for args, r in steps:
        q, _, _ = stage.updates(plant_parameter(plant, *args))
        sol = solver.solve(q)
        _, best = _brute_force(plant.CB, r, lo, hi)
        # every input free: a point of the unconstrained least-squares solutions, which is no minimiser over the
        # box when the box costs residual (no unconstrained solution lies in it)
        none_active = np.zeros(plant.nu)
        unconstrained = np.linalg.norm(plant.CB @ (np.linalg.pinv(plant.CB) @ r) - r)
        found = solver._certificate(sol.z.copy(), none_active, q)
        if best > unconstrained + 1e-6 * max(1.0, best):
            assert found is None
            refused += 1
        # the right active set with the wrong sides: the multipliers point away from them
        lam = np.where(np.isclose(sol.z, hi), -1.0, np.where(np.isclose(sol.z, lo), 1.0, 0.0))
        if np.isfinite(np.where(lam > 0, hi, np.where(lam < 0, lo, 0.0))).all() and lam.any():
            assert solver._certificate(sol.z.copy(), lam, q) is None
    assert refused >= 3
    # with the certificate refusing everything, the general checks of DAQPSolver decide (and still accept)
    monkeypatch.setattr(BoxLeastSquaresSolver, "_certificate", lambda self, z, lam, q: None)
    for args, r in steps:
        q, _, _ = stage.updates(plant_parameter(plant, *args))
        sol = solver.solve(q)
        u_star, best = _brute_force(plant.CB, r, lo, hi)
        assert np.linalg.norm(plant.CB @ sol.z - r) <= best + 1e-6 * max(1.0, best)


def test_nan_data_raise_the_packages_error_with_its_record():
    plant = CASES[1][1]
    lo, hi = -np.ones(plant.nu), np.ones(plant.nu)
    _, stage, solver = _stage_solver(plant, lo, hi)
    q = np.full(plant.nu, np.nan)
    with pytest.raises(SolverError, match="NaN"):
        solver.solve(q)
    qp = OneStepQP(plant, u_min=lo, u_max=hi)
    with pytest.raises(Exception):  # NaN in the state is refused before any solve (the package's own error)
        qp.control(np.full(plant.n, np.nan), np.zeros((plant.delay - 1, plant.nu)), np.zeros(plant.ny))


def test_copies_and_pickles_continue_with_the_same_answers():
    plant = CASES[2][1]
    steps = _residuals(plant, 6, seed=14)
    lo, hi = _box(plant, steps, 0.2)
    qp = OneStepQP(plant, u_min=lo, u_max=hi)
    for args, _ in steps[:3]:
        qp.control(*args)
    assert qp.solvers[0]._factors  # factors kept across steps
    twins = [copy.deepcopy(qp), pickle.loads(pickle.dumps(qp))]
    for twin in twins:
        assert twin.solvers[0]._factors == {}  # computed again as needed, not carried
    for args, r in steps[3:]:
        u = qp.control(*args)
        u_star, _ = _brute_force(plant.CB, r, lo, hi)
        for twin in twins:
            assert np.abs(twin.control(*args) - u).max() <= TOL["lexicographic"] * max(1.0, np.abs(u_star).max())


def test_the_kept_factors_are_bounded_in_number(monkeypatch):
    plant = CASES[2][1]
    steps = _residuals(plant, 30, seed=15)
    lo, hi = _box(plant, steps, 0.1)
    _, stage, solver = _stage_solver(plant, lo, hi)
    solver._cache_size = 2
    seen = set()
    for args, r in steps:
        q, _, _ = stage.updates(plant_parameter(plant, *args))
        sol = solver.solve(q)
        seen.add(np.sign(solver._lam).tobytes())
        assert len(solver._factors) <= 2
        u_star, _ = _brute_force(plant.CB, r, lo, hi)
        # stage 1's answer is a minimiser: its residual is the optimal one
        assert np.linalg.norm(plant.CB @ sol.z - r) <= np.linalg.norm(plant.CB @ u_star - r) + 1e-9
    assert len(seen) > 2  # the bound was exercised
    assert 16 <= bls.cache_entries(30) <= bls.cache_entries(4) <= 4096


def test_selection_and_set_up_refuse_what_the_solver_cannot_take():
    plant = CASES[1][1]
    lo, hi = -np.ones(plant.nu), np.ones(plant.nu)
    problem = build_one_step_qp(plant, "min-norm", u_min=lo, u_max=hi)
    stage = problem.stages[0].problem
    factor = problem.least_squares_factor
    assert factor is not None and np.array_equal(factor.M, plant.CB)
    assert choose_solver(stage).name == "osqp"  # singular, no factor: OSQP as before
    assert choose_solver(stage, factor).name == "daqp"
    assert is_box(stage) and not is_box(problem.stages[1].problem)
    assert build_one_step_qp(plant, "tikhonov", u_min=lo, u_max=hi).least_squares_factor is None
    assert build_one_step_qp(plant, "min-norm").least_squares_factor is None  # unbounded
    wrong = LeastSquaresFactor(2.0 * plant.CB, factor.tolerance)
    with pytest.raises(InvalidParameterError, match="M'M"):
        BoxLeastSquaresSolver(stage, wrong, primal_tolerance=1e-7)
    rows = QPProblem(P=stage.P, q=stage.q, A=sp.csc_matrix(np.ones((1, plant.nu))), l=np.zeros(1), u=np.ones(1))
    with pytest.raises(InvalidParameterError, match="A = I"):
        BoxLeastSquaresSolver(rows, factor, primal_tolerance=1e-7)


def test_a_multiplier_pointing_away_from_its_side_is_refused_or_corrected():
    # min ||u1 + u2 - 3||^2 over [-1, 1]^2: the answer (1, 1), both multipliers pushing up (y = 1, 1)
    M, r = np.array([[1.0, 1.0]]), np.array([3.0])
    lo, hi = -np.ones(2), np.ones(2)
    problem = QPProblem(P=sp.csc_matrix(M.T @ M), q=-(M.T @ r), A=sp.csc_matrix(np.eye(2)), l=lo, u=hi)
    solver = BoxLeastSquaresSolver(problem, LeastSquaresFactor(M, 1e-12), primal_tolerance=1e-7)
    q = -(M.T @ r)
    u_star, _ = _brute_force(M, r, lo, hi)
    assert np.array_equal(u_star, [1.0, 1.0])
    # claimed: u1 at its lower side, u2 at its upper side; the point is in the box, its multiplier on u1 is
    # +3 (it pushes u1 up, away from the lower side): only the sign test can refuse it
    claimed = np.array([-1.0, 1.0])
    found = solver._certificate(np.zeros(2), claimed, q)  # corrected: u1 leaves, leaves the box, joins above
    assert found is not None and np.abs(found[0] - u_star).max() <= 1e-15
    import perfect_control.solvers.box_least_squares as module

    saved = module._CORRECTIONS
    module._CORRECTIONS = 0
    try:
        assert solver._certificate(np.zeros(2), claimed, q) is None
        right = solver._certificate(np.zeros(2), np.array([1.0, 1.0]), q)
        assert right is not None and np.array_equal(right[0], u_star) and right[2] == 0.0  # no free input
        assert np.array_equal(right[1], [1.0, 1.0])  # y = -M'(Mu - r) on the active inputs
    finally:
        module._CORRECTIONS = saved
    sol = solver.solve(q)  # DAQP itself, then the certificate
    assert np.abs(sol.z - u_star).max() <= 1e-12 and sol.record.success


def test_the_own_bound_decides_when_the_tolerance_is_below_it():
    plant = CASES[1][1]
    steps = _residuals(plant, 4, seed=16)
    lo, hi = _box(plant, steps, 0.3)
    _, stage, solver = _stage_solver(plant, lo, hi)
    for args, _ in steps:
        q, _, _ = stage.updates(plant_parameter(plant, *args))
        sol = solver.solve(q)
        lam = solver._lam
        assert (lam == 0).any()  # a free input: a bound from its stationarity residual and rounding floor
        assert sol.record.error_estimate > 0.0
        solver.checker.dual_tolerance = 0.0  # below every bound (the rounding floor is never zero): refused
        try:
            assert solver._certificate(sol.z.copy(), lam, q) is None
        finally:
            solver.checker.dual_tolerance = 1e-6


def test_the_compiled_pass_computes_what_numpy_computes_and_propagates_nan():
    from perfect_control.solvers.box_polish_kernel import polish

    rng = np.random.default_rng(17)
    for n in (1, 3, 8):
        M = rng.standard_normal((max(n - 1, 1), n))
        H = M.T @ M
        signs = rng.choice([-1.0, 0.0, 1.0], size=n)
        free = signs == 0
        hi, lo = rng.uniform(0.5, 2.0, n), -rng.uniform(0.5, 2.0, n)
        b = np.where(signs > 0, hi, np.where(signs < 0, lo, 0.0))
        Z = np.zeros((n, n))
        if free.any():
            Z[np.ix_(free, free)] = np.linalg.pinv(H[np.ix_(free, free)])
        side, neg, fm = signs * 1.0, -1.0 * ~free, 1.0 * free
        z, q = rng.standard_normal(n), rng.standard_normal(n)
        floor_u, floor_q, denom = rng.uniform(0, 1e-12), rng.uniform(0, 1e-12), rng.uniform(0.5, 2.0)

        data = (H, Z, b, side, neg, fm, hi, lo)

        def run(z, q, data=data, floors=(floor_u, floor_q, denom)):
            point, y = np.full(z.size, np.nan), np.full(z.size, np.nan)  # written in full by the pass
            return (point, y, *polish(z, q, *data, point, y, *floors))

        out = run(z, q)
        # numpy, step by step (the oracle)
        u1 = z * fm + b
        u = u1 - Z @ (H @ u1 + q)
        g = H @ u + q
        y, s = g * neg, g * fm
        expected = (max((u - hi).max(), (lo - u).max(), 0.0), np.abs(u).max(), (g * side).max(), np.abs(y).max(),
                    s @ s, u @ u, np.abs(s).max(), 0.5 * u @ (g + q),
                    (np.linalg.norm(s) + floor_u * np.linalg.norm(u) + floor_q) / denom)  # fmt: skip
        np.testing.assert_allclose(out[0], u, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(out[1], y, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(out[2:], expected, rtol=1e-12, atol=1e-13)
        bad = z.copy()
        bad[0] = np.nan
        assert np.isnan(run(bad, q)[2])  # NaN: the violation is NaN
        big = q.copy()
        big[-1] = np.inf
        assert np.isnan(run(z, big)[2])
