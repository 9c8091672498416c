"""The raw warm-started DAQP peers: the MPC and the one-step QP as a Python user writes them with ``daqp.Model``.

Each class is the "twenty lines" a control engineer writes instead of the
package, with ``control(x, u_past, y_ref) -> u(k)`` like the package's
controllers, so the benchmark's closed loops and replays drive both alike.
Nothing here imports the package: the matrices come from ``A, B, C`` and
``d`` with numpy only.

- :class:`RawDaqpMPC`: cost ``sum_{i<N} ||y(k+d+i) - y_ref||^2 + r ||u(k+i)||^2``,
  ``|u| <= bound``. The horizon is condensed once (stacked state prediction
  ``X = Phi xi + Gamma U``, ``xi = x(k+d-1)`` fixed by the known past inputs),
  the Hessian ``H = Gamma' Cbar' Cbar Gamma + r I`` is factorised once by
  ``daqp.Model.setup``, and per step only the linear term ``f`` is updated
  (``update(f=...)``, ``solve()``); DAQP keeps its working set between
  solves, which is its warm start.
- :class:`RawDaqpOneStep`: eq. (12), ``min ||y(k+d) - y_ref||^2`` over
  ``u(k)``, the minimum-norm minimiser. Without bounds: the equality QP
  ``min 1/2 ||u||^2 s.t. V_r' u = S_r^{-1} U_r' r`` (the rows of ``M = CB``
  in the basis of its SVD, independent whatever the rank of ``M``), one
  ``daqp.Model`` whose right-hand side changes per step. With bounds
  ``|u| <= bound``: two warm-started models, the least-squares stage ``min
  1/2 ||M u - r||^2`` over the box (singular Hessian when ``M`` is rank
  deficient: DAQP's automatic proximal regularisation, its default
  ``eps_prox < 0``), then ``min 1/2 ||u||^2`` over the box with ``V_r' u =
  V_r' u*``. (DAQP's hierarchical mode, ``break_points`` with a hard box
  level and a soft level ``S_r V_r' u = U_r' r``, returned inputs that are not
  the lexicographic minimiser on example C in a quick trial with DAQP 0.11.0,
  so the two-stage form is used.)

Tolerances: ``primal_tol = 1e-9`` (DAQP's default 1e-6 admits bound violations
of 1e-6, which with the weak input weight of the benchmarks is visible in the
inputs), and ``eta_prox = 1e-12`` for the singular least-squares stage
(:data:`DAQP_PROX_SETTINGS`); the others at DAQP's defaults.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DAQP_SETTINGS", "DAQP_PROX_SETTINGS", "RawDaqpMPC", "RawDaqpOneStep", "predicted_state_map", "condense"]

#: Settings of every raw DAQP model (the rest at DAQP's defaults); see the module docstring.
DAQP_SETTINGS = {"primal_tol": 1e-9}
#: The least-squares stage of the bounded one-step QP (singular Hessian): the proximal iterations run to
#: eta_prox 1e-12 (at DAQP's default they stopped up to 4e-7 from the exact input on example C, same cost).
DAQP_PROX_SETTINGS = {"eta_prox": 1e-12}


def _daqp():
    try:
        import daqp
    except ImportError as exc:
        raise ImportError(f"the raw DAQP peers need daqp (pip install daqp): {exc}") from None
    return daqp


def predicted_state_map(A, B, d):
    """``(Sx, Su)``: ``x(k+d-1) = Sx x(k) + Su vec(u_past)``, ``u_past = [u(k-1), ..., u(k-d+1)]``."""
    n = A.shape[0]
    Sx = np.linalg.matrix_power(A, d - 1)
    Su = np.hstack([np.linalg.matrix_power(A, p - 1) @ B for p in range(1, d)]) if d > 1 else np.zeros((n, 0))
    return Sx, Su


def condense(A, B, N):
    """``(Phi, Gamma)`` of the stacked state prediction ``[x_1; ...; x_N] = Phi x_0 + Gamma [u_0; ...; u_{N-1}]``."""
    n, nu = B.shape
    Phi = np.zeros((N * n, n))
    Gamma = np.zeros((N * n, N * nu))
    Phi[:n], Gamma[:n, :nu] = A, B
    for i in range(1, N):  # row block i = A (row block i-1), plus B on the diagonal
        Phi[i * n : (i + 1) * n] = A @ Phi[(i - 1) * n : i * n]
        Gamma[i * n : (i + 1) * n, : i * nu] = A @ Gamma[(i - 1) * n : i * n, : i * nu]
        Gamma[i * n : (i + 1) * n, i * nu : (i + 1) * nu] = B
    return Phi, Gamma


class RawDaqpMPC:
    """The condensed MPC in one ``daqp.Model``: Hessian factorised once, ``f`` updated per step."""

    def __init__(self, A, B, C, d, N, r, bound, settings=None, cold=False):
        daqp = _daqp()
        nu = B.shape[1]
        self.nu, self.N = nu, N
        Sx, Su = predicted_state_map(A, B, d)
        Phi, Gamma = condense(A, B, N)
        Cbar = np.kron(np.eye(N), C)
        CG, CP = Cbar @ Gamma, Cbar @ Phi
        H = CG.T @ CG + r * np.eye(N * nu)  # Qbar = I, Rbar = r I
        self.F = CG.T @ CP @ np.hstack([Sx, Su])  # f = F [x; vec(u_past)] - CG' Y_ref
        self.Fr = CG.T @ np.kron(np.ones((N, 1)), np.eye(C.shape[0]))  # a reference held over the horizon
        self.model = daqp.Model()
        ub = np.full(N * nu, float(bound))
        exitflag, _ = self.model.setup(H, np.zeros(N * nu), np.zeros((0, N * nu)), ub, -ub, np.zeros(N * nu, np.int32))
        if exitflag < 0:
            raise RuntimeError(f"daqp setup failed (exitflag {exitflag})")
        self.model.settings = dict(DAQP_SETTINGS, **(settings or {}))
        # cold=True: every solve starts from the empty working set (``sense`` passed with the update);
        # for information beside the warm start, which can take more iterations when the disturbance moves far.
        self.cold = np.zeros(N * nu, np.int32) if cold else None
        self.iterations = 0
        self.solves = 0

    def control(self, x, u_past, y_ref=None):
        f = self.F @ np.concatenate((x, np.reshape(u_past, -1)))
        if y_ref is not None:
            f -= self.Fr @ y_ref
        if self.cold is None:
            self.model.update(f=f)
        else:
            self.model.update(f=f, sense=self.cold)
        z, _, exitflag, info = self.model.solve()
        if exitflag < 1:
            raise RuntimeError(f"daqp: exitflag {exitflag}")
        self.iterations += info["iterations"]
        self.solves += 1
        return z[: self.nu]


class RawDaqpOneStep:
    """Eq. (12), minimum norm, with DAQP: one equality QP, or two box QPs (lexicographic) with ``bound``."""

    def __init__(self, A, B, C, d, bound=None, settings=None):
        daqp = _daqp()
        M = C @ B
        nu = M.shape[1]
        self.nu, self.M = nu, M
        Sx, Su = predicted_state_map(A, B, d)
        self.W = C @ A @ np.hstack([Sx, Su])  # free response f(k) = W [x; vec(u_past)]
        U, s, Vt = np.linalg.svd(M)
        rank = int(np.sum(s > max(M.shape) * np.finfo(float).eps * (s[0] if s.size else 0.0)))
        self.Vr = Vt[:rank]
        self.T = (U[:, :rank] / s[:rank]).T  # V_r' u = S_r^{-1} U_r' r is G u = F^+ r
        opts = dict(DAQP_SETTINGS, **(settings or {}))
        eq = np.full(rank, 5, np.int32)  # DAQP's sense 5: an equality row
        self.bounded = bound is not None
        if not self.bounded:
            self.eq = daqp.Model()
            self._setup(self.eq, np.eye(nu), self.Vr, np.zeros(rank), np.zeros(rank), eq, opts)
            return
        self.box = np.full(nu, float(bound))
        self.ls = daqp.Model()  # min 1/2 ||M u - r||^2 = 1/2 u'M'M u - (M'r)'u + const over the box
        self._setup(
            self.ls,
            M.T @ M,
            np.zeros((0, nu)),
            self.box,
            -self.box,
            np.zeros(nu, np.int32),
            dict(opts, **DAQP_PROX_SETTINGS),
        )
        self.mn = daqp.Model()  # min 1/2 ||u||^2 over the box with V_r' u = V_r' u*
        self.b_hi, self.b_lo = np.r_[self.box, np.zeros(rank)], np.r_[-self.box, np.zeros(rank)]
        sense = np.r_[np.zeros(nu, np.int32), eq]
        self._setup(self.mn, np.eye(nu), self.Vr, self.b_hi, self.b_lo, sense, opts)

    @staticmethod
    def _setup(model, H, A, hi, lo, sense, opts):
        exitflag, _ = model.setup(H, np.zeros(H.shape[0]), A, hi.copy(), lo.copy(), sense)
        if exitflag < 0:
            raise RuntimeError(f"daqp setup failed (exitflag {exitflag})")
        model.settings = opts

    @staticmethod
    def _solve(model):
        z, _, exitflag, _ = model.solve()
        if exitflag < 1:
            raise RuntimeError(f"daqp: exitflag {exitflag}")
        return z

    def control(self, x, u_past, y_ref=None):
        r = -(self.W @ np.concatenate((x, np.reshape(u_past, -1))))
        if y_ref is not None:
            r += y_ref
        if not self.bounded:
            b = self.T @ r
            self.eq.update(bupper=b, blower=b)
            return self._solve(self.eq)
        self.ls.update(f=-(self.M.T @ r))
        u_star = np.clip(self._solve(self.ls), -self.box, self.box)
        k = self.nu
        self.b_hi[k:] = self.b_lo[k:] = self.Vr @ u_star
        self.mn.update(bupper=self.b_hi, blower=self.b_lo)
        return self._solve(self.mn)
