"""Structural claims of the law's loop, checked in exact rational arithmetic (``fractions.Fraction``).

Floating point can only say "zero to rounding"; these claims are identities, so they are checked
as identities on rational data, independently of the package's numerics:

- Theorem 2 (rank B = rank C = n): ``(C B)^+ = B^+ C^+`` with ``B^+ = B'(B B')^-1`` and
  ``C^+ = (C'C)^-1 C'`` satisfies the four Penrose conditions, ``B M^+ C = I`` and the loop is
  state-deadbeat, ``Phi T = 0`` with ``Phi = (I - B M^+ C) A`` (eq. 26); the package's ``pinv`` and
  ``diagnose`` agree with the exact values;
- an invariant zero ``z`` (a left zero direction ``[w; v]``: ``w'(A - zI) + v'C = 0``, ``w'B = 0``)
  is an eigenvalue of ``(I - B X C) A`` for *every* right inverse ``X`` of ``C B``, with the left
  eigenvector ``w - C'v / z``; checked for sigma-inverses ``X = beta (M beta)^-1`` of rational
  ``beta`` (exact), and the package's ``control_zeros`` finds it;
- with ``rank C B = ny`` the rows of ``C`` are left eigenvectors of the loop at 0: ``C Phi = 0``.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from perfect_control import Plant, control_zeros, paper_example, pinv, sigma_inverse

Matrix = list[list[Fraction]]


def frac(rows) -> Matrix:
    """Exact rationals of decimal data: ``Fraction(repr(x))`` is the decimal the paper prints."""
    return [[Fraction(repr(float(x))) for x in row] for row in np.atleast_2d(np.asarray(rows, dtype=float))]


def mul(X: Matrix, Y: Matrix) -> Matrix:
    return [[sum((a * b for a, b in zip(row, col)), Fraction(0)) for col in zip(*Y)] for row in X]


def sub(X: Matrix, Y: Matrix) -> Matrix:
    return [[a - b for a, b in zip(r, s)] for r, s in zip(X, Y)]


def T(X: Matrix) -> Matrix:
    return [list(c) for c in zip(*X)]


def eye(n: int) -> Matrix:
    return [[Fraction(int(i == j)) for j in range(n)] for i in range(n)]


def inv(X: Matrix) -> Matrix:
    """Gauss–Jordan on rationals (exact); raises ZeroDivisionError when singular."""
    n = len(X)
    M = [list(r) + e for r, e in zip(X, eye(n))]
    for c in range(n):
        p = next(r for r in range(c, n) if M[r][c] != 0)
        M[c], M[p] = M[p], M[c]
        M[c] = [v / M[c][c] for v in M[c]]
        for r in range(n):
            if r != c and M[r][c] != 0:
                M[r] = [a - M[r][c] * b for a, b in zip(M[r], M[c])]
    return [r[n:] for r in M]


def is_zero(X: Matrix) -> bool:
    return all(v == 0 for row in X for v in row)


def to_float(X: Matrix) -> np.ndarray:
    return np.array([[float(v) for v in row] for row in X])


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_theorem_2_plants_are_state_deadbeat_exactly(name):
    plant, _ = paper_example(name)
    A, B, C, d = frac(plant.A), frac(plant.B), frac(plant.C), plant.delay  # the decimals the paper prints
    n = len(A)
    B_plus = mul(T(B), inv(mul(B, T(B))))  # rank B = n: right inverse, B B^+ = I
    C_plus = mul(inv(mul(T(C), C)), T(C))  # rank C = n: left inverse, C^+ C = I
    M = mul(C, B)
    X = mul(B_plus, C_plus)
    # the four Penrose conditions, exactly: X is M^+
    assert mul(mul(M, X), M) == M and mul(mul(X, M), X) == X
    assert T(mul(M, X)) == mul(M, X) and T(mul(X, M)) == mul(X, M)
    assert mul(mul(B, X), C) == eye(n)  # B M^+ C = I: the loop matrix vanishes
    Phi = mul(sub(eye(n), mul(mul(B, X), C)), A)
    blocks = [B]
    for _ in range(d - 2):
        blocks.append(mul(A, blocks[-1]))
    Ad = eye(n)
    for _ in range(d - 1):
        Ad = mul(Ad, A)
    Tmat = [a + sum((blk[i] for blk in reversed(blocks)), []) for i, a in enumerate(Ad)] if d > 1 else eye(n)
    assert is_zero(mul(Phi, Tmat))  # eq. 26: x(k+d) = 0 for every x(k) and history
    # the package's floating-point answers agree with the exact ones
    np.testing.assert_allclose(pinv(plant.CB), to_float(X), rtol=1e-12, atol=1e-12)
    diag = plant.diagnose()
    assert diag.state_deadbeat and diag.nilpotent and diag.spectral_radius == 0.0


def _plant_with_rational_zero(z: Fraction):
    """n = 3, nu = 2, ny = 1, with the left zero direction w = e1, v = 1: an invariant zero at z."""
    C = frac([[1, 2, -1]])
    B = frac([[0, 0], [1, 2], [3, -1]])  # w'B = 0
    A = frac([[0, 0, 0], [1, 0.5, -1], [0.25, 1, 0.5]])
    A[0] = [z * (j == 0) - C[0][j] for j in range(3)]  # w'(A - zI) + v C = 0
    return A, B, C


@pytest.mark.parametrize("z", [Fraction(3, 2), Fraction(-1, 2), Fraction(5, 4)])
def test_an_invariant_zero_is_a_control_zero_of_every_right_inverse_exactly(z):
    A, B, C = _plant_with_rational_zero(z)
    n, M = 3, mul(C, B)
    ell = [[Fraction(int(i == 0)) - C[0][i] / z for i in range(n)]]  # w - C'v / z, as a row
    rng = np.random.default_rng(int(z * 8) + 40)
    for _ in range(4):
        beta = frac(rng.integers(-3, 4, size=(2, 1)).astype(float) + np.array([[0.5], [0.0]]))
        X = mul(beta, inv(mul(M, beta)))  # sigma-inverse: M X = I exactly
        assert mul(M, X) == eye(1)
        Phi = mul(sub(eye(n), mul(mul(B, X), C)), A)
        assert mul(ell, Phi) == [[z * v for v in ell[0]]]  # a left eigenvector at z, whatever X
        assert is_zero(mul(C, Phi))  # rank CB = ny: C Phi = C A - M X C A = 0, the rows of C at 0
        # the package finds z among the control zeros of the same (float) inverse
        plant = Plant(to_float(A), to_float(B), to_float(C), 1)
        Xf = sigma_inverse(plant.CB, to_float(beta))
        np.testing.assert_allclose(Xf, to_float(X), rtol=1e-12, atol=1e-12)
        assert np.abs(control_zeros(plant, Xf) - float(z)).min() <= 1e-9
