"""The ``perfect-control`` console script (also ``python -m perfect_control``).

Subcommands::

    perfect-control examples                       the built-in plants
    perfect-control solvers                        the QP solvers found here
    perfect-control diagnose PLANT                 ranks, singular values, case, theorem, poles
    perfect-control simulate PLANT --controller law|qp[:SOLVER]|mpc:N[:SOLVER] --steps K --out run.csv
    perfect-control compare PLANT --controllers law,qp:osqp,mpc:20 --steps K
    perfect-control reproduce-paper --out DIR      the paper's Figures 1-6 and a summary

PLANT is a built-in name (``paper-a``, ``paper-b``, ``paper-c``) or a TOML /
JSON plant file (:mod:`perfect_control.io.plant_files`).

Exit codes: 0 success, 1 a disagreement or solver failure found, 2 bad input
(a bad plant file, option or output path: one line on stderr, no traceback
unless ``--debug``).

Heavy modules (matplotlib, CasADi, the solvers) are imported inside the
commands that need them, so ``examples`` and ``--help`` start quickly.

This module holds the commands and the argument parser; the words of the
command line (controller specs, numbers, bounds, file names) are parsed and
checked in :mod:`perfect_control.cli.inputs`, whose :class:`ControllerSpec`
and :func:`parse_controller_spec` are importable from here.
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import PerfectControlError, SolverError
from ..plotting import FIGURE_FORMATS
from ..tables import format_table
from .inputs import (
    PROG,
    SPEC_HELP,
    ControllerSpec,
    NotAvailable,
    UsageError,
    bounds_for,
    check_suffix,
    controller_list,
    describe_reference,
    expectation,
    make_controller,
    parse_controller_spec,
    positive_int,
    prepare_parent,
    refuse_given_bounds,
    run_setup,
)

__all__ = ["main", "build_parser", "ControllerSpec", "parse_controller_spec", "Progress"]

EXIT_OK, EXIT_FOUND, EXIT_BAD_INPUT = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # one readable line, exit code 2
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


# --------------------------------------------------------------------------- progress
class Progress:
    """A one-line progress bar on stderr, drawn at most ten times a second.

    Enabled when ``enabled`` is True, or when it is None and stderr is a
    terminal; otherwise every method does nothing, so scripts and pipes get
    clean output.
    """

    def __init__(self, total: int, label: str, enabled: bool | None = None, stream=None, width: int = 30) -> None:
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled and total > 0
        self.total, self.label, self.width = total, label, width
        self.done = 0
        self._start = time.monotonic()
        self._last = -1.0

    def update(self, n: int = 1) -> None:
        """Count ``n`` more units of work."""
        if not self.enabled:
            return
        self.done += n
        now = time.monotonic()
        if now - self._last >= 0.1 or self.done >= self.total:
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        done = min(self.done, self.total)
        filled = int(self.width * done / self.total)
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {done}/{self.total} {now - self._start:5.1f}s")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if self.enabled:
            if self.done < self.total:  # work ended early (an error, or fewer calls than estimated)
                self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()


class _Counted:
    """Wraps a controller: counts its steps (for messages and the progress bar), forwards the rest."""

    def __init__(self, controller: Any, progress: Progress | None = None) -> None:
        self._inner = controller
        self._progress = progress
        self.calls = 0

    def control(self, x, u_past, y_ref):
        u = self._inner.control(x, u_past, y_ref)
        self.calls += 1
        if self._progress is not None:
            self._progress.update()
        return u

    def __getattr__(self, name: str):  # solver records, names, ... for the agreement report
        return getattr(self._inner, name)


# --------------------------------------------------------------------------- controllers
# --------------------------------------------------------------------------- arguments
def _headless() -> None:
    """The commands only write figure files: use matplotlib's Agg backend, never a GUI."""
    import matplotlib

    matplotlib.use("Agg")


def _load(args):
    from ..io.plant_files import load_plant

    return load_plant(args.plant)


# --------------------------------------------------------------------------- commands
def _cmd_examples(args) -> int:
    from ..io.plant_files import BUILTIN_PLANTS, load_plant, plant_to_json, plant_to_toml

    if args.toml or args.json:
        spec = load_plant(args.toml or args.json)
        sys.stdout.write(plant_to_toml(spec) if args.toml else plant_to_json(spec))
        return EXIT_OK
    print("built-in plants (use the name wherever a PLANT is asked for):")
    for name in BUILTIN_PLANTS:
        p = load_plant(name).plant
        print(f"  {name}  n={p.n} nu={p.nu} ny={p.ny} d={p.delay}  {p.description}")
    print(f"\nstart a plant file of your own from one of them:  {PROG} examples --toml paper-c > my-plant.toml")
    return EXIT_OK


