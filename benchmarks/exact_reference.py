"""Exact references of the speed grid, independent of the package and of DAQP.

- :class:`ExactBoxMPC`: the condensed MPC QP built here from the output
  prediction block by block (``C A^{i-j} B``, not the stacked-state product of
  :mod:`daqp_peer`), solved by quadprog (Goldfarb-Idnani, a primal-dual
  active-set method), then *polished and certified* on the working set it
  found: the KKT system of that working set is solved directly
  (``H_FF z_F = -(f_F + H_FA z_A)``, ``z_A`` at its bounds), and the
  certificate is the largest violation of primal feasibility and of the sign
  of the multipliers, relative to the size of the gradient. A certificate
  above :data:`CERTIFICATE_TOL` raises: the reference refuses to be a
  reference.
- :class:`ExactOneStep`: eq. (12), minimum norm. Without bounds ``pinv(CB) r``;
  with ``|u| <= bound`` the lexicographic pair: scipy's bounded-variable
  least squares (``lsq_linear``, bvls and trf, each polished onto its active
  set and verified by the KKT conditions, :func:`box_least_squares`) for a
  minimiser ``u*`` of ``||M u - r||`` over the box, then quadprog for the
  smallest input over the box with the same ``M u``: ``u = u* + K w``,
  ``K`` an orthonormal basis of ``ker M`` (SVD), a QP in ``w`` feasible at 0.

Each records per step whether the applied input and whether any planned
input is at a bound (the share of active steps the grid reports).
"""

from __future__ import annotations

import numpy as np

__all__ = ["CERTIFICATE_TOL", "ExactBoxMPC", "ExactOneStep"]

#: The largest KKT violation (relative to max(1, |gradient|)) a reference answer may have.
CERTIFICATE_TOL = 1e-9


def _predicted_state(A, B, d):
    n = A.shape[0]
    Sx = np.linalg.matrix_power(A, d - 1)
    Su = np.hstack([np.linalg.matrix_power(A, p - 1) @ B for p in range(1, d)]) if d > 1 else np.zeros((n, 0))
    return np.hstack([Sx, Su])


def output_prediction(A, B, C, N):
    """``(Psi, Theta)``: ``Y = Psi xi + Theta U``.

    Block (i, j) of Theta is ``C A^{i-j} B`` (j <= i), block row i of Psi is ``C A^{i+1}``.
    """
    ny, nu = C.shape[0], B.shape[1]
    Markov, CA = [C @ B], [C @ A]  # Markov[i] = C A^i B, CA[i] = C A^{i+1}
    for _ in range(1, N):
        Markov.append(CA[-1] @ B)
        CA.append(CA[-1] @ A)
    Theta = np.zeros((N * ny, N * nu))
    for i in range(N):
        for j in range(i + 1):
            Theta[i * ny : (i + 1) * ny, j * nu : (j + 1) * nu] = Markov[i - j]
    return np.vstack(CA), Theta


class ExactBoxMPC:
    """``min 1/2 U'HU + f'U`` over ``|U| <= bound`` with quadprog, polished and certified on its working set."""

    def __init__(self, A, B, C, d, N, r, bound):
        Psi, Theta = output_prediction(A, B, C, N)
        self.H = Theta.T @ Theta + r * np.eye(N * B.shape[1])
        self.F = Theta.T @ Psi @ _predicted_state(A, B, d)
        self.Fr = Theta.T @ np.kron(np.ones((N, 1)), np.eye(C.shape[0]))
        self.bound, self.nu = float(bound), B.shape[1]
        m = N * B.shape[1]
        self.Cq = np.hstack([np.eye(m), -np.eye(m)])  # quadprog: C' z >= b
        self.bq = np.full(2 * m, -self.bound)
        self.first_active: list[bool] = []
        self.any_active: list[bool] = []
        self.certificate = 0.0

    def solve(self, f):
        try:
            import quadprog
        except ImportError as exc:
            raise ImportError(f"the speed grid's reference needs quadprog (pip install quadprog): {exc}") from None

        z = quadprog.solve_qp(self.H, -f, self.Cq, self.bq, 0)[0]
        b = self.bound
        upper, lower = z >= b * (1 - 1e-9), z <= -b * (1 - 1e-9)
        free = ~(upper | lower)
        z = np.where(upper, b, np.where(lower, -b, z))
        if free.any():  # the KKT system of the working set, solved directly
            rhs = -(f[free] + self.H[np.ix_(free, ~free)] @ z[~free])
            z[free] = np.linalg.solve(self.H[np.ix_(free, free)], rhs)
        g = self.H @ z + f  # stationarity: g = -lambda (upper), +mu (lower), 0 (free)
        scale = max(1.0, float(np.max(np.abs(f))))
        viol = (
            max(
                float(np.max(g[upper], initial=0.0)),  # lambda = -g must be >= 0
                float(np.max(-g[lower], initial=0.0)),
                float(np.max(np.abs(g[free]), initial=0.0)),
            )
            / scale
        )
        viol = max(viol, float(np.max(np.abs(z) - b, initial=0.0)) / max(1.0, b))
        self.certificate = max(self.certificate, viol)
        if viol > CERTIFICATE_TOL:
            raise RuntimeError(f"exact MPC reference: KKT certificate {viol:.1e} > {CERTIFICATE_TOL:.0e}")
        at = np.abs(z) >= b * (1 - 1e-9)
        self.first_active.append(bool(at[: self.nu].any()))
        self.any_active.append(bool(at.any()))
        return z

    def control(self, x, u_past, y_ref=None):
        f = self.F @ np.concatenate((x, np.reshape(u_past, -1)))
        if y_ref is not None:
            f = f - self.Fr @ y_ref
        return self.solve(f)[: self.nu]


