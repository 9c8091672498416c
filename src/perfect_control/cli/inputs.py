"""What the command line names, parsed and checked: controller specs, numbers, bounds, file names.

The console script (:mod:`perfect_control.cli.main`) keeps the error handling,
:mod:`perfect_control.cli.parser` the argument parser and
:mod:`perfect_control.cli.commands` the commands; this module turns the words
of the command line into the package's objects: a ``law`` / ``qp[:SOLVER]`` /
``mpc:N[:SOLVER]`` spec into a :class:`ControllerSpec` and then a controller
with the bounds it honours, ``--x0 1,2`` into a checked array. Bad input
raises :class:`UsageError`, which the console script prints as one line with
exit code 2.
"""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "PROG",
    "UsageError",
    "NotAvailable",
    "ControllerSpec",
    "SPEC_HELP",
    "parse_controller_spec",
    "controller_list",
    "make_controller",
    "BOUND_OPTIONS",
    "TAKES_BOUNDS",
    "bounds_for",
    "refuse_given_bounds",
    "expectation",
    "numbers",
    "attach_numbers",
    "sized",
    "positive_int",
    "finite_float",
    "check_suffix",
    "prepare_parent",
    "run_setup",
    "describe_reference",
]

PROG = "perfect-control"


class UsageError(Exception):
    """Bad command-line input: reported in one line with exit code 2."""


class NotAvailable(UsageError):
    """A controller family whose module is not part of this installation (yet)."""


@dataclass(frozen=True)
class ControllerSpec:
    """A controller named on the command line.

    ``law``; ``qp`` or ``qp:SOLVER`` (SOLVER as OneStepQP names them:
    ``osqp``, ``qpsolvers:<name>``, ``casadi:<plugin>``); ``mpc:N`` or
    ``mpc:N:SOLVER`` with horizon N.
    """

    text: str
    kind: str
    solver: str | None = None
    horizon: int | None = None


SPEC_HELP = "law, qp, qp:SOLVER (auto [default], osqp, daqp, qpsolvers:NAME, casadi:PLUGIN), mpc:N or mpc:N:SOLVER"


def parse_controller_spec(text: str) -> ControllerSpec:
    """Parse ``law`` / ``qp[:SOLVER]`` / ``mpc:N[:SOLVER]``; raises ``argparse.ArgumentTypeError``."""
    text = text.strip()
    kind, _, rest = text.partition(":")
    kind = kind.lower()
    if kind == "law" and not rest:
        return ControllerSpec(text, "law")
    if kind == "qp":
        return ControllerSpec(text, "qp", solver=rest or None)
    if kind == "mpc":
        horizon, _, solver = rest.partition(":")
        if not re.fullmatch(r"[1-9][0-9]*", horizon):
            raise argparse.ArgumentTypeError(f"{text!r}: mpc needs a horizon N >= 1, as in mpc:20")
        return ControllerSpec(text, "mpc", solver=solver or None, horizon=int(horizon))
    raise argparse.ArgumentTypeError(f"{text!r} is not a controller; use {SPEC_HELP}")


def controller_list(text: str) -> list[ControllerSpec]:
    """The specs of ``--controllers a,b,c``, each named once; raises ``argparse.ArgumentTypeError``."""
    specs = [parse_controller_spec(part) for part in text.split(",") if part.strip()]
    if not specs:
        raise argparse.ArgumentTypeError("give at least one controller, e.g. law,qp:osqp")
    names = [s.text for s in specs]
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r} names a controller twice")
    return specs


def _import_controller_class(module: str, name: str, spec: ControllerSpec):
    import importlib

    try:
        mod = importlib.import_module(f"perfect_control.{module}")
    except ModuleNotFoundError as exc:
        if exc.name != f"perfect_control.{module}":
            raise
        raise NotAvailable(
            f"{PROG}: controller {spec.text!r} is not available yet: perfect_control.{module} is not part of "
            "this installation. Use --controller law."
        ) from None
    cls = getattr(mod, name, None)
    if cls is None:
        raise NotAvailable(f"{PROG}: controller {spec.text!r} is not available yet: perfect_control.{module}.{name}.")
    return cls


