"""Pure builders of the MPC quadratic programme, condensed and sparse.

Over a horizon of N steps the inputs ``u(k), ..., u(k+N-1)`` act on the
outputs ``y(k+d), ..., y(k+d+N-1)`` (the d-1 inputs already issued,
``u_past``, enter the prediction as known data). The cost is

.. math::

    J = \\sum_{i=0}^{N-1} \\|y(k+d+i) - y_{ref}(k+d+i)\\|^2_Q
        + \\|u(k+i)\\|^2_R + \\|u(k+i) - u(k+i-1)\\|^2_{R_\\Delta}

with ``u(k-1)`` the last issued input. Constraints, all hard except the
softened outputs (slacks ``s >= 0``, one per bounded output and step):

.. math::

    u_{min} \\le u(k+i) \\le u_{max}, \\qquad
    \\Delta u_{min} \\le u(k+i) - u(k+i-1) \\le \\Delta u_{max}, \\qquad
    y_{min} - s \\le y(k+d+i) \\le y_{max} + s .

Each formulation comes in three variants (:data:`VARIANTS`): ``"hard"`` (the
output bounds as hard rows, ``s = 0``), ``"penalty"`` (the exact penalty
``rho sum (s + s^2)`` added to ``J``: for ``rho`` above the largest multiplier
of the hard output constraints it returns the hard solution whenever that is
feasible) and ``"violation"`` (cost ``sum (s + s^2)`` alone: the least
violation ``s*``, the first stage of prioritised soft bounds, whose second
stage is the ``"hard"`` QP widened by ``s*``, :meth:`MPCQP.relaxed`).

Both formulations end in OSQP's form ``min 1/2 z'Pz + q'z, l <= Az <= u``
(:class:`~perfect_control.solvers.base.QPProblem`) whose matrices do not
depend on the data of a step. That data is the vector

.. math::  \\theta = [x(k);\\ \\mathrm{vec}(u_{past});\\ \\mathrm{vec}(Y_{ref});\\ u(k-1)]

(``u_past`` newest first, ``Y_ref`` time-major (N, ny)), and ``q``, ``l``,
``u`` are affine in it: :meth:`MPCQP.vectors` costs one matrix-vector product.
With ``1/2 z'Pz + q'z`` the objective equals ``J`` up to a constant of ``theta``.

- *condensed*: ``z = [U; s]``; the outputs are eliminated through the CasADi
  prediction model, ``Y = Phi x + H vec(u_past) + Gamma U``
  (:class:`~perfect_control.qp.prediction.PredictionModel`): a dense Hessian of
  size N nu, few constraints.
- *sparse*: ``z = [U; X; s]`` with ``X = [x(k+d); ...; x(k+d+N-1)]`` and the
  dynamics as equality rows, ``x(k+d) = A^d x(k) + sum_p A^p B u(k-p) + B u(k)``,
  ``x(k+d+i) = A x(k+d+i-1) + B u(k+i)``, ``Y = (I_N ⊗ C) X``: more variables,
  block-banded matrices, built from ``A, B, C`` directly (an independent
  route to the same minimiser).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from .._validation import as_matrix, as_nonnegative_float, as_positive_int, as_real_array
from ..core.plant import Plant
from ..errors import DimensionError, InvalidParameterError, NonFiniteError
from ..qp.prediction import PredictionModel
from ..solvers.contract import QPProblem

__all__ = [
    "MPCWeights",
    "MPCBounds",
    "MPCQP",
    "mpc_weights",
    "mpc_bounds",
    "condensed_qp",
    "sparse_qp",
    "input_hessian",
    "default_variant",
    "FORMULATIONS",
    "VARIANTS",
]

FORMULATIONS = ("condensed", "sparse")
OUTPUT_CONSTRAINT_KINDS = ("soft", "hard")
VARIANTS = ("hard", "penalty", "violation")


# --------------------------------------------------------------------------- weights
@dataclass(frozen=True)
class MPCWeights:
    """The weights of the MPC cost as symmetric PSD matrices.

    ``Q`` (ny, ny) on the output error, ``R`` (nu, nu) on the input and
    ``R_delta`` (nu, nu) on the input rate ``u(k+i) - u(k+i-1)``.
    """

    Q: np.ndarray
    R: np.ndarray
    R_delta: np.ndarray


def _weight(value: Any, name: str, size: int, default: float) -> np.ndarray:
    """A weight given as ``None`` (``default * I``), a scalar, a diagonal (size,) or a matrix (size, size)."""
    if value is None:
        W = default * np.eye(size)
    elif isinstance(value, numbers.Real) and not isinstance(value, bool):
        W = as_nonnegative_float(value, name) * np.eye(size)
    else:
        arr = as_real_array(value, name)
        if arr.ndim == 1:
            if arr.shape != (size,):
                raise DimensionError(
                    f"{name} given as a diagonal must have length {size}, got shape {arr.shape}. "
                    f"Pass a scalar, a vector of length {size} or a ({size}, {size}) matrix."
                )
            if not np.isfinite(arr).all() or (arr < 0).any():
                raise InvalidParameterError(f"{name} as a diagonal must hold finite numbers >= 0, got {arr}.")
            W = np.diag(arr)
        else:
            W = np.array(as_matrix(arr, name, (size, size)))
    asym = np.abs(W - W.T).max() if W.size else 0.0
    scale = max(1.0, np.abs(W).max() if W.size else 0.0)
    if asym > 1e-12 * scale:
        raise InvalidParameterError(
            f"{name} must be symmetric, but max |{name} - {name}^T| = {asym:.3g}. Pass ({name} + {name}.T) / 2."
        )
    W = 0.5 * (W + W.T)
    lam = np.linalg.eigvalsh(W).min() if W.size else 0.0
    if lam < -1e-12 * scale:
        raise InvalidParameterError(
            f"{name} must be positive semidefinite, but its smallest eigenvalue is {lam:.3g}. "
            "A weight that rewards error or input makes the cost unbounded."
        )
    W.setflags(write=False)
    return W


def mpc_weights(plant: Plant, Q=None, R=None, R_delta=None) -> MPCWeights:
    """Validate the weights. Defaults as in MATLAB's MPC toolbox: ``Q = I``, ``R = 0``, ``R_delta = 0.1 I``.

    Each weight may be a scalar ``w`` (meaning ``w I``), a vector (the
    diagonal) or a symmetric PSD matrix. Bad values raise
    :class:`~perfect_control.errors.InvalidParameterError` or
    :class:`~perfect_control.errors.DimensionError`.
    """
    return MPCWeights(
        Q=_weight(Q, "Q", plant.ny, 1.0),
        R=_weight(R, "R", plant.nu, 0.0),
        R_delta=_weight(R_delta, "R_delta", plant.nu, 0.1),
    )


# --------------------------------------------------------------------------- bounds
@dataclass(frozen=True)
class MPCBounds:
    """Validated bounds, ``-inf`` / ``+inf`` where a side is absent.

    Attributes
    ----------
    u_min, u_max, du_min, du_max: (nu,)
        Hard input and input-rate bounds.
    y_min, y_max: (ny,)
        Output bounds, applied to ``y(k+d), ..., y(k+d+N-1)``.
    output_constraints:
        ``"soft"`` (slack variables with penalty ``soft_weight``) or ``"hard"``.
    soft_weight:
        The exact-penalty weight ``rho`` of the slacks, cost ``rho (s + s^2)``.
    """

    u_min: np.ndarray
    u_max: np.ndarray
    du_min: np.ndarray
    du_max: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray
    output_constraints: str
    soft_weight: float

    @property
    def bounded_inputs(self) -> np.ndarray:
        """Indices of inputs with a finite bound on either side."""
        return np.flatnonzero(np.isfinite(self.u_min) | np.isfinite(self.u_max))

    @property
    def rate_bounded_inputs(self) -> np.ndarray:
        """Indices of inputs with a finite rate bound on either side."""
        return np.flatnonzero(np.isfinite(self.du_min) | np.isfinite(self.du_max))

    @property
    def bounded_outputs(self) -> np.ndarray:
        """Indices of outputs with a finite bound on either side."""
        return np.flatnonzero(np.isfinite(self.y_min) | np.isfinite(self.y_max))


def _bound(value: Any, name: str, size: int, side: int) -> np.ndarray:
    """A bound vector: ``None`` = absent, a scalar (all entries) or a vector; ``side`` -1 (min) or +1 (max)."""
    absent = side * np.inf
    if value is None:
        return np.full(size, absent)
    arr = as_real_array(value, name)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    elif arr.ndim == 2 and 1 in arr.shape and arr.size == size:
        arr = arr.reshape(size)
    if arr.shape != (size,):
        raise DimensionError(
            f"{name} must be a scalar or a vector of length {size}, got an array of shape {arr.shape}."
        )
    if np.isnan(arr).any():
        raise NonFiniteError(f"{name} holds NaN; use {'-' if side < 0 else '+'}inf (or None) for an absent bound.")
    if (arr == -absent).any():
        raise InvalidParameterError(
            f"{name} holds {'+' if side < 0 else '-'}inf, which no value can satisfy; "
            f"an absent bound is {'-' if side < 0 else '+'}inf."
        )
    return arr.astype(np.float64)


def _bound_pair(lo, hi, name_lo: str, name_hi: str, size: int) -> tuple[np.ndarray, np.ndarray]:
    lo = _bound(lo, name_lo, size, -1)
    hi = _bound(hi, name_hi, size, +1)
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        i = int(bad[0])
        raise InvalidParameterError(
            f"{name_lo} must not exceed {name_hi}, but entry {i} has {name_lo} = {lo[i]} > {name_hi} = {hi[i]}. "
            "Swap them or widen the bound."
        )
    for a in (lo, hi):
        a.setflags(write=False)
    return lo, hi


def _soft_weight(value: Any) -> float:
    """``rho > 0``, or ``inf`` for prioritised soft bounds (violation first, then the cost)."""
    if isinstance(value, numbers.Real) and not isinstance(value, bool) and value == np.inf:
        return float("inf")
    return as_nonnegative_float(value, "soft_weight", positive=True)


def mpc_bounds(
    plant: Plant,
    u_min=None,
    u_max=None,
    du_min=None,
    du_max=None,
    y_min=None,
    y_max=None,
    output_constraints: str = "soft",
    soft_weight: float = np.inf,
) -> MPCBounds:
    """Validate the bounds: scalars or vectors, ``None`` or ``∓inf`` for an absent side.

    ``min > max``, wrong lengths, NaN, or an infinity on the wrong side raise
    errors of the family at once, not at the first solve.
    """
    if output_constraints not in OUTPUT_CONSTRAINT_KINDS:
        raise InvalidParameterError(
            f"output_constraints must be one of {OUTPUT_CONSTRAINT_KINDS}, got {output_constraints!r}."
        )
    u_lo, u_hi = _bound_pair(u_min, u_max, "u_min", "u_max", plant.nu)
    du_lo, du_hi = _bound_pair(du_min, du_max, "du_min", "du_max", plant.nu)
    y_lo, y_hi = _bound_pair(y_min, y_max, "y_min", "y_max", plant.ny)
    return MPCBounds(
        u_min=u_lo,
        u_max=u_hi,
        du_min=du_lo,
        du_max=du_hi,
        y_min=y_lo,
        y_max=y_hi,
        output_constraints=output_constraints,
        soft_weight=_soft_weight(soft_weight),
    )


# --------------------------------------------------------------------------- the QP
@dataclass(frozen=True, eq=False)
class MPCQP:
    """An MPC problem in OSQP form and the affine maps from the step data ``theta`` to ``q, l, u``.

    Attributes
    ----------
    problem:
        The :class:`QPProblem`; its ``q, l, u`` are the values at ``theta = 0``.
    formulation:
        ``"condensed"`` or ``"sparse"``.
    horizon, nu, ny, n, delay:
        Sizes.
    variant:
        ``"hard"`` (output bounds as hard rows), ``"penalty"`` (slacks with the
        exact-penalty cost ``rho (s + s^2)``) or ``"violation"`` (slacks, cost
        ``sum (s + s^2)`` only: the first stage of the prioritised soft bounds).
    n_slack:
        Number of slack variables (soft output bounds), the last entries of ``z``.
    output_block:
        For ``"hard"``: the constraint rows ``y_min <= y <= y_max`` of the
        bounded outputs, time-major, in the order of the slacks of the other
        variants (so :meth:`relaxed` can widen them by a slack vector).
    output_theta, output_z:
        The predicted outputs ``vec(Y) = output_theta @ theta + output_z @ z``
        (time-major, ``y(k+d)`` first).
    """

    problem: QPProblem
    formulation: str
    horizon: int
    nu: int
    ny: int
    n: int
    delay: int
    variant: str
    n_slack: int
    output_block: slice
    output_theta: np.ndarray
    output_z: sp.csr_matrix
    rows: np.ndarray  # entries of [q; l; u] that depend on theta
    row_map: np.ndarray  # (len(rows), n_theta)
    base: np.ndarray  # [q; l; u] at theta = 0

    # ------------------------------------------------------------ layout of theta
    @property
    def n_theta(self) -> int:
        """Length of ``theta = [x; vec(u_past); vec(Y_ref); u(k-1)]``."""
        return self.n + (self.delay - 1) * self.nu + self.horizon * self.ny + self.nu

    @property
    def theta_slices(self) -> tuple[slice, slice, slice, slice]:
        """Slices of ``x``, ``vec(u_past)``, ``vec(Y_ref)`` and ``u(k-1)`` in ``theta``."""
        return _theta_slices(self.n, self.nu, self.ny, self.delay, self.horizon)

    def theta(self, x, u_past, y_ref, u_prev) -> np.ndarray:
        """Stack the step data (already validated arrays) into ``theta``."""
        sx, sp_, sr, su = self.theta_slices
        t = np.empty(self.n_theta)
        t[sx] = x
        t[sp_] = np.reshape(u_past, -1)
        t[sr] = np.reshape(y_ref, -1)
        t[su] = u_prev
        return t

    # ------------------------------------------------------------ per step
    def vectors(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, l, u)`` for one step: the base vectors plus one matrix-vector product."""
        v = self.base.copy()
        v[self.rows] += self.row_map @ theta
        nz, m = self.problem.n_variables, self.problem.n_constraints
        lo, hi = v[nz : nz + m], v[nz + m :]
        # Equality rows get l and u from two rows of the product, which BLAS may round apart by
        # one ulp; OSQP then refuses the update (l > u) and silently keeps the old vectors.
        np.maximum(hi, lo, out=hi)
        return v[:nz], lo, hi

    def relaxed(self, lo: np.ndarray, hi: np.ndarray, s: np.ndarray) -> None:
        """Widen the output rows of a ``"hard"`` QP in place by ``s >= 0``: ``y_min - s <= y <= y_max + s``."""
        b = self.output_block
        lo[b] -= s
        hi[b] += s

    def slacks(self, z: np.ndarray) -> np.ndarray:
        """The slack part of a solution (empty for ``"hard"``)."""
        return z[z.shape[0] - self.n_slack :]

    def inputs(self, z: np.ndarray) -> np.ndarray:
        """The planned inputs ``u(k), ..., u(k+N-1)`` from a solution ``z``, shape (N, nu)."""
        return z[: self.horizon * self.nu].reshape(self.horizon, self.nu)

    def outputs(self, theta: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The predicted outputs ``y(k+d), ..., y(k+d+N-1)``, shape (N, ny)."""
        y = self.output_theta @ theta + self.output_z @ z
        return y.reshape(self.horizon, self.ny)

    def __repr__(self) -> str:
        p = self.problem
        return (
            f"MPCQP({self.formulation}, {self.variant}, N={self.horizon}: {p.n_variables} variables, "
            f"{p.n_constraints} constraints, nnz(P)+nnz(A) = {p.P.nnz + p.A.nnz})"
        )


def _theta_slices(n: int, nu: int, ny: int, d: int, N: int) -> tuple[slice, slice, slice, slice]:
    a = n
    b = a + (d - 1) * nu
    c = b + N * ny
    return slice(0, a), slice(a, b), slice(b, c), slice(c, c + nu)


def _difference_operator(N: int, nu: int) -> sp.csr_matrix:
    """``D`` with ``(D U)_i = u(k+i) - u(k+i-1)`` for ``i >= 1`` and ``(D U)_0 = u(k)`` (minus ``u(k-1)`` via theta)."""
    return (sp.eye(N * nu) - sp.kron(sp.eye(N, k=-1), sp.eye(nu))).tocsr()


def _selector(size: int, columns: np.ndarray) -> sp.csr_matrix:
    """Rows of the identity picking ``columns`` out of a vector of length ``size``."""
    m = len(columns)
    return sp.csr_matrix((np.ones(m), (np.arange(m), columns)), shape=(m, size))


def _tiled_index(N: int, block: int, idx: np.ndarray) -> np.ndarray:
    """Indices ``i * block + j`` for every step i and every j in ``idx`` (time-major)."""
    return (np.arange(N)[:, None] * block + idx[None, :]).reshape(-1)


def input_hessian(Gamma: np.ndarray, weights: MPCWeights, horizon: int) -> np.ndarray:
    """The Hessian of ``J`` in ``U`` alone: ``2 (Gamma' Q_N Gamma + R_N + D' Rd_N D)`` (condensed, no slacks).

    Its positive definiteness decides whether the MPC minimiser is unique.
    """
    N = horizon
    nu = weights.R.shape[0]
    D = _difference_operator(N, nu).toarray()
    Qb = np.kron(np.eye(N), weights.Q)
    Hm = Gamma.T @ Qb @ Gamma + np.kron(np.eye(N), weights.R) + D.T @ np.kron(np.eye(N), weights.R_delta) @ D
    return Hm + Hm.T  # = 2 Hm, symmetrised


def _assemble(
    formulation: str,
    plant: Plant,
    N: int,
    weights: MPCWeights,
    bounds: MPCBounds,
    n_states: int,
    Yz: sp.csr_matrix,
    Ytheta: np.ndarray,
    eq_A: sp.csr_matrix,
    eq_theta: np.ndarray,
    variant: str,
) -> MPCQP:
    """Build the QP from a formulation's output expression ``Y = Ytheta theta + Yz [U; X]`` and equality rows.

    Everything but the output expression and the equality rows (the dynamics
    of the sparse formulation) is shared by both formulations.
    """
    if variant not in VARIANTS:
        raise InvalidParameterError(f"variant must be one of {VARIANTS}, got {variant!r}.")
    n, nu, ny, d = plant.n, plant.nu, plant.ny, plant.delay
    nU = N * nu
    ncore = nU + n_states
    sx, sp_, sr, su = _theta_slices(n, nu, ny, d, N)
    nth = su.stop

    Qb = sp.kron(sp.eye(N), sp.csr_matrix(weights.Q)).tocsr()
    Rb = sp.kron(sp.eye(N), sp.csr_matrix(weights.R))
    Rdb = sp.kron(sp.eye(N), sp.csr_matrix(weights.R_delta))
    D = _difference_operator(N, nu)
    # u(k-1) enters the first rate: D U - E u(k-1); E = [I; 0; ...] as a map from theta.
    E_theta = np.zeros((nU, nth))
    E_theta[:nu, su] = np.eye(nu)
    R_theta = np.zeros((N * ny, nth))
    R_theta[:, sr] = np.eye(N * ny)

    # ---- cost on the core variables [U; X]
    to_core_U = sp.hstack([sp.eye(nU), sp.csr_matrix((nU, n_states))]).tocsr()  # U = S z_core
    if variant == "violation":  # the first stage of prioritised soft bounds: only the slacks cost
        P_core = sp.csr_matrix((ncore, ncore))
        q_core_theta = np.zeros((ncore, nth))
    else:
        P_core = 2.0 * (Yz.T @ Qb @ Yz + to_core_U.T @ (Rb + D.T @ Rdb @ D) @ to_core_U)
        q_core_theta = 2.0 * (Yz.T @ (Qb @ (Ytheta - R_theta))) - 2.0 * (to_core_U.T @ (D.T @ (Rdb @ E_theta)))
        q_core_theta = np.asarray(q_core_theta)

    # ---- slacks of the soft output bounds: one per bounded output and step
    yb = bounds.bounded_outputs
    soft = variant != "hard" and yb.size > 0
    ns = N * len(yb) if soft else 0
    nz = ncore + ns
    rho = 1.0 if variant == "violation" else bounds.soft_weight
    if soft and not np.isfinite(rho):
        raise InvalidParameterError(
            "an infinite soft_weight means prioritised soft bounds: build variant='violation' and "
            "variant='hard' instead of one 'penalty' QP."
        )
    P = sp.block_diag([P_core, sp.eye(ns) * (2.0 * rho)], format="csc") if ns else sp.csc_matrix(P_core)
    P = ((P + P.T) * 0.5).tocsc()
    q_theta = np.vstack([q_core_theta, np.zeros((ns, nth))])
    q0 = np.concatenate([np.zeros(ncore), np.full(ns, rho)])

    def core(M: sp.spmatrix) -> sp.csr_matrix:  # pad a block acting on [U; X] with zero slack columns
        return sp.hstack([M, sp.csr_matrix((M.shape[0], ns))]).tocsr()

    blocks_A: list[sp.spmatrix] = []
    l0: list[np.ndarray] = []
    u0: list[np.ndarray] = []
    l_th: list[np.ndarray] = []
    u_th: list[np.ndarray] = []

    def add(A_rows, lo, hi, lo_theta=None, hi_theta=None) -> None:
        m = A_rows.shape[0]
        blocks_A.append(A_rows)
        l0.append(np.asarray(lo, dtype=float))
        u0.append(np.asarray(hi, dtype=float))
        l_th.append(np.zeros((m, nth)) if lo_theta is None else np.asarray(lo_theta))
        u_th.append(np.zeros((m, nth)) if hi_theta is None else np.asarray(hi_theta))

    # dynamics (sparse formulation only): eq_A z_core = eq_theta theta
    if eq_A.shape[0]:
        zeros = np.zeros(eq_A.shape[0])
        add(core(eq_A), zeros, zeros, eq_theta, eq_theta)
    # input bounds
    ub = bounds.bounded_inputs
    if ub.size:
        idx = _tiled_index(N, nu, ub)
        add(core(_selector(ncore, idx)), np.tile(bounds.u_min[ub], N), np.tile(bounds.u_max[ub], N))
    # rate bounds: du_min + E u(k-1) <= D U <= du_max + E u(k-1)
    rb = bounds.rate_bounded_inputs
    if rb.size:
        idx = _tiled_index(N, nu, rb)
        rows = core(_selector(nU, idx) @ D @ to_core_U)
        E_sel = E_theta[idx]
        add(rows, np.tile(bounds.du_min[rb], N), np.tile(bounds.du_max[rb], N), E_sel, E_sel)
    # output bounds: y = Ytheta theta + Yz z_core
    output_block = slice(0, 0)
    if yb.size:
        idx = _tiled_index(N, ny, yb)
        Ysel = Yz[idx]
        Yth = Ytheta[idx]
        lo = np.tile(bounds.y_min[yb], N)
        hi = np.tile(bounds.y_max[yb], N)
        if not soft:
            start = sum(b.shape[0] for b in blocks_A)
            output_block = slice(start, start + len(idx))
            add(core(Ysel), lo, hi, -Yth, -Yth)
        else:
            S = sp.eye(ns, format="csr")
            fin_lo = np.flatnonzero(np.isfinite(lo))
            fin_hi = np.flatnonzero(np.isfinite(hi))
            if fin_lo.size:  # y + s >= y_min
                A_rows = sp.hstack([Ysel[fin_lo], S[fin_lo]]).tocsr()
                add(A_rows, lo[fin_lo], np.full(fin_lo.size, np.inf), -Yth[fin_lo], None)
            if fin_hi.size:  # y - s <= y_max
                A_rows = sp.hstack([Ysel[fin_hi], -S[fin_hi]]).tocsr()
                add(A_rows, np.full(fin_hi.size, -np.inf), hi[fin_hi], None, -Yth[fin_hi])
            add(sp.hstack([sp.csr_matrix((ns, ncore)), S]).tocsr(), np.zeros(ns), np.full(ns, np.inf))

    if blocks_A:
        A = sp.vstack(blocks_A).tocsc()
        l_base, u_base = np.concatenate(l0), np.concatenate(u0)
        l_theta, u_theta = np.vstack(l_th), np.vstack(u_th)
    else:  # an unconstrained MPC still needs a constraint matrix for OSQP
        A = sp.csc_matrix((0, nz))
        l_base = u_base = np.zeros(0)
        l_theta = u_theta = np.zeros((0, nth))
    A.eliminate_zeros()
    P.eliminate_zeros()

    full_map = np.vstack([q_theta, l_theta, u_theta])
    rows = np.flatnonzero(np.abs(full_map).sum(axis=1) > 0)
    base = np.concatenate([q0, l_base, u_base])
    problem = QPProblem(P=P, q=q0.copy(), A=A, l=l_base.copy(), u=u_base.copy())
    output_z = sp.hstack([Yz, sp.csr_matrix((N * ny, ns))]).tocsr()
    for a in (rows, full_map, base, Ytheta):
        a.setflags(write=False)
    return MPCQP(
        problem=problem,
        formulation=formulation,
        horizon=N,
        nu=nu,
        ny=ny,
        n=n,
        delay=d,
        variant=variant,
        n_slack=ns,
        output_block=output_block,
        output_theta=Ytheta,
        output_z=output_z,
        rows=rows,
        row_map=np.ascontiguousarray(full_map[rows]),
        base=base,
    )


def _check_args(plant: Plant, weights: MPCWeights, bounds: MPCBounds) -> None:
    if not isinstance(plant, Plant):
        raise InvalidParameterError(f"plant must be a perfect_control.Plant, got {type(plant).__name__}.")
    if not isinstance(weights, MPCWeights):
        raise InvalidParameterError("weights must come from mpc_weights(plant, Q, R, R_delta).")
    if not isinstance(bounds, MPCBounds):
        raise InvalidParameterError("bounds must come from mpc_bounds(plant, ...).")


def default_variant(bounds: MPCBounds) -> str:
    """The QP that carries the MPC cost for these bounds: ``"penalty"`` for soft output bounds with a
    finite ``soft_weight``, else ``"hard"`` (hard bounds, or the second stage of prioritised soft bounds)."""
    if bounds.output_constraints == "soft" and bounds.bounded_outputs.size and np.isfinite(bounds.soft_weight):
        return "penalty"
    return "hard"


def condensed_qp(model: PredictionModel, weights: MPCWeights, bounds: MPCBounds, variant: str | None = None) -> MPCQP:
    """The condensed MPC QP, ``z = [U; s]``, from the CasADi prediction model's ``Phi, H, Gamma``.

    ``Y = Phi x + H vec(u_past) + Gamma U``; the Hessian block in ``U`` is
    ``2 (Gamma' Q_N Gamma + R_N + D' Rd_N D)`` (dense), ``q`` is affine in
    ``theta``. ``variant`` (default :func:`default_variant`) is ``"hard"``,
    ``"penalty"`` or ``"violation"`` (see :class:`MPCQP`). See the module
    docstring for the cost and constraints.
    """
    if not isinstance(model, PredictionModel):
        raise InvalidParameterError(f"model must be a PredictionModel, got {type(model).__name__}.")
    plant, N = model.plant, model.horizon
    _check_args(plant, weights, bounds)
    n, nu, ny, d = plant.n, plant.nu, plant.ny, plant.delay
    sx, sp_, sr, su = _theta_slices(n, nu, ny, d, N)
    Ytheta = np.zeros((N * ny, su.stop))
    Ytheta[:, sx] = model.Phi
    Ytheta[:, sp_] = model.H
    Yz = sp.csr_matrix(model.Gamma)
    empty = sp.csr_matrix((0, N * nu))
    variant = default_variant(bounds) if variant is None else variant
    return _assemble("condensed", plant, N, weights, bounds, 0, Yz, Ytheta, empty, np.zeros((0, su.stop)), variant)


def sparse_qp(plant: Plant, horizon: int, weights: MPCWeights, bounds: MPCBounds, variant: str | None = None) -> MPCQP:
    """The sparse MPC QP, ``z = [U; X; s]``, with the plant's dynamics as equality rows.

    ``X = [x(k+d); ...; x(k+d+N-1)]``. The first row block is
    ``x(k+d) - B u(k) = A^d x(k) + sum_{p=1}^{d-1} A^p B u(k-p)`` (the known
    past inputs enter exactly), then ``x(k+d+i) - A x(k+d+i-1) - B u(k+i) = 0``;
    outputs ``y(k+d+i) = C x(k+d+i)``. Built from ``A, B, C`` only, not from
    the condensed matrices. ``variant`` as for :func:`condensed_qp`.
    """
    N = as_positive_int(horizon, "horizon")
    _check_args(plant, weights, bounds)
    n, nu, ny, d = plant.n, plant.nu, plant.ny, plant.delay
    sx, sp_, sr, su = _theta_slices(n, nu, ny, d, N)
    nU, nX = N * nu, N * n
    # The free state A^d x + sum_p A^p B u(k-p): the free response of the plant with C = I.
    Ad, Hx = Plant(plant.A, plant.B, np.eye(n), d).free_response_matrices
    A_, B_ = sp.csr_matrix(plant.A), sp.csr_matrix(plant.B)
    dyn_U = -sp.kron(sp.eye(N), B_)
    dyn_X = sp.eye(nX) - sp.kron(sp.eye(N, k=-1), A_)
    eq_A = sp.hstack([dyn_U, dyn_X]).tocsr()
    eq_theta = np.zeros((nX, su.stop))
    eq_theta[:n, sx] = Ad
    eq_theta[:n, sp_] = Hx
    Yz = sp.hstack([sp.csr_matrix((N * ny, nU)), sp.kron(sp.eye(N), sp.csr_matrix(plant.C))]).tocsr()
    Ytheta = np.zeros((N * ny, su.stop))
    variant = default_variant(bounds) if variant is None else variant
    return _assemble("sparse", plant, N, weights, bounds, nX, Yz, Ytheta, eq_A, eq_theta, variant)
