"""Input bounds three ways: the law with its inputs clipped, the bounded one-step QP, constrained MPC.

With a box ``|u_i| <= b`` that the law's inputs leave, three controllers are
run in closed loop:

- ``clipped law``: ``clip(u_law, -b, b)``, the bound imposed after the fact;
- ``one-step QP``: ``OneStepQP(plant, "min-norm", u_min=-b, u_max=b)``, the
  lexicographic minimum-norm minimiser of ``||y(k+d) - y_ref||^2`` over the box;
- ``MPC``: ``MPC(plant, N=20, Q=I, R=1e-3 I, R_delta=0, u_min=-b, u_max=b)``;

and the unbounded law for reference. Cases: the paper's examples A, B, C with
y_ref = 0 and with a constant reference, example C with a seeded
state disturbance, and a seeded slow random plant; or, with ``--plant FILE``,
that plant alone. Measured: the largest bound
violation, the output cost ``sum_{k >= d} ||y - y_ref||^2``, the input energy
``sum ||u||^2``, the share of steps with an input at its bound, time per step.

What is expected, with the reason:

- no bound violation beyond 1e-7 for the QP and MPC (the solvers' accepted
  constraint violation); none for the clipped law (by construction);
- the bounds are active (otherwise the study says nothing);
- at every state the clipped law visits, the one-step QP's predicted error
  ``||y(k+d) - y_ref||`` is no larger than the clipped input's (it minimises
  that error over the box, and the clipped input is in the box);
- without disturbance, MPC's closed-loop cost ``J = sum_{k >= d} ||y - y_ref||^2
  + 1e-3 sum ||u||^2`` (its own objective) is no larger than the clipped
  law's (+1e-9 relative): it plans the whole horizon under the bound, and the
  clipped law is one of the policies it could have chosen; on the slow plant
  it is far smaller (the greedy controllers saturate and lose the plant).
  Under the unforeseen disturbance no such order is claimed.

A solver failure of the one-step QP is reported and the run repeated with
``qpsolvers:daqp``. Writes ``input_constraints.csv``, ``.md`` and ``.png`` to
``--out`` (default ``comparison-output/``). Exit code 0 when every check
passes, 1 otherwise, 2 on bad input.

Run: ``python comparisons/input_constraints.py [--steps 40] [--plant FILE] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perfect_control import PerfectControl, Plant, SolverError, Trajectory, paper_example, simulate
from perfect_control.analysis.verdicts import Check, check_table, exit_code
from perfect_control.core.random_plants import random_plant
from perfect_control.errors import PerfectControlError
from perfect_control.io.atomic import atomic_write
from perfect_control.io.plant_files import load_plant
from perfect_control.mpc.controller import MPC
from perfect_control.mpc.relations import closed_loop_cost
from perfect_control.plotting import save_figure
from perfect_control.qp.one_step import OneStepQP
from perfect_control.tables import format_table, markdown_table, write_csv

HORIZON = 20
R_WEIGHT = 1e-3
#: Accepted bound violation of the QP controllers: the solver adapters' primal tolerance.
VIOLATION_TOL = 1e-7
#: The one-step QP's error may exceed the clipped input's by the solvers' accuracy only.
ONE_STEP_TOL = 1e-7
#: MPC's closed-loop output cost may exceed the clipped law's by rounding only.
COST_RTOL = 1e-9
FALLBACK_SOLVER = "qpsolvers:daqp"


@dataclass(frozen=True)
class Case:
    label: str
    plant: Plant
    x0: np.ndarray
    bound: float
    y_ref: np.ndarray | None = None
    disturbance: np.ndarray | None = None


@dataclass(frozen=True)
class Run:
    case: str
    controller: str
    violation: float
    output_cost: float
    energy: float
    active: float
    seconds_per_step: float
    note: str
    trajectory: Trajectory = field(repr=False)


class ClippedLaw:
    """The perfect control law with its input clipped to the box afterwards."""

    def __init__(self, plant: Plant, bound: float) -> None:
        self.law = PerfectControl(plant)
        self.bound = bound

    def control(self, x, u_past=None, y_ref=None):
        return np.clip(self.law.control(x, u_past, y_ref), -self.bound, self.bound)


def file_case(plant_file: str, steps: int) -> Case:
    """The plant of a plant file from its x0: the box is the file's ``|u_max|`` when it gives a symmetric
    one, else half the largest ``|u|`` of the law's own run (so that the bound is active)."""
    spec = load_plant(plant_file)
    plant = spec.plant
    if spec.u_max is not None and spec.u_min is not None and np.allclose(spec.u_min, -spec.u_max):
        bound = float(np.min(spec.u_max))
    else:
        peak = float(np.abs(simulate(plant, PerfectControl(plant), spec.x0, steps).u).max())
        bound = 0.5 * peak if peak > 0 else 1.0
    return Case(f"{plant.name}, y_ref = 0", plant, spec.x0, bound)


