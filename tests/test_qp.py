"""The one-step QP builders, checked without any QP solver.

Each formulation's data are checked against the mathematics they encode, with
numpy as the oracle: the KKT systems solved by ``numpy.linalg``, the law's
``pinv``, the Tikhonov bias bound ``eps ||r|| / sigma_r^3``, the rank of the
equality rows, and the affine dependence of the vectors on the parameter.
"""

from __future__ import annotations

import numpy as np
import pytest

from perfect_control import PerfectControl, Plant, PredictionModel, paper_example
from perfect_control.core.random_plants import rank_deficient_plant
from perfect_control.errors import DimensionError, InvalidParameterError, InvalidTypeError
from perfect_control.qp.one_step_problem import FORMULATIONS, build_one_step_qp, input_bounds

#: Tolerances of this module, with the reason for each.
TOL = {
    # Small dense KKT solves and pinv products of O(1) data: backward-stable LAPACK, relative to max(1, |u|).
    "kkt": 1e-10,
    # Matrices taken from the CasADi Jacobians against the numpy predictor: the same products in another order.
    "data": 1e-12,
}

EXAMPLES = ("A", "B", "C")


def _parameter(plant, seed: int) -> np.ndarray:
    rng = np.random.default_rng([41, seed])
    x = 3 * rng.standard_normal(plant.n)
    u_past = rng.standard_normal((plant.delay - 1, plant.nu))
    y_ref = rng.standard_normal(plant.ny)
    return np.concatenate([x, u_past.reshape(-1), y_ref]), (x, u_past, y_ref)


def _equality_qp_solution(P, q, E, b) -> np.ndarray:
    """argmin 1/2 z'Pz + q'z s.t. E z = b through the KKT system (lstsq: dependent rows allowed)."""
    n, m = P.shape[0], E.shape[0]
    K = np.block([[P, E.T], [E, np.zeros((m, m))]])
    sol = np.linalg.lstsq(K, np.concatenate([-q, b]), rcond=None)[0]
    return sol[:n]


def _plants():
    plants = [paper_example(name)[0] for name in EXAMPLES]
    shapes = [(3, 4, 3, 1, 2), (4, 5, 5, 3, 2), (3, 2, 4, 5, 1), (2, 3, 3, 2, 1)]
    plants += [rank_deficient_plant(np.random.default_rng([42, i]), *s) for i, s in enumerate(shapes)]
    return plants


PLANTS = _plants()
IDS = [p.name for p in PLANTS]


@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_data_come_from_the_prediction_model(plant):
    pr = build_one_step_qp(plant, "min-norm")
    model = PredictionModel(plant, horizon=1)
    Phi, H = plant.free_response_matrices
    np.testing.assert_allclose(pr.M, plant.CB, rtol=0, atol=TOL["data"])
    np.testing.assert_allclose(pr.residual_map, np.hstack([-Phi, -H, np.eye(plant.ny)]), rtol=0, atol=TOL["data"])
    np.testing.assert_array_equal(pr.M, model.Gamma)
    # M = F G with F full column rank, G orthonormal rows, rank = numerical rank of CB.
    assert pr.rank == np.linalg.matrix_rank(plant.CB) < min(plant.nu, plant.ny)
    np.testing.assert_allclose(pr.F @ pr.G, pr.M, rtol=0, atol=TOL["kkt"])
    np.testing.assert_allclose(pr.G @ pr.G.T, np.eye(pr.rank), rtol=0, atol=TOL["kkt"])
    # r = y_ref - f(k) for a concrete step.
    p, (x, u_past, y_ref) = _parameter(plant, 0)
    np.testing.assert_allclose(pr.residual(p), y_ref - plant.free_response(x, u_past), rtol=0, atol=TOL["kkt"])


