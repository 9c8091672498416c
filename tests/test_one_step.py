"""OneStepQP against the closed-form law, over whole closed-loop runs, for every installed solver.

Oracles: the law ``PerfectControl`` (numpy pinv through the skeleton factors),
numpy's Tikhonov solve ``(M'M + eps I)^{-1} M'r``, and for input bounds an
independent scipy/numpy solution of the lexicographic problem (bounded
least squares by ``scipy.optimize.lsq_linear``, then the minimum-norm input
with that output by exhaustive active-set search).

Agreement is checked at every step of a run driven by the QP controller, with
the law evaluated at the same state and input history, so errors cannot hide
behind a stable closed loop.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from perfect_control import OneStepQP, PerfectControl, Plant, SolveRecord, paper_example, simulate
from perfect_control.core.random_plants import rank_deficient_plant
from perfect_control.errors import (
    DimensionError,
    InvalidParameterError,
    InvalidTypeError,
    NonFiniteError,
    SolverError,
)
from perfect_control.qp.one_step import one_step_combinations
from perfect_control.qp.one_step_problem import FORMULATIONS
from perfect_control.solvers import available_solvers, expected_accuracy

SOLVERS = available_solvers()
STEPS = 10

#: Tolerances of this module (relative to max(1, |u_law|) unless said), with the reason for each.
TOL = {
    # The requirement for "min-norm" with "osqp".
    "osqp": 1e-7,
    # least-squares: y(k+d) = f + M u only; solvers with a singular Hessian are accepted at a KKT residual
    # of 1e-6 (relative), which bounds the error of M u at about that (seen: DAQP and HiGHS 2e-6).
    "least_squares_y": 1e-5,
    # Tikhonov against numpy's solve at eps = 1e-2 (curvature >= 1e-2): 1e-10 solver tolerances become
    # <= 1e-8 in u; interior-point PIQP stops earlier (seen 2e-7).
    "tikhonov_exact": 1e-6,
    # Input bounds: the requirement for the lexicographic result against an independent solver.
    "bounded": 1e-6,
}

#: Bounded min-norm accuracy of solvers that cannot meet TOL["bounded"], with the reason.
BOUNDED_TOL: dict[str, tuple[float, str]] = {
    "casadi:proxqp": (
        1e-5,
        "CasADi's ProxQP interface has no duality-gap test: on the singular stage 1 it stops with M u* off by "
        "1.6e-6 (example B); qpsolvers' ProxQP with the gap test reaches 3e-10",
    ),
}

#: (solver, formulation) pairs that may refuse the problem, with the reason. A refusal must be a SolverError
#: naming the solver; a refusal by any pair not listed here fails the tests. "*" = every formulation.
MAY_REFUSE: dict[tuple[str, str], str] = {
    ("casadi:hpipm", "*"): "HPIPM takes equality rows as zero-width inequalities; its interior point stalls "
    "(exit code 1, iteration limit) — and the unconstrained problems have no stage structure for it",
    ("qpsolvers:quadprog", "normal-equations"): "Goldfarb-Idnani needs linearly independent equality rows",
    ("casadi:daqp", "normal-equations"): "DAQP refuses linearly dependent equality rows",
    ("casadi:qrqp", "normal-equations"): "QRQP: singular KKT matrix ('Failed to calculate search direction')",
    ("qpsolvers:quadprog", "least-squares"): "quadprog needs a positive definite Hessian",
    ("casadi:qpoases", "least-squares"): "qpOASES declares the singular unconstrained QP unbounded",
    ("casadi:daqp", "least-squares"): "DAQP needs a positive definite Hessian",
    ("daqp", "least-squares"): "DAQP's proximal-point iterations on the singular Hessian M'M of a rank-deficient "
    "plant report an unbounded problem (exit flag -3); solver='auto' gives such a QP to OSQP",
    ("qpsolvers:daqp", "least-squares"): "DAQP (dual tolerance 1e-14) finds no solution on some singular Hessians",
    ("casadi:qrqp", "least-squares"): "QRQP: singular KKT matrix",
    ("qpsolvers:highs", "tikhonov"): "HiGHS stops at stationarity ~3e-5 on a curvature of 1e-2: the dual check "
    "refuses the answer",
    ("qpsolvers:highs", "least-squares"): "HiGHS stops at stationarity ~6e-8 on the smallest non-zero curvature "
    "0.04 of M'M (example B): M u off by ~2e-6, which the bound of the singular check refuses",
    ("casadi:highs", "least-squares"): "as qpsolvers:highs",
    ("casadi:highs", "tikhonov"): "as qpsolvers:highs",
}

#: Bounded min-norm (lexicographic: stage 1 has the singular Hessian M'M) — who may refuse, and why.
MAY_REFUSE_BOUNDED: dict[str, str] = {
    "casadi:hpipm": MAY_REFUSE[("casadi:hpipm", "*")],
    "qpsolvers:quadprog": "stage 1 has the singular Hessian M'M, which quadprog refuses",
    "casadi:daqp": "stage 1 has the singular Hessian M'M, which DAQP refuses",
    "casadi:qrqp": "stage 1's singular Hessian: QRQP returns points the checks refuse",
    "qpsolvers:scs": "first-order conic splitting: the equality of stage 2 is met to ~3e-7 only",
    "qpsolvers:proxqp": "ProxQP reports stage 2 (feasible by construction) primal infeasible on example B",
    "casadi:proxqp": "as qpsolvers:proxqp",
}


def _may_refuse(solver: str, formulation: str) -> bool:
    return (solver, formulation) in MAY_REFUSE or (solver, "*") in MAY_REFUSE


def _history(traj, d: int, k: int) -> np.ndarray:
    """u_past at step k of a run, newest first, from the trajectory's inputs and history."""
    inputs = np.vstack([traj.u_history[::-1], traj.u])  # time order u(-d+1), ..., u(steps-1)
    return inputs[k : k + d - 1][::-1]


