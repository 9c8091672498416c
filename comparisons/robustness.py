"""Robustness: model mismatch and measurement noise for the law, other inverses and MPC, by seeded Monte Carlo.

Every controller is built on the *nominal* plant and run on a *perturbed*
one; all are linear feedbacks ``u = -K z + G y_ref`` on the augmented state
``z = [x(k); u(k-1); ...; u(k-d+1)]``, so the true closed loop is the matrix
``A'_z - B'_z K`` (:mod:`perfect_control.analysis.mismatch`): stability is
decided by its spectral radius, not by a rollout. Controllers (one entry of
``CONTROLLERS`` each): the law with ``M^+``; with a random H-inverse and a
random sigma-inverse (where ``rank CB = ny < nu`` gives degrees of freedom);
with a random least-squares inverse ``M^+ + (I - M^+ M) W`` (where ``rank CB <
min(nu, ny)``); unconstrained MPC with a short horizon and a small input weight
(``N = 5``, ``R = 1e-3``, ``Q = I``, ``R_delta = 0``) and a longer, heavier one
(``N = 20``, ``R = 1``). Plants: the paper's A, B, C, a seeded plant with
``n = ny = 2 < nu = 3`` (Theorem 2 with full-row-rank ``CB``, so H- and
sigma-inverses exist) and the quadruple tank at its non-minimum-phase point
(Johansson 2000, ZOH at 5 s); or ``--plant FILE`` alone.

Mismatch
    *elementwise*: ``A' = A o (1 + eps E_A)``, ``B' = B o (1 + eps E_B)`` (``o``
    the elementwise product, ``E`` standard Gaussian), ``C' = C``; *scalar*:
    ``A' = A``, ``B' = (1 + delta) B``, ``delta ~ U(-s, s)``. The same draws
    for every controller of a plant.
Measured per plant and controller
    the share of unstable loops (spectral radius of the true closed loop > 1);
    over the stable ones the median offset the mismatch causes,
    ``||y_s' - y_s|| / ||y_ref||`` for ``y_ref = 1`` (``y_s`` the nominal
    loop's steady output, ``y_s'`` the true loop's), and the median RMS output
    ``sqrt(mean_{k=d..T} ||y(k)||^2)`` from the plant's ``x0`` with ``y_ref =
    0``; the noise gain ``lim E ||y||^2 / sigma^2`` (the stationary total output
    variance per unit variance of a white measurement noise) when the
    controller reads ``x + v`` (*state* noise) and when it reads ``y + v`` and
    takes ``x = C^+ y`` (*output* noise, ``rank C = n`` only), nominal and
    median under elementwise mismatch ``eps = 0.1``.

Closed forms, checked (derivations in :mod:`perfect_control.analysis.mismatch`)
    - *Scalar mismatch under Theorem 2.* When ``rank B = rank C = n``
      (``plant.diagnose().theorem_conditions``) every least-squares inverse
      has ``B X C = I``, and the true loop's poles are the ``n d`` roots of
      ``lambda^d = -delta mu_i^d`` (``mu_i`` the eigenvalues of ``A``) and
      ``(d-1)(nu-n)`` zeros; for ``d = 1``, ``x(k+1) = -delta A x(k)``. So the
      loop is unstable iff ``|delta| > rho(A)^-d``, and for ``delta ~ U(-s,
      s)`` the unstable share is ``max(0, 1 - rho(A)^-d / s)``. Checked: the
      poles against numpy's eigenvalues (an optimal matching, tolerance
      ``POLE_TOL``), every sample's verdict, and the share within
      ``Z_TOL`` binomial standard errors ``sqrt(P (1-P) / S)``.
    - *Noise gain.* Under ``B X C = I`` on the nominal plant ``y(k+d) = -C
      A^d v(k)`` (state noise) or ``-C A^d C^+ v(k)`` (output noise): white,
      so the noise gain is ``||C A^d||_F^2`` (``||C A||_F^2`` for ``d = 1``,
      the issue's quantity: it is the state-noise gain) or ``||C A^d
      C^+||_F^2``. Checked against the Lyapunov solution to 1e-9 (relative),
      and the Monte Carlo mean of ``||y(k)||^2 / sigma^2`` over the ``S`` i.i.d.
      samples ``k >= d`` of all runs within ``Z_TOL`` standard errors; the
      standard error is exact, ``sqrt(2 tr(P^2) / S)`` with ``P = F^T F`` for
      ``y = F v`` (the variance of a Gaussian quadratic form).
    - *Every other stable loop* (MPC, the tank) with spectral radius below
      0.9: the Monte Carlo noise gain against the Lyapunov solution within
      ``Z_TOL`` standard errors of the mean of the runs' means (independent
      runs, burn-in ``BURN_IN`` steps: the start's bias ~``0.9^(2 BURN_IN)``).

Exit code 0 when every check passes, 1 otherwise, 2 on bad input. Writes
``robustness.csv``, ``robustness.md`` and ``robustness.png`` to ``--out``.

Run: ``python comparisons/robustness.py [--quick] [--samples S] [--plant FILE] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from perfect_control import MPC, PerfectControl, Plant, h_inverse, least_squares_inverse, paper_example, sigma_inverse
from perfect_control.analysis.mismatch import (
    LinearFeedback,
    closed_loop_matrix,
    linear_feedback,
    noise_gain,
    noise_rollout,
    steady_output,
)
from perfect_control.analysis.verdicts import Check, check_table, exit_code
from perfect_control.core.examples import quadruple_tank
from perfect_control.core.inverses import numerical_rank
from perfect_control.core.random_plants import theorem_plant
from perfect_control.errors import PerfectControlError
from perfect_control.io.atomic import atomic_write
from perfect_control.io.plant_files import load_plant
from perfect_control.plotting import save_figure
from perfect_control.tables import format_table, markdown_table, write_csv

SEED = 12
#: Relative elementwise mismatch levels.
EPS_LEVELS = (0.01, 0.03, 0.1, 0.3)
#: The level at which the noise gain under mismatch is reported.
NOISE_EPS = 0.1
#: Half-widths s of delta ~ U(-s, s); the plant's own threshold rho(A)^-d times SPREAD_FACTOR is added.
SCALAR_SPREADS = (0.1, 0.5)
SPREAD_FACTOR = 2.0
#: Tolerance of a Monte Carlo estimate, in standard errors: a false alarm has probability 6e-5 for a fresh seed.
Z_TOL = 4.0
#: Matched poles: the zero poles of a nilpotent block of size m <= n + (d-1) nu are computed with a spread of
#: about (eps ||A_cl||)^(1/m); m is at most 2 here (1e-8), the simple non-zero poles are accurate to ~1e-15.
POLE_TOL = 1e-6
#: |B X C - I| below this: the Theorem-2 closed forms apply to this inverse (rounding of the product).
BXC_TOL = 1e-9
#: Lyapunov noise gain against its closed form, relative: the solver's rounding.
LYAPUNOV_RTOL = 1e-9
#: Loops whose MC noise gain is checked against Lyapunov: spectral radius below this (the burn-in forgets the start).
NOISE_CHECK_RHO = 0.9
BURN_IN = 50
RMS_STEPS = 40
Y_REF = 1.0



@dataclass(frozen=True)
class Budget:
    samples: int
    eps_levels: tuple[float, ...]
    noise_runs: int
    noise_steps: int


FULL = Budget(samples=200, eps_levels=EPS_LEVELS, noise_runs=200, noise_steps=250)
QUICK = Budget(samples=30, eps_levels=(NOISE_EPS, 0.3), noise_runs=80, noise_steps=120)


@dataclass(frozen=True)
class Case:
    label: str
    plant: Plant
    x0: np.ndarray


class NotApplicable(Exception):
    """This controller does not exist for this plant (the message says why)."""


# ------------------------------------------------------------------ controllers: one entry each
def _law(plant: Plant, rng: np.random.Generator) -> LinearFeedback:
    return linear_feedback(PerfectControl(plant))


def _needs_wide(plant: Plant) -> None:
    r = numerical_rank(plant.CB)
    if r != plant.ny or plant.nu == plant.ny:
        raise NotApplicable(
            f"rank CB = {r}, nu = {plant.nu}, ny = {plant.ny}: needs rank CB = ny < nu (else no freedom)"
        )


def _h(plant: Plant, rng: np.random.Generator) -> LinearFeedback:
    _needs_wide(plant)
    s = np.linalg.svd(plant.CB, compute_uv=False)
    H = rng.standard_normal((plant.nu - plant.ny, plant.ny)) / s.min()  # as large as the entries of S^-1
    return linear_feedback(PerfectControl(plant, inverse=h_inverse(plant.CB, H)))


def _sigma(plant: Plant, rng: np.random.Generator) -> LinearFeedback:
    _needs_wide(plant)
    beta = rng.standard_normal((plant.nu, plant.ny))
    return linear_feedback(PerfectControl(plant, inverse=sigma_inverse(plant.CB, beta)))


def _least_squares(plant: Plant, rng: np.random.Generator) -> LinearFeedback:
    r = numerical_rank(plant.CB)
    if r >= min(plant.nu, plant.ny):
        raise NotApplicable(f"rank CB = {r} = min(nu, ny): the H-/sigma-inverses cover it (or it is unique)")
    W = rng.standard_normal((plant.nu, plant.ny)) / np.linalg.norm(plant.CB, 2)
    return linear_feedback(PerfectControl(plant, inverse=least_squares_inverse(plant.CB, W)))


def _mpc(horizon: int, R: float) -> Callable[[Plant, np.random.Generator], LinearFeedback]:
    def build(plant: Plant, rng: np.random.Generator) -> LinearFeedback:
        return linear_feedback(MPC(plant, horizon, Q=1.0, R=R, R_delta=0.0))

    return build


@dataclass(frozen=True)
class Controller:
    name: str
    build: Callable[[Plant, np.random.Generator], LinearFeedback]
    law: bool  # a perfect control law: the Theorem-2 closed forms apply when B X C = I


CONTROLLERS = (
    Controller("law M^+", _law, True),
    Controller("law H-inverse", _h, True),
    Controller("law sigma-inverse", _sigma, True),
    Controller("law LS inverse", _least_squares, True),
    Controller("MPC N=5 R=1e-3", _mpc(5, 1e-3), False),
    Controller("MPC N=20 R=1", _mpc(20, 1.0), False),
)


# ------------------------------------------------------------------ plants and perturbations
def cases() -> list[Case]:
    out = [Case(f"paper-{n.lower()}", *paper_example(n)) for n in "ABC"]
    wide = theorem_plant(np.random.default_rng(2), 2, 3, 2, delay=2)
    out.append(Case("wide n=ny=2<nu=3", Plant(wide.A, wide.B, wide.C, 2, name="wide"), np.array([1.0, -1.0])))
    tank = quadruple_tank()
    out.append(Case("quadruple tank (NMP)", tank, np.random.default_rng(3).standard_normal(tank.n)))
    return out


def file_case(path: str) -> Case:
    spec = load_plant(path)
    return Case(spec.plant.name or str(path), spec.plant, np.asarray(spec.x0, dtype=float))


def elementwise(plant: Plant, rng: np.random.Generator, eps: float) -> Plant:
    A = plant.A * (1.0 + eps * rng.standard_normal(plant.A.shape))
    B = plant.B * (1.0 + eps * rng.standard_normal(plant.B.shape))
    return Plant(A, B, plant.C, plant.delay)


def scalar(plant: Plant, delta: float) -> Plant:
    return Plant(plant.A, (1.0 + delta) * plant.B, plant.C, plant.delay)


def threshold(plant: Plant) -> float:
    """``rho(A)^-d``: under Theorem 2 the law's loop is unstable iff ``|delta|`` exceeds it."""
    rho = float(np.abs(np.linalg.eigvals(plant.A)).max())
    return rho ** (-plant.delay) if rho > 0 else float("inf")


