"""Benchmarks: the package against the tools a user would pick instead, as ratios measured in one run.

Run from the repository root::

    python benchmarks/run.py             # the full run, writes benchmarks/results-latest.md (not tracked)
    python benchmarks/run.py --out benchmarks/RESULTS.md   # the same, updating the tracked report
    python benchmarks/run.py --quick     # smoke run: every row a few times, agreement checked
    python benchmarks/run.py --only mpc  # cases whose title contains "mpc"

Cases, on the paper's example C and on a random plant n = 20, nu = 30,
ny = 25, rank CB = 20, d = 4 (see ``benchmarks/README.md``):

1. the closed-form law per step against a bare numpy product with the same
   precomputed gain; ``simulate_batch`` against looping ``simulate``;
2. the one-step QP per step: ``OneStepQP`` with every available solver,
   against a bare OSQP loop, ``qpsolvers.solve_qp`` afresh and CVXPY;
3. MPC per step, N = 5, 20, 50, cost ``||y||^2 + 1e-3 ||u||^2``,
   ``|u| <= 0.05``: ``MPC`` sparse and condensed against bare OSQP loops on
   the same QPs, CVXPY and do-mpc.

Every row runs its own closed loop and reports max |Δu| against the case's
reference trajectory (an independent oracle: numpy's pinv for the law and the
one-step QP, an exact active-set solution of the MPC QP built here with numpy).
The exit status is non-zero when a row crashes or disagrees beyond its
tolerance (a hand-written bare OSQP baseline's disagreement is reported, not
failed); a missed speed target is reported, never an error.
"""

from __future__ import annotations

import os

# Single-threaded BLAS for every row, set before numpy loads: on a shared machine BLAS threads compete
# with other processes, which makes the small products of these cases slower and noisier. With one thread
# the ratios compare algorithms, not thread scheduling. An explicit setting in the environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import cProfile
import io
import math
import pstats
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import harness
import numpy as np
import peers
import speed_grid
from harness import Case, CaseResult, Row, Setup, Target

import perfect_control as pc
from perfect_control.core.random_plants import random_plant
from perfect_control.io.atomic import atomic_write
from perfect_control.mpc.controller import MPC
from perfect_control.qp.one_step import OneStepQP
from perfect_control.qp.one_step_problem import build_one_step_qp as build_qp

HERE = Path(__file__).resolve().parent

# --------------------------------------------------------------------------- tolerances, as data
#: Agreement tolerances (max |Δu| against the reference trajectory) and why each has its value.
#: Each value is relative to max(1, max |u_ref|) of the case's reference trajectory.
TOLERANCES: dict[str, tuple[float, str]] = {
    "law": (1e-10, "same arithmetic as numpy's pinv oracle up to rounding (gains precomputed differently)"),
    "batch": (1e-10, "same law, batched products instead of one per run: rounding only"),
    "qp-osqp": (
        1e-7,
        "OneStepQP('osqp') agrees with the law to 1e-7 (a checked first pass at eps 1e-4 + polishing, "
        "else eps 1e-10 + polishing)",
    ),
    "qp-peer": (1e-6, "OSQP at the package's accurate settings behind another interface (no polishing guarantee)"),
    "mpc-osqp": (1e-6, "the MPC defaults agree with an exact active-set solution to 1e-6"),
    "mpc-cvxpy": (1e-6, "CVXPY's own QP (states kept as variables) solved by OSQP at the package's accurate settings"),
    "mpc-soft": (
        1e-6,
        "soft output bounds that never bind return the hard solution: one QP (soft_stages='auto') or two "
        "(least violation, then the cost with bounds widened by 1e-6 relative), each to the accurate defaults",
    ),
    "mpc-do-mpc": (
        1e-3,
        "do-mpc's standard setup is not tightened: IPOPT at its defaults (tol 1e-8, bound_relax_factor 1e-8) "
        "stops short of the exact inputs, and the weak input weight 1e-3 turns a small KKT error into a large "
        "input error",
    ),
}

U_BOUND = 0.05
R_WEIGHT = 1e-3


# --------------------------------------------------------------------------- plants and episodes
def plants() -> list[tuple[str, pc.Plant, np.ndarray]]:
    """Example C and the seeded random plant n = 20, nu = 30, ny = 25, d = 4 (rank CB = 20)."""
    plant_c, x0_c = pc.paper_example("C")
    rng = np.random.default_rng(20240606)
    big = random_plant(rng, 20, 30, 25, delay=4)
    rank = big.diagnose().rank_CB
    if rank != 20:
        raise RuntimeError(f"the benchmark's random plant should have rank CB = 20, got {rank}")
    x0_big = rng.standard_normal(20)
    return [("example C", plant_c, x0_c), ("random n=20 nu=30 ny=25 d=4 (rank CB=20)", big, x0_big)]


