"""The one place where shapes, dtypes and finiteness of user input are checked.

Everything public validates through these helpers, so that every bad input
gets the same kind of message (what was expected, what came, how to fix it)
and the same mistake raises the same class wherever it is made:

- text, complex numbers, objects, masked arrays (``numpy.ma``: fill them
  first), a ``bool`` bound or weight, solver options that are not a mapping
  with string keys or an option value of the wrong type, a plant that is not
  a ``Plant``: :class:`~perfect_control.errors.InvalidTypeError`;
- a wrong shape or length: :class:`~perfect_control.errors.DimensionError`;
- NaN or inf in an array of data (states, histories, references):
  :class:`~perfect_control.errors.NonFiniteError`;
- NaN in a bound, NaN or inf in a weight or another numeric setting
  (``eps``, ``soft_weight``, ``tol``):
  :class:`~perfect_control.errors.NonFiniteSettingError`, which is both a
  ``NonFiniteError`` and an ``InvalidParameterError``;
- a setting out of range (``lo > hi``, an infinity on the wrong side of a
  bound, a negative, asymmetric or indefinite weight, ``horizon = 0``):
  :class:`~perfect_control.errors.InvalidParameterError`.

The check that an argument is a :class:`~perfect_control.core.plant.Plant`,
``as_plant``, lives next to ``Plant`` in :mod:`perfect_control.core.plant`,
not here: ``core/plant.py`` validates its matrices through this module, so
this module cannot import ``Plant`` without an import circle.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np

from .errors import DimensionError, InvalidParameterError, InvalidTypeError, NonFiniteError, NonFiniteSettingError

__all__ = [
    "as_real_array",
    "as_matrix",
    "as_vector",
    "as_history",
    "as_positive_int",
    "as_nonnegative_float",
    "as_dead_times",
    "as_sample_time",
    "as_bounds",
    "as_weight",
    "as_preview",
    "as_solver_options",
    "read_only",
    "restore_read_only",
]


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def as_real_array(value: Any, name: str) -> np.ndarray:
    """Convert ``value`` to a float64 array, refusing complex, text and objects."""
    if isinstance(value, (str, bytes)):
        raise InvalidTypeError(f"{name} must be an array of real numbers, got the string {value!r}.")
    if isinstance(value, np.ma.MaskedArray):  # asarray would silently use the values under the mask
        raise InvalidTypeError(
            f"{name} must be a plain array of real numbers, got a numpy masked array: its masked entries have no "
            f"value here. Fill them first ({name}.filled(value)), or pass {name}.data if none is masked."
        )
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:  # ragged nested lists and the like
        raise InvalidTypeError(
            f"{name} must be a rectangular array of real numbers; numpy could not read it ({exc}). "
            "Check that every row has the same length."
        ) from None
    if arr.dtype.kind == "c":
        raise InvalidTypeError(f"{name} must be real, got a complex array; pass its real part if that is meant.")
    if arr.dtype.kind not in "biuf":
        raise InvalidTypeError(
            f"{name} must hold real numbers, got an array of dtype {arr.dtype}. "
            "Convert it with numpy.asarray(..., dtype=float) first."
        )
    return arr.astype(np.float64, copy=False)


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        where = ", ".join(str(int(i)) for i in bad)
        raise NonFiniteError(
            f"{name} must be finite, but entry [{where}] is {arr[tuple(bad)]}. Remove NaN/inf values before passing it."
        )


def as_matrix(value: Any, name: str, shape: tuple[int | None, int | None] = (None, None)) -> np.ndarray:
    """Return ``value`` as a finite 2-D float array of the given shape (``None`` = any).

    A read-only copy is returned, so that a validated matrix cannot change later.
    """
    arr = as_real_array(value, name)
    if arr.ndim != 2:
        raise DimensionError(
            f"{name} must be a 2-D matrix of shape {_shape_text(shape)}, got an array with {arr.ndim} "
            f"dimension(s) and shape {arr.shape}. Wrap a single row as [[...]] or use numpy.atleast_2d."
        )
    for axis, (want, got) in enumerate(zip(shape, arr.shape)):
        if want is not None and want != got:
            raise DimensionError(
                f"{name} must have shape {_shape_text(shape)}, got {arr.shape} "
                f"({'rows' if axis == 0 else 'columns'}: expected {want}, got {got})."
            )
    _check_finite(arr, name)
    out = np.array(arr, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


def as_vector(value: Any, name: str, size: int) -> np.ndarray:
    """Return ``value`` as a finite 1-D float array of length ``size``.

    Column vectors of shape (size, 1) and rows of shape (1, size) are accepted
    and flattened, since users of MATLAB write vectors that way.
    """
    arr = as_real_array(value, name)
    if arr.ndim == 2 and 1 in arr.shape and arr.size == size:
        arr = arr.reshape(size)
    if arr.shape != (size,):
        raise DimensionError(f"{name} must be a vector of length {size}, got an array of shape {arr.shape}.")
    _check_finite(arr, name)
    return arr


def as_history(value: Any, name: str, rows: int, cols: int) -> np.ndarray:
    """Return an input history of shape (rows, cols), newest first; ``None`` means zeros."""
    if value is None:
        return np.zeros((rows, cols))
    arr = as_real_array(value, name)
    if rows == 0 and (arr.shape == (0, cols) or arr.shape == (0,)):
        return np.zeros((0, cols))  # d = 1: the empty history, [] accepted too
    if arr.ndim == 1 and rows == 1 and arr.shape == (cols,):
        arr = arr.reshape(1, cols)
    if arr.shape != (rows, cols):
        raise DimensionError(
            f"{name} must have shape ({rows}, {cols}) = (delay - 1, nu), newest first "
            f"({name}[0] = u(k-1)), got shape {arr.shape}."
        )
    _check_finite(arr, name)
    return arr


def as_positive_int(value: Any, name: str, minimum: int = 1) -> int:
    """Return ``value`` as a Python int >= ``minimum``; floats such as 2.0 are refused."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidParameterError(
            f"{name} must be an integer >= {minimum}, got {value!r} of type {type(value).__name__}."
        )
    if value < minimum:
        raise InvalidParameterError(f"{name} must be an integer >= {minimum}, got {value}.")
    return int(value)


