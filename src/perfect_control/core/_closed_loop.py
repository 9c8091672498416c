"""Exact tests of the law's closed loop: output deadbeat, state deadbeat, nilpotent, spectral radius.

Under the law with an inverse ``X`` of ``M = C B`` and ``y_ref = 0`` the
input is ``u(k) = -X C A xi(k)`` with ``xi(k) = x(k+d-1)``, the state the
input ``u(k)`` first acts on, so

.. math::  \\xi(k+1) = \\Phi \\, \\xi(k), \\qquad \\Phi = (I - B X C) A,
           \\qquad \\xi(0) = x(d-1) = T z(0),

with ``T = [A^(d-1), A^(d-2) B, ..., B]`` acting on the initial state and
the history ``[x(0); u(-d+1); ...; u(-1)]``. Hence ``x(k) = Phi^(k-d+1) T
z(0)`` for ``k >= d-1`` and, for every initial condition and history:

- *output deadbeat*, ``y(k) = 0`` for all ``k >= d``, iff
  ``C Phi^j T = 0`` for ``j = 1..n`` (Cayley–Hamilton: ``j > n`` follows;
  ``y(d-1) = C T z(0)`` is beyond the law's reach, ``j = 0`` is not asked);
- *state deadbeat*, ``x(k) = 0`` for ``k >= d`` (eq. 26), iff ``Phi T = 0``;
- *nilpotent loop*, ``x(k) = 0`` from some step on, iff ``Phi^n T = 0``,
  equivalently the augmented closed loop
  (:meth:`~perfect_control.core.law.PerfectControl.closed_loop_matrix`) is
  nilpotent. Its poles are ``eig(Phi)`` and ``(d-1) nu`` zeros.

Each ``= 0`` is decided against the rounding of the data it is computed
from. ``Phi`` is formed with an error of about ``delta = max(n, nu, ny) eps
(1 + ||B|| ||X|| ||C||) ||A||``; ``Phi^j`` then carries about ``j delta
||Phi||^(j-1)``. The test scales ``Phi`` by ``rho_s = max(||Phi||, delta)``,
``C`` by ``||C||`` and each block of ``T`` by the product of the norms it is
made of (``(A/||A||)^i B/||B||``: a positive scaling per block, which leaves
``= 0`` unchanged), and counts a product as zero when its norm is at most
``RTOL_FACTOR (j delta/rho_s + d eps) ||T_hat||`` -- the first term the
propagated error of ``Phi``, the second that of the blocks of ``T``. A loop
with small but non-zero poles (``Phi = 1e-3 I``) is therefore not called
nilpotent: its ``Phi^n`` is well above ``delta ||Phi||^(n-1)``.

The spectral radius is ``max |eig(Phi)|``, reported as exactly 0 for a
nilpotent loop: the zero poles of a nilpotent block of size m are computed
with a spread of about ``(eps ||Phi||)^(1/m)`` (``1e-9`` for the paper's
examples), which is rounding, not dynamics. It is called 1 (a pole on the
unit circle) within ``UNIT_CIRCLE_BAND`` of it.

A non-minimum-phase plant makes the law's poles the plant's transmission
zeros: the law inverts the plant, so its closed loop cancels them (the
quadruple tank at its non-minimum-phase point, sampled at 5 s: a pole and a
transmission zero at 1.0673).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Safety factor of the zero tests over the first-order rounding estimate.
RTOL_FACTOR = 100.0
#: Relative band around 1 in which the spectral radius counts as 1: ``1e-9``,
#: above the rounding of a simple pole (``eps`` times its condition number
#: for well-conditioned loops) and far below any growth worth a warning.
UNIT_CIRCLE_BAND = 1e-9

_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class LoopTests:
    """The results of the closed-loop tests (see the module docstring).

    ``nilpotency_index`` is the smallest ``j >= 0`` with ``Phi^j T = 0`` (``None`` when the loop is not
    nilpotent): the augmented closed loop is then zero from step ``d - 1 + j`` on
    (:func:`deadbeat_steps`).
    """

    output_deadbeat: bool
    state_deadbeat: bool
    nilpotent: bool
    spectral_radius: float
    computed_spectral_radius: float
    stable: bool
    stability: str
    nilpotency_index: int | None = None


def loop_matrix(A: np.ndarray, B: np.ndarray, C: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``Phi = (I - B X C) A``, the law's loop on ``xi(k) = x(k+d-1)``."""
    return A - B @ (X @ (C @ A))


def _norm(M: np.ndarray) -> float:
    return float(np.linalg.norm(M, 2)) if M.size else 0.0


def _scaled_T(A: np.ndarray, B: np.ndarray, d: int) -> np.ndarray:
    """``[(A/a)^(d-1), (A/a)^(d-2) B/b, ..., B/b]``: the blocks of ``T``, each scaled by its data's norms."""
    a, b = _norm(A), _norm(B)
    As = A / a if a > 0 else A
    Bs = B / b if b > 0 else B
    blocks = [Bs]
    for _ in range(d - 2):
        blocks.append(As @ blocks[-1])
    blocks.reverse()
    return np.hstack([np.linalg.matrix_power(As, d - 1), *blocks]) if d > 1 else np.eye(A.shape[0])