@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_min_norm_is_the_law_with_independent_rows(plant):
    pr = build_one_step_qp(plant, "min-norm")
    (stage,) = pr.stages
    law = PerfectControl(plant)
    P, A = stage.problem.P.toarray(), stage.problem.A.toarray()
    np.testing.assert_array_equal(P, np.eye(plant.nu))
    assert A.shape == (pr.rank, plant.nu) and np.linalg.matrix_rank(A) == pr.rank  # independent rows
    for seed in range(3):
        p, (x, u_past, y_ref) = _parameter(plant, seed)
        q, l, u = stage.vectors(p)
        np.testing.assert_array_equal(l, u)  # equality rows
        z = _equality_qp_solution(P, q, A, l)
        u_law = law.control(x, u_past, y_ref)
        np.testing.assert_allclose(z, u_law, rtol=0, atol=TOL["kkt"] * max(1.0, np.abs(u_law).max()))
        np.testing.assert_allclose(z, np.linalg.pinv(pr.M) @ pr.residual(p), rtol=0, atol=TOL["kkt"] * 10)


@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_normal_equations_have_dependent_rows_and_the_same_solution(plant):
    pr = build_one_step_qp(plant, "normal-equations")
    (stage,) = pr.stages
    P, A = stage.problem.P.toarray(), stage.problem.A.toarray()
    assert A.shape == (plant.nu, plant.nu)
    assert np.linalg.matrix_rank(A) == pr.rank < plant.nu  # dependent rows: the trap of the normal equations
    np.testing.assert_allclose(A, pr.M.T @ pr.M, rtol=0, atol=TOL["data"])
    law = PerfectControl(plant)
    p, (x, u_past, y_ref) = _parameter(plant, 1)
    q, l, u = stage.vectors(p)
    np.testing.assert_allclose(l, pr.M.T @ pr.residual(p), rtol=0, atol=TOL["kkt"])
    z = _equality_qp_solution(P, q, A, l)
    u_law = law.control(x, u_past, y_ref)
    np.testing.assert_allclose(z, u_law, rtol=0, atol=TOL["kkt"] * max(1.0, np.abs(u_law).max()))


@pytest.mark.parametrize("eps", [1e-1, 1e-3, 1e-6])
@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_tikhonov_minimiser_and_its_bias_bound(plant, eps):
    pr = build_one_step_qp(plant, "tikhonov", eps=eps)
    (stage,) = pr.stages
    P = stage.problem.P.toarray()
    assert stage.problem.A.shape[0] == 0  # unconstrained
    assert np.linalg.eigvalsh(P).min() >= eps * (1 - 1e-9)  # strongly convex
    p, (x, u_past, y_ref) = _parameter(plant, 2)
    q, _, _ = stage.vectors(p)
    r = pr.residual(p)
    z = np.linalg.solve(P, -q)
    np.testing.assert_allclose(z, np.linalg.solve(pr.M.T @ pr.M + eps * np.eye(plant.nu), pr.M.T @ r), atol=1e-12)
    s = np.linalg.svd(pr.M, compute_uv=False)
    sigma_r = s[: pr.rank].min()
    gap = np.linalg.norm(z - PerfectControl(plant).control(x, u_past, y_ref))
    assert gap <= eps * np.linalg.norm(r) / sigma_r**3 * (1 + 1e-6) + 1e-12
    assert gap > 0.0  # biased: a real difference, not rounding, for every eps > 0 here
    assert pr.eps == eps