def scalar_poles(plant: Plant, delta: float) -> np.ndarray:
    """The closed form: the n d roots of ``lambda^d = -delta mu^d`` and ``(d-1)(nu-n)`` zeros."""
    d = plant.delay
    mu = np.linalg.eigvals(plant.A).astype(complex)
    roots = np.abs(delta) ** (1.0 / d) * np.exp(1j * (np.angle(-delta + 0j) + 2 * np.pi * np.arange(d)) / d)
    return np.concatenate([np.outer(mu, roots).ravel(), np.zeros((d - 1) * (plant.nu - plant.n), dtype=complex)])


def pole_error(computed: np.ndarray, predicted: np.ndarray) -> float:
    """The largest distance of an optimal one-to-one matching of the two pole sets."""
    cost = np.abs(computed[:, None] - predicted[None, :])
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].max())


# ------------------------------------------------------------------ one controller on one plant
@dataclass
class Result:
    case: str
    controller: str
    note: str = ""
    rho_nominal: float = float("nan")
    gain_state: float = float("nan")
    gain_output: float = float("nan")
    unstable: dict = field(default_factory=dict)  # eps -> share
    rho_median: dict = field(default_factory=dict)
    offset: dict = field(default_factory=dict)  # eps -> median over the stable loops
    rms: dict = field(default_factory=dict)
    gain_mismatch: float = float("nan")
    scalar_unstable: dict = field(default_factory=dict)  # s -> share
    scalar_rhos: dict = field(default_factory=dict)  # s -> (deltas, rhos)
    closed_form: bool = False
    pole_error: float = float("nan")
    verdict_mismatches: int = 0
    mc_state: tuple = ()  # (estimate, standard error, kind)
    mc_output: tuple = ()