def as_nonnegative_float(value: Any, name: str, *, positive: bool = False) -> float:
    """Return ``value`` as a finite float >= 0 (> 0 when ``positive``).

    NaN and inf raise :class:`NonFiniteSettingError`, other values out of range
    :class:`InvalidParameterError`, non-numbers :class:`InvalidParameterError`.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidParameterError(f"{name} must be a real number, got {value!r} of type {type(value).__name__}.")
    v = float(value)
    if not np.isfinite(v) or v < 0 or (positive and v == 0):
        error = InvalidParameterError if np.isfinite(v) else NonFiniteSettingError
        raise error(f"{name} must be a finite number {'>' if positive else '>='} 0, got {value!r}.")
    return v


def as_dead_times(value: Any, name: str, size: int, *, integer: bool, minimum: float = 0.0) -> np.ndarray:
    """Dead times: one number for all ``size`` channels or one per channel, each finite and >= ``minimum``.

    ``integer=True`` (samples of a discrete-time model) refuses fractions such
    as 1.5 but accepts 2.0; the result is a float array of length ``size``.
    """
    if _is_bool(value) or isinstance(value, (str, bytes)):
        raise InvalidTypeError(f"{name} must be a number or a list of {size} numbers, got {value!r}.")
    arr = as_real_array(value, name)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    elif arr.ndim != 1 or arr.shape[0] != size:
        raise DimensionError(
            f"{name} must be one number or one per channel ({size}), got shape {arr.shape}."
        )
    if not np.isfinite(arr).all():
        i = _first(~np.isfinite(arr))
        raise NonFiniteError(f"{name} must be finite; entry {i} is {arr[i]}.")
    if np.any(arr < minimum):
        i = _first(arr < minimum)
        raise InvalidParameterError(f"{name}[{i}] must be >= {minimum:g}, got {arr[i]:g}.")
    if integer and np.any(arr != np.round(arr)):
        i = _first(arr != np.round(arr))
        raise InvalidParameterError(
            f"{name}[{i}] must be a whole number of samples for a discrete-time model, got {arr[i]:g}."
        )
    return arr.astype(float)


def as_sample_time(value: Any, name: str = "dt") -> Any:
    """A system's time base as python-control and scipy give it: ``None``, ``True``/``False`` or a number >= 0.

    Returns ``value`` unchanged (``0`` is continuous time, ``True`` discrete with
    an unspecified period: what they mean is for the caller to decide).

    Raises
    ------
    InvalidTypeError
        Text, a complex number or any other object.
    NonFiniteSettingError
        NaN or an infinity.
    InvalidParameterError
        A negative number.
    """
    if value is None or isinstance(value, (bool, np.bool_)):
        return value
    if not isinstance(value, numbers.Real):
        raise InvalidTypeError(
            f"{name} must be a sample time (a number >= 0, 0 for continuous time), True or None, got {value!r} "
            f"of type {type(value).__name__}."
        )
    if not np.isfinite(float(value)):
        raise NonFiniteSettingError(f"{name} must be a finite sample time >= 0, got {value!r}.")
    if value < 0:
        raise InvalidParameterError(f"{name} must be a sample time >= 0 (0 for continuous time), got {value!r}.")
    return value


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _is_bool(value: Any) -> bool:
    """``True``/``False`` or an array of them: a flag, never a bound or a weight."""
    if isinstance(value, (bool, np.bool_)):
        return True
    try:
        return np.asarray(value).dtype == np.bool_
    except (ValueError, TypeError):  # ragged lists and the like: as_real_array names the problem
        return False


def _bound(value: Any, name: str, size: int, side: int, per: tuple[str, str] | None) -> np.ndarray:
    """One side of a bounds pair; ``side`` is -1 for a lower, +1 for an upper bound."""
    absent, wrong = ("-inf", "+inf") if side < 0 else ("+inf", "-inf")
    if value is None:
        return np.full(size, side * np.inf)
    if _is_bool(value):
        raise InvalidTypeError(f"{name} must be a number or a vector of length {size}, got {value!r}.")
    arr = as_real_array(value, name)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    elif arr.ndim == 2 and 1 in arr.shape and arr.size == size:
        arr = arr.reshape(size)  # a column or a row vector
    if arr.shape != (size,):
        unit = f"; pass one entry per {per[0]} (length {per[1]} = {size})" if per else ""
        raise DimensionError(
            f"{name} must be a scalar or a vector of length {size}, got an array of shape {np.shape(value)}{unit}."
        )
    if np.isnan(arr).any():
        raise NonFiniteSettingError(
            f"{name} holds NaN at index {_first(np.isnan(arr))}; use {absent} (or None) for an absent side."
        )
    if (arr == -side * np.inf).any():
        raise InvalidParameterError(
            f"{name}[{_first(arr == -side * np.inf)}] = {wrong} leaves no feasible input: no value can satisfy it. "
            f"An absent bound is {absent} (or None)."
        )
    return np.array(arr, dtype=np.float64)


def as_bounds(
    lo: Any, hi: Any, names: tuple[str, str], size: int, *, per: tuple[str, str] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Validate a pair of bounds ``lo <= v <= hi`` on a vector of length ``size``.

    Each side is ``None`` (absent), a scalar (every entry) or a vector of
    length ``size`` (a column or row vector too); ``-inf`` in ``lo`` and
    ``+inf`` in ``hi`` mark an absent side of one entry. ``names`` are the
    names of the two arguments, used in messages; ``per`` (e.g.
    ``("input", "nu")``) says in messages what the entries are.

    Returns read-only float arrays ``(lo, hi)``.

    Raises
    ------
    InvalidTypeError
        A ``bool``, text or other non-numbers.
    DimensionError
        A vector of the wrong length.
    NonFiniteSettingError
        NaN anywhere.
    InvalidParameterError
        ``+inf`` in ``lo`` or ``-inf`` in ``hi`` (no value satisfies it), or ``lo > hi`` anywhere.
    """
    name_lo, name_hi = names
    lo_arr = _bound(lo, name_lo, size, -1, per)
    hi_arr = _bound(hi, name_hi, size, +1, per)
    if (lo_arr > hi_arr).any():
        i = _first(lo_arr > hi_arr)
        raise InvalidParameterError(
            f"{name_lo} must not exceed {name_hi}, but {name_lo}[{i}] = {lo_arr[i]} > {name_hi}[{i}] = {hi_arr[i]}. "
            "Swap them or widen the bound."
        )
    lo_arr.setflags(write=False)
    hi_arr.setflags(write=False)
    return lo_arr, hi_arr