@pytest.mark.parametrize("plant", PLANTS, ids=IDS)
def test_least_squares_hessian_is_singular_and_the_minimiser_not_unique(plant):
    pr = build_one_step_qp(plant, "least-squares")
    (stage,) = pr.stages
    P = stage.problem.P.toarray()
    assert np.linalg.matrix_rank(P) == pr.rank < plant.nu
    p, (x, u_past, y_ref) = _parameter(plant, 3)
    q, _, _ = stage.vectors(p)
    u_law = PerfectControl(plant).control(x, u_past, y_ref)
    kernel = np.linalg.svd(pr.M)[2][pr.rank :]  # rows span ker M
    other = u_law + kernel.T @ np.arange(1.0, kernel.shape[0] + 1)

    def cost(z):
        return 0.5 * z @ P @ z + q @ z

    # Both are minimisers (gradient zero, same cost, same M u), and the law is the shorter one.
    for z in (u_law, other):
        np.testing.assert_allclose(P @ z + q, 0, atol=TOL["kkt"] * max(1.0, np.abs(q).max()))
    assert cost(other) == pytest.approx(cost(u_law), abs=TOL["kkt"] * max(1.0, abs(cost(u_law))))
    np.testing.assert_allclose(pr.M @ other, pr.M @ u_law, atol=TOL["kkt"] * max(1.0, np.abs(u_law).max()))
    assert np.linalg.norm(other) > np.linalg.norm(u_law)


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_vectors_are_affine_in_the_parameter_and_matrices_fixed(formulation):
    plant, _ = paper_example("C")
    pr = build_one_step_qp(plant, formulation, u_min=-1.0, u_max=[1.0, 2.0, np.inf, 0.5])
    rng = np.random.default_rng(43)
    for stage in pr.stages:
        k = stage.q_map.shape[1]
        a, b = rng.standard_normal(k), rng.standard_normal(k)
        v0, va, vb, vab = (stage.vectors(t) for t in (np.zeros(k), a, b, 2 * a - 3 * b))
        for i in range(3):
            finite = np.isfinite(v0[i])
            f0, fa, fb = v0[i][finite], va[i][finite], vb[i][finite]
            np.testing.assert_allclose(vab[i][finite], f0 + 2 * (fa - f0) - 3 * (fb - f0), atol=1e-12)
            np.testing.assert_array_equal(np.isfinite(vab[i]), finite)  # infinite sides stay infinite
        at = stage.at(a)
        assert at.P is stage.problem.P and at.A is stage.problem.A
        np.testing.assert_array_equal(at.q, va[0])


def test_bounds_make_min_norm_lexicographic():
    plant, _ = paper_example("C")
    lo, hi = -0.5 * np.ones(plant.nu), np.array([0.5, 0.4, np.inf, 0.3])
    for formulation in FORMULATIONS:
        pr = build_one_step_qp(plant, formulation, u_min=lo, u_max=hi)
        assert pr.bounded
        box = pr.stages[-1].problem
        A = box.A.toarray()
        np.testing.assert_array_equal(A[: plant.nu], np.eye(plant.nu))  # box rows first (DAQP's order)
        np.testing.assert_array_equal(box.l[: plant.nu], lo)
        np.testing.assert_array_equal(box.u[: plant.nu], hi)
        if formulation in ("min-norm", "normal-equations"):
            assert pr.lexicographic and len(pr.stages) == 2
            stage1, stage2 = pr.stages
            # Stage 1 is the bounded least-squares problem; stage 2 pins E u = E u*.
            np.testing.assert_allclose(stage1.problem.P.toarray(), pr.M.T @ pr.M, atol=TOL["data"])
            E = pr.G if formulation == "min-norm" else pr.M.T @ pr.M
            u_star = np.arange(1.0, plant.nu + 1)
            _, l2, u2 = stage2.vectors(u_star)
            np.testing.assert_allclose(l2[plant.nu :], E @ u_star, atol=TOL["kkt"])
            np.testing.assert_array_equal(l2[plant.nu :], u2[plant.nu :])
            np.testing.assert_array_equal(stage2.problem.P.toarray(), np.eye(plant.nu))
        else:
            assert not pr.lexicographic


def test_unbounded_problems_have_no_box_rows():
    plant, _ = paper_example("A")
    assert build_one_step_qp(plant, "tikhonov").stages[0].problem.A.shape == (0, plant.nu)
    assert not build_one_step_qp(plant, "min-norm", u_min=None, u_max=np.inf).bounded