def _rms(Acl: np.ndarray, Cz: np.ndarray, z0: np.ndarray, d: int) -> float:
    """``sqrt(mean_{k=d..T} ||y(k)||^2)`` of the free loop ``z(k) = A_cl^k z0``."""
    Z = np.empty((RMS_STEPS + 1, z0.size))
    Z[0] = z0
    for k in range(RMS_STEPS):
        Z[k + 1] = Acl @ Z[k]
    return float(np.sqrt(np.mean(np.sum((Z[d:] @ Cz.T) ** 2, axis=1))))


def _mc_gain(f: LinearFeedback, plant: Plant, noise: str, budget: Budget, iid: bool, rng) -> tuple:
    """Monte Carlo noise gain and its standard error (module docstring)."""
    y = noise_rollout(f, plant, budget.noise_steps, budget.noise_runs, rng, noise=noise)
    power = np.sum(y**2, axis=2)  # (steps + 1, runs)
    if iid:  # y(k) = F v(k-d), white from k = d on
        samples = power[plant.delay :].ravel()
        F = -plant.C @ np.linalg.matrix_power(plant.A, plant.delay)
        if noise == "output":
            F = F @ np.linalg.pinv(plant.C)
        P = F.T @ F
        return float(samples.mean()), float(np.sqrt(2 * np.trace(P @ P) / samples.size)), "iid"
    means = power[BURN_IN:].mean(axis=0)
    return float(means.mean()), float(means.std(ddof=1) / np.sqrt(means.size)), "runs"


