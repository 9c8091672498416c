"""The result of one MPC solve: :class:`MPCPlan` (planned inputs, predicted outputs, cost, records)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from ..solvers.contract import SolveRecord
from .problem import MPCQP, MPCBounds, MPCWeights

__all__ = ["MPCPlan"]


@dataclass(frozen=True, eq=False)
class MPCPlan:
    """One MPC solve: the planned inputs, the predicted outputs and the solver's record.

    Attributes
    ----------
    u: (N, nu)
        Planned inputs ``u(k), ..., u(k+N-1)``, time-major; ``u[0]`` is applied.
    record:
        The solver's :class:`~perfect_control.solvers.contract.SolveRecord` of the solve that gave ``u``.
    y_ref: (N, ny)
        The reference preview ``y_ref(k+d), ..., y_ref(k+d+N-1)`` used.
    u_prev: (nu,)
        The last issued input ``u(k-1)`` the rate terms were measured from.
    formulation:
        ``"condensed"`` or ``"sparse"``.
    violation_record:
        With prioritised soft output bounds, the record of the first stage
        (least violation); ``None`` otherwise.
    u_target: (N, nu) or None
        The input target ``u_ref`` of the cost ``||u - u_ref||^2_R`` (given, or
        the steady-state target), ``None`` without one.
    settings:
        The controller's :meth:`MPC.settings` (horizon, weights, bounds, ...): one dict shared by the
        controller's plans, computed once (read it, do not modify it).

    The predicted outputs :attr:`y`, the :attr:`cost` and the
    :attr:`output_violation` are computed on first access.
    """

    u: np.ndarray
    record: SolveRecord
    y_ref: np.ndarray
    u_prev: np.ndarray
    formulation: str
    violation_record: SolveRecord | None
    _qp: MPCQP = field(repr=False, compare=False)
    _theta: np.ndarray = field(repr=False, compare=False)
    _z: np.ndarray = field(repr=False, compare=False)
    _weights: MPCWeights = field(repr=False, compare=False)
    _bounds: MPCBounds = field(repr=False, compare=False)
    u_target: np.ndarray | None = None
    settings: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def _of(cls, **fields_: Any) -> MPCPlan:
        """A plan from all its fields, without the frozen dataclass's ``object.__setattr__`` per field (the
        per-step path of :meth:`~perfect_control.mpc.controller.MPC.plan`; the same object as ``MPCPlan(...)``)."""
        plan = object.__new__(cls)
        plan.__dict__.update(fields_)
        return plan

    @property
    def horizon(self) -> int:
        """N."""
        return self.u.shape[0]

    @cached_property
    def y(self) -> np.ndarray:
        """Predicted outputs ``y(k+d), ..., y(k+d+N-1)``, shape (N, ny)."""
        return self._qp.outputs(self._theta, self._z)

    @cached_property
    def violation(self) -> np.ndarray:
        """Predicted violation of the output bounds, ``max(0, y - y_max, y_min - y)``, shape (N, ny).

        Non-zero only where a soft bound had to give way (hard bounds are met
        to solver tolerance or the solve raised :class:`InfeasibleError`).
        """
        lo, hi = self._bounds.output_bound_arrays(self.horizon)
        return np.maximum(0.0, np.maximum(self.y - hi, lo - self.y))

    @property
    def output_violation(self) -> float:
        """The largest predicted output-bound violation of this plan (0 when none)."""
        return float(self.violation.max(initial=0.0))

    @cached_property
    def cost(self) -> float:
        """The MPC objective ``J`` at the plan, with the penalty ``rho (s + s^2)`` of soft bounds for a
        finite ``soft_weight`` (prioritised soft bounds have no penalty term: see :attr:`violation`)."""
        w = self._weights
        e = self.y - self.y_ref
        du = np.diff(np.vstack([self.u_prev, self.u]), axis=0)
        J = np.einsum("ij,jk,ik->", e[:-1], w.Q, e[:-1]) + float(e[-1] @ w.terminal_output_weight @ e[-1])
        du_ref = self.u if self.u_target is None else self.u - self.u_target
        J += np.einsum("ij,jk,ik->", du_ref, w.R, du_ref)
        J += np.einsum("ij,jk,ik->", du, w.R_delta, du)
        dev = self._qp.terminal_deviation(self._theta, self._z)
        if dev is not None:
            J += float(dev @ w.P_N @ dev)
        if self._bounds.output_constraints == "soft" and np.isfinite(self._bounds.soft_weight):
            s = self.violation[:, self._bounds.bounded_outputs]
            J += self._bounds.soft_weight * float(np.sum(s + s * s))
        return float(J)
