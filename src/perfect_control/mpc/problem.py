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
(:class:`~perfect_control.solvers.contract.QPProblem`) whose matrices do not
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

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .._validation import as_positive_int
from ..core.plant import Plant, as_plant
from ..errors import InvalidParameterError
from ..qp.parametric import ParametricQP
from ..qp.prediction import PredictionModel
from ..solvers.contract import QPProblem
from .settings import OUTPUT_CONSTRAINT_KINDS as OUTPUT_CONSTRAINT_KINDS  # re-exported
from .settings import MPCBounds, MPCWeights, mpc_bounds, mpc_weights
from .terminal import _last_state_maps, _output_weights, _terminal_target_theta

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
VARIANTS = ("hard", "penalty", "violation")
_THETA = "theta = [x; vec(u_past); vec(Y_ref); u(k-1)]"
_DENSE_OUTPUT_MAP = 0.2  # an output map Yz denser than this (the condensed Gamma) is multiplied as dense


# --------------------------------------------------------------------------- layout of theta
@dataclass(frozen=True)
class _Layout:
    """The sizes of an MPC QP over N steps and where the step data sit in ``theta``."""

    N: int
    n: int
    nu: int
    ny: int
    d: int

    @classmethod
    def of(cls, plant: Plant, horizon: int) -> _Layout:
        return cls(N=horizon, n=plant.n, nu=plant.nu, ny=plant.ny, d=plant.delay)

    @property
    def nU(self) -> int:
        """Number of planned inputs, ``N nu``."""
        return self.N * self.nu

    @cached_property
    def slices(self) -> tuple[slice, slice, slice, slice]:
        """Slices of ``x``, ``vec(u_past)``, ``vec(Y_ref)`` and ``u(k-1)`` in ``theta``."""
        a = self.n
        b = a + (self.d - 1) * self.nu
        c = b + self.N * self.ny
        return slice(0, a), slice(a, b), slice(b, c), slice(c, c + self.nu)

    @property
    def n_theta(self) -> int:
        """Length of ``theta = [x; vec(u_past); vec(Y_ref); u(k-1)]``."""
        return self.slices[3].stop


