"""Rank decisions, skeleton factorisation and the generalised inverses of the paper.

The paper (eq. 7) writes the Moore–Penrose inverse of a non-full-rank matrix
through a skeleton (rank) factorisation ``M = F G`` with ``F`` of full column
rank and ``G`` of full row rank:

.. math::  M^+ = G^T (G G^T)^{-1} (F^T F)^{-1} F^T = G_0^R \\, F_0^L ,

the product of the minimum-norm right inverse of ``G`` and the least-squares
left inverse of ``F`` (Remark 7). Forming ``G G^T`` or ``F^T F`` squares the
condition number, so this module computes the factors from the singular value
decomposition ``M = U S V^T``: ``F = U_r S_r`` and ``G = V_r^T``. Then
``G G^T = I`` and ``F^T F = S_r^2`` exactly, and eq. (7) reduces to
``V_r S_r^{-1} U_r^T`` with no squaring at all.

Rank rule (one rule for the whole package, overridable everywhere by ``tol``):
a singular value of ``M`` counts when it exceeds

.. math::  \\text{tol} = \\max(\\text{dims}) \\, \\varepsilon \\, s,

with ``s`` the size of the data ``M`` is computed from (:func:`rank_rule`):

- for a matrix given as data (``B``, ``C``, a controllability matrix), ``s``
  is ``sigma_max(M)`` and the dimensions are those of ``M``: the default of
  ``numpy.linalg.matrix_rank`` and MATLAB's ``rank``;
- for ``M = C B`` (:func:`cb_rank`, used by the law, the diagnosis, the
  one-step QP and the comparisons), ``s = ||C||_2 ||B||_2`` and the
  dimensions are those of ``C`` (ny x n) and ``B`` (n x nu). ``C B`` is
  *computed*, and the rounding of the product is of the order of
  ``n eps ||C|| ||B||``, whatever ``sigma_max(C B)`` is. A threshold relative
  to ``sigma_max(C B)`` alone has no absolute scale: when ``C B`` is zero to
  rounding (a realisation in which ``C B = 0`` structurally, as a
  Wood-Berry column realised by python-control/slycot, or ``C B = 0`` in
  rotated coordinates: ``n = 4``, ``nu = ny = 2``, computed singular values
  ``4.7e-16`` and ``1.5e-17``) that threshold is ``2e-31``, the rounding
  counts as rank 2, and the law divides by it (a gain of ``5.7e16``, inputs
  of ``2.5e193`` after 12 steps). With the data's scale such a ``C B`` has
  rank 0, and the law gives ``u = 0`` (its diagnosis says so).

Since ``sigma_max(C B) <= ||C|| ||B||`` the rule for ``C B`` is never more
permissive than the relative one. :class:`RankDecision` keeps the singular
values, the threshold and the rank together, so that the margin of a
decision can be reported (see :class:`~perfect_control.core.diagnosis.Diagnosis`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import as_matrix, as_nonnegative_float
from ..errors import InvalidParameterError, NonFiniteError, RankConditionError

__all__ = [
    "RankDecision",
    "rank_rule",
    "cb_rank",
    "default_tolerance",
    "singular_values",
    "numerical_rank",
    "rank_factorization",
    "pinv",
    "min_norm_right_inverse",
    "least_squares_left_inverse",
    "h_inverse",
    "sigma_inverse",
    "least_squares_inverse",
    "check_inverse",
    "law_inverse",
]

_NAMED_INVERSES = ("pinv", "min-norm-right")

#: Relative tolerance of the checks that an array is an inverse of ``M`` (see :func:`check_inverse`).
INVERSE_RTOL = 1e-9


def default_tolerance(sigma: np.ndarray, shape: tuple[int, int]) -> float:
    """The rank threshold ``max(m, n) * eps * sigma_max`` (0 for an empty matrix)."""
    if sigma.size == 0:
        return 0.0
    return float(max(shape) * np.finfo(np.float64).eps * sigma.max())


def _tolerance(sigma: np.ndarray, shape: tuple[int, int], tol: float | None) -> float:
    if tol is None:
        return default_tolerance(sigma, shape)
    return as_nonnegative_float(tol, "tol")


@dataclass(frozen=True)
class RankDecision:
    """A rank decision with its evidence: the singular values, the threshold, the rank, and the rule.

    Attributes
    ----------
    singular_values:
        All singular values of the matrix, largest first.
    tolerance:
        The threshold: a singular value counts when it is larger.
    rank:
        How many singular values exceed ``tolerance``.
    rule:
        How ``tolerance`` was obtained, in words (e.g.
        ``"3 eps ||C|| ||B||"`` or ``"tol given"``).
    """

    singular_values: np.ndarray
    tolerance: float
    rank: int
    rule: str

    @property
    def sigma_above(self) -> float:
        """``sigma_r``, the smallest singular value counted (``nan`` for rank 0)."""
        return float(self.singular_values[self.rank - 1]) if self.rank > 0 else float("nan")

    @property
    def sigma_below(self) -> float:
        """``sigma_{r+1}``, the largest singular value not counted (``nan`` when every one counts)."""
        s = self.singular_values
        return float(s[self.rank]) if self.rank < s.size else float("nan")

    @property
    def margin(self) -> float:
        """``min(sigma_r / tol, tol / sigma_{r+1})``: how clear the decision was (infinite with nothing on a side).

        A margin near 1 means that a singular value lies close to the
        threshold, so that a small change of the data or of ``tol`` would
        change the rank.
        """
        s, tol, r = self.singular_values, self.tolerance, self.rank
        above = s[r - 1] / tol if r > 0 and tol > 0 else np.inf
        below = tol / s[r] if r < s.size and s[r] > 0 else np.inf
        return float(min(above, below))


def rank_rule(M, scale: float | None = None, tol: float | None = None, *, dims=None, name: str = "M") -> RankDecision:
    """The package's one rank rule: ``rank M`` = singular values above ``max(dims) eps scale`` (or ``tol``).

    Parameters
    ----------
    M:
        The matrix whose rank is decided.
    scale:
        The size of the data ``M`` was computed from, e.g. ``||C|| ||B||``
        for ``M = C B`` (see the module docstring); ``None``: ``sigma_max(M)``,
        the rule for a matrix given as data.
    tol:
        An explicit threshold, which overrides the rule.
    dims:
        The dimensions entering ``max(dims)``; default ``M.shape``.

    Raises
    ------
    NonFiniteError
        ``M`` holds NaN or inf (e.g. a product that overflowed), or the
        threshold overflowed.
    """
    M = np.asarray(M, dtype=np.float64)
    if not np.isfinite(M).all():
        raise NonFiniteError(
            f"{name} holds NaN or inf (it overflowed: the data it is computed from is too large), so its rank "
            "cannot be decided. Rescale the plant's units (states, inputs, outputs) so that its entries stay "
            "well below 1e150."
        )
    s = np.linalg.svd(M, compute_uv=False) if M.size else np.zeros(0)
    width = max(dims if dims is not None else M.shape, default=0)
    if tol is not None:
        threshold, rule = as_nonnegative_float(tol, "tol"), "tol given"
    elif not s.size:
        threshold, rule = 0.0, "empty matrix"
    else:
        eps = np.finfo(np.float64).eps
        if scale is None:
            threshold, rule = float(width * eps * s[0]), f"{width} eps sigma_max"
        else:
            threshold, rule = float(width * eps * float(scale)), f"{width} eps x data scale {float(scale):.3g}"
        if not np.isfinite(threshold):
            raise NonFiniteError(
                f"the rank threshold of {name} overflowed (data scale {scale}); rescale the plant's units."
            )
    return RankDecision(s, threshold, int(np.count_nonzero(s > threshold)), rule)


def cb_rank(C, B, tol: float | None = None) -> RankDecision:
    """The rank of ``C B`` by the rule relative to its data: ``max(ny, n, nu) eps ||C||_2 ||B||_2``.

    The one decision of ``rank CB`` for the whole package: the law, the
    diagnosis, the one-step QP's skeleton factorisation, MPC's uniqueness
    check and the comparisons all take it from here. ``tol`` overrides the
    threshold. Returns a :class:`RankDecision` whose ``rule`` reads
    ``"<k> eps ||C|| ||B||"``.

    Raises
    ------
    NonFiniteError
        ``C B`` overflowed (entries of ``C`` and ``B`` too large), or ``||C|| ||B||`` did.
    """
    C, B = np.asarray(C, dtype=np.float64), np.asarray(B, dtype=np.float64)
    dims = (C.shape[0], C.shape[1], B.shape[1])
    with np.errstate(over="ignore", invalid="ignore"):
        M = C @ B
        normC = float(np.linalg.norm(C, 2)) if C.size else 0.0
        normB = float(np.linalg.norm(B, 2)) if B.size else 0.0
        scale = normC * normB
    decision = rank_rule(M, scale, tol, dims=dims, name="CB = C B")
    if tol is None and decision.singular_values.size:
        return RankDecision(decision.singular_values, decision.tolerance, decision.rank, f"{max(dims)} eps ||C|| ||B||")
    return decision


def singular_values(M, name: str = "M") -> np.ndarray:
    """Singular values of ``M``, largest first."""
    M = as_matrix(M, name)
    if M.size == 0:
        return np.zeros(0)
    return np.linalg.svd(M, compute_uv=False)


def numerical_rank(M, tol: float | None = None) -> int:
    """The number of singular values of ``M`` above ``tol`` (default: the rule above)."""
    s = singular_values(M)
    return int(np.count_nonzero(s > _tolerance(s, np.shape(M), tol)))


def _svd_parts(M: np.ndarray, tol: float | None):
    m, n = M.shape
    if M.size == 0:
        return np.zeros((m, 0)), np.zeros(0), np.zeros((0, n))
    U, s, Vt = np.linalg.svd(M, full_matrices=False)
    r = int(np.count_nonzero(s > _tolerance(s, M.shape, tol)))
    return U[:, :r], s[:r], Vt[:r, :]


def rank_factorization(M, tol: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Skeleton factorisation ``M = F G`` with ``r = rank(M)``.

    Returns ``F`` of shape (m, r) with full column rank and ``G`` of shape
    (r, n) with full row rank; ``G`` has orthonormal rows and ``F``
    orthogonal columns (``F = U_r S_r``, ``G = V_r^T``). For rank 0 the
    factors are empty, ``F`` (m, 0) and ``G`` (0, n), and ``F @ G`` is the
    zero matrix. Works for any real matrix: tall, wide, square.
    """
    M = as_matrix(M, "M")
    U, s, Vt = _svd_parts(M, tol)
    return U * s, Vt


