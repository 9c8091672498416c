"""MPC at horizons N = 1..50 against the perfect control law, in closed loop.

On the paper's examples A, B, C (from their initial states, y_ref = 0) and on
one seeded slow random plant (or on the plant of ``--plant FILE`` alone), the
law and ``MPC(plant, N, Q=I, R=0.1 I, R_delta=0)`` are run for ``--steps``
steps. For every controller the program measures the closed-loop cost
``J = sum_{k >= d} ||y - y_ref||^2 + 0.1 sum ||u||^2``, counted from k = d
(the first d outputs are fixed by x0 and no input can move them, the same for
every controller), the output cost from step d on, the input energy
``sum ||u||^2``, ``max |u|``, the 2 % settling step and the time per step.

What is expected, with the reason (each a row of the printed table):

- the law settles at step d on A, B, C (deadbeat, Theorems 2 and 4) and its
  output cost from d on is zero;
- MPC spends less input energy than the law at every N, and its J is lower
  for N >= 2: the law reaches the least possible output cost, so any policy
  with a lower J must use less energy (see :mod:`perfect_control.mpc.relations`);
- J is the same at N = 20 and N = 50 to 1e-6 (relative) on A, B, C: the
  paper's A has eigenvalues 0.27 and -0.07, so the horizon stops mattering
  after a few steps;
- on the slow plant (spectral radius 0.97, non-minimum-phase) the law's
  inputs diverge while MPC's stay bounded, and J falls from N = 1 to N = 20;
- on a plant of ``--plant``, about which nothing is known, only that every
  run's inputs stay finite.

Writes ``mpc_horizon.csv``, ``mpc_horizon.md`` and ``mpc_horizon.png`` to
``--out`` (default ``comparison-output/``). Exit code 0 when every check
passes, 1 otherwise, 2 on bad input.

Run: ``python comparisons/mpc_horizon.py [--steps 30] [--horizons 1-50] [--plant FILE] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from perfect_control import Plant, paper_example
from perfect_control.analysis.verdicts import Check, check_table, exit_code
from perfect_control.core.random_plants import random_plant
from perfect_control.errors import PerfectControlError
from perfect_control.io.atomic import atomic_write
from perfect_control.io.plant_files import load_plant
from perfect_control.mpc.relations import HorizonStudy, compare_horizons
from perfect_control.plotting import save_figure
from perfect_control.tables import format_table, markdown_table, write_csv

R_WEIGHT = 0.1
TABLE_HORIZONS = (1, 2, 3, 5, 10, 20, 50)
SLOW_SEED = 1


def slow_plant() -> tuple[Plant, np.ndarray]:
    """A seeded random plant, n = 4, nu = ny = 2, d = 2, spectral radius 0.97."""
    rng = np.random.default_rng(SLOW_SEED)
    plant = random_plant(rng, 4, 2, 2, delay=2, spectral_radius=0.97)
    return Plant(plant.A, plant.B, plant.C, plant.delay, name="slow-random"), rng.normal(size=4)


def parse_horizons(text: str) -> list[int]:
    """``"1-50"`` or ``"1,2,5"`` (or a mix) -> sorted horizons."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = (int(v) for v in part.split("-", 1))
            out.update(range(a, b + 1))
        elif part:
            out.add(int(part))
    if not out or min(out) < 1:
        raise ValueError(f"horizons must be integers >= 1, got {text!r}")
    return sorted(out)


def checks_for(study: HorizonStudy, plant: Plant, horizons: list[int], paper: bool | None) -> list[Check]:
    """The checks of the module docstring: ``paper`` True (A, B, C), False (the slow plant), None (a plant file)."""
    name = plant.name
    law = study.row("law")
    mpc = {r.horizon: r for r in study.rows if r.horizon is not None}
    out: list[Check] = []
    if paper is None:
        worst = max(r.max_abs_u for r in mpc.values())
        return [Check(name, "MPC inputs finite, all N", "finite", f"max|u| {worst:.3g}", bool(np.isfinite(worst)))]
    if paper:
        out.append(
            Check(name, "law settles at d", f"{plant.delay}", f"{law.settling_step}", law.settling_step <= plant.delay)
        )
        out.append(
            Check(name, "law output cost k >= d", "0 (< 1e-20)", f"{law.output_cost:.1e}", law.output_cost < 1e-20)
        )
        worst = max(mpc.values(), key=lambda r: r.energy)
        out.append(
            Check(
                name,
                "MPC energy < law energy, all N",
                f"< {law.energy:.4g}",
                f"max {worst.energy:.4g} (N={worst.horizon})",
                worst.energy < law.energy,
            )
        )
        n2 = [r for N, r in mpc.items() if N >= 2]
        if n2:
            worst = max(n2, key=lambda r: r.cost)
            out.append(
                Check(
                    name,
                    "MPC J < law J, N >= 2",
                    f"< {law.cost:.6g}",
                    f"max {worst.cost:.6g} (N={worst.horizon})",
                    worst.cost < law.cost,
                )
            )
        if 20 in mpc and 50 in mpc:
            rel = abs(mpc[50].cost - mpc[20].cost) / mpc[20].cost
            out.append(Check(name, "J(N=50) = J(N=20)", "rel. diff <= 1e-6", f"{rel:.1e}", rel <= 1e-6))
    else:
        big = max(r.max_abs_u for r in mpc.values())
        out.append(
            Check(
                name,
                "law inputs diverge, MPC's do not",
                "max|u_law| > 100 max|u_mpc|",
                f"{law.max_abs_u:.3g} vs {big:.3g}",
                law.max_abs_u > 100 * big,
            )
        )
        if 1 in mpc and 20 in mpc:
            out.append(
                Check(
                    name,
                    "J(N=20) <= J(N=1)",
                    f"<= {mpc[1].cost:.6g}",
                    f"{mpc[20].cost:.6g}",
                    mpc[20].cost <= mpc[1].cost,
                )
            )
    return out