def _cmd_solvers(args) -> int:
    try:
        from ..solvers import available_solvers
    except ModuleNotFoundError as exc:
        if exc.name != "perfect_control.solvers" and not str(exc.name).startswith("perfect_control."):
            raise
        raise NotAvailable(f"{PROG}: the QP solver adapters are not part of this installation yet.") from None
    names = available_solvers()
    print("QP solvers available here (use as qp:NAME or mpc:N:NAME):")
    for name in names:
        print(f"  {name}")
    return EXIT_OK


def _format_poles(poles) -> list[str]:
    import numpy as np

    order = np.argsort(-np.abs(poles))
    return [f"{p.real: .3e}{p.imag:+.3e}j  |p| = {abs(p):.3e}" for p in np.asarray(poles)[order]]


def _cmd_diagnose(args) -> int:
    import json

    import numpy as np

    from ..core.law import PerfectControl

    spec = _load(args)
    plant = spec.plant
    diag = plant.diagnose(tol=args.tol)
    law = PerfectControl(plant, tol=args.tol)
    poles = law.closed_loop_poles()
    steps = law.deadbeat_steps()
    if args.json:
        doc = {
            "plant": plant.name,
            "source": spec.source,
            "n": diag.n,
            "nu": diag.nu,
            "ny": diag.ny,
            "delay": diag.delay,
            "rank_B": diag.rank_B,
            "rank_C": diag.rank_C,
            "rank_CB": diag.rank_CB,
            "singular_values_CB": diag.singular_values_CB.tolist(),
            "rank_tolerance_CB": diag.rank_tolerance_CB,
            "case": diag.case,
            "full_rank": diag.full_rank,
            "output_tracking": diag.output_tracking,
            "theorem_conditions": diag.theorem_conditions,
            "controllable": diag.controllable,
            "deadbeat_steps": steps,
            "closed_loop_poles": [[float(p.real), float(p.imag)] for p in poles],
        }
        print(json.dumps(doc, indent=2))
        return EXIT_OK
    print(f"plant {plant.name or '(unnamed)'}  ({spec.source})")
    if plant.description:
        print(plant.description)
    print()
    print(diag)
    print()
    dz = plant.n + (plant.delay - 1) * plant.nu
    verdict = f"deadbeat: the augmented state is zero after {steps} steps" if steps else "not deadbeat"
    print(f"closed loop under the law, on z = [x; u(k-1); ...; u(k-d+1)] (dimension {dz}): {verdict}")
    print(f"max |pole| = {np.abs(poles).max():.3e}  (a nilpotent loop's poles show as ~eps^(1/m), not exact zeros)")
    for line in _format_poles(poles):
        print(f"  {line}")
    return EXIT_OK


def _cmd_simulate(args) -> int:
    from ..core.simulate import simulate
    from ..io.results import TRAJECTORY_FORMATS, write_trajectory

    out = check_suffix(args.out, TRAJECTORY_FORMATS, "--out")
    plot = check_suffix(args.plot, FIGURE_FORMATS, "--plot")
    spec_plant = _load(args)
    plant = spec_plant.plant
    x0, y_ref, all_bounds = run_setup(args, spec_plant)
    spec = args.controller
    refuse_given_bounds(spec, args)
    bounds, ignored = bounds_for(spec, all_bounds)
    if ignored:
        print(f"note: {spec.text} ignores the plant file's bounds {', '.join(ignored)}", file=sys.stderr)
    controller = make_controller(spec, plant, bounds, args)
    progress = Progress(args.steps, f"simulate {spec.text}", enabled=True if args.progress else None)
    counted = _Counted(controller, progress)
    try:
        traj = simulate(plant, counted, x0, args.steps, y_ref=y_ref)
    except SolverError as exc:
        progress.close()
        print(f"{PROG}: solver failure at step {counted.calls} of {spec.text}: {exc}", file=sys.stderr)
        return EXIT_FOUND
    progress.close()
    d = plant.delay
    err = abs(traj.output_error[d:]).max() if traj.steps >= d else float("nan")
    print(
        f"{plant.name}: {spec.text}, {args.steps} steps, d = {d}, {describe_reference(y_ref)}; "
        f"max |y - y_ref| for k >= d: {err:.3e}; max |u|: {abs(traj.u).max():.3e}"
    )
    meta = {
        "plant": plant.name,
        "source": spec_plant.source,
        "controller": spec.text,
        "steps": args.steps,
        "x0": [float(v) for v in x0],
        "y_ref": None if y_ref is None else [float(v) for v in y_ref],
        "bounds": {k: [float(x) for x in v] for k, v in bounds.items()},
    }
    if out is not None:
        print(f"wrote {write_trajectory(traj, prepare_parent(out), metadata=meta)}")
    if plot is not None:
        _headless()
        from ..plotting import plot_trajectory, save_figure

        title = f"{plant.name}: {spec.text}, d = {d}, {describe_reference(y_ref)}"
        print(f"wrote {save_figure(plot_trajectory(traj, title=title), prepare_parent(plot))}")
    return EXIT_OK