def pinv(M, tol: float | None = None) -> np.ndarray:
    """Moore–Penrose inverse through the skeleton factorisation (paper eq. 7).

    ``M^+ = G^T (G G^T)^{-1} (F^T F)^{-1} F^T`` with ``F = U_r S_r`` and
    ``G = V_r^T``; since ``G G^T = I_r`` and ``F^T F = S_r^2`` this is
    evaluated as ``V_r S_r^{-1} U_r^T`` without forming either Gram matrix.
    Agrees with ``numpy.linalg.pinv`` at the same tolerance.
    """
    M = as_matrix(M, "M")
    U, s, Vt = _svd_parts(M, tol)
    return (Vt.T / s) @ U.T


def min_norm_right_inverse(G, tol: float | None = None) -> np.ndarray:
    """Minimum-norm right inverse ``G^T (G G^T)^{-1}`` of a full-row-rank ``G`` (Remark 7).

    ``G X = I``, and ``X b`` is the smallest-norm solution of ``G u = b``.
    Raises :class:`RankConditionError` when ``G`` does not have full row rank.
    """
    G = as_matrix(G, "G")
    r = numerical_rank(G, tol)
    if r != G.shape[0]:
        raise RankConditionError(
            f"a right inverse needs full row rank: G is {G.shape[0]} x {G.shape[1]} with rank {r} "
            f"(expected {G.shape[0]}). Use pinv() for a rank-deficient matrix."
        )
    return pinv(G, tol)