@dataclass(frozen=True)
class Episode:
    """One closed-loop run: plant, initial state, steps, reference (T, ny) or None, disturbance (steps, n) or None."""

    plant: pc.Plant
    x0: np.ndarray
    steps: int
    y_ref: np.ndarray | None
    disturbance: np.ndarray | None

    def run(self, controller) -> pc.Trajectory:
        return pc.simulate(self.plant, controller, self.x0, self.steps, y_ref=self.y_ref, disturbance=self.disturbance)

    def inputs(self, traj: pc.Trajectory) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        """The controller's arguments ``(x(k), u_past(k), y_ref(k+d))`` along ``traj``, as fresh arrays."""
        d, nu = self.plant.delay, self.plant.nu
        allu = np.vstack([traj.u_history[::-1], traj.u])  # u(-d+1) ... u(steps-1)
        out = []
        for k in range(self.steps):
            x = np.array(traj.x[k])
            up = np.ascontiguousarray(allu[k : k + d - 1][::-1]).reshape(d - 1, nu)
            r = None if self.y_ref is None else np.array(self.y_ref[min(k + d, len(self.y_ref) - 1)])
            out.append((x, up, r))
        return out


class PinvOracle:
    """The law from scratch: ``u = pinv(CB) (y_ref - f)``, ``f = C A x(k+d-1)`` by rolling the plant forward."""

    def __init__(self, plant: pc.Plant) -> None:
        self.X = np.linalg.pinv(plant.C @ plant.B)
        self.CA = plant.C @ plant.A
        self.Sx, self.Su = peers.predicted_state_map(plant)

    def control(self, x, u_past, y_ref):
        f = self.CA @ (self.Sx @ x + self.Su @ u_past.reshape(-1))
        return self.X @ ((0.0 if y_ref is None else y_ref) - f)


def law_episode(plant: pc.Plant, x0: np.ndarray, steps: int, seed: int) -> Episode:
    """A seeded random reference and state disturbance, so every step has work to do (no deadbeat zeros)."""
    rng = np.random.default_rng(seed)
    y_ref = rng.standard_normal((steps + plant.delay + 1, plant.ny))
    w = 0.1 * rng.standard_normal((steps, plant.n))
    return Episode(plant, np.array(x0, dtype=float), steps, y_ref, w)


# --------------------------------------------------------------------------- row builders
def replay_timer(control: Callable, inputs, prepare: Callable[[], None] | None = None) -> Callable[[int], float]:
    """``timed(inner)``: call ``control`` on the recorded arguments, ``inner`` times over; seconds per call."""

    def timed(inner: int) -> float:
        if prepare is not None:
            prepare()
        t0 = time.perf_counter()
        for _ in range(inner):
            for x, up, r in inputs:
                control(x, up, r)
        return (time.perf_counter() - t0) / (inner * len(inputs))

    return timed


def max_delta(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) if np.size(a) else 0.0


def controller_row(
    name: str,
    build: Callable[[], object],
    episode: Episode,
    reference: pc.Trajectory,
    inputs,
    tolerance: str | tuple[float, str],
    baseline: str | None = None,
    target: Target | None = None,
    note: Callable[[object], str] | None = None,
    prepare_name: str | None = None,
    required: bool = True,
    judged: bool = True,
) -> Row:
    """A row whose contender is a controller: own closed loop for agreement, replay of ``inputs`` for timing."""
    tol, reason = tolerance_for(tolerance, reference.u)

    def setup() -> Setup:
        ctrl = build()
        prepare = getattr(ctrl, prepare_name) if prepare_name else None
        t0 = time.perf_counter()
        traj = episode.run(ctrl)
        estimate = (time.perf_counter() - t0) / episode.steps
        agreement = max_delta(traj.u, reference.u)
        timed = replay_timer(ctrl.control, inputs, prepare)
        return Setup(timed, agreement, len(inputs), note=note(ctrl) if note else "", estimate=estimate)

    return Row(name, setup, tol, reason, baseline, target, required, judged)


def tolerance_for(tolerance: str | tuple[float, str], u_ref: np.ndarray) -> tuple[float, str]:
    """An absolute tolerance on max |Δu|: the relative one (a key of TOLERANCES, or a pair) × max(1, max |u_ref|)."""
    rel, reason = TOLERANCES[tolerance] if isinstance(tolerance, str) else tolerance
    scale = max(1.0, float(np.max(np.abs(u_ref), initial=0.0)))
    return rel * scale, reason


