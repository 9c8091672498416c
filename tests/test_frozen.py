"""``_frozen.fast_init``: the cheap ``__init__`` keeps everything a frozen dataclass promises."""

from __future__ import annotations

import dataclasses
import math

import pytest

from perfect_control._frozen import fast_init
from perfect_control.solvers.contract import SolveRecord


def _record(**changes) -> SolveRecord:
    fields = dict(
        solver="osqp",
        status="solved",
        success=True,
        iterations=3,
        objective=1.5,
        primal_residual=0.0,
        dual_residual=1e-12,
        solve_time=1e-5,
    )
    return SolveRecord(**{**fields, **changes})


def test_a_fast_record_is_the_dataclass_it_was():
    r = _record()
    assert r.raw is None and math.isnan(r.error_estimate) and r.rejection == ""  # the defaults
    assert r == _record() and r != _record(iterations=4)
    assert dataclasses.replace(r, status="x").status == "x" and r.status == "solved"
    assert [f.name for f in dataclasses.fields(r)][:3] == ["solver", "status", "success"]
    assert dataclasses.asdict(r)["objective"] == 1.5
    assert repr(r).startswith("SolveRecord(solver='osqp', status='solved'")
    positional = SolveRecord("osqp", "solved", True, 3, 1.5, 0.0, 1e-12, 1e-5)
    assert positional == r
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.status = "changed"  # type: ignore[misc]
    with pytest.raises(TypeError):
        SolveRecord("osqp")  # type: ignore[call-arg]  # missing fields, as with the generated __init__
    with pytest.raises(TypeError):
        _record(nonsense=1)


def test_fields_it_cannot_fill_are_refused():
    @dataclasses.dataclass(frozen=True, init=False)
    class WithFactory:
        items: list = dataclasses.field(default_factory=list)

    with pytest.raises(TypeError, match="needs the generated __init__"):
        fast_init(WithFactory)