def _paper_runs():
    for name in ("A", "B", "C"):
        plant, x0 = paper_example(name)
        yield f"{name}, y_ref = 0", plant, x0, None
        yield f"{name}, y_ref != 0", plant, x0, np.linspace(1.0, -0.5, plant.ny)


def _random_runs(count: int = 4):
    # (n, nu, ny, d, rank CB): every shape relation, delays up to 5, rank < min(nu, ny).
    shapes = [(3, 4, 3, 1, 2), (4, 5, 5, 3, 2), (3, 2, 4, 5, 1), (5, 4, 6, 4, 3)][:count]
    for i, shape in enumerate(shapes):
        plant = rank_deficient_plant(np.random.default_rng([51, i]), *shape)
        x0 = np.random.default_rng([52, i]).standard_normal(plant.n)
        y_ref = np.sin(np.arange(plant.ny) + 1.0)
        yield plant.name, plant, x0, y_ref


def _run(controller, plant, x0, y_ref, steps=STEPS):
    """Closed loop under ``controller``; per step the QP input and the law's input at the same state."""
    traj = simulate(plant, controller, x0, steps, y_ref=y_ref)
    law = PerfectControl(plant)
    d = plant.delay
    ref = (lambda k: None) if y_ref is None else (lambda k: traj.y_ref[min(k + d, steps)])
    u_law = np.array([law.control(traj.x[k], _history(traj, d, k), ref(k)) for k in range(steps)])
    return traj, u_law


def _rel_err(u, u_law) -> float:
    return float((np.abs(u - u_law).max(axis=1) / np.maximum(1.0, np.abs(u_law).max(axis=1))).max())


