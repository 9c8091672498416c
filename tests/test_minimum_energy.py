"""The least input energy of perfect regulation and its controller (issue #12, item 5).

Oracles, none of them the module's matrices: the minimum-norm solution (numpy ``lstsq``) of the stacked
equality constraint ``Y = 0`` over a long horizon, built from rollouts of the plant (impulse responses through
:func:`simulate` with an open-loop input sequence); rollouts of the controller and of the law; the closed form
``||B^+ A^d x0||^2`` under Theorem 2.
"""

import copy
import pickle

import numpy as np
import pytest
import scipy.linalg

from perfect_control import (
    PAPER_EXAMPLES,
    DimensionError,
    InvalidTypeError,
    MinimumEnergy,
    MinimumEnergyControl,
    NonFiniteError,
    PerfectControl,
    Plant,
    RankConditionError,
    minimum_energy,
    paper_example,
    simulate,
)
from perfect_control.core.random_plants import random_plant, rank_deficient_plant, theorem_plant

#: Relative agreement of the energy with the stacked least-squares minimum over HORIZON steps, on loops with
#: spectral radius below 0.8: the finite-horizon minimum approaches the infinite one from below at about
#: rho^(2T) <= 0.8^120 ~ 2.5e-12; lstsq on the ~180 x 240 system, whose entries grow like the open loop
#: (spectral radius up to 1.2, so up to 1.2^60 ~ 6e4), carries up to ~1e-10 (seen: 1.1e-10 at worst, 1e-14
#: typically). 1e-8 is above both.
LSTSQ_RTOL = 1e-8
HORIZON = 60
#: Relative agreement of a rollout's sum ||u||^2 with the energy: the tail beyond ROLLOUT steps is below
#: rho^(2 ROLLOUT) ~ 1e-38 for rho <= 0.8; this is rounding of 400 steps (seen: 4e-15 at worst).
ROLLOUT_RTOL = 1e-9
ROLLOUT = 400
#: The output is zero from k = d to rounding of the states and inputs (|x|, |u| up to ~10 here).
OUTPUT_ATOL = 1e-11


class _OpenLoop:
    """Plays a given input sequence, whatever the state."""

    def __init__(self, U):
        self.U, self.k = np.asarray(U, dtype=float), 0

    def control(self, x, u_past=None, y_ref=None):
        u = self.U[self.k] if self.k < len(self.U) else np.zeros(self.U.shape[1])
        self.k += 1
        return u


def _stacked_minimum(plant, x0, u_history, T):
    """min ||U||^2 subject to y(d), ..., y(T+d-1) = 0, from rollouts of the plant.

    Returns the energy and the relative residual ``||G U + Y_free|| / max(1, ||Y_free||)``.
    """
    d, nu, ny = plant.delay, plant.nu, plant.ny
    steps = T + d
    free = simulate(plant, _OpenLoop(np.zeros((steps, nu))), x0, steps, u_history=u_history).y[d : T + d]
    # impulse responses of the plant from rest (time invariance: an input at step j shifts the response by j)
    responses = []
    for i in range(nu):
        U = np.zeros((steps, nu))
        U[0, i] = 1.0
        responses.append(simulate(plant, _OpenLoop(U), np.zeros(plant.n), steps).y)
    G = np.zeros((T * ny, T * nu))
    for j in range(T):
        for i in range(nu):
            column = np.zeros((T, ny))
            column[j:] = responses[i][d : T + d - j]  # y(d + t), t >= j, caused by u_i(j): the response at d + t - j
            G[:, j * nu + i] = column.ravel()
    U = np.linalg.lstsq(G, -free.ravel(), rcond=None)[0]
    return float(U @ U), float(np.linalg.norm(G @ U + free.ravel())) / max(1.0, float(np.linalg.norm(free)))


def _wide_cases():
    """Seeded wide plants (nu > ny, rank CB = ny) with delays 1..3, some with an unstable open loop."""
    cases = []
    for seed, (n, nu, ny, d, rho) in enumerate(
        [(4, 3, 2, 1, 0.9), (4, 3, 2, 2, 1.1), (3, 4, 2, 3, 0.8), (5, 3, 1, 2, 1.05), (4, 4, 2, 1, 1.2)]
    ):
        rng = np.random.default_rng(100 + seed)
        plant = random_plant(rng, n, nu, ny, d, spectral_radius=rho)
        x0 = rng.standard_normal(n)
        history = rng.standard_normal((d - 1, nu))
        cases.append((f"wide-{n}{nu}{ny}-d{d}", plant, x0, history))
    return cases


