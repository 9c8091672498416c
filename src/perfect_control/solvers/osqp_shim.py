"""The per-step calls into OSQP: its compiled solver object when the installed osqp is laid out as expected.

The Python class ``osqp.OSQP`` of osqp 1.x wraps a compiled solver object,
``OSQP._solver``. Its ``update`` and ``solve`` add per-call work that a loop
of many small solves does not need (constant look-ups, a derivative cache, a
namespace copy of the ``info``); the compiled object's ``update_data_vec``,
``solve``, ``info`` and ``solution`` give the same numbers without it. That
layout is private to osqp, so this module is the one place that relies on
it: the installed version is checked once, at import
(:data:`VERSION_SUPPORTED`), the object's layout when a solver is set up,
and otherwise the public ``OSQP.update`` / ``OSQP.solve`` are used. Both
paths give the same answers.

:func:`osqp_calls` returns one of two objects with the same three calls:
``update(q=..., l=..., u=...) -> exit code`` (``None`` keeps a vector;
``l``, ``u`` already clipped at ``OSQP_INFTY``, as ``OSQP.update`` would clip
them; ``0`` when OSQP took the vectors, non-zero when it refused them and kept
the previous ones), ``solve()`` and ``result() -> (x, y, info)``. On the compiled path
``update`` and ``solve`` are the compiled object's own functions, so a step
pays no Python call around them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp

__all__ = ["SUPPORTED_MAJOR", "VERSION_SUPPORTED", "CompiledCalls", "PublicCalls", "osqp_calls", "setting_kinds"]

#: The major version of osqp whose ``OSQP`` wraps the compiled solver as ``_solver``.
SUPPORTED_MAJOR = 1

#: What the adapter calls on the compiled solver object.
_COMPILED_API = ("update_data_vec", "solve", "info", "solution")


def _major(version: str) -> int | None:
    """The major version number of a version string (``"1.1.3"`` -> 1), ``None`` if it has none."""
    head = str(version).split(".", 1)[0]
    return int(head) if head.isdigit() else None


#: Whether the installed osqp is one whose compiled solver object the adapter may call directly.
VERSION_SUPPORTED: bool = _major(getattr(osqp, "__version__", "")) == SUPPORTED_MAJOR


class CompiledCalls:
    """``update``, ``solve`` and ``result`` on the compiled solver object inside an ``osqp.OSQP``.

    ``update`` is the object's ``update_data_vec`` (which returns OSQP's exit code), ``solve`` its ``solve``.
    """

    __slots__ = ("_solver", "update", "solve")
    direct = True

    def __init__(self, compiled: Any) -> None:
        self._solver = compiled
        self.update = compiled.update_data_vec
        self.solve = compiled.solve

    def result(self) -> tuple[np.ndarray, np.ndarray, Any]:
        solution = self._solver.solution
        return solution.x, solution.y, self._solver.info  # x, y: fresh copies on every access


class PublicCalls:
    """``update``, ``solve`` and ``result`` through the public ``OSQP.update`` and ``OSQP.solve``."""

    __slots__ = ("_osqp", "_result", "_bounds")
    direct = False

    @property
    def last(self) -> Any:
        """The result of the last solve, ``None`` before the first."""
        return self._result

    def __init__(self, solver: osqp.OSQP) -> None:
        self._osqp = solver
        self._result: Any = None
        self._bounds: tuple[np.ndarray | None, np.ndarray | None] = (None, None)

    def update(self, *, q: np.ndarray | None, l: np.ndarray | None, u: np.ndarray | None) -> int:
        """``OSQP.update``, which drops OSQP's exit code: the vectors are validated here first (1 if refused).

        As OSQP validates them: ``q`` finite, ``l <= u`` (a side not given is
        compared with the last one given here, when there is one).
        """
        if q is not None and not np.isfinite(q).all():
            return 1
        lo = self._bounds[0] if l is None else l
        hi = self._bounds[1] if u is None else u
        if lo is not None and hi is not None and not (lo <= hi).all():  # NaN fails too
            return 1
        self._osqp.update(q=q, l=l, u=u)
        self._bounds = (lo, hi)
        return 0

    def solve(self) -> None:
        self._result = self._osqp.solve(raise_error=False)

    def result(self) -> tuple[np.ndarray, np.ndarray, Any]:
        res = self._result
        return np.array(res.x), np.array(res.y), res.info


def osqp_calls(solver: osqp.OSQP) -> CompiledCalls | PublicCalls:
    """The calls for a set-up ``solver``: its compiled object if the version and layout are the known ones."""
    compiled = getattr(solver, "_solver", None) if VERSION_SUPPORTED else None
    if compiled is not None and all(hasattr(compiled, name) for name in _COMPILED_API):
        return CompiledCalls(compiled)
    return PublicCalls(solver)


def setting_kinds() -> dict[str, str]:
    """``{setting: "int" | "float"}`` of OSQP's numeric settings, read from its settings object (``{}`` if unreadable).

    OSQP's own check of a setting's type is a pybind error that names no
    setting; the adapter checks the types first, with these. The settings
    object (``OSQP().ext.OSQPSettings``) is what ``OSQP.setup`` fills.
    """
    try:
        settings = osqp.OSQP().ext.OSQPSettings()
    except Exception:  # noqa: BLE001 - another layout: no check of types, OSQP's own error then
        return {}
    kinds = {}
    for name in dir(settings):
        if not name.startswith("_"):
            value = getattr(settings, name, None)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                kinds[name] = "float" if isinstance(value, float) else "int"
    return kinds
