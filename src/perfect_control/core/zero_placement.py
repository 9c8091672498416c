"""Placing the control zeros: the inverse of ``C B`` as a pole-placement gain.

Every least-squares inverse of ``M = C B`` (every right inverse when ``rank
M = ny``) is ``X = M^+ + N W`` with ``N`` an orthonormal basis of ``ker M``
(``p = nu - rank M`` columns) and ``W`` any ``p x ny`` matrix
(:func:`~perfect_control.core.inverses.h_inverse`,
:func:`~perfect_control.core.inverses.least_squares_inverse`). The law's loop
on ``xi(k) = x(k+d-1)`` is then

.. math::  \\Phi(W) = (I - B X C) A = \\Phi_0 - (B N) \\, W \\, (C A),
           \\qquad \\Phi_0 = (I - B M^+ C) A,

so choosing the *control zeros* ``eig(Phi(W))`` is a static output feedback
problem: plant ``Phi_0``, input matrix ``G = B N``, output matrix ``H = C A``,
gain ``W``. With an orthonormal Kalman decomposition (controllable subspace of
``(Phi_0, G)``, then the unobservable part of ``H`` inside it) the loop is
block triangular,

.. math::  \\operatorname{eig} \\Phi(W) = \\operatorname{eig} F_{\\bar c}
           \\,\\cup\\, \\operatorname{eig} F_{c \\bar o}
           \\,\\cup\\, \\operatorname{eig}(F - G_m W H_m),

and only the last part, of dimension ``m`` (the controllable and observable
part), moves. The others are the *fixed* control zeros, the same for every
inverse. They contain

- ``rank C`` zeros at 0 when ``rank M = ny``: ``C Phi = C A - M X C A = 0``,
  and ``C G = M N = 0``, so the rows of ``C`` are left eigenvectors of
  ``Phi(W)`` at 0, orthogonal to ``G``;
- the plant's invariant (transmission) zeros ``z != 0``: a left zero
  direction ``(w, v)`` gives the left eigenvector ``w - C^T v / z`` of
  ``Phi(W)``, orthogonal to ``G`` (see
  :func:`~perfect_control.core.law.control_zeros`);
- every zero when ``p = 0`` (``M`` square and invertible: ``X = M^-1`` is the
  only inverse; or of full column rank: ``M^+`` is the only least-squares
  inverse), or when ``B N = 0`` (``ker M = ker B``: the choice of ``X``
  only moves inputs that ``B`` does not see).

The free part is placed

- by state feedback when ``H_m`` has full column rank (``C A`` injective on
  that part): ``K = W H_m`` is then any ``p x m`` matrix, placed by
  :func:`scipy.signal.place_poles` (robust, Kautsky–Nichols–Van Dooren /
  Tits–Yang) and ``W = K H_m^+``;
- by output injection, the dual, when ``G_m`` has full row rank:
  ``L = G_m W`` any ``m x ny`` matrix, ``W = G_m^+ L``;
- otherwise (genuinely static output feedback, and for zeros repeated more
  often than :func:`~scipy.signal.place_poles` allows) by fitting the
  characteristic polynomial: a seeded, deterministic multi-start
  Levenberg–Marquardt search (:func:`scipy.optimize.least_squares`) for ``W``
  with ``det(zI - F + G_m W H_m) = prod (z - z_i)``. Output feedback cannot
  place every set: when ``p ny < m`` it generically cannot, and the error
  says so.

The structure (the rank of the Krylov bases) is decided at ``STRUCTURE_RTOL =
1e-10`` relative to the norms involved: ``Phi_0`` carries a rounding error of
about ``n eps (1 + ||B|| ||X|| ||C||) ||A||`` and a direction that is
controllable only at that level could be moved only by gains of ``1e10`` and
more; it is counted as fixed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import read_only
from ..errors import InvalidTypeError, NonFiniteError, ZeroPlacementError
from ._closed_loop import loop_matrix
from .inverses import cb_rank, check_inverse, pinv
from .plant import Plant, as_plant

__all__ = ["ZeroPlacement", "place_control_zeros", "ZeroStructure", "zero_structure", "STRUCTURE_RTOL"]

#: Relative threshold of the rank decisions on the Krylov bases (module docstring).
STRUCTURE_RTOL = 1e-10
#: A requested zero matches a fixed one within ``MATCH_RTOL (1 + |z|)``: fixed zeros are computed eigenvalues, and
#: a repeated one of multiplicity m is computed with a spread of about ``(eps ||Phi||)^(1/m)`` (``6e-6`` for m = 3).
MATCH_RTOL = 1e-4
#: The placed characteristic polynomial must match the requested one within ``POLY_RTOL`` times the size of the
#: coefficients (``sum |c_i|`` of both): coefficients are well conditioned even where roots are not (repeated zeros).
POLY_RTOL = 1e-8
#: Seeded starts of the characteristic-polynomial fit, and its seed: the search is deterministic.
FIT_STARTS = 12
FIT_SEED = 20200101


@dataclass(frozen=True)
class ZeroStructure:
    """The parametrisation ``X = M^+ + N W`` and which control zeros it can move (module docstring).

    Attributes
    ----------
    pinv:
        ``M^+``, the inverse at ``W = 0``.
    kernel:
        ``N``, an orthonormal basis of ``ker M`` (nu x p).
    fixed_zeros:
        The control zeros no inverse moves (uncontrollable or unobservable
        modes of ``(Phi_0, B N, C A)``), complex.
    free_dimension:
        ``m``, how many control zeros the inverse can place.
    basis:
        The orthonormal ``n x m`` basis of the free part (``F = basis^T Phi_0 basis``).
    F, G, H:
        The free part: ``eig(F - G W H)`` are the movable zeros, with ``G``
        (m x p) and ``H`` (ny x m).
    method:
        ``"state feedback"``, ``"output injection"``, ``"output feedback"``
        or ``"none"`` (nothing moves): how the free part is placed.
    reason:
        Why the fixed zeros are fixed, in words.
    """

    pinv: np.ndarray
    kernel: np.ndarray
    fixed_zeros: np.ndarray
    free_dimension: int
    basis: np.ndarray
    F: np.ndarray
    G: np.ndarray
    H: np.ndarray
    method: str
    reason: str

    def inverse(self, W: np.ndarray) -> np.ndarray:
        """``X = M^+ + N W``."""
        return self.pinv + self.kernel @ W


@dataclass(frozen=True)
class ZeroPlacement:
    """An inverse of ``C B`` with its control zeros, as :func:`place_control_zeros` returns it.

    Pass ``result.inverse`` to ``PerfectControl(plant, inverse=...)``.

    Attributes
    ----------
    inverse:
        ``X`` (nu x ny), checked: ``C B X = I`` (or ``M X M = M`` with ``M X``
        symmetric for a rank-deficient ``C B``).
    zeros:
        The control zeros reached, ``eig((I - B X C) A)`` as computed, complex.
    requested:
        All ``n`` zeros asked for (the fixed ones included), complex.
    fixed_zeros:
        The control zeros no inverse moves, complex.
    method:
        How the free zeros were placed, in words.
    """

    inverse: np.ndarray
    zeros: np.ndarray
    requested: np.ndarray
    fixed_zeros: np.ndarray
    method: str


def _norm(M: np.ndarray) -> float:
    return float(np.linalg.norm(M, 2)) if M.size else 0.0


def _orth(M: np.ndarray, scale: float) -> np.ndarray:
    """An orthonormal basis of ``range(M)``, singular values above ``STRUCTURE_RTOL scale`` counting."""
    if M.size == 0 or scale == 0.0:
        return np.zeros((M.shape[0], 0))
    U, s, _ = np.linalg.svd(M, full_matrices=False)
    return U[:, : int(np.count_nonzero(s > STRUCTURE_RTOL * scale))]


def _krylov_basis(F: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the controllable subspace ``range [G, F G, F^2 G, ...]``."""
    f, g = max(1.0, _norm(F)), _norm(G)
    V = _orth(G / g if g > 0 else G, 1.0)
    while V.shape[1] < F.shape[0]:
        W = _orth(np.hstack([V, F @ V / f]), 1.0)
        if W.shape[1] == V.shape[1]:
            break
        V = W
    return V


