"""How much memory a request needs, estimated before anything is allocated, and the limit it must fit in.

A delay of 10^9, a horizon of 10^6 or 10^12 simulation steps are valid
integers, but the arrays they imply do not fit in any machine: numpy would
raise ``MemoryError`` after minutes of work, or the machine would swap. The
entry points that size arrays from such numbers (:class:`~perfect_control.Plant`
for the delay, :class:`~perfect_control.qp.prediction.PredictionModel` and
:class:`~perfect_control.MPC` for the horizon, :func:`~perfect_control.simulate`
and :func:`~perfect_control.simulate_batch` for the steps, the console script)
estimate here what they would allocate and refuse a request over the limit
with :class:`~perfect_control.errors.InvalidParameterError`, naming both figures.

The estimates count float64 entries (8 bytes each) of the largest dense arrays
and are meant to be right within a small factor, not exact.

The limit is :data:`MEMORY_FRACTION` of the machine's physical memory (read
with ``os.sysconf``), :data:`FALLBACK_MEMORY_LIMIT` where that cannot be read;
the environment variable :data:`MEMORY_LIMIT_VARIABLE` overrides it (a number
of bytes, or with a suffix: ``512M``, ``64G``). Requests up to
:data:`MIN_MEMORY_LIMIT` are always allowed.
"""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Callable

from ..errors import InvalidParameterError

__all__ = [
    "MEMORY_FRACTION",
    "FALLBACK_MEMORY_LIMIT",
    "MIN_MEMORY_LIMIT",
    "MEMORY_LIMIT_VARIABLE",
    "MPC_WORKING_COPIES",
    "memory_limit",
    "require_memory",
    "plant_bytes",
    "augmented_bytes",
    "trajectory_bytes",
    "prediction_bytes",
    "mpc_bytes",
]

#: The share of physical memory one request may take: half leaves room for the operating system, the
#: interpreter and the caller's own data, and a request over it would swap (or be killed) rather than finish.
MEMORY_FRACTION = 0.5
#: The limit where the physical memory cannot be read (no ``os.sysconf``, e.g. Windows): 4 GiB, half of a
#: small laptop's memory.
FALLBACK_MEMORY_LIMIT = 4 * 2**30
#: Requests below this are never refused, whatever the limit (the interpreter with numpy takes about as much),
#: and cost no look-up of the limit: the checks stay free for the ordinary sizes.
MIN_MEMORY_LIMIT = 64 * 2**20
#: The environment variable that sets the limit explicitly (bytes, or a number with K, M, G or T).
MEMORY_LIMIT_VARIABLE = "PERFECT_CONTROL_MEMORY_LIMIT"
#: MPC's peak working memory per QP over the dense data it keeps: the QP's matrices are assembled from blocks
#: (stacked, converted to sparse, copied by the solver and by its answer checks). On example C, N = 30, numpy's
#: peak (tracemalloc) is up to 9.5 times the dense data per QP with output and rate bounds (two QPs: least
#: violation, then the cost) and 3.6 without; 10 covers both (``tests/test_budget.py`` checks it).
MPC_WORKING_COPIES = 10

_FLOAT = 8  # bytes of a float64
_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):  # no sysconf, or the names are unknown here
        return None


@functools.lru_cache(maxsize=1)
def _default_limit() -> tuple[int, str]:
    physical = _physical_memory()
    if physical is None:
        return FALLBACK_MEMORY_LIMIT, "the default where the machine's memory is unknown"
    return int(MEMORY_FRACTION * physical), f"{MEMORY_FRACTION:.0%} of this machine's {_size(physical)} of memory"


def memory_limit() -> tuple[int, str]:
    """``(bytes, where the figure comes from)``: the most one request may allocate.

    Raises
    ------
    InvalidParameterError
        :data:`MEMORY_LIMIT_VARIABLE` is set to something that is not a size.
    """
    text = os.environ.get(MEMORY_LIMIT_VARIABLE, "").strip()
    if text:
        match = re.fullmatch(r"([0-9]+(?:\.[0-9]*)?)\s*([KMGT]?)(?:i?B)?", text, flags=re.IGNORECASE)
        if match is None or float(match[1]) <= 0:
            raise InvalidParameterError(
                f"the environment variable {MEMORY_LIMIT_VARIABLE} must be a memory size such as 8G, 512M or "
                f"a number of bytes, got {text!r}."
            )
        return int(float(match[1]) * _UNITS[match[2].upper()]), f"set by {MEMORY_LIMIT_VARIABLE}"
    return _default_limit()


