"""place_control_zeros and stabilising_inverse against independent computations: numpy eig, numpy's C B X, rollouts
of the plant, invariant zeros from square Rosenbrock pencils (scipy), and the brute-force nilpotency of the
augmented loop for deadbeat_steps."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from conftest import rng_for

from perfect_control import (
    PerfectControl,
    Plant,
    ZeroPlacementError,
    control_zeros,
    h_inverse,
    paper_example,
    place_control_zeros,
    sigma_inverse,
    stabilising_inverse,
)
from perfect_control.core.examples import quadruple_tank
from perfect_control.core.inverses import cb_rank, check_inverse
from perfect_control.core.random_plants import random_plant, theorem_plant
from perfect_control.core.zero_placement import zero_structure
from perfect_control.errors import InvalidTypeError, NonFiniteError

#: Placed zeros against numpy's eigenvalues of (I - B X C) A: distinct, well separated zeros (>= 0.1 apart) of small
#: loops, whose condition numbers stay below ~1e4 -- eps * 1e4 * a margin of 1e3.
EIG_ATOL = 1e-8
#: M X = I for the computed X, relative to max(1, ||M|| ||X||): a few products and one pseudo-inverse.
IDENTITY_RTOL = 1e-10
#: A zero of a plant computed twice (two pencils, or a pencil and a loop matrix): simple zeros of random plants.
ZERO_ATOL = 1e-7


def _eig(M):
    return np.sort_complex(np.linalg.eigvals(M))


def _phi(plant, X):
    return (np.eye(plant.n) - plant.B @ X @ plant.C) @ plant.A


def _rollout(plant, X, steps, rng):
    """x(k+1) = A x(k) + B u(k-d+1) under PerfectControl(plant, inverse=X), random x0 and input history."""
    law = PerfectControl(plant, inverse=X)
    d, nu = plant.delay, plant.nu
    x = rng.standard_normal(plant.n)
    hist = [rng.standard_normal(nu) for _ in range(d - 1)]  # oldest first
    xs = [x]
    for _ in range(steps):
        u_past = np.array(hist[::-1]).reshape(d - 1, nu) if d > 1 else None
        hist.append(law.control(x, u_past))
        x = plant.A @ x + plant.B @ hist[-d]
        hist = hist[-(d - 1) :] if d > 1 else []
        xs.append(x)
    xs = np.array(xs)
    return xs, xs @ plant.C.T


def _assert_right_inverse(plant, X):
    M = plant.CB
    s = max(1.0, np.linalg.norm(M, 2) * np.linalg.norm(X, 2))
    assert np.linalg.norm(M @ X - np.eye(plant.ny), 2) <= IDENTITY_RTOL * s
    decision = cb_rank(plant.C, plant.B)
    check_inverse(M, X, decision.rank, decision.tolerance)


def _wide_plants():
    """Seeded wide plants (nu > ny) with an unstable A, whose free part is placeable by state feedback or injection."""
    for n, nu, ny in [(2, 2, 1), (3, 3, 1), (4, 3, 2), (3, 4, 2), (4, 4, 1), (4, 5, 2)]:
        plant = random_plant(rng_for(n, nu, ny, 41), n, nu, ny, delay=1 + (n + nu) % 3, spectral_radius=1.3)
        yield pytest.param(plant, id=f"n{n}-nu{nu}-ny{ny}")


@pytest.mark.parametrize("plant", list(_wide_plants()))
def test_placed_zeros_are_the_eigenvalues_of_the_loop_and_the_output_is_zero_from_d(plant):
    structure = zero_structure(plant)
    m = structure.free_dimension
    assert structure.method in ("state feedback", "output injection")
    # rank C B = ny: the ny rows of C are left eigenvectors of Phi at 0 for every inverse (C Phi = 0)
    assert structure.fixed_zeros.size == plant.n - m and np.abs(structure.fixed_zeros).max() <= 1e-12
    assert plant.ny <= structure.fixed_zeros.size
    wanted = np.array([0.6, -0.4, 0.2 + 0.3j, 0.2 - 0.3j, -0.1][:m] if m != 3 else [0.6, 0.2 + 0.3j, 0.2 - 0.3j])
    result = place_control_zeros(plant, wanted)
    X = result.inverse
    _assert_right_inverse(plant, X)
    full = np.concatenate([np.zeros(plant.n - m), wanted])
    np.testing.assert_allclose(_eig(_phi(plant, X)), np.sort_complex(full), atol=EIG_ATOL)
    np.testing.assert_allclose(np.sort_complex(result.zeros), np.sort_complex(full), atol=EIG_ATOL)
    # the n values with the fixed ones included give the same inverse's zeros
    again = place_control_zeros(plant, full)
    np.testing.assert_allclose(_eig(_phi(plant, again.inverse)), np.sort_complex(full), atol=EIG_ATOL)
    # a rollout of the plant: y = 0 from k = d, the state decays at the slowest placed rate (0.6 here)
    xs, ys = _rollout(plant, X, 80, rng_for(plant.n, plant.nu, 42))
    d = plant.delay
    assert np.abs(ys[d:]).max() <= 1e-10 * np.abs(xs).max()
    norms = np.linalg.norm(xs, axis=1)
    assert abs(norms[-1] / norms[-2] - 0.6) <= 1e-6
    # the Moore-Penrose law on these plants: the zeros it leaves are different (the placement did something)
    assert not np.allclose(_eig(_phi(plant, np.linalg.pinv(plant.CB))), np.sort_complex(full), atol=1e-3)


def _squared_down_zeros(A, B, C, R):
    """Finite generalised eigenvalues of the square Rosenbrock pencil of (A, B R, C): a superset of the invariant
    zeros of (A, B, C), for any R."""
    n, ny = A.shape[0], C.shape[0]
    P = np.block([[A, B @ R], [C, np.zeros((ny, ny))]])
    E = np.zeros_like(P)
    E[:n, :n] = np.eye(n)
    w = scipy.linalg.eigvals(P, E)
    return w[np.isfinite(w) & (np.abs(w) < 1e8)]


def _invariant_zeros(plant, rng):
    """The invariant zeros of a wide plant: zeros common to two randomly squared-down pencils."""
    a = _squared_down_zeros(plant.A, plant.B, plant.C, rng.standard_normal((plant.nu, plant.ny)))
    b = _squared_down_zeros(plant.A, plant.B, plant.C, rng.standard_normal((plant.nu, plant.ny)))
    return np.array([z for z in a if np.abs(b - z).min() <= ZERO_ATOL * (1 + abs(z))])


def _plant_with_invariant_zero(z, seed, n=5, nu=3, ny=2):
    """A wide plant with the invariant zero z: a left zero direction (w, v), w^T B = 0, w^T (A - z I) + v^T C = 0."""
    rng = rng_for(seed)
    w, v = rng.standard_normal(n), rng.standard_normal(ny)
    C = rng.standard_normal((ny, n))
    B = rng.standard_normal((n, nu))
    B -= np.outer(w, w @ B) / (w @ w)
    A0 = rng.standard_normal((n, n)) / np.sqrt(n)
    A = A0 + np.outer(w, z * w - C.T @ v - A0.T @ w) / (w @ w)
    return Plant(A, B, C, delay=2)


@pytest.mark.parametrize("z,seed", [(1.3, 43), (0.5, 44), (-1.2, 45)])
def test_invariant_zeros_are_control_zeros_for_every_inverse_and_cannot_be_moved(z, seed):
    plant = _plant_with_invariant_zero(z, seed)
    rng = rng_for(seed, 1)
    zeros = _invariant_zeros(plant, rng)
    assert zeros.size == 1 and abs(zeros[0] - z) <= ZERO_ATOL  # the construction, checked independently
    structure = zero_structure(plant)
    assert np.abs(structure.fixed_zeros - z).min() <= ZERO_ATOL
    M, (nu, ny) = plant.CB, (plant.nu, plant.ny)
    inverses = [h_inverse(M, rng.standard_normal((nu - ny, ny))) for _ in range(3)]
    inverses += [sigma_inverse(M, rng.standard_normal((nu, ny))) for _ in range(3)]
    for X in inverses:
        assert np.abs(np.linalg.eigvals(_phi(plant, X)) - z).min() <= ZERO_ATOL
    # a placement that omits it is refused, saying which zero and why
    m = structure.free_dimension
    others = [0.1 * (j + 1) for j in range(plant.n - 1)]
    with pytest.raises(ZeroPlacementError, match="omit the fixed control zero"):
        place_control_zeros(plant, [0.0, *others])
    # one that keeps it (and the ny zeros at 0) may move the others where the structure allows
    free = [0.3, -0.2, 0.1][:m]
    try:
        result = place_control_zeros(plant, free)
    except ZeroPlacementError as exc:  # static output feedback that does not reach them: said so
        assert "static output feedback" in str(exc)
    else:
        assert np.abs(np.linalg.eigvals(_phi(plant, result.inverse)) - z).min() <= ZERO_ATOL
        _assert_right_inverse(plant, result.inverse)


def test_a_plant_the_moore_penrose_law_leaves_unstable_is_stabilised():
    """A wide plant whose M^+ loop has a zero outside the unit disc that is not an invariant zero."""
    plant = Plant([[2.0, 0.0, 0.1], [0.0, 0.5, 0.2], [0.3, 0.0, 0.9]], np.eye(3)[:, :2] + 0.1, [[1.0, 1.0, 0.0]], 2)
    mp = np.abs(np.linalg.eigvals(_phi(plant, np.linalg.pinv(plant.CB)))).max()
    assert mp > 1.1
    assert _invariant_zeros(plant, rng_for(46)).size == 0  # nothing outside the disc is fixed
    best = stabilising_inverse(plant)
    assert best.stable and best.spectral_radius < 1
    _assert_right_inverse(plant, best.inverse)
    rho = np.abs(np.linalg.eigvals(_phi(plant, best.inverse))).max()
    assert rho <= max(best.spectral_radius, 1e-4) + 1e-9  # 0 reported for a nilpotent loop, computed ~eps^(1/m)
    assert plant.diagnose(inverse=best.inverse).stable
    assert "local search" in best.method  # one degree of freedom for two free zeros: static output feedback
    xs, ys = _rollout(plant, best.inverse, 120, rng_for(47))
    # radius 0.688 at a double zero (the minimum of the radius over W): 0.688^120 * 120 ~ 4e-18
    assert np.abs(xs[-1]).max() <= 1e-12 * np.abs(xs).max()
    assert np.abs(ys[plant.delay :]).max() <= 1e-10 * np.abs(xs).max()


@pytest.mark.parametrize("n,nu,ny", [(3, 3, 1), (4, 3, 2), (5, 3, 2), (5, 4, 2), (6, 3, 1), (4, 5, 3)])
def test_stabilising_inverse_on_a_seeded_wide_family(n, nu, ny):
    plant = random_plant(rng_for(n, nu, ny, 48), n, nu, ny, delay=2, spectral_radius=1.4)
    best = stabilising_inverse(plant)
    again = stabilising_inverse(plant)
    assert np.array_equal(best.inverse, again.inverse) and best.method == again.method  # deterministic
    _assert_right_inverse(plant, best.inverse)
    computed = np.abs(np.linalg.eigvals(_phi(plant, best.inverse))).max()
    mp = np.abs(np.linalg.eigvals(_phi(plant, np.linalg.pinv(plant.CB)))).max()
    assert best.spectral_radius <= mp + 1e-12  # never worse than the Moore-Penrose law (it is the first start)
    assert best.spectral_radius >= best.lower_bound - 1e-12
    if best.spectral_radius > 0:
        # the radius's minimum over W is typically at a repeated zero, computed with a spread of ~sqrt(eps)
        assert abs(best.spectral_radius - computed) <= 1e-6
    else:  # nilpotent: the computed radius is rounding of zero poles, about (eps ||Phi||)^(1/n)
        assert computed <= 1e-3
    assert best.stable == (best.spectral_radius < 1)


def test_the_quadruple_tank_has_no_freedom_and_keeps_its_radius():
    plant = quadruple_tank()
    best = stabilising_inverse(plant)
    assert not best.stable and 1.0672 < best.spectral_radius < 1.0674
    assert abs(best.lower_bound - best.spectral_radius) <= 1e-9
    assert "square and invertible" in best.method and "no inverse of C B stabilises" in best.method
    np.testing.assert_allclose(best.inverse, np.linalg.inv(plant.CB), rtol=1e-10)
    fixed = np.sort_complex(zero_structure(plant).fixed_zeros)
    np.testing.assert_allclose(fixed, np.sort_complex(control_zeros(plant)), atol=1e-9)
    moved = fixed.copy()
    moved[np.argmax(np.abs(moved))] = 0.5
    with pytest.raises(ZeroPlacementError, match="omit the fixed control zero 1.067"):
        place_control_zeros(plant, moved)
    with pytest.raises(ZeroPlacementError, match="square and invertible"):
        place_control_zeros(plant, [0.5])


def test_bad_requests_are_refused_with_the_reason():
    plant = Plant([[2.0, 0.0], [0.0, 0.5]], np.eye(2), [[1.0, 1.0]], delay=2)
    with pytest.raises(ZeroPlacementError, match="expected the n = 2 control zeros"):
        place_control_zeros(plant, [0.1, 0.2, 0.3])
    with pytest.raises(ZeroPlacementError, match="conjugation"):
        place_control_zeros(plant, [0.0, 0.2 + 0.1j])
    with pytest.raises(NonFiniteError):
        place_control_zeros(plant, [0.0, np.nan])
    with pytest.raises(InvalidTypeError):
        place_control_zeros(plant, ["a", "b"])
    # a single input, a single output, n = 2: one zero fixed at 0 (C Phi = 0), one placed by state feedback
    result = place_control_zeros(plant, [0.5])
    np.testing.assert_allclose(_eig(_phi(plant, result.inverse)), [0.0, 0.5], atol=EIG_ATOL)
    assert "state feedback" in result.method


def _brute_force_deadbeat_steps(law):
    """The old definition: the smallest m with ||A_cl^m|| <= 1e-9 max(1, ||A_cl||)^m, by matrix powers."""
    Acl = law.closed_loop_matrix()
    scale = max(1.0, float(np.linalg.norm(Acl, 2)))
    P = np.eye(Acl.shape[0])
    for m in range(1, Acl.shape[0] + 1):
        P = P @ Acl
        if np.linalg.norm(P, 2) <= 1e-9 * scale**m:
            return m
    return None


def _deadbeat_cases():
    for n, nu, ny, d in [(2, 2, 2, 1), (2, 3, 2, 2), (3, 3, 4, 3), (2, 2, 3, 4)]:
        yield pytest.param(theorem_plant(rng_for(n, nu, ny, d, 49), n, nu, ny, d), id=f"theorem-{n}{nu}{ny}{d}")
    for n, nu, ny, d in [(4, 3, 2, 1), (3, 3, 1, 2), (3, 3, 1, 3), (4, 4, 2, 2), (4, 5, 2, 3)]:
        # deadbeat by placement (p ny >= m free zeros): nilpotent loops whose index j varies with the plant
        plant = random_plant(rng_for(n, nu, ny, d, 50), n, nu, ny, delay=d)
        best = stabilising_inverse(plant)
        assert best.spectral_radius == 0.0, best.method
        yield pytest.param((plant, best.inverse), id=f"placed-{n}{nu}{ny}{d}")
    for n, nu, ny, d in [(3, 2, 2, 1), (3, 2, 2, 3)]:
        yield pytest.param(random_plant(rng_for(n, nu, ny, d, 51), n, nu, ny, delay=d), id=f"generic-{n}{nu}{ny}{d}")


@pytest.mark.parametrize("case", list(_deadbeat_cases()))
def test_deadbeat_steps_equals_the_brute_force_nilpotency_of_the_augmented_loop(case):
    plant, X = case if isinstance(case, tuple) else (case, "pinv")
    law = PerfectControl(plant, inverse=X)
    steps = law.deadbeat_steps()
    assert steps == _brute_force_deadbeat_steps(law)
    assert (steps is not None) == plant.diagnose(inverse=X).nilpotent


def test_deadbeat_steps_at_a_long_delay_is_the_delay_under_theorem_2():
    """Example C with d = 300: x(k) = 0 from k = d, the remembered inputs too (the augmented loop is zero after
    exactly d steps: before, z holds inputs remembered from before the start). The matrix-power definition called it
    20 steps, its threshold 1e-9 ||A_cl||^m having grown above the norms it tested."""
    p, x0 = paper_example("C")
    plant = Plant(p.A, p.B, p.C, delay=300)
    assert PerfectControl(plant).deadbeat_steps() == 300
    small = Plant(p.A, p.B, p.C, delay=6)
    law = PerfectControl(small)
    assert law.deadbeat_steps() == 6 == _brute_force_deadbeat_steps(law)
    Acl = law.closed_loop_matrix()
    assert np.abs(np.linalg.matrix_power(Acl, 5)).max() > 1e-3  # not zero one step before


def _matched(a, b, atol):
    """Every value of a matched to a distinct value of b within atol."""
    rest = list(b)
    for z in a:
        gaps = [abs(z - w) for w in rest]
        assert gaps and min(gaps) <= atol, (z, rest)
        rest.pop(int(np.argmin(gaps)))
    return True


def test_the_cli_diagnoses_a_long_delay_with_the_exact_step_count_and_poles(tmp_path, capsys):
    import json

    from perfect_control.cli.main import main

    p, _ = paper_example("C")
    path = tmp_path / "c300.json"
    path.write_text(json.dumps({"A": p.A.tolist(), "B": p.B.tolist(), "C": p.C.tolist(), "delay": 300}))
    assert main(["diagnose", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["deadbeat_steps"] == 300 and len(doc["closed_loop_poles"]) == p.n + 299 * p.nu
    # a non-nilpotent loop: the poles printed are those of the augmented closed-loop matrix (numpy eig)
    plant = random_plant(rng_for(52), 3, 2, 2, delay=3, spectral_radius=1.2)
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"A": plant.A.tolist(), "B": plant.B.tolist(), "C": plant.C.tolist(), "delay": 3}))
    assert main(["diagnose", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    poles = np.array([complex(re, im) for re, im in doc["closed_loop_poles"]])
    augmented = np.linalg.eigvals(PerfectControl(plant).closed_loop_matrix())
    # zero poles of the augmented matrix's Jordan blocks are computed with a spread of ~eps^(1/size): 1e-4 here
    assert doc["deadbeat_steps"] is None and _matched(poles, augmented, 1e-4)


@pytest.mark.parametrize("n,nu,ny,rank_C,seed", [(3, 4, 3, 2, 2), (5, 4, 4, 2, 3)])
def test_a_rank_deficient_cb_places_its_zeros_with_a_least_squares_inverse(n, nu, ny, rank_C, seed):
    """rank C B = rank C < ny: X = M^+ + N W with N spanning ker M is a least-squares inverse (M X M = M, M X
    symmetric, the same projector M X = M M^+ for every W), and W moves the zeros C Phi = 0 no longer pins."""
    plant = random_plant(np.random.default_rng(seed), n, nu, ny, delay=2, rank_C=rank_C, spectral_radius=1.3)
    M = plant.CB
    assert np.linalg.matrix_rank(M) == rank_C < ny
    m = zero_structure(plant).free_dimension
    wanted = np.array([0.1, 0.3, 0.5][:m])
    result = place_control_zeros(plant, wanted)
    X = result.inverse
    scale = max(1.0, np.linalg.norm(M, 2) * np.linalg.norm(X, 2))
    assert np.linalg.norm(M @ X @ M - M, 2) <= IDENTITY_RTOL * scale * np.linalg.norm(M, 2)
    assert np.linalg.norm(M @ X - M @ np.linalg.pinv(M), 2) <= IDENTITY_RTOL * scale
    got = np.linalg.eigvals(_phi(plant, X))
    big = got[np.abs(got) > 1e-6]
    np.testing.assert_allclose(np.sort_complex(big), np.sort_complex(wanted), atol=EIG_ATOL)
    assert plant.diagnose(inverse=X).stable


def test_output_feedback_with_too_few_degrees_of_freedom_says_so():
    plant = random_plant(rng_for(6, 3, 1, 53), 6, 3, 1, delay=2)
    structure = zero_structure(plant)
    assert structure.method == "output feedback" and structure.free_dimension == 5  # p ny = 2 for 5 zeros
    with pytest.raises(ZeroPlacementError, match="generically unreachable"):
        place_control_zeros(plant, [0.1, 0.2, 0.3, 0.4, 0.5])
    # the zeros an inverse does reach are reachable, of course: those of a random H-inverse
    X = h_inverse(plant.CB, rng_for(54).standard_normal((2, 1)))
    reached = place_control_zeros(plant, np.linalg.eigvals(_phi(plant, X)))
    np.testing.assert_allclose(_eig(_phi(plant, reached.inverse)), _eig(_phi(plant, X)), atol=1e-6)


@pytest.mark.parametrize("n,nu,ny,seed", [(4, 3, 3, 3), (5, 4, 3, 4), (3, 3, 3, 5)])
def test_when_ker_cb_is_ker_b_no_zero_moves(n, nu, ny, seed):
    """rank B = rank C B (the family puts the deficiency into B): B N = 0 up to rounding, every least-squares
    inverse gives the same loop, and the structure says so instead of treating rounding as a direction."""
    from perfect_control import least_squares_inverse
    from perfect_control.core.random_plants import rank_deficient_plant

    plant = rank_deficient_plant(np.random.default_rng(seed), n, nu, ny, delay=2)
    structure = zero_structure(plant)
    assert structure.free_dimension == 0 and "B N = 0" in structure.reason
    mp = _eig(_phi(plant, np.linalg.pinv(plant.CB)))
    for k in range(3):
        X = least_squares_inverse(plant.CB, rng_for(seed, k).standard_normal((nu, ny)))
        np.testing.assert_allclose(_eig(_phi(plant, X)), mp, atol=1e-9)
    np.testing.assert_allclose(np.sort_complex(structure.fixed_zeros), mp, atol=1e-9)
    with pytest.raises(ZeroPlacementError, match="B N = 0"):
        place_control_zeros(plant, np.zeros(n))
    best = stabilising_inverse(plant)
    assert "no search" in best.method and abs(best.spectral_radius - np.abs(mp).max()) <= 1e-9