# ------------------------------------------------------------------ min-norm with OSQP: the claim
@pytest.mark.parametrize(("label", "plant", "x0", "y_ref"), [*_paper_runs(), *_random_runs()])
def test_min_norm_osqp_equals_the_law_over_closed_loop_runs(label, plant, x0, y_ref):
    qp = OneStepQP(plant, "min-norm", "osqp", keep_history=True)
    traj, u_law = _run(qp, plant, x0, y_ref)
    assert np.abs(traj.u - u_law).max() <= TOL["osqp"] * max(1.0, np.abs(u_law).max()), label
    # and the whole trajectory is the law's
    law_traj = simulate(plant, PerfectControl(plant), x0, STEPS, y_ref=y_ref)
    assert np.abs(traj.x - law_traj.x).max() <= TOL["osqp"] * max(1.0, np.abs(law_traj.x).max())
    assert len(qp.history) == STEPS and all(len(r) == 1 and r[0].success for r in qp.history)


# ------------------------------------------------------------ every solver, every formulation
@pytest.mark.parametrize("formulation", ["min-norm", "normal-equations"])
@pytest.mark.parametrize("solver", SOLVERS)
def test_exact_formulations_equal_the_law_or_refuse_by_name(solver, formulation):
    tol = expected_accuracy(solver).value
    runs = [*_paper_runs(), *_random_runs(2)]
    for label, plant, x0, y_ref in runs:
        try:
            traj, u_law = _run(OneStepQP(plant, formulation, solver), plant, x0, y_ref)
        except SolverError as exc:
            assert _may_refuse(solver, formulation), f"{solver} refused {formulation} on {label}: {exc}"
            assert solver in str(exc) and isinstance(exc.record, SolveRecord) and not exc.record.success
            return
        assert _rel_err(traj.u, u_law) <= tol, f"{solver} {formulation} {label}"


@pytest.mark.parametrize("solver", SOLVERS)
def test_least_squares_gives_the_laws_output_or_refuses_by_name(solver):
    for label, plant, x0, y_ref in [*_paper_runs(), *_random_runs(2)]:
        try:
            traj, u_law = _run(OneStepQP(plant, "least-squares", solver), plant, x0, y_ref)
        except SolverError as exc:
            assert _may_refuse(solver, "least-squares"), f"{solver} refused least-squares on {label}: {exc}"
            assert solver in str(exc)
            return
        M = plant.CB
        dy = np.abs((traj.u - u_law) @ M.T).max(axis=1) / np.maximum(1.0, np.abs(u_law @ M.T).max(axis=1))
        assert dy.max() <= TOL["least_squares_y"], f"{solver} {label}"


@pytest.mark.parametrize("solver", SOLVERS)
def test_tikhonov_equals_numpys_regularised_solve_or_refuses_by_name(solver):
    eps = 1e-2
    for label, plant, x0, y_ref in [*_paper_runs(), *_random_runs(2)]:
        qp = OneStepQP(plant, "tikhonov", solver, eps=eps)
        try:
            traj = simulate(plant, qp, x0, STEPS, y_ref=y_ref)
        except SolverError as exc:
            assert _may_refuse(solver, "tikhonov"), f"{solver} refused tikhonov on {label}: {exc}"
            return
        M, d = plant.CB, plant.delay
        for k in range(STEPS):
            y_k = np.zeros(plant.ny) if y_ref is None else traj.y_ref[min(k + d, STEPS)]
            r = y_k - plant.free_response(traj.x[k], _history(traj, d, k))
            exact = np.linalg.solve(M.T @ M + eps * np.eye(plant.nu), M.T @ r)
            assert np.abs(traj.u[k] - exact).max() <= TOL["tikhonov_exact"] * max(1.0, np.abs(exact).max())