def as_weight(value: Any, name: str, size: int, default: float) -> np.ndarray:
    """A symmetric positive semidefinite weight matrix (size, size), read-only.

    ``value`` is ``None`` (``default * I``), a scalar ``w`` (``w I``), a
    vector (the diagonal) or a matrix; it is symmetrised after the check that
    it is symmetric to rounding.

    Raises
    ------
    InvalidTypeError
        A ``bool``, text or other non-numbers.
    DimensionError
        A diagonal of the wrong length or a matrix of the wrong shape.
    NonFiniteSettingError
        NaN or inf anywhere.
    InvalidParameterError
        A negative scalar or diagonal entry, an asymmetric or an indefinite matrix.
    """
    if value is None:
        W = default * np.eye(size)
    else:
        if _is_bool(value):
            raise InvalidTypeError(f"{name} must be a number, a vector or a matrix of numbers, got {value!r}.")
        arr = as_real_array(value, name)
        if not np.isfinite(arr).all():
            bad = arr[~np.isfinite(arr)].flat[0]
            raise NonFiniteSettingError(f"{name} must be finite, but it holds {bad}. A weight is a finite number >= 0.")
        if arr.ndim == 0:
            if arr < 0:
                raise InvalidParameterError(f"{name} must be a finite number >= 0, got {value!r}.")
            W = float(arr) * np.eye(size)
        elif arr.ndim == 1:
            if arr.shape != (size,):
                raise DimensionError(
                    f"{name} given as a diagonal must have length {size}, got shape {arr.shape}. "
                    f"Pass a scalar, a vector of length {size} or a ({size}, {size}) matrix."
                )
            if (arr < 0).any():
                raise InvalidParameterError(f"{name} as a diagonal must hold finite numbers >= 0, got {arr}.")
            W = np.diag(arr)
        else:
            W = np.array(as_matrix(arr, name, (size, size)))
    asym = np.abs(W - W.T).max() if W.size else 0.0
    scale = max(1.0, np.abs(W).max() if W.size else 0.0)
    if asym > 1e-12 * scale:
        raise InvalidParameterError(
            f"{name} must be symmetric, but max |{name} - {name}^T| = {asym:.3g}. Pass ({name} + {name}.T) / 2."
        )
    W = 0.5 * (W + W.T)
    lam = np.linalg.eigvalsh(W).min() if W.size else 0.0
    if lam < -1e-12 * scale:
        raise InvalidParameterError(
            f"{name} must be positive semidefinite, but its smallest eigenvalue is {lam:.3g}. "
            "A weight that rewards error or input makes the cost unbounded."
        )
    W.setflags(write=False)
    return W