def _cmd_compare(args) -> int:
    from ..analysis.agreement import Refused, compare_runs

    specs: list[ControllerSpec] = args.controllers
    if all(spec.kind == "law" for spec in specs):
        raise UsageError(f"{PROG}: compare needs a controller besides the law (the reference), e.g. law,qp:osqp")
    out_paths = [check_suffix(p, (".csv", ".md", ".json"), "--out") for p in args.out or []]
    plot = check_suffix(args.plot, FIGURE_FORMATS, "--plot")
    plot_agreement = check_suffix(args.plot_agreement, FIGURE_FORMATS, "--plot-agreement")
    spec_plant = _load(args)
    plant = spec_plant.plant
    x0, y_ref, all_bounds = run_setup(args, spec_plant)
    controllers, expectations = {}, {}
    for spec in specs:
        bounds, _ = bounds_for(spec, all_bounds)
        try:
            controllers[spec.text] = make_controller(spec, plant, bounds, args)
        except SolverError as exc:  # refused at setup: reported as a rejected row, not a crash
            controllers[spec.text] = Refused(exc)
        expectations[spec.text] = expectation(spec, args, bounded=bool(bounds))
    has_law = "law" in controllers
    others = len(controllers) - has_law
    # control() calls of the wrapped controllers: each other one runs once; the law runs its own loop and,
    # in closed-loop mode, is asked again at every other controller's states
    calls = args.steps * (others + has_law * (1 + (others if args.mode == "closed-loop" else 0)))
    progress = Progress(calls, "compare", enabled=True if args.progress else None)
    wrapped = {name: _Counted(c, progress) for name, c in controllers.items()} if progress.enabled else controllers
    report = compare_runs(
        plant, wrapped, x0, args.steps, y_ref=y_ref, mode=args.mode, reference="law" if has_law else None
    )
    progress.close()
    print(report)
    print()
    results = {row.controller: expectations[row.controller].judge(row) for row in report}
    judged = [
        [row.controller, expectations[row.controller].label, row.verdict, results[row.controller]] for row in report
    ]
    print(format_table(["controller", "expected", "verdict", "result"], judged))
    for path in out_paths:
        _write_report(report, prepare_parent(path), results, expectations)
        print(f"wrote {path}")
    if plot is not None:
        _compare_figure(plant, specs, all_bounds, x0, y_ref, args, plot)
    if plot_agreement is not None:
        _headless()
        from ..plotting import plot_agreement as draw
        from ..plotting import save_figure

        rows = list(report)
        fig = draw(
            [r.controller for r in rows],
            [r.max_du if r.answered else float("nan") for r in rows],
            [r.max_dy if r.answered else float("nan") for r in rows],
            tolerance=report.tolerance.u_threshold(max((r.max_u_law for r in rows if r.answered), default=0.0)),
            title=f"{plant.name}: agreement with the law over {args.steps} steps",
        )
        print(f"wrote {save_figure(fig, prepare_parent(plot_agreement))}")
    failed = [name for name, result in results.items() if result == "fail"]
    if failed:
        print(f"{PROG}: not as expected: {', '.join(failed)}", file=sys.stderr)
        return EXIT_FOUND
    return EXIT_OK


