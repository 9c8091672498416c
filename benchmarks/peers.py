"""The peers of the benchmarks: what a user would write instead of the package, each with ``control(x, u_past, y_ref)``.

- :class:`BareOSQP`: a hand-written OSQP loop with OSQP's own API on the same
  QP matrices as the package (set up once; per step one matrix-vector product
  for the vectors, ``update``, ``solve``), at the package's OSQP settings.
- :class:`SolveQPAfresh`: ``qpsolvers.solve_qp`` called afresh every step.
- :class:`CvxpyMinNorm`, :class:`CvxpyMPC`: CVXPY with Parameters (compiled
  once, DPP), solved by OSQP at the package's settings.
- :class:`DoMPC`: do-mpc in its standard setup (discrete model, IPOPT).
- :class:`ExactMPC`: the reference of the MPC cases, independent of the
  package: the condensed QP built here with numpy and solved by DAQP (an
  exact dual active-set method) through qpsolvers.

The MPC problem of the benchmarks is fixed: cost
``sum_i ||y(k+d+i)||^2 + r ||u(k+i)||^2`` with a box ``|u| <= u_bound``.
Every peer writes it from the plant's ``A, B, C`` with the *predicted
state* ``xi = x(k+d-1)``, which the known past inputs fix:
``xi = A^{d-1} x(k) + sum_{p=1}^{d-1} A^{p-1} B u(k-p)``; then
``x(k+d+i) = A^{i+1} xi + sum_{j<=i} A^{i-j} B u(k+j)``, the standard way to
take a known input delay out of an MPC.
"""

from __future__ import annotations

import importlib
import warnings

import numpy as np
import osqp
import scipy.sparse as sp
from harness import NotAvailable

from perfect_control.solvers.silence import silenced

__all__ = [
    "osqp_settings",
    "BareOSQP",
    "BareOSQPLexicographic",
    "SolveQPAfresh",
    "CvxpyMinNorm",
    "CvxpyMPC",
    "DoMPC",
    "ExactMPC",
    "predicted_state_map",
    "condensed_mpc_matrices",
]


def osqp_settings() -> dict:
    """The package's accurate OSQP settings (``OSQP_DEFAULTS``: eps 1e-10, polishing).

    What a loop without the package's checks needs to be reliably within the MPC cases' tolerance (1e-6)
    of the exact answer; every OSQP-based peer uses them.
    """
    from perfect_control.solvers.osqp_solver import OSQP_DEFAULTS

    return dict(OSQP_DEFAULTS)


def first_pass_settings() -> dict:
    """The settings of the package's first pass (``OSQP_DEFAULTS`` updated by ``OSQP_FIRST_PASS``: eps 1e-4).

    A bare loop at these is fast but unchecked: nothing tells it when polishing missed the active set.
    """
    from perfect_control.solvers.osqp_solver import OSQP_DEFAULTS, OSQP_FIRST_PASS

    return {**OSQP_DEFAULTS, **OSQP_FIRST_PASS}


def _require(module: str, extra: str = "bench"):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise NotAvailable(f"{module} is not installed (pip install '.[{extra}]'): {exc}") from None