def cases(steps: int) -> list[Case]:
    out = []
    for name, bound in (("A", 1.0), ("B", 0.2), ("C", 0.05)):
        plant, x0 = paper_example(name)
        out.append(Case(f"{name}, y_ref = 0", plant, x0, bound))
        out.append(Case(f"{name}, y_ref = const", plant, x0, bound, y_ref=np.linspace(0.5, -0.5, plant.ny)))
    plant, x0 = paper_example("C")
    dist = np.random.default_rng(4).normal(scale=5.0, size=(steps, plant.n))
    out.append(Case("C, disturbed", plant, x0, 0.05, disturbance=dist))
    rng = np.random.default_rng(1)
    slow = random_plant(rng, 4, 2, 2, delay=2, spectral_radius=0.97)
    out.append(Case("slow random", Plant(slow.A, slow.B, slow.C, 2, name="slow-random"), rng.normal(size=4), 0.3))
    return out


def _measure(case: Case, name: str, controller, steps: int, note: str = "") -> Run:
    t0 = time.perf_counter()
    traj = simulate(case.plant, controller, case.x0, steps, y_ref=case.y_ref, disturbance=case.disturbance)
    elapsed = (time.perf_counter() - t0) / steps
    cost = closed_loop_cost(traj, case.plant)
    at_bound = np.isclose(np.abs(traj.u), case.bound, rtol=0.0, atol=1e-7).any(axis=1)
    return Run(
        case=case.label,
        controller=name,
        violation=float(max(0.0, np.abs(traj.u).max() - case.bound)),
        output_cost=cost["output_after_d"],
        energy=cost["energy"],
        active=float(at_bound.mean()),
        seconds_per_step=elapsed,
        note=note,
        trajectory=traj,
    )


def run_case(case: Case, steps: int) -> list[Run]:
    p, b = case.plant, case.bound
    runs = [
        _measure(case, "law (unbounded)", PerfectControl(p), steps),
        _measure(case, "clipped law", ClippedLaw(p, b), steps),
    ]
    try:
        runs.append(_measure(case, "one-step QP", OneStepQP(p, u_min=-b, u_max=b), steps))
    except SolverError as exc:
        note = f"osqp failed ({exc.status}); rerun with {FALLBACK_SOLVER}"
        runs.append(_measure(case, "one-step QP", OneStepQP(p, u_min=-b, u_max=b, solver=FALLBACK_SOLVER), steps, note))
    mpc = MPC(p, HORIZON, Q=1.0, R=R_WEIGHT, R_delta=0.0, u_min=-b, u_max=b)
    runs.append(_measure(case, f"MPC N={HORIZON}", mpc, steps))
    return runs


def one_step_margin(case: Case, clipped: Trajectory) -> float:
    """max over the clipped law's states of ``||e_qp|| - ||e_clip||`` (predicted one-step errors)."""
    p, b = case.plant, case.bound
    qp = OneStepQP(p, u_min=-b, u_max=b, solver=FALLBACK_SOLVER)
    clip = ClippedLaw(p, b)
    d = p.delay
    inputs = np.vstack([np.zeros((d - 1, p.nu)), clipped.u])
    worst = -np.inf
    for k in range(clipped.steps):
        x, u_past = clipped.x[k], inputs[k : k + d - 1][::-1]
        r = np.zeros(p.ny) if case.y_ref is None else case.y_ref
        f = p.free_response(x, u_past)
        e_qp = np.linalg.norm(f + p.CB @ qp.control(x, u_past, r) - r)
        e_clip = np.linalg.norm(f + p.CB @ clip.control(x, u_past, r) - r)
        worst = max(worst, e_qp - e_clip)
    return float(worst)


def checks_for(case: Case, runs: list[Run]) -> list[Check]:
    by = {r.controller: r for r in runs}
    clipped, qp, mpc = by["clipped law"], by["one-step QP"], by[f"MPC N={HORIZON}"]
    out = []
    for r in (qp, mpc):
        out.append(
            Check(
                case.label,
                f"{r.controller}: bound violation",
                f"<= {VIOLATION_TOL:g}",
                f"{r.violation:.1e}",
                r.violation <= VIOLATION_TOL,
            )
        )
    out.append(
        Check(case.label, "clipped law: bound violation", "0", f"{clipped.violation:.1e}", clipped.violation == 0.0)
    )
    out.append(
        Check(
            case.label,
            "law leaves the box, bounds active",
            "> 0 steps",
            f"{mpc.active:.0%} of steps (MPC)",
            by["law (unbounded)"].violation > 0 and mpc.active > 0,
        )
    )
    margin = one_step_margin(case, clipped.trajectory)
    out.append(
        Check(
            case.label,
            "one-step QP error <= clipped error",
            f"<= {ONE_STEP_TOL:g}",
            f"max diff {margin:.1e}",
            margin <= ONE_STEP_TOL,
        )
    )
    if case.disturbance is None:  # an unforeseen disturbance voids the planning argument
        J_clip, J_mpc = (r.output_cost + R_WEIGHT * r.energy for r in (clipped, mpc))
        ok = J_mpc <= J_clip * (1 + COST_RTOL) + 1e-15
        out.append(Check(case.label, "MPC's J <= clipped law's J", f"<= {J_clip:.6g}", f"{J_mpc:.6g}", ok))
    return out


