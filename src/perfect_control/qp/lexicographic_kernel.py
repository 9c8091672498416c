"""The per-step pass of :class:`~perfect_control.qp.lexicographic.SecondStageOnActiveSet`, compiled (numba).

:func:`second_stage` solves stage 2 of the bounded minimum-norm pair,

.. math::  \\min_u \\tfrac12 \\|u\\|^2 \\quad \\text{s.t.} \\quad lo \\le u \\le hi, \\quad G u = c, \\qquad c = G u^*,

by a primal-dual active-set iteration from a given active set (``G`` of full
row rank ``r``; ``u*`` a minimiser of stage 1, ``g = -dual`` its gradient). On an
active set (the variables ``a`` at their sides ``b_a``, the others ``f``
free; a variable with ``lo_i = hi_i`` always active), with
``c_f = c - G_a b_a``:

- ``|f| >= r`` and ``G_f`` of full row rank: ``u_f = G_f^T lam`` with
  ``(G_f G_f^T) lam = c_f``, the multiplier ``y_G = -lam`` (unique);
- ``|f| <= r`` and ``G_f`` of full column rank: ``u_f`` the solution of
  ``G_f u_f = c_f`` by ``(G_f^T G_f) u_f = G_f^T c_f`` (the feasible set is
  one point when ``c_f`` is in the range of ``G_f``), and
  ``y_G = y_0 + t w``: ``y_0 = -G_f (G_f^T G_f)^{-1} u_f`` the smallest
  solution of ``G_f^T y = -u_f``, ``w = (G G^T)^{-1} G g`` (``G^T w = g``
  and ``G_f^T w = g_f``, which is 0 when ``f`` holds no variable that stage
  1 keeps at a side with a non-zero gradient; otherwise ``t = 0``), ``t >= 0``
  the smallest that turns every active multiplier with
  ``-s_i (G^T w)_i > sqrt(eps) ||G^T w||_inf`` towards its side (stage 1's
  strictly active variables, ``s`` the sides: ``+1`` upper, ``-1`` lower);
- otherwise the iteration stops (code 2);

and ``y_box,a = -(b_a + G_a^T y_G)``, ``y_box,f = 0`` (OSQP's sign
convention for the rows ``[I; G]`` of stage 2, ``u + A^T y = 0``). The
``k x k`` systems are solved by Cholesky; a pivot at or below
:data:`PIVOT_FLOOR` times the largest diagonal entry counts as rank
deficient. The next active set: the free variables outside the box by more
than ``primal_tolerance * max(1, ||u||_inf)`` join it at the side they cross,
the active ones whose multiplier points away from its side by more than
``dual_tolerance * max(1, ||y_box||_inf)`` leave it (by less, the multiplier
is set to 0: rounding at the ``t`` that zeroes it; the row's weight moves
into the stationarity residual, which the certificate measures). The iteration stops when
neither happens (code 0), after ``passes`` active sets (code 1), at a rank
deficient free set or a NaN (code 2), or when ``G u = c`` is missed by more
than ``primal_tolerance * max(1, ||c||_inf)`` (code 3: ``c_f`` not in the
range of ``G_f``, too many variables active). The loops run in the order of a
matrix-vector product (no fast-math reassociation). Nothing is accepted
here: the caller hands the pair to stage 2's solver, which certifies it
from the point.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["PIVOT_FLOOR", "second_stage"]

#: A Cholesky pivot at or below this times the largest diagonal entry counts as rank deficient.
PIVOT_FLOOR = 1e-10
_ROOT_EPS = math.sqrt(np.finfo(np.float64).eps)


@njit(cache=True, nogil=True)
def _cholesky(S, k):  # pragma: no cover (compiled)
    """``S[:k, :k] = L L'`` in place (the lower triangle); ``False`` at a pivot at or below the floor or NaN."""
    top = 0.0
    for i in range(k):
        top = max(top, S[i, i])
    for j in range(k):
        d = S[j, j]
        for m in range(j):
            d -= S[j, m] * S[j, m]
        if not d > PIVOT_FLOOR * top:
            return False
        d = math.sqrt(d)
        S[j, j] = d
        for i in range(j + 1, k):
            acc = S[i, j]
            for m in range(j):
                acc -= S[i, m] * S[j, m]
            S[i, j] = acc / d
    return True


@njit(cache=True, nogil=True)
def _solve(L, k, x):  # pragma: no cover (compiled)
    """``x[:k] = (L L')^{-1} x[:k]`` in place."""
    for i in range(k):
        acc = x[i]
        for m in range(i):
            acc -= L[i, m] * x[m]
        x[i] = acc / L[i, i]
    for i in range(k - 1, -1, -1):
        acc = x[i]
        for m in range(i + 1, k):
            acc -= L[m, i] * x[m]
        x[i] = acc / L[i, i]