def as_preview(value: Any, name: str, rows: int, cols: int) -> np.ndarray:
    """A reference preview of shape (rows, cols): row i is the reference i steps ahead.

    ``None`` means zeros; a vector of length ``cols`` (or a (cols, 1) column)
    is held over all rows; a (T, cols) preview gives its first ``rows`` rows,
    a shorter one holds its last row. The result may be a read-only view of
    ``value``.

    Raises
    ------
    DimensionError
        Any other shape.
    NonFiniteError
        NaN or inf in the rows used.
    """
    if value is None:
        return np.zeros((rows, cols))
    arr = as_real_array(value, name)
    if arr.ndim == 2 and arr.shape == (cols, 1) and cols != 1:
        arr = arr.reshape(cols)
    if arr.ndim == 1:
        if arr.shape != (cols,):
            raise DimensionError(
                f"{name} must be a vector of length ny = {cols} ({name}(k+d), held over the horizon) or a "
                f"preview of shape (T, {cols}) with row i = {name}(k+d+i); got shape {arr.shape}."
            )
        out = np.broadcast_to(arr, (rows, cols))
    elif arr.ndim == 2 and arr.shape[1] == cols and arr.shape[0] >= 1:
        T = arr.shape[0]
        out = arr[:rows] if T >= rows else np.vstack([arr, np.broadcast_to(arr[-1], (rows - T, cols))])
    else:
        raise DimensionError(
            f"{name} must be a vector of length {cols} or a preview of shape (T, {cols}) with row i = "
            f"{name}(k+d+i) (rows beyond N are ignored, a shorter preview holds its last row); "
            f"got shape {arr.shape}."
        )
    if not np.isfinite(out).all():
        raise NonFiniteError(f"{name} must be finite; it holds NaN or inf.")
    return out


def as_solver_options(options: Any, name: str = "solver_options") -> dict[str, Any]:
    """Solver options as a new ``dict``: ``None`` (no options) or a mapping with string keys.

    Raises
    ------
    InvalidTypeError
        Anything else (a list of pairs, a string, a mapping with other keys), naming the argument.
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise InvalidTypeError(
            f"{name} must be None or a mapping {{option name: value}} such as {{'max_iter': 1000}}, "
            f"got {type(options).__name__}."
        )
    bad = [key for key in options if not isinstance(key, str)]
    if bad:
        raise InvalidTypeError(f"{name} must have option names (str) as keys, got the key {bad[0]!r}.")
    return dict(options)


def read_only(value: Any) -> np.ndarray:
    """A C-contiguous float64 copy of ``value`` that cannot be written to (the data of a built object)."""
    out = np.array(value, dtype=np.float64, order="C")
    out.setflags(write=False)
    return out


def restore_read_only(obj: Any, state: dict) -> None:
    """``__setstate__`` of an object whose arrays are read-only: set ``state`` and lock its arrays again.

    A pickled or deep-copied array comes back writeable; a plant whose ``A`` could then be changed in
    place would no longer match the products cached from it (``CB``, the gains).
    """
    for value in state.values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
        elif isinstance(value, tuple):
            for item in value:
                if isinstance(item, np.ndarray):
                    item.setflags(write=False)
    obj.__dict__.update(state)