def stability_sentence(
    rho: float, computed: float, nilpotent: bool, output_deadbeat: bool = False, free_inputs: int | None = None
) -> str:
    """The verdict in words, with the growth factor when the loop is unstable and what may help.

    ``free_inputs`` is ``nu - rank C B``, the degrees of freedom of the
    inverse (``None``: not known). With none, ``M^+`` is the only
    least-squares inverse, so no other inverse can move a pole; the sentence
    says so instead of pointing to one.
    """
    if nilpotent:
        return f"deadbeat: all poles at 0 (computed values ~{computed:.0e} are rounding of zero poles)"
    if abs(rho - 1.0) <= UNIT_CIRCLE_BAND:
        return "marginally stable: spectral radius 1 (a pole on the unit circle), the error does not decay"
    if rho > 1.0:
        return (
            f"unstable: spectral radius {rho:.4g} > 1, the error grows by about {rho:.4g} per step; "
            + (
                "C B has no kernel, so no other inverse exists to move the pole; MPC (which gives up exact "
                "tracking) may help"
                if free_inputs == 0
                else "a stabilising inverse or MPC may help"
            )
            + ("; the output is at its reference from k = d while the state and input grow" if output_deadbeat else "")
        )
    return f"stable (spectral radius {rho:.3g})"


def loop_tests(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, X: np.ndarray, d: int, free_inputs: int | None = None
) -> LoopTests:
    """Decide the closed-loop properties of the law with inverse ``X`` (module docstring).

    ``free_inputs`` (``nu - rank C B``) only shapes the stability sentence.
    """
    n = A.shape[0]
    with np.errstate(over="ignore", invalid="ignore"):
        Phi = loop_matrix(A, B, C, X)
        scale = (1.0 + _norm(B) * _norm(X) * _norm(C)) * _norm(A)
        if not (np.isfinite(Phi).all() and np.isfinite(scale)):
            nan = float("nan")
            return LoopTests(False, False, False, nan, nan, False, "unknown: the closed loop overflows", None)
        delta = max(n, B.shape[1], C.shape[0]) * _EPS * scale
        rho_s = max(_norm(Phi), delta)
        computed = float(np.abs(np.linalg.eigvals(Phi)).max()) if n else 0.0
    if rho_s == 0.0:  # Phi is exactly zero
        index = 0 if d > 1 and _norm(_scaled_T(A, B, d)) == 0.0 else 1
        return LoopTests(True, True, True, 0.0, computed, True, stability_sentence(0.0, computed, True), index)
    Ps, d_s = Phi / rho_s, delta / rho_s
    c = _norm(C)
    Cs = C / c if c > 0 else C
    P = _scaled_T(A, B, d)
    t = _norm(P)
    zero = [t == 0.0] + [False] * n  # zero[j]: Phi^j T = 0 (T = 0 only when B = 0 and A^(d-1) = 0)
    out_zero = True
    for j in range(1, n + 1):
        P = Ps @ P
        tol = RTOL_FACTOR * (j * d_s + d * _EPS) * t
        zero[j] = _norm(P) <= tol
        out_zero = out_zero and _norm(Cs @ P) <= tol
    state = n == 0 or zero[1]
    nilpotent = state or zero[n]  # Phi T = 0 implies Phi^n T = 0; decided once, consistently
    rho = 0.0 if nilpotent else computed
    stable = rho < 1.0 - UNIT_CIRCLE_BAND
    # ||Ps|| <= 1 and the threshold grows with j, so zero[j] is monotone: the first True is the index
    index = (0 if zero[0] else 1 if state else next(j for j in range(1, n + 1) if zero[j])) if nilpotent else None
    return LoopTests(
        output_deadbeat=state or out_zero,
        state_deadbeat=state,
        nilpotent=nilpotent,
        spectral_radius=rho,
        computed_spectral_radius=computed,
        stable=stable,
        stability=stability_sentence(rho, computed, nilpotent, state or out_zero, free_inputs),
        nilpotency_index=index,
    )


def deadbeat_steps(tests: LoopTests, d: int, n: int) -> int | None:
    """The smallest m with ``(A_z - B_z K)^m = 0`` on ``z = [x; u(k-1); ...; u(k-d+1)]``, from the index of ``Phi``.

    For ``m >= d`` the augmented state ``z(m)`` holds ``x(m) = Phi^(m-d+1) T z(0)`` and the inputs
    ``u(j) = -X C A Phi^j T z(0)``, ``j = m-d+1..m-1``, so ``z(m) = 0`` for every ``z(0)`` iff
    ``Phi^(m-d+1) T = 0``; for ``m < d - 1`` it still holds remembered inputs of before the start. Hence
    ``m = d - 1 + j`` with ``j`` the nilpotency index of ``Phi`` on ``range T`` (``m >= 1``); ``n`` states
    with ``j <= n``. Costs the ``n`` products of :func:`loop_tests`, not ``n + (d-1) nu`` powers of the
    augmented matrix.
    """
    j = tests.nilpotency_index
    if j is None or n == 0:
        return None
    return max(d - 1 + j, 1)