def _write_report(report, path: Path, results: dict[str, str], expectations) -> None:
    import json
    from dataclasses import asdict

    suffix = path.suffix.lower()
    if suffix == ".csv":
        report.to_csv(path)
    elif suffix == ".md":
        path.write_text(report.to_markdown(), encoding="utf-8")
    else:
        rows = [
            {**asdict(r), "expected": expectations[r.controller].label, "result": results[r.controller]} for r in report
        ]
        doc = {
            "plant": report.plant,
            "reference": report.reference,
            "mode": report.mode,
            "steps": report.steps,
            "rank_CB": report.rank_CB,
            "sigma_r": report.sigma_r,
            "rows": rows,
        }
        path.write_text(json.dumps(doc, indent=2, default=float) + "\n", encoding="utf-8")


def _compare_figure(plant, specs: list[ControllerSpec], all_bounds, x0, y_ref, args, path: Path) -> None:
    """Run fresh copies of the controllers in closed loop and draw them overlaid (failures left out, with a note).

    Fresh objects, because controllers such as MPC remember their last input.
    """
    _headless()
    from ..core.simulate import simulate
    from ..plotting import plot_comparison, save_figure

    law = ControllerSpec("law", "law")
    runs = {}
    for spec in specs if any(s.kind == "law" for s in specs) else [law, *specs]:
        try:
            controller = make_controller(spec, plant, bounds_for(spec, all_bounds)[0], args)
            runs[spec.text] = simulate(plant, controller, x0, args.steps, y_ref=y_ref)
        except SolverError as exc:
            print(f"note: {spec.text} is not in the figure: {exc}", file=sys.stderr)
    title = f"{plant.name}: {', '.join(runs)}; {describe_reference(y_ref)}"
    fig = plot_comparison(runs, baseline="law", title=title)
    print(f"wrote {save_figure(fig, prepare_parent(path))}")


def _cmd_reproduce_paper(args) -> int:
    from ..analysis.paper import format_summary, run_paper_examples, write_paper_outputs

    runs = run_paper_examples(steps=args.steps, level=args.level)
    for r in runs:
        print(f"example {r.name}: {r.case}; theorem conditions {'hold' if r.theorem_conditions else 'fail'}")
    print()
    print(format_summary(runs))
    progress = Progress(2 * len(runs), "figures", enabled=True if args.progress else None)
    _headless()
    written = write_paper_outputs(runs, args.out, level=args.level, progress=progress.update)
    progress.close()
    print(f"\nwrote {len(written)} files to {args.out}")
    bad = [r.name for r in runs if r.theorem_conditions and r.zero_ref_max_output > 1e-12]
    if bad:
        print(f"unexpected: examples {', '.join(bad)} are not deadbeat", file=sys.stderr)
        return EXIT_FOUND
    return EXIT_OK


# --------------------------------------------------------------------------- parser
_PLANT_HELP = "a built-in plant (paper-a, paper-b, paper-c) or a .toml / .json plant file"


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("plant", metavar="PLANT", help=_PLANT_HELP)
    p.add_argument("--steps", type=positive_int, default=20, help="closed-loop steps (default: 20)")
    p.add_argument("--x0", nargs="+", metavar="X", help="initial state, n numbers (default: the plant file's x0)")
    p.add_argument(
        "--y-ref",
        nargs="+",
        metavar="Y",
        help="constant reference: one number for every output, or ny numbers (default: 0)",
    )
    p.add_argument("--u-min", nargs="+", metavar="U", help="input lower bound: one number or nu (qp, mpc)")
    p.add_argument("--u-max", nargs="+", metavar="U", help="input upper bound: one number or nu (qp, mpc)")
    p.add_argument("--du-min", nargs="+", metavar="DU", help="input-rate lower bound, u(k) - u(k-1) (mpc)")
    p.add_argument("--du-max", nargs="+", metavar="DU", help="input-rate upper bound (mpc)")
    p.add_argument("--y-min", nargs="+", metavar="Y", help="output lower bound: one number or ny (mpc; soft)")
    p.add_argument("--y-max", nargs="+", metavar="Y", help="output upper bound: one number or ny (mpc; soft)")
    p.add_argument(
        "--hard-output-bounds",
        action="store_true",
        help="make MPC's output bounds hard: an infeasible step is a solver failure (exit code 1)",
    )
    p.add_argument(
        "--formulation",
        default="min-norm",
        choices=("min-norm", "normal-equations", "tikhonov", "least-squares"),
        help="one-step QP formulation for qp controllers (default: min-norm)",
    )
    p.add_argument("--eps", type=float, default=None, help="Tikhonov weight for --formulation tikhonov")
    p.add_argument("--R", type=float, default=None, help="MPC input weight R (scalar; default: MPC's)")
    p.add_argument("--R-delta", dest="R_delta", type=float, default=None, help="MPC input-rate weight (scalar)")
    _progress_option(p)