# --------------------------------------------------------------------------- the QP
@dataclass(frozen=True, eq=False)
class MPCQP:
    """An MPC problem in OSQP form: a :class:`~perfect_control.qp.parametric.ParametricQP` in ``theta``
    and the MPC's layout of ``theta``, ``z`` and the predicted outputs.

    Attributes
    ----------
    parametric:
        The QP and the affine maps from the step data ``theta`` to ``q, l, u``.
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
    terminal_theta, terminal_z:
        With a state terminal weight (``terminal_weight="lqr"``): the deviation
        ``x(k+d+N-1) - x_s = terminal_theta @ theta + terminal_z @ z`` of the
        last predicted state from the steady state of the last previewed
        reference; ``None`` otherwise.
    """

    parametric: ParametricQP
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
    terminal_theta: np.ndarray | None = None
    terminal_z: sp.csr_matrix | None = None

    # ------------------------------------------------------------ the QP data
    @property
    def problem(self) -> QPProblem:
        """The :class:`QPProblem`; its ``q, l, u`` are the values at ``theta = 0``."""
        return self.parametric.problem

    @property
    def rows(self) -> np.ndarray:
        """Entries of ``[q; l; u]`` that depend on ``theta``."""
        return self.parametric.rows

    @property
    def row_map(self) -> np.ndarray:
        """Their map, ``(len(rows), n_theta)``."""
        return self.parametric.row_map

    @property
    def base(self) -> np.ndarray:
        """``[q; l; u]`` at ``theta = 0``."""
        return self.parametric.base

    # ------------------------------------------------------------ layout of theta
    @property
    def n_theta(self) -> int:
        """Length of ``theta = [x; vec(u_past); vec(Y_ref); u(k-1)]``."""
        return self.theta_slices[3].stop

    @cached_property
    def theta_slices(self) -> tuple[slice, slice, slice, slice]:
        """Slices of ``x``, ``vec(u_past)``, ``vec(Y_ref)`` and ``u(k-1)`` in ``theta``."""
        return _Layout(self.horizon, self.n, self.nu, self.ny, self.delay).slices

    def theta(self, x, u_past, y_ref, u_prev) -> np.ndarray:
        """Stack the step data (already validated arrays) into ``theta``."""
        sx, sp_, sr, su = self.theta_slices
        t = np.empty(su.stop)
        t[sx] = x
        t[sp_] = np.reshape(u_past, -1)
        t[sr] = np.reshape(y_ref, -1)
        t[su] = u_prev
        return t

    # ------------------------------------------------------------ per step
    def vectors(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, l, u)`` for one step, three new arrays (see :meth:`ParametricQP.vectors`)."""
        return self.parametric.vectors(theta)

    def updates(self, theta: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """``(q, l, u)`` for a solver's update, ``None`` where a vector never changes (see
        :meth:`ParametricQP.updates`)."""
        return self.parametric.updates(theta)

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

    def terminal_deviation(self, theta: np.ndarray, z: np.ndarray) -> np.ndarray | None:
        """``x(k+d+N-1) - x_s`` (state terminal weight only; ``None`` otherwise)."""
        if self.terminal_theta is None:
            return None
        return self.terminal_theta @ theta + self.terminal_z @ z

    def __repr__(self) -> str:
        p = self.problem
        return (
            f"MPCQP({self.formulation}, {self.variant}, N={self.horizon}: {p.n_variables} variables, "
            f"{p.n_constraints} constraints, nnz(P)+nnz(A) = {p.P.nnz + p.A.nnz})"
        )


# --------------------------------------------------------------------------- operators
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


def _previous_input_map(layout: _Layout) -> np.ndarray:
    """``E`` as a map from theta, ``E theta = [u(k-1); 0; ...; 0]``: what the first rate subtracts."""
    E = np.zeros((layout.nU, layout.n_theta))
    E[: layout.nu, layout.slices[3]] = np.eye(layout.nu)
    return E


def input_hessian(Gamma: np.ndarray, weights: MPCWeights, horizon: int) -> np.ndarray:
    """The Hessian of ``J`` in ``U`` alone: ``2 (Gamma' Q_N Gamma + R_N + D' Rd_N D)`` (condensed, no slacks).

    Its positive definiteness decides whether the MPC minimiser is unique.
    """
    N = horizon
    nu = weights.R.shape[0]
    D = _difference_operator(N, nu)
    Qb = _output_weights(weights, N)
    eye = sp.eye(N, format="csr")  # the input and rate terms are block banded: formed sparse
    banded = sp.kron(eye, sp.csr_matrix(weights.R)) + D.T @ sp.kron(eye, sp.csr_matrix(weights.R_delta)) @ D
    Hm = Gamma.T @ (Qb @ Gamma) + banded.toarray()
    return Hm + Hm.T  # = 2 Hm, symmetrised


# --------------------------------------------------------------------------- the formulations' data
@dataclass(frozen=True, eq=False)
class _Formulation:
    """What distinguishes a formulation: its core variables ``z_core = [U; X]``, the predicted outputs
    ``Y = Ytheta theta + Yz z_core`` and its equality rows ``eq_A z_core = eq_theta theta`` (the dynamics
    of the sparse formulation; none for the condensed one). ``Xz``, ``Xtheta``: the deviation of the last
    predicted state from its target, ``x(k+d+N-1) - x_s = Xtheta theta + Xz z_core``, built only for a
    state terminal weight."""

    name: str
    layout: _Layout
    n_states: int
    Yz: sp.csr_matrix
    Ytheta: np.ndarray
    eq_A: sp.csr_matrix
    eq_theta: np.ndarray
    Xz: sp.csr_matrix | None = None
    Xtheta: np.ndarray | None = None

    @property
    def n_core(self) -> int:
        """Length of ``z_core = [U; X]``."""
        return self.layout.nU + self.n_states

    @property
    def input_part(self) -> sp.csr_matrix:
        """``S`` with ``U = S z_core``."""
        nU = self.layout.nU
        return sp.hstack([sp.eye(nU), sp.csr_matrix((nU, self.n_states))]).tocsr()


def _core_cost(form: _Formulation, weights: MPCWeights, variant: str) -> tuple[sp.csr_matrix, np.ndarray]:
    """``J`` on ``z_core`` as ``1/2 z'P z + (Q_theta theta)'z`` plus a constant: ``(P_core, Q_theta)``.

    Zero for ``"violation"``: the first stage of prioritised soft bounds costs only the slacks.
    """
    L = form.layout
    ncore, nth = form.n_core, L.n_theta
    if variant == "violation":
        return sp.csr_matrix((ncore, ncore)), np.zeros((ncore, nth))
    eye = sp.eye(L.N)
    Qb = _output_weights(weights, L.N)
    Rb = sp.kron(eye, sp.csr_matrix(weights.R))
    Rdb = sp.kron(eye, sp.csr_matrix(weights.R_delta))
    D = _difference_operator(L.N, L.nu)
    R_theta = np.zeros((L.N * L.ny, nth))  # Y_ref out of theta
    R_theta[:, L.slices[2]] = np.eye(L.N * L.ny)
    S, Yz = form.input_part, form.Yz
    if Yz.nnz > _DENSE_OUTPUT_MAP * Yz.shape[0] * Yz.shape[1]:  # condensed: Gamma is dense, multiplied as dense
        Yz = Yz.toarray()
    P_core = 2.0 * (sp.csr_matrix(Yz.T @ (Qb @ Yz)) + S.T @ (Rb + D.T @ Rdb @ D) @ S)
    # The first rate is D U - E u(k-1): its cross term with theta enters q.
    q_theta = 2.0 * (Yz.T @ (Qb @ (form.Ytheta - R_theta))) - 2.0 * (S.T @ (D.T @ (Rdb @ _previous_input_map(L))))
    q_theta = np.asarray(q_theta)
    if weights.P_N is not None:  # (x_last - x_s)' P_N (x_last - x_s), x_last - x_s = Xtheta theta + Xz z_core
        PN = sp.csr_matrix(weights.P_N)
        P_core = P_core + 2.0 * (form.Xz.T @ PN @ form.Xz)
        q_theta = q_theta + 2.0 * np.asarray(form.Xz.T @ (weights.P_N @ form.Xtheta))
    return P_core, q_theta


def _slack_cost(P_core: sp.csr_matrix, q_theta_core: np.ndarray, ns: int, rho: float):
    """Append ``ns`` slacks with cost ``rho (s + s^2)``: ``(P, q0, q_theta)`` of the whole ``z``."""
    P = sp.block_diag([P_core, sp.eye(ns) * (2.0 * rho)], format="csc") if ns else sp.csc_matrix(P_core)
    P = ((P + P.T) * 0.5).tocsc()
    q_theta = np.vstack([q_theta_core, np.zeros((ns, q_theta_core.shape[1]))])
    q0 = np.concatenate([np.zeros(P_core.shape[0]), np.full(ns, rho)])
    return P, q0, q_theta


# --------------------------------------------------------------------------- constraint rows
class _RowBlocks:
    """Constraint rows ``l0 + L theta <= A z <= u0 + U theta``, stacked in the order they are added."""

    def __init__(self, n_core: int, n_slack: int, n_theta: int) -> None:
        self.n_core, self.n_slack, self.n_theta = n_core, n_slack, n_theta
        self.A: list[sp.spmatrix] = []
        self.lo: list[np.ndarray] = []
        self.hi: list[np.ndarray] = []
        self.lo_theta: list[np.ndarray] = []
        self.hi_theta: list[np.ndarray] = []
        self.count = 0

    def core(self, M: sp.spmatrix) -> sp.csr_matrix:
        """Pad a block acting on ``z_core`` with zero slack columns."""
        return sp.hstack([M, sp.csr_matrix((M.shape[0], self.n_slack))]).tocsr()

    def add(self, A_rows, lo, hi, lo_theta=None, hi_theta=None) -> slice:
        """Append rows (``None`` maps: the side does not depend on theta); returns their slice."""
        m = A_rows.shape[0]
        self.A.append(A_rows)
        self.lo.append(np.asarray(lo, dtype=float))
        self.hi.append(np.asarray(hi, dtype=float))
        self.lo_theta.append(np.zeros((m, self.n_theta)) if lo_theta is None else np.asarray(lo_theta))
        self.hi_theta.append(np.zeros((m, self.n_theta)) if hi_theta is None else np.asarray(hi_theta))
        self.count += m
        return slice(self.count - m, self.count)

    def stacked(self):
        """``(A, l0, u0, L, U)``; an unconstrained MPC still gets an (empty) constraint matrix for OSQP."""
        if not self.A:
            empty = np.zeros((0, self.n_theta))
            return sp.csc_matrix((0, self.n_core + self.n_slack)), np.zeros(0), np.zeros(0), empty, empty
        return (
            sp.vstack(self.A).tocsc(),
            np.concatenate(self.lo),
            np.concatenate(self.hi),
            np.vstack(self.lo_theta),
            np.vstack(self.hi_theta),
        )


def _dynamics_rows(rows: _RowBlocks, form: _Formulation) -> None:
    """``eq_A z_core = eq_theta theta`` (the sparse formulation's dynamics)."""
    if form.eq_A.shape[0]:
        zeros = np.zeros(form.eq_A.shape[0])
        rows.add(rows.core(form.eq_A), zeros, zeros, form.eq_theta, form.eq_theta)


def _input_rows(rows: _RowBlocks, form: _Formulation, bounds: MPCBounds) -> None:
    """``u_min <= u(k+i) <= u_max`` for the bounded inputs."""
    L, ub = form.layout, bounds.bounded_inputs
    if ub.size:
        idx = _tiled_index(L.N, L.nu, ub)
        rows.add(rows.core(_selector(form.n_core, idx)), np.tile(bounds.u_min[ub], L.N), np.tile(bounds.u_max[ub], L.N))


def _rate_rows(rows: _RowBlocks, form: _Formulation, bounds: MPCBounds) -> None:
    """``du_min + E u(k-1) <= D U <= du_max + E u(k-1)`` for the rate-bounded inputs."""
    L, rb = form.layout, bounds.rate_bounded_inputs
    if rb.size:
        idx = _tiled_index(L.N, L.nu, rb)
        A_rows = rows.core(_selector(L.nU, idx) @ _difference_operator(L.N, L.nu) @ form.input_part)
        E_sel = _previous_input_map(L)[idx]
        rows.add(A_rows, np.tile(bounds.du_min[rb], L.N), np.tile(bounds.du_max[rb], L.N), E_sel, E_sel)


def _output_rows(rows: _RowBlocks, form: _Formulation, bounds: MPCBounds, soft: bool) -> slice:
    """``y_min (- s) <= Ytheta theta + Yz z_core (+ s) <= y_max`` for the bounded outputs, and ``s >= 0``.

    Returns the slice of the hard output rows (empty when ``soft``).
    """
    L = form.layout
    lo_all, hi_all = (a.reshape(-1) for a in bounds.output_bound_arrays(L.N))
    idx = np.flatnonzero(np.isfinite(lo_all) | np.isfinite(hi_all))  # bounded (step, output) pairs, time-major
    if not idx.size:
        return slice(0, 0)
    Ysel, Yth = form.Yz[idx], form.Ytheta[idx]
    lo, hi = lo_all[idx], hi_all[idx]
    if not soft:
        return rows.add(rows.core(Ysel), lo, hi, -Yth, -Yth)
    ns = rows.n_slack
    S = sp.eye(ns, format="csr")
    fin_lo, fin_hi = np.flatnonzero(np.isfinite(lo)), np.flatnonzero(np.isfinite(hi))
    if fin_lo.size:  # y + s >= y_min
        rows.add(sp.hstack([Ysel[fin_lo], S[fin_lo]]).tocsr(), lo[fin_lo], np.full(fin_lo.size, np.inf), -Yth[fin_lo])
    if fin_hi.size:  # y - s <= y_max
        A_rows = sp.hstack([Ysel[fin_hi], -S[fin_hi]]).tocsr()
        rows.add(A_rows, np.full(fin_hi.size, -np.inf), hi[fin_hi], None, -Yth[fin_hi])
    rows.add(sp.hstack([sp.csr_matrix((ns, form.n_core)), S]).tocsr(), np.zeros(ns), np.full(ns, np.inf))
    return slice(0, 0)


# --------------------------------------------------------------------------- assembly
def _assemble(form: _Formulation, weights: MPCWeights, bounds: MPCBounds, variant: str) -> MPCQP:
    """The QP of a formulation: the cost and constraint rows common to both on top of its output expression."""
    if variant not in VARIANTS:
        raise InvalidParameterError(f"variant must be one of {VARIANTS}, got {variant!r}.")
    L = form.layout
    lo_all, hi_all = bounds.output_bound_arrays(L.N)
    n_bounded = int(np.count_nonzero(np.isfinite(lo_all) | np.isfinite(hi_all)))
    soft = variant != "hard" and n_bounded > 0
    ns = n_bounded if soft else 0  # one slack per bounded output and step
    rho = 1.0 if variant == "violation" else bounds.soft_weight
    if soft and not np.isfinite(rho):
        raise InvalidParameterError(
            "an infinite soft_weight means prioritised soft bounds: build variant='violation' and "
            "variant='hard' instead of one 'penalty' QP."
        )
    P, q0, q_theta = _slack_cost(*_core_cost(form, weights, variant), ns, rho)

    rows = _RowBlocks(form.n_core, ns, L.n_theta)
    _dynamics_rows(rows, form)
    _input_rows(rows, form, bounds)
    _rate_rows(rows, form, bounds)
    output_block = _output_rows(rows, form, bounds, soft)
    A, l0, u0, l_theta, u_theta = rows.stacked()
    A.eliminate_zeros()
    P.eliminate_zeros()

    problem = QPProblem(P=P, q=q0, A=A, l=l0, u=u0)
    terminal_theta = terminal_z = None
    if weights.P_N is not None:
        terminal_theta = np.array(form.Xtheta)
        terminal_theta.setflags(write=False)
        terminal_z = sp.hstack([form.Xz, sp.csr_matrix((L.n, ns))]).tocsr()
    parametric = ParametricQP.from_maps(problem, q_theta, l_theta, u_theta, _THETA)
    output_theta = np.array(form.Ytheta)
    output_theta.setflags(write=False)
    return MPCQP(
        parametric=parametric,
        formulation=form.name,
        horizon=L.N,
        nu=L.nu,
        ny=L.ny,
        n=L.n,
        delay=L.d,
        variant=variant,
        n_slack=ns,
        output_block=output_block,
        output_theta=output_theta,
        output_z=sp.hstack([form.Yz, sp.csr_matrix((L.N * L.ny, ns))]).tocsr(),
        terminal_theta=terminal_theta,
        terminal_z=terminal_z,
    )


def _check_args(plant: Plant, weights: MPCWeights, bounds: MPCBounds) -> None:
    as_plant(plant)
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
    plant = model.plant
    _check_args(plant, weights, bounds)
    L = _Layout.of(plant, model.horizon)
    sx, sp_, _, _ = L.slices
    Ytheta = np.zeros((L.N * L.ny, L.n_theta))
    Ytheta[:, sx] = model.Phi
    Ytheta[:, sp_] = model.H
    Xz = Xtheta = None
    if weights.P_N is not None:
        Xtheta, XU = _last_state_maps(plant, L)
        Xz, Xtheta = sp.csr_matrix(XU), Xtheta - _terminal_target_theta(plant, L)
    form = _Formulation(
        name="condensed",
        layout=L,
        n_states=0,
        Yz=sp.csr_matrix(model.Gamma),
        Ytheta=Ytheta,
        eq_A=sp.csr_matrix((0, L.nU)),
        eq_theta=np.zeros((0, L.n_theta)),
        Xz=Xz,
        Xtheta=Xtheta,
    )
    return _assemble(form, weights, bounds, default_variant(bounds) if variant is None else variant)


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
    L = _Layout.of(plant, N)
    n, nX = L.n, N * L.n
    sx, sp_, _, _ = L.slices
    # The free state A^d x + sum_p A^p B u(k-p): the free response of the plant with C = I.
    Ad, Hx = Plant(plant.A, plant.B, np.eye(n), L.d).free_response_matrices
    A_, B_ = sp.csr_matrix(plant.A), sp.csr_matrix(plant.B)
    eq_A = sp.hstack([-sp.kron(sp.eye(N), B_), sp.eye(nX) - sp.kron(sp.eye(N, k=-1), A_)]).tocsr()
    eq_theta = np.zeros((nX, L.n_theta))
    eq_theta[:n, sx] = Ad
    eq_theta[:n, sp_] = Hx
    Xz = Xtheta = None
    if weights.P_N is not None:  # the last block of X is in z
        Xz = _selector(L.nU + nX, L.nU + nX - n + np.arange(n))
        Xtheta = -_terminal_target_theta(plant, L)
    form = _Formulation(
        name="sparse",
        layout=L,
        n_states=nX,
        Yz=sp.hstack([sp.csr_matrix((N * L.ny, L.nU)), sp.kron(sp.eye(N), sp.csr_matrix(plant.C))]).tocsr(),
        Ytheta=np.zeros((N * L.ny, L.n_theta)),
        eq_A=eq_A,
        eq_theta=eq_theta,
        Xz=Xz,
        Xtheta=Xtheta,
    )
    return _assemble(form, weights, bounds, default_variant(bounds) if variant is None else variant)