# --------------------------------------------------------------------------- case 1: the law
class _GainProduct:
    """``u = G @ [x; vec(u_past); y_ref]``: the bare product, as a controller for the closed-loop check."""

    def __init__(self, G: np.ndarray) -> None:
        self.G = G

    def control(self, x, u_past, y_ref):
        return self.G @ np.concatenate((x, u_past.reshape(-1), y_ref))


class _ThreeProducts:
    """``u = Kx @ x + Ku @ vec(u_past) + X @ y_ref`` with the law's own precomputed gains."""

    def __init__(self, law: pc.PerfectControl) -> None:
        self.Kx, self.Ku, self.X = law.state_gain, law.history_gain, law.reference_gain

    def control(self, x, u_past, y_ref):
        return self.Kx @ x + self.Ku @ u_past.ravel() + self.X @ y_ref


def law_case(label: str, plant: pc.Plant, x0: np.ndarray, steps: int) -> Case:
    episode = law_episode(plant, x0, steps, seed=1)
    reference = episode.run(PinvOracle(plant))
    inputs = episode.inputs(reference)
    law = pc.PerfectControl(plant)
    G = law.gain
    zs = [np.concatenate((x, up.reshape(-1), r)) for x, up, r in inputs]

    def bare_setup() -> Setup:
        traj = episode.run(_GainProduct(G))

        def timed(inner: int) -> float:
            t0 = time.perf_counter()
            for _ in range(inner):
                for z in zs:
                    G @ z
            return (time.perf_counter() - t0) / (inner * len(zs))

        return Setup(timed, max_delta(traj.u, reference.u), len(zs), note="z = [x; vec(u_past); y_ref] prebuilt")

    rows = [
        controller_row(
            "PerfectControl.control",
            lambda: pc.PerfectControl(plant),
            episode,
            reference,
            inputs,
            "law",
            "bare G @ z",
            Target("<=", 3.0),
        ),
        Row("bare G @ z", bare_setup, *tolerance_for("law", reference.u)),
        controller_row(
            "bare Kx@x + Ku@vec(u_past) + X@y_ref",
            lambda: _ThreeProducts(law),
            episode,
            reference,
            inputs,
            "law",
            "bare G @ z",
            note=lambda c: "three products with the law's gains (no target)",
        ),
    ]
    return Case(
        f"Law per step — {label}",
        plant.name or label,
        "step",
        rows,
        notes=(
            f"{steps} steps of a closed loop with a seeded random reference and state disturbance; "
            "each row replays the same recorded (x, u_past, y_ref) arguments.",
        ),
    )


def batch_case(label: str, plant: pc.Plant, batch: int, steps: int) -> Case:
    rng = np.random.default_rng(2)
    X0 = rng.standard_normal((batch, plant.n))
    y_ref = rng.standard_normal(plant.ny)
    oracle = PinvOracle(plant)
    ref_u = np.stack([pc.simulate(plant, oracle, x0, steps, y_ref=y_ref).u for x0 in X0])
    law = pc.PerfectControl(plant)
    units = batch * steps

    def batched() -> Setup:
        bt = pc.simulate_batch(plant, law, X0, steps, y_ref=y_ref)

        def timed(inner: int) -> float:
            t0 = time.perf_counter()
            for _ in range(inner):
                pc.simulate_batch(plant, law, X0, steps, y_ref=y_ref)
            return (time.perf_counter() - t0) / (inner * units)

        return Setup(timed, max_delta(bt.u, ref_u), units, note=f"{batch} initial states × {steps} steps at once")

    def looped() -> Setup:
        u = np.stack([pc.simulate(plant, law, x0, steps, y_ref=y_ref).u for x0 in X0])

        def timed(inner: int) -> float:
            t0 = time.perf_counter()
            for _ in range(inner):
                for x0 in X0:
                    pc.simulate(plant, law, x0, steps, y_ref=y_ref)
            return (time.perf_counter() - t0) / (inner * units)

        return Setup(timed, max_delta(u, ref_u), units, note=f"simulate() once per initial state ({batch} runs)")

    rows = [
        Row("simulate_batch", batched, *tolerance_for("batch", ref_u)),
        Row(
            "loop of simulate",
            looped,
            *tolerance_for("batch", ref_u),
            baseline="simulate_batch",
            target=Target(">=", 50.0),
        ),
    ]
    return Case(
        f"Batched simulation — {label}",
        plant.name or label,
        "plant-step",
        rows,
        notes=(f"{batch} seeded initial states, {steps} steps, constant seeded reference; time per plant-step.",),
    )