def least_squares_left_inverse(F, tol: float | None = None) -> np.ndarray:
    """Least-squares left inverse ``(F^T F)^{-1} F^T`` of a full-column-rank ``F`` (Remark 7).

    ``X F = I``, and ``X y`` minimises ``||F u - y||``.
    Raises :class:`RankConditionError` when ``F`` does not have full column rank.
    """
    F = as_matrix(F, "F")
    r = numerical_rank(F, tol)
    if r != F.shape[1]:
        raise RankConditionError(
            f"a left inverse needs full column rank: F is {F.shape[0]} x {F.shape[1]} with rank {r} "
            f"(expected {F.shape[1]}). Use pinv() for a rank-deficient matrix."
        )
    return pinv(F, tol)


def _norm(M: np.ndarray) -> float:
    return float(np.linalg.norm(M, 2)) if M.size else 0.0


def check_inverse(M: np.ndarray, X: np.ndarray, r: int, tol: float = 0.0, what: str = "X") -> None:
    """Check that ``X`` is a least-squares inverse of ``M`` of rank ``r`` (a right inverse when ``r`` = rows).

    With ``s = max(1, ||M|| ||X||)`` (spectral norms), ``rtol =``
    ``INVERSE_RTOL = 1e-9`` and ``tol`` the rank threshold of ``M`` (the
    singular values it discards), the tests are:

    - ``r = ny`` (full row rank): ``||M X - I|| <= rtol s``;
    - otherwise ``||M X M - M|| <= (rtol ||M|| + 2 tol) s``,
      ``||M X - (M X)^T|| <= rtol s + 2 tol ||X||``, and
      ``|trace(M X) - r| <= 1/2``: ``M X`` is the orthogonal projector onto
      the range of ``M``, whose trace is its rank, so an ``X`` that inverts
      singular values the rank rule counts as zero is refused.

    The ``tol`` terms allow for the singular values below the threshold,
    which a least-squares inverse at rank ``r`` does not invert.

    Raises
    ------
    RankConditionError
        ``X`` fails a test; the message gives the residual.
    """
    ny = M.shape[0]
    s = max(1.0, _norm(M) * _norm(X))
    MX = M @ X
    if r == ny:
        residual = _norm(MX - np.eye(ny))
        if residual > INVERSE_RTOL * s:
            raise RankConditionError(
                f"{what} is not a right inverse of CB: ||CB X - I|| = {residual:.3g} (allowed {INVERSE_RTOL * s:.3g}). "
                "Pass X with CB @ X = I, e.g. h_inverse(CB, H) or sigma_inverse(CB, beta)."
            )
        return
    fix = "Pass X = M^+ + (I - M^+ M) W, e.g. least_squares_inverse(CB, W), at the rank of CB's rank decision."
    res_id = _norm(MX @ M - M)
    if res_id > (INVERSE_RTOL * _norm(M) + 2 * tol) * s:
        raise RankConditionError(
            f"{what} is not a least-squares inverse of CB (rank {r} < ny = {ny}): ||CB X CB - CB|| = {res_id:.3g}. "
            + fix
        )
    res_sym = _norm(MX - MX.T)
    if res_sym > INVERSE_RTOL * s + 2 * tol * _norm(X):
        raise RankConditionError(
            f"{what} is not a least-squares inverse of CB (rank {r} < ny = {ny}): CB X is not symmetric, "
            f"||CB X - (CB X)^T|| = {res_sym:.3g}. " + fix
        )
    trace = float(np.trace(MX))
    if abs(trace - r) > 0.5:
        raise RankConditionError(
            f"{what} is a least-squares inverse of CB at rank {round(trace)}, not at the rank {r} decided for CB "
            "(it inverts singular values the rank rule counts as zero). " + fix
        )


