"""The diagnosis's closed-loop tests against independent computations: eig, rollouts, transmission zeros."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from perfect_control import PerfectControl, Plant, paper_example
from perfect_control.core.examples import quadruple_tank
from perfect_control.errors import DimensionError, RankConditionError

EX_A = np.array([[0.4, -0.3], [0.2, -0.2]])
EX_C = np.array([[0.1, -0.5], [0.1, -1.0], [0.4, 0.7]])
ROW = np.array([0.5, -0.3, 0.8])


def rollout(plant, steps, rng, inverse="pinv"):
    """Simulate x(k+1) = A x(k) + B u(k-d+1) under the law from a random x0 and random input history."""
    law = PerfectControl(plant, inverse=inverse)
    d, nu = plant.delay, plant.nu
    x = rng.standard_normal(plant.n)
    u_hist = [rng.standard_normal(nu) for _ in range(d - 1)]  # u(-d+1), ..., u(-1), oldest first
    xs, ys = [x], [plant.C @ x]
    for _ in range(steps):
        u_past = np.array(u_hist[::-1]).reshape(d - 1, nu) if d > 1 else None
        u = law.control(x, u_past)
        u_hist.append(u)
        x = plant.A @ x + plant.B @ u_hist[-d]
        u_hist = u_hist[-(d - 1) :] if d > 1 else []
        xs.append(x)
        ys.append(plant.C @ x)
    return np.array(xs), np.array(ys)


def nilpotent_rank_one_b():
    """b with the paper's example-B A and C and B = [1, b]' [.5, -.3, .8] making (I - B M^+ C) A nilpotent.

    Phi has rank 1 (rank B = 1), so it is nilpotent iff trace Phi = 0, i.e.
    v' C'C A v = tr(A) v' C'C v with v = [1, b]: a quadratic in b.
    """
    G = EX_C.T @ EX_C
    Q = G @ EX_A
    Q = (Q + Q.T) / 2 - np.trace(EX_A) * G
    return float(np.roots([Q[1, 1], 2 * Q[0, 1], Q[0, 0]]).real.max())


def phi(plant, X=None):
    X = np.linalg.pinv(plant.C @ plant.B) if X is None else X
    return (np.eye(plant.n) - plant.B @ X @ plant.C) @ plant.A


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_the_papers_examples_are_deadbeat_in_every_sense(name):
    plant, _ = paper_example(name)
    diag = plant.diagnose()
    assert diag.output_deadbeat and diag.state_deadbeat and diag.nilpotent and diag.stable
    assert diag.spectral_radius == 0.0
    assert diag.stability.startswith("deadbeat: all poles at 0 (computed values ~")
    xs, _ = rollout(plant, 8, np.random.default_rng(0))
    assert np.abs(xs[plant.delay :]).max() <= 1e-13 * np.abs(xs[: plant.delay]).max()


def test_the_quadruple_tank_at_its_non_minimum_phase_point_is_unstable_at_its_transmission_zero():
    plant = quadruple_tank()
    diag = plant.diagnose()
    assert not diag.stable and not diag.nilpotent and not diag.state_deadbeat
    assert diag.output_deadbeat  # rank CB = ny: y = y_ref from k = d, the state grows behind it
    assert 1.066 < diag.spectral_radius < 1.067 + 1e-3
    # independent: finite generalised eigenvalues of the Rosenbrock pencil [[A, B], [C, 0]]
    n = plant.n
    P = np.block([[plant.A, plant.B], [plant.C, np.zeros((plant.ny, plant.nu))]])
    E = np.zeros_like(P)
    E[:n, :n] = np.eye(n)
    zeros = scipy.linalg.eig(P, E, right=False)
    zeros = zeros[np.isfinite(zeros)]
    assert abs(diag.spectral_radius - np.abs(zeros).max()) <= 1e-9
    np.testing.assert_allclose(diag.spectral_radius, np.abs(PerfectControl(plant).closed_loop_poles()).max(), 1e-12)
    assert diag.stability.startswith(
        "unstable: spectral radius 1.067 > 1, the error grows by about 1.067 per step; "
        "C B has no kernel, so no other inverse exists to move the pole; MPC (which gives up exact tracking) may help"
    )
    assert "unstable: spectral radius 1.067 > 1" in str(diag)
    # a rollout grows as rho^k, while the output stays at zero
    xs, ys = rollout(plant, 300, np.random.default_rng(1))
    norms = np.linalg.norm(xs, axis=1)
    assert abs(norms[-1] / norms[-2] - diag.spectral_radius) < 1e-6
    assert np.abs(ys[plant.delay :]).max() <= 1e-9 * norms.max()


def test_a_plant_failing_theorem_2_is_nilpotent_anyway():
    b = nilpotent_rank_one_b()
    plant = Plant(EX_A, np.outer([1.0, b], ROW), EX_C, delay=2)
    diag = plant.diagnose()
    assert diag.rank_B == 1 and not diag.theorem_conditions
    assert diag.nilpotent and diag.spectral_radius == 0.0 and diag.stable
    assert not diag.state_deadbeat  # Phi T != 0: zero after the nilpotency index, not after d steps
    assert np.linalg.norm(np.linalg.matrix_power(phi(plant), 2)) < 1e-15
    steps = PerfectControl(plant).deadbeat_steps()
    assert steps is not None and steps > plant.delay
    xs, _ = rollout(plant, 10, np.random.default_rng(2))
    assert np.abs(xs[plant.n + plant.delay - 1 :]).max() <= 1e-13 * np.abs(xs).max()
    assert np.abs(xs[plant.delay]).max() > 1e-6  # not zero at k = d


def test_a_rank_one_b_that_is_not_nilpotent_is_reported_with_its_radius():
    plant = Plant(EX_A, np.outer([1.0, 0.5], ROW), EX_C, delay=2)
    diag = plant.diagnose()
    assert not diag.nilpotent and not diag.output_deadbeat and diag.stable
    np.testing.assert_allclose(diag.spectral_radius, np.abs(np.linalg.eigvals(phi(plant))).max(), rtol=1e-12)
    _, ys = rollout(plant, 6, np.random.default_rng(3))
    assert np.abs(ys[plant.delay :]).max() > 1e-6


def test_small_poles_are_not_called_zero():
    """Phi = 1e-3 I: Phi^n = 1e-6 I is far above the rounding of Phi, so the loop is not nilpotent."""
    plant = Plant(1e-3 * np.eye(2), [[1.0], [0.0]], [[0.0, 1.0]], delay=1)  # C B = 0: X = 0, Phi = A
    diag = plant.diagnose()
    assert not diag.nilpotent and not diag.output_deadbeat and not diag.state_deadbeat
    assert diag.spectral_radius == pytest.approx(1e-3, rel=1e-12)
    assert diag.stability == "stable (spectral radius 0.001)"


@pytest.mark.parametrize("seed", range(12))
def test_the_radius_is_that_of_the_augmented_closed_loop_and_right_invertible_plants_are_output_deadbeat(seed):
    rng = np.random.default_rng(seed)
    n, ny = int(rng.integers(2, 6)), int(rng.integers(1, 3))
    nu, d = ny + int(rng.integers(0, 2)), int(rng.integers(1, 4))
    A = rng.standard_normal((n, n)) / np.sqrt(n)
    plant = Plant(A, rng.standard_normal((n, nu)), rng.standard_normal((ny, n)), d)
    diag = plant.diagnose()
    augmented = np.linalg.eigvals(PerfectControl(plant).closed_loop_matrix())
    # the augmented poles are eig(Phi) and (d-1) nu zeros; computed zero poles spread by about eps^(1/m)
    big, small = np.abs(augmented), np.abs(np.linalg.eigvals(phi(plant)))
    big, small = np.sort(big[big > 1e-3]), np.sort(small[small > 1e-3])
    np.testing.assert_allclose(big, small, rtol=1e-8)
    if not diag.nilpotent:
        np.testing.assert_allclose(diag.spectral_radius, np.abs(augmented).max(), rtol=1e-9)
    assert diag.stable == (diag.spectral_radius < 1)
    assert diag.output_deadbeat  # rank CB = ny for generic data
    xs, ys = rollout(plant, 3 * n, rng)
    scale = np.abs(plant.C).max() * np.abs(xs).max()
    assert np.abs(ys[d:]).max() <= 1e-9 * scale


def test_the_diagnosis_uses_the_inverse_it_is_given():
    rng = np.random.default_rng(7)
    plant = Plant(rng.standard_normal((3, 3)) / 2, rng.standard_normal((3, 3)), rng.standard_normal((2, 3)), 1)
    M = plant.C @ plant.B
    N = scipy.linalg.null_space(M)
    X = np.linalg.pinv(M) + N @ rng.standard_normal((1, 2))  # another right inverse
    diag = plant.diagnose(inverse=X)
    np.testing.assert_allclose(diag.spectral_radius, np.abs(np.linalg.eigvals(phi(plant, X))).max(), rtol=1e-10)
    assert diag.spectral_radius != pytest.approx(plant.diagnose().spectral_radius)
    with pytest.raises(DimensionError):
        plant.diagnose(inverse=np.zeros((2, 2)))
    with pytest.raises(RankConditionError):
        plant.diagnose(inverse=np.zeros((3, 2)))


def test_the_diagnosis_takes_a_least_squares_inverse_of_a_rank_deficient_cb():
    """X = M^+ + (I - M^+ M) W moves the loop by B (I - M^+ M) W: not at all when ker B = ker CB
    (rank B = rank CB, the deficiency in B), and generically when rank CB < rank B (here in C)."""
    from perfect_control import control_zeros, least_squares_inverse
    from perfect_control.core.random_plants import random_plant, rank_deficient_plant

    rng = np.random.default_rng(12)
    same = rank_deficient_plant(rng, 4, 3, 3, rank=2)
    X = least_squares_inverse(same.CB, rng.standard_normal((3, 3)))
    assert same.diagnose(inverse=X).spectral_radius == pytest.approx(same.diagnose().spectral_radius, rel=1e-10)
    plant = random_plant(rng, 4, 3, 3, rank_C=2)  # rank CB = 2 < rank B = 3
    X = least_squares_inverse(plant.CB, rng.standard_normal((3, 3)))
    diag = plant.diagnose(inverse=X)
    assert diag.rank_CB == 2
    rho = np.abs(control_zeros(plant, X)).max()
    np.testing.assert_allclose(diag.spectral_radius, rho, rtol=1e-10)
    np.testing.assert_allclose(rho, np.abs(np.linalg.eigvals(phi(plant, X))).max(), rtol=1e-10)
    assert diag.spectral_radius != pytest.approx(plant.diagnose().spectral_radius)
    with pytest.raises(RankConditionError, match="not a least-squares inverse"):
        plant.diagnose(inverse=np.ones((3, 3)))


def test_the_cli_says_unstable_with_the_growth_factor(tmp_path, capsys):
    from perfect_control.cli.main import main

    path = tmp_path / "qt.toml"
    path.write_text(
        "dt = 5.0\ncontinuous = true\nnum = [[[1.5], [2.5]], [[2.5], [1.6]]]\n"
        "den = [[[63, 1], [2457, 102, 1]], [[5096, 147, 1], [91, 1]]]\n"
    )
    assert main(["diagnose", str(path)]) == 0
    out = capsys.readouterr().out
    assert "unstable: spectral radius 1.067 > 1, the error grows by about 1.067 per step" in out
    assert "no other inverse exists to move the pole; MPC (which gives up exact tracking) may help" in out
    assert main(["diagnose", str(path), "--json"]) == 0
    import json

    doc = json.loads(capsys.readouterr().out)
    assert doc["stable"] is False and doc["output_deadbeat"] is True and 1.066 < doc["spectral_radius"] < 1.068


def test_an_unstable_loop_with_free_inputs_points_to_a_stabilising_inverse():
    """nu = 2, rank CB = 1: one free input, and M^+ leaves a control zero at 1.25 (numpy eig)."""
    plant = Plant([[2.0, 0.0], [0.0, 0.5]], np.eye(2), [[1.0, 1.0]], delay=2)
    X = np.linalg.pinv(plant.C @ plant.B)
    rho = np.abs(np.linalg.eigvals((np.eye(2) - plant.B @ X @ plant.C) @ plant.A)).max()
    diag = plant.diagnose()
    assert abs(diag.spectral_radius - rho) <= 1e-12 and rho > 1
    assert "unstable: spectral radius 1.25 > 1" in diag.stability
    assert "a stabilising inverse or MPC may help" in diag.stability


def test_the_built_in_quadruple_tank_is_the_transfer_function_file():
    from perfect_control.cli.main import main
    from perfect_control.io.plant_files import load_plant

    spec = load_plant("quadruple-tank")
    data = dict(
        num=[[[1.5], [2.5]], [[2.5], [1.6]]], den=[[[63, 1], [2457, 102, 1]], [[5096, 147, 1], [91, 1]]], dt=5.0
    )  # Johansson (2000), P+
    direct = Plant.from_transfer_function(**data)
    for a, b in ((spec.plant.A, direct.A), (spec.plant.B, direct.B), (spec.plant.C, direct.C)):
        np.testing.assert_array_equal(a, b)
    assert spec.plant.dt == 5.0 and not spec.x0.any()
    assert main(["diagnose", "quadruple-tank"]) == 0


def test_the_tanks_zeros_are_johanssons():
    """Johansson (2000) reports the continuous zeros 0.013 and -0.057 at P+, -0.060 and -0.018 at P-.

    Sampling by ZOH at dt maps a zero z to about exp(z dt) for small z dt (the
    sampling zeros of a relative-degree-1 pair are exact poles of the loop only at 0).
    """
    for point, expected in (("non-minimum-phase", (0.013, -0.057)), ("minimum-phase", (-0.060, -0.018))):
        plant = quadruple_tank(point)
        n = plant.n
        P = np.block([[plant.A, plant.B], [plant.C, np.zeros((2, 2))]])
        E = np.zeros_like(P)
        E[:n, :n] = np.eye(n)
        zeros = scipy.linalg.eig(P, E, right=False)
        zeros = np.sort(zeros[np.abs(zeros) < 1e8].real)[::-1]  # the pencil's infinite zeros may come out as ~1e16
        # 2-digit data and the approximate map exp(z dt): 5e-3 (the computed 0.917 is z = -0.0173 against -0.018)
        np.testing.assert_allclose(zeros, np.exp(5.0 * np.sort(expected)[::-1]), atol=5e-3)
        assert plant.diagnose().stable == (point == "minimum-phase")