#: The bare loop at the package's first-pass settings, for information: what the first pass alone costs
#: without the checks that make it safe (and without the accurate pass that a refused answer gets).
BARE_FIRST_PASS = "bare OSQP at the first-pass settings"
BARE_FIRST_PASS_NOTE = "eps 1e-4 + polish, unchecked"


# --------------------------------------------------------------------------- case 2: the one-step QP
def _records_note(ctrl) -> str:
    hist = getattr(ctrl, "history", None)
    if not hist:
        return ""
    its = [r.iterations for recs in hist for r in recs if r.iterations is not None]
    return f"median {int(np.median(its))} iterations" if its else ""


def one_step_case(label: str, plant: pc.Plant, x0: np.ndarray, steps: int, quick: bool) -> Case:
    episode = law_episode(plant, x0, steps, seed=3)
    reference = episode.run(PinvOracle(plant))
    inputs = episode.inputs(reference)
    rows: list[Row] = []
    stage = build_qp(plant, "min-norm").stages[0]

    def package(solver: str) -> Callable[[], object]:
        def build():
            return OneStepQP(plant, "min-norm", solver=solver, keep_history=True)  # its iterations, for the note

        return build

    def bare(settings: dict | None = None) -> Callable[[], object]:
        def build():
            base, rows_, row_map = peers.one_step_affine(stage)
            P, A = stage.problem.P, stage.problem.A
            return peers.BareOSQP(P, A, base, rows_, row_map, "one-step", plant.nu, settings=settings)

        return build

    rows.append(
        controller_row(
            'OneStepQP("osqp")',
            package("osqp"),
            episode,
            reference,
            inputs,
            "qp-osqp",
            "bare OSQP",
            Target("<=", 1.5),
            note=_records_note,
        )
    )
    rows.append(
        controller_row(
            "bare OSQP",
            bare(),
            episode,
            reference,
            inputs,
            "qp-osqp",
            note=lambda c: f"OSQP API: update + solve; mean {c.iterations // max(c.solves, 1)} iterations",
        )
    )
    rows.append(
        controller_row(
            BARE_FIRST_PASS,
            bare(peers.first_pass_settings()),
            episode,
            reference,
            inputs,
            "qp-osqp",
            "bare OSQP",
            note=lambda c: f"{BARE_FIRST_PASS_NOTE}; mean {c.iterations // max(c.solves, 1)} iterations",
            judged=False,
        )
    )
    try:
        from perfect_control.solvers import available_solvers, expected_accuracy
    except ImportError:
        names = []
    else:
        names = [s for s in available_solvers() if s != "osqp"]
    for s in names:
        acc = expected_accuracy(s)
        tol = (acc.value, f"{s}: the package's expected accuracy (solvers.EXPECTED_ACCURACY): {acc.reason}")
        rows.append(
            controller_row(
                f'OneStepQP("{s}")',
                package(s),
                episode,
                reference,
                inputs,
                tol,
                "bare OSQP",
                note=_records_note,
                required=False,
            )
        )
    rows.append(
        controller_row(
            "qpsolvers.solve_qp afresh (osqp)",
            lambda: peers.SolveQPAfresh(stage, "osqp"),
            episode,
            reference,
            inputs,
            "qp-peer",
            'OneStepQP("osqp")',
            Target(">=", 10.0),
            note=lambda c: "OSQP set up and solved from scratch every step",
        )
    )
    prob = build_qp(plant, "min-norm")
    rows.append(
        controller_row(
            "CVXPY + Parameters (OSQP)",
            lambda: peers.CvxpyMinNorm(prob.G, stage.l_map),
            episode,
            reference,
            inputs,
            "qp-peer",
            'OneStepQP("osqp")',
            Target(">=", 10.0),
            note=lambda c: "min ||u||² s.t. G u = b(Parameter)",
        )
    )
    return Case(
        f"One-step QP per step — {label}",
        plant.name or label,
        "step",
        rows,
        notes=(
            f"Minimum-norm formulation min ||u||² s.t. G u = F⁺ r (M = CB = F G), no bounds; {steps} steps, "
            "seeded random reference and state disturbance; reference trajectory: numpy pinv law.",
            "Rows other than osqp have no target: they show what each solver costs behind the same controller.",
        ),
    )