def _rank_c_case():
    """rank CB = rank C = 1 < ny = 2 (range CA inside range CB), outside Theorem 2."""
    rng = np.random.default_rng(7)
    plant = random_plant(rng, 4, 3, 2, 2, rank_C=1, spectral_radius=0.9)
    return ("rankC-1", plant, rng.standard_normal(4), rng.standard_normal((1, 3)))


def _square_case():
    """nu = ny = rank CB: no degrees of freedom; a stable loop on this seed."""
    rng = np.random.default_rng(11)
    plant = random_plant(rng, 3, 2, 2, 2, spectral_radius=0.7)
    return ("square", plant, rng.standard_normal(3), rng.standard_normal((1, 2)))


def _paper_cases():
    return [(name, *paper_example(name), None) for name in PAPER_EXAMPLES]


CASES = _paper_cases() + _wide_cases() + [_rank_c_case(), _square_case()]
IDS = [c[0] for c in CASES]


def test_the_cases_cover_what_they_claim():
    by_name = {c[0]: c[1] for c in CASES}
    for name, plant, *_ in CASES:
        r = np.linalg.matrix_rank(plant.CB)
        if name.startswith("wide"):
            assert plant.nu > plant.ny == r
        if name == "rankC-1":
            assert r == np.linalg.matrix_rank(plant.C) == 1 < plant.ny
    square = by_name["square"]
    assert np.linalg.matrix_rank(square.CB) == square.nu == square.ny
    # some wide plants leave the Moore–Penrose law unstable: that is where the degrees of freedom matter most
    unstable = [c for c in CASES if c[0].startswith("wide") and not PerfectControl(c[1]).deadbeat_steps()]
    radii = [np.abs(PerfectControl(c[1]).closed_loop_poles()).max() for c in unstable]
    assert max(radii) > 1.0


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_the_energy_is_the_limit_of_the_stacked_least_squares_minimum(case):
    _, plant, x0, history = case
    result = minimum_energy(plant, x0, history)
    assert isinstance(result, MinimumEnergy) and result.finite
    assert result.spectral_radius < 0.8  # the tolerance below assumes it
    E_T, residual = _stacked_minimum(plant, x0, history, HORIZON)
    assert residual <= 1e-10  # the constraint is met: perfect regulation is possible
    assert E_T <= result.energy * (1 + LSTSQ_RTOL)  # fewer constraints: never above the infinite horizon's
    assert E_T == pytest.approx(result.energy, rel=LSTSQ_RTOL)
    short, _ = _stacked_minimum(plant, x0, history, 3)
    assert short <= E_T * (1 + 1e-12)  # monotone in the horizon


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_a_rollout_of_the_controller_regulates_perfectly_at_that_energy(case):
    _, plant, x0, history = case
    result = minimum_energy(plant, x0, history)
    run = simulate(plant, result.controller, x0, ROLLOUT, u_history=history)
    assert np.abs(run.y[plant.delay :]).max() <= OUTPUT_ATOL
    assert float(np.sum(run.u**2)) == pytest.approx(result.energy, rel=ROLLOUT_RTOL)
    # x(d-1) as the rollout reaches it is the predicted state the energy is computed from
    np.testing.assert_allclose(run.x[plant.delay - 1], result.predicted_state, atol=1e-12)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_the_law_energy_is_the_rollout_of_the_law_and_never_below(case):
    _, plant, x0, history = case
    result = minimum_energy(plant, x0, history)
    run = simulate(plant, PerfectControl(plant), x0, ROLLOUT, u_history=history)
    with np.errstate(over="ignore"):  # a diverging law's inputs overflow when squared: inf is the answer
        law = float(np.sum(run.u**2))
    assert result.energy <= law * (1 + ROLLOUT_RTOL)
    if result.law_energy < np.inf:
        assert law == pytest.approx(result.law_energy, rel=ROLLOUT_RTOL)
    else:
        assert law > 1e6 * result.energy  # the law's loop diverges from this state