def _full_row_rank_svd(M: np.ndarray, tol: float | None, who: str, fix: str):
    ny, nu = M.shape
    r = numerical_rank(M, tol)
    if r != ny:
        raise RankConditionError(
            f"{who} needs a full-row-rank M (rank ny = {ny}, so nu >= ny): M is {ny} x {nu} with rank {r}. " + fix
        )
    return np.linalg.svd(M, full_matrices=True)


def h_inverse(M, H=None, tol: float | None = None) -> np.ndarray:
    """The H-inverse ``X = V [S^-1; H] U^T`` of a full-row-rank ``M = U [S 0] V^T``: every right inverse.

    For ``M`` of shape (ny, nu) with ``rank M = ny`` the right inverses
    (``M X = I``) are exactly

    .. math::  X = M^+ + N W = V \\begin{bmatrix} S^{-1} \\\\ H \\end{bmatrix} U^T
               = \\beta (M \\beta)^{-1},

    with ``N = V_2`` spanning ``ker M`` (the last ``nu - ny`` columns of ``V``,
    from the full SVD), ``W = H U^T`` and, for the sigma form
    (:func:`sigma_inverse`), any ``beta`` (nu x ny) with ``M beta``
    invertible. ``H`` is the (nu - ny) x ny matrix of degrees of freedom;
    ``H = 0`` (the default) gives ``M^+``. The choice moves the *control
    zeros* ``eig((I - B X C) A)`` of the law's loop
    (:func:`~perfect_control.core.law.control_zeros`); the plant's invariant
    zeros are control zeros for every right inverse.

    Parameters
    ----------
    M:
        The (ny, nu) matrix, of full row rank (``tol``: its rank threshold,
        default the rule of :func:`numerical_rank`).
    H:
        The (nu - ny, ny) degrees of freedom; ``None`` means zeros.
    tol:
        Rank threshold of ``M``.

    Returns
    -------
    numpy.ndarray
        ``X`` of shape (nu, ny), checked: ``M X = I`` (:func:`check_inverse`).

    Raises
    ------
    DimensionError
        ``M`` is not a matrix, or ``H`` is not (nu - ny, ny).
    RankConditionError
        ``rank M < ny``, or the result is not a right inverse to rounding.
    """
    M = as_matrix(M, "M")
    ny, nu = M.shape
    U, s, Vt = _full_row_rank_svd(
        M, tol, "h_inverse", "Use least_squares_inverse(M, W), defined for every rank."
    )
    H = np.zeros((nu - ny, ny)) if H is None else as_matrix(H, "H (nu - ny rows, ny columns)", (nu - ny, ny))
    X = Vt.T @ np.vstack([(U.T / s[:, None]), H @ U.T])
    check_inverse(M, X, ny, what="the H-inverse")
    return X


