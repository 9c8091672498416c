"""Which inverse? The Moore–Penrose law, a stabilising and a zero-placing inverse, the least-energy law and MPC.

Every right inverse ``X`` of ``M = C B`` (every least-squares inverse when
``M`` is rank deficient) gives a perfect controller ``u = X [y_ref - f]``: the
output is at its reference from ``k = d`` whatever ``X`` is. What the choice
moves is the rest of the loop, its *control zeros* ``eig((I - B X C) A)``
(:func:`perfect_control.control_zeros`): with ``X = M^+`` they may lie outside
the unit circle, and then the state and the input grow behind an exact
output. The plant's invariant zeros are control zeros for every ``X``, and
when ``C B`` has no kernel ``M^+`` is the only inverse. This program puts side
by side, on each plant, in closed loop from the plant's ``x0`` with ``y_ref =
0`` (regulation) for ``STEPS`` steps:

- ``law M^+`` -- :class:`perfect_control.PerfectControl` (the paper's law);
- ``stabilising X`` -- the inverse with the smallest spectral radius
  (:func:`perfect_control.stabilising_inverse`);
- ``zero-placing X`` -- the free control zeros placed at ``PLACED``
  (:func:`perfect_control.place_control_zeros`; not built when no zero is free);
- ``least energy`` -- the perfect regulator of least total input energy
  ``sum ||u(k)||^2`` (:func:`perfect_control.minimum_energy`);
- ``MPC N=20, R=0.1`` -- unconstrained MPC, ``Q = I``: it gives up exact
  tracking, and with it the zeros.

Columns: the spectral radius of the closed loop on ``z = [x; u(k-1); ...;
u(k-d+1)]`` (:mod:`perfect_control.analysis.mismatch`), the peak ``|u|``, the
energy ``sum_k ||u(k)||^2`` and the output error ``sum_{k>=d} ||y(k)||^2`` of
the run (for an unstable loop, of the first ``STEPS`` steps: it grows).

Checked against independent computations (the table of expected against got):

- every inverse law and the least-energy law keep ``y(k) = 0`` for ``k >= d``
  in the rollout (relative to the size of the state);
- the law's radius is ``max |eig((I - B M^+ C) A)|`` with numpy's ``pinv``
  and ``eigvals`` (0 for a nilpotent loop, where numpy's value is rounding);
- the stabilising radius is at most the law's and at least the largest fixed
  zero; on a square ``C B`` (the tank) it is the law's;
- the zero-placing inverse's zeros, by numpy ``eigvals``, are the requested
  free ones and the fixed ones;
- the least-energy rollout spends ``.energy`` (finite case), no more than any
  other perfect regulator whose loop is stable enough for its run to be its
  whole energy (``spectral radius < TAIL_RHO``), and under Theorem 2 it is the
  law's energy ``||B^+ A x(d-1)||^2`` (numpy ``pinv``);
- MPC's loop is stable on the quadruple tank, where no inverse is.

Exit code 0 when every check passes, 1 otherwise, 2 on bad input. Writes
``inverses.csv``, ``inverses.md`` and ``inverses.png`` to ``--out``.

Run: ``python comparisons/inverses.py [--steps K] [--plant FILE] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from perfect_control import (
    MPC,
    MinimumEnergyControl,
    PerfectControl,
    Plant,
    minimum_energy,
    paper_example,
    place_control_zeros,
    simulate,
    stabilising_inverse,
)
from perfect_control.analysis.mismatch import linear_feedback, spectral_radius
from perfect_control.analysis.verdicts import Check, check_table, exit_code
from perfect_control.core.examples import quadruple_tank
from perfect_control.core.random_plants import random_plant
from perfect_control.core.zero_placement import zero_structure
from perfect_control.errors import PerfectControlError
from perfect_control.io.atomic import atomic_write
from perfect_control.io.plant_files import load_plant
from perfect_control.plotting import save_figure
from perfect_control.tables import format_table, markdown_table, write_csv

STEPS = 60
#: Where the free control zeros are placed: distinct, real, inside the unit circle (the first m of them).
PLACED = (0.5, 0.4, 0.3, 0.2, 0.1, -0.1, -0.2, -0.3)
#: y(k >= d) of a perfect regulator, relative to max |x| ||C||: rounding of O(n) products per step.
REGULATION_RTOL = 1e-9
#: Radius against numpy: the same eigenvalue problem, rounding (a nilpotent block of size m is computed
#: with a spread of (eps ||Phi||)^(1/m), up to 1e-5 for m = 3, which diagnose reports as 0).
RADIUS_ATOL = 1e-9
NILPOTENT_ATOL = 1e-4
#: Placed zeros against numpy's eigenvalues: simple zeros, well separated (PLACED), 1e-6.
ZERO_ATOL = 1e-6
#: Energies: sums of squares of O(STEPS) products, relative.
ENERGY_RTOL = 1e-8
#: A loop whose spectral radius is below this has spent all but rho^(2 STEPS) < 1e-20 of its energy in STEPS steps.
TAIL_RHO = 0.6
#: The longest rollout used to measure a loop's whole energy (radius up to ~0.996).
LONG_STEPS = 5000


@dataclass(frozen=True)
class Case:
    label: str
    plant: Plant
    x0: np.ndarray


class NotBuilt(Exception):
    """This controller does not exist for this plant (the message says why)."""


@dataclass(frozen=True)
class Controller:
    name: str
    build: Callable[[Plant, np.ndarray], tuple[object, str, object]]  # (controller, note, what was found)
    perfect: bool  # keeps y(k >= d) = 0


def _law(plant: Plant, x0: np.ndarray):
    return PerfectControl(plant), "", None


def _stabilising(plant: Plant, x0: np.ndarray):
    found = stabilising_inverse(plant)
    return PerfectControl(plant, inverse=found.inverse), found.method, found


def _zero_placing(plant: Plant, x0: np.ndarray):
    structure = zero_structure(plant)
    m = structure.free_dimension
    if m == 0:
        raise NotBuilt(f"no free control zero: {structure.reason}")
    placed = place_control_zeros(plant, PLACED[:m])
    return PerfectControl(plant, inverse=placed.inverse), f"free zeros at {list(PLACED[:m])}: {placed.method}", placed


def _least_energy(plant: Plant, x0: np.ndarray):
    found = minimum_energy(plant, x0)
    return found.controller, found.reason, found


def _mpc(plant: Plant, x0: np.ndarray):
    return MPC(plant, horizon=20, Q=1.0, R=0.1, R_delta=0.0), "unconstrained, Q = I, R = 0.1 I", None


CONTROLLERS = (
    Controller("law M^+", _law, True),
    Controller("stabilising X", _stabilising, True),
    Controller("zero-placing X", _zero_placing, True),
    Controller("least energy", _least_energy, True),
    Controller("MPC N=20, R=0.1", _mpc, False),
)


def wide_plant() -> Plant:
    """A seeded wide plant (n, nu, ny) = (4, 3, 2), d = 2, whose Moore–Penrose loop is unstable (radius 1.02)."""
    return random_plant(np.random.default_rng(1), 4, 3, 2, delay=2, spectral_radius=1.1)


def cases() -> list[Case]:
    out = []
    for name in "ABC":
        plant, x0 = paper_example(name)
        out.append(Case(f"paper {name}", plant, x0))
    out.append(Case("quadruple tank (NMP)", quadruple_tank(), np.array([1.0, -1.0, 0.5, -0.5])))
    wide = wide_plant()
    out.append(Case("wide (4,3,2), M^+ unstable", wide, np.ones(wide.n)))
    return out


def file_case(path: str) -> Case:
    spec = load_plant(path)
    x0 = spec.x0 if np.any(spec.x0) else np.ones(spec.plant.n)
    return Case(spec.plant.name, spec.plant, np.asarray(x0, dtype=float))


@dataclass(frozen=True)
class Result:
    case: str
    controller: str
    note: str
    built: bool
    radius: float = float("nan")
    peak_u: float = float("nan")
    energy: float = float("nan")
    output_error: float = float("nan")
    regulation: float = float("nan")  # max |y(k >= d)| / (max |x| ||C||)
    u_norms: np.ndarray | None = None
    y_norms: np.ndarray | None = None
    inverse: np.ndarray | None = None
    found: object = None  # what the builder computed: StabilisingInverse, ZeroPlacement or MinimumEnergy


def loop_radius(controller) -> float:
    """The spectral radius of the closed loop: exact (0 when nilpotent) for the law with any inverse, by
    :func:`~perfect_control.core.diagnosis.diagnose` (the least-energy law too, when it is the law); of the
    augmented loop matrix otherwise."""
    plain = type(controller) is PerfectControl
    plain = plain or (isinstance(controller, MinimumEnergyControl) and not np.any(controller.dof_gain))  # = the law
    if plain:
        return controller.plant.diagnose(inverse=controller.inverse).spectral_radius
    return spectral_radius(linear_feedback(controller))


def whole_energy_steps(radius: float) -> int:
    """Steps after which a loop of this radius has spent all but ``radius^(2 k) < 1e-18`` of its energy."""
    if radius == 0.0:
        return STEPS
    return int(min(LONG_STEPS, max(STEPS, np.ceil(-18.0 / (2.0 * np.log10(radius))))))


def run(case: Case, ctrl: Controller, steps: int) -> Result:
    p = case.plant
    try:
        controller, note, found = ctrl.build(p, case.x0)
    except NotBuilt as why:
        return Result(case.label, ctrl.name, str(why), False)
    traj = simulate(p, controller, case.x0, steps)
    u, y, x = traj.u, traj.y, traj.x
    scale = max(float(np.abs(x).max()) * float(np.linalg.norm(p.C, 2)), 1e-300)
    return Result(
        case.label,
        ctrl.name,
        note,
        True,
        radius=loop_radius(controller),
        peak_u=float(np.abs(u).max()),
        energy=float((u**2).sum()),
        output_error=float((y[p.delay :] ** 2).sum()),
        regulation=float(np.abs(y[p.delay :]).max()) / scale,
        u_norms=np.linalg.norm(u, axis=1),
        y_norms=np.linalg.norm(y, axis=1),
        inverse=getattr(controller, "inverse", None),
        found=found,
    )


def _numpy_radius(p: Plant, X: np.ndarray) -> float:
    return float(np.abs(np.linalg.eigvals((np.eye(p.n) - p.B @ X @ p.C) @ p.A)).max())


def checks_for(case: Case, results: dict[str, Result]) -> list[Check]:
    p, subject = case.plant, case.label
    out: list[Check] = []
    law, stab, placed, least = (results[c.name] for c in CONTROLLERS[:4])
    for c in CONTROLLERS:
        r = results[c.name]
        if c.perfect and r.built:
            out.append(
                Check(
                    f"{subject} / {c.name}",
                    "y(k) = 0 for k >= d (rollout)",
                    f"<= {REGULATION_RTOL:g} max|x| ||C||",
                    f"{r.regulation:.1e}",
                    r.regulation <= REGULATION_RTOL,
                )
            )
    reference = _numpy_radius(p, np.linalg.pinv(p.CB))
    ok = abs(law.radius - reference) <= RADIUS_ATOL or (law.radius == 0.0 and reference <= NILPOTENT_ATOL)
    out.append(
        Check(
            f"{subject} / law M^+",
            "radius = max|eig((I - B M^+ C) A)| (numpy)",
            f"{reference:.3g}" + (" (0: nilpotent)" if law.radius == 0.0 else ""),
            f"{law.radius:.6g}",
            ok,
        )
    )
    lower = stab.found.lower_bound
    out.append(
        Check(
            f"{subject} / stabilising X",
            "fixed-zero bound <= radius <= law's",
            f"{lower:.4g} <= r <= {law.radius:.4g}",
            f"{stab.radius:.4g}",
            lower - RADIUS_ATOL <= stab.radius <= law.radius + RADIUS_ATOL,
        )
    )
    if p.nu == p.ny and np.linalg.matrix_rank(p.CB) == p.nu:
        out.append(
            Check(
                f"{subject} / stabilising X",
                "C B square and invertible: the law's radius",
                f"{law.radius:.6g}",
                f"{stab.radius:.6g}",
                abs(stab.radius - law.radius) <= RADIUS_ATOL,
            )
        )
    if placed.built:
        fixed = placed.found.fixed_zeros
        want = np.concatenate([fixed, PLACED[: p.n - fixed.size]])
        got = np.linalg.eigvals((np.eye(p.n) - p.B @ placed.inverse @ p.C) @ p.A)
        worst = max(float(np.abs(got - w).min()) for w in want)
        worst = max(worst, max(float(np.abs(want - g).min()) for g in got))
        out.append(
            Check(
                f"{subject} / zero-placing X",
                "eig((I - B X C) A) (numpy) = fixed + placed",
                f"within {ZERO_ATOL:g}",
                f"{worst:.1e}",
                worst <= ZERO_ATOL,
            )
        )
    energy = least.found
    if energy.finite and energy.spectral_radius < 1:
        long = whole_energy_steps(energy.spectral_radius)
        spent = float((simulate(p, energy.controller, case.x0, long).u ** 2).sum())
        out.append(
            Check(
                f"{subject} / least energy",
                f"rollout energy ({long} steps) = minimum_energy(...).energy",
                f"{energy.energy:.8g}",
                f"{spent:.8g}",
                abs(spent - energy.energy) <= ENERGY_RTOL * max(energy.energy, 1e-300),
            )
        )
        for c in CONTROLLERS[:3]:
            r = results[c.name]
            if r.built and r.radius < TAIL_RHO:
                out.append(
                    Check(
                        f"{subject} / {c.name}",
                        "spends at least the least energy",
                        f">= {energy.energy:.6g}",
                        f"{r.energy:.6g}",
                        r.energy >= energy.energy * (1 - ENERGY_RTOL),
                    )
                )
    if p.diagnose().theorem_conditions:
        xi = simulate(p, PerfectControl(p), case.x0, p.delay).x[p.delay - 1]  # x(d-1): no input acts before
        closed = float(np.sum((np.linalg.pinv(p.B) @ p.A @ xi) ** 2))
        out.append(
            Check(
                f"{subject} / least energy",
                "Theorem 2: = ||B^+ A x(d-1)||^2 = the law's",
                f"{closed:.8g}",
                f"{energy.energy:.8g}, law {law.energy:.8g}",
                max(abs(energy.energy - closed), abs(law.energy - closed)) <= ENERGY_RTOL * max(closed, 1e-300),
            )
        )
    if subject.startswith("quadruple tank"):
        mpc = results[CONTROLLERS[4].name]
        out.append(
            Check(
                f"{subject} / MPC",
                "stable where no inverse is",
                "radius < 1 (law's > 1)",
                f"{mpc.radius:.4g} (law's {law.radius:.4g})",
                mpc.radius < 1.0 < law.radius,
            )
        )
    return out


def _g(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{v:.3g}"


def result_table(results: list[Result]) -> tuple[list[str], list[list[str]]]:
    heads = ["plant", "controller", "spectral radius", "peak |u|", "energy sum|u|^2", "output error sum|y|^2"]
    rows = []
    for r in results:
        if r.built:
            grows = " (grows)" if r.radius > 1 else ""
            rows.append([r.case, r.controller, _g(r.radius), _g(r.peak_u), _g(r.energy) + grows, _g(r.output_error)])
        else:
            rows.append([r.case, r.controller, "not built", "", "", ""])
    return heads, rows


def plot(case_list: list[Case], results: list[Result]):
    """Per plant: ||u(k)|| (top) and ||y(k)|| (bottom) of each controller, log scale."""
    from matplotlib.figure import Figure

    colour = {c.name: f"C{i}" for i, c in enumerate(CONTROLLERS)}
    style = {c.name: ls for c, ls in zip(CONTROLLERS, ("-", "--", "-.", ":", "-"))}  # equal runs stay visible
    width = {c.name: w for c, w in zip(CONTROLLERS, (2.6, 2.0, 1.6, 1.4, 1.1))}
    n = len(case_list)
    fig = Figure(figsize=(3.2 * n, 6.0))
    axes = fig.subplots(2, n, squeeze=False)
    for j, case in enumerate(case_list):
        top, bottom = axes[0][j], axes[1][j]
        for r in (x for x in results if x.case == case.label and x.built):
            look = dict(color=colour[r.controller], ls=style[r.controller], lw=width[r.controller])
            top.semilogy(np.maximum(r.u_norms, 1e-16), **look)
            bottom.semilogy(np.maximum(r.y_norms, 1e-16), **look)
        top.set_title(case.label, fontsize="small")
        bottom.set_xlabel("k", fontsize="small")
        for ax in (top, bottom):
            ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("||u(k)||")
    axes[1][0].set_ylabel("||y(k)|| (y_ref = 0)")
    handles = [
        axes[0][0].plot([], [], color=colour[c.name], ls=style[c.name], lw=width[c.name], label=c.name)[0]
        for c in CONTROLLERS
    ]
    fig.legend(handles=handles, loc="upper center", ncol=len(CONTROLLERS), fontsize="small", bbox_to_anchor=(0.5, 0.97))
    fig.suptitle("Which inverse? The same exact output, different loops behind it", y=0.995, fontsize="medium")
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.86, wspace=0.3, hspace=0.25)
    return fig


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="inverses", description="The law with several inverses, least energy and MPC.")
    p.add_argument("--out", default="comparison-output", help="output folder (default: comparison-output/)")
    p.add_argument("--steps", type=int, default=STEPS, help=f"closed-loop steps (default {STEPS})")
    p.add_argument(
        "--plant", metavar="FILE", help="run on this plant file alone (.toml/.json/.mat/.npz or a built-in name)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the comparison; 0 if every check passes, 1 otherwise, 2 on bad input."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    args = _parser().parse_args(argv)
    if args.steps < 10:
        print("inverses: --steps must be at least 10", file=sys.stderr)
        return 2
    try:
        case_list = cases() if args.plant is None else [file_case(args.plant)]
    except PerfectControlError as exc:
        print(f"inverses: --plant {args.plant}: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    results, checks, notes = [], [], []
    for case in case_list:
        by_name = {}
        for ctrl in CONTROLLERS:
            r = run(case, ctrl, args.steps)
            by_name[ctrl.name] = r
            results.append(r)
            if r.note:
                notes.append(f"{case.label} / {ctrl.name}: {r.note}")
        checks += checks_for(case, by_name)
    elapsed = time.perf_counter() - t0

    t1, t2 = result_table(results), check_table(checks, subject="plant / controller")
    print(f"{args.steps} steps from each plant's x0, y_ref = 0; {elapsed:.1f} s\n")
    print(format_table(*t1))
    print("\nnotes:")
    for line in notes:
        print(f"  {line}")
    print()
    print(format_table(*t2))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    heads = [
        "plant",
        "controller",
        "built",
        "spectral_radius",
        "peak_u",
        "energy",
        "output_error",
        "regulation",
        "note",
    ]
    rows = [
        [r.case, r.controller, r.built, r.radius, r.peak_u, r.energy, r.output_error, r.regulation, r.note]
        for r in results
    ]
    write_csv(out / "inverses.csv", heads, rows)
    md = ["# Which inverse?", "", markdown_table(*t1), "", "## Notes", ""] + [f"- {n}" for n in notes]
    md += ["", "## Checks", "", markdown_table(*t2), ""]
    with atomic_write(out / "inverses.md") as fh:
        fh.write("\n".join(md))
    save_figure(plot(case_list, results), out / "inverses.png")
    print(f"\nwrote {out}/inverses.csv, inverses.md, inverses.png")
    return exit_code(checks)


if __name__ == "__main__":
    sys.exit(main())
