"""QP solvers behind CasADi's conic interface (``casadi.conic``).

CasADi poses ``min 1/2 z'Hz + g'z  s.t.  lba <= A z <= uba, lbx <= z <= ubx``.
Rows of the package's ``A`` that bound a single variable (one non-zero equal
to 1) become ``lbx``/``ubx``, the rest ``lba <= A z <= uba``. The ``conic``
function is built once with the problem's sparsity; each solve passes the
current vectors and warm starts from the previous primal and dual solution.

(``"qrqp"`` keeps them in ``A``: see :data:`_NO_BOX_SPLIT`.) Every plugin gets options that make it quiet and accurate
(:data:`CASADI_DEFAULTS`); user options are merged over them (a plugin's own
dict, e.g. ``{"osqp": {...}}``, is merged key by key). ``"hpipm"`` is an
optimal-control solver: the QP is passed as a single stage
(``N = 0``, ``nx = [n]``, ``nu = [0]``). Output that plugins write from C is
silenced at the file-descriptor level unless ``verbose``.

Status texts: DAQP and HPIPM report bare integers, which the status spells
out (:mod:`~perfect_control.solvers.exit_codes`): DAQP's ``-1`` and HPIPM's
``4`` (inconsistent equalities) certify infeasibility and raise
:class:`~perfect_control.errors.InfeasibleError`. When CasADi reports no
success although the plugin's own text sounds fine (HiGHS's ``"Optimal"``
with an invalid basis), the status adds CasADi's unified status.
"""

from __future__ import annotations

import time
from functools import cache
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..errors import InvalidParameterError, SolverError
from .backend import BackendSolver
from .contract import QPSolution
from .exit_codes import DAQP_EXIT_FLAGS, DAQP_INFEASIBLE, HPIPM_INFEASIBLE, HPIPM_STATUS, exit_text
from .osqp_solver import OSQP_DEFAULTS
from .silence import silenced

__all__ = ["CASADI_PLUGINS", "CASADI_DEFAULTS", "CasadiSolver", "casadi_plugins"]

#: The conic plugins this adapter knows how to configure.
CASADI_PLUGINS: tuple[str, ...] = ("osqp", "qpoases", "proxqp", "daqp", "highs", "qrqp", "hpipm")