# --------------------------------------------------------------------------- case 3: MPC
def mpc_episode(plant: pc.Plant, x0: np.ndarray, steps: int, sigma: float, seed: int) -> Episode:
    rng = np.random.default_rng(seed)
    w = sigma * rng.standard_normal((steps, plant.n))
    return Episode(plant, np.array(x0, dtype=float), steps, None, w)


#: Disturbance size per plant, chosen so that the bounds |u| <= 0.05 are active in a good share of steps
#: (example C needs a large one: y(k+d) sees x(k) only through A^d, whose eigenvalues are ~0.3^3).
MPC_DISTURBANCE = {"example C": (6.0, 1.0), "random": (0.05, 0.0)}  # (sigma, x0 scale)


def mpc_case(label: str, plant: pc.Plant, x0: np.ndarray, N: int, steps: int) -> Case:
    key = "example C" if label == "example C" else "random"
    sigma, scale = MPC_DISTURBANCE[key]
    episode = mpc_episode(plant, scale * np.asarray(x0), steps, sigma, seed=4)
    oracle = peers.ExactMPC(plant, N, R_WEIGHT, U_BOUND)
    reference = episode.run(oracle)
    inputs = episode.inputs(reference)
    share_first = float(np.mean(oracle.first_active))
    share_any = float(np.mean(oracle.any_active))

    built: dict[str, object] = {}

    def mpc_object(formulation: str):
        """One MPC per formulation: the package's row runs it, the bare row reuses its QP matrices."""
        if formulation not in built:
            built[formulation] = MPC(
                plant,
                N,
                Q=1.0,
                R=R_WEIGHT,
                R_delta=0.0,
                u_min=-U_BOUND,
                u_max=U_BOUND,
                formulation=formulation,
                solver="osqp",
            )
        return built[formulation]

    def package(formulation: str) -> Callable[[], object]:
        return lambda: mpc_object(formulation)

    def bare(formulation: str, settings: dict | None = None) -> Callable[[], object]:
        def build():
            qp = mpc_object(formulation).qp  # the very matrices the package's row solves
            pr = qp.problem
            return peers.BareOSQP(
                pr.P, pr.A, qp.base, qp.rows, qp.row_map, "mpc", plant.nu, horizon=N, ny=plant.ny, settings=settings
            )

        return build

    default = "sparse"
    try:
        default = MPC(plant, N, Q=1.0, R=R_WEIGHT, R_delta=0.0, u_min=-U_BOUND, u_max=U_BOUND).formulation
    except pc.PerfectControlError:  # the row itself will report the error
        pass
    mpc_default = f"MPC {default}"

    def mpc_note(c) -> str:
        rec = getattr(getattr(c, "last_plan", None), "record", None)
        return f"last solve {rec.iterations} iterations" if rec is not None and rec.iterations is not None else ""

    rows = [
        controller_row(
            f"MPC {f}",
            package(f),
            episode,
            reference,
            inputs,
            "mpc-osqp",
            f"bare OSQP, {f} QP",
            Target("<=", 1.5),
            note=lambda c, f=f: ("formulation='auto' picks this; " if f == default else "") + mpc_note(c),
        )
        for f in ("sparse", "condensed")
    ]
    rows += [
        controller_row(
            f"bare OSQP, {f} QP",
            bare(f),
            episode,
            reference,
            inputs,
            "mpc-osqp",
            note=lambda c: f"mean {c.iterations // max(c.solves, 1)} iterations",
            judged=False,  # no acceptance checks: its disagreement is a finding about the baseline, not a failure
        )
        for f in ("sparse", "condensed")
    ]
    rows += [
        controller_row(
            f"{BARE_FIRST_PASS}, {f} QP",
            bare(f, peers.first_pass_settings()),
            episode,
            reference,
            inputs,
            "mpc-osqp",
            f"bare OSQP, {f} QP",
            note=lambda c: f"{BARE_FIRST_PASS_NOTE}; mean {c.iterations // max(c.solves, 1)} iterations",
            judged=False,
        )
        for f in ("sparse", "condensed")
    ]
    rows.append(
        controller_row(
            "CVXPY + Parameters (OSQP)",
            lambda: peers.CvxpyMPC(plant, N, R_WEIGHT, U_BOUND),
            episode,
            reference,
            inputs,
            "mpc-cvxpy",
            mpc_default,
            Target(">=", 10.0),
        )
    )
    rows.append(
        controller_row(
            "do-mpc (IPOPT)",
            lambda: peers.DoMPC(plant, N, R_WEIGHT, U_BOUND),
            episode,
            reference,
            inputs,
            "mpc-do-mpc",
            mpc_default,
            Target(">=", 20.0) if N == 20 else None,
            prepare_name="reset",
        )
    )
    return Case(
        f"MPC per step, N = {N} — {label}",
        plant.name or label,
        "step",
        rows,
        notes=(
            f"Cost Σ ||y(k+d+i)||² + {R_WEIGHT:g} ||u(k+i)||², |u| ≤ {U_BOUND:g}; {steps} steps from "
            f"{scale:g}·x0 with a seeded random state disturbance (σ = {sigma:g}).",
            f"Bounds active: u(k) at a bound in {share_first:.0%} of the steps, some planned input at a bound "
            f"in {share_any:.0%} (reference: the condensed QP built with numpy, solved exactly by DAQP).",
            "The do-mpc target (≥ 20×) is set at N = 20; at other N its ratio is for information.",
        ),
    )


