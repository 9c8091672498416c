"""Sizes that cannot fit in memory are refused up front, with the figure and the limit, never a MemoryError.

Every request here would allocate terabytes (or hang for minutes) if it were
let through; each must be refused at once, by the entry point that sizes the
arrays, as an :class:`InvalidParameterError` naming the size, the estimate and
the limit.
"""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest

from perfect_control import MPC, PerfectControl, Plant, PredictionModel, paper_example, simulate, simulate_batch
from perfect_control.cli.main import main
from perfect_control.core import _budget
from perfect_control.errors import InvalidParameterError

PLANT, X0 = paper_example("C")  # n = 2, nu = 4, ny = 3, d = 3
LIMIT_WORDS = ["more than the limit", _budget.MEMORY_LIMIT_VARIABLE]
#: A refusal is an estimate and a comparison: well under a second even on a loaded machine.
QUICK = 5.0


def _refused(call, *words):
    start = time.monotonic()
    with pytest.raises(InvalidParameterError) as info:
        call()
    assert time.monotonic() - start < QUICK
    message = str(info.value)
    for word in (*words, *LIMIT_WORDS):
        assert word in message, message
    assert "\n" not in message
    return message


@pytest.mark.parametrize("delay", [10**9, 10**12])
def test_a_delay_too_large_for_memory_is_refused_by_the_plant(delay):
    message = _refused(lambda: Plant(np.eye(2), np.eye(2), np.eye(2), delay), f"delay d = {delay}", "n + (d-1) nu")
    assert message.startswith("delay")  # plant files name the field from the first word


def test_the_augmented_realisation_is_refused_where_the_plant_is_not():
    plant = Plant(PLANT.A, PLANT.B, PLANT.C, 20_000)  # the law and simulation need O(d) memory: fine
    PerfectControl(plant)
    _refused(plant.augmented, "augmented realisation", "79998")
    _refused(PerfectControl(plant).closed_loop_poles, "augmented realisation")


@pytest.mark.parametrize("horizon", [10**6, 99_999_999])
def test_a_horizon_too_large_is_refused_by_mpc_and_the_prediction_model(horizon):
    _refused(lambda: MPC(PLANT, horizon, R=1e-3), f"horizon N = {horizon}", "(N nu)^2")
    _refused(lambda: PredictionModel(PLANT, horizon), f"horizon N = {horizon}")


def test_too_many_steps_are_refused_by_simulate_and_simulate_batch():
    law = PerfectControl(PLANT)
    _refused(lambda: simulate(PLANT, law, X0, 10**12), "steps = 1000000000000")
    _refused(lambda: simulate_batch(PLANT, law, [X0], 10**12), "steps = 1000000000000")
    _refused(lambda: simulate_batch(PLANT, law, np.zeros((10**6, 2)), 10**6), "1000000 initial states")


def test_the_limit_is_a_share_of_the_machine_and_can_be_set(monkeypatch):
    monkeypatch.delenv(_budget.MEMORY_LIMIT_VARIABLE, raising=False)
    limit, source = _budget.memory_limit()
    physical = _budget._physical_memory()
    if physical is not None:
        assert limit == int(_budget.MEMORY_FRACTION * physical) and "of this machine's" in source
    monkeypatch.setenv(_budget.MEMORY_LIMIT_VARIABLE, "100M")
    assert _budget.memory_limit() == (100 * 2**20, f"set by {_budget.MEMORY_LIMIT_VARIABLE}")
    law = PerfectControl(PLANT)
    # 2 * 10**6 steps of 2 + 8 + 3 floats: about 200 MiB, over 100 MiB (refused before anything is allocated)
    message = _refused(lambda: simulate(PLANT, law, X0, 2 * 10**6), "steps = 2000000", "100 MiB")
    assert "set by" in message
    monkeypatch.setenv(_budget.MEMORY_LIMIT_VARIABLE, "1K")
    simulate(PLANT, law, X0, 10**3)  # about 100 KiB: over 1 KiB but under the floor, never refused
    monkeypatch.setenv(_budget.MEMORY_LIMIT_VARIABLE, "64G")
    assert _budget.memory_limit()[0] == 64 * 2**30
    monkeypatch.setenv(_budget.MEMORY_LIMIT_VARIABLE, "lots")
    with pytest.raises(InvalidParameterError, match=f"{_budget.MEMORY_LIMIT_VARIABLE} must be a memory size"):
        simulate(PLANT, law, X0, 2 * 10**6)


def test_without_sysconf_the_limit_is_the_fallback(monkeypatch):
    monkeypatch.delenv(_budget.MEMORY_LIMIT_VARIABLE, raising=False)
    monkeypatch.setattr(_budget.os, "sysconf", lambda name: (_ for _ in ()).throw(ValueError(name)))
    _budget._default_limit.cache_clear()
    try:
        expected = (_budget.FALLBACK_MEMORY_LIMIT, "the default where the machine's memory is unknown")
        assert _budget.memory_limit() == expected
    finally:
        _budget._default_limit.cache_clear()


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
@pytest.mark.parametrize("bounds", [{}, {"y_max": 1.0, "du_max": 0.1}], ids=["unbounded", "output and rate bounds"])
def test_the_mpc_estimate_covers_what_mpc_allocates(formulation, bounds):
    """The estimate is an upper bound of numpy's peak while MPC is built, and not a wild one."""
    N = 30
    tracemalloc.start()
    try:
        MPC(PLANT, N, R=1e-3, formulation=formulation, **bounds)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    estimate = _budget.mpc_bytes(PLANT.n, PLANT.nu, PLANT.ny, PLANT.delay, N, 2 if bounds else 1)
    assert peak <= estimate <= 5 * peak


@pytest.mark.parametrize(
    "argv,words",
    [
        (["simulate", "paper-c", "--steps", str(10**12)], "steps = 1000000000000"),
        (["simulate", "paper-c", "--controller", "mpc:99999999"], "horizon N = 99999999"),
        (["compare", "paper-c", "--controllers", "law,mpc:1000000"], "horizon N = 1000000"),
        (["compare", "paper-c", "--steps", str(10**11)], "3 runs"),
        (["reproduce-paper", "--steps", str(10**12)], "steps = 1000000000000"),
    ],
)
def test_the_command_line_refuses_sizes_in_one_line(argv, words, capsys, tmp_path):
    start = time.monotonic()
    assert main([*argv, *(["--out", str(tmp_path / "o")] if argv[0] == "reproduce-paper" else [])]) == 2
    assert time.monotonic() - start < QUICK
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err and "more than the limit" in err and "Traceback" not in err


def test_diagnose_of_a_plant_file_with_a_huge_delay_is_one_line(tmp_path, capsys):
    path = tmp_path / "big.toml"
    path.write_text("delay = 1000000000\nA = [[0.5]]\nB = [[1.0]]\nC = [[1.0]]\n")
    start = time.monotonic()
    assert main(["diagnose", str(path)]) == 2
    assert time.monotonic() - start < QUICK
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "field 'delay'" in err and "more than the limit" in err