def study(case: Case, ctrl: Controller, budget: Budget, spreads: tuple[float, ...]) -> Result:
    p = case.plant
    res = Result(case.label, ctrl.name)
    try:
        f = ctrl.build(p, np.random.default_rng([SEED, 1]))
    except NotApplicable as exc:
        res.note = f"n/a: {exc}"
        return res
    Cz = p.augmented().C
    z0 = np.concatenate([case.x0, np.zeros((p.delay - 1) * p.nu)])
    res.rho_nominal = float(np.abs(np.linalg.eigvals(closed_loop_matrix(f))).max())
    res.gain_state = noise_gain(f, noise="state")
    output_ok = numerical_rank(p.C) == p.n
    if output_ok:
        res.gain_output = noise_gain(f, noise="output")
    y_nominal = steady_output(f, np.full(p.ny, Y_REF)) if res.rho_nominal < 1 else None
    r_norm = Y_REF * np.sqrt(p.ny)

    for eps in budget.eps_levels:
        rng = np.random.default_rng([SEED, 2, int(round(eps * 1e6))])  # the same draws for every controller
        rhos, offsets, rmss, gains = [], [], [], []
        for _ in range(budget.samples):
            true = elementwise(p, rng, eps)
            Acl = closed_loop_matrix(f, true)
            rho = float(np.abs(np.linalg.eigvals(Acl)).max())
            rhos.append(rho)
            if rho < 1:
                if y_nominal is not None:
                    offsets.append(np.linalg.norm(steady_output(f, np.full(p.ny, Y_REF), true) - y_nominal) / r_norm)
                rmss.append(_rms(Acl, Cz, z0, p.delay))
                if eps == NOISE_EPS:
                    gains.append(noise_gain(f, true, "state"))
        rhos = np.array(rhos)
        res.unstable[eps] = float(np.mean(rhos > 1))
        res.rho_median[eps] = float(np.median(rhos))
        res.offset[eps] = float(np.median(offsets)) if offsets else float("nan")
        res.rms[eps] = float(np.median(rmss)) if rmss else float("nan")
        if gains:
            res.gain_mismatch = float(np.median(gains))

    res.closed_form = ctrl.law and bool(p.diagnose().theorem_conditions) and _bxc_is_identity(f, p)
    worst, mismatched = 0.0, 0
    rho_A_thr = threshold(p)
    for s in spreads:
        rng = np.random.default_rng([SEED, 3, int(round(s * 1e6))])
        deltas = rng.uniform(-s, s, budget.samples)
        rhos = []
        for delta in deltas:
            Acl = closed_loop_matrix(f, scalar(p, delta))
            poles = np.linalg.eigvals(Acl)
            rho = float(np.abs(poles).max())
            rhos.append(rho)
            if res.closed_form:
                worst = max(worst, pole_error(poles, scalar_poles(p, delta)))
                mismatched += (rho > 1) != (abs(delta) > rho_A_thr)
        res.scalar_unstable[s] = float(np.mean(np.array(rhos) > 1))
        res.scalar_rhos[s] = (deltas, np.array(rhos))
    if res.closed_form:
        res.pole_error, res.verdict_mismatches = worst, int(mismatched)

    if res.rho_nominal < NOISE_CHECK_RHO or res.closed_form:
        rng = np.random.default_rng([SEED, 4])
        res.mc_state = _mc_gain(f, p, "state", budget, res.closed_form, rng)
        if output_ok:
            res.mc_output = _mc_gain(f, p, "output", budget, res.closed_form, rng)
    return res


