"""Property tests over seeded random plants: Theorem 2, the lstsq oracle, the error formula.

Bounded (max_examples) so the whole file runs in seconds.
"""

from __future__ import annotations

import numpy as np
from conftest import TOL
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from perfect_control import PerfectControl, simulate
from perfect_control.core.random_plants import rank_deficient_plant, theorem_plant

seeds = st.integers(0, 2**32 - 1)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 4), extra_u=st.integers(0, 3), extra_y=st.integers(0, 3), d=st.integers(1, 6))
def test_theorem_2_plants_are_deadbeat_for_every_delay(seed, n, extra_u, extra_y, d):
    rng = np.random.default_rng(seed)
    plant = theorem_plant(rng, n, n + extra_u, n + extra_y, d)
    law = PerfectControl(plant)
    diag = plant.diagnose()
    assert diag.theorem_conditions and diag.deadbeat_guaranteed
    x0 = rng.standard_normal(n) * 5
    hist = rng.standard_normal((d - 1, plant.nu))
    traj = simulate(plant, law, x0, 2 * d + 4, u_history=hist)
    # Rounding bound: the state at step d is A x(d-1) + B u(0) with B M^+ C = I only to
    # ~eps cond(B) cond(C); inputs are as large as cond(B) |x| (seen: 1.5e4 for cond(B) = 5e4).
    sB, sC = np.linalg.svd(plant.B, compute_uv=False), np.linalg.svd(plant.C, compute_uv=False)
    conditioning = (sB[0] / sB[n - 1]) * (sC[0] / sC[n - 1])
    size = np.abs(traj.x).max() + sB[0] * np.abs(traj.u).max()
    tol = TOL["deadbeat_rel"] * conditioning * size
    assert np.abs(traj.x[d:]).max() <= tol
    assert np.abs(traj.y[d:]).max() <= tol * sC[0]
    assert law.deadbeat_steps() is not None


@settings(max_examples=50, deadline=None)
@given(seed=seeds, n=st.integers(2, 5), nu=st.integers(2, 6), ny=st.integers(2, 6), d=st.integers(1, 5))
def test_rank_deficient_law_is_lstsq_min_norm_and_error_formula_holds(seed, n, nu, ny, d):
    rng = np.random.default_rng(seed)
    r = min(n, nu, ny) - 1
    plant = rank_deficient_plant(rng, n, nu, ny, d, rank=r)
    diag = plant.diagnose()
    # CB = C (B1 B2) is formed in floating point, so its "zero" singular values are
    # ~eps ||C|| ||B||, which can exceed the rule's max(m, n) eps sigma_max(CB) (seen once
    # in 3000 draws: sigma_2 = 1.5 x tol). Such a draw is a close call, not a rank-r plant.
    assume(diag.rank_decision_margin > 10)
    assert diag.rank_CB == r < min(nu, ny)
    assert not diag.deadbeat_guaranteed
    law = PerfectControl(plant)
    x = rng.standard_normal(n)
    u_past = rng.standard_normal((d - 1, nu))
    y_ref = rng.standard_normal(ny)
    M = plant.CB
    f = plant.free_response(x, u_past)
    u = law.control(x, u_past, y_ref)
    # oracle 1: numpy's least-squares minimum-norm solution of M u = y_ref - f, same cut-off rule
    u_lstsq = np.linalg.lstsq(M, y_ref - f, rcond=max(M.shape) * np.finfo(float).eps)[0]
    assert np.linalg.norm(u - u_lstsq) <= TOL["lstsq"] * max(1.0, np.linalg.norm(u_lstsq))
    # oracle 2: brute-force rollout of the plant for d steps, then the error formula
    inputs = list(u_past[::-1]) + [u]  # u(k-d+1) ... u(k)
    xk = x
    for j in range(d):
        xk = plant.step(xk, inputs[j])
    y_kd = plant.output(xk)
    expected = (np.eye(ny) - M @ np.linalg.pinv(M)) @ (f - y_ref)
    assert np.linalg.norm((y_kd - y_ref) - expected) <= TOL["error_formula"] * max(1.0, np.linalg.norm(f - y_ref))
