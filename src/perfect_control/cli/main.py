"""The ``perfect-control`` console script (also ``python -m perfect_control``).

Subcommands::

    perfect-control examples                       the built-in plants
    perfect-control solvers                        the QP solvers found here
    perfect-control diagnose PLANT                 ranks, singular values, case, theorem, poles
    perfect-control simulate PLANT --controller law|qp[:SOLVER]|mpc:N[:SOLVER] --steps K --out run.csv
    perfect-control compare PLANT --controllers law,qp:osqp,mpc:20 --steps K
    perfect-control reproduce-paper --out DIR      the paper's Figures 1-6 and a summary

PLANT is a built-in name (``paper-a``, ``paper-b``, ``paper-c``, ``quadruple-tank``,
``quadruple-tank-mp``) or a TOML / JSON plant file (:mod:`perfect_control.io.plant_files`).

Exit codes: 0 success, 1 a disagreement or solver failure found, 2 bad input
(a bad plant file, option or output path: one line on stderr, no traceback
unless ``--debug``), 130 interrupted (Ctrl-C: one line; every output file is
written whole or not at all, so a file being written keeps its old content).

The console script is split in four modules, each depending only on those after it:

- this one: :func:`main`, the error handling and the exit codes;
- :mod:`perfect_control.cli.parser`: the argument parser, its help texts and examples;
- :mod:`perfect_control.cli.commands`: one function per subcommand, and the progress bar;
- :mod:`perfect_control.cli.inputs`: the words of the command line (controller
  specs, numbers, bounds, file names), parsed and checked.

:func:`build_parser`, :class:`ControllerSpec`, :func:`parse_controller_spec`
and :class:`Progress` are importable from here.
"""

from __future__ import annotations

import sys
import traceback

from ..errors import PerfectControlError, SolverError
from .commands import EXIT_BAD_INPUT, EXIT_FOUND, Progress
from .inputs import PROG, ControllerSpec, UsageError, parse_controller_spec
from .parser import build_parser

__all__ = ["main", "build_parser", "ControllerSpec", "parse_controller_spec", "Progress", "EXIT_INTERRUPTED"]

#: The exit code after Ctrl-C: 128 + SIGINT, as shells report a process ended by it.
EXIT_INTERRUPTED = 130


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
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print(f"{PROG}: interrupted; no file was left half-written", file=sys.stderr)
        return EXIT_INTERRUPTED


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