def _bxc_is_identity(f: LinearFeedback, p: Plant) -> bool:
    """``B X C = I`` for the controller's inverse ``X``, read from its reference gain ``G = X``."""
    return float(np.abs(p.B @ f.G @ p.C - np.eye(p.n)).max()) <= BXC_TOL


# ------------------------------------------------------------------ checks against the closed forms
def _share_check(case: Case, res: Result, s: float, samples: int) -> Check:
    P = max(0.0, 1.0 - threshold(case.plant) / s)
    tol = Z_TOL * np.sqrt(P * (1 - P) / samples)
    got = res.scalar_unstable[s]
    return Check(
        f"{case.label} / {res.controller}",
        f"scalar U(-{s:.3g}, {s:.3g}): unstable share = max(0, 1 - rho(A)^-d / s)",
        f"{P:.3f} +- {tol:.3f}",
        f"{got:.3f}",
        abs(got - P) <= tol,
    )


def _gain_checks(case: Case, res: Result, noise: str) -> list[Check]:
    p = case.plant
    mc = res.mc_state if noise == "state" else res.mc_output
    if not mc:
        return []
    lyap = res.gain_state if noise == "state" else res.gain_output
    subject, out = f"{case.label} / {res.controller}", []
    estimate, se, kind = mc
    if kind == "iid":
        F = p.C @ np.linalg.matrix_power(p.A, p.delay)
        power = "A" if p.delay == 1 else f"A^{p.delay}"
        name = f"||C {power}||_F^2" if noise == "state" else f"||C {power} C^+||_F^2"
        if noise == "output":
            F = F @ np.linalg.pinv(p.C)
        closed = float(np.linalg.norm(F) ** 2)
        rel = abs(lyap - closed) / closed
        out.append(
            Check(
                subject,
                f"{noise} noise gain (Lyapunov) = {name}",
                f"{closed:.6g} (rel {LYAPUNOV_RTOL:g})",
                f"{lyap:.6g} (rel {rel:.1e})",
                rel <= LYAPUNOV_RTOL,
            )
        )
        out.append(
            Check(
                subject,
                f"{noise} noise gain (Monte Carlo, i.i.d. samples) = {name}",
                f"{closed:.5g} +- {Z_TOL * se:.2g}",
                f"{estimate:.5g}",
                abs(estimate - closed) <= Z_TOL * se,
            )
        )
    else:
        out.append(
            Check(
                subject,
                f"{noise} noise gain (Monte Carlo, run means) = Lyapunov",
                f"{lyap:.5g} +- {Z_TOL * se:.2g}",
                f"{estimate:.5g}",
                abs(estimate - lyap) <= Z_TOL * se,
            )
        )
    return out


