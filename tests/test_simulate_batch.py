"""simulate_batch against a rollout of the plant in plain numpy, its paths, and its overflow refusal.

The oracle is the plant's recursion written out here, ``x(k+1) = A x(k) + B u(k-d+1)``, one run at a
time, with the law written out too: the perfect control law from numpy's ``pinv`` of ``C B`` acting on
the state predicted by that same rollout (``u(k) = (CB)^+ [y_ref(k+d) - C A x(k+d-1)]``), or any gain
matrix ``G`` applied as ``u(k) = G [x(k); u(k-1); ...; u(k-d+1); y_ref(k+d)]``. Neither uses the
package's gains, its ``simulate`` or its batch loops.
"""

from __future__ import annotations

import importlib
import re

import numpy as np
import pytest

from perfect_control import NonFiniteError, PerfectControl, Plant, simulate_batch
from perfect_control.core.random_plants import random_plant, rank_deficient_plant

simulate_module = importlib.import_module("perfect_control.core.simulate")  # the module, not the function

#: The batch and the rollout form the same products in other orders (the batch folds ``B K`` into
#: ``A + B K`` and ``C`` into ``C (A + B K)``): rounding only, relative to each array's largest entry, over
#: stable loops of 30 steps (an unstable loop would amplify the rounding by its growth).
ROLLOUT_RTOL = 1e-11


def _reference(y_ref, k: int, ny: int) -> np.ndarray:
    """y_ref(k) as simulate defines it: None is zero, a vector is constant, rows are held at the last one."""
    if y_ref is None:
        return np.zeros(ny)
    if callable(y_ref):
        return np.asarray(y_ref(k), dtype=float)
    y_ref = np.asarray(y_ref, dtype=float)
    return y_ref if y_ref.ndim == 1 else y_ref[min(k, len(y_ref) - 1)]


def _rollout(plant: Plant, law_input, x0, hist, y_ref, steps: int):
    """One run by hand: ``(x, u, y)``, with ``law_input(x(k), [u(k-1), ..., u(k-d+1)], y_ref(k+d), pending)``
    giving u(k); ``pending`` are ``u(k-d+1), ..., u(k-1)`` in time order (for the prediction)."""
    A, B, C, d = plant.A, plant.B, plant.C, plant.delay
    inputs = [hist[d - 2 - i] for i in range(d - 1)]  # u(-d+1), ..., u(-1) in time order
    xs, us = [np.array(x0, dtype=float)], []
    for k in range(steps):
        pending = inputs[len(inputs) - (d - 1) :] if d > 1 else []
        u = law_input(xs[k], pending[::-1], _reference(y_ref, k + d, plant.ny), pending)
        us.append(u)
        inputs.append(u)
        xs.append(A @ xs[k] + B @ inputs[k])  # inputs[k] is u(k-d+1)
    xs = np.array(xs)
    return xs, np.array(us), xs @ C.T


def _perfect_control_by_hand(plant: Plant, rcond: float):
    """``u(k) = pinv(CB) [y_ref(k+d) - C A x(k+d-1)]``, the prediction rolled out over the pending inputs."""
    A, B, C = plant.A, plant.B, plant.C
    X = np.linalg.pinv(C @ B, rcond=rcond)

    def law_input(x, past, r, pending):
        xi = x
        for u in pending:  # x(k+1), ..., x(k+d-1) with the inputs already issued
            xi = A @ xi + B @ u
        return X @ (r - C @ A @ xi)

    return law_input


def _gain_by_hand(G: np.ndarray):
    def law_input(x, past, r, pending):
        return G @ np.concatenate([x, np.ravel(past), r])

    return law_input


def _assert_close(got, ref):
    np.testing.assert_allclose(got, ref, rtol=0, atol=ROLLOUT_RTOL * max(1.0, np.abs(ref).max()))


