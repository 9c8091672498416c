"""The per-step input vector ``p = [x(k); vec(u_past); y_ref(k+d)]``, validated cheaply.

Every controller's ``control(x, u_past, y_ref)`` starts by stacking its
arguments into ``p``. Shapes were fixed when the plant was built, so a step
needs no more than a type/shape look at each argument: plain real numpy
arrays of the right shape are copied straight into views of one buffer, and
anything else (lists, column vectors, wrong shapes, complex, text) goes
through the plant's validators, which raise the package's errors.
Finiteness is checked once, on the whole buffer, through its squared norm
``p . p`` (NaN and inf propagate through it; finite entries beyond 1e154,
which overflow it, only cost a second look). This keeps the law within a few microseconds of
a bare matrix-vector product.
"""

from __future__ import annotations

import math

import numpy as np

from .plant import Plant

__all__ = ["StepInputBuffer", "is_exact_finite"]

_ndarray = np.ndarray
_isfinite = math.isfinite


def is_exact_finite(value, shape: tuple[int]) -> bool:
    """Whether ``value`` is a plain float vector of exactly ``shape`` (a 1-tuple) with finite entries.

    The cheap check of a vector: finiteness is read from the squared norm
    ``v . v`` (NaN and inf propagate through it). ``False`` does not mean the
    value is bad, only that it needs the full check of
    :mod:`perfect_control._validation`: another type or shape, or finite
    entries beyond 1e154, which overflow the norm.
    """
    return type(value) is _ndarray and value.shape == shape and value.dtype.kind == "f" and _isfinite(value.dot(value))


class StepInputBuffer:
    """One reusable buffer ``p = [x; vec(u_past); y_ref]`` of length ``n + (d-1) nu + ny``.

    ``vec(u_past) = [u(k-1); ...; u(k-d+1)]`` (newest first); ``y_ref=None``
    means zero. :meth:`fill` returns the buffer itself: use (or copy) it
    before the next call.

    Copies and pickles are rebuilt from the plant (:meth:`__reduce__`): the
    step views ``_x``, ``_u``, ``_r`` must be views of the copy's own
    ``array``, which a member-by-member copy would break (the copy's
    :meth:`fill` would write into orphaned arrays while ``array`` stays put).
    The contents are scratch, overwritten by every :meth:`fill`, and not carried.
    """

    __slots__ = ("plant", "array", "_x", "_u", "_r")

    def __init__(self, plant: Plant) -> None:
        n, nu, ny, d = plant.n, plant.nu, plant.ny, plant.delay
        nz = n + (d - 1) * nu
        self.plant = plant
        self.array = np.zeros(nz + ny)
        self._x = self.array[:n]
        self._u = self.array[n:nz].reshape(d - 1, nu)  # a view: rows are u(k-1), ..., u(k-d+1)
        self._r = self.array[nz:]

    def __reduce__(self):
        return StepInputBuffer, (self.plant,)

    def fill(self, x, u_past=None, y_ref=None) -> np.ndarray:
        """Validate and stack the step's inputs; raises the plant's errors on bad input."""
        bx, bu, br = self._x, self._u, self._r
        if type(x) is _ndarray and x.shape == bx.shape and x.dtype.kind in "fiu":
            bx[...] = x
        else:
            bx[...] = self.plant.check_state(x)
        if bu.size:
            if type(u_past) is _ndarray and u_past.shape == bu.shape and u_past.dtype.kind in "fiu":
                bu[...] = u_past
            else:
                bu[...] = self.plant.check_history(u_past)
        elif u_past is not None and not (
            type(u_past) is _ndarray and u_past.shape == bu.shape and u_past.dtype.kind in "fiu"
        ):  # d = 1: an empty history of the right shape is all there is to check
            self.plant.check_history(u_past)
        if y_ref is None:
            br.fill(0.0)
        elif type(y_ref) is _ndarray and y_ref.shape == br.shape and y_ref.dtype.kind in "fiu":
            br[...] = y_ref
        else:
            br[...] = self.plant.check_output(y_ref)
        array = self.array
        if not _isfinite(array.dot(array)):  # NaN/inf (or |entries| > 1e154 overflowing): name it
            self.plant.check_state(bx)
            self.plant.check_history(bu)
            self.plant.check_output(br)
        return array