def _progress_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--progress", action="store_true", help="show a progress bar even when stderr is not a terminal")


def _examples_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--toml", metavar="NAME", help="print plant NAME as a TOML plant file")
    g.add_argument("--json", metavar="NAME", help="print plant NAME as a JSON plant file")


def _no_options(p: argparse.ArgumentParser) -> None:
    """``solvers`` takes nothing but ``--debug``."""


def _diagnose_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("plant", metavar="PLANT", help=_PLANT_HELP)
    p.add_argument("--tol", type=float, default=None, help="rank threshold (default: max(m, n) eps sigma_max)")
    p.add_argument("--json", action="store_true", help="print the diagnosis as JSON")


def _simulate_options(p: argparse.ArgumentParser) -> None:
    _add_run_options(p)
    p.add_argument(
        "--controller",
        type=parse_controller_spec,
        default=parse_controller_spec("law"),
        metavar="SPEC",
        help=f"{SPEC_HELP} (default: law)",
    )
    p.add_argument("--out", metavar="FILE", help="write the trajectory to FILE.csv or FILE.json")
    p.add_argument("--plot", metavar="FILE", help="write the figure to FILE.png, .pdf or .svg")


def _compare_options(p: argparse.ArgumentParser) -> None:
    _add_run_options(p)
    p.add_argument(
        "--controllers",
        type=controller_list,
        default=controller_list("law,qp:osqp"),
        metavar="LIST",
        help=f"comma-separated controllers: {SPEC_HELP} (default: law,qp:osqp)",
    )
    p.add_argument(
        "--mode",
        choices=("closed-loop", "along"),
        default="closed-loop",
        help="closed-loop: each controller runs its own loop; along: all answer at the law's states",
    )
    p.add_argument(
        "--out", action="append", metavar="FILE", help="write the table to FILE.csv, .md or .json (repeatable)"
    )
    p.add_argument("--plot", metavar="FILE", help="the runs overlaid with a difference panel (.png/.pdf/.svg)")
    p.add_argument(
        "--plot-agreement",
        metavar="FILE",
        help="bars of max ||u - u_law||, max ||y - y_law|| (Euclidean) per controller (.png/.pdf/.svg)",
    )


def _reproduce_paper_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="paper-figures", help="folder for figures and summary (default: paper-figures)")
    p.add_argument("--steps", type=positive_int, default=12, help="simulation steps (default: 12)")
    p.add_argument("--level", type=float, default=1.0, help="the non-zero reference on every output (default: 1)")
    _progress_option(p)


@dataclass(frozen=True)
class _Command:
    """A subcommand: what runs it, its one-line help, its description, its examples, its options."""

    run: Callable[[argparse.Namespace], int]
    help: str
    description: str
    examples: tuple[str, ...]
    options: Callable[[argparse.ArgumentParser], None]