def checks_for(case: Case, res: Result, spreads: tuple[float, ...], samples: int) -> list[Check]:
    out: list[Check] = []
    if res.note:
        return out
    subject = f"{case.label} / {res.controller}"
    if res.closed_form:
        out.append(
            Check(
                subject,
                "scalar mismatch: poles = roots of lambda^d = -delta mu^d, and zeros",
                f"<= {POLE_TOL:g}",
                f"max error {res.pole_error:.1e}",
                res.pole_error <= POLE_TOL,
            )
        )
        out.append(
            Check(
                subject,
                "scalar mismatch: unstable iff |delta| > rho(A)^-d, every sample",
                "0 disagree",
                f"{res.verdict_mismatches} disagree",
                res.verdict_mismatches == 0,
            )
        )
        out += [_share_check(case, res, s, samples) for s in spreads]
    out += _gain_checks(case, res, "state") + _gain_checks(case, res, "output")
    if case.plant.name == "quadruple-tank-nmp" and res.controller == "law M^+":
        out.append(
            Check(
                subject,
                "nominal loop unstable: its pole is the transmission zero 1.0673",
                "1.0673",
                f"{res.rho_nominal:.5g}",
                abs(res.rho_nominal - 1.0673) <= 5e-5,
            )
        )
    return out


