"""``ParametricQP``: the one affine-in-theta QP of the one-step stages and both MPC formulations.

Its planned step (:meth:`~perfect_control.qp.parametric.ParametricQP.updates`,
:meth:`~perfect_control.qp.parametric.ParametricQP.vectors`) is checked against
the dense formula ``[q; l; u] = base + T theta`` with numpy, on maps of every
shape the builders make: vectors that never change, change in every entry or
in some, equality rows, and upper rows with or without their lower row's map.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from perfect_control import paper_example
from perfect_control.errors import DimensionError
from perfect_control.mpc.problem import condensed_qp, mpc_bounds, mpc_weights, sparse_qp
from perfect_control.qp.one_step_problem import FORMULATIONS, build_one_step_qp
from perfect_control.qp.parametric import ParametricQP
from perfect_control.qp.prediction import PredictionModel
from perfect_control.solvers.contract import QPProblem

#: Affine maps evaluated two ways (one product and scatter vs a dense product): rounding of O(1) sums.
TOL = 1e-12


def _random_qp(rng, nz=5, m=6, k=4, *, q="some", l_rows=(0, 2), u_rows=(0, 2, 5), equal_lu=(0,), l_is_u=False):
    """A QP with chosen dependence on theta; rows in ``equal_lu`` have the same map in l and u."""
    q_map = np.zeros((nz, k))
    if q == "all":
        q_map = rng.standard_normal((nz, k))
    elif q == "some":
        q_map[[1, 3]] = rng.standard_normal((2, k))
    l_map, u_map = np.zeros((m, k)), np.zeros((m, k))
    l_map[list(l_rows)] = rng.standard_normal((len(l_rows), k))
    u_map[list(u_rows)] = rng.standard_normal((len(u_rows), k))
    for i in equal_lu:
        u_map[i] = l_map[i]
    lo = -rng.uniform(0.1, 1.0, m)
    hi = rng.uniform(0.1, 1.0, m)
    lo[4], hi[3] = -np.inf, np.inf
    if l_is_u:
        lo = hi = np.zeros(m)
        u_map = l_map
    problem = QPProblem(sp.eye(nz, format="csc"), np.zeros(nz), sp.csc_matrix(rng.standard_normal((m, nz))), lo, hi)
    return ParametricQP.from_maps(problem, q_map, l_map, u_map), (q_map, l_map, u_map)


def _dense(qp, maps, theta):
    pr = qp.problem
    return [base + M @ theta for base, M in zip((pr.q, pr.l, pr.u), maps)]


SHAPES = {
    "q some, l and u partly paired": {},
    "q every entry": dict(q="all"),
    "q constant": dict(q="none"),
    "upper rows of their own": dict(equal_lu=()),
    "every upper row paired": dict(l_rows=(0, 2, 5), u_rows=(0, 2, 5), equal_lu=(0, 2, 5)),
    "only l changes": dict(u_rows=(), equal_lu=()),
    "equality rows only": dict(l_rows=(0, 1, 2, 3, 4, 5), u_rows=(0, 1, 2, 3, 4, 5), l_is_u=True),
    "nothing changes": dict(q="none", l_rows=(), u_rows=(), equal_lu=()),
}


@pytest.mark.parametrize("shape", SHAPES.values(), ids=SHAPES.keys())
def test_planned_step_equals_the_dense_formula(shape):
    rng = np.random.default_rng(5)
    qp, maps = _random_qp(rng, **shape)
    for _ in range(3):
        theta = rng.standard_normal(qp.n_parameters)
        want = _dense(qp, maps, theta)
        got_vectors = qp.vectors(theta)
        got_updates = qp.updates(theta)
        for i, (w, v, up) in enumerate(zip(want, got_vectors, got_updates)):
            np.testing.assert_allclose(v, w, rtol=0, atol=TOL)
            np.testing.assert_array_equal(np.isinf(v), np.isinf(w))
            if maps[i].any():
                np.testing.assert_array_equal(up, v)
            else:
                assert up is None  # a vector that never changes is not passed to the solver
        assert qp.changing == tuple(bool(M.any()) for M in maps)


def test_vectors_are_new_distinct_writable_arrays():
    rng = np.random.default_rng(6)
    for shape in SHAPES.values():
        qp, _ = _random_qp(rng, **shape)
        theta = rng.standard_normal(qp.n_parameters)
        q, l, u = qp.vectors(theta)
        assert l is not u and all(a.flags.writeable for a in (q, l, u))
        l += 1.0  # changing one leaves the others and the next call alone
        q2, l2, u2 = qp.vectors(theta)
        np.testing.assert_array_equal(u2, u)
        np.testing.assert_array_equal(l2 + 1.0, l)


def test_equality_only_stages_pass_one_array_and_paired_rows_keep_l_le_u_exactly():
    rng = np.random.default_rng(7)
    eq, _ = _random_qp(rng, **SHAPES["equality rows only"])
    _, l, u = eq.updates(rng.standard_normal(eq.n_parameters))
    assert u is l
    # Upper rows with their lower row's map share its product: l <= u to the last bit wherever l0 <= u0.
    qp, _ = _random_qp(rng, l_rows=(0, 1, 2, 5), u_rows=(0, 1, 2, 5), equal_lu=(0, 1, 2, 5))
    pr = qp.problem
    pr.l[1] = pr.u[1] = 0.3  # make row 1 an equality row (l0 = u0) before the plan is built
    qp = ParametricQP(pr, qp.rows, qp.row_map)
    for _ in range(50):
        _, l, u = qp.updates(1e3 * rng.standard_normal(qp.n_parameters))
        assert (l <= u).all() and l[1] == u[1]


def test_dense_maps_and_base_are_recovered():
    rng = np.random.default_rng(8)
    qp, (q_map, l_map, u_map) = _random_qp(rng)
    np.testing.assert_array_equal(qp.q_map, q_map)
    np.testing.assert_array_equal(qp.l_map, l_map)
    np.testing.assert_array_equal(qp.u_map, u_map)
    pr = qp.problem
    np.testing.assert_array_equal(qp.base, np.concatenate([pr.q, pr.l, pr.u]))
    np.testing.assert_array_equal(qp.rows, np.flatnonzero(np.vstack([q_map, l_map, u_map]).any(axis=1)))
    assert not qp.rows.flags.writeable and not qp.row_map.flags.writeable


def test_rows_and_map_must_fit_the_problem():
    rng = np.random.default_rng(9)
    qp, _ = _random_qp(rng)
    with pytest.raises(DimensionError, match="one row per entry"):
        ParametricQP(qp.problem, qp.rows, qp.row_map[:-1])
    with pytest.raises(DimensionError, match="ascending"):
        ParametricQP(qp.problem, qp.rows[::-1], qp.row_map)


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("bounded", [False, True])
def test_one_step_stages_are_parametric_qps(formulation, bounded):
    plant, _ = paper_example("C")
    kw = dict(u_min=-0.5, u_max=[0.5, 0.4, np.inf, 0.3]) if bounded else {}
    rng = np.random.default_rng(10)
    for stage in build_one_step_qp(plant, formulation, **kw).stages:
        assert isinstance(stage, ParametricQP)
        theta = rng.standard_normal(stage.n_parameters)
        want = _dense(stage, (stage.q_map, stage.l_map, stage.u_map), theta)
        for v, w in zip(stage.vectors(theta), want):
            np.testing.assert_allclose(v, w, rtol=0, atol=TOL)
        q, l, u = stage.updates(theta)
        assert (q is None) == (not stage.q_map.any())
        if stage.problem.n_constraints and np.array_equal(stage.problem.l, stage.problem.u):
            assert u is l  # equality rows only: one array


@pytest.mark.parametrize("build", ["condensed", "sparse"])
def test_mpc_qps_keep_rows_row_map_and_base(build):
    plant, x0 = paper_example("C")
    N = 4
    w = mpc_weights(plant, R=1e-3, R_delta=0.1)
    b = mpc_bounds(plant, u_min=-0.1, u_max=0.1, du_min=-0.05, du_max=0.05, y_min=-1.0, y_max=1.0)
    if build == "condensed":
        qp = condensed_qp(PredictionModel(plant, N), w, b, "hard")
    else:
        qp = sparse_qp(plant, N, w, b, "hard")
    rng = np.random.default_rng(11)
    theta = qp.theta(x0, rng.standard_normal((2, 4)), rng.standard_normal((N, 3)), rng.standard_normal(4))
    v = qp.base.copy()
    v[qp.rows] += qp.row_map @ theta  # the bare-OSQP benchmark peers' formula
    nz, m = qp.problem.n_variables, qp.problem.n_constraints
    q, lo, hi = qp.vectors(theta)
    np.testing.assert_allclose(q, v[:nz], rtol=0, atol=1e-10)
    np.testing.assert_allclose(lo, v[nz : nz + m], rtol=0, atol=1e-10)
    np.testing.assert_allclose(hi, v[nz + m :], rtol=0, atol=1e-10)
    assert (lo <= hi).all()
    assert qp.parametric.problem is qp.problem
