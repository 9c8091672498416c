"""The step of an MPC whose QP changes only in its linear term: :class:`LinearTermStep`.

With input bounds (and no rate or output bound, no input target, no
prioritised soft stage) the condensed MPC's constraints do not depend on the
state: per step only

.. math::  q(\\theta) = q_0 + Q_\\theta\\, \\theta, \\qquad
           \\theta = [x;\\ \\mathrm{vec}(u_{past});\\ \\mathrm{vec}(Y_{ref});\\ u(k-1)],

changes. :meth:`~perfect_control.mpc.controller.MPC.control` then runs this
short path: the exact-shape arguments read by
:meth:`~perfect_control.mpc.step_data.FastTheta.parts`, ``theta`` and
``q`` stacked in one compiled pass (:func:`~perfect_control.mpc.step_kernel.theta_and_q`,
for maps up to :data:`COMPILED_MAX` entries; numpy's product above), and the
solver's :meth:`~perfect_control.solvers.contract.QPSolver.solve_linear_term`,
which checks the answer from the returned point as every solve does
(:class:`~perfect_control.solvers.checker.AnswerChecker`). The
:class:`~perfect_control.mpc.plan.MPCPlan` of the step is built only when
``last_plan`` is read. Anything else (other argument types, NaN, a
``u_prev``, ``u_ref`` or ``k``) goes through :meth:`~perfect_control.mpc.controller.MPC.plan`,
which computes the same ``q`` up to rounding (the tests compare the two
paths' inputs and records).
"""

from __future__ import annotations

import math

import numpy as np

from ..qp.parametric import ParametricQP
from ..solvers.contract import QPSolver
from .step_data import FastTheta

__all__ = ["COMPILED_MAX", "LinearTermStep"]

#: Up to this many entries of ``Q_theta`` the short step stacks ``theta`` and ``q`` in one compiled pass;
#: above, numpy's BLAS products (one per non-zero block of columns used) are faster.
COMPILED_MAX = 200_000

_isfinite = math.isfinite
_sqrt = math.sqrt
_concatenate = np.concatenate
_empty = np.empty


class LinearTermStep:
    """``(solution, theta, preview or None)`` of one step whose QP changes only in ``q``, or ``None``
    (:meth:`plan_data` gives the plan's data from it).

    Built by :meth:`of` when the parametric QP's ``l`` and ``u`` never change.
    """

    __slots__ = ("_theta", "_q_map", "_q0", "_width", "_solver", "_kernel", "_blocks", "_use_prev")

    def __init__(self, fast_theta: FastTheta, parametric: ParametricQP, solver: QPSolver) -> None:
        self._theta = fast_theta
        self._q_map = np.ascontiguousarray(parametric.q_map)
        self._q0 = np.array(parametric.problem.q, dtype=np.float64)
        self._width = self._q_map.shape[1]
        _, sh, sr, sp = fast_theta.slices
        # the blocks of Q_theta by the parts of theta: [x; history] always, the reference when one is given,
        # u(k-1) only when its block is not zero (it is with R_delta = 0)
        self._blocks = tuple(np.ascontiguousarray(self._q_map[:, s]) for s in (slice(0, sh.stop), sr, sp))
        self._use_prev = bool(np.any(self._blocks[2]))
        self._solver = solver  # (its method looked up per call: a restored copy's first solve says so)
        self._kernel = None
        if self._q_map.size <= COMPILED_MAX:
            from .step_kernel import theta_and_q  # numba: imported at the first controller that uses it

            self._kernel = theta_and_q

    @classmethod
    def of(cls, fast_theta: FastTheta, parametric: ParametricQP, solver: QPSolver) -> LinearTermStep | None:
        """The short path of a parametric QP in which only ``q`` depends on ``theta`` (else ``None``)."""
        if parametric.changing != (True, False, False):
            return None
        return cls(fast_theta, parametric, solver)

    def __call__(self, x, u_past, y_ref, u_last: np.ndarray):
        parts = self._theta.parts(x, u_past, y_ref, u_last)
        if parts is None:
            return None
        x, history, ref, prev, r = parts
        use_ref = r is not self._theta.zero_preview  # (a zero reference's columns add nothing)
        if self._kernel is not None:
            buffer = _empty(self._width + self._q0.size)  # one allocation: theta, then q (views)
            theta, q = buffer[: self._width], buffer[self._width :]
            ss, qq = self._kernel(x, history, ref, prev, self._q_map, self._q0, theta, q, use_ref, self._use_prev)
            q_norm = _sqrt(qq)
        else:
            theta = _concatenate((x, history, ref, prev))
            ss = theta.dot(theta)
            state, reference, previous = self._blocks
            q = state.dot(theta[: state.shape[1]])
            q += self._q0
            if use_ref:
                q += reference.dot(ref)
            if self._use_prev:
                q += previous.dot(prev)
            q_norm = None
        if not _isfinite(ss):  # NaN/inf (or entries beyond 1e154): the full checks name it
            return None
        return self._solver.solve_linear_term(q, q_norm), theta, r

    def plan_data(self, solution, theta: np.ndarray, r) -> tuple:
        """``(solution, theta, y_ref preview, u(k-1))`` of a step's result, the views taken now (of the step's
        own ``theta``)."""
        return solution, theta, (self._theta.preview(theta) if r is None else r), theta[-self._theta.nu :]