#: Quiet and accurate options per plugin (see the module docstring).
CASADI_DEFAULTS: dict[str, dict[str, Any]] = {
    # CasADi bundles OSQP 1.0, which takes the same settings as the Python package's (same reasons).
    "osqp": {
        "osqp": {k: v for k, v in OSQP_DEFAULTS.items() if k != "warm_starting"},
        "warm_start_primal": True,
        "warm_start_dual": True,
    },
    # qpOASES stops at a stationarity residual of terminationTolerance (default 5e6 eps = 1.1e-9), an input
    # error of about that residual over the curvature of P: too much on a weakly curved MPC; 1e-13 is not.
    "qpoases": {"printLevel": "none", "terminationTolerance": 1e-13},
    "proxqp": {"proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0}, "warm_start_primal": True},
    "daqp": {},
    "highs": {
        "highs": {"output_flag": False, "primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
    },
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "print_lincomb": False},
    "hpipm": {},
}

#: Plugins whose bound rows stay in ``lba <= A z <= uba``: CasADi 3.8's QRQP with bounds only in
#: lbx/ubx (no row in A) corrupts its memory on the bounded least-squares stage ("munmap_chunk():
#: invalid pointer"; the process aborts when the function is freed).
_NO_BOX_SPLIT = {"qrqp"}

_COMMON = {"print_time": False, "print_problem": False, "error_on_fail": False}


@cache
def casadi_plugins() -> tuple[str, ...]:
    """The plugins of :data:`CASADI_PLUGINS` that this CasADi build can load."""
    found = []
    with silenced():
        for plugin in CASADI_PLUGINS:
            try:
                if ca.has_conic(plugin):
                    found.append(plugin)
            except RuntimeError:  # pragma: no cover - a broken plugin
                pass
    return tuple(found)


def _sparsity(matrix: sp.spmatrix) -> ca.Sparsity:
    m = sp.csc_matrix(matrix)
    m.sort_indices()
    return ca.Sparsity(m.shape[0], m.shape[1], m.indptr.tolist(), m.indices.tolist())


def _dm(matrix: sp.spmatrix) -> ca.DM:
    m = sp.csc_matrix(matrix)
    m.sort_indices()
    return ca.DM(_sparsity(m), m.data.tolist())


def _merge(defaults: dict, options: dict) -> dict:
    out = dict(defaults)
    for key, value in options.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


class CasadiSolver(BackendSolver):
    """A QP solved by ``casadi.conic(plugin)``, built once; :meth:`solve` passes only vectors.

    Parameters
    ----------
    backend:
        The plugin, one of :func:`casadi_plugins` (also :attr:`plugin`).
    problem:
        The QP (``P`` full symmetric, as CasADi expects).
    options:
        Conic options merged over :data:`CASADI_DEFAULTS`.
    primal_tolerance, dual_tolerance, verbose:
        See :class:`~perfect_control.solvers.backend.BackendSolver`.
    """

    family = "casadi"
    whole_rows = frozenset(_NO_BOX_SPLIT)

    @classmethod
    def available(cls) -> tuple[str, ...]:
        return casadi_plugins()

    def _setup(self, options: dict) -> None:
        plugin, problem, verbose = self.backend, self.problem, self.verbose
        self.plugin = plugin
        n = problem.n_variables
        A_general = self._A_general
        opts = _merge({**_COMMON, **CASADI_DEFAULTS.get(plugin, {})}, options)
        if plugin == "hpipm":
            opts = {"N": 0, "nx": [n], "nu": [0], "ng": [A_general.shape[0]], **opts}
        if verbose:
            opts = _merge(opts, {"osqp": {"verbose": True}} if plugin == "osqp" else {})
            if plugin == "qpoases":
                opts["printLevel"] = "medium"
        self.options = opts
        try:
            self._build()
        except RuntimeError as exc:
            text = str(exc)
            if "Unknown option" in text or ("option" in text.lower() and "type" in text.lower()):
                unknown = [ln.split(": ", 1)[-1].strip() for ln in text.splitlines() if "option" in ln.lower()][:1]
                raise InvalidParameterError(
                    f"{self.name} refused the options {options!r}: {unknown[0] if unknown else _first_line(exc)}. "
                    "See the plugin's options (casadi.doc_conic or CasADi's documentation)."
                ) from None
            raise SolverError(f"{self.name} refused the problem at setup: {_first_line(exc)}") from None
        self._x0 = np.zeros(n)
        self._lam_a0 = np.zeros(A_general.shape[0])
        self._lam_x0 = np.zeros(n)

    def _build(self) -> None:
        """The conic function and the matrices it is called with (CasADi objects, one set per process)."""
        P = sp.csc_matrix(self.problem.P)
        pattern = {"h": _sparsity(P), "a": _sparsity(self._A_general)}
        with silenced(not self.verbose):
            self._conic = ca.conic("qp", self.plugin, pattern, self.options)
        self._H = _dm(P)
        self._Ag = _dm(self._A_general)

    # ------------------------------------------------------------ copies and pickles
    _handles = ("_conic", "_H", "_Ag")

    def _restore(self, point) -> str:
        """The conic function built again; the warm start ``(x0, lam_a0, lam_x0)`` is data, carried as it is.

        Each solve passes that warm start to the plugin; what a plugin keeps inside CasADi's memory
        between calls (OSQP's ADMM state, for one) restarts, which :attr:`restored` says once a solve
        has given a warm start to carry.
        """
        self._build()
        if not (self._x0.any() or self._lam_a0.any() or self._lam_x0.any()):
            return ""
        return (
            f"{self.name} set up again by a copy or unpickling: warm started from the carried last answer "
            "(state kept inside the plugin restarted)"
        )

    def solve(self, q=None, l=None, u=None) -> QPSolution:
        """Solve with the given vectors, warm started from the previous solution."""
        checker = self.checker
        checker.take(q, l, u)
        g = self._general
        lbx, ubx = self._box_bounds()
        args = dict(
            h=self._H,
            g=checker.q,
            a=self._Ag,
            lba=checker.l[g],
            uba=checker.u[g],
            lbx=lbx,
            ubx=ubx,
            x0=self._x0,
            lam_a0=self._lam_a0,
            lam_x0=self._lam_x0,
        )
        n = checker.q.size
        t0 = time.perf_counter()
        try:
            with silenced(not self.verbose):
                res = self._conic(**args)
            stats = self._conic.stats()
        except Exception as exc:  # noqa: BLE001 - CasADi's RuntimeError, or anything a plugin raises: a failed solve
            elapsed = time.perf_counter() - t0
            status = f"error: {type(exc).__name__}: {_first_line(exc)}"
            nan = np.full(n, np.nan)
            return checker.finish(nan, None, status=status, ok=False, iterations=None, solve_time=elapsed)
        elapsed = time.perf_counter() - t0
        z = np.asarray(res["x"].full(), dtype=np.float64).reshape(-1)
        lam_a = np.asarray(res["lam_a"].full()).reshape(-1)
        lam_x = np.asarray(res["lam_x"].full()).reshape(-1)
        ok = bool(stats.get("success", False))
        iterations = stats.get("iter_count")
        iterations = int(iterations) if iterations is not None and int(iterations) >= 0 else None
        if ok and np.isfinite(z).all():
            self._x0, self._lam_a0, self._lam_x0 = z, lam_a, lam_x
        status, infeasible = _status_text(
            self.plugin, str(stats.get("return_status", "")), str(stats.get("unified_return_status", "")), ok
        )
        return checker.finish(
            z,
            self._duals(lam_a, lam_x),
            status=status,
            ok=ok,
            iterations=iterations,
            solve_time=elapsed,
            infeasible=infeasible,
            raw=stats,
        )


def _status_text(plugin: str, status: str, unified: str, ok: bool) -> tuple[str, bool]:
    """The record's status text and whether it certifies infeasible constraints (only for a failed solve).

    DAQP's and HPIPM's bare integers are spelled out (:mod:`~perfect_control.solvers.exit_codes`); any
    other bare code is named as the plugin's; CasADi's unified status is added whenever the code alone
    would not say what happened (a bare code, or no success).
    """
    code = int(status) if status.lstrip("-").isdigit() else None
    if plugin == "daqp" and code is not None:
        text, infeasible = f"daqp exit flag {code} ({exit_text(DAQP_EXIT_FLAGS, code)})", code == DAQP_INFEASIBLE
    elif plugin == "hpipm" and code is not None:
        text, infeasible = f"hpipm status {code} ({exit_text(HPIPM_STATUS, code)})", code == HPIPM_INFEASIBLE
    elif code is not None or not status:
        text, infeasible = f"{plugin} exit code {status or '?'}", False
    else:
        text, infeasible = status, _says_primal_infeasible(status)
    infeasible = infeasible or unified == "SOLVER_RET_INFEASIBLE"
    if code is not None or not status:
        text += f" (CasADi: {unified or 'no unified status'})"
    elif not ok:
        text += f" (CasADi reports no success: {unified or 'no unified status'})"
    return text, infeasible and not ok


def _says_primal_infeasible(text: str) -> bool:
    """Whether a plugin's status text reports infeasible constraints (not an unbounded, dual-infeasible QP)."""
    text = text.lower()
    return "infeasib" in text and "dual" not in text


def _first_line(exc: Exception) -> str:
    lines = [s.strip() for s in str(exc).splitlines() if s.strip()]
    return lines[-1] if lines else type(exc).__name__