def soft_bounds_case(steps: int) -> Case:
    """OSQP's quadcopter (N = 10) with its state bounds as soft output bounds: one QP a step against two.

    The reference is the hard-bounded MPC's own loop, condensed (its bounds never bind here, so every
    soft variant must return it). Rows: the hard mode, soft with one QP while the hard problem is
    feasible (the default), soft with both stages at every step (the earlier behaviour), and the hard
    mode in the formulation ``"auto"`` does not pick.
    """
    from perfect_control.mpc.examples import osqp_quadcopter

    ex = osqp_quadcopter()
    settings = dict(ex.settings)
    N = settings.pop("horizon")
    episode = Episode(ex.plant, ex.x0, steps, np.tile(ex.y_ref, (steps + 2, 1)), None)

    def build(**kw) -> Callable[[], object]:
        return lambda: MPC(ex.plant, N, **{**settings, **kw})

    reference = episode.run(build(formulation="condensed")())
    inputs = episode.inputs(reference)
    auto = MPC(ex.plant, N, **settings).formulation
    other = "sparse" if auto == "condensed" else "condensed"

    def counts(c) -> str:
        one, two = c.soft_counts["one_qp"], c.soft_counts["two_qp"]
        return f"one QP in {one / max(one + two, 1):.0%} of its {one + two} steps (own loop and timing replays)"

    rows = [
        controller_row(f"MPC hard, {auto}", build(formulation=auto), episode, reference, inputs, "mpc-soft"),
        controller_row(f"MPC hard, {other}", build(formulation=other), episode, reference, inputs, "mpc-soft",
                       f"MPC hard, {auto}", note=lambda c: "the formulation 'auto' does not pick"),
    ]
    for stages in ("auto", "always"):
        rows.append(
            controller_row(
                f"MPC soft, soft_stages={stages!r}, {auto}",
                build(formulation=auto, output_constraints="soft", soft_stages=stages),
                episode,
                reference,
                inputs,
                "mpc-soft",
                f"MPC hard, {auto}",
                Target("<=", 1.5) if stages == "auto" else None,
                note=counts,
            )
        )
    return Case(
        "Soft output bounds — OSQP quadcopter, N = 10",
        ex.plant.name,
        "step",
        rows,
        notes=(
            f"OSQP's quadcopter example (12 states, 4 inputs, its Q = QN, R, bounds), {steps} steps from x0 = 0 "
            "to altitude 1; its state bounds as output bounds (C = I), hard or soft (prioritised). "
            "No output bound binds on this run.",
        ),
    )


# --------------------------------------------------------------------------- profiles of missed targets
def profile_row(case: Case, name: str, top: int = 8) -> list[str]:
    """cProfile of one row's replay: the functions with the largest own time, as Markdown lines."""
    row = next(r for r in case.rows if r.name == name)
    s = row.setup()
    per = s.timed(1) * s.units
    inner = max(1, math.ceil(0.5 / max(per, 1e-9)))
    prof = cProfile.Profile()
    prof.enable()
    s.timed(inner)
    prof.disable()
    stream = io.StringIO()
    stats = pstats.Stats(prof, stream=stream)
    calls = inner * s.units
    entries = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
    lines = [
        f"cProfile of **{name}** ({case.title}), {calls} calls; own time per call "
        "(cProfile inflates Python-level costs):",
        "",
        "| function | own time / call | cumulative / call |",
        "|---|---|---|",
    ]
    for (file, lineno, func), (_cc, _nc, tt, ct, _callers) in entries:
        where = f"{Path(file).name}:{lineno} {func}" if lineno else func
        lines.append(f"| `{where}` | {harness.format_seconds(tt / calls)} | {harness.format_seconds(ct / calls)} |")
    groups: dict[str, float] = {}
    for (file, _lineno, func), (_cc, _nc, tt, _ct, _callers) in stats.stats.items():
        g = _profile_group(file, func)
        groups[g] = groups.get(g, 0.0) + tt
    total = sum(groups.values()) or 1.0
    shares = ", ".join(
        f"{g} {t / total:.0%} ({harness.format_seconds(t / calls)}/call)"
        for g, t in sorted(groups.items(), key=lambda kv: -kv[1])
    )
    lines += ["", f"Own time by where it is spent: {shares}.", ""]
    return lines