def _theorem_cases():
    cases = [(name, *paper_example(name)) for name in PAPER_EXAMPLES]
    for seed, (n, nu, ny, d) in enumerate([(2, 3, 4, 1), (3, 4, 3, 2), (2, 4, 5, 3)]):
        rng = np.random.default_rng(200 + seed)
        cases.append((f"theorem-{n}{nu}{ny}-d{d}", theorem_plant(rng, n, nu, ny, d), rng.standard_normal(n)))
    return cases


THEOREM = _theorem_cases()


@pytest.mark.parametrize("case", THEOREM, ids=[c[0] for c in THEOREM])
def test_under_theorem_2_the_moore_penrose_law_is_of_least_energy(case):
    _, plant, x0 = case
    assert np.linalg.matrix_rank(plant.B) == np.linalg.matrix_rank(plant.C) == plant.n
    result = minimum_energy(plant, x0)
    closed_form = float(np.sum((np.linalg.pinv(plant.B) @ np.linalg.matrix_power(plant.A, plant.delay) @ x0) ** 2))
    law = simulate(plant, PerfectControl(plant), x0, 20)
    assert result.energy == pytest.approx(closed_form, rel=1e-12)
    assert float(np.sum(law.u**2)) == pytest.approx(closed_form, rel=1e-12)
    assert result.law_energy == pytest.approx(closed_form, rel=1e-12)
    np.testing.assert_allclose(result.controller.dof_gain, 0.0, atol=1e-12)
    assert "already of least energy" in result.reason or result.degrees_of_freedom == 0
    # with a history: ||B^+ A x(d-1)||^2, x(d-1) from a rollout with zero inputs from k = 0
    if plant.delay > 1:
        history = np.random.default_rng(3).standard_normal((plant.delay - 1, plant.nu))
        idle = simulate(plant, _OpenLoop(np.zeros((plant.delay, plant.nu))), x0, plant.delay, u_history=history)
        xi = idle.x[plant.delay - 1]
        expected = float(np.sum((np.linalg.pinv(plant.B) @ plant.A @ xi) ** 2))
        assert minimum_energy(plant, x0, history).energy == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_on_wide_plants_the_degrees_of_freedom_spend_strictly_less(seed):
    rng = np.random.default_rng(300 + seed)
    plant = random_plant(rng, 4, 3, 2, 1 + seed % 3, spectral_radius=0.95)
    x0 = rng.standard_normal(4)
    result = minimum_energy(plant, x0)
    law = float(np.sum(simulate(plant, PerfectControl(plant), x0, ROLLOUT).u ** 2))
    spent = float(np.sum(simulate(plant, result.controller, x0, ROLLOUT).u ** 2))
    assert spent == pytest.approx(result.energy, rel=1e-6)
    # the Moore–Penrose law wastes energy on every seed (by 1e-4 to 0.5 of it), far beyond the rollouts' rounding
    assert law - spent > 1e-5 * law
    assert "lower the energy" in result.reason or "diverges" in result.reason


def test_an_unstable_moore_penrose_law_is_beaten_at_finite_energy():
    case = next(c for c in CASES if c[0] == "wide-442-d1")
    _, plant, x0, history = case
    assert np.abs(PerfectControl(plant).closed_loop_poles()).max() > 1.0
    result = minimum_energy(plant, x0, history)
    assert result.finite and result.law_energy == np.inf
    assert "diverges" in result.reason
    assert result.spectral_radius < 1.0


def _nonminimum_phase():
    # transmission zero at 2, nu = ny = 1: the perfect-regulating input is unique and its loop has a pole at 2
    return Plant(np.diag([0.5, 0.2]), [[1.0], [1.0]], [[1.0, -1.2]], 1)


def test_without_degrees_of_freedom_an_excited_unstable_mode_costs_infinite_energy():
    plant = _nonminimum_phase()
    result = minimum_energy(plant, [1.0, 0.0])
    assert not result.finite and result.energy == np.inf and result.law_energy == np.inf
    assert "infinite" in result.reason and "2" in result.reason and "unique" in result.reason
    # the stacked least-squares minimum grows without bound with the horizon (about 4 per step)
    energies = [_stacked_minimum(plant, [1.0, 0.0], None, T)[0] for T in (10, 20)]
    assert energies[1] > 1e5 * energies[0]


