"""The speed grid's peers and references give the right answers (issue 17). Answers only, never a timing.

``benchmarks/daqp_peer.py`` (the raw warm-started DAQP loops) and
``benchmarks/exact_reference.py`` (the grid's exact references) are checked on
tiny cases against brute-force oracles that enumerate every active set of the
box (free, at the upper or at the lower bound, for each variable) and solve
each pattern's equations with numpy: exact up to rounding whatever the solver.
``--speed-grid --quick`` itself runs as a program, its rows checked for
agreement in its report.
"""

from __future__ import annotations

import itertools
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import perfect_control as pc
from perfect_control.core.random_plants import random_plant

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

pytest.importorskip("daqp")
pytest.importorskip("quadprog")

import daqp_peer  # noqa: E402
import exact_reference  # noqa: E402

#: The raw DAQP loops at primal_tol 1e-9 agree with the enumerated optimum far below the grid's 1e-6 bar;
#: 1e-8 leaves room for the proximal iterations of the singular least-squares stage (eta_prox 1e-12).
PEER_TOL = 1e-8
#: Brute force and the polished reference solve the same KKT equations with numpy: rounding only.
EXACT_TOL = 1e-10
R = 1e-3


def brute_force_box_qp(H, f, b, first=None):
    """``argmin 1/2 z'Hz + f'z`` over ``|z| <= b`` by enumerating the 3^m active sets (H positive definite).

    The pattern whose KKT conditions hold is the optimum (a convex QP with a unique minimiser); ``first``,
    a point whose pattern is tried before the enumeration, only saves time: the KKT test decides.
    """
    m = len(f)
    at = lambda z, sign: sign * z >= b * (1 - 1e-9)  # noqa: E731
    guess = () if first is None else (tuple(np.where(at(first, 1), 1, np.where(at(first, -1), -1, 0))),)
    for pattern in itertools.chain(guess, itertools.product((0, 1, -1), repeat=m)):  # 0 free, 1 upper, -1 lower
        s = np.array(pattern)
        free = s == 0
        z = b * s.astype(float)
        if free.any():
            z[free] = np.linalg.solve(H[np.ix_(free, free)], -(f[free] + H[np.ix_(free, ~free)] @ z[~free]))
        g = H @ z + f
        if np.all(np.abs(z[free]) <= b + 1e-12) and np.all(g[s == 1] <= 1e-12) and np.all(g[s == -1] >= -1e-12):
            return z
    raise AssertionError("no active set satisfies the KKT conditions")


def brute_force_lexicographic(M, r, b):
    """The smallest input among the minimisers of ``||M u - r||`` over ``|u| <= b``, by enumeration.

    For each pattern the free part is numpy's minimum-norm least-squares solution with the fixed part at its
    bounds; the optimum is the feasible candidate of least residual, then of least norm (a candidate whose
    pattern is the optimum's own is that optimum: the argument in the module docstring of exact_reference).
    """
    best = None
    for pattern in itertools.product((0, 1, -1), repeat=M.shape[1]):
        s = np.array(pattern)
        free = s == 0
        u = b * s.astype(float)
        if free.any():
            u[free] = np.linalg.lstsq(M[:, free], r - M[:, ~free] @ u[~free], rcond=None)[0]
        if np.any(np.abs(u) > b + 1e-12):
            continue
        key = (round(float(np.linalg.norm(M @ u - r)), 10), float(np.linalg.norm(u)))
        if best is None or key < best[0]:
            best = (key, u)
    return best[1]


def small_plants():
    c, _ = pc.paper_example("C")
    return [
        pc.Plant(c.A, c.B, c.C, 1),  # rank CB = 2 < nu = 4
        c,  # d = 3
        random_plant(np.random.default_rng(7), 3, 2, 2, delay=2),
    ]


def disturbed_states(plant, count, seed, scale):
    rng = np.random.default_rng(seed)
    return [(scale * rng.standard_normal(plant.n), scale * rng.standard_normal((plant.delay - 1, plant.nu)))
            for _ in range(count)]  # fmt: skip


