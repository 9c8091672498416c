"""The exception family of perfect-control.

Every error the package raises on purpose is a :class:`PerfectControlError`.
Members that describe bad input also subclass the matching builtin, so code
that already catches ``ValueError`` or ``TypeError`` keeps working::

    PerfectControlError
    ├── DimensionError      (also ValueError)  a matrix or vector of the wrong shape
    ├── NonFiniteError      (also ValueError)  NaN or inf where a number is needed
    │   └── NonFiniteSettingError (also InvalidParameterError) NaN in a bound or weight
    ├── InvalidParameterError (also ValueError) a setting outside its allowed range
    ├── InvalidTypeError    (also TypeError)   an object of the wrong kind
    ├── RankConditionError  (also ValueError)  an inverse that the rank of CB forbids
    ├── ZeroPlacementError  (also ValueError)  control zeros no inverse of CB reaches
    └── SolverError         (also RuntimeError) a solver failed or was inaccurate
        └── InfeasibleError                     the constraints admit no solution

Messages say what was expected, what came instead, and how to fix it.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "PerfectControlError",
    "DimensionError",
    "NonFiniteError",
    "NonFiniteSettingError",
    "InvalidParameterError",
    "InvalidTypeError",
    "RankConditionError",
    "ZeroPlacementError",
    "SolverError",
    "InfeasibleError",
]


class PerfectControlError(Exception):
    """Base class of every error raised on purpose by perfect-control."""


class DimensionError(PerfectControlError, ValueError):
    """A matrix or vector does not have the shape the plant requires."""


class NonFiniteError(PerfectControlError, ValueError):
    """An array holds NaN or inf where finite numbers are required."""


class InvalidParameterError(PerfectControlError, ValueError):
    """A scalar setting (delay, tolerance, horizon, bound, ...) is out of range."""


class NonFiniteSettingError(NonFiniteError, InvalidParameterError):
    """A setting (an input, rate or output bound, a cost weight) holds NaN, or a weight an infinity.

    It is both kinds of mistake at once: non-finite input where a number is
    needed, and a setting outside its allowed range. So it is caught as
    either :class:`NonFiniteError` or :class:`InvalidParameterError`, and
    every controller raises this one class for it.
    """


class InvalidTypeError(PerfectControlError, TypeError):
    """An argument is of a kind that cannot be used (complex, string, object, ...)."""


class RankConditionError(PerfectControlError, ValueError):
    """The requested inverse does not exist for the rank of the matrix at hand."""


class SolverError(PerfectControlError, RuntimeError):
    """A numerical solver failed, or returned an answer that is not accurate enough.

    Attributes
    ----------
    record:
        The solver's own record of the failed solve (status, iterations,
        residuals, time), when one exists; ``None`` otherwise.
    """

    def __init__(self, message: str, record: Any = None) -> None:
        super().__init__(message)
        self.record = record

    @property
    def status(self) -> str | None:
        """The solver's status string, if a record was attached."""
        return getattr(self.record, "status", None)


class InfeasibleError(SolverError):
    """The constraints of an optimisation problem admit no solution."""


class ZeroPlacementError(PerfectControlError, ValueError):
    """The control zeros asked for cannot be reached by any inverse of ``C B`` (the message says why)."""
