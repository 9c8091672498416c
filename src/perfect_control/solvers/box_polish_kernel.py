"""The per-step pass of :class:`~perfect_control.solvers.box_least_squares.BoxLeastSquaresSolver`, compiled (numba).

:func:`polish` computes, for one active set, the KKT point and every figure
the certificate judges it by, in one compiled call instead of some twenty
numpy operations (each a few hundred nanoseconds of dispatch on vectors of a
few entries):

.. math::  u_1 = D_f z + b, \\quad g_1 = P u_1 + q, \\quad u^\\circ = u_1 - Z g_1, \\quad
           g^\\circ = P u^\\circ + q,

``Z = P_ff^+`` in the rows and columns of the free set (zero elsewhere), ``b``
the active sides; then ``y° = -g°`` on the active variables (``0`` on the free
ones), ``s = g°`` on the free ones, and the figures: the largest violation of
the box ``max_i max(u°_i - hi_i, lo_i - u°_i, 0)``, ``||u°||_inf``, the
largest ``g°_i side_i`` (a multiplier pointing away from its side when
positive), ``||y°||_inf``, ``||s||_2^2``, ``||u°||_2^2``, ``||s||_inf`` and
the objective ``1/2 u°'(g° + q)``; and the certificate's bound
``(||s||_2 + floor_u ||u°||_2 + floor_q) / denom`` (the caller's rounding
floor ``sqrt(|f|) gamma (||P||_inf ||u°||_2 + ||q||_2)`` split into its two
terms). ``u°`` and ``y°`` are written into arrays the caller gives (a new
array returned by a compiled function costs more than the pass). The products are plain loops in the same
order as a matrix-vector product (no fast-math reassociation), so the rounding
analysis of the certificate applies as written. A NaN or inf anywhere makes
the violation NaN, which every test refuses. The decisions are the caller's.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["polish"]


@njit(cache=True, nogil=True)
def _product(M, x, shift, out):  # pragma: no cover (compiled)
    """``out = M x + shift``."""
    for i in range(out.size):
        acc = 0.0
        for j in range(x.size):
            acc += M[i, j] * x[j]
        out[i] = acc + shift[i]


@njit(cache=True, nogil=True)
def polish(
    z, q, H, Z, b, side, negative_active, free_mask, hi, lo, point, y, floor_u, floor_q, denom
):  # pragma: no cover (compiled)
    """``(violation, ||u°||_inf, max g° side, ||y°||_inf, ||s||^2, ||u°||^2, ||s||_inf, objective, bound)``, with
    ``u°`` and ``y°`` written into ``point`` and ``y``; ``bound = (||s||_2 + floor_u ||u°||_2 + floor_q) / denom``."""
    n = z.size
    for i in range(n):
        point[i] = z[i] * free_mask[i] + b[i]
    g = np.empty(n)
    _product(H, point, q, g)  # the gradient H u + q
    correction = np.empty(n)
    _product(Z, g, np.zeros(n), correction)
    for i in range(n):
        point[i] -= correction[i]
    _product(H, point, q, g)
    violation, point_inf, worst, y_inf, ss, uu, s_inf, objective = 0.0, 0.0, -math.inf, 0.0, 0.0, 0.0, 0.0, 0.0
    finite = True
    for i in range(n):
        p, gi = point[i], g[i]
        if not (abs(p) < math.inf and abs(gi) < math.inf):
            finite = False
        v = max(p - hi[i], lo[i] - p)
        if v > violation:
            violation = v
        if abs(p) > point_inf:
            point_inf = abs(p)
        w = gi * side[i]
        if w > worst:
            worst = w
        yi = gi * negative_active[i]
        y[i] = yi
        if abs(yi) > y_inf:
            y_inf = abs(yi)
        s = gi * free_mask[i]
        ss += s * s
        if abs(s) > s_inf:
            s_inf = abs(s)
        uu += p * p
        objective += p * (gi + q[i])
    if not finite:
        violation = math.nan
    bound = (math.sqrt(ss) + floor_u * math.sqrt(uu) + floor_q) / denom
    return violation, point_inf, worst, y_inf, ss, uu, s_inf, 0.5 * objective, bound