@pytest.mark.parametrize("index", range(3))
def test_raw_daqp_mpc_and_the_reference_match_the_enumerated_optimum(index):
    plant = small_plants()[index]
    N, bound = 2, 0.05
    A, B, C, d = plant.A, plant.B, plant.C, plant.delay
    peer = daqp_peer.RawDaqpMPC(A, B, C, d, N, R, bound)
    ref = exact_reference.ExactBoxMPC(A, B, C, d, N, R, bound)
    active = 0
    for x, up in disturbed_states(plant, 12, seed=index, scale=3.0):  # one model: warm started across the calls
        f = ref.F @ np.concatenate((x, up.reshape(-1)))
        z = brute_force_box_qp(ref.H, f, bound, first=ref.solve(f))  # the guess saves time, the KKT test decides
        active += bool(np.any(np.abs(z) >= bound * (1 - 1e-12)))
        assert np.max(np.abs(peer.control(x, up) - z[: plant.nu])) <= PEER_TOL
        assert np.max(np.abs(ref.control(x, up) - z[: plant.nu])) <= EXACT_TOL
    assert active >= 3  # the bounds are exercised, not only the unconstrained solution
    assert ref.certificate <= exact_reference.CERTIFICATE_TOL


def test_the_two_condensings_agree_with_a_rollout():
    """The peer's stacked-state prediction and the reference's output prediction are the plant's own rollout."""
    plant = random_plant(np.random.default_rng(3), 4, 2, 3, delay=1)
    N = 4
    Phi, Gamma = daqp_peer.condense(plant.A, plant.B, N)
    Psi, Theta = exact_reference.output_prediction(plant.A, plant.B, plant.C, N)
    rng = np.random.default_rng(4)
    x0, U = rng.standard_normal(plant.n), rng.standard_normal((N, plant.nu))
    x, ys, xs = x0, [], []
    for i in range(N):
        x = plant.A @ x + plant.B @ U[i]
        xs.append(x)
        ys.append(plant.C @ x)
    np.testing.assert_allclose(Phi @ x0 + Gamma @ U.reshape(-1), np.concatenate(xs), atol=1e-12)
    np.testing.assert_allclose(Psi @ x0 + Theta @ U.reshape(-1), np.concatenate(ys), atol=1e-12)


@pytest.mark.parametrize("index", range(3))
@pytest.mark.parametrize("bound", [None, 0.3])
def test_raw_daqp_one_step_matches_the_law_and_the_enumerated_lexicographic_optimum(index, bound):
    plant = small_plants()[index]
    A, B, C, d = plant.A, plant.B, plant.C, plant.delay
    peer = daqp_peer.RawDaqpOneStep(A, B, C, d, bound)
    ref = exact_reference.ExactOneStep(A, B, C, d, bound)
    M, pinv = C @ B, np.linalg.pinv(C @ B)
    rng = np.random.default_rng(10 + index)
    clipped = 0
    for x, up in disturbed_states(plant, 10, seed=index, scale=1.0):
        y_ref = rng.standard_normal(plant.ny)
        r = y_ref - ref.W @ np.concatenate((x, up.reshape(-1)))
        exact = pinv @ r if bound is None else brute_force_lexicographic(M, r, bound)
        clipped += bound is not None and bool(np.any(np.abs(pinv @ r) > bound))
        assert np.max(np.abs(peer.control(x, up, y_ref) - exact)) <= PEER_TOL
        assert np.max(np.abs(ref.control(x, up, y_ref) - exact)) <= EXACT_TOL
    if bound is not None:
        assert clipped >= 3  # the box changes the answer in a good share of the cases


def test_quick_speed_grid_runs_and_every_row_agrees(tmp_path):
    out = tmp_path / "speed.md"
    proc = subprocess.run(
        [sys.executable, "benchmarks/run.py", "--speed-grid", "--quick", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    text = out.read_text(encoding="utf-8")
    assert "## Speed against a raw DAQP loop (issue 17)" in text
    assert "**FAIL**" not in text
    detail = text.split("### MPC: every row, with its accuracy", 1)[1].split("###", 1)[0]
    rows = [ln for ln in detail.splitlines() if ln.startswith("| ") and not ln.startswith("| plant")]
    assert {"raw DAQP", "bare OSQP sparse", "MPC default"} <= {re.split(r" \| ", r)[5] for r in rows}
    for row in rows:
        cells = row.split(" | ")
        if cells[6] in ("skipped", "error"):
            continue
        assert float(cells[9]) <= float(cells[10]), row