@njit(cache=True, nogil=True)
def second_stage(z1, dual, GK, box, signs, tolerances, passes, u, y, c):  # pragma: no cover (compiled)
    """``(code, visited)`` of the module docstring (``visited``: the active sets tried), with ``u``, ``y``
    (length ``nu + r``) and ``c`` written into the arrays given; at code 0, ``u`` is moved onto the box (by at
    most the primal tolerance the iteration accepted).

    ``z1``: stage 1's point (``u* = clip(z1, lo, hi)``, the parameter of stage 2); ``dual``: its
    multipliers of the box (``g = -dual``); ``GK = [G; K]`` with ``K = (G G')^{-1} G``; ``box = [lo; hi]``;
    ``signs``: the starting active set (``1`` at ``hi``, ``-1`` at ``lo``, ``0`` free), not modified;
    ``tolerances = [primal_tolerance, dual_tolerance]``.
    """
    r, n = GK.shape[0] // 2, GK.shape[1]
    G, K, lo, hi = GK[:r], GK[r:], box[0], box[1]
    primal_tolerance, dual_tolerance = tolerances[0], tolerances[1]
    u_star = np.minimum(np.maximum(z1, lo), hi)
    s = signs.copy()
    for i in range(n):
        if lo[i] == hi[i]:
            s[i] = 1.0
    w = np.empty(r)
    c_inf = 0.0
    for k in range(r):
        acc, acc_w = 0.0, 0.0
        for j in range(n):
            acc += G[k, j] * u_star[j]
            acc_w -= K[k, j] * dual[j]
        c[k] = acc
        w[k] = acc_w
        c_inf = max(c_inf, abs(acc))
    h = np.empty(n)  # G' w = g
    h_inf = 0.0
    for j in range(n):
        acc = 0.0
        for k in range(r):
            acc += G[k, j] * w[k]
        h[j] = acc
        h_inf = max(h_inf, abs(acc))
    y[:] = 0.0
    S = np.empty((max(r, n), max(r, n)))
    x = np.empty(max(r, n))
    cf = np.empty(r)
    free = np.empty(n, dtype=np.int64)
    for visited in range(1, passes + 1):
        nf = 0
        for j in range(n):
            if s[j] == 0.0:
                u[j] = 0.0
                free[nf] = j
                nf += 1
            else:
                u[j] = hi[j] if s[j] > 0.0 else lo[j]
        for k in range(r):  # c_f = c - G_a b_a (u is 0 on the free set here)
            acc = c[k]
            for j in range(n):
                acc -= G[k, j] * u[j]
            cf[k] = acc
        several = nf < r  # the multiplier is not unique: y_0 + t w
        if nf >= r:  # (G_f G_f') lam = c_f, u_f = G_f' lam, y_G = -lam
            for k in range(r):
                for m in range(k + 1):
                    acc = 0.0
                    for jj in range(nf):
                        j = free[jj]
                        acc += G[k, j] * G[m, j]
                    S[k, m] = acc
            if _cholesky(S, r):
                for k in range(r):
                    x[k] = cf[k]
                _solve(S, r, x)
                for jj in range(nf):
                    j = free[jj]
                    acc = 0.0
                    for k in range(r):
                        acc += G[k, j] * x[k]
                    u[j] = acc
                for k in range(r):
                    y[n + k] = -x[k]
            else:
                return 2, visited
        if several:  # (G_f' G_f) u_f = G_f' c_f, y_0 = -G_f (G_f' G_f)^{-1} u_f
            for a in range(nf):
                for b in range(a + 1):
                    acc = 0.0
                    for k in range(r):
                        acc += G[k, free[a]] * G[k, free[b]]
                    S[a, b] = acc
            if not _cholesky(S, nf):
                return 2, visited
            for a in range(nf):
                acc = 0.0
                for k in range(r):
                    acc += G[k, free[a]] * cf[k]
                x[a] = acc
            _solve(S, nf, x)
            for a in range(nf):
                u[free[a]] = x[a]
            _solve(S, nf, x)  # (G_f' G_f)^{-2} G_f' c_f = (G_f' G_f)^{-1} u_f
            for k in range(r):
                acc = 0.0
                for a in range(nf):
                    acc -= G[k, free[a]] * x[a]
                y[n + k] = acc
        # y_box,a = -(b_a + G_a' y_G); with several multipliers, t moves y_G along w first
        t = 0.0
        floor = _ROOT_EPS * h_inf
        if several:
            for jj in range(nf):  # w must move no stationarity row of a free variable: g_f = 0
                if abs(h[free[jj]]) > floor:
                    several = False
        if several:
            for j in range(n):
                if s[j] != 0.0 and -s[j] * h[j] > floor:
                    acc = u[j]
                    for k in range(r):
                        acc += G[k, j] * y[n + k]
                    t = max(t, -acc / h[j])  # from it on, -s_j (acc + t h_j) >= 0
            for k in range(r):
                y[n + k] += t * w[k]
        u_inf, y_inf = 0.0, 0.0
        for j in range(n):
            if s[j] != 0.0:
                acc = u[j]
                for k in range(r):
                    acc += G[k, j] * y[n + k]
                y[j] = -acc
            else:
                y[j] = 0.0
            if not (abs(u[j]) < math.inf and abs(y[j]) < math.inf):
                return 2, visited
            u_inf = max(u_inf, abs(u[j]))
            y_inf = max(y_inf, abs(y[j]))
        miss = 0.0  # G u = c
        for k in range(r):
            acc = -c[k]
            for j in range(n):
                acc += G[k, j] * u[j]
            miss = max(miss, abs(acc))
        if not miss <= primal_tolerance * max(1.0, c_inf):
            return 3, visited
        slack = primal_tolerance * max(1.0, u_inf)
        ytol = dual_tolerance * max(1.0, y_inf)
        changed = False
        for j in range(n):
            if s[j] == 0.0:
                if u[j] - hi[j] > slack:
                    s[j] = 1.0
                    changed = True
                elif lo[j] - u[j] > slack:
                    s[j] = -1.0
                    changed = True
            elif lo[j] != hi[j] and -y[j] * s[j] > 0.0:  # pointing away from its side
                if -y[j] * s[j] > ytol:
                    s[j] = 0.0
                    changed = True
                else:  # by the rounding of the multipliers (at t, one of them is 0): 0
                    y[j] = 0.0
        if not changed:
            for j in range(n):  # onto the box: the violation accepted above is removed
                u[j] = min(max(u[j], lo[j]), hi[j])
            return 0, visited
    return 1, passes