def sigma_inverse(M, beta, tol: float | None = None) -> np.ndarray:
    """The sigma-inverse ``X = beta (M beta)^-1`` of a full-row-rank ``M``: every right inverse.

    For ``M`` of shape (ny, nu) and any ``beta`` of shape (nu, ny) with
    ``M beta`` invertible, ``M X = I``; every right inverse arises so
    (take ``beta = X``). ``beta = M^T`` gives ``M^+``, ``beta = W M^T``
    (``W > 0``) the ``W^-1``-weighted minimum-norm inverse. See
    :func:`h_inverse` for the other parametrisations.

    Parameters
    ----------
    M:
        The (ny, nu) matrix, of full row rank.
    beta:
        The (nu, ny) matrix with ``M beta`` invertible.
    tol:
        Rank threshold of ``M``, and of ``M beta`` (by default
        ``max(ny, nu) eps ||M|| ||beta||``, the rule for a computed product).

    Returns
    -------
    numpy.ndarray
        ``X`` of shape (nu, ny), checked: ``M X = I`` (:func:`check_inverse`).

    Raises
    ------
    DimensionError
        ``M`` is not a matrix, or ``beta`` is not (nu, ny).
    RankConditionError
        ``rank M < ny``, ``M beta`` is singular, or the result is not a right
        inverse to rounding (``M beta`` too ill-conditioned).
    """
    M = as_matrix(M, "M")
    ny, nu = M.shape
    beta = as_matrix(beta, "beta (nu rows, ny columns)", (nu, ny))
    _full_row_rank_svd(M, tol, "sigma_inverse", "Use least_squares_inverse(M, W), defined for every rank.")
    Mb = M @ beta
    decision = rank_rule(Mb, _norm(M) * _norm(beta), tol, dims=(ny, nu), name="M beta")
    if decision.rank != ny:
        raise RankConditionError(
            f"sigma_inverse needs M beta invertible, but M beta ({ny} x {ny}) has rank {decision.rank} "
            f"(singular values {np.array2string(decision.singular_values, precision=3)}, threshold "
            f"{decision.tolerance:.3g}). Choose beta with no column in ker M, e.g. beta = M^T (which gives M^+)."
        )
    X = np.linalg.solve(Mb.T, beta.T).T
    check_inverse(M, X, ny, what="the sigma-inverse")
    return X


