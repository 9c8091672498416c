"""The short step's data as one compiled pass (numba): ``theta``, ``q(theta)`` and two norms at once.

.. math::  \\theta = [x;\\ \\mathrm{vec}(u_{past});\\ \\mathrm{vec}(Y_{ref});\\ u(k-1)], \\qquad
           q = q_0 + Q_\\theta\\, \\theta,

with ``theta . theta`` returned for the finiteness test (NaN and inf
propagate through it) and ``q . q`` for the certificate's rounding floor.
Used by :class:`~perfect_control.mpc.lean_step.LinearTermStep` (imported
there at the first controller that uses it: numba's import is slow).
"""

from __future__ import annotations

from numba import njit

__all__ = ["theta_and_q"]


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def theta_and_q(x, history, reference, previous, q_map, q0, theta, q, use_ref, use_prev):  # pragma: no cover
    """``theta = [x; history; reference; previous]`` and ``q = q0 + q_map theta`` written into ``theta`` and
    ``q``; returns ``(theta . theta, q . q)``. The columns of the reference (``use_ref`` false: a zero
    reference) and of the previous input (``use_prev`` false: their block of ``q_map`` is zero) are skipped."""
    n, h, r = x.size, history.size, reference.size
    theta[:n] = x
    theta[n : n + h] = history
    theta[n + h : n + h + r] = reference
    theta[n + h + r :] = previous
    ss = 0.0
    for j in range(theta.size):
        ss += theta[j] * theta[j]
    qq = 0.0
    a, b = n + h, n + h + r
    for i in range(q0.size):
        s = q0[i]
        for j in range(a):
            s += q_map[i, j] * theta[j]
        if use_ref:
            for j in range(a, b):
                s += q_map[i, j] * theta[j]
        if use_prev:
            for j in range(b, theta.size):
                s += q_map[i, j] * theta[j]
        q[i] = s
        qq += s * s
    return ss, qq