# ------------------------------------------------------------------ tables and figure
def _g(v: float, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "-"
    if np.isinf(v):
        return "inf"
    return f"{v:.{digits}g}"


def elementwise_table(results: list[Result], budget: Budget) -> tuple[list[str], list[list[str]]]:
    levels = " / ".join(f"{e:g}" for e in budget.eps_levels)
    at = f"(eps {NOISE_EPS:g})"
    heads = ["plant", "controller", "rho nominal", "gain x", "gain y", f"unstable, eps = {levels}"]
    heads += [f"offset {at}", f"RMS {at}", f"gain x {at}"]
    rows = []
    for r in results:
        if r.note:
            continue
        rows.append(
            [r.case, r.controller, _g(r.rho_nominal), _g(r.gain_state, 4), _g(r.gain_output, 4)]
            + [" / ".join(f"{r.unstable[e]:.0%}" for e in budget.eps_levels)]
            + [_g(r.offset.get(NOISE_EPS, np.nan)), _g(r.rms.get(NOISE_EPS, np.nan)), _g(r.gain_mismatch, 4)]
        )
    return heads, rows


def not_built_table(results: list[Result]) -> tuple[list[str], list[list[str]]]:
    return ["plant", "controller", "not built: why"], [
        [r.case, r.controller, r.note.removeprefix("n/a: ")] for r in results if r.note
    ]


def scalar_table(results: list[Result], spreads_of: dict[str, tuple]) -> tuple[list[str], list[list[str]]]:
    heads = ["plant", "controller", "rho(A)^-d", "unstable share, delta ~ U(-s, s)", "closed form", "pole error"]
    rows = []
    for r in results:
        if r.note:
            continue
        spreads = spreads_of[r.case]
        shares = ", ".join(f"s={s:.3g}: {r.scalar_unstable[s]:.0%}" for s in spreads)
        rows.append(
            [
                r.case,
                r.controller,
                _g(spreads_of[r.case + " thr"], 4),
                shares,
                "yes (B X C = I)" if r.closed_form else "no",
                _g(r.pole_error, 2) if r.closed_form else "-",
            ]
        )
    return heads, rows


def plot(cases_: list[Case], results: list[Result], budget: Budget, spreads_of: dict):
    """Per plant: the unstable share against eps (top), the spectral radius against delta (bottom)."""
    from matplotlib.figure import Figure

    colour = {c.name: f"C{i}" for i, c in enumerate(CONTROLLERS)}
    n = len(cases_)
    fig = Figure(figsize=(3.3 * n, 6.6))
    axes = fig.subplots(2, n, squeeze=False)
    for j, case in enumerate(cases_):
        top, bottom = axes[0][j], axes[1][j]
        s = spreads_of[case.label][-1]
        for r in (x for x in results if x.case == case.label and not x.note):
            c = colour[r.controller]
            top.plot(budget.eps_levels, [r.unstable[e] for e in budget.eps_levels], "o-", color=c, ms=3, lw=1.2)
            deltas, rhos = r.scalar_rhos[s]
            bottom.plot(deltas, rhos, ".", color=c, ms=2)
        if any(r.closed_form for r in results if r.case == case.label):
            grid = np.linspace(-s, s, 401)
            rho_A = float(np.abs(np.linalg.eigvals(case.plant.A)).max())
            bottom.plot(
                grid,
                np.abs(grid) ** (1 / case.plant.delay) * rho_A,
                "k-",
                lw=0.7,
                label="closed form |delta|^(1/d) rho(A)",
            )
            bottom.legend(fontsize="x-small", loc="upper center")
        bottom.axhline(1.0, color="r", lw=0.6)
        top.set_xscale("log")
        top.set_ylim(-0.03, 1.03)
        top.set_title(case.label, fontsize="small")
        top.set_xlabel("elementwise mismatch eps", fontsize="small")
        bottom.set_xlabel("scalar mismatch delta", fontsize="small")
        top.grid(True, alpha=0.3)
        bottom.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("share of unstable loops")
    axes[1][0].set_ylabel("spectral radius of the true loop")
    handles = [axes[0][0].plot([], [], "o-", color=colour[c.name], ms=3, label=c.name)[0] for c in CONTROLLERS]
    fig.legend(handles=handles, loc="upper center", ncol=len(CONTROLLERS), fontsize="small", bbox_to_anchor=(0.5, 0.95))
    fig.suptitle(
        "Model mismatch: the law with several inverses and MPC, built on the nominal plant, run on a perturbed one"
    )
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.86, wspace=0.3, hspace=0.35)  # tight_layout: slow
    return fig


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="robustness", description="Monte Carlo of model mismatch and measurement noise.")
    p.add_argument("--out", default="comparison-output", help="output folder (default: comparison-output/)")
    p.add_argument("--quick", action="store_true", help="fewer samples and levels (for the tests)")
    p.add_argument("--samples", type=int, help="perturbed plants per mismatch level (default 200, quick 30)")
    p.add_argument(
        "--plant", metavar="FILE", help="run on this plant file alone (.toml/.json/.mat/.npz or a built-in name)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the study; 0 if every check passes, 1 otherwise, 2 on bad input."""
    import matplotlib

    matplotlib.use("Agg")
    args = _parser().parse_args(argv)
    budget = QUICK if args.quick else FULL
    if args.samples is not None:
        if args.samples < 10:
            print("robustness: --samples must be at least 10", file=sys.stderr)
            return 2
        budget = Budget(args.samples, budget.eps_levels, budget.noise_runs, budget.noise_steps)
    try:
        case_list = cases() if args.plant is None else [file_case(args.plant)]
    except PerfectControlError as exc:
        print(f"robustness: --plant {args.plant}: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    results, checks, spreads_of = [], [], {}
    for case in case_list:
        thr = threshold(case.plant)
        spreads = (*SCALAR_SPREADS, SPREAD_FACTOR * thr) if np.isfinite(thr) else SCALAR_SPREADS
        spreads_of[case.label], spreads_of[case.label + " thr"] = spreads, thr
        for ctrl in CONTROLLERS:
            res = study(case, ctrl, budget, spreads)
            results.append(res)
            checks += checks_for(case, res, spreads, budget.samples)
    elapsed = time.perf_counter() - t0

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t1 = elementwise_table(results, budget)
    t2 = scalar_table(results, spreads_of)
    t3 = check_table(checks, subject="plant / controller")
    t4 = not_built_table(results)
    print(
        f"{budget.samples} perturbed plants per level, seed {SEED}; noise: {budget.noise_runs} runs x "
        f"{budget.noise_steps} steps; {elapsed:.1f} s\n"
    )
    print("Elementwise mismatch A o (1 + eps E), B o (1 + eps E); noise gain E||y||^2 / sigma^2, x: state noise,")
    print("y: output noise (x = C^+ y); offset and RMS: medians over the stable loops")
    print(format_table(*t1))
    print()
    print(format_table(*t4))
    print("\nScalar mismatch B' = (1 + delta) B")
    print(format_table(*t2))
    print()
    print(format_table(*t3))

    csv_heads = ["plant", "controller", "note", "rho_nominal", "noise_gain_state", "noise_gain_output"]
    csv_heads += [f"unstable_eps_{e:g}" for e in budget.eps_levels] + [f"offset_eps_{e:g}" for e in budget.eps_levels]
    csv_heads += [f"rms_eps_{e:g}" for e in budget.eps_levels] + [f"noise_gain_state_eps_{NOISE_EPS:g}"]
    csv_heads += ["scalar_spreads", "scalar_unstable", "closed_form", "pole_error"]
    rows = []
    for r in results:
        spreads = spreads_of[r.case]
        rows.append(
            [r.case, r.controller, r.note, r.rho_nominal, r.gain_state, r.gain_output]
            + [r.unstable.get(e, np.nan) for e in budget.eps_levels]
            + [r.offset.get(e, np.nan) for e in budget.eps_levels]
            + [r.rms.get(e, np.nan) for e in budget.eps_levels]
            + [
                r.gain_mismatch,
                " ".join(f"{s:.6g}" for s in spreads),
                " ".join(f"{r.scalar_unstable.get(s, np.nan):.6g}" for s in spreads),
                r.closed_form,
                r.pole_error,
            ]
        )
    write_csv(out / "robustness.csv", csv_heads, rows)
    md = [
        "# Robustness: model mismatch and measurement noise",
        "",
        "## Elementwise mismatch",
        "",
        markdown_table(*t1),
        "",
        markdown_table(*t4),
        "",
        "## Scalar mismatch",
        "",
        markdown_table(*t2),
        "",
        "## Checks",
        "",
        markdown_table(*t3),
        "",
    ]
    with atomic_write(out / "robustness.md") as fh:
        fh.write("\n".join(md))
    save_figure(plot(case_list, results, budget, spreads_of), out / "robustness.png")
    print(f"\nwrote {out}/robustness.csv, robustness.md, robustness.png")
    return exit_code(checks)


if __name__ == "__main__":
    sys.exit(main())