def test_tikhonov_below_what_double_precision_resolves_is_refused_not_returned_wrong():
    """With eps = 1e-10 .. 1e-13 the Hessian M'M + eps I of example C has condition ~1e10 .. 1e13: the
    minimiser is determined only to ~cond x eps_machine. Every answer either agrees with the minimiser
    (computed by an SVD, which never forms M'M) to the package's 1e-6, or is refused by name — before the
    rounding floor and the KKT point's own bound were counted, eps = 1e-13 returned an input 2.5e-3 off
    with an error estimate of 0."""
    plant, x0 = paper_example("C")
    u_past, y_ref = np.zeros((plant.delay - 1, plant.nu)), np.ones(plant.ny)
    r = y_ref - plant.free_response(x0, u_past)
    U, s, Vt = np.linalg.svd(plant.CB, full_matrices=False)
    for eps in (1e-10, 1e-11, 1e-12, 1e-13):
        exact = Vt.T @ ((s / (s**2 + eps)) * (U.T @ r))
        qp = OneStepQP(plant, "tikhonov", "osqp", eps=eps)
        try:
            u = qp.control(x0, u_past, y_ref)
        except SolverError as exc:
            assert "own error bound" in exc.record.rejection or "estimated error" in exc.record.rejection
            continue
        assert np.abs(u - exact).max() <= 1e-6 * max(1.0, np.abs(exact).max()), eps
        assert qp.last_record.error_estimate >= np.abs(u - exact).max() * 0.5, eps  # not an understatement


# ------------------------------------------------------------ least squares: same output, other input
def test_least_squares_on_example_c_differs_from_the_law_only_in_ker_cb():
    plant, x0 = paper_example("C")
    qp = OneStepQP(plant, "least-squares", "osqp")
    traj, u_law = _run(qp, plant, x0, np.array([1.0, -0.5, 2.0]))
    M = plant.CB
    diff = traj.u - u_law
    # Same y(k+d): the difference is invisible to the output ...
    assert np.abs(diff @ M.T).max() <= TOL["osqp"] * max(1.0, np.abs(u_law).max())
    # ... lies in ker CB (G has orthonormal rows spanning range(CB^T)) ...
    G = qp.problem.G
    assert np.abs(diff @ G.T).max() <= TOL["osqp"] * max(1.0, np.abs(u_law).max())
    # ... is not small: OSQP returns *a* minimiser, not the minimum-norm one (about 0.06 on C) ...
    assert np.abs(diff).max() > 1e-2
    # ... and the law's input is the shortest of the minimisers.
    assert (np.linalg.norm(traj.u, axis=1) >= np.linalg.norm(u_law, axis=1) - 1e-9).all()
    assert (np.linalg.norm(traj.u, axis=1) > np.linalg.norm(u_law, axis=1) + 1e-3).any()


# ------------------------------------------------------------ Tikhonov: the bias curve
def test_tikhonov_error_shrinks_with_eps_within_the_bound_until_solver_accuracy_takes_over():
    plant, x0 = paper_example("C")
    u_past, y_ref = np.ones((plant.delay - 1, plant.nu)), np.array([1.0, -0.5, 2.0])
    law = PerfectControl(plant)
    u_law = law.control(x0, u_past, y_ref)
    r = y_ref - plant.free_response(x0, u_past)
    M = plant.CB
    s = np.linalg.svd(M, compute_uv=False)
    sigma_r = s[s > s[0] * 1e-12].min()
    errors = {}
    for eps in 10.0 ** -np.arange(1, 10):
        try:
            u = OneStepQP(plant, "tikhonov", "osqp", eps=eps).control(x0, u_past, y_ref)
        except SolverError:  # a refusal is allowed once eps is below what the solver resolves
            assert eps < 1e-6
            continue
        bound = eps * np.linalg.norm(r) / sigma_r**3
        exact = np.linalg.solve(M.T @ M + eps * np.eye(plant.nu), M.T @ r)
        # The QP solves its own problem (cost within rounding of the exact minimiser's) ...
        cost = lambda v, e=eps: np.sum((M @ v - r) ** 2) + e * v @ v  # noqa: E731
        assert cost(u) <= cost(exact) + 1e-9 * (1.0 + r @ r)
        errors[eps] = np.linalg.norm(u - u_law)
        if eps >= 1e-6:  # ... and, while eps dominates solver accuracy, stays within the bias bound
            assert errors[eps] <= bound * (1 + 1e-6) + 1e-9, eps
    large = [errors[e] for e in sorted(errors, reverse=True) if e >= 1e-6]
    assert len(large) == 6 and all(b < a / 5 for a, b in itertools.pairwise(large))  # shrinks ~ linearly in eps
    assert min(errors.values()) <= 1e-5