def test_zero_cb_gives_an_empty_constraint_set():
    # B in the kernel of C: CB = 0, rank 0; the minimum-norm answer is u = 0.
    A = np.array([[0.5, 0.0], [0.0, 0.2]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    pr = build_one_step_qp(Plant(A, B, C, delay=2), "min-norm")
    assert pr.rank == 0
    assert pr.stages[0].problem.A.shape == (0, 1)
    assert pr.stages[0].l_map.shape == (0, pr.n_parameters)


def test_input_bounds_accepts_scalars_vectors_and_infinite_sides():
    lo, hi = input_bounds(-1, [1, 2, np.inf], 3)
    np.testing.assert_array_equal(lo, [-1, -1, -1])
    np.testing.assert_array_equal(hi, [1, 2, np.inf])
    lo, hi = input_bounds(None, None, 2)
    assert np.isneginf(lo).all() and np.isposinf(hi).all()
    lo, hi = input_bounds([[-np.inf], [0.0]], 0.0, 2)  # a column vector, fixed second input
    np.testing.assert_array_equal(lo, [-np.inf, 0.0])
    assert not lo.flags.writeable


@pytest.mark.parametrize(
    ("u_min", "u_max", "error", "words"),
    [
        (1.0, 0.0, InvalidParameterError, "must not exceed"),
        ([0, 0, 2], [1, 1, 1], InvalidParameterError, "u_min[2] = 2.0 > u_max[2] = 1.0"),
        ([0, 0], 1.0, DimensionError, "length nu = 3"),
        (None, np.ones(4), DimensionError, "length nu = 3"),
        (np.nan, 1.0, InvalidParameterError, "NaN"),
        (-1.0, [1, np.nan, 1], InvalidParameterError, "NaN"),
        (np.inf, None, InvalidParameterError, "no feasible input"),
        (None, -np.inf, InvalidParameterError, "no feasible input"),
        ("low", None, InvalidTypeError, "string"),
        (True, None, InvalidTypeError, "True"),
    ],
)
def test_bad_bounds_are_refused_with_a_message(u_min, u_max, error, words):
    with pytest.raises(error) as info:
        input_bounds(u_min, u_max, 3)
    assert words in str(info.value)
    if error is not InvalidTypeError:
        assert isinstance(info.value, ValueError)


def test_bad_formulation_eps_and_plant_are_refused():
    plant, _ = paper_example("B")
    with pytest.raises(InvalidParameterError, match="formulation must be one of"):
        build_one_step_qp(plant, "minimum-norm")
    with pytest.raises(InvalidParameterError):
        build_one_step_qp(plant, "tikhonov", eps=0.0)
    with pytest.raises(InvalidParameterError):
        build_one_step_qp(plant, "tikhonov", eps=-1e-3)
    with pytest.raises(InvalidParameterError, match="horizon 1"):
        build_one_step_qp(PredictionModel(plant, horizon=2))
    with pytest.raises(InvalidTypeError):
        build_one_step_qp("plant")  # type: ignore[arg-type]


def test_a_horizon_one_model_is_accepted_as_the_data_source():
    plant, _ = paper_example("B")
    model = PredictionModel(plant, horizon=1)
    pr = build_one_step_qp(model, "min-norm")
    np.testing.assert_array_equal(pr.M, model.Gamma)


def test_a_full_column_rank_cb_with_bounds_is_one_stage_and_matches_the_lexicographic_answer():
    """rank M = nu: M'M > 0, so the bounded least-squares minimiser is unique and stage 2 is that point.

    Oracle: scipy's bounded least squares (``lsq_linear``), which solves ``min ||M u - r||`` over the box.
    """
    from scipy.optimize import lsq_linear

    from perfect_control import OneStepQP
    from perfect_control.core.random_plants import random_plant

    plant = random_plant(np.random.default_rng(501), 6, 3, 4, delay=1)  # nu = 3 < ny = 4, rank CB = 3
    assert np.linalg.matrix_rank(plant.CB) == plant.nu
    for formulation in ("min-norm", "normal-equations"):
        pr = build_one_step_qp(plant, formulation, u_min=-0.2, u_max=0.2)
        assert len(pr.stages) == 1 and not pr.lexicographic
        np.testing.assert_allclose(pr.stages[0].problem.P.toarray(), pr.M.T @ pr.M, atol=TOL["data"])
    qp = OneStepQP(plant, u_min=-0.2, u_max=0.2, solver="osqp")
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, y_ref = rng.standard_normal(plant.n), rng.standard_normal(plant.ny)
        u = qp.control(x, None, y_ref)
        exact = lsq_linear(plant.CB, y_ref - plant.free_response(x), bounds=(-0.2, 0.2), tol=1e-14).x
        np.testing.assert_allclose(u, exact, atol=1e-7)  # the exact QP's tolerance
        assert len(qp.last_records) == 1