RUN_HEADS = ["case", "controller", "bound viol.", "output cost k>=d", "energy", "at bound", "us/step", "note"]


def run_cells(r: Run) -> list[str]:
    return [
        r.case,
        r.controller,
        f"{r.violation:.1e}",
        f"{r.output_cost:.5g}",
        f"{r.energy:.4g}",
        f"{r.active:.0%}",
        f"{r.seconds_per_step * 1e6:.0f}",
        r.note,
    ]


def plot(all_runs: list[tuple[Case, list[Run]]]):
    """Per case: input 1 over time with the bound, and ||y - y_ref|| over time, for each controller."""
    from matplotlib.figure import Figure

    n = len(all_runs)
    fig = Figure(figsize=(11.0, 2.2 * n))
    axes = fig.subplots(n, 2, squeeze=False)
    styles = {
        "law (unbounded)": ("0.6", ":"),
        "clipped law": ("C1", "-"),
        "one-step QP": ("C0", "--"),
        f"MPC N={HORIZON}": ("C2", "-"),
    }
    for (case, runs), (ax_u, ax_y) in zip(all_runs, axes):
        for r in runs:
            color, ls = styles[r.controller]
            t = r.trajectory
            ax_u.step(np.arange(t.steps), t.u[:, 0], where="post", color=color, ls=ls, lw=1.2, label=r.controller)
            err = np.linalg.norm(t.output_error, axis=1)
            ax_y.semilogy(t.time, np.maximum(err, 1e-16), color=color, ls=ls, lw=1.2, label=r.controller)
        lim = 3 * case.bound
        ax_u.set_ylim(-lim, lim)
        for s in (-1, 1):
            ax_u.axhline(s * case.bound, color="k", lw=0.6)
        ax_u.set_ylabel(f"{case.label}\nu_1", fontsize="small")
        ax_y.set_ylabel("||y - y_ref||", fontsize="small")
        ax_u.grid(True, alpha=0.3)
        ax_y.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize="x-small", ncol=2)
    axes[-1][0].set_xlabel("step k")
    axes[-1][1].set_xlabel("step k")
    fig.suptitle("Input bounds: the clipped law, the bounded one-step QP and constrained MPC")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="input_constraints", description="Clipped law vs bounded one-step QP vs MPC.")
    p.add_argument("--out", default="comparison-output", help="output folder (default: comparison-output/)")
    p.add_argument("--steps", type=int, default=40, help="closed-loop steps (default: 40)")
    p.add_argument(
        "--plant",
        metavar="FILE",
        help="run on this plant file alone (.toml/.json/.mat/.npz or a built-in name); the box |u_i| <= b from its "
        "symmetric u_max, else half the law's largest |u|",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the comparison; 0 if every check passes, 1 otherwise, 2 on bad input."""
    import matplotlib

    matplotlib.use("Agg")
    args = _parser().parse_args(argv)
    if args.steps < 5:
        print("input_constraints: --steps must be at least 5", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    all_runs, checks = [], []
    try:
        case_list = cases(args.steps) if args.plant is None else [file_case(args.plant, args.steps)]
    except PerfectControlError as exc:
        print(f"input_constraints: --plant {args.plant}: {exc}", file=sys.stderr)
        return 2
    for case in case_list:
        runs = run_case(case, args.steps)
        all_runs.append((case, runs))
        checks += checks_for(case, runs)
    body = [run_cells(r) for _, runs in all_runs for r in runs]
    print(f"bounds |u_i| <= b, {args.steps} steps; MPC N = {HORIZON}, Q = I, R = {R_WEIGHT:g} I\n")
    print(format_table(RUN_HEADS, body))
    checks_table = check_table(checks, subject="case")
    print()
    print(format_table(*checks_table))

    csv_heads = ["case", "controller", "violation", "output_cost_after_d", "energy", "share_at_bound"]
    csv_heads += ["seconds_per_step", "note"]
    fields = ("case", "controller", "violation", "output_cost", "energy", "active", "seconds_per_step", "note")
    csv_rows = [[getattr(r, f) for f in fields] for _, runs in all_runs for r in runs]
    write_csv(out / "input_constraints.csv", csv_heads, csv_rows)
    md = ["# Input bounds: clipped law, bounded one-step QP, constrained MPC", "", markdown_table(RUN_HEADS, body), ""]
    md += ["## Checks", "", markdown_table(*checks_table), ""]
    with atomic_write(out / "input_constraints.md") as fh:
        fh.write("\n".join(md))
    save_figure(plot(all_runs), out / "input_constraints.png")
    print(f"\nwrote {out}/input_constraints.csv, input_constraints.md, input_constraints.png")
    return exit_code(checks)


if __name__ == "__main__":
    sys.exit(main())