# ------------------------------------------------------------ input bounds: the lexicographic problem
def _lexicographic_oracle(M, r, lo, hi):
    """min ||u|| over the box among the minimisers of ||Mu - r|| over the box, without any QP solver."""
    stage1 = lsq_linear(M, r, bounds=(lo, hi), method="bvls", tol=1e-14, lsq_solver="exact")
    target = M @ stage1.x  # unique although stage1.x is not
    nu = M.shape[1]
    best = None
    for pattern in itertools.product((0, 1, 2), repeat=nu):  # each input free, at u_min or at u_max
        bound = np.array([(lo, hi)[p - 1][i] if p else 0.0 for i, p in enumerate(pattern)])
        fixed = np.array(pattern) != 0
        if not np.isfinite(bound[fixed]).all():
            continue
        u = np.where(fixed, bound, 0.0)
        if (~fixed).any():
            u[~fixed] = np.linalg.pinv(M[:, ~fixed]) @ (target - M[:, fixed] @ u[fixed])
        feasible = np.abs(M @ u - target).max() <= 1e-9 and (u >= lo - 1e-12).all() and (u <= hi + 1e-12).all()
        if feasible and (best is None or u @ u < best @ best):
            best = u  # the optimum is one of these candidates, and every feasible candidate is no shorter
    return best


def _bounded_case(name):
    plant, x0 = paper_example(name)
    y_ref = np.linspace(1.0, -0.5, plant.ny)
    free = simulate(plant, PerfectControl(plant), x0, STEPS, y_ref=y_ref)
    span = np.abs(free.u).max()
    lo = np.full(plant.nu, -0.5 * span)
    hi = np.full(plant.nu, 0.35 * span)
    hi[0] = np.inf  # one missing side
    return plant, x0, y_ref, lo, hi


@pytest.mark.parametrize("name", ["A", "B", "C"])
@pytest.mark.parametrize("solver", SOLVERS)
def test_bounded_min_norm_is_the_lexicographic_solution_and_respects_the_bounds(solver, name):
    plant, x0, y_ref, lo, hi = _bounded_case(name)
    qp = OneStepQP(plant, "min-norm", solver, u_min=lo, u_max=hi, keep_history=True)
    try:
        traj = simulate(plant, qp, x0, STEPS, y_ref=y_ref)
    except SolverError as exc:
        assert solver in MAY_REFUSE_BOUNDED, f"{solver} refused the bounded problem of {name}: {exc}"
        assert solver in str(exc) and "stage" in str(exc)
        return
    assert (traj.u >= lo).all() and (traj.u <= hi).all()  # never violated, not even by rounding
    d, active = plant.delay, 0
    for k in range(STEPS):
        r = traj.y_ref[min(k + d, STEPS)] - plant.free_response(traj.x[k], _history(traj, d, k))
        u_star = _lexicographic_oracle(plant.CB, r, lo, hi)
        tol = BOUNDED_TOL.get(solver, (TOL["bounded"], ""))[0]
        assert np.abs(traj.u[k] - u_star).max() <= tol * max(1.0, np.abs(u_star).max()), (solver, k)
        active += bool(np.isclose(u_star, lo).any() or np.isclose(u_star, hi).any())
    assert active >= STEPS // 2  # the bounds really bind
    assert all(len(records) == 2 for records in qp.history)  # two QPs per step