def _polished(M, r, b, u, sweeps: int = 300):
    """``u`` moved to the exact minimiser of ``||M u - r||`` over ``|u| <= b`` by a primal active-set method
    started from it (Lawson-Hanson's steps: on the free set a minimum-norm least-squares solve, a move along the
    step as far as the box allows, the blocking component fixed at its bound; a bound whose gradient points
    inward is released), or ``None`` when it does not end at a point meeting the KKT conditions (free
    components in the box with ``g = M'(M u - r) = 0``, ``g <= 0`` at the upper bounds, ``>= 0`` at the lower)."""
    u = np.clip(u, -b, b)
    at = np.where(u >= b * (1 - 1e-12), 1, np.where(u <= -b * (1 - 1e-12), -1, 0))
    u = np.where(at != 0, at * b, u)
    scale = max(1.0, float(np.abs(M.T @ r).max(initial=0.0)))
    for _ in range(sweeps):
        free = at == 0
        cand = np.where(free, 0.0, at * b)
        if free.any():
            cand[free] = np.linalg.lstsq(M[:, free], r - M @ cand, rcond=None)[0]
        step = cand - u
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(free & (step > 0), (b - u) / step, np.where(free & (step < 0), (-b - u) / step, np.inf))
        i = int(np.argmin(room))
        if room[i] < 1.0:  # blocked: move as far as the box allows, fix the blocking component
            u = u + max(room[i], 0.0) * step
            at[i] = 1 if step[i] > 0 else -1
            u[i] = at[i] * b
            continue
        u = cand
        g = M.T @ (M @ u - r)
        wrong = np.where(at == 1, g, np.where(at == -1, -g, 0.0))  # > 0: the bound holds u back the wrong way
        if wrong.max(initial=0.0) > 1e-12 * scale:
            at[int(np.argmax(wrong))] = 0
            continue
        if np.abs(g[free]).max(initial=0.0) > 1e-9 * scale:
            return None
        return np.clip(u, -b, b)
    return None


def box_least_squares(M, r, b, lsq_linear):
    """A verified minimiser of ``||M u - r||`` over ``|u| <= b``: bvls and trf, each polished onto its active set
    and checked by the KKT conditions (:func:`_polished`); the smaller residual of those verified. Raises when
    neither is (the reference refuses to be one). bvls alone was seen to stop short on a rank-deficient
    (20, 30, 25) plant, by up to 0.4 in the residual."""
    best = None
    for method in ("bvls", "trf"):
        u0 = np.clip(lsq_linear(M, r, bounds=(-b, b), method=method, tol=1e-15, lsmr_tol="auto").x, -b, b)
        u = _polished(M, r, b, u0)
        if u is not None and (best is None or np.linalg.norm(M @ u - r) < np.linalg.norm(M @ best - r)):
            best = u
    if best is None:
        raise RuntimeError("exact one-step reference: no verified minimiser of the box least squares")
    return best


class ExactOneStep:
    """Eq. (12), minimum norm: ``pinv(CB) r``; with a box, bvls then quadprog (lexicographic)."""

    def __init__(self, A, B, C, d, bound=None):
        self.M = C @ B
        self.W = C @ A @ _predicted_state(A, B, d)
        self.pinv = np.linalg.pinv(self.M)
        _, s, Vt = np.linalg.svd(self.M)
        rank = int(np.sum(s > max(self.M.shape) * np.finfo(float).eps * (s[0] if s.size else 0.0)))
        self.Vr, self.bound = Vt[:rank], bound
        self.Nk = Vt[rank:].T  # an orthonormal basis of ker M
        self.first_active: list[bool] = []

    def control(self, x, u_past, y_ref=None):
        r = -(self.W @ np.concatenate((x, np.reshape(u_past, -1))))
        if y_ref is not None:
            r = r + y_ref
        if self.bound is None:
            return self.pinv @ r
        import quadprog
        from scipy.optimize import lsq_linear

        b = float(self.bound)
        u_star = box_least_squares(self.M, r, b, lsq_linear)
        if self.Nk.shape[1] == 0:
            u = u_star
        else:  # u = u* + K w, K an orthonormal basis of ker M: min 1/2 ||u* + K w||^2 over the box, feasible at w = 0
            K = self.Nk
            Cq = np.hstack([K.T, -K.T])
            # w = 0 is feasible; the rows of the components u* has at a bound are tight there, and quadprog can
            # call such a degenerate set inconsistent: 1e-13 b of room makes w = 0 strictly feasible (then clipped)
            bq = np.concatenate([-b - u_star, -b + u_star]) - 1e-13 * max(1.0, b)
            w = quadprog.solve_qp(np.eye(K.shape[1]), -(K.T @ u_star), Cq, bq, 0)[0]
            u = np.clip(u_star + K @ w, -b, b)
        self.first_active.append(bool((np.abs(u) >= b * (1 - 1e-9)).any()))
        return u