def plot(studies: list[HorizonStudy]):
    """Four panels against N: J(N) - J(N_max) (relative), energy / energy_law, settling step, time per step."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.0, 7.5))
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for study in studies:
        law = study.row("law")
        rows = [r for r in study.rows if r.horizon is not None]
        N = [r.horizon for r in rows]
        J_inf = rows[-1].cost
        axes[0].plot(N, [max((r.cost - J_inf) / J_inf, 1e-17) for r in rows], marker=".", label=study.plant_name)
        axes[1].plot(N, [r.energy / law.energy for r in rows], marker=".", label=study.plant_name)
        line = axes[2].plot(N, [r.settling_step for r in rows], marker=".", label=study.plant_name)[0]
        axes[2].axhline(law.settling_step, color=line.get_color(), ls="--", lw=0.8)
        axes[3].plot(N, [r.seconds_per_step * 1e6 for r in rows], marker=".", label=study.plant_name)
    axes[0].set_ylabel("(J(N) - J(N max)) / J(N max)")
    axes[1].set_ylabel("input energy / energy(law)")
    axes[1].set_yscale("log")
    axes[0].set_yscale("log")
    axes[2].set_ylabel("2 % settling step (dashed: law)")
    axes[3].set_ylabel("time per step [us]")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xscale("log")
    for ax in axes[2:]:
        ax.set_xlabel("horizon N")
    axes[0].legend(fontsize="small")
    fig.suptitle(f"MPC (Q = I, R = {R_WEIGHT:g} I) against the perfect control law, closed loop")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return fig


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mpc_horizon", description="MPC at horizons 1..50 against the perfect control law."
    )
    p.add_argument("--out", default="comparison-output", help="output folder (default: comparison-output/)")
    p.add_argument("--steps", type=int, default=30, help="closed-loop steps (default: 30)")
    p.add_argument("--horizons", default="1-50", help="horizons, e.g. 1-50 or 1,5,20 (default: 1-50)")
    p.add_argument(
        "--plant", metavar="FILE", help="run on this plant file (.toml/.json/.mat/.npz or a built-in name) alone"
    )
    p.add_argument(
        "--verbose", action="store_true", help="print every horizon (default: a few; the CSV file has all of them)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the study; 0 if every check passes, 1 otherwise, 2 on bad input."""
    import matplotlib

    matplotlib.use("Agg")
    args = _parser().parse_args(argv)
    try:
        horizons = parse_horizons(args.horizons)
    except ValueError as exc:
        print(f"mpc_horizon: {exc}", file=sys.stderr)
        return 2
    if args.steps < 5:
        print("mpc_horizon: --steps must be at least 5", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    if args.plant is not None:
        try:
            spec = load_plant(args.plant)
        except PerfectControlError as exc:
            print(f"mpc_horizon: --plant {args.plant}: {exc}", file=sys.stderr)
            return 2
        cases = [(spec.plant, spec.x0, None)]
    else:
        cases = [(*paper_example(name), True) for name in "ABC"]
        cases.append((*slow_plant(), False))
    studies: list[HorizonStudy] = []
    checks: list[Check] = []
    shown = set(horizons) if args.verbose else set(TABLE_HORIZONS) | {horizons[0], horizons[-1]}
    md = [f"# MPC horizon study (Q = I, R = {R_WEIGHT:g} I, R_delta = 0, {args.steps} steps, y_ref = 0)", ""]
    md += ["J counts the outputs from k = d: y(0..d-1) are fixed by x0 for every controller.", ""]
    for plant, x0, paper in cases:
        study = compare_horizons(plant, x0, horizons, args.steps, Q=1.0, R=R_WEIGHT, R_delta=0.0)
        studies.append(study)
        checks += checks_for(study, plant, horizons, paper)
        print(f"{plant.name}: n={plant.n} nu={plant.nu} ny={plant.ny} d={plant.delay}")
        print(study.format(shown))
        print()
        md += [f"## {plant.name}", "", markdown_table(*study.table(shown)), ""]

    checks_table = check_table(checks, subject="plant")
    print(format_table(*checks_table))
    md += ["## Checks", "", markdown_table(*checks_table), ""]

    csv_heads = ["plant", "controller", "horizon", "cost_after_d", "output_cost_after_d", "energy", "max_abs_u"]
    csv_heads += ["settling_step", "seconds_per_step"]
    fields = ("label", "horizon", "cost", "output_cost", "energy", "max_abs_u", "settling_step", "seconds_per_step")
    csv_rows = [[s.plant_name, *(getattr(r, f) for f in fields)] for s in studies for r in s.rows]
    write_csv(out / "mpc_horizon.csv", csv_heads, csv_rows)
    with atomic_write(out / "mpc_horizon.md") as fh:
        fh.write("\n".join(md))
    save_figure(plot(studies), out / "mpc_horizon.png")
    print(f"\nwrote {out}/mpc_horizon.csv, mpc_horizon.md, mpc_horizon.png")
    return exit_code(checks)


if __name__ == "__main__":
    sys.exit(main())
