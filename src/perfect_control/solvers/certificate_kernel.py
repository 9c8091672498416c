"""The per-step certificate of a dense QP answer as one compiled pass (numba): :func:`certify`.

This is the arithmetic of
:meth:`~perfect_control.solvers.checker.AnswerChecker.quick_accept` written as loops over the CSR
forms of ``P`` and ``A`` and compiled once by numba, so that a
step pays one call instead of some twenty numpy operations (each a few
hundred nanoseconds of dispatch on the small vectors of a condensed MPC).
The answer ``(z, y)`` of ``min 1/2 z'Pz + q'z  s.t.  l <= Az <= u`` (OSQP's
sign convention ``Pz + q + A'y = 0``) is judged from the point alone:

1. Optionally, the first ``n_box`` variables are moved onto the bounds of
   the first ``n_box`` rows (rows ``i < n_box`` are ``l_i <= z_i <= u_i``,
   the layout of a condensed MPC with input bounds): an active-set solver
   meets an active bound only to the rounding of its own transformation.
   The move is no larger than the violation, and everything below is
   computed at the moved point, which is the point returned.
2. Feasibility: ``v_i = max((Az)_i - u_i, l_i - (Az)_i)`` against the floor
   ``phi = c_v ||z||_2`` (:func:`~perfect_control.solvers.checks.violation_floor`
   with ``c_v`` the checker's factor): accepted when every ``v_i <= phi``, or
   else when ``sum max(v_i, 0)^2 <= m phi^2`` (rounding spread over rows).
   With every row an equality the signed residual ``(Az - l)`` is tested the
   second way.
3. Stationarity: ``r = Pz + q + A'y`` and the first-order error
   ``(||r||_2 + sqrt(n) delta) / mu`` with the residual floor
   ``delta = gamma (||P|| ||z|| + ||q|| + ||A'|| ||y||)``; when that floor
   is too pessimistic, the one from the computed terms,
   ``gamma (||Pz|| + ||q|| + ||A'y||)`` (the floor of the full check,
   :func:`~perfect_control.solvers.checks.stationarity_error`), then the
   elementwise one ``gamma (|| |P||z| + |A'||y| ||_2 + ||q||)`` (one more pass, paid only when its lower
   bound ``gamma max(||Pz||, ||A'y||)`` leaves room to accept).
4. Complementarity: bounded by the largest gap ``g_i`` of a row whose
   multiplier points at a side (``y_i > 0``: ``u_i - (Az)_i``; ``y_i < 0``:
   ``(Az)_i - l_i``), exact for an active-set answer.
5. Accepted when the total is at most ``dual_tolerance * max(1, ||z||_inf)``.

Anything NaN or infinite refuses (every test is written as
``not (a <= b)``). The result is a code and the figures of the record; code
:data:`NEEDS_COMPLEMENTARITY` hands the answer back to the checker, which
computes the complementarity term itself
(:func:`~perfect_control.solvers.checks.complementarity_term`). The tests
compare every verdict and figure with the numpy implementation of the
checks, and with deliberately broken answers.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["ACCEPTED", "NEEDS_COMPLEMENTARITY", "REFUSED", "certify", "certify_packed", "pack"]

#: The answer is accepted; the figures are the record's.
ACCEPTED = 0
#: The answer is refused by the cheap bound (the full assessment decides).
REFUSED = 1
#: Feasible and stationary enough, but the gap bound of the complementarity term is too loose:
#: the checker adds the term itself to the returned estimate.
NEEDS_COMPLEMENTARITY = 2


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def certify(  # pragma: no cover - compiled
    z, y, P_dense, P_data, P_indices, P_indptr, Pz, A_data, A_indices, A_indptr, q, lo, hi, equalities, n_box,
    constants, mu, q_norm,
):  # fmt: skip
    """``(code, estimate, violation, stationarity, objective)`` of the answer ``(z, y)`` (see the module).

    ``P`` (the full symmetric matrix) dense in ``P_dense`` when the caller keeps it so (small problems: its
    loops vectorise), else of shape (0, 0); always in CSR form (``data, indices, indptr``), as ``A``; ``Pz``
    the product ``P z`` when the caller computed it (after any move onto the box: then ``n_box = 0``), else
    empty;
    ``lo``/``hi`` the clipped bounds (``l`` for both when ``equalities``);
    ``constants = [c_v, gamma, ||P||, ||A'||, sqrt(n), dual_tolerance]``; ``mu`` the curvature of ``P``
    (on the equality rows' kernel), ``q_norm = ||q||_2``.
    ``z`` is moved onto the box of its first ``n_box`` variables in place.
    """
    n = z.size
    m = y.size
    c_v, gamma, P_norm, At_norm, sqrt_n, dtol = (
        constants[0], constants[1], constants[2], constants[3], constants[4], constants[5],
    )  # fmt: skip
    for i in range(n_box):
        if z[i] > hi[i]:
            z[i] = hi[i]
        elif z[i] < lo[i]:
            z[i] = lo[i]
    zz = 0.0
    z_inf = 0.0
    for j in range(n):
        zz += z[j] * z[j]
        a = abs(z[j])
        if a > z_inf or a != a:
            z_inf = a
    z_norm = math.sqrt(zz)
    floor = c_v * z_norm
    # feasibility, the rows' values kept for the gaps
    Az = np.empty(m)
    high = -math.inf
    low = -math.inf
    sq = 0.0
    for i in range(m):
        s = 0.0
        for p in range(A_indptr[i], A_indptr[i + 1]):
            s += A_data[p] * z[A_indices[p]]
        Az[i] = s
        if equalities:
            e = s - lo[i]
            sq += e * e
            a = abs(e)
            if a > high or a != a:
                high = a
        else:
            above = s - hi[i]
            below = lo[i] - s
            if above > high or above != above:
                high = above
            if below > low or below != below:
                low = below
    if equalities:
        if not sq <= m * floor * floor:
            return REFUSED, math.nan, math.nan, math.nan, math.nan
        worst = high if m else 0.0
    else:
        worst = (high if high > low else low) if m else 0.0
        if m and not (high <= floor and low <= floor):
            worst = 0.0
            for i in range(m):
                e = Az[i] - hi[i]
                b = lo[i] - Az[i]
                if b > e or b != b:  # the larger, NaN kept from either side
                    e = b
                if e > 0.0 or e != e:
                    sq += e * e
                    if not e <= worst:
                        worst = e
            if not sq <= m * floor * floor:
                return REFUSED, math.nan, math.nan, math.nan, math.nan
    if not mu > 0.0:
        return REFUSED, math.nan, math.nan, math.nan, math.nan
    # stationarity r = Pz + q + A'y, with z'Pz and q'z for the objective
    Aty = np.zeros(n)
    yy = 0.0
    for k in range(m):
        yk = y[k]
        yy += yk * yk
        if yk != 0.0:
            for p in range(A_indptr[k], A_indptr[k + 1]):
                Aty[A_indices[p]] += A_data[p] * yk
    r = np.empty(n)
    zPz = 0.0
    qz = 0.0
    pp = 0.0  # ||Pz||^2
    aa = 0.0  # ||A'y||^2
    rr = 0.0
    r_inf = 0.0
    given = Pz.size == n
    dense = P_dense.shape[0] == n and n > 0
    for i in range(n):
        if given:
            s = Pz[i]
        elif dense:
            s = 0.0
            for j in range(n):
                s += P_dense[i, j] * z[j]
        else:
            s = 0.0
            for p in range(P_indptr[i], P_indptr[i + 1]):
                s += P_data[p] * z[P_indices[p]]
        zPz += z[i] * s
        qz += q[i] * z[i]
        pp += s * s
        aa += Aty[i] * Aty[i]
        ri = s + q[i] + Aty[i]
        r[i] = ri
        rr += ri * ri
        a = abs(ri)
        if a > r_inf or a != a:
            r_inf = a
    if zz > 1.0 and z_inf > 1.0:
        dtol = dtol * z_inf
    delta = gamma * (P_norm * z_norm + q_norm + At_norm * math.sqrt(yy))
    r_norm = math.sqrt(rr)
    estimate = (r_norm + sqrt_n * delta) / mu
    if not estimate <= dtol and estimate == estimate:
        # the floor from the terms themselves, gamma (||Pz|| + ||q|| + ||A'y||), as the full check's
        # stationarity_error takes it
        estimate = (r_norm + gamma * (math.sqrt(pp) + q_norm + math.sqrt(aa))) / mu
    # every entry of |P||z| + |A'||y| is at least |(Pz)_i| and |(A'y)_i|, so the elementwise floor below is at
    # least gamma max(||Pz||, ||A'y||): its pass (as long as a product with P) is paid only when that can accept
    least = (r_norm + gamma * (max(math.sqrt(pp), math.sqrt(aa)) + q_norm)) / mu
    if not estimate <= dtol and estimate == estimate and least <= dtol:
        # the elementwise floor gamma (|| |P||z| + |A'||y| ||_2 + ||q||): the norm products are pessimistic
        t = np.zeros(n)
        for i in range(n):
            s = 0.0
            if dense:
                for j in range(n):
                    s += abs(P_dense[i, j] * z[j])
            else:
                for p in range(P_indptr[i], P_indptr[i + 1]):
                    s += abs(P_data[p] * z[P_indices[p]])
            t[i] = s
        for k in range(m):
            yk = abs(y[k])
            if yk != 0.0:
                for p in range(A_indptr[k], A_indptr[k + 1]):
                    t[A_indices[p]] += abs(A_data[p]) * yk
        tt = 0.0
        for i in range(n):
            tt += t[i] * t[i]
        estimate = (r_norm + gamma * (math.sqrt(tt) + q_norm)) / mu
    objective = 0.5 * zPz + qz
    if not estimate <= dtol:
        return REFUSED, estimate, worst, r_inf, objective
    code = ACCEPTED
    if not equalities and m:
        gap = 0.0
        for i in range(m):
            if y[i] > 0.0:
                g = hi[i] - Az[i]
            elif y[i] < 0.0:
                g = Az[i] - lo[i]
            else:
                continue
            if g > gap:
                gap = g
        if estimate + gap <= dtol:
            estimate = estimate + gap
        else:
            code = NEEDS_COMPLEMENTARITY
    violation = worst if worst > 0.0 else 0.0
    return code, estimate, violation, r_inf, objective


def pack(P_dense: np.ndarray, P_csr, A_csr, constants: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(floats, ints)``: the fixed operands of :func:`certify` in two buffers, for :func:`certify_packed`
    (a call's cost grows with its number of arguments: two buffers instead of ten arrays)."""
    n = P_csr.shape[0]
    m = A_csr.shape[0]
    dense = 1 if P_dense.shape[0] == n and n > 0 else 0
    header = np.array([n, m, P_csr.nnz, A_csr.nnz, dense], dtype=np.int64)
    ints = np.concatenate([header, P_csr.indices, P_csr.indptr, A_csr.indices, A_csr.indptr]).astype(np.int64)
    floats = np.concatenate([constants, P_dense.ravel() if dense else np.zeros(0), P_csr.data, A_csr.data])
    return np.ascontiguousarray(floats, dtype=np.float64), ints


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def certify_packed(z, y, Pz, q, lo, hi, equalities, n_box, mu, q_norm, floats, ints):  # pragma: no cover
    """:func:`certify` on the operands :func:`pack` laid out in ``floats`` and ``ints``."""
    n, m, nnz_P, nnz_A, dense = ints[0], ints[1], ints[2], ints[3], ints[4]
    i = 5
    P_indices = ints[i : i + nnz_P]
    i += nnz_P
    P_indptr = ints[i : i + n + 1]
    i += n + 1
    A_indices = ints[i : i + nnz_A]
    i += nnz_A
    A_indptr = ints[i : i + m + 1]
    constants = floats[:6]
    f = 6
    if dense:
        P_dense = floats[f : f + n * n].reshape((n, n))
        f += n * n
    else:
        P_dense = floats[f:f].reshape((0, 0))
    P_data = floats[f : f + nnz_P]
    f += nnz_P
    A_data = floats[f : f + nnz_A]
    return certify(
        z, y, P_dense, P_data, P_indices, P_indptr, Pz, A_data, A_indices, A_indptr, q, lo, hi, equalities, n_box,
        constants, mu, q_norm,
    )  # fmt: skip