def test_without_degrees_of_freedom_a_state_in_the_stable_part_costs_finite_energy():
    plant = _nonminimum_phase()
    Phi = plant.A - plant.B @ np.linalg.pinv(plant.CB) @ plant.C @ plant.A
    values, vectors = np.linalg.eig(Phi)
    stable = np.real(vectors[:, np.argmin(np.abs(values))])
    result = minimum_energy(plant, stable)
    assert result.finite
    # 20 steps: the pole at 2 amplifies the rounding of both oracles by 2^k (1e-10 relative at k = 20)
    E_T, _ = _stacked_minimum(plant, stable, None, 20)
    assert E_T == pytest.approx(result.energy, rel=1e-9)
    run = simulate(plant, result.controller, stable, 20)
    assert float(np.sum(run.u**2)) == pytest.approx(result.energy, rel=1e-9)


def test_a_mode_the_output_never_sees_is_left_alone_even_when_unstable():
    # x1 grows by 1.5 and no output sees it; y = x2. The stabilising Riccati solution would spend energy on x1,
    # the least energy does not: u1 = -0.5 x2(0) once, u2 = 0, energy 0.25 x2(0)^2
    plant = Plant(np.diag([1.5, 0.5]), [[1.0, 1.0], [1.0, 0.0]], [[0.0, 1.0]], 1)
    x0 = np.array([1.0, 2.0])
    result = minimum_energy(plant, x0)
    assert result.energy == pytest.approx(0.25 * 2.0**2, rel=1e-12)
    E_T, _ = _stacked_minimum(plant, x0, None, 30)
    assert E_T == pytest.approx(1.0, rel=1e-9)
    assert result.spectral_radius == pytest.approx(1.5)  # the state diverges at no cost
    run = simulate(plant, result.controller, x0, 30)
    assert np.abs(run.y[1:]).max() <= OUTPUT_ATOL and float(np.sum(run.u**2)) == pytest.approx(1.0, rel=1e-12)


def test_the_controller_is_a_perfect_control_law_with_the_same_output():
    _, plant, x0, history = next(c for c in CASES if c[0] == "wide-342-d3")
    controller = MinimumEnergyControl(plant)
    law = PerfectControl(plant)
    r = np.array([0.3, -0.7])
    u, u_law = controller.control(x0, history, r), law.control(x0, history, r)
    np.testing.assert_allclose(plant.CB @ u, plant.CB @ u_law, atol=1e-12)  # the free part lies in ker CB
    assert np.linalg.norm(u - u_law) > 1e-6
    np.testing.assert_allclose(controller.predicted_output(x0, history, r), r, atol=1e-12)
    again = pickle.loads(pickle.dumps(controller))
    np.testing.assert_array_equal(again.control(x0, history, r), u)
    np.testing.assert_array_equal(copy.copy(controller).control(x0, history, r), u)
    # the cost matrix gives the energy from any state of finite energy
    xi = controller.predicted_state(x0, history)
    assert float(xi @ controller.cost_matrix @ xi) == pytest.approx(minimum_energy(plant, x0, history).energy)


def test_bad_input_is_refused():
    plant, x0 = paper_example("B")
    with pytest.raises(DimensionError):
        minimum_energy(plant, x0[:-1])
    with pytest.raises(NonFiniteError):
        minimum_energy(plant, np.full(plant.n, np.nan))
    with pytest.raises(DimensionError):
        minimum_energy(plant, x0, np.zeros((plant.delay, plant.nu)))  # one row too many
    with pytest.raises(InvalidTypeError):
        minimum_energy("paper-b", x0)
    # rank CB = 2 < rank C = 3: from a generic state C A xi has a part outside range(CB) that no input reaches
    deficient, _ = _deficient_by_B()
    assert np.linalg.matrix_rank(deficient.CB) == 2 < np.linalg.matrix_rank(deficient.C)
    x0 = np.random.default_rng(6).standard_normal(deficient.n)
    with pytest.raises(RankConditionError, match="perfect regulation is impossible from this initial state"):
        minimum_energy(deficient, x0)
    E_T, residual = _stacked_minimum(deficient, x0, None, 30)
    assert residual > 1e-3  # the oracle agrees: y(d..T+d-1) = 0 has no solution from there