_SOLVER_LIBS = ("osqp", "casadi", "daqp", "qpsolvers", "cvxpy", "do_mpc", "scs", "clarabel", "highspy", "proxsuite")


def _profile_group(file: str, func: str) -> str:
    """Where a profiled function lives: the solver libraries, numpy/scipy, the package, or the rest."""
    text = f"{file} {func}"
    if any(f"/{lib}/" in file or f"{lib}." in func or f"{lib}_" in func for lib in _SOLVER_LIBS):
        return "solver libraries"
    if "/perfect_control/" in file:
        return "perfect_control (Python)"
    if "numpy" in text or "scipy" in text:
        return "numpy/scipy"
    if "/benchmarks/" in file:
        return "benchmark loop"
    return "other (Python builtins)"


def findings(case_results: list[CaseResult], profile: bool, log) -> list[str]:
    out: list[str] = []
    for cr in case_results:
        for res in cr.results:
            if res.status == "ok" and not res.agrees:
                out.append(
                    f"- **{cr.case.title}**: {res.row.name} **disagrees** with the reference: max |Δu| = "
                    f"{res.agreement:.2e} > tolerance {res.row.tolerance:.0e} ({res.row.tolerance_reason})."
                    + (
                        ""
                        if res.row.judged
                        else " A hand-written baseline without the package's accuracy checks: reported, not failed."
                    )
                )
            elif res.status == "error":
                out.append(f"- **{cr.case.title}**: {res.row.name} failed: {res.message}")
    for cr in case_results:
        by_name = {r.row.name: r for r in cr.results}
        for res in cr.results:
            if res.target_state != "**missed**":
                continue
            t = res.row.target
            out.append(
                f"- **{cr.case.title}**: {res.row.name} is {res.ratio:.3g}× {res.row.baseline}, target {t}: missed."
            )
            # The package's side of the comparison is the row itself for "within" targets, the baseline otherwise.
            side = res.row.name if t.op == "<=" else res.row.baseline
            if profile and side in by_name and by_name[side].status == "ok":
                log(f"profiling {side} ({cr.case.title})")
                try:
                    out += [""] + profile_row(cr.case, side)
                except Exception as exc:  # pragma: no cover - a profile is a help, not a result
                    out.append(f"  (profile failed: {type(exc).__name__}: {exc})")
    return out


# --------------------------------------------------------------------------- main
def build_cases(quick: bool) -> list[tuple[str, Callable[[], Case]]]:
    """``(title, maker)`` of every case, in order; a maker computes the case's reference when called."""
    steps = 5 if quick else 50
    # Episode lengths of the MPC cases per (plant, N): the random plant's condensed QP at N = 50 costs seconds a step.
    mpc_steps = {"example C": {5: 40, 20: 40, 50: 40}, "random": {5: 20, 20: 12, 50: 5}}
    if quick:
        mpc_steps = {"example C": {5: 4, 20: 4, 50: 4}, "random": {5: 3}}  # the random plant at N = 5 only
    batch, batch_steps = (16, 5) if quick else (256, 40)
    makers: list[tuple[str, Callable[[], Case]]] = []
    for label, plant, x0 in plants():
        makers.append(
            (f"Law per step — {label}", lambda label=label, plant=plant, x0=x0: law_case(label, plant, x0, steps))
        )
        makers.append(
            (
                f"Batched simulation — {label}",
                lambda label=label, plant=plant: batch_case(label, plant, batch, batch_steps),
            )
        )
        makers.append(
            (
                f"One-step QP per step — {label}",
                lambda label=label, plant=plant, x0=x0: one_step_case(label, plant, x0, steps, quick),
            )
        )
    for label, plant, x0 in plants():
        k = "example C" if label == "example C" else "random"
        for N, n_steps in mpc_steps[k].items():
            makers.append(
                (
                    f"MPC per step, N = {N} — {label}",
                    lambda label=label, plant=plant, x0=x0, N=N, n_steps=n_steps: mpc_case(
                        label, plant, x0, N, n_steps
                    ),
                )
            )
    soft_steps = 4 if quick else 40
    makers.append(("Soft output bounds — OSQP quadcopter, N = 10", lambda: soft_bounds_case(soft_steps)))
    return makers