def _complement(V: np.ndarray) -> np.ndarray:
    """An orthonormal basis of the orthogonal complement of ``range(V)`` (V orthonormal)."""
    n, k = V.shape
    if k == 0:
        return np.eye(n)
    U, _, _ = np.linalg.svd(V, full_matrices=True)
    return U[:, k:]


def _eig(F: np.ndarray) -> np.ndarray:
    return np.linalg.eigvals(F).astype(complex) if F.size else np.zeros(0, dtype=complex)


def _frozen_complex(z: np.ndarray) -> np.ndarray:
    out = np.array(z, dtype=complex)
    out.setflags(write=False)
    return out


def zero_structure(plant: Plant, tol: float | None = None) -> ZeroStructure:
    """The degrees of freedom of the law's inverse and which control zeros they move (module docstring).

    ``tol`` is the rank threshold of ``C B``
    (:func:`~perfect_control.core.inverses.cb_rank`).
    """
    plant = as_plant(plant)
    A, B, C = plant.A, plant.B, plant.C
    n, nu, ny = plant.n, plant.nu, plant.ny
    decision = cb_rank(C, B, tol)
    M, r = plant.CB, decision.rank
    P = pinv(M, decision.tolerance)
    _, _, Vt = np.linalg.svd(M, full_matrices=True)
    N = Vt[r:, :].T  # ker M at the decided rank
    p = N.shape[1]
    Phi0 = loop_matrix(A, B, C, P)
    G, H = B @ N, C @ A
    # B N and C A below the structure threshold of their data are rounding (ker C B = ker B: B N = 0 structurally)
    if _norm(G) <= STRUCTURE_RTOL * _norm(B):
        G = np.zeros_like(G)
    if _norm(H) <= STRUCTURE_RTOL * _norm(C) * _norm(A):
        H = np.zeros_like(H)
    Vc = _krylov_basis(Phi0, G)
    Vo_in_c = _krylov_basis((Vc.T @ Phi0 @ Vc).T, (H @ Vc).T) if Vc.shape[1] else Vc[:0, :0]
    basis = Vc @ Vo_in_c
    m = basis.shape[1]
    # eig Phi(W) = eig of the fixed part (uncontrollable, and unobservable inside the controllable part) + free part
    Vu = _complement(Vc)
    Vbar_o = Vc @ _complement(Vo_in_c) if Vc.shape[1] else Vc
    fixed = np.concatenate([_eig(Vu.T @ Phi0 @ Vu), _eig(Vbar_o.T @ Phi0 @ Vbar_o)])
    F, Gm, Hm = basis.T @ Phi0 @ basis, basis.T @ G, H @ basis
    if m == 0:
        method = "none"
    elif np.linalg.matrix_rank(Hm, tol=STRUCTURE_RTOL * max(_norm(Hm), 1e-300)) == m:
        method = "state feedback"
    elif np.linalg.matrix_rank(Gm, tol=STRUCTURE_RTOL * max(_norm(Gm), 1e-300)) == m:
        method = "output injection"
    else:
        method = "output feedback"
    reason = _fixed_reason(p, r, nu, ny, m, n, G)
    return ZeroStructure(
        read_only(P),
        read_only(N),
        _frozen_complex(fixed),
        m,
        read_only(basis),
        read_only(F),
        read_only(Gm),
        read_only(Hm),
        method,
        reason,
    )