def test_bounded_osqp_matches_a_second_solver_on_random_plants():
    second = next(s for s in ("casadi:qpoases", "qpsolvers:daqp", "qpsolvers:clarabel") if s in SOLVERS)
    for label, plant, x0, y_ref in _random_runs(3):
        lo, hi = -0.3 * np.ones(plant.nu), 0.2 * np.ones(plant.nu)
        a = OneStepQP(plant, "min-norm", "osqp", u_min=lo, u_max=hi)
        b = OneStepQP(plant, "min-norm", second, u_min=lo, u_max=hi)
        traj = simulate(plant, a, x0, STEPS, y_ref=y_ref)
        for k in range(STEPS):
            u_past = _history(traj, plant.delay, k)
            y_k = traj.y_ref[min(k + plant.delay, STEPS)]
            u_b = b.control(traj.x[k], u_past, y_k)
            assert np.abs(traj.u[k] - u_b).max() <= TOL["bounded"], (label, k)
        assert (traj.u >= lo).all() and (traj.u <= hi).all()


def test_bounds_that_do_not_bind_give_the_law():
    plant, x0 = paper_example("B")
    traj, u_law = _run(OneStepQP(plant, u_min=-1e3, u_max=1e3), plant, x0, np.ones(plant.ny))
    assert _rel_err(traj.u, u_law) <= TOL["osqp"]


def test_fixed_input_with_equal_bounds():
    plant, x0 = paper_example("C")
    u = OneStepQP(plant, u_min=[0.1, -np.inf, -1, -1], u_max=[0.1, np.inf, 1, 1]).control(x0, None, None)
    assert u[0] == 0.1


# ------------------------------------------------------------ construction, records, failures, printing
@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        (dict(u_min=1.0, u_max=0.0), InvalidParameterError),
        (dict(u_min=[0, 0, 0, 2], u_max=1.0), InvalidParameterError),
        (dict(u_min=np.zeros(3)), DimensionError),
        (dict(u_max=[1.0, np.nan, 1.0, 1.0]), InvalidParameterError),
        (dict(u_min=np.inf), InvalidParameterError),
        (dict(formulation="min_norm"), InvalidParameterError),
        (dict(solver="no-such-solver"), InvalidParameterError),
        (dict(formulation="tikhonov", eps=0.0), InvalidParameterError),
    ],
)
def test_bad_settings_are_refused_at_construction(kwargs, error):
    plant, _ = paper_example("C")
    with pytest.raises(error) as info:
        OneStepQP(plant, **kwargs)
    assert isinstance(info.value, ValueError)


def test_plant_must_be_a_plant():
    with pytest.raises(InvalidTypeError):
        OneStepQP("plant")  # type: ignore[arg-type]


def test_inputs_are_validated_like_the_law():
    plant, x0 = paper_example("C")
    qp = OneStepQP(plant)
    with pytest.raises(DimensionError):
        qp.control(np.zeros(3), None, None)
    with pytest.raises(DimensionError):
        qp.control(x0, np.zeros((3, plant.nu)), None)
    with pytest.raises(NonFiniteError):
        qp.control(x0, None, [0.0, np.nan, 0.0])
    with pytest.raises(NonFiniteError, match="x"):  # a float array of the right shape: the fast path
        qp.control(np.array([np.nan, 0.0]), np.zeros((2, 4)), np.zeros(3))
    with pytest.raises(NonFiniteError, match="u_past"):
        qp.control(x0, np.full((2, 4), np.inf), np.zeros(3))
    with pytest.raises(InvalidTypeError):
        qp.control(x0.astype(complex), None, None)
    with pytest.raises(DimensionError):
        qp.control(x0, None, np.zeros(4))
    u_lists = qp.control(list(x0), np.zeros((2, 4)).tolist(), [1, 2, 3])  # any real array-like
    np.testing.assert_allclose(u_lists, PerfectControl(plant).control(x0, None, [1, 2, 3]), atol=1e-9)