# (n, nu, ny, d, rank CB or None for full, seed): seeds whose law loop is stable (see ROLLOUT_RTOL)
CASES = [
    (6, 3, 3, 1, None, 2),
    (5, 2, 4, 2, None, 0),
    (8, 4, 3, 3, None, 1),
    (7, 4, 4, 4, 2, 1),  # rank-deficient CB
    (4, 5, 3, 5, None, 0),  # more inputs than outputs
    (20, 30, 25, 4, None, 3),  # the benchmark's shape
]
REFERENCES = ["none", "constant", "rows", "short rows", "callable"]


def _plant(n, nu, ny, d, rank, seed):
    rng = np.random.default_rng([61, seed])
    if rank is None:
        return random_plant(rng, n, nu, ny, d, spectral_radius=0.95), rng
    return rank_deficient_plant(rng, n, nu, ny, d, rank=rank), rng


def _y_ref(kind: str, rng, steps: int, ny: int):
    rows = rng.standard_normal((steps + 8, ny))
    return {
        "none": None,
        "constant": rows[0],
        "rows": rows,
        "short rows": rows[: steps + 1],  # the last row is held for y_ref(k+d) past the end
        "callable": lambda k: np.sin(0.3 * k + np.arange(ny)),
    }[kind]


@pytest.mark.parametrize("kind", REFERENCES)
@pytest.mark.parametrize("n, nu, ny, d, rank, seed", CASES)
def test_simulate_batch_equals_a_rollout_of_the_plant_under_the_law_by_hand(n, nu, ny, d, rank, seed, kind):
    plant, rng = _plant(n, nu, ny, d, rank, seed)
    law = PerfectControl(plant)
    assert np.abs(law.closed_loop_poles()).max() < 0.97  # a stable loop: see CASES
    steps, batch = 30, 6
    X0 = rng.standard_normal((batch, n))
    hist = rng.standard_normal((batch, d - 1, nu))
    y_ref = _y_ref(kind, rng, steps, ny)
    bt = simulate_batch(plant, law, X0, steps, y_ref=y_ref, u_history=hist)
    by_hand = _perfect_control_by_hand(plant, rcond=1e-10)
    runs = [_rollout(plant, by_hand, X0[i], hist[i], y_ref, steps) for i in range(batch)]
    for j, name in enumerate(("x", "u", "y")):
        ref = np.stack([r[j] for r in runs])
        assert getattr(bt, name).shape == ref.shape
        _assert_close(getattr(bt, name), ref)
    ref_rows = np.array([_reference(y_ref, k, ny) for k in range(steps + 1)])
    np.testing.assert_array_equal(bt.y_ref, ref_rows)
    one = bt.run(batch - 1)
    _assert_close(one.x, runs[-1][0])
    np.testing.assert_array_equal(one.u_history, hist[-1])


class _Gain:
    """A linear law given by its gain matrix alone."""

    def __init__(self, G):
        self.gain = G

    def control(self, x, u_past, y_ref):  # pragma: no cover - simulate_batch reads the gain only
        return self.gain @ np.concatenate([x, np.ravel(u_past), y_ref])


@pytest.mark.parametrize("d", [1, 2, 4])
def test_a_gain_that_does_not_act_on_the_prediction_runs_in_the_laws_order(d):
    rng = np.random.default_rng([62, d])
    plant = random_plant(rng, 4, 3, 2, d, spectral_radius=0.5)
    width = plant.n + (d - 1) * plant.nu + plant.ny
    G = 0.05 * rng.standard_normal((plant.nu, width))  # small: a stable loop; random: no K with G = K M
    steps, batch = 25, 5
    X0, hist = rng.standard_normal((batch, 4)), rng.standard_normal((batch, d - 1, 3))
    y_ref = rng.standard_normal((steps + 1, 2))
    bt = simulate_batch(plant, _Gain(G), X0, steps, y_ref=y_ref, u_history=hist)
    runs = [_rollout(plant, _gain_by_hand(G), X0[i], hist[i], y_ref, steps) for i in range(batch)]
    for j, name in enumerate(("x", "u", "y")):
        _assert_close(getattr(bt, name), np.stack([r[j] for r in runs]))


