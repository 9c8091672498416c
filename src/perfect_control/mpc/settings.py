"""The settings of an MPC problem: its cost weights and its bounds, validated once.

:func:`mpc_weights` and :func:`mpc_bounds` turn what a user passes (scalars,
vectors, matrices, ``None``) into :class:`MPCWeights` and :class:`MPCBounds`,
through the package's validators
(:func:`~perfect_control._validation.as_weight`,
:func:`~perfect_control._validation.as_bounds`), so that every mistake raises
the same class here as in the one-step QP.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import as_bounds, as_nonnegative_float, as_weight
from ..core.plant import Plant
from ..errors import InvalidParameterError

__all__ = [
    "MPCWeights",
    "MPCBounds",
    "mpc_weights",
    "mpc_bounds",
    "lqr_terminal_weight",
    "OUTPUT_CONSTRAINT_KINDS",
    "TERMINAL_WEIGHTS",
    "describe_weight",
]

#: How output bounds are imposed: with slack variables, or as hard rows.
OUTPUT_CONSTRAINT_KINDS = ("soft", "hard")


@dataclass(frozen=True)
class MPCWeights:
    """The weights of the MPC cost as symmetric PSD matrices.

    ``Q`` (ny, ny) on the output error, ``R`` (nu, nu) on the input and
    ``R_delta`` (nu, nu) on the input rate ``u(k+i) - u(k+i-1)``.
    """

    Q: np.ndarray
    R: np.ndarray
    R_delta: np.ndarray
    Q_N: np.ndarray | None = None
    P_N: np.ndarray | None = None
    terminal: str = "Q"

    @property
    def terminal_output_weight(self) -> np.ndarray:
        """The weight on the output error at the last predicted step: ``Q_N``, ``Q``, or zero when
        the state weight ``P_N`` (``terminal_weight="lqr"``) replaces it."""
        if self.P_N is not None:
            return np.zeros_like(self.Q)
        return self.Q if self.Q_N is None else self.Q_N

    def describe(self) -> dict[str, Any]:
        """The weights as plain data (lists), for records, CLI output and result files."""
        out: dict[str, Any] = {"Q": self.Q.tolist(), "R": self.R.tolist(), "R_delta": self.R_delta.tolist()}
        out["terminal_weight"] = self.terminal
        if self.Q_N is not None:
            out["Q_N"] = self.Q_N.tolist()
        if self.P_N is not None:
            out["P_N"] = self.P_N.tolist()
        return out


#: The names ``terminal_weight`` accepts besides a matrix.
TERMINAL_WEIGHTS = ("lqr",)


def lqr_terminal_weight(plant: Plant, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The stabilising solution ``P`` of the DARE ``P = A'PA - A'PB (R + B'PB)^-1 B'PA + C'QC``.

    ``x' P x`` is the cost-to-go of the unconstrained infinite-horizon LQR
    from ``x`` (output weight ``Q``, input weight ``R``): the terminal cost
    that makes an unconstrained MPC with ``R_delta = 0`` equal that LQR at
    any horizon. Computed with :func:`scipy.linalg.solve_discrete_are`.

    Raises
    ------
    InvalidParameterError
        No stabilising solution: ``R`` singular, ``(A, B)`` not stabilisable or
        ``(A, Q^1/2 C)`` with unobservable modes on the unit circle.
    """
    from scipy.linalg import solve_discrete_are

    A, B, C = plant.A, plant.B, plant.C
    try:
        P = solve_discrete_are(A, B, C.T @ Q @ C, R)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise InvalidParameterError(
            f"terminal_weight='lqr': the Riccati equation (A, B, C'QC, R) has no stabilising solution ({exc}). "
            "It needs R > 0, (A, B) stabilisable and no unobservable mode of (A, Q^1/2 C) on the unit circle; "
            "pass a terminal weight matrix instead."
        ) from None
    if not np.isfinite(P).all():
        raise InvalidParameterError("terminal_weight='lqr': the Riccati solution is not finite; pass a matrix.")
    P = 0.5 * (P + P.T)
    P.setflags(write=False)
    return P