def make_controller(spec: ControllerSpec, plant, bounds: dict[str, Any], args) -> Any:
    """The controller object of ``spec`` for ``plant``, with the bounds that apply to it."""
    if spec.kind == "law":
        from ..core.law import PerfectControl

        return PerfectControl(plant)
    solver = {} if spec.solver is None else {"solver": spec.solver}
    if spec.kind == "qp":
        OneStepQP = _import_controller_class("qp.one_step", "OneStepQP", spec)
        input_bounds = {k: v for k, v in bounds.items() if k in ("u_min", "u_max")}
        eps = {} if getattr(args, "eps", None) is None else {"eps": args.eps}
        return OneStepQP(plant, formulation=args.formulation, **solver, **input_bounds, **eps)
    MPC = _import_controller_class("mpc.controller", "MPC", spec)
    weights = {k: getattr(args, k) for k in ("R", "R_delta") if getattr(args, k, None) is not None}
    outputs = {"output_constraints": "hard"} if getattr(args, "hard_output_bounds", False) else {}
    return MPC(plant, spec.horizon, **weights, **solver, **bounds, **outputs)


def bounds_for(spec: ControllerSpec, bounds: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """The bounds a controller takes, and the names of those it ignores."""
    takes = TAKES_BOUNDS[spec.kind]
    return {k: v for k, v in bounds.items() if k in takes}, [k for k in bounds if k not in takes]


def refuse_given_bounds(spec: ControllerSpec, args) -> None:
    """Bounds given as options to a controller that cannot honour them are bad input, not a note."""
    given = [key for key in BOUND_OPTIONS if getattr(args, key, None) is not None]
    refused = [key for key in given if key not in TAKES_BOUNDS[spec.kind]]
    if refused:
        options = ", ".join("--" + key.replace("_", "-") for key in refused)
        takes = {"law": "the law takes no bounds", "qp": "qp takes only --u-min/--u-max"}[spec.kind]
        raise UsageError(f"{PROG}: {spec.text} cannot honour {options}: {takes}; use mpc:N for them")


#: Bound options/keys, each with the size it is counted in.
BOUND_OPTIONS = {"u_min": "nu", "u_max": "nu", "du_min": "nu", "du_max": "nu", "y_min": "ny", "y_max": "ny"}
#: The bounds each controller family honours.
TAKES_BOUNDS = {"law": (), "qp": ("u_min", "u_max"), "mpc": tuple(BOUND_OPTIONS)}


def numbers(tokens: list[str] | None, option: str) -> list[float] | None:
    """Numbers from ``1 2 3``, ``1,2,3`` or ``[1, 2, 3]`` (negative values as ``--opt -1`` or ``--opt=-1,2``)."""
    if tokens is None:
        return None
    text = " ".join(tokens).replace("[", " ").replace("]", " ").replace(";", " ")
    parts = [p for p in re.split(r"[,\s]+", text) if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        bad = next(p for p in parts if not _is_float(p))
        raise UsageError(f"{PROG}: {option}: {bad!r} is not a number") from None
    if not values:
        raise UsageError(f"{PROG}: {option}: give at least one number")
    return values


#: A number as the command line writes it: 1, -1e-3, .5, +2., inf, -inf, nan; or a comma list of them.
_NUMBER = r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|inf|infinity|nan)"
_NUMBERS = re.compile(rf"{_NUMBER}(?:,{_NUMBER})*", re.IGNORECASE)


def attach_numbers(argv: list[str], many: frozenset[str], one: frozenset[str]) -> list[str]:
    """``--u-min -1e-3`` as ``--u-min=-1e-3``: numbers after a numeric option are that option's values.

    argparse takes a word that starts with ``-`` for an option unless it looks
    like a plain negative number (``-1``, ``-0.5``; not ``-1e-3`` or
    ``-inf``), and so refuses ``--u-min -1e-3`` and ``--x0 -1e-3 2`` with
    "expected at least one argument". This joins the numbers that follow an
    option of ``many`` (``nargs="+"``) into one ``--opt=a,b`` word, and the
    one number after an option of ``one`` into ``--opt=a``, which argparse
    reads as that option's value. Other words, and everything after ``--``,
    are left as they are.
    """
    out: list[str] = []
    i = 0
    while i < len(argv):
        word = argv[i]
        i += 1
        if word == "--":
            out += argv[i - 1 :]
            break
        if word in many or word in one:
            values = []
            while i < len(argv) and _NUMBERS.fullmatch(argv[i]) and (word in many or not values):
                values.append(argv[i])
                i += 1
            if values:
                word = f"{word}={','.join(values)}"
        out.append(word)
    return out


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def sized(
    values: list[float] | None, option: str, size: int, what: str, broadcast: bool = True, infinite_ok: bool = False
):
    """``values`` as an array of ``size``; a single number is repeated when ``broadcast``; NaN refused."""
    import numpy as np

    if values is None:
        return None
    if broadcast and len(values) == 1:
        values = values * size
    if len(values) != size:
        one = "1 number or " if broadcast else ""
        raise UsageError(f"{PROG}: {option}: expected {one}{size} numbers ({what} = {size}), got {len(values)}")
    arr = np.array(values, dtype=float)
    if np.isnan(arr).any() or (not infinite_ok and not np.isfinite(arr).all()):
        kind = "numbers (inf for no bound)" if infinite_ok else "finite"
        raise UsageError(f"{PROG}: {option}: values must be {kind}, got {values}")
    return arr


def check_suffix(path: str | None, allowed: tuple[str, ...], option: str) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if p.suffix.lower() not in allowed:
        raise UsageError(f"{PROG}: {option} {path}: the file name must end in {', '.join(allowed)}")
    return p


def prepare_parent(path: Path) -> Path:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{PROG}: cannot create the folder for {path}: {exc.strerror or exc}") from None
    return path


def run_setup(args, spec_plant, runs: int = 1):
    """x0, y_ref and the bounds (file values overridden by options) for ``runs`` runs of ``--steps`` steps.

    Runs too long for the machine's memory are refused here, before any controller is built.
    """
    from ..core.simulate import check_run_size

    plant = spec_plant.plant
    check_run_size(plant, args.steps, runs=runs)
    x0 = sized(numbers(args.x0, "--x0"), "--x0", plant.n, "n", broadcast=False)
    y_ref = sized(numbers(args.y_ref, "--y-ref"), "--y-ref", plant.ny, "ny")
    bounds = dict(spec_plant.bounds)
    sizes = {"nu": plant.nu, "ny": plant.ny}
    for key, what in BOUND_OPTIONS.items():
        option = "--" + key.replace("_", "-")
        value = sized(numbers(getattr(args, key), option), option, sizes[what], what, infinite_ok=True)
        if value is not None:
            bounds[key] = value
    for low, high in (("u_min", "u_max"), ("du_min", "du_max"), ("y_min", "y_max")):
        if low in bounds and high in bounds and (bounds[low] > bounds[high]).any():
            raise UsageError(f"{PROG}: {low} is above {high} for some entry; swap them")
    return (spec_plant.x0 if x0 is None else x0), y_ref, bounds


def describe_reference(y_ref) -> str:
    return "y_ref = 0" if y_ref is None else "y_ref = [" + ", ".join(f"{v:g}" for v in y_ref) + "]"


def expectation(spec: ControllerSpec, args, bounded: bool):
    """What the comparison expects of a controller, as an ``agreement.Expectation``."""
    from ..analysis.verdicts import AGREES, DISAGREES, FORMULATION_LOSES_ACCURACY, NOT_MINIMUM_NORM, Expectation

    answered = frozenset({AGREES, NOT_MINIMUM_NORM, DISAGREES})
    if spec.kind == "mpc":
        return Expectation("differs (MPC)", answered, reason="MPC trades output error for input energy")
    if spec.kind == "qp" and not bounded and args.formulation == "min-norm":
        return Expectation("= law", frozenset({AGREES}), reason="the exact minimum-norm QP is the law")
    if spec.kind == "qp" and not bounded and args.formulation == "normal-equations":
        return Expectation(
            "= law, or formulation loses accuracy",
            frozenset({AGREES, FORMULATION_LOSES_ACCURACY}),
            rejected_ok=True,
            reason="M'M u = M'r is the law in exact arithmetic, but its error bound grows with cond(CB)^2 "
            "and some solvers refuse its dependent rows",
        )
    if spec.kind == "qp" and not bounded and args.formulation == "least-squares":
        return Expectation(
            "same cost", frozenset({AGREES, NOT_MINIMUM_NORM}), reason="a minimiser, not the minimum-norm one"
        )
    if spec.kind == "qp" and not bounded:
        return Expectation("near law", answered, reason="Tikhonov bias eps ||r|| / sigma_r^3")
    return Expectation("= law if bounds inactive", answered, reason="the law ignores the input bounds")


def finite_float(text: str) -> float:
    """An option's number; NaN and infinities are refused here, so the message names the option."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    if not re.fullmatch(r"\s*[0-9]+\s*", text) or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return int(text)
