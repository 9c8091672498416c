"""Running a study: in-process, on local processes, or on Dask; resumable, with progress.

:func:`run_study` expands the study, leaves out the cells already in the results
folder, cuts the rest into batches of neighbouring cells (cells of one plant
together, so a worker's cache serves them) and hands the batches to one engine:

``workers=1`` (default), no ``scheduler``
    in this process, batch after batch;
``workers=N`` (N > 1)
    :class:`concurrent.futures.ProcessPoolExecutor` with N worker processes
    (started by ``spawn``). A worker that dies (killed, out of memory) breaks the
    pool: the batches it had not finished are handed to a new pool, up to
    ``max_restarts`` times;
``scheduler="local"`` or an address ``"tcp://host:8786"``
    Dask (``dask.distributed``): a :class:`~distributed.LocalCluster` of
    ``workers`` processes (one thread each), or the cluster at that address.
    Dask reschedules the batches of a lost worker itself.

Controllers are built inside the workers (:mod:`.cell`); only the cells'
definitions (small mappings) travel. Each finished batch is written as one part
file by this process (:func:`~.store.write_part`, atomic) as soon as it is back,
so an interrupted run loses only the batches in flight, and a rerun with the same
folder does only what is missing.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from ...errors import InvalidParameterError
from .cell import run_batch
from .spec import Cell, Study, canonical_json
from .store import atomic_write_bytes, default_format, done_cells, write_part

__all__ = ["run_study", "StudyRun", "StudyInterrupted", "batches", "ENGINES"]

ENGINES = ("serial", "processes", "dask")


@dataclass
class StudyRun:
    """What a run did: counts, times and the engine; :meth:`lines` prints it."""

    study: str
    out: str
    engine: str
    workers: int
    total: int
    skipped: int = 0
    ran: int = 0
    failed: int = 0
    lost_batches: int = 0
    parts: int = 0
    batch_size: int = 0
    elapsed: float = 0.0
    cell_time: float = 0.0
    build_time: float = 0.0
    cache_hits: int = 0
    errors: list[str] = field(default_factory=list)

    @property
    def cells_per_second(self) -> float:
        return self.ran / self.elapsed if self.elapsed > 0 else math.nan

    @property
    def overhead_per_cell(self) -> float:
        """Wall time of the workers not spent inside cells, per cell: ``(workers * elapsed - sum cell_time) / ran``.

        It holds the engine's costs (start-up, scheduling, moving rows, writing parts) and idle workers.
        """
        return (self.workers * self.elapsed - self.cell_time) / self.ran if self.ran else math.nan

    @property
    def complete(self) -> bool:
        return self.skipped + self.ran == self.total

    def lines(self) -> list[str]:
        per = self.cell_time / self.ran if self.ran else math.nan
        out = [
            f"study {self.study!r}: {self.total} cells; {self.skipped} already done, {self.ran} run now "
            f"({self.failed} raised), {self.total - self.skipped - self.ran} missing",
            f"engine {self.engine} with {self.workers} worker(s), batches of {self.batch_size}: "
            f"{self.elapsed:.1f} s, {self.cells_per_second:.1f} cells/s",
            f"per cell: {per * 1e3:.2f} ms inside the cell (controller {self.build_time / max(self.ran, 1) * 1e3:.2f} "
            f"ms, cache hits {self.cache_hits}/{self.ran}), engine overhead {self.overhead_per_cell * 1e3:.2f} ms",
            f"results: {self.out} ({self.parts} part file(s) written now)",
        ]
        if self.lost_batches:
            out.append(f"{self.lost_batches} batch(es) lost with their worker; run again to do them")
        if not self.complete:
            out.append("not complete: run the same command again to resume")
        return out


class StudyInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run_study`; the finished batches are on disk. ``run`` is the :class:`StudyRun`."""

    def __init__(self, run: StudyRun) -> None:
        super().__init__("study interrupted; the finished batches are saved, run again to resume")
        self.run = run


def batches(cells: list[Cell], size: int) -> Iterator[list[Cell]]:
    """Consecutive cells, about ``size`` per batch, cut only between plants.

    The cells of one plant stay together (a worker builds that plant's controllers once);
    a plant with more than ``size`` cells is cut into pieces of ``size``.
    """
    batch: list[Cell] = []
    for i, cell in enumerate(cells):
        batch.append(cell)
        last = i + 1 == len(cells) or cells[i + 1].plant_key != cell.plant_key
        if len(batch) >= size and (last or len(batch) >= 2 * size):
            yield batch
            batch = []
    if batch:
        yield batch


def _engine_of(workers: int, scheduler: str | None) -> str:
    if scheduler is not None:
        return "dask"
    return "serial" if workers == 1 else "processes"


def _progress(total: int, enabled: bool | None, label: str):
    if enabled is None:
        enabled = bool(getattr(sys.stderr, "isatty", lambda: False)())
    try:
        from tqdm.auto import tqdm
    except ImportError:  # the study extra brings tqdm; without it, no bar
        return None
    return tqdm(total=total, unit="cell", desc=label, file=sys.stderr, disable=not enabled, smoothing=0.05,
                dynamic_ncols=True)