# --------------------------------------------------------------------------- bare OSQP
class BareOSQP:
    """A hand-written OSQP loop on a QP whose vectors are affine in the step data.

    ``[q; l; u] = base + scatter(row_map @ theta)`` with
    ``theta = [x; vec(u_past); vec(Y_ref); u(k-1)]`` (MPC) or
    ``theta = [x; vec(u_past); y_ref]`` (one-step); only the vectors that
    depend on ``theta`` are updated.

    Parameters
    ----------
    P, A:
        The QP matrices (scipy sparse), as the package built them.
    base:
        ``[q; l; u]`` at ``theta = 0``.
    rows, row_map:
        The entries of ``[q; l; u]`` that depend on ``theta`` and their map.
    theta_parts:
        ``"one-step"``, ``"mpc"`` or ``"vector"`` (``theta`` is the first argument): how ``theta`` is
        stacked from the arguments.
    nu:
        The inputs ``u(k)`` are the first ``nu`` entries of the QP's variable.
    horizon, ny:
        For the MPC ``theta`` (a zero reference preview when ``y_ref`` is None).
    settings:
        OSQP settings; default :func:`osqp_settings`.
    """

    def __init__(
        self,
        P,
        A,
        base,
        rows,
        row_map,
        theta_parts: str,
        nu: int,
        horizon: int = 1,
        ny: int = 0,
        settings: dict | None = None,
    ) -> None:
        nz, m = P.shape[0], A.shape[0]
        self.nu = nu
        self.settings = osqp_settings() if settings is None else dict(settings)
        base = np.array(base, dtype=float)
        self.q, self.l, self.u = base[:nz].copy(), base[nz : nz + m].copy(), base[nz + m :].copy()
        rows = np.asarray(rows)
        self.row_map = np.ascontiguousarray(row_map)
        # Where each theta-dependent entry goes, and which vectors change at all.
        sel_q = rows < nz
        sel_l = (rows >= nz) & (rows < nz + m)
        sel_u = rows >= nz + m
        self.iq, self.il, self.iu = rows[sel_q], rows[sel_l] - nz, rows[sel_u] - nz - m
        self.jq, self.jl, self.ju = (np.flatnonzero(s) for s in (sel_q, sel_l, sel_u))
        self.theta_parts = theta_parts
        self.zero_ref = np.zeros(horizon * ny)
        self.zero_u = np.zeros(nu)
        self.nz = nz
        self.solver = osqp.OSQP()
        self.solver.setup(sp.triu(P, format="csc"), self.q, sp.csc_matrix(A), self.l, self.u, **self.settings)
        # OSQP's Python build prints "Polishing not needed" through sys.stdout whatever `verbose` says;
        # the package's adapter silences it the same way (Python streams only: almost free per step).
        self._quiet = silenced(fds=())
        self.iterations = 0
        self.solves = 0

    def _theta(self, x, u_past, y_ref) -> np.ndarray:
        if self.theta_parts == "one-step":
            return np.concatenate((x, u_past.reshape(-1), y_ref))
        if self.theta_parts == "vector":  # theta given as it is (stage 2 of the lexicographic one-step QP: u*)
            return x
        ref = self.zero_ref if y_ref is None else np.broadcast_to(y_ref, (len(self.zero_ref) // len(y_ref), len(y_ref)))
        # u(k-1) enters through R_delta only; with d = 1 it is the package's remembered input, which the
        # benchmarks' R_delta = 0 leaves without effect (zeros here).
        last = u_past[0] if len(u_past) else self.zero_u
        return np.concatenate((x, u_past.reshape(-1), np.reshape(ref, -1), last))

    def control(self, x, u_past, y_ref=None):
        v = self.row_map @ self._theta(x, u_past, y_ref)
        kw = {}
        if self.iq.size:
            self.q[self.iq] = v[self.jq]
            kw["q"] = self.q
        if self.il.size:
            self.l[self.il] = v[self.jl]
            kw["l"] = self.l
        if self.iu.size:
            self.u[self.iu] = v[self.ju]
            kw["u"] = self.u
        if self.il.size and self.iu.size:
            # Equality rows take l and u from two rows of the product, which BLAS may round apart by an
            # ulp; OSQP would then refuse the update (l > u) and silently solve the old problem.
            np.maximum(self.u, self.l, out=self.u)
        self.solver.update(**kw)
        with self._quiet:
            res = self.solver.solve(raise_error=False)
        if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED:
            raise RuntimeError(f"bare OSQP: status {res.info.status}")
        self.iterations += res.info.iter
        self.solves += 1
        return res.x[: self.nu]


class BareOSQPLexicographic:
    """The bounded one-step QP as two bare OSQP loops: least squares over the box, then the smallest input.

    Stage 2's parameter is the stage-1 input moved into the box, as the package does. When ``rank CB =
    nu`` the problem has stage 1 alone (its minimiser is unique), and so has this loop.
    """

    def __init__(self, problem, settings: dict | None = None) -> None:
        nu = problem.M.shape[1]
        self.lo, self.hi = problem.u_min, problem.u_max
        self.stages = [
            BareOSQP(s.problem.P, s.problem.A, *one_step_affine(s), parts, nu, settings=settings)
            for s, parts in zip(problem.stages, ("one-step", "vector"))
        ]

    @property
    def iterations(self) -> int:
        return sum(s.iterations for s in self.stages)

    @property
    def solves(self) -> int:
        return sum(s.solves for s in self.stages)

    def control(self, x, u_past, y_ref=None):
        u_star = np.clip(self.stages[0].control(x, u_past, y_ref), self.lo, self.hi)
        if len(self.stages) == 1:
            return u_star
        return np.clip(self.stages[1].control(u_star, None), self.lo, self.hi)


def one_step_affine(stage) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(base, rows, row_map)`` of a one-step :class:`~perfect_control.qp.one_step_problem.ParametricQP` stage."""
    pr = stage.problem
    base = np.concatenate([pr.q, pr.l, pr.u])
    full = np.vstack([stage.q_map, stage.l_map, stage.u_map])
    rows = np.flatnonzero(np.abs(full).sum(axis=1) > 0)
    return base, rows, full[rows]


# --------------------------------------------------------------------------- qpsolvers afresh
class SolveQPAfresh:
    """``qpsolvers.solve_qp`` called afresh each step on the one-step QP ``min 1/2 z'Pz + q'z, A_eq z = b``.

    The one-step min-norm QP has only equality rows (no bounds), ``b = E p``.
    """

    def __init__(self, stage, solver: str = "osqp") -> None:
        import qpsolvers

        self.solve_qp = qpsolvers.solve_qp
        pr = stage.problem
        if not np.allclose(pr.l, pr.u) or not np.allclose(stage.l_map, stage.u_map):
            raise ValueError("SolveQPAfresh handles the equality-only (unbounded min-norm) one-step QP")
        self.P, self.A, self.q = sp.csc_matrix(pr.P), sp.csc_matrix(pr.A), np.array(pr.q)
        self.b0, self.E = np.array(pr.l), np.array(stage.l_map)
        self.solver = solver
        self.options = {k: v for k, v in osqp_settings().items() if k != "verbose"} if solver == "osqp" else {}

    def control(self, x, u_past, y_ref):
        b = self.b0 + self.E @ np.concatenate((x, u_past.reshape(-1), y_ref))
        z = self.solve_qp(self.P, self.q, A=self.A, b=b, solver=self.solver, verbose=False, **self.options)
        if z is None:
            raise RuntimeError(f"qpsolvers.solve_qp({self.solver}) found no solution")
        return z


# --------------------------------------------------------------------------- CVXPY
def _cvxpy_osqp_options() -> dict:
    # CVXPY passes these to OSQP's setup unchanged (same accuracy as the package).
    return {k: v for k, v in osqp_settings().items() if k not in ("verbose", "warm_starting")}


class CvxpyMinNorm:
    """The one-step minimum-norm QP in CVXPY: ``min ||u||^2 s.t. G u = b``, ``b`` a Parameter.

    ``b = F^+ (y_ref - f) = E p`` as in the package's ``"min-norm"`` formulation.
    """

    def __init__(self, G: np.ndarray, E: np.ndarray) -> None:
        cp = _require("cvxpy")
        self.cp = cp
        self.E = np.ascontiguousarray(E)
        self.u = cp.Variable(G.shape[1])
        self.b = cp.Parameter(G.shape[0])
        self.problem = cp.Problem(cp.Minimize(cp.sum_squares(self.u)), [G @ self.u == self.b])
        if not self.problem.is_dpp():
            raise RuntimeError("the CVXPY one-step problem is not DPP")
        self.options = _cvxpy_osqp_options()

    def control(self, x, u_past, y_ref):
        self.b.value = self.E @ np.concatenate((x, u_past.reshape(-1), y_ref))
        self.problem.solve(solver=self.cp.OSQP, warm_start=True, **self.options)
        if self.problem.status != "optimal":
            raise RuntimeError(f"CVXPY: status {self.problem.status}")
        return self.u.value


def predicted_state_map(plant) -> tuple[np.ndarray, np.ndarray]:
    """``(S_x, S_u)`` with ``x(k+d-1) = S_x x(k) + S_u vec(u_past)`` (``u_past`` newest first)."""
    A, B, d, n = plant.A, plant.B, plant.delay, plant.n
    Sx = np.linalg.matrix_power(A, d - 1)
    Su = np.hstack([np.linalg.matrix_power(A, p - 1) @ B for p in range(1, d)]) if d > 1 else np.zeros((n, 0))
    return Sx, Su


class _PredictedState:
    """Shared by the MPC peers: the predicted state ``xi = x(k+d-1)`` from ``x(k)`` and ``u_past``."""

    def __init__(self, plant) -> None:
        self.Sx, self.Su = predicted_state_map(plant)

    def xi(self, x, u_past) -> np.ndarray:
        return self.Sx @ x + self.Su @ u_past.reshape(-1)


class CvxpyMPC(_PredictedState):
    """The MPC in CVXPY as a user writes it: states and inputs as variables, the dynamics as constraints.

    ``min sum ||C x_{i+1}||^2 + r ||u_i||^2`` s.t. ``x_0 = xi`` (a Parameter),
    ``x_{i+1} = A x_i + B u_i``, ``|u_i| <= u_bound``, i = 0..N-1.
    """

    def __init__(self, plant, horizon: int, r: float, u_bound: float) -> None:
        super().__init__(plant)
        cp = _require("cvxpy")
        self.cp = cp
        N, n, nu = horizon, plant.n, plant.nu
        self.U = cp.Variable((N, nu))
        X = cp.Variable((N + 1, n))
        self.x0 = cp.Parameter(n)
        cost = cp.sum_squares(X[1:] @ plant.C.T) + r * cp.sum_squares(self.U)
        cons = [X[0] == self.x0, X[1:] == X[:-1] @ plant.A.T + self.U @ plant.B.T, cp.abs(self.U) <= u_bound]
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        if not self.problem.is_dpp():
            raise RuntimeError("the CVXPY MPC problem is not DPP")
        self.options = _cvxpy_osqp_options()

    def control(self, x, u_past, y_ref=None):
        self.x0.value = self.xi(x, u_past)
        self.problem.solve(solver=self.cp.OSQP, warm_start=True, **self.options)
        if self.problem.status != "optimal":
            raise RuntimeError(f"CVXPY: status {self.problem.status}")
        return self.U.value[0]


# --------------------------------------------------------------------------- do-mpc
class DoMPC(_PredictedState):
    """do-mpc in its standard setup: a discrete model, ``set_objective``, input bounds, IPOPT (output silenced).

    The model's state is the predicted state ``xi``; ``lterm = ||C xi||^2 +
    r ||u||^2`` over the horizon and ``mterm = ||C xi||^2`` at its end give
    ``sum_{i=0}^{N-1} ||y(k+d+i)||^2 + r ||u(k+i)||^2`` plus ``||C xi_0||^2``,
    a constant. ``make_step`` warm starts from the previous solution, as
    do-mpc always does.
    """

    def __init__(self, plant, horizon: int, r: float, u_bound: float) -> None:
        super().__init__(plant)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # do-mpc warns about optional features (ONNX, opcua, torch)
            do_mpc = _require("do_mpc")
        import casadi as ca

        n, nu = plant.n, plant.nu
        model = do_mpc.model.Model("discrete")
        xs = model.set_variable(var_type="_x", var_name="x", shape=(n, 1))
        us = model.set_variable(var_type="_u", var_name="u", shape=(nu, 1))
        model.set_rhs("x", ca.DM(plant.A) @ xs + ca.DM(plant.B) @ us)
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = horizon
        mpc.settings.t_step = 1.0
        mpc.settings.store_full_solution = False
        mpc.settings.supress_ipopt_output()
        y = ca.DM(plant.C) @ xs
        mpc.set_objective(mterm=ca.sumsqr(y), lterm=ca.sumsqr(y) + r * ca.sumsqr(us))
        mpc.set_rterm(u=0.0)
        mpc.bounds["lower", "_u", "u"] = -u_bound * np.ones((nu, 1))
        mpc.bounds["upper", "_u", "u"] = u_bound * np.ones((nu, 1))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mpc.setup()
        mpc.set_initial_guess()
        self.mpc = mpc

    def reset(self) -> None:
        """Forget the stored history (do-mpc appends every step to its data object)."""
        self.mpc.reset_history()

    def control(self, x, u_past, y_ref=None):
        u = self.mpc.make_step(self.xi(x, u_past))
        if not self.mpc.solver_stats["success"]:
            raise RuntimeError(f"do-mpc: IPOPT returned {self.mpc.solver_stats['return_status']}")
        return u.reshape(-1)


# --------------------------------------------------------------------------- the exact reference
def condensed_mpc_matrices(plant, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``(Gamma, Psi)`` with ``Y = Psi xi + Gamma U``.

    Block (i, j) of ``Gamma`` is ``C A^{i-j} B`` (j <= i), block row i of ``Psi`` is ``C A^{i+1}``.
    Built here with numpy, independently of the package's CasADi model.
    """
    A, B, C, N = plant.A, plant.B, plant.C, horizon
    ny, nu = C.shape[0], B.shape[1]
    powers = [np.eye(plant.n)]
    for _ in range(N):
        powers.append(A @ powers[-1])
    Gamma = np.zeros((N * ny, N * nu))
    for i in range(N):
        for j in range(i + 1):
            Gamma[i * ny : (i + 1) * ny, j * nu : (j + 1) * nu] = C @ powers[i - j] @ B
    Psi = np.vstack([C @ powers[i + 1] for i in range(N)])
    return Gamma, Psi


class ExactMPC(_PredictedState):
    """The reference MPC: the condensed QP solved exactly by DAQP (dual active set) through qpsolvers.

    ``min U'(Gamma'Gamma + r I)U + 2 (Psi xi)'Gamma U`` over ``|U| <= u_bound``.
    Records, per step, whether the applied input ``u(k)`` and whether any
    planned input touches a bound.
    """

    def __init__(self, plant, horizon: int, r: float, u_bound: float) -> None:
        super().__init__(plant)
        import qpsolvers

        if "daqp" not in qpsolvers.available_solvers:
            raise NotAvailable("the exact reference needs daqp (pip install daqp)")
        self.solve_qp = qpsolvers.solve_qp
        Gamma, Psi = condensed_mpc_matrices(plant, horizon)
        self.P = 2.0 * (Gamma.T @ Gamma + r * np.eye(Gamma.shape[1]))
        self.Qxi = 2.0 * Gamma.T @ Psi
        self.bound = float(u_bound)
        self.lb = np.full(Gamma.shape[1], -u_bound)
        self.ub = np.full(Gamma.shape[1], u_bound)
        self.nu = plant.nu
        self.first_active: list[bool] = []
        self.any_active: list[bool] = []

    def control(self, x, u_past, y_ref=None):
        q = self.Qxi @ self.xi(x, u_past)
        z = self.solve_qp(self.P, q, lb=self.lb, ub=self.ub, solver="daqp", primal_tol=1e-10, dual_tol=1e-10)
        if z is None:
            raise RuntimeError("DAQP found no solution for the reference MPC")
        at = np.abs(z) >= self.bound * (1 - 1e-9)
        self.first_active.append(bool(at[: self.nu].any()))
        self.any_active.append(bool(at.any()))
        return z[: self.nu]