def _deficient_by_B():
    """rank B = rank CB = 2 < rank C = 3: ker CB = ker B, so B N = 0 and the free inputs do nothing."""
    return random_plant(np.random.default_rng(5), 4, 3, 3, 1, rank_B=2), None


def _deficient_by_C():
    """rank B = 3, rank CB = 2 < rank C = 3: one input acts along ker C, so B N != 0; d = 2."""
    rng = np.random.default_rng(41)
    n = 5
    A = rng.standard_normal((n, n))
    A *= 0.9 / np.abs(np.linalg.eigvals(A)).max()
    C = rng.standard_normal((3, n))
    kernel = np.linalg.svd(C)[2][-1]  # C kernel = 0
    B = np.column_stack([rng.standard_normal((n, 2)), kernel])
    return Plant(A, B, C, 2), rng


def _feasible_subspace(plant, T):
    """The states x(d-1) (zero history, so x0 = A^-(d-1) x(d-1)) from which y(d..T+d-1) = 0 has a solution.

    From rollouts: ``Y_free = O x0`` column by column, the stacked input map ``G`` as in ``_stacked_minimum``;
    feasible iff ``(I - G G^+) O x0 = 0``.
    """
    d, nu, ny, n = plant.delay, plant.nu, plant.ny, plant.n
    steps = T + d
    O = np.column_stack(
        [simulate(plant, _OpenLoop(np.zeros((steps, nu))), e, steps).y[d : T + d].ravel() for e in np.eye(n)]
    )
    responses = []
    for i in range(nu):
        U = np.zeros((steps, nu))
        U[0, i] = 1.0
        responses.append(simulate(plant, _OpenLoop(U), np.zeros(n), steps).y)
    G = np.zeros((T * ny, T * nu))
    for j in range(T):
        for i in range(nu):
            column = np.zeros((T, ny))
            column[j:] = responses[i][d : T + d - j]
            G[:, j * nu + i] = column.ravel()
    residual = (np.eye(T * ny) - G @ np.linalg.pinv(G)) @ O
    x0s = scipy.linalg.null_space(residual, rcond=1e-9)
    return np.linalg.matrix_power(plant.A, d - 1) @ x0s


def _tall():
    """nu = 1 < ny = 2: rank CB = nu < ny, no degrees of freedom; d = 3."""
    return random_plant(np.random.default_rng(12), 3, 1, 2, 3), None


def _cb_zero():
    """C B = 0 (rank 0): the input reaches the output one step late; every input is free."""
    return Plant([[0.5, 1.0], [0.0, 0.3]], [[0.0], [1.0]], [[1.0, 0.0]], 1), None


@pytest.mark.parametrize(
    "make", [_deficient_by_B, _deficient_by_C, _tall, _cb_zero], ids=["B-deficient", "C-kernel", "tall", "CB=0"]
)
def test_outside_range_cb_the_regulable_states_are_the_feasible_ones_at_the_least_energy(make):
    plant, _ = make()
    M = plant.CB
    assert np.linalg.matrix_rank(M) < min(plant.ny, np.linalg.matrix_rank(plant.C))
    controller = MinimumEnergyControl(plant)
    V = controller.regulable_basis
    feasible = _feasible_subspace(plant, 30)
    assert 0 < V.shape[1] == feasible.shape[1] < plant.n
    assert scipy.linalg.subspace_angles(V, feasible).max() < 1e-9  # the same subspace (seen: ~1e-15)
    rng = np.random.default_rng(9)
    for _ in range(3):
        xi = V @ rng.standard_normal(V.shape[1])
        x0 = np.linalg.solve(np.linalg.matrix_power(plant.A, plant.delay - 1), xi)
        result = minimum_energy(plant, x0)
        assert result.finite and "can be kept only from a subspace" in result.reason
        E_T, residual = _stacked_minimum(plant, x0, None, HORIZON)
        assert residual <= 1e-10
        assert E_T == pytest.approx(result.energy, rel=LSTSQ_RTOL)
        # a short rollout: the loop across V* may be unstable, so rounding that leaves V* would grow in a long one
        run = simulate(plant, result.controller, x0, 30)
        assert np.abs(run.y[plant.delay :]).max() <= 1e-9
        assert float(np.sum(run.u**2)) == pytest.approx(result.energy, rel=1e-8)


