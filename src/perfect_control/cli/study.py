"""``perfect-control study run | summarize | plot``: comparison studies from a TOML file.

The commands of the study group (see :mod:`perfect_control.analysis.studies`);
:func:`add_study_options` gives the ``study`` sub-parser its three subcommands and
:func:`cmd_study` runs the chosen one. Exit codes as elsewhere: 0 success, 1 a
cell raised, the study is incomplete or a check failed, 2 bad input, 130 Ctrl-C
(the finished batches are kept: the same command resumes).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from ..io.atomic import atomic_write
from .commands import EXIT_FOUND, EXIT_OK
from .inputs import PROG, UsageError, positive_int

__all__ = ["add_study_options", "cmd_study", "EXIT_INTERRUPTED"]

#: Exit code after Ctrl-C (128 + SIGINT), as shells report it.
EXIT_INTERRUPTED = 130


def _needs_study_extra() -> None:
    missing = []
    for module in ("pandas", "tqdm"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module)
    if missing:
        raise UsageError(f"{PROG} study: needs {', '.join(missing)}; install them with "
                         "`pip install \"perfect-control[study]\"`")


def _results_folder(text: str) -> Path:
    path = Path(text)
    if not (path / "parts").is_dir():
        raise UsageError(f"{PROG} study: {text}: not a results folder (no parts/ in it); "
                         f"run `{PROG} study run STUDY.toml --out {text}` first")
    return path


def _run(args: argparse.Namespace) -> int:
    from ..analysis.studies import StudyInterrupted, load_study, run_study

    _needs_study_extra()
    if args.scheduler is not None and args.scheduler != "local":
        if args.workers is not None:
            raise UsageError(f"{PROG} study run: --workers sets the size of a local pool or of --scheduler local; "
                             "with a scheduler address the cluster's own workers run the study")
        if not re.match(r"^[a-z+]+://\S+$|^\S+:\d+$", args.scheduler):
            raise UsageError(f"{PROG} study run: --scheduler {args.scheduler!r}: expected 'local' or an address "
                             "such as tcp://host:8786")
    workers = args.workers or (2 if args.scheduler == "local" else 1)
    study = load_study(args.study)
    try:
        run = run_study(study, args.out, workers=workers, scheduler=args.scheduler, batch_size=args.batch_size,
                        progress=True if args.progress else None, retry_failed=args.retry_failed, fmt=args.format,
                        limit=args.limit)
    except StudyInterrupted as exc:
        print("\n".join(exc.run.lines()), file=sys.stderr)
        print(f"{PROG} study run: interrupted; the finished batches are saved, run the same command to resume",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    print("\n".join(run.lines()))
    for line in run.errors[:5]:
        print(f"  raised: {line}")
    return EXIT_OK if run.complete and run.failed == 0 and not run.lost_batches else EXIT_FOUND


def _study_header(folder: Path) -> tuple[dict, int | None]:
    """The tolerances of the study as run (its copied TOML) and its number of cells."""
    import json

    from ..analysis.studies import load_study

    tolerances, expected = {}, None
    if (folder / "study.toml").is_file():
        tolerances = load_study(folder / "study.toml").tolerances
    if (folder / "study.json").is_file():
        expected = int(json.loads((folder / "study.json").read_text(encoding="utf-8"))["cells"])
    return tolerances, expected


def _summarize(args: argparse.Namespace) -> int:
    from ..analysis.studies import read_results
    from ..analysis.studies.summary import summarize

    _needs_study_extra()
    folder = _results_folder(args.results)
    tolerances, expected = _study_header(folder)
    frame = read_results(folder)
    summary = summarize(frame, tolerances, expected)
    print(summary.text(), end="")
    if args.out:
        out = Path(args.out)
        if out.suffix.lower() not in (".md", ".txt"):
            raise UsageError(f"{PROG} study summarize: --out {args.out}: the file name must end in .md or .txt")
        with atomic_write(out) as fh:
            fh.write(summary.text(markdown=out.suffix.lower() == ".md"))
    return EXIT_OK if summary.passed else EXIT_FOUND


def _plot(args: argparse.Namespace) -> int:
    from ..analysis.studies import read_results
    from ..analysis.studies.plots import plot_study

    _needs_study_extra()
    folder = _results_folder(args.results)
    frame = read_results(folder)
    if not len(frame):
        raise UsageError(f"{PROG} study plot: {args.results}: no finished cells yet")
    for path in plot_study(frame, args.out or folder / "figures", prefix=args.prefix):
        print(path)
    return EXIT_OK


def cmd_study(args: argparse.Namespace) -> int:
    """Run the chosen study subcommand."""
    return {"run": _run, "summarize": _summarize, "plot": _plot}[args.study_command](args)


def add_study_options(p: argparse.ArgumentParser) -> None:
    """The ``run``, ``summarize`` and ``plot`` subcommands of ``study``."""
    sub = p.add_subparsers(dest="study_command", metavar="SUBCOMMAND", required=True, parser_class=type(p))
    run = sub.add_parser("run", help="run a study (resumes: cells already in --out are skipped)",
                         description="Run every cell of STUDY.toml not yet in --out, on one engine; one part file "
                         "per finished batch in OUT/parts/. Ctrl-C keeps the finished batches.")
    run.add_argument("study", metavar="STUDY.toml", help="the study definition (see comparisons/studies/)")
    run.add_argument("--out", required=True, help="the results folder")
    run.add_argument("--workers", type=positive_int, default=None,
                     help="local worker processes (default 1: in this process); with --scheduler local the "
                     "number of Dask workers (default 2)")
    run.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="run on Dask: 'local' (a LocalCluster) or a scheduler address tcp://host:8786")
    run.add_argument("--batch-size", type=positive_int, default=None, help="cells per task (default: automatic)")
    run.add_argument("--format", choices=("parquet", "csv"), default=None, help="part files (default parquet)")
    run.add_argument("--retry-failed", action="store_true", help="run again the cells that raised")
    run.add_argument("--limit", type=positive_int, default=None, help="run at most this many missing cells")
    run.add_argument("--progress", action="store_true", help="show the bar even when stderr is not a terminal")
    summ = sub.add_parser("summarize", help="tables per controller and solver, pass/fail against the tolerances",
                          description="Tables of a results folder per controller, per mismatch and per horizon; "
                          "checks against the study's [tolerances] (exit code 1 when one fails).")
    summ.add_argument("results", metavar="RESULTS", help="a results folder written by study run")
    summ.add_argument("--out", default=None, help="also write the summary to a .md or .txt file")
    plot = sub.add_parser("plot", help="distribution figures: agreement, spectral radius, cost vs N, unstable share",
                          description="Four PNG figures of a results folder.")
    plot.add_argument("results", metavar="RESULTS", help="a results folder written by study run")
    plot.add_argument("--out", default=None, help="folder for the figures (default RESULTS/figures)")
    plot.add_argument("--prefix", default="", help="prefix of the figure file names")
    for q in (run, summ, plot):
        q.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")

