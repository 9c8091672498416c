"""The LQ problem behind :mod:`~perfect_control.core.minimum_energy`: its subspaces and its smallest Riccati solution.

Private helpers, one concept: minimise ``sum_k ||G xi(k)||^2 + ||w(k)||^2``
subject to ``xi(k+1) = Phi xi(k) + B_w w(k)`` from a given ``xi(0)``, and the
subspace from which the output-nulling constraint ``E xi(k) = 0`` (for every
``k``) can be kept (:func:`output_nulling_subspace`). See the module
docstring of :mod:`~perfect_control.core.minimum_energy` for the maths and the
tolerances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..errors import NonFiniteError, SolverError
from ._closed_loop import RTOL_FACTOR, UNIT_CIRCLE_BAND

__all__ = [
    "SUBSPACE_RTOL",
    "EnergyReduction",
    "solve_reduction",
    "reduction_energy",
    "output_nulling_subspace",
    "range_basis",
    "kernel_basis",
    "norm",
]

#: Relative size of the component of a state outside a subspace below which it
#: counts as inside: ``1e-8``, far above the rounding of an orthonormal basis
#: (``n eps`` times the conditioning of the subspace) and far below a
#: component a user would put in on purpose.
SUBSPACE_RTOL = 1e-8

_EPS = float(np.finfo(np.float64).eps)


def norm(M: np.ndarray) -> float:
    return float(np.linalg.norm(M, 2)) if M.size else 0.0


def range_basis(M: np.ndarray, tol: float) -> np.ndarray:
    """An orthonormal basis of ``range(M)``: the left singular vectors whose singular value exceeds ``tol``."""
    if M.size == 0:
        return np.zeros((M.shape[0], 0))
    U, s, _ = np.linalg.svd(M, full_matrices=False)
    return U[:, s > tol]


def _complement(V: np.ndarray) -> np.ndarray:
    """An orthonormal basis of the orthogonal complement of the columns of ``V`` (orthonormal)."""
    n, k = V.shape
    if k == 0:
        return np.eye(n)
    U = np.linalg.svd(V, full_matrices=True)[0]
    return U[:, k:]


def _seen_subspace(Phi: np.ndarray, G: np.ndarray, a_scale: float) -> np.ndarray:
    """An orthonormal basis of the orthogonal complement of the unobservable subspace of ``(G, Phi)``.

    The unobservable subspace is the kernel of ``[G; G Phi; ...; G Phi^(n-1)]``,
    computed with ``G`` scaled to unit norm and ``Phi`` divided by
    ``max(||Phi||, a_scale)`` (a positive scaling per block leaves the kernel
    unchanged; ``a_scale = ||A||`` keeps a ``Phi`` that is rounding of zero,
    as under Theorem 2, from being blown up to unit norm). Block ``j`` carries a rounding of about
    ``(j + 1) n eps``, so a singular value counts as zero when it is at most
    ``RTOL_FACTOR n^2 max(rows) eps`` (the stacked matrix has norm at most
    ``sqrt(n)``).
    """
    n = Phi.shape[0]
    g, p = norm(G), max(norm(Phi), a_scale)
    if g == 0.0:
        return np.zeros((n, 0))
    Gs, Ps = G / g, (Phi / p if p > 0 else Phi)
    blocks = [Gs]
    for _ in range(n - 1):
        blocks.append(blocks[-1] @ Ps)
    O = np.vstack(blocks)
    _, s, Vt = np.linalg.svd(O, full_matrices=False)
    tol = RTOL_FACTOR * n * n * max(O.shape) * _EPS
    return Vt[s > tol].T


def _reachable_subspace(A: np.ndarray, B: np.ndarray, b_scale: float) -> np.ndarray:
    """An orthonormal basis of ``range [B, A B, ..., A^(n-1) B]`` (orthonormal Krylov iteration).

    ``B`` counts as zero below ``RTOL_FACTOR max(n, m) eps b_scale`` (``b_scale``
    the size of its rounding: for ``B N``, ``||B||`` times the conditioning
    ``||C|| ||B|| / sigma_r`` of the computed ``N``); each new
    direction ``A V`` (``V`` orthonormal) below ``RTOL_FACTOR n eps max(1, ||A||)``.
    """
    n, m = B.shape
    R = range_basis(B, RTOL_FACTOR * max(n, m, 1) * _EPS * b_scale)
    tol = RTOL_FACTOR * max(n, 1) * _EPS * max(1.0, norm(A))
    while 0 < R.shape[1] < n:
        grown = range_basis(np.hstack([R, A @ R]), tol)
        if grown.shape[1] <= R.shape[1]:
            break
        R = grown
    return R


def _stable_subspace(A: np.ndarray) -> np.ndarray:
    """An orthonormal basis of the modal subspace of the poles with ``|lambda| < 1 - UNIT_CIRCLE_BAND`` (real Schur)."""
    if A.shape[0] == 0:
        return np.zeros((0, 0))
    inside = (1.0 - UNIT_CIRCLE_BAND) ** 2
    _, Z, sdim = scipy.linalg.schur(A, output="real", sort=lambda re, im: re * re + im * im < inside)
    return Z[:, :sdim]


@dataclass(frozen=True)
class EnergyReduction:
    """The LQ problem on the degrees of freedom, solved once per plant (module docstring).

    ``basis`` (n x w) is ``W`` in the coordinates of ``xi``; ``cost`` (w x w)
    is ``P_W``; ``gain`` (m x n) is ``K`` of ``w = -K xi``; ``seen`` (n x o) the
    basis of the seen part; ``excluded`` the poles of the modes outside ``W``.
    """

    basis: np.ndarray
    cost: np.ndarray
    gain: np.ndarray
    seen: np.ndarray
    excluded: np.ndarray


def solve_reduction(Phi: np.ndarray, BN: np.ndarray, G: np.ndarray, a_scale: float, b_scale: float) -> EnergyReduction:
    """Minimise ``sum ||G xi||^2 + ||w||^2`` subject to ``xi(k+1) = Phi xi + BN w`` (module docstring, steps 1-3)."""
    n, m = BN.shape
    T = _seen_subspace(Phi, G, a_scale)
    A_o, B_o, G_o = T.T @ Phi @ T, T.T @ BN, G @ T
    o = T.shape[1]
    reach = _reachable_subspace(A_o, B_o, b_scale)
    stable = _stable_subspace(A_o)
    span = np.hstack([reach, stable])
    W = range_basis(span, RTOL_FACTOR * max(o, 1) * _EPS)  # both parts orthonormal: singular values <= sqrt(2)
    if W.shape[1] == o:
        W = np.eye(o)
    rest = _complement(W)
    excluded = np.linalg.eigvals(rest.T @ A_o @ rest) if rest.shape[1] else np.zeros(0, dtype=complex)
    A_w, B_w, G_w = W.T @ A_o @ W, W.T @ B_o, G_o @ W
    Q = G_w.T @ G_w
    w = W.shape[1]
    gain_w = np.zeros((m, w))
    try:
        if w == 0:
            P = np.zeros((0, 0))
        elif reach.shape[1] == 0:  # no free input reaches the seen part: the Lyapunov equation of the law's loop
            P = scipy.linalg.solve_discrete_lyapunov(A_w.T, Q)
        else:
            P = scipy.linalg.solve_discrete_are(A_w, B_w, Q, np.eye(m))
            gain_w = np.linalg.solve(np.eye(m) + B_w.T @ P @ B_w, B_w.T @ P @ A_w)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SolverError(
            f"the Riccati equation of the minimum-energy problem could not be solved ({exc}): the loop on the "
            "degrees of freedom is too badly conditioned. Rescale the plant's states or inputs."
        ) from exc
    P = (P + P.T) / 2
    if not (np.isfinite(P).all() and np.isfinite(gain_w).all()):
        raise NonFiniteError(
            "the minimum-energy cost matrix is not finite: the Riccati solution overflowed. Rescale the plant."
        )
    V = T @ W
    for a in (V, P, excluded):
        a.setflags(write=False)
    gain = gain_w @ V.T
    gain.setflags(write=False)
    return EnergyReduction(basis=V, cost=P, gain=gain, seen=T, excluded=excluded)


def reduction_energy(reduction: EnergyReduction, xi: np.ndarray) -> tuple[float, np.ndarray]:
    """The least cost from ``xi`` (inf outside the stabilisable subspace) and the poles it would excite there."""
    seen = reduction.seen.T @ xi
    V = reduction.basis
    eta = V.T @ xi
    outside = seen - (reduction.seen.T @ V) @ eta
    if norm(outside) > SUBSPACE_RTOL * norm(seen):
        return float("inf"), reduction.excluded
    return max(float(eta @ reduction.cost @ eta), 0.0), np.zeros(0, dtype=complex)


def kernel_basis(M: np.ndarray, tol: float) -> np.ndarray:
    """An orthonormal basis of ``ker M``: the right singular vectors beyond the singular values above ``tol``."""
    cols = M.shape[1]
    if M.shape[0] == 0:
        return np.eye(cols)
    _, s, Vt = np.linalg.svd(M, full_matrices=True)
    return Vt[int(np.count_nonzero(s > tol)) :].T


def output_nulling_subspace(
    Phi: np.ndarray, B_w: np.ndarray, E: np.ndarray, a_scale: float, b_scale: float
) -> np.ndarray:
    """An orthonormal basis of ``V*``: the largest subspace from which ``E xi(k) = 0`` can be kept for every ``k``.

    ``xi(k+1) = Phi xi(k) + B_w w(k)``; ``V*`` is the largest subspace inside
    ``ker E`` that ``Phi`` maps into itself plus ``range(B_w)``, the limit of
    ``V_0 = ker E``, ``V_(i+1) = ker E  ∩  Phi^-1 (V_i + range B_w)`` (at most
    ``n`` steps). Each kernel is taken of ``E`` scaled to unit norm stacked
    over ``S_perp^T Phi / max(||Phi||, a_scale)`` (``S_perp`` spanning the
    complement of ``V_i + range B_w``), a singular value counting as zero at
    ``RTOL_FACTOR n max(rows) eps`` or below; ``B_w`` counts as zero below
    ``RTOL_FACTOR max(n, m) eps b_scale``.
    """
    n, m = B_w.shape
    e = norm(E)
    if e == 0.0:
        return np.eye(n)
    Es, Ps = E / e, Phi / max(norm(Phi), a_scale, 1e-300)
    R_B = range_basis(B_w, RTOL_FACTOR * max(n, m, 1) * _EPS * b_scale)
    V = kernel_basis(Es, RTOL_FACTOR * n * max(E.shape) * _EPS)
    while V.shape[1] > 0:
        S = range_basis(np.hstack([V, R_B]), RTOL_FACTOR * max(n, 1) * _EPS)
        S_perp = _complement(S)
        stacked = np.vstack([Es, S_perp.T @ Ps])
        smaller = kernel_basis(stacked, RTOL_FACTOR * n * max(stacked.shape) * _EPS)
        if smaller.shape[1] >= V.shape[1]:
            break
        V = smaller
    return V