def test_with_free_inputs_along_ker_c_they_are_needed_to_regulate():
    plant, _ = _deficient_by_C()
    controller = MinimumEnergyControl(plant)
    assert np.linalg.norm(plant.B @ controller.kernel_basis) > 0.5
    xi = controller.regulable_basis[:, 0]
    x0 = np.linalg.solve(plant.A, xi)
    law = simulate(plant, PerfectControl(plant), x0, 10)
    assert np.abs(law.y[plant.delay :]).max() > 1e-6  # the Moore–Penrose law does not regulate perfectly here
    run = simulate(plant, controller, x0, 10)
    assert np.abs(run.y[plant.delay :]).max() <= 1e-12


def test_the_docstring_example_runs():
    import doctest

    import perfect_control.core.minimum_energy as module

    outcome = doctest.testmod(module)
    assert outcome.attempted > 0 and outcome.failed == 0


def test_the_result_is_frozen():
    plant, x0 = paper_example("A")
    result = minimum_energy(plant, x0)
    with pytest.raises(AttributeError):
        result.energy = 0.0
    with pytest.raises(ValueError):
        result.predicted_state[0] = 1.0


def test_on_the_quadruple_tank_every_perfect_regulating_input_has_infinite_energy():
    # Johansson 2000 at its non-minimum-phase point, sampled at 5 s: square, so no degrees of freedom, and the
    # unique perfect-regulating input cancels the transmission zero at 1.0673 (the law's pole)
    tank = Plant.from_transfer_function(
        num=[[[1.5], [2.5]], [[2.5], [1.6]]], den=[[[63, 1], [2457, 102, 1]], [[5096, 147, 1], [91, 1]]], dt=5.0
    )
    result = minimum_energy(tank, np.ones(tank.n))
    assert result.degrees_of_freedom == 0 and not result.finite
    assert "1.067" in result.reason
    energies = [_stacked_minimum(tank, np.ones(tank.n), None, T)[0] for T in (40, 80)]
    assert energies[1] > 20 * energies[0]  # the stacked minimum grows with the horizon (seen: 0.091, 6.5)


def _sweep_case(seed):
    """A seeded random shape (n 2..5, nu 1..4, ny 1..4, d 1..3), every third with rank CB below min(nu, ny)."""
    rng = np.random.default_rng(1000 + seed)
    n, nu, ny, d = (int(v) for v in (rng.integers(2, 6), rng.integers(1, 5), rng.integers(1, 5), rng.integers(1, 4)))
    if seed % 3 == 2 and min(n, nu, ny) > 1:
        plant = rank_deficient_plant(rng, n, nu, ny, d)
    else:
        plant = random_plant(rng, n, nu, ny, d, spectral_radius=float(rng.uniform(0.5, 1.2)))
    V = MinimumEnergyControl(plant).regulable_basis  # x(d-1) drawn where perfect regulation is possible
    xi = V @ rng.standard_normal(V.shape[1])
    return plant, np.linalg.solve(np.linalg.matrix_power(plant.A, d - 1), xi)


#: The sweep's agreement with the stacked oracle. lstsq loses about cond(G) eps on these systems (seen: 7.6e-9
#: on a plant with cond(CB) = 2.9e3, whose rollout agrees with the energy to 4e-16), so 1e-6; the truncation
#: at T = 60 is below 0.8^120 ~ 2.5e-12 where it is asserted.
SWEEP_RTOL = 1e-6


def test_a_seeded_sweep_of_shapes_and_ranks_agrees_with_the_stacked_oracle():
    compared, ranks_below = 0, 0
    for seed in range(24):
        plant, x0 = _sweep_case(seed)
        result = minimum_energy(plant, x0)
        E_T, residual = _stacked_minimum(plant, x0, None, HORIZON)
        ranks_below += np.linalg.matrix_rank(plant.CB) < min(plant.nu, plant.ny)
        if not result.finite:
            continue
        assert E_T <= result.energy * (1 + SWEEP_RTOL), seed  # the finite horizon asks less
        if result.spectral_radius < 0.8:
            assert residual <= 1e-10, seed
            assert E_T == pytest.approx(result.energy, rel=SWEEP_RTOL), seed
            compared += 1
    assert compared >= 12 and ranks_below >= 5  # the sweep covers what it claims (seen: 14 and 6 of 24)