def least_squares_inverse(M, W=None, tol: float | None = None) -> np.ndarray:
    """A least-squares inverse ``X = M^+ + (I - M^+ M) W`` of any ``M`` (all of them, as ``W`` varies).

    For ``M`` of shape (ny, nu) and any ``W`` of shape (nu, ny), ``X``
    satisfies ``M X M = M`` and ``M X = M M^+`` (symmetric: the orthogonal
    projector onto the range of ``M``), so ``X r`` minimises ``||M u - r||``
    for every ``r`` and the law's error ``(I - M M^+)(f - y_ref)`` is the
    same for every ``W``. Conversely every ``X`` with ``M X M = M`` and
    ``M X`` symmetric is of this form. ``W = 0`` (the default) gives
    ``M^+``, the one of minimum norm. For a full-row-rank ``M`` these are
    the right inverses (:func:`h_inverse`); for a full-column-rank ``M``,
    ``I - M^+ M = 0`` and ``M^+`` is the only one. For ``M = C B`` the
    law's loop ``(I - B X C) A`` changes with ``W`` by
    ``B (I - M^+ M) W C A``, which is zero when ``ker B = ker C B`` (``rank
    C B = rank B``): the choice then moves only the inputs along ``ker B``.

    Parameters
    ----------
    M:
        Any real (ny, nu) matrix.
    W:
        The (nu, ny) degrees of freedom; ``None`` means zeros.
    tol:
        Rank threshold of ``M`` (default: the rule of :func:`numerical_rank`).

    Returns
    -------
    numpy.ndarray
        ``X`` of shape (nu, ny), checked: ``M X M = M``, ``M X`` symmetric
        (:func:`check_inverse`).

    Raises
    ------
    DimensionError
        ``M`` is not a matrix, or ``W`` is not (nu, ny).
    RankConditionError
        The result fails its check (``W`` so large that rounding dominates).
    """
    M = as_matrix(M, "M")
    ny, nu = M.shape
    W = np.zeros((nu, ny)) if W is None else as_matrix(W, "W (nu rows, ny columns)", (nu, ny))
    s = singular_values(M)
    threshold = _tolerance(s, M.shape, tol)
    P = pinv(M, threshold)
    X = P + W - P @ (M @ W)
    check_inverse(M, X, int(np.count_nonzero(s > threshold)), threshold, what="the least-squares inverse")
    return X


def law_inverse(M: np.ndarray, inverse, tol: float, r: int) -> np.ndarray:
    """The inverse ``X`` of ``M = C B`` the law uses: ``"pinv"``, ``"min-norm-right"`` or a checked array.

    ``tol`` and ``r`` are the threshold and rank of ``M``'s rank decision
    (:func:`cb_rank`). An array must be a least-squares inverse of ``M`` at
    rank ``r`` (``M X M = M``, ``M X`` symmetric; :func:`least_squares_inverse`),
    which for ``r = ny`` is a right inverse, ``M X = I`` (:func:`h_inverse`,
    :func:`sigma_inverse`); it is checked by :func:`check_inverse`.

    Raises
    ------
    InvalidParameterError
        An unknown name.
    DimensionError
        An array of the wrong shape.
    RankConditionError
        The rank does not allow the inverse asked for, or the array is not one.
    """
    ny, nu = M.shape
    if isinstance(inverse, str):
        if inverse == "pinv":
            return pinv(M, tol)
        if inverse == "min-norm-right":
            if r != ny:
                raise RankConditionError(
                    f"inverse='min-norm-right' needs rank CB = ny = {ny}, but rank CB = {r}. "
                    "Use inverse='pinv', which is defined for every rank."
                )
            return pinv(M, tol)
        raise InvalidParameterError(
            f"inverse must be one of {_NAMED_INVERSES} or an array of shape ({nu}, {ny}), got {inverse!r}."
        )

    X = np.array(as_matrix(inverse, "inverse", (nu, ny)))
    check_inverse(M, X, r, tol, what="inverse")
    return X