def test_records_are_kept_per_step():
    plant, x0 = paper_example("B")
    qp = OneStepQP(plant, u_min=-0.5, u_max=0.5, keep_history=True)
    simulate(plant, qp, x0, 4, y_ref=np.ones(plant.ny))
    assert len(qp.history) == 4 and qp.last_records == qp.history[-1]
    assert qp.last_record is qp.last_records[-1] and len(qp.last_records) == 2
    # solver="auto": DAQP on both stages, the singular first one (M'M over the box) certified through CB
    assert [stage.solver for stage in qp.last_records] == list(qp.solver_names) == ["daqp", "daqp"]
    assert type(qp.solvers[0]).__name__ == "BoxLeastSquaresSolver"
    for stage in qp.last_records:
        assert stage.success and stage.status.startswith("solved" if stage.solver == "osqp" else "optimal")
        assert isinstance(stage.iterations, int) and stage.iterations > 0 and stage.solve_time > 0
    assert qp.last_solve_time == pytest.approx(sum(r.solve_time for r in qp.last_records))
    qp.clear_history()
    assert qp.history == []
    quiet = OneStepQP(plant, keep_history=False)
    quiet.control(x0)
    assert quiet.history == [] and quiet.last_record is not None


def test_the_history_is_off_by_default_and_can_be_bounded():
    """The history used to be on by default and unbounded (+62 MB over 1e5 steps of example C)."""
    plant, x0 = paper_example("C")
    default = OneStepQP(plant)
    simulate(plant, default, x0, 5)
    assert not default.keep_history and len(default.history) == 0  # old code: 5
    assert default.last_records and default.last_step is not None  # the last step is still reported
    bounded = OneStepQP(plant, keep_history=3)
    simulate(plant, bounded, x0, 7)
    assert len(bounded.history) == 3 and bounded.history[-1] == bounded.last_records
    everything = OneStepQP(plant, keep_history=True)
    simulate(plant, everything, x0, 7)
    assert len(everything.history) == 7
    for bad in (0, -2, 1.5, "all", None):
        with pytest.raises(InvalidParameterError, match="keep_history"):
            OneStepQP(plant, keep_history=bad)


def test_a_failed_solve_raises_with_its_record_and_is_kept():
    plant, x0 = paper_example("C")
    starved = {"max_iter": 1, "polishing": False}
    qp = OneStepQP(plant, solver="osqp", solver_options=starved, keep_history=True)
    with pytest.raises(SolverError) as info:
        qp.control(x0, None, [1.0, 2.0, 3.0])
    assert "min-norm" in str(info.value) and "osqp" in str(info.value)
    assert isinstance(info.value.record, SolveRecord) and not info.value.record.success
    assert qp.history[-1][-1] is info.value.record


def test_predicted_output_is_the_laws():
    plant, x0 = paper_example("A")
    y_ref = np.arange(1.0, plant.ny + 1)
    np.testing.assert_allclose(
        OneStepQP(plant).predicted_output(x0, None, y_ref),
        PerfectControl(plant).predicted_output(x0, None, y_ref),
        atol=1e-9,
    )


def test_full_rank_plant_reaches_the_reference():
    plant = Plant([[0.5, 0.1], [0.0, 0.3]], [[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0]], delay=2)
    y_ref = np.array([2.0])
    traj = simulate(plant, OneStepQP(plant), np.array([1.0, -1.0]), 6, y_ref=y_ref)
    np.testing.assert_allclose(traj.y[plant.delay :], 2.0, atol=1e-9)


def test_combinations_cover_every_formulation_and_solver():
    pairs = one_step_combinations()
    assert len(pairs) == len(FORMULATIONS) * len(SOLVERS)
    assert ("min-norm", "osqp") in pairs
    assert one_step_combinations(["osqp"]) == [(f, "osqp") for f in FORMULATIONS]


@pytest.mark.parametrize("solver", SOLVERS)
def test_controllers_print_nothing(solver, capfd):
    plant, x0 = paper_example("C")
    for formulation in FORMULATIONS:
        for bounds in ({}, {"u_min": -0.3, "u_max": 0.3}):
            try:
                simulate(plant, OneStepQP(plant, formulation, solver, **bounds), x0, 3, y_ref=np.ones(3))
            except SolverError:
                pass  # refusals are reported by exception, never by printing
    out, err = capfd.readouterr()
    assert out == "" and err == "", f"{solver}: {out!r} {err!r}"
