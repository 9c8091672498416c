"""How MPC relates to the paper's perfect control law.

Three facts, each a function here and a test in ``tests/test_mpc_relations.py``:

1. *The Tikhonov limit.* With ``N = 1``, ``Q = I``, ``R = eps I`` and
   ``R_delta = 0`` the MPC problem is ``min ||M u - r||^2 + eps ||u||^2`` with
   ``M = C B`` and ``r = y_ref(k+d) - f(k)``, whose minimiser is
   ``u_eps = (M'M + eps I)^{-1} M' r``. In the SVD ``M = sum s_i u_i v_i'``,

   .. math::

       u_{eps} - M^+ r = -\\sum_i \\frac{eps}{s_i (s_i^2 + eps)} (u_i' r) v_i,
       \\qquad \\|u_{eps} - M^+ r\\| \\le \\frac{eps \\, \\|r\\|}{\\sigma_r^3},

   with ``sigma_r`` the smallest non-zero singular value: the MPC input tends
   to the law ``M^+ r`` linearly in ``eps`` (:func:`tikhonov_mpc`,
   :func:`tikhonov_input`, :func:`tikhonov_bound`).
2. *The exact limit.* ``R = 0`` leaves the minimiser non-unique when ``M`` is
   rank deficient (``MPC`` refuses it); the minimum-norm tie-break among the
   minimisers is the law exactly. That is the one-step QP of the paper's
   eq. (12) in its minimum-norm formulation (:func:`minimum_norm_limit`).
3. *Longer horizons.* With a positive input weight a longer horizon trades
   the deadbeat response of the law for smoother, lower-energy inputs
   (:func:`compare_horizons`). When the law reaches the smallest possible
   output cost (deadbeat with ``y_ref = 0``: only the first d outputs, which
   no input can change, are non-zero) and MPC is near its infinite-horizon
   optimum, ``J_mpc <= J_law`` and ``Y_law <= Y_mpc`` give
   ``R E_mpc <= R E_law``: MPC spends less input energy.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._validation import as_nonnegative_float, as_positive_int
from ..core.inverses import cb_rank, rank_factorization
from ..core.law import PerfectControl
from ..core.plant import Plant
from ..core.simulate import Trajectory, simulate
from ..tables import format_table
from .controller import MPC
from .problem import mpc_weights

__all__ = [
    "tikhonov_mpc",
    "tikhonov_input",
    "tikhonov_bound",
    "minimum_norm_limit",
    "HorizonRow",
    "HorizonStudy",
    "compare_horizons",
    "closed_loop_cost",
    "settling_step",
]


# --------------------------------------------------------------------------- 1. Tikhonov limit
def tikhonov_mpc(plant: Plant, eps: float, **options: Any) -> MPC:
    """``MPC(plant, 1, Q=I, R=eps I, R_delta=0, **options)``: the one-step problem with Tikhonov weight ``eps``.

    Its input is ``(M'M + eps I)^{-1} M' (y_ref(k+d) - f(k))``, within
    :func:`tikhonov_bound` of the perfect control law.
    """
    eps = as_nonnegative_float(eps, "eps", positive=True)
    return MPC(plant, 1, Q=1.0, R=eps, R_delta=0.0, **options)


def _residual(plant: Plant, x, u_past, y_ref) -> np.ndarray:
    r = -plant.free_response(x, u_past)
    if y_ref is not None:
        r = r + plant.check_output(y_ref)
    return r


def _svd(plant: Plant, tol: float | None):
    """``U_r, s_r, V_r^T`` of ``M = CB`` from the skeleton factors ``F = U_r S_r``, ``G = V_r^T``.

    Of :func:`rank_factorization`, at the package's decision of ``rank CB``
    (:func:`~perfect_control.core.inverses.cb_rank`).
    """
    F, G = rank_factorization(plant.CB, cb_rank(plant.C, plant.B, tol).tolerance)
    s = np.linalg.norm(F, axis=0)
    return F / s, s, G


def tikhonov_input(plant: Plant, eps: float, x, u_past=None, y_ref=None, tol: float | None = None) -> np.ndarray:
    """The closed form ``u_eps = V diag(s / (s^2 + eps)) U' r`` (SVD of ``M = CB``), ``r = y_ref(k+d) - f(k)``.

    An oracle for :func:`tikhonov_mpc` that involves no QP solver.
    """
    eps = as_nonnegative_float(eps, "eps", positive=True)
    U, s, Vt = _svd(plant, tol)
    r = _residual(plant, x, u_past, y_ref)
    return Vt.T @ ((s / (s * s + eps)) * (U.T @ r))


def tikhonov_bound(plant: Plant, eps: float, x, u_past=None, y_ref=None, tol: float | None = None) -> float:
    """``eps ||r|| / sigma_r^3``: a bound on ``||u_eps - u_law||`` at this state (0 when ``rank CB = 0``)."""
    eps = as_nonnegative_float(eps, "eps", positive=True)
    _, s, _ = _svd(plant, tol)
    if s.size == 0:
        return 0.0
    return float(eps * np.linalg.norm(_residual(plant, x, u_past, y_ref)) / s.min() ** 3)


# --------------------------------------------------------------------------- 2. exact limit
def minimum_norm_limit(plant: Plant, solver: str = "osqp", **options: Any):
    """The ``R = 0`` limit with the minimum-norm tie-break: ``OneStepQP(plant, formulation="min-norm")``.

    Among the minimisers of ``||y(k+d) - y_ref(k+d)||^2`` it picks the one of
    least ``||u||``, which is the law ``u = M^+ (y_ref - f)`` exactly (and,
    with input bounds, the lexicographic solution).
    """
    from ..qp.one_step import OneStepQP

    return OneStepQP(plant, formulation="min-norm", solver=solver, **options)


# --------------------------------------------------------------------------- 3. closed loops
def closed_loop_cost(traj: Trajectory, plant: Plant, Q=1.0, R=0.0, R_delta=0.0) -> dict[str, float]:
    """The MPC cost summed over a closed-loop run.

    ``output = sum_k ||y(k) - y_ref(k)||^2_Q`` over ``k = 0..T``; ``output_after_d``
    the same sum from ``k = d`` on (the outputs the inputs can change),
    ``input = sum_k ||u(k)||^2_R``, ``rate = sum_k ||u(k) - u(k-1)||^2_{R_delta}``
    (``u(-1)`` from the run's history, zero for ``d = 1``), and their sum ``total``;
    ``energy = sum_k ||u(k)||^2`` unweighted. Weights as for :class:`~perfect_control.mpc.controller.MPC`.
    """
    w = mpc_weights(plant, Q, R, R_delta)
    e = traj.output_error
    prev = traj.u_history[0] if traj.u_history.shape[0] else np.zeros(plant.nu)
    du = np.diff(np.vstack([prev, traj.u]), axis=0)
    out = {
        "output": float(np.einsum("ij,jk,ik->", e, w.Q, e)),
        "output_after_d": float(np.einsum("ij,jk,ik->", e[plant.delay :], w.Q, e[plant.delay :])),
        "input": float(np.einsum("ij,jk,ik->", traj.u, w.R, traj.u)),
        "rate": float(np.einsum("ij,jk,ik->", du, w.R_delta, du)),
        "energy": float(np.sum(traj.u**2)),
    }
    out["total"] = out["output"] + out["input"] + out["rate"]
    return out


def settling_step(y: np.ndarray, band: float = 0.02) -> int:
    """First k after which ``|y(j) - y(T)|_inf <= band * max_j |y(j) - y(T)|_inf`` for all ``j >= k``.

    The usual 2 % settling time, measured against the run's final output
    (a reference that is not reachable — the law's Theorem 1 case — settles
    elsewhere than at itself: at its projection onto ``range(C)`` when
    ``rank CB = rank C``). A deadbeat response settles at d.
    """
    dev = np.abs(np.asarray(y) - y[-1]).max(axis=1)
    peak = dev.max()
    if peak == 0.0:
        return 0
    outside = np.flatnonzero(dev > band * peak)
    return int(outside[-1] + 1) if outside.size else 0


@dataclass(frozen=True)
class HorizonRow:
    """One controller of a horizon study: closed-loop cost, input energy, settling, time."""

    label: str
    horizon: int | None  # None for the law
    cost: float  # closed-loop J with the MPC's weights, outputs counted from k = d (y(0..d-1) no input moves)
    output_cost: float  # sum_{k >= d} ||y(k) - y_ref(k)||^2_Q: the outputs the inputs can change
    energy: float
    max_abs_u: float
    settling_step: int
    seconds_per_step: float
    trajectory: Trajectory = field(repr=False, compare=False)


@dataclass(frozen=True)
class HorizonStudy:
    """The law and MPC at several horizons on one plant, in closed loop from one initial state."""

    plant_name: str
    rows: tuple[HorizonRow, ...]

    def row(self, label: str) -> HorizonRow:
        """The row with this label (``"law"`` or ``"MPC N=5"``)."""
        for r in self.rows:
            if r.label == label:
                return r
        raise KeyError(label)

    def table(self, horizons: Iterable[int] | None = None) -> tuple[list[str], list[list[str]]]:
        """Headers and text rows (see :mod:`perfect_control.tables`): the law, and MPC at ``horizons`` (default all)."""
        shown = None if horizons is None else set(horizons)
        headers = ["controller", "cost J", "output k>=d", "energy", "max|u|", "settle", "us/step"]
        rows = [
            [
                r.label,
                f"{r.cost:.6g}",
                f"{r.output_cost:.6g}",
                f"{r.energy:.6g}",
                f"{r.max_abs_u:.4g}",
                str(r.settling_step),
                f"{r.seconds_per_step * 1e6:.1f}",
            ]
            for r in self.rows
            if r.horizon is None or shown is None or r.horizon in shown
        ]
        return headers, rows

    def format(self, horizons: Iterable[int] | None = None) -> str:
        """A plain-text table: the plant's name, then the rows of :meth:`table`, numbers right-aligned."""
        return f"horizon study on {self.plant_name}\n" + format_table(*self.table(horizons), align="<>>>>>>")

    def __str__(self) -> str:
        return self.format()


def compare_horizons(
    plant: Plant,
    x0,
    horizons,
    steps: int,
    *,
    Q=1.0,
    R=1e-3,
    R_delta=0.0,
    y_ref=None,
    disturbance=None,
    band: float = 0.02,
    **mpc_options: Any,
) -> HorizonStudy:
    """Run the law and ``MPC(plant, N, Q, R, R_delta, **mpc_options)`` for each N in ``horizons``.

    Every controller starts from ``x0`` with zero history and gets the same
    ``y_ref`` and ``disturbance`` (see :func:`~perfect_control.core.simulate`).
    Each row reports the closed-loop cost ``J`` with the MPC's weights
    (:func:`closed_loop_cost`) with the outputs counted from ``k = d`` (the
    first d outputs are fixed by ``x0`` and the history, the same for every
    controller), the output cost from ``k = d``, the unweighted input energy,
    ``max |u|``, the settling step (:func:`settling_step`) and the wall time per step.
    """
    steps = as_positive_int(steps, "steps")
    controllers: list[tuple[str, int | None, Any]] = [("law", None, PerfectControl(plant))]
    for N in horizons:
        N = as_positive_int(N, "horizon")
        controllers.append((f"MPC N={N}", N, MPC(plant, N, Q=Q, R=R, R_delta=R_delta, **mpc_options)))
    rows = []
    for label, N, ctrl in controllers:
        t0 = time.perf_counter()
        traj = simulate(plant, ctrl, x0, steps, y_ref=y_ref, disturbance=disturbance)
        elapsed = (time.perf_counter() - t0) / steps
        c = closed_loop_cost(traj, plant, Q, R, R_delta)
        rows.append(
            HorizonRow(
                label=label,
                horizon=N,
                cost=c["total"] - c["output"] + c["output_after_d"],
                output_cost=c["output_after_d"],
                energy=c["energy"],
                max_abs_u=float(np.abs(traj.u).max()),
                settling_step=settling_step(traj.y, band),
                seconds_per_step=elapsed,
                trajectory=traj,
            )
        )
    return HorizonStudy(plant_name=plant.name or repr(plant), rows=tuple(rows))
