"""The subcommands of the console script, one function each: ``run(args) -> exit code``.

Each ``cmd_*`` function takes the parsed :class:`argparse.Namespace` of its
subcommand (see :mod:`perfect_control.cli.parser`) and returns the exit code;
bad input raises :class:`~perfect_control.cli.inputs.UsageError` or one of the
package's errors, which :func:`perfect_control.cli.main.main` turns into one
line on stderr.

Heavy modules (matplotlib, CasADi, the solvers) are imported inside the
commands that need them, so ``examples`` and ``--help`` start quickly.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from ..errors import PerfectControlError, SolverError
from ..plotting import FIGURE_FORMATS
from ..tables import format_table
from .inputs import (
    PROG,
    ControllerSpec,
    NotAvailable,
    UsageError,
    bounds_for,
    check_suffix,
    describe_reference,
    expectation,
    make_controller,
    prepare_parent,
    refuse_given_bounds,
    run_setup,
)

__all__ = [
    "EXIT_OK",
    "EXIT_FOUND",
    "EXIT_BAD_INPUT",
    "Progress",
    "cmd_examples",
    "cmd_solvers",
    "cmd_diagnose",
    "cmd_simulate",
    "cmd_compare",
    "cmd_reproduce_paper",
]

#: Exit codes: success, a disagreement or solver failure found, bad input.
EXIT_OK, EXIT_FOUND, EXIT_BAD_INPUT = 0, 1, 2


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
    """Wraps a controller: counts its steps (for messages and the progress bar), forwards the rest.

    With ``library_errors``, an exception from outside the package (a solver
    library's own) becomes a :class:`~perfect_control.errors.SolverError`
    naming the controller, so ``simulate`` reports it as a solver failure at
    its step in one line. ``compare`` leaves it off: the comparison files
    every exception of a controller itself, with or without a progress bar.
    """

    def __init__(
        self, controller: Any, progress: Progress | None = None, label: str = "", library_errors: bool = False
    ) -> None:
        self._inner = self.__wrapped__ = controller  # __wrapped__: messages name the controller, not this class
        self._progress = progress
        self._label = label or type(controller).__name__
        self._library_errors = library_errors
        self.calls = 0

    def control(self, x, u_past, y_ref):
        try:
            u = self._inner.control(x, u_past, y_ref)
        except Exception as exc:
            if isinstance(exc, PerfectControlError) or not self._library_errors:
                raise
            raise SolverError(
                f"{type(exc).__name__} raised inside {self._label} (not by perfect-control): {exc}",
                getattr(exc, "record", None),
            ) from exc
        self.calls += 1
        if self._progress is not None:
            self._progress.update()
        return u

    def __getattr__(self, name: str):  # solver records, names, ... for the agreement report
        return getattr(self._inner, name)


# --------------------------------------------------------------------------- helpers
def _headless() -> None:
    """The commands only write figure files: use matplotlib's Agg backend, never a GUI."""
    import matplotlib

    matplotlib.use("Agg")


def _load(args):
    from ..io.plant_files import load_plant

    return load_plant(args.plant)


# --------------------------------------------------------------------------- commands
def cmd_examples(args) -> int:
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


def cmd_solvers(args) -> int:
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


def cmd_diagnose(args) -> int:
    import json

    import numpy as np

    from ..core.law import PerfectControl, control_zeros

    spec = _load(args)
    plant = spec.plant
    diag = plant.diagnose(tol=args.tol)
    law = PerfectControl(plant, tol=args.tol)
    # the augmented loop's poles are the n control zeros and (d-1) nu exact zeros (core/_closed_loop.py): an
    # eigenvalue solver on the (n + (d-1) nu)-square matrix costs ~10 s at d = 300 and spreads the zeros of its
    # shift register to |p| ~ eps^(1/size) (0.89 there)
    poles = np.concatenate(
        [control_zeros(plant, law.inverse, tol=args.tol), np.zeros((plant.delay - 1) * plant.nu, dtype=complex)]
    )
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
            "output_deadbeat": diag.output_deadbeat,
            "state_deadbeat": diag.state_deadbeat,
            "nilpotent": diag.nilpotent,
            "spectral_radius": diag.spectral_radius,
            "stable": diag.stable,
            "stability": diag.stability,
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
    if steps:
        print(
            f"closed-loop poles: all {len(poles)} are 0 (a nilpotent loop: the computed values, "
            f"|p| <= {np.abs(poles).max():.1e}, are rounding of zero poles; an eigenvalue solver "
            "returns an m-fold zero pole perturbed by about eps^(1/m))"
        )
        return EXIT_OK
    print(diag.stability)
    print("closed-loop poles, largest first:")
    for line in _format_poles(poles):
        print(f"  {line}")
    return EXIT_OK


def cmd_simulate(args) -> int:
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
    counted = _Counted(controller, progress, spec.text, library_errors=True)
    failure = None
    try:
        traj = simulate(plant, counted, x0, args.steps, y_ref=y_ref)
    except SolverError as exc:
        failure = exc
    finally:  # the bar's line ends before any message, Ctrl-C's included
        progress.close()
    if failure is not None:
        print(f"{PROG}: solver failure at step {counted.calls} of {spec.text}: {failure}", file=sys.stderr)
        return EXIT_FOUND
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
    if callable(getattr(controller, "settings", None)):  # MPC: horizon, weights, bounds, formulation, solver
        from ..analysis.closed_loop import settings_text

        meta["settings"] = controller.settings()
        print(f"settings of {spec.text}: {settings_text(meta['settings'])}")
    if out is not None:
        print(f"wrote {write_trajectory(traj, prepare_parent(out), metadata=meta)}")
    if plot is not None:
        _headless()
        from ..plotting import plot_trajectory, save_figure

        title = f"{plant.name}: {spec.text}, d = {d}, {describe_reference(y_ref)}"
        print(f"wrote {save_figure(plot_trajectory(traj, title=title), prepare_parent(plot))}")
    return EXIT_OK


def cmd_compare(args) -> int:
    from ..analysis.agreement import Refused, compare_runs

    specs: list[ControllerSpec] = args.controllers
    if all(spec.kind == "law" for spec in specs):
        raise UsageError(f"{PROG}: compare needs a controller besides the law (the reference), e.g. law,qp:osqp")
    out_paths = [check_suffix(p, (".csv", ".md", ".json"), "--out") for p in args.out or []]
    plot = check_suffix(args.plot, FIGURE_FORMATS, "--plot")
    plot_agreement = check_suffix(args.plot_agreement, FIGURE_FORMATS, "--plot-agreement")
    spec_plant = _load(args)
    plant = spec_plant.plant
    x0, y_ref, all_bounds = run_setup(args, spec_plant, runs=len(specs) + 1)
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
    wrapped = controllers
    if progress.enabled:
        wrapped = {name: _Counted(c, progress, name) for name, c in controllers.items()}
    weights = {k: getattr(args, k) for k in ("R", "R_delta") if getattr(args, k, None) is not None}
    try:
        report = compare_runs(
            plant,
            wrapped,
            x0,
            args.steps,
            y_ref=y_ref,
            mode=args.mode,
            reference="law" if has_law else None,
            bounds=all_bounds,
            cost_weights=weights,
        )
    finally:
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
        if path.suffix.lower() == ".csv" and report.closed_loop:
            print(f"wrote {report.closed_loop_to_csv(path.with_name(path.stem + '-closed-loop.csv'))}")
    if plot is not None:
        _compare_figure(plant, specs, all_bounds, x0, y_ref, args, plot)
    if plot_agreement is not None:
        _headless()
        from ..plotting import controller_style, save_figure
        from ..plotting import plot_agreement as draw

        rows = list(report)
        order = [s.text for s in specs]  # the order of the runs figure: the law leads when not named
        order = order if any(s.kind == "law" for s in specs) else ["law", *order]
        fig = draw(
            [r.controller for r in rows],
            [r.max_du if r.answered else float("nan") for r in rows],
            [r.max_dy if r.answered else float("nan") for r in rows],
            tolerance=report.tolerance.u_threshold(max((r.max_u_law for r in rows if r.answered), default=0.0)),
            title=f"{plant.name}: agreement with the law over {args.steps} steps",
            colours=[controller_style(order.index(r.controller))[0] for r in rows],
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

    from ..io.atomic import atomic_write

    suffix = path.suffix.lower()
    if suffix == ".csv":
        report.to_csv(path)
        return
    if suffix == ".md":
        text = report.to_markdown()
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
            "cost_weights": report.cost_weights,
            "closed_loop": [asdict(m) for m in report.closed_loop],
        }
        text = json.dumps(doc, indent=2, default=float) + "\n"
    with atomic_write(path) as fh:
        fh.write(text)


def _compare_figure(plant, specs: list[ControllerSpec], all_bounds, x0, y_ref, args, path: Path) -> None:
    """Run fresh copies of the controllers in closed loop and draw them, one panel per channel, with the bounds
    given (failures left out, with a note).

    Fresh objects, because controllers such as MPC remember their last input.
    """
    _headless()
    from ..core.simulate import simulate
    from ..plotting import plot_channels, save_figure

    law = ControllerSpec("law", "law")
    runs = {}
    for spec in specs if any(s.kind == "law" for s in specs) else [law, *specs]:
        try:
            controller = make_controller(spec, plant, bounds_for(spec, all_bounds)[0], args)
            runs[spec.text] = simulate(plant, controller, x0, args.steps, y_ref=y_ref)
        except SolverError as exc:
            print(f"note: {spec.text} is not in the figure: {exc}", file=sys.stderr)
    title = f"{plant.name}: {', '.join(runs)}; {describe_reference(y_ref)}"
    fig = plot_channels(runs, title=title, bounds=all_bounds)
    print(f"wrote {save_figure(fig, prepare_parent(path))}")


def cmd_reproduce_paper(args) -> int:
    from ..analysis.paper import format_summary, run_paper_examples, write_paper_outputs

    runs = run_paper_examples(steps=args.steps, level=args.level)
    for r in runs:
        print(f"example {r.name}: {r.case}; theorem conditions {'hold' if r.theorem_conditions else 'fail'}")
    print()
    print(format_summary(runs))
    progress = Progress(2 * len(runs), "figures", enabled=True if args.progress else None)
    _headless()
    try:
        written = write_paper_outputs(runs, args.out, level=args.level, progress=progress.update)
    finally:  # the bar's line ends before any message, Ctrl-C's included
        progress.close()
    print(f"\nwrote {len(written)} files to {args.out}")
    bad = [r.name for r in runs if r.theorem_conditions and r.zero_ref_max_output > 1e-12]
    if bad:
        print(f"unexpected: examples {', '.join(bad)} are not deadbeat", file=sys.stderr)
        return EXIT_FOUND
    return EXIT_OK
