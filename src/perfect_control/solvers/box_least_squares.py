"""DAQP on a least-squares QP over a box, certified on its active set through the factor ``M``.

The problem is the first stage of the bounded one-step QP
(:mod:`perfect_control.qp.one_step_problem`),

.. math::  \\min_u \\tfrac12 \\|M u - r\\|^2 \\quad \\text{s.t.} \\quad lo \\le u \\le hi,
           \\qquad P = M^T M, \\quad q = -M^T r, \\quad A = I.

When ``rank M = r < nu`` the Hessian is singular: the minimiser is not unique,
but ``M u`` is, and so is the part of ``u`` every minimiser shares,
``V_r V_r^T u`` (``V_r`` the right singular vectors of ``M`` kept by the rank
tolerance; ``ker M`` is spanned by the others). :class:`BoxLeastSquaresSolver`
solves it with DAQP's proximal-point iterations (``eta_prox = 1e-12`` times
the largest finite bound, at least 1: :data:`BOX_LEAST_SQUARES_DEFAULTS`),
warm started like :class:`~perfect_control.solvers.daqp_solver.DAQPSolver`,
takes the active set DAQP's multipliers ``lam`` indicate, and returns the
exact KKT point of that active set, certified in a few matrix–vector products:

1. the active set ``a = {i : lam_i != 0}``, each variable at the side its
   multiplier points at (``lam_i > 0``: ``hi_i``); ``f`` the other variables;
2. the minimisers with that active set are ``u_a = b_a`` and ``u_f`` a
   least-squares solution of ``M_f u_f = r - M_a b_a``; the one nearest
   DAQP's point ``z`` is

   .. math::  u^\\circ = u_1 - \\begin{bmatrix} P_{ff}^+ g_{1,f} \\\\ 0 \\end{bmatrix},
              \\qquad u_1 = z \\text{ with } u_a = b_a, \\quad g_1 = P u_1 + q,

   with ``P_ff^+ = V S^{-2} V^T`` from the SVD ``M_f = U S V^T`` (singular
   values above the rank tolerance; directions at or below it count as
   ``ker M_f``, the package's rank rule), computed once per active set and kept
   (at most :func:`cache_entries` of them, the oldest dropped first). The
   correction is applied to the small residual ``g_1``, never fused into one
   matrix with ``u_1`` (that loses ``cond(P_ff)`` digits to cancellation);
3. ``u°`` is judged from its own residual ``g° = P u° + q`` by the tests of
   :func:`~perfect_control.solvers.kkt.refine_on_active_set`: in the box
   within ``primal_tolerance * max(1, ||u°||_inf)``, and every multiplier
   ``y°_a = -g°_a`` pointing at its side within
   ``dual_tolerance * max(1, ||y°||_inf)`` (``y°_f = 0``). A variable out of
   the box joins the active set, one whose multiplier points away leaves it,
   and step 2 is repeated, at most :data:`_CORRECTIONS` times (DAQP's
   proximal answer can miss a nearly degenerate bound);
4. ``u°`` is then a KKT point on ``a`` up to its stationarity residual
   ``s = g°_f``: with ``d = [P_ff^+ s; 0]``, ``u° - d`` solves that
   least-squares problem exactly, and the part every minimiser shares moves by
   ``||V_r^T d|| <= min(||M d|| / s_r, ||d||) <= ||s|| / (s_+ max(s_+, s_r))``
   (``s_+`` the smallest kept singular value of ``M_f``, ``s_r`` of ``M``),
   with ``||s||`` raised by the rounding floor ``sqrt(|f|) gamma
   (||P||_inf ||u°||_2 + ||q||_2)``
   (:func:`~perfect_control.solvers.checks.residual_floor`). That bound is
   the record's ``error_estimate``, accepted when at most
   ``dual_tolerance * max(1, ||u°||_inf)`` (the limit
   :class:`~perfect_control.solvers.checker.AnswerChecker` applies to the
   shared part of the answer of a singular ``P``). When the floor alone
   exceeds it (an ill-conditioned ``M_f``), ``s`` is computed again in
   ``numpy.longdouble`` from the same double data, with its smaller floor.

The arithmetic of steps 2-4 is one compiled pass per active set
(:func:`~perfect_control.solvers.box_polish_kernel.polish`, numba, imported at
the first certificate); the decisions and the corrections are made in Python.

The returned point is ``u°`` (DAQP's own point serves only to find the active
set and the component in ``ker M``), its duals ``y°``; the record's
``primal_residual`` and ``dual_residual`` are ``u°``'s violation of the box and
``||s||_inf``. An answer these tests do not accept (another exit flag, an
active set not settled by the corrections, a NaN anywhere) goes to
:meth:`DAQPSolver.solve <perfect_control.solvers.daqp_solver.DAQPSolver.solve>`
as it stands (a warm re-solve, then
:meth:`~perfect_control.solvers.checker.AnswerChecker.assess`: the verified
KKT point of the active set by a KKT solve), which may still accept DAQP's
point or raises :class:`~perfect_control.errors.SolverError`. A solve that
changes ``l`` or ``u`` takes that path too (and drops the kept factors).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidParameterError
from .contract import BOUND_CLIP, QPProblem, QPSolution, fast_record, solution_recorded_later
from .daqp_solver import DAQPSolver

__all__ = ["BOX_LEAST_SQUARES_DEFAULTS", "LeastSquaresFactor", "BoxLeastSquaresSolver", "cache_entries", "is_box"]

#: DAQP settings of the least-squares stage beyond :data:`~perfect_control.solvers.daqp_solver.DAQP_DEFAULTS`:
#: the proximal iterations run to ``eta_prox = 1e-12`` (at DAQP's default they stopped up to 4e-7 from the
#: exact input on paper example C, at the same cost; benchmarks/daqp_peer.py).
BOX_LEAST_SQUARES_DEFAULTS = {"eta_prox": 1e-12}

#: Memory the kept factors of the free sets may take (bytes): about 4 MB.
_CACHE_BYTES = 1 << 22

#: Corrections of the active set DAQP's multipliers indicate (a variable that leaves the box joins it, one
#: whose multiplier points away from its side leaves it), as in refine_on_active_set; each a few products.
_CORRECTIONS = 3

_OPTIMAL = 1
_polish = None  # box_polish_kernel.polish, imported at the first certificate (also in an unpickling process)
_EPS = float(np.finfo(np.float64).eps)
_clock = time.perf_counter
_sqrt = math.sqrt
_empty = np.empty


@dataclass(frozen=True)
class LeastSquaresFactor:
    """``P = M^T M``: the factor ``M`` of a least-squares Hessian, with the tolerance that decides its rank.

    Attributes
    ----------
    M:
        The matrix of ``||M u - r||^2`` (``ny x nu``).
    tolerance:
        Singular values at or below it count as zero (the package's rank rule for ``C B``,
        :func:`~perfect_control.core.inverses.cb_rank`).
    """

    M: np.ndarray
    tolerance: float


def is_box(problem: QPProblem) -> bool:
    """Whether the constraints of ``problem`` are ``l <= z <= u`` on every variable, in order (``A = I``)."""
    A = problem.A
    n = problem.n_variables
    if A.shape != (n, n) or A.nnz != n:
        return False
    coo = A.tocoo()
    return bool((coo.row == coo.col).all() and (coo.data == 1.0).all())


def cache_entries(n_variables: int) -> int:
    """How many free sets' factors are kept: ``_CACHE_BYTES`` over the size of one, between 16 and 4096."""
    return int(min(4096, max(16, _CACHE_BYTES // (8 * max(n_variables, 1) ** 2))))


class BoxLeastSquaresSolver(DAQPSolver):
    """A least-squares QP over a box (``P = M'M``, ``A = I``) by DAQP, certified on its active set.

    Parameters
    ----------
    problem:
        The QP: ``A`` the identity (:func:`is_box`), ``P = M^T M``.
    factor:
        ``M`` and its rank tolerance (:class:`LeastSquaresFactor`).
    options:
        DAQP settings over :data:`BOX_LEAST_SQUARES_DEFAULTS` and
        :data:`~perfect_control.solvers.daqp_solver.DAQP_DEFAULTS`.
    primal_tolerance, dual_tolerance, verbose, name:
        As for :class:`~perfect_control.solvers.daqp_solver.DAQPSolver`.

    Raises
    ------
    InvalidParameterError
        ``A`` is not the identity, or ``P`` is not ``M^T M`` (to rounding).
    """

    _handles = ("_model", "_factors")

    def __init__(
        self,
        problem: QPProblem,
        factor: LeastSquaresFactor,
        options: dict | None = None,
        *,
        primal_tolerance: float,
        dual_tolerance: float | None = None,
        verbose: bool = False,
        name: str = "daqp",
    ) -> None:
        if not is_box(problem):
            raise InvalidParameterError(
                f"{name}: the least-squares solver over a box needs A = I (a bound row per variable, in order)."
            )
        M = np.ascontiguousarray(factor.M, dtype=np.float64)
        n = problem.n_variables
        P = problem.P.toarray()
        gram = M.T @ M
        if M.ndim != 2 or M.shape[1] != n or not np.allclose(P, gram, rtol=0.0, atol=1e-12 * max(1.0, abs(gram).max())):
            raise InvalidParameterError(f"{name}: P is not M'M for the factor given (M of shape {M.shape}, nu = {n}).")
        finite = np.abs(np.concatenate([problem.l, problem.u]))
        finite = finite[np.isfinite(finite)]
        scale = max(1.0, float(finite.max(initial=0.0)))  # eta_prox is absolute: relative to the box's size
        defaults = {key: value * scale for key, value in BOX_LEAST_SQUARES_DEFAULTS.items()}
        settings = {**defaults, **dict(options or {})}
        super().__init__(
            problem, settings, primal_tolerance=primal_tolerance, dual_tolerance=dual_tolerance, verbose=verbose,
            name=name,
        )  # fmt: skip
        self._M = M
        self._tolerance = float(factor.tolerance)
        _, s, Vt = np.linalg.svd(M, full_matrices=False) if M.size else (None, np.zeros(0), np.zeros((0, n)))
        rank = int(np.count_nonzero(s > self._tolerance))
        Vr = Vt[:rank].T
        self._shared = np.ascontiguousarray(Vr @ Vr.T)  # V_r V_r': the part of u every minimiser shares
        self._sigma_r = float(s[rank - 1]) if rank else 0.0
        checker = self.checker
        self._P_norm = float(np.abs(self._H).sum(axis=1).max(initial=0.0))
        self._gamma = checker._rounding
        self._H_long = self._H.astype(np.longdouble)  # for the residual in extended precision (see _own_bound)
        self._gamma_long = self._gamma / _EPS * float(np.finfo(np.longdouble).eps)
        self._cache_size = cache_entries(n)
        self._factors: dict[bytes, tuple] = {}
        self._side = (checker.l != checker.u).astype(np.float64)  # 0 on an equality row: any sign is right there
        #: The active set that certified the last answer, as signs (``1``: ``u_i = hi_i``, ``-1``: ``lo_i``,
        #: ``0``: free), ``None`` when the general checks decided.
        self.active_set: np.ndarray | None = None

    def _restore(self, point) -> str:
        """DAQP set up again (see :class:`DAQPSolver`), the kept factors computed again as they are needed."""
        self._factors = {}
        return super()._restore(point)

    # ------------------------------------------------------------ per step
    def solve(self, q=None, l=None, u=None) -> QPSolution:
        """Update ``q``, solve warm started, return the certified KKT point of the active set; else
        :meth:`DAQPSolver.solve`'s checks. :attr:`active_set` says which active set certified the answer."""
        self.active_set = None
        if l is not None or u is not None:  # a new box: the kept factors hold its sides
            try:
                return DAQPSolver.solve(self, q, l, u)
            finally:
                self._factors = {}
                self._side = (self.checker.l != self.checker.u).astype(np.float64)
        if q is None or self._resend:
            return DAQPSolver.solve(self, q)
        checker = self.checker
        checker.q = q
        checker._q_norm = q_norm = _sqrt(q.dot(q))  # (what take does)
        if not q_norm < math.inf:  # NaN or inf in q: the general path refuses it, saying why
            return DAQPSolver.solve(self, q)
        t0 = _clock()
        model = self._model
        if model.update(f=q) < 0:
            return DAQPSolver.solve(self, q)
        z, fval, flag, info = model.solve()
        lam = info["lam"]
        self._lam = lam
        if flag == _OPTIMAL:
            found = self._certificate(z, lam, q)
            if found is not None:  # the record built when first read
                return solution_recorded_later(found[0], found[1], _record, (self.name, info, found, _clock() - t0))
        return DAQPSolver.solve(self, q)  # the general checks (a warm re-solve: the same working set)

    def _factor(self, signs: np.ndarray, key: bytes) -> tuple:
        """What the certificate needs for the active set of ``signs`` (``sign(lam)``), kept (the oldest entry
        dropped when full): ``P_ff^+`` in the rows and columns of ``f`` (zero elsewhere), the active sides
        ``b`` (0 on ``f``), the signs of the active sides (0 on equality rows), ``-1`` on the active
        variables (0 elsewhere), ``1`` on the free ones (0 elsewhere), ``|f|`` and ``s_+ max(s_+, s_r)``
        (``inf`` when ``M_f = 0`` exactly or nothing is free, ``0`` when ``M_f`` is non-zero without a
        singular value above the tolerance: no bound then).
        """
        n = signs.size
        active = signs != 0.0
        free = np.flatnonzero(~active)
        hi, lo = self._box
        b = np.where(signs > 0.0, hi, np.where(signs < 0.0, lo, 0.0))
        Mf = self._M[:, free]
        Z = np.zeros((n, n))
        denom = math.inf
        if Mf.size:
            _, s, Vt = np.linalg.svd(Mf, full_matrices=False)
            k = int(np.count_nonzero(s > self._tolerance))
            Vk = Vt[:k].T
            Z[np.ix_(free, free)] = (Vk / (s[:k] * s[:k])) @ Vk.T
            if k:
                s_plus = float(s[k - 1])
                denom = s_plus * max(s_plus, self._sigma_r)
            elif Mf.any():
                denom = 0.0
        if not (np.abs(b) < BOUND_CLIP).all():  # a multiplier at an absent side: nothing to certify
            denom = 0.0
        unit = _sqrt(free.size) * self._gamma  # the rounding floor's factor (see _own_bound)
        entry = (np.ascontiguousarray(Z), b, signs * self._side, -1.0 * active, 1.0 * ~active, float(free.size), denom,
                 unit)  # fmt: skip
        factors = self._factors
        if len(factors) >= self._cache_size:
            del factors[next(iter(factors))]
        factors[key] = entry
        return entry

    def _own_bound(self, ss: float, uu: float, point, q, free_mask, nfree: float, denom: float, extended=False):
        """``(||s||_2 + floor) / denom``: how far the shared part of ``u°`` may be from an exact minimiser.

        ``ss = ||s||_2^2``, ``uu = ||u°||_2^2``. ``floor = sqrt(|f|) gamma (||P||_inf ||u°||_2 + ||q||_2)``
        bounds the rounding of the computed ``s`` (:func:`~perfect_control.solvers.checks.residual_floor`).
        ``extended``: ``s = (P u° + q)_f`` computed again in ``numpy.longdouble`` from the same double data,
        with ``gamma`` scaled to its epsilon (where ``longdouble`` is double, the same figure again). On an
        ill-conditioned ``M_f`` the double floor alone can exceed the tolerance (seen: ``4e-4`` for a computed
        ``||s|| / denom`` of ``5e-7`` on a random plant with ``nu = 30``, ``rank CB = 20``, ``|u| ~ 180``).
        """
        gamma = self._gamma
        if extended:
            g = self._H_long.dot(point.astype(np.longdouble))
            g += q
            s = (g * free_mask).astype(np.float64)
            ss = float(s.dot(s))
            gamma = self._gamma_long
        return (_sqrt(ss) + _sqrt(nfree) * gamma * (self._P_norm * _sqrt(uu) + self.checker._q_norm)) / denom

    def _certificate(self, z: np.ndarray, lam: np.ndarray, q: np.ndarray) -> tuple | None:
        """``(u°, y°, error_estimate, violation, stationarity, objective)`` if the tests of the module
        docstring accept the KKT point of the active set DAQP's ``lam`` indicates (corrected at most
        :data:`_CORRECTIONS` times), else ``None``. The arithmetic is one compiled pass per active set
        (:func:`~perfect_control.solvers.box_polish_kernel.polish`); the decisions are made here."""
        polish = _polish if _polish is not None else _load_polish()
        signs = np.sign(lam)
        point, y = _empty(z.size), _empty(z.size)  # u°, y° (the answer's own arrays)
        q_norm = self.checker._q_norm
        checker = self.checker
        ptol, dtol = checker.primal_tolerance, checker.dual_tolerance
        hi, lo = self._box
        for _ in range(_CORRECTIONS + 1):
            key = signs.tobytes()
            entry = self._factors.get(key)
            if entry is None:
                entry = self._factor(signs, key)
            Z, b, side, negative_active, free_mask, nfree, denom, unit = entry
            if not denom > 0.0:
                return None
            # u° = u_1 - P_ff^+ g_1 (the correction from the small residual g_1 = P u_1 + q, never fused with
            # u_1), g° = P u° + q from the point itself, the figures below and the bound of _own_bound
            violation, point_inf, worst, y_inf, ss, uu, s_inf, objective, own = polish(
                z, q, self._H, Z, b, side, negative_active, free_mask, hi, lo, point, y, unit * self._P_norm,
                unit * q_norm, denom,
            )  # fmt: skip
            if not violation <= ptol:
                slack = ptol * max(1.0, point_inf)
                if not violation <= slack:  # outside the box: those variables join the active set
                    if violation != violation:  # NaN or inf somewhere
                        return None
                    signs = signs.copy()
                    signs[point - hi > slack] = 1.0
                    signs[lo - point > slack] = -1.0
                    continue
            if not worst <= dtol:  # y°_a = -g°_a must point at its side: g_i side_i <= ytol
                ytol = dtol * max(1.0, y_inf)
                if not worst <= ytol:  # a multiplier pointing away from its side: that variable leaves
                    signs = signs.copy()
                    signs[-y * side > ytol] = 0.0  # (-y = g on the active variables, where side is not 0)
                    continue
            if not own <= dtol and not own <= checker._limit(point):  # the rounding floor decided: less of it
                own = self._own_bound(ss, uu, point, q, free_mask, nfree, denom, extended=True)
                if not own <= checker._limit(point):  # NaN fails
                    return None
            self.active_set = signs
            return point, y, own, violation, s_inf, objective
        return None


def _record(name: str, info: dict, found: tuple, elapsed: float):
    """The record of an answer :meth:`BoxLeastSquaresSolver._certificate` accepted."""
    estimate, violation, stationarity, objective = found[2:]
    raw = {"exitflag": _OPTIMAL, "solve_time": info["solve_time"]}
    return fast_record(
        name, "optimal", True, info["iterations"], objective, violation, stationarity, elapsed, raw, estimate, ""
    )


def _load_polish():
    """:func:`~perfect_control.solvers.box_polish_kernel.polish`, imported at the first certificate (numba's
    import is slow)."""
    global _polish
    from .box_polish_kernel import polish

    _polish = polish
    return polish