#: The subcommands, in the order ``--help`` lists them.
_COMMANDS: dict[str, _Command] = {
    "examples": _Command(
        _cmd_examples,
        "list the built-in plants, or print one as a plant file to edit",
        "The built-in plants (the paper's Section V examples), one line each.",
        ("examples", "examples --toml paper-c > my-plant.toml"),
        _examples_options,
    ),
    "solvers": _Command(
        _cmd_solvers,
        "list the QP solvers found on this machine (names for qp:SOLVER and mpc:N:SOLVER)",
        "The solver names OneStepQP and MPC accept here: osqp, qpsolvers:NAME, casadi:PLUGIN.",
        ("solvers", "simulate paper-c --controller qp:qpsolvers:daqp --out run.csv"),
        _no_options,
    ),
    "diagnose": _Command(
        _cmd_diagnose,
        "ranks, singular values of CB, the rank case, theorem conditions, closed-loop poles",
        "What the paper's theory says about PLANT, and the poles of the closed loop under the law.",
        ("diagnose paper-b", "diagnose my-plant.toml --json"),
        _diagnose_options,
    ),
    "simulate": _Command(
        _cmd_simulate,
        "run one controller in closed loop; write the trajectory (CSV/JSON) and a figure",
        "Run one controller on PLANT from x0 and write the trajectory: columns "
        "k, x1.., u1.., y1.., y_ref1.. (CSV) or the same with metadata (JSON).",
        (
            "simulate paper-c --controller law --steps 10 --out run.csv --plot run.png",
            "simulate paper-b --controller law --y-ref 1 --out run.json",
            "simulate paper-c --controller qp:osqp --u-min -0.05 --u-max 0.05 --out qp.csv",
            "simulate my-plant.toml --controller mpc:20 --steps 50 --out mpc.csv",
        ),
        _simulate_options,
    ),
    "compare": _Command(
        _cmd_compare,
        "the agreement report: controllers against the law, as a table and files",
        "Run every controller in closed loop on PLANT and compare each step with the law's "
        "answer at the same state: max ||u - u_law||, max ||y - y_law|| (Euclidean), the part of du in "
        "ker(CB), the cost difference, time per step. Exit code 1 when a controller is not as expected "
        "(see the table).",
        (
            "compare paper-c --controllers law,qp:osqp,qp:qpsolvers:daqp,mpc:20",
            "compare paper-c --controllers law,qp --formulation least-squares --out report.md",
            "compare paper-a --controllers law,qp:osqp --steps 30 --out report.csv --plot runs.png",
        ),
        _compare_options,
    ),
    "reproduce-paper": _Command(
        _cmd_reproduce_paper,
        "the paper's examples A, B, C: diagnosis, closed loops, summary, Figures 1-6",
        "Figures 1-6 of Feliks & Hunek (2020): x, u, y of examples A, B, C with y_ref != 0 "
        "(odd figures; the paper gives no value, --level sets it) and y_ref = 0 (even figures), "
        "and a summary table (summary.txt, summary.csv).",
        ("reproduce-paper --out paper-figures", "reproduce-paper --out paper-figures --steps 12 --level 0.5"),
        _reproduce_paper_options,
    ),
}


def _examples_text(*commands: str) -> str:
    return "examples:\n" + "\n".join(f"  {PROG} {c}" for c in commands)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser, with one sub-parser per subcommand; every help text ends with examples."""
    debug = _Parser(add_help=False)
    debug.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
    parser = _Parser(
        prog=PROG,
        description="Perfect (inverse-model) control of delayed MIMO state-space plants "
        "x(k+1) = A x(k) + B u(k-d+1), y = C x.",
        epilog=_examples_text(
            "examples",
            "diagnose paper-c",
            "simulate paper-c --controller law --steps 10 --out run.csv --plot run.png",
            "compare paper-c --controllers law,qp:osqp,mpc:20 --steps 20 --out agreement.csv",
            "reproduce-paper --out paper-figures",
        )
        + "\n\nexit codes: 0 success, 1 a disagreement or solver failure found, 2 bad input",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser, required=True)
    for name, command in _COMMANDS.items():
        p = sub.add_parser(
            name,
            parents=[debug],
            help=command.help,
            description=command.description,
            epilog=_examples_text(*command.examples),
        )
        p.set_defaults(func=command.run)
        command.options(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 success, 1 found a problem, 2 bad input)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    try:
        args = build_parser().parse_args(argv)
        return int(args.func(args))
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0) if not isinstance(exc.code, str) else EXIT_BAD_INPUT
    except (UsageError, PerfectControlError, OSError) as exc:
        if debug:
            traceback.print_exc()
        line, code = _failure(exc)
        print(line, file=sys.stderr)
        return code


def _failure(exc: Exception) -> tuple[str, int]:
    """The one stderr line and the exit code of an error that ended a command."""
    if isinstance(exc, UsageError):
        return str(exc), EXIT_BAD_INPUT
    if isinstance(exc, SolverError):
        return f"{PROG}: solver failure: {exc}", EXIT_FOUND
    if isinstance(exc, PerfectControlError):
        return f"{PROG}: error: {exc}", EXIT_BAD_INPUT
    where = f" {exc.filename}:" if getattr(exc, "filename", None) else ""
    return f"{PROG}:{where} {exc.strerror or exc}", EXIT_BAD_INPUT