def mpc_weights(plant: Plant, Q=None, R=None, R_delta=None, terminal_weight=None) -> MPCWeights:
    """Validate the weights. Defaults as in MATLAB's MPC toolbox: ``Q = I``, ``R = 0``, ``R_delta = 0.1 I``.

    Each weight may be a scalar ``w`` (meaning ``w I``), a vector (the
    diagonal) or a symmetric PSD matrix. Bad values raise the classes of
    :func:`~perfect_control._validation.as_weight`.

    ``terminal_weight``: ``None`` (``Q`` at the last step too, the default), a
    weight on the output error that replaces ``Q`` at the last predicted step
    (as MATLAB's terminal weight, or ``QN`` of OSQP's MPC example when ``C = I``),
    or ``"lqr"``: the state weight ``P`` of :func:`lqr_terminal_weight` on
    ``x(k+d+N-1) - x_s`` replaces the output term of the last step (``x_s``
    the steady state of the last previewed reference, see
    :func:`~perfect_control.mpc.terminal.steady_state_map`).
    """
    Qm = as_weight(Q, "Q", plant.ny, 1.0)
    Rm = as_weight(R, "R", plant.nu, 0.0)
    Rd = as_weight(R_delta, "R_delta", plant.nu, 0.1)
    if terminal_weight is None:
        return MPCWeights(Q=Qm, R=Rm, R_delta=Rd)
    if isinstance(terminal_weight, str):
        if terminal_weight != "lqr":
            raise InvalidParameterError(
                f"terminal_weight must be None, a weight on the outputs or one of {TERMINAL_WEIGHTS}, "
                f"got {terminal_weight!r}."
            )
        return MPCWeights(Q=Qm, R=Rm, R_delta=Rd, P_N=lqr_terminal_weight(plant, Qm, Rm), terminal="lqr")
    QN = as_weight(terminal_weight, "terminal_weight", plant.ny, 1.0)
    return MPCWeights(Q=Qm, R=Rm, R_delta=Rd, Q_N=QN, terminal="matrix")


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
    terminal_y_min, terminal_y_max: (ny,) or None
        Bounds on the last predicted output ``y(k+d+N-1)`` only, on top of
        ``y_min``, ``y_max`` (the tighter side holds there), imposed as the
        other output bounds are (``output_constraints``). ``None``: none.
    """

    u_min: np.ndarray
    u_max: np.ndarray
    du_min: np.ndarray
    du_max: np.ndarray
    y_min: np.ndarray
    y_max: np.ndarray
    output_constraints: str
    soft_weight: float
    terminal_y_min: np.ndarray | None = None
    terminal_y_max: np.ndarray | None = None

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
        """Indices of outputs with a finite bound on either side, at some step (terminal bounds included)."""
        finite = np.isfinite(self.y_min) | np.isfinite(self.y_max)
        for side in (self.terminal_y_min, self.terminal_y_max):
            finite = finite if side is None else finite | np.isfinite(side)
        return np.flatnonzero(finite)

    def describe(self) -> dict[str, Any]:
        """The bounds as plain data (lists, ``None`` for an absent side), for records and result files."""

        def side(v: np.ndarray) -> list:
            return [None if not np.isfinite(e) else float(e) for e in v]

        out: dict[str, Any] = {
            k: side(getattr(self, k)) for k in ("u_min", "u_max", "du_min", "du_max", "y_min", "y_max")
        }
        for k in ("terminal_y_min", "terminal_y_max"):
            out[k] = None if getattr(self, k) is None else side(getattr(self, k))
        return {**out, "output_constraints": self.output_constraints, "soft_weight": self.soft_weight}

    def output_bound_arrays(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """``(lo, hi)``, each (N, ny): the bounds on ``y(k+d+i)``, the terminal ones intersected at the last row."""
        lo, hi = np.tile(self.y_min, (horizon, 1)), np.tile(self.y_max, (horizon, 1))
        if self.terminal_y_min is not None:
            lo[-1] = np.maximum(lo[-1], self.terminal_y_min)
        if self.terminal_y_max is not None:
            hi[-1] = np.minimum(hi[-1], self.terminal_y_max)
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
    terminal_y_min=None,
    terminal_y_max=None,
) -> MPCBounds:
    """Validate the bounds: scalars or vectors, ``None`` or ``∓inf`` for an absent side.

    ``min > max``, wrong lengths, NaN, or an infinity on the wrong side raise
    the classes of :func:`~perfect_control._validation.as_bounds` at once,
    not at the first solve. ``terminal_y_min``, ``terminal_y_max`` bound the
    last predicted output only (see :class:`MPCBounds`); with ``y_min``,
    ``y_max`` they must leave a non-empty interval there.
    """
    if output_constraints not in OUTPUT_CONSTRAINT_KINDS:
        raise InvalidParameterError(
            f"output_constraints must be one of {OUTPUT_CONSTRAINT_KINDS}, got {output_constraints!r}."
        )
    inputs, outputs = ("input", "nu"), ("output", "ny")
    u_lo, u_hi = as_bounds(u_min, u_max, ("u_min", "u_max"), plant.nu, per=inputs)
    du_lo, du_hi = as_bounds(du_min, du_max, ("du_min", "du_max"), plant.nu, per=inputs)
    y_lo, y_hi = as_bounds(y_min, y_max, ("y_min", "y_max"), plant.ny, per=outputs)
    t_lo = t_hi = None
    if terminal_y_min is not None or terminal_y_max is not None:
        names = ("terminal_y_min", "terminal_y_max")
        t_lo, t_hi = as_bounds(terminal_y_min, terminal_y_max, names, plant.ny, per=outputs)
        empty = np.flatnonzero(np.maximum(y_lo, t_lo) > np.minimum(y_hi, t_hi))
        if empty.size:
            raise InvalidParameterError(
                f"the terminal output bounds and y_min, y_max leave no value for output {int(empty[0])} at the "
                "last predicted step: the tighter lower side exceeds the tighter upper one."
            )
    return MPCBounds(
        u_min=u_lo,
        u_max=u_hi,
        du_min=du_lo,
        du_max=du_hi,
        y_min=y_lo,
        y_max=y_hi,
        output_constraints=output_constraints,
        soft_weight=_soft_weight(soft_weight),
        terminal_y_min=t_lo,
        terminal_y_max=t_hi,
    )


def describe_weight(W: np.ndarray) -> str:
    """``"0.1 I"``, ``"diag[1, 2]"`` or ``"matrix (n x n)"``: a weight in a few characters."""
    d = np.diag(W)
    if np.count_nonzero(W - np.diag(d)) == 0:
        if np.all(d == d[0]):
            return "0" if d[0] == 0 else f"{d[0]:g} I"
        return "diag[" + ", ".join(f"{v:g}" for v in d) + "]"
    return f"matrix ({W.shape[0]}x{W.shape[1]})"