def _fixed_reason(p: int, r: int, nu: int, ny: int, m: int, n: int, G: np.ndarray) -> str:
    if p == 0:
        if r == ny:
            return (
                f"C B is square and invertible (nu = ny = {ny}): X = (C B)^-1 is its only inverse, so no control "
                "zero can move"
            )
        return f"C B has full column rank {r} = nu: M^+ is its only least-squares inverse, so no control zero can move"
    if not np.any(G):
        return "B N = 0 (ker C B = ker B): the inverse only moves inputs B does not see, so no control zero can move"
    return (
        f"{n - m} of the n = {n} control zeros are fixed for every inverse (uncontrollable from B N or unobservable "
        "through C A: the plant's invariant zeros and, when rank C B = ny, rank C zeros at 0); the inverse has "
        f"p ny = {p * ny} degrees of freedom (p = nu - rank C B = {p}) and moves the other {m}"
    )


def _fmt(z: np.ndarray) -> str:
    return (
        "["
        + ", ".join(
            f"{complex(v).real:.4g}{complex(v).imag:+.4g}j" if abs(complex(v).imag) > 0 else f"{complex(v).real:.4g}"
            for v in z
        )
        + "]"
    )


def _as_zeros(zeros) -> np.ndarray:
    try:
        z = np.asarray(zeros)
    except (TypeError, ValueError) as exc:
        raise InvalidTypeError(f"zeros must be a list of numbers (real or complex), got {zeros!r} ({exc}).") from None
    if z.dtype.kind not in "biufc":
        raise InvalidTypeError(f"zeros must be numbers (real or complex), got an array of dtype {z.dtype}.")
    z = z.astype(complex).reshape(-1)
    if not np.isfinite(z).all():
        raise NonFiniteError(f"zeros must be finite, got {_fmt(z)}.")
    return z