def test_the_perfect_control_law_takes_the_one_product_loop(monkeypatch):
    """The law's gain factors through the predicted state, so the loop in the law's order is not used."""

    def refused(*args, **kwargs):
        raise AssertionError("batch_loop was called for a law that acts on the predicted state")

    monkeypatch.setattr(simulate_module, "batch_loop", refused)
    for d in (1, 3):
        plant = random_plant(np.random.default_rng([63, d]), 5, 3, 2, d, spectral_radius=0.9)
        bt = simulate_batch(plant, PerfectControl(plant), np.ones((3, 5)), 10, y_ref=[1.0, -1.0])
        assert np.isfinite(bt.x).all()


def test_a_prediction_of_low_rank_takes_the_one_product_loop_and_equals_the_rollout(monkeypatch):
    """``A`` singular and ``B`` inside ``A``'s range: ``M = [A, B]`` has rank 2 of 4 (its ``M M^T`` is singular,
    so ``K`` comes from least squares), and the loop on the predicted state still equals the rollout."""
    monkeypatch.setattr(simulate_module, "batch_loop", None)  # the loop in the law's order is not called
    rng = np.random.default_rng(5)
    Q = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    A = Q @ np.diag([0.9, -0.6, 1e-9, 0.0]) @ Q.T
    plant = Plant(A, Q[:, :2] @ rng.standard_normal((2, 2)), rng.standard_normal((2, 4)), 2)
    assert np.linalg.matrix_rank(np.hstack([plant.A, plant.B]), tol=1e-6) == 2
    X0, hist, y_ref = rng.standard_normal((4, 4)), rng.standard_normal((4, 1, 2)), rng.standard_normal(2)
    bt = simulate_batch(plant, PerfectControl(plant), X0, 30, y_ref=y_ref, u_history=hist)
    by_hand = _perfect_control_by_hand(plant, rcond=1e-10)
    runs = [_rollout(plant, by_hand, X0[i], hist[i], y_ref, 30) for i in range(4)]
    for j, name in enumerate(("x", "u", "y")):
        _assert_close(getattr(bt, name), np.stack([r[j] for r in runs]))


def _diverging(d: int, b: float = 1.0) -> Plant:
    # x2 is out of reach of the input: the law cancels x1 and x2 grows tenfold per step whatever d is
    return Plant(np.diag([10.0, 10.0]), [[b], [0.0]], [[1.0, 0.0]], d)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_a_state_that_overflows_is_named_with_its_step_and_run(d):
    plant = _diverging(d)
    x0s = np.array([[0.0, 1.0], [0.5, 2.0], [0.0, 1e300], [0.0, 3.0]])
    # x2(k) = 10^k x2(0): 1e308 at k = 8, inf at k = 9 (the largest double is 1.8e308)
    with pytest.raises(NonFiniteError, match=r"run 2 \(row 2 of x0s\) overflowed at step 8: the state x\(9\)"):
        simulate_batch(plant, PerfectControl(plant), x0s, 20)
    ok = simulate_batch(plant, PerfectControl(plant), x0s[[0, 1, 3]], 20)  # the finite runs alone are returned
    assert np.isfinite(ok.x).all() and np.isfinite(ok.u).all()


@pytest.mark.parametrize("d", [1, 3])
def test_an_input_that_overflows_is_named_where_simulate_refuses_it(d):
    from perfect_control import simulate

    plant = _diverging(d, b=1e-10)  # u(0) = -10 x1(d-1) / 1e-10 = -1e11 x1(d-1)
    x0s = np.array([[1.0, 0.0], [1e300, 0.0]])
    with pytest.raises(NonFiniteError, match=r"run 1 \(row 1 of x0s\) overflowed at step 0: the input u\(0\)"):
        simulate_batch(plant, PerfectControl(plant), x0s, 5)
    with pytest.raises(NonFiniteError) as info:
        simulate(plant, PerfectControl(plant), x0s[1], 5)
    assert re.search(r"at step 0\b", str(info.value))