INTRO = [
    "Written by `python benchmarks/run.py` (see `benchmarks/README.md`). Every row runs its own closed loop "
    "and reports max |Δu| against the case's reference trajectory, computed in the same run by an independent "
    "oracle (numpy's pinv for the law and the one-step QP; for MPC the condensed QP built with numpy and solved "
    "exactly by DAQP). Times are per control step (per plant-step for the batched simulation): each row replays "
    "the same recorded controller arguments, repeated until a timed block lasts long enough for the timer.",
    "",
    "The machine is shared (2 cores, other jobs running), so absolute times drift. The rows of one case are "
    "therefore measured in interleaved rounds (every row once per round, the order rotated each round); the "
    "table gives the median over rounds with min and max, and the ratio is the median over rounds of the paired "
    "ratio t(row) / t(baseline) measured side by side. A ratio is `row / baseline`: a target `≤ 1.5` asks the "
    "package's row to be within 1.5× of a hand-written baseline, `≥ 10` asks a peer to be at least 10× slower "
    "than the package.",
]


#: A section of the report written by hand (measured explanations of missed targets, each with its date and
#: commit): when the report is rewritten, the section of the file being replaced is carried over unchanged.
KEPT_SECTION = "## Known causes of missed targets"
#: Sections carried over when the report is rewritten: the hand-written one and the speed grid's
#: (``--speed-grid`` writes only its own section; a full run keeps the last one).
KEPT_SECTIONS = (KEPT_SECTION, speed_grid.SECTION)


def kept_section(path: Path) -> list[str]:
    """The lines of the :data:`KEPT_SECTIONS` of the report at ``path``, in that order; none if it has none."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError:
        return []
    kept: list[str] = []
    for heading in KEPT_SECTIONS:
        if heading not in lines:
            continue
        start = lines.index(heading)
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
        kept += lines[start:end]
    return kept


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: short episodes, few repetitions")
    parser.add_argument(
        "--out",
        type=Path,
        default=HERE / "results-latest.md",
        help="the Markdown report to write (default: benchmarks/results-latest.md, not tracked; "
        "--out benchmarks/RESULTS.md updates the tracked report)",
    )
    parser.add_argument("--only", action="append", default=[], help="run cases whose title contains this (repeatable)")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved rounds per case (default 15, quick 2)")
    parser.add_argument("--no-profile", action="store_true", help="do not profile rows that miss a target")
    parser.add_argument(
        "--speed-grid",
        action="store_true",
        help="run only the speed grid against a raw DAQP loop (issue 17, benchmarks/speed_grid.py) and write its "
        "section into --out, keeping the rest of that file",
    )
    args = parser.parse_args(argv)
    if args.speed_grid:
        return speed_grid.main(args.quick, args.out, args.rounds, harness.machine_info())

    rounds = args.rounds or (2 if args.quick else 15)
    min_block = 2e-3 if args.quick else 0.05
    budget = 5.0 if args.quick else 40.0
    info = harness.machine_info()
    log = print
    results: list[CaseResult] = []
    for title, make in build_cases(args.quick):
        if args.only and not any(o.lower() in title.lower() for o in args.only):
            continue
        log(title)
        case = make()
        results.append(harness.run_case(case, rounds=rounds, min_block=min_block, budget=budget, log=log))
    found = findings(results, profile=not (args.quick or args.no_profile), log=log)
    tolerances = [(k, v, r) for k, (v, r) in TOLERANCES.items()]
    text = harness.markdown_report(
        info, results, quick=args.quick, intro=INTRO, findings=found, tolerances=tolerances, kept=kept_section(args.out)
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(args.out) as fh:  # an interrupted run leaves the last report
        fh.write(text)
    log(f"wrote {args.out}")

    bad = [
        (cr.case.title, r.row.name, r.status, r.message or f"max |Δu| {r.agreement:.2e} > {r.row.tolerance:.0e}")
        for cr in results
        for r in cr.results
        if (r.status == "error" and r.row.required) or (r.status == "ok" and not r.agrees and r.row.judged)
    ]
    for title, name, status, msg in bad:
        log(f"FAILED: {title}: {name}: {status}: {msg}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