def _conjugate_closed(z: np.ndarray, what: str) -> np.ndarray:
    """``z`` with its complex members paired exactly with their conjugates, or an error."""
    rest = list(z)
    out = []
    while rest:
        v = rest.pop(0)
        if abs(v.imag) <= MATCH_RTOL * (1 + abs(v)):
            out.append(complex(v.real, 0.0))
            continue
        gaps = [abs(w - np.conj(v)) for w in rest]
        if not gaps or min(gaps) > MATCH_RTOL * (1 + abs(v)):
            raise ZeroPlacementError(
                f"{what} are not closed under conjugation: {v:.4g} has no partner {np.conj(v):.4g}. A real inverse "
                "gives a real loop matrix, whose complex eigenvalues come in conjugate pairs; add the conjugate."
            )
        rest.pop(int(np.argmin(gaps)))
        out += [v, np.conj(v)]
    return np.array(out, dtype=complex)


def _split_requested(z: np.ndarray, structure: ZeroStructure, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(all n requested zeros, the free ones to place) from ``z`` of length n or of length m."""
    fixed, m = structure.fixed_zeros, structure.free_dimension
    if z.size == m and m < n:
        return np.concatenate([fixed, z]), z
    if z.size != n:
        raise ZeroPlacementError(
            f"expected the n = {n} control zeros (the fixed ones included) or the {m} free ones, got {z.size} "
            f"values. Fixed for every inverse: {_fmt(fixed)} ({structure.reason})."
        )
    rest = list(z)
    for f in fixed:
        gaps = [abs(w - f) for w in rest]
        if not gaps or min(gaps) > MATCH_RTOL * (1 + abs(f)):
            raise ZeroPlacementError(
                f"the requested zeros {_fmt(z)} omit the fixed control zero {f:.6g}, which no inverse moves "
                f"({structure.reason}). Include the fixed zeros {_fmt(fixed)}, or pass only the {m} free ones."
            )
        rest.pop(int(np.argmin(gaps)))
    return z, np.array(rest, dtype=complex)


def _poly_residual(F, G, H, W, target):
    return np.real(np.poly(F - G @ W @ H))[1:] - target[1:]


def _fit_char_poly(F, G, H, targets) -> np.ndarray | None:
    """W with ``det(zI - F + G W H) = prod(z - targets)``: seeded multi-start least squares, or None."""
    from scipy.optimize import least_squares

    p, ny, m = G.shape[1], H.shape[0], F.shape[0]
    target = np.real(np.poly(targets))
    size = np.abs(target).sum() + np.abs(np.poly(F)).sum()
    rng = np.random.default_rng(FIT_SEED)
    scale = max(_norm(F), 1.0) / max(_norm(G) * _norm(H), 1e-300)
    starts = [np.zeros(p * ny)] + [scale * rng.standard_normal(p * ny) for _ in range(FIT_STARTS - 1)]
    best = None
    for w0 in starts:
        sol = least_squares(
            lambda w: _poly_residual(F, G, H, w.reshape(p, ny), target),
            w0,
            method="lm" if m >= p * ny else "trf",
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
            max_nfev=200 * (p * ny + 1),
        )
        W = sol.x.reshape(p, ny)
        err = np.abs(_poly_residual(F, G, H, W, target)).max(initial=0.0)
        if best is None or err < best[0]:
            best = (err, W)
        if err <= POLY_RTOL * size:
            return W
    return None


def place_free_part(structure: ZeroStructure, targets: np.ndarray) -> tuple[np.ndarray | None, str]:
    """W placing ``eig(F - G W H)`` at ``targets`` (None if not found), and how it was done."""
    from scipy.signal import place_poles

    F, G, H = structure.F, structure.G, structure.H
    p = G.shape[1]
    method = structure.method
    try:
        if method == "state feedback":
            K = place_poles(F, G, targets).gain_matrix  # F - G K
            return K @ np.linalg.pinv(H), "state feedback on the free part (scipy.signal.place_poles)"
        if method == "output injection":
            L = place_poles(F.T, H.T, targets).gain_matrix.T  # F - L H
            return np.linalg.pinv(G) @ L, "output injection on the free part (scipy.signal.place_poles)"
    except ValueError as exc:  # e.g. zeros repeated beyond the rank of G (or H): fit the characteristic polynomial
        refused = f"; {method} by place_poles refused them ({exc})"
    else:
        refused = ""
    W = _fit_char_poly(F, G, H, targets)
    how = f"characteristic polynomial of the free part fitted ({FIT_STARTS} seeded starts)" + refused
    return (None if W is None else W.reshape(p, -1)), how


def place_control_zeros(plant: Plant, zeros, tol: float | None = None) -> ZeroPlacement:
    """An inverse ``X`` of ``C B`` whose control zeros ``eig((I - B X C) A)`` are ``zeros``.

    ``X = M^+ + N W`` (``N`` spanning ``ker C B``) with ``W`` placing the
    movable control zeros; the others are fixed for every inverse (the
    plant's invariant zeros, ``rank C`` zeros at 0 when ``rank C B = ny``,
    all of them when ``C B`` has no kernel). See
    :mod:`~perfect_control.core.zero_placement` for the theory and the
    methods.

    Parameters
    ----------
    plant:
        The plant.
    zeros:
        The ``n`` control zeros wanted, the fixed ones included (real, or
        complex in conjugate pairs), or only the ``m`` free ones
        (``m < n``: :func:`zero_structure` gives ``m`` and the fixed zeros).
    tol:
        Rank threshold of ``C B``
        (:func:`~perfect_control.core.inverses.cb_rank`).

    Returns
    -------
    ZeroPlacement
        ``inverse`` (pass it to ``PerfectControl(plant, inverse=...)``),
        the zeros reached, the zeros requested, the fixed ones and the method.

    Raises
    ------
    ZeroPlacementError
        The set cannot be reached: wrong count, a fixed zero omitted, complex
        zeros not in conjugate pairs, an output-feedback structure that does
        not reach the set, or a placement that needs gains so large that the
        result is not accurate.
    InvalidTypeError, NonFiniteError
        ``zeros`` is not a list of finite numbers.

    Examples
    --------
    >>> import numpy as np
    >>> from perfect_control import Plant, PerfectControl, control_zeros, place_control_zeros
    >>> plant = Plant([[2.0, 0.0], [0.0, 0.5]], [[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0]], delay=2)
    >>> np.sort(control_zeros(plant).real).round(6)                 # M^+: unstable
    array([0.  , 1.25])
    >>> result = place_control_zeros(plant, [0.0, 0.5])     # the zero at 0 is fixed (rank C = 1)
    >>> np.sort(control_zeros(plant, result.inverse).real).round(6)
    array([0. , 0.5])
    >>> law = PerfectControl(plant, inverse=result.inverse)
    """
    plant = as_plant(plant)
    structure = zero_structure(plant, tol)
    n = plant.n
    z = _conjugate_closed(_as_zeros(zeros), "the requested zeros")
    requested, targets = _split_requested(z, structure, n)
    if structure.free_dimension == 0:
        W = np.zeros((structure.kernel.shape[1], plant.ny))
        how = f"nothing to place: {structure.reason}"
    else:
        W, how = place_free_part(structure, targets)
        if W is None:
            a, b = (
                np.linalg.matrix_rank(V, tol=STRUCTURE_RTOL * max(_norm(V), 1e-300)) for V in (structure.G, structure.H)
            )
            raise ZeroPlacementError(
                f"no inverse found with the free control zeros at {_fmt(targets)}: placing {structure.free_dimension} "
                f"zeros by static output feedback ({structure.reason}) did not reach them from {FIT_STARTS} "
                f"seeded starts; the gain acts through {a} input and {b} output directions of the free part, "
                f"{a * b} degrees of freedom"
                + (
                    " -- fewer than the zeros to place: generically unreachable"
                    if a * b < structure.free_dimension
                    else ""
                )
                + ". Ask for other zeros, or use stabilising_inverse(plant) for the smallest spectral radius."
            )
    X = structure.inverse(W)
    decision = cb_rank(plant.C, plant.B, tol)
    check_inverse(plant.CB, X, decision.rank, decision.tolerance, what="the zero-placing inverse")
    Phi = loop_matrix(plant.A, plant.B, plant.C, X)
    check_reached(Phi, requested, how)
    return ZeroPlacement(
        read_only(X), _frozen_complex(_eig(Phi)), _frozen_complex(requested), structure.fixed_zeros, how
    )


def check_reached(Phi: np.ndarray, requested: np.ndarray, how: str) -> None:
    """Refuse a placement whose characteristic polynomial is not the one asked for (to ``POLY_RTOL``)."""
    got, want = np.real(np.poly(Phi)), np.real(np.poly(requested))
    allowed = POLY_RTOL * (np.abs(want).sum() + max(1.0, _norm(Phi)) ** Phi.shape[0])
    err = float(np.abs(got - want).max())
    if not err <= allowed:
        raise ZeroPlacementError(
            f"the placement ({how}) is not accurate: the characteristic polynomial of (I - B X C) A differs from the "
            f"requested one by {err:.3g} (allowed {allowed:.3g}); the zeros reached are {_fmt(_eig(Phi))}. "
            "The free part is nearly uncontrollable for these zeros; ask for zeros closer to the current ones."
        )
