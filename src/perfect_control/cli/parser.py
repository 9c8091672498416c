"""The argument parser of the console script: subcommands, options, help texts and examples.

:func:`build_parser` makes one sub-parser per entry of :data:`COMMANDS`; each
sub-parser's default ``func`` is the command that runs it (in
:mod:`perfect_control.cli.commands`). A usage error is raised as
:class:`~perfect_control.cli.inputs.UsageError` (one readable line, exit code
2) instead of argparse's own exit.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass

from .. import __version__
from . import commands, study
from .inputs import (
    PROG,
    SPEC_HELP,
    UsageError,
    attach_numbers,
    controller_list,
    finite_float,
    parse_controller_spec,
    positive_int,
)

__all__ = ["build_parser", "COMMANDS", "NUMBER_LISTS", "NUMBER_OPTIONS"]


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # one readable line, exit code 2
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")

    def parse_known_args(self, args=None, namespace=None):  # negative numbers as values: see attach_numbers
        args = sys.argv[1:] if args is None else list(args)
        return super().parse_known_args(attach_numbers(args, NUMBER_LISTS, NUMBER_OPTIONS), namespace)


#: Options that take one or more numbers (``nargs="+"``) and options that take one number: the words after
#: them that are numbers are their values, negative ones included (``--u-min -1e-3``, ``--x0 -1e-3 2``).
NUMBER_LISTS = frozenset({"--x0", "--y-ref", "--u-min", "--u-max", "--du-min", "--du-max", "--y-min", "--y-max"})
NUMBER_OPTIONS = frozenset({"--steps", "--eps", "--R", "--R-delta", "--tol", "--level"})


_PLANT_HELP = (
    "a built-in plant (paper-a, paper-b, paper-c, quadruple-tank, quadruple-tank-mp) or a plant file: "
    ".toml / .json with A, B, C and the paper's "
    "delay = d or MATLAB's input_delay = m (samples; d = m + 1; one per input for per-channel dead times), "
    "dt (the sample time: a t column, seconds in figures), continuous = true (A, B, C continuous time, "
    "sampled by zero-order hold at dt, input_delay then in the unit of dt), or num, den, io_delay (a "
    "transfer-function matrix); or .mat / .npz (MATLAB's A, B, C, D, Ts, InputDelay)"
)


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
    p.add_argument("--eps", type=finite_float, default=None, help="Tikhonov weight for --formulation tikhonov")
    p.add_argument("--R", type=finite_float, default=None, help="MPC input weight R (scalar; default: MPC's)")
    p.add_argument("--R-delta", dest="R_delta", type=finite_float, default=None, help="MPC input-rate weight (scalar)")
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
    p.add_argument("--tol", type=finite_float, default=None, help="rank threshold (default: max(m, n) eps sigma_max)")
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
    p.add_argument(
        "--plot", metavar="FILE", help="the runs, one panel per output and input, reference and bounds (.png/.pdf/.svg)"
    )
    p.add_argument(
        "--plot-agreement",
        metavar="FILE",
        help="bars of max ||u - u_law||, max ||y - y_law|| (Euclidean) per controller (.png/.pdf/.svg)",
    )


def _reproduce_paper_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="paper-figures", help="folder for figures and summary (default: paper-figures)")
    p.add_argument("--steps", type=positive_int, default=12, help="simulation steps (default: 12)")
    p.add_argument(
        "--level", type=finite_float, default=1.0, help="the non-zero reference on every output (default: 1)"
    )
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
COMMANDS: dict[str, _Command] = {
    "examples": _Command(
        commands.cmd_examples,
        "list the built-in plants, or print one as a plant file to edit",
        "The built-in plants (the paper's Section V examples), one line each.",
        ("examples", "examples --toml paper-c > my-plant.toml"),
        _examples_options,
    ),
    "solvers": _Command(
        commands.cmd_solvers,
        "list the QP solvers found on this machine (names for qp:SOLVER and mpc:N:SOLVER)",
        "The solver names OneStepQP and MPC accept here: osqp, qpsolvers:NAME, casadi:PLUGIN.",
        ("solvers", "simulate paper-c --controller qp:qpsolvers:daqp --out run.csv"),
        _no_options,
    ),
    "diagnose": _Command(
        commands.cmd_diagnose,
        "ranks, singular values of CB, the rank case, theorem conditions, closed-loop poles",
        "What the paper's theory says about PLANT, and the poles of the closed loop under the law.",
        ("diagnose paper-b", "diagnose my-plant.toml --json"),
        _diagnose_options,
    ),
    "simulate": _Command(
        commands.cmd_simulate,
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
        commands.cmd_compare,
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
        commands.cmd_reproduce_paper,
        "the paper's examples A, B, C: diagnosis, closed loops, summary, Figures 1-6",
        "Figures 1-6 of Feliks & Hunek (2020): x, u, y of examples A, B, C with y_ref != 0 "
        "(odd figures; the paper gives no value, --level sets it) and y_ref = 0 (even figures), "
        "and a summary table (summary.txt, summary.csv).",
        ("reproduce-paper --out paper-figures", "reproduce-paper --out paper-figures --steps 12 --level 0.5"),
        _reproduce_paper_options,
    ),
    "study": _Command(
        study.cmd_study,
        "comparison studies: run a STUDY.toml (resumable, local processes or Dask), summarize, plot",
        "Plant families x controllers x scenarios x seeds from a TOML file, one row of metrics per cell, "
        "written as part files as cells finish; a rerun skips the cells already done.",
        (
            "study run comparisons/studies/rank-deficient.toml --out results/",
            "study run comparisons/studies/rank-deficient.toml --out results/ --workers 2",
            "study run comparisons/studies/rank-deficient.toml --out results/ --scheduler tcp://host:8786",
            "study summarize results/",
            "study plot results/ --out docs/",
        ),
        study.add_study_options,
    ),
}


def _examples_text(*lines: str) -> str:
    return "examples:\n" + "\n".join(f"  {PROG} {line}" for line in lines)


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
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser, required=True)
    for name, command in COMMANDS.items():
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