def _size(nbytes: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if nbytes < 1024 or unit == "PiB":
            return f"{nbytes:.0f} {unit}" if unit == "B" else f"{nbytes:.3g} {unit}"
        nbytes /= 1024
    raise AssertionError("unreachable")  # pragma: no cover


def require_memory(nbytes: int, what: str | Callable[[], str], fix: str) -> None:
    """Refuse a request whose estimate ``nbytes`` exceeds :func:`memory_limit`.

    ``what`` names the request and its size, as the start of the message
    (``"delay d = 1000000000 (...)"``), or is a function that returns it (for
    callers that would rather not format a message they do not need);
    ``fix`` says what to do instead.

    Raises
    ------
    InvalidParameterError
        The estimate is over the limit; the message names both figures.
    """
    if nbytes <= MIN_MEMORY_LIMIT:
        return
    limit, source = memory_limit()
    if nbytes > max(limit, MIN_MEMORY_LIMIT):
        what = what() if callable(what) else what
        raise InvalidParameterError(
            f"{what} needs about {_size(nbytes)} of memory, more than the limit of {_size(limit)} ({source}). "
            f"{fix} To allow more, set the environment variable {MEMORY_LIMIT_VARIABLE} (e.g. {MEMORY_LIMIT_VARIABLE}"
            "=64G)."
        )


def plant_bytes(n: int, nu: int, ny: int, delay: int) -> int:
    """What any controller of the plant builds from the delay: the free-response matrices of eq. (21)
    (the powers ``A^0 .. A^d``, ``Phi`` and ``H``) and the law's gain on the augmented state of dimension
    ``n + (d-1) nu``."""
    nz = n + (delay - 1) * nu
    return _FLOAT * ((delay + 1) * n * n + ny * (delay - 1) * nu + (nu + 2) * (nz + ny))


def augmented_bytes(n: int, nu: int, delay: int) -> int:
    """The augmented realisation and its closed loop: three dense square matrices of dimension ``n + (d-1) nu``."""
    nz = n + (delay - 1) * nu
    return _FLOAT * 3 * nz * nz


def trajectory_bytes(n: int, nu: int, ny: int, steps: int, delay: int = 1, batch: int = 1) -> int:
    """A closed-loop run of ``steps`` steps: states, inputs, outputs and references (and the table written)."""
    return _FLOAT * (batch * (steps + 1) * (n + 2 * nu + ny) + batch * (delay - 1) * nu + (steps + 1) * ny)


def prediction_bytes(n: int, nu: int, ny: int, delay: int, horizon: int) -> int:
    """The prediction model's dense Jacobians ``Phi``, ``H``, ``Gamma``: ``N ny`` rows, ``n + (d-1) nu + N nu``
    columns (twice: CasADi's and numpy's copy)."""
    return _FLOAT * 2 * horizon * ny * (n + (delay - 1) * nu + horizon * nu)


def mpc_bytes(n: int, nu: int, ny: int, delay: int, horizon: int, qps: int = 1) -> int:
    """MPC's ``qps`` QPs over a horizon N: ``N (n + 2 nu + 2 ny)`` variables and constraint rows (dynamics,
    inputs, rates, outputs, slacks), each with a dense row of the step's data (``n + (d-1) nu + N ny + nu``
    entries), the dense condensed Hessian ``(N nu)^2``, times :data:`MPC_WORKING_COPIES`."""
    theta = n + (delay - 1) * nu + horizon * ny + nu
    rows = horizon * (n + 2 * nu + 2 * ny)
    return _FLOAT * MPC_WORKING_COPIES * qps * ((horizon * nu) ** 2 + rows * theta)