def _write_definition(out: Path, study: Study, cells: list[Cell]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    if study.text:
        atomic_write_bytes(out / "study.toml", study.text.encode("utf-8"))
    index = {"name": study.name, "cells": len(cells), "ids": [c.id for c in cells]}
    atomic_write_bytes(out / "study.json", canonical_json(index).encode("utf-8"))


def run_study(
    study: Study,
    out: str | Path,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    batch_size: int | None = None,
    progress: bool | None = None,
    retry_failed: bool = False,
    fmt: str | None = None,
    max_restarts: int = 3,
    limit: int | None = None,
) -> StudyRun:
    """Run every cell of ``study`` not yet in ``out``; returns a :class:`StudyRun`.

    Parameters
    ----------
    workers:
        1: in this process; N > 1: N local processes; with ``scheduler="local"``: a Dask LocalCluster of N workers.
    scheduler:
        ``None``, ``"local"`` (a Dask LocalCluster) or a Dask scheduler address.
    batch_size:
        Cells per task; default about a quarter of each worker's share, at most 50.
    progress:
        The bar on stderr: ``None`` (default) only when stderr is a terminal.
    retry_failed:
        Run again the cells whose row records an error (the new row replaces the old one on reading).
    fmt:
        ``"parquet"`` (default when pyarrow is installed) or ``"csv"``.
    limit:
        Run at most this many of the missing cells (the rest stays for a later run).
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidParameterError(f"workers must be an integer >= 1, got {workers!r}.")
    if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1):
        raise InvalidParameterError(f"batch_size must be an integer >= 1, got {batch_size!r}.")
    fmt = fmt or default_format()
    out = Path(out)
    cells = study.cells()
    _write_definition(out, study, cells)
    done = done_cells(out, include_errors=not retry_failed)
    todo = [c for c in cells if c.id not in done]
    if limit is not None:
        todo = todo[:limit]
    engine = _engine_of(workers, scheduler)
    size = batch_size or max(1, min(50, math.ceil(len(todo) / (4 * workers)) if todo else 1))
    run = StudyRun(study.name, str(out), engine, workers, len(cells), batch_size=size)
    run.skipped = sum(1 for c in cells if c.id in done)
    bar = _progress(len(todo), progress, study.name)
    work = list(batches(todo, size))
    start = time.perf_counter()
    runner = {"serial": _serial, "processes": _processes, "dask": _dask}[engine]
    try:
        if work:
            runner(work, run, out, fmt, bar, workers=workers, scheduler=scheduler, max_restarts=max_restarts)
    except KeyboardInterrupt:
        run.elapsed = time.perf_counter() - start
        if bar is not None:
            bar.close()
        raise StudyInterrupted(run) from None
    run.elapsed = time.perf_counter() - start
    if bar is not None:
        bar.close()
    return run


def _finished(rows: list[dict], run: StudyRun, out: Path, fmt: str, bar) -> None:
    """Write a finished batch and count it."""
    write_part(out, rows, fmt, seq=run.parts)
    run.parts += 1
    run.ran += len(rows)
    failed = [r for r in rows if r["status"] != "ok"]
    run.failed += len(failed)
    run.errors.extend(f"{r['controller']} on {r['plant']} #{r['plant_index']}: {r['error']}" for r in failed[:3])
    run.cell_time += sum(r["cell_time"] for r in rows)
    run.build_time += sum(r.get("build_time", 0.0) or 0.0 for r in rows)
    run.cache_hits += sum(bool(r.get("cache_hit")) for r in rows)
    if bar is not None:
        bar.update(len(rows))
        bar.set_postfix_str(f"failed {run.failed}", refresh=False)


def _definitions(batch: Iterable[Cell]) -> list[dict]:
    return [c.definition for c in batch]


def _serial(work, run, out, fmt, bar, **_) -> None:
    for batch in work:
        _finished(run_batch(_definitions(batch)), run, out, fmt, bar)


def _processes(work, run, out, fmt, bar, *, workers: int, max_restarts: int, **_) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    pending = list(work)
    restarts = 0
    while pending:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        futures = {pool.submit(run_batch, _definitions(b)): i for i, b in enumerate(pending)}
        left = set(range(len(pending)))
        broken = False
        try:
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    rows = fut.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                _finished(rows, run, out, fmt, bar)
                left.discard(i)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=not broken, cancel_futures=True)
        pending = [pending[i] for i in sorted(left)]
        if pending:
            restarts += 1
            if restarts > max_restarts:
                run.lost_batches += len(pending)
                return
            print(f"a worker process died; {len(pending)} batch(es) go to a new pool "
                  f"(restart {restarts} of {max_restarts})", file=sys.stderr)


def _dask(work, run, out, fmt, bar, *, workers: int, scheduler: str, **_) -> None:
    import logging

    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR)
        client = Client(cluster)
    else:
        client = Client(scheduler)
        run.workers = max(1, len(client.scheduler_info().get("workers", {})))
    try:
        token = f"{os.getpid()}-{time.time_ns()}"
        futures = [client.submit(run_batch, _definitions(b), key=f"study-batch-{token}-{i}", pure=False)
                   for i, b in enumerate(work)]
        for fut in as_completed(futures):
            try:
                rows = fut.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: the batch stays for a rerun
                run.lost_batches += 1
                run.errors.append(f"batch lost: {type(exc).__name__}: {exc}")
                continue
            _finished(rows, run, out, fmt, bar)
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
