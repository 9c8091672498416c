"""The per-step data of an MPC, ``theta = [x; vec(u_past); vec(Y_ref); u(k-1)]``, on its exact-shape fast path.

Shapes were fixed when the controller was built, so a step whose arguments
are plain float arrays of exactly the expected shapes needs no more than a
type/shape look at each (as :mod:`perfect_control.core._step_inputs` does for
the one-step controllers): ``theta`` is stacked by one concatenation and its
finiteness read from ``theta . theta`` (NaN and inf propagate through it).
Anything else (lists, other shapes, integers, a ``u_prev``, NaN) returns
``None`` and goes through the plant's full checks, which raise the package's
errors.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.plant import Plant
from ..errors import InvalidParameterError

__all__ = ["FastTheta", "previous_input"]

_ndarray = np.ndarray
_isfinite = math.isfinite
_concatenate = np.concatenate


class FastTheta:
    """Stacks ``theta`` for :meth:`~perfect_control.mpc.controller.MPC.plan` when the arguments have exact shapes.

    Accepted without further checks: ``x`` a float array of shape (n,);
    ``u_past`` ``None`` or an empty (0, nu) array for ``d = 1``, a float array (d-1, nu) otherwise;
    ``y_ref`` ``None``, a float vector (ny,) (held over the horizon) or a float
    preview (N, ny); finite entries (``theta . theta`` finite).
    """

    __slots__ = ("n", "nu", "ny", "d", "N", "_r0", "_zero_ref", "_ref_slice", "slices")

    def __init__(self, plant: Plant, horizon: int, zero_ref: np.ndarray, slices: tuple) -> None:
        self.n, self.nu, self.ny, self.d, self.N = plant.n, plant.nu, plant.ny, plant.delay, horizon
        self._r0 = np.zeros(horizon * plant.ny)
        self._zero_ref = zero_ref
        #: The slices of ``x``, ``vec(u_past)``, ``vec(Y_ref)`` and ``u(k-1)`` in ``theta`` (the QP's own).
        self.slices = slices
        self._ref_slice = slices[2]

    @property
    def zero_preview(self) -> np.ndarray:
        """The (N, ny) zero preview :meth:`parts` returns for ``y_ref = None`` (this very array)."""
        return self._zero_ref

    def parts(self, x, u_past, y_ref, u_last: np.ndarray):
        """``(x, vec(u_past), vec(Y_ref), u(k-1), preview)`` of exact-shape arguments, or ``None`` when an
        argument needs the full checks; ``preview`` is the (N, ny) reference, ``None`` when it is a view of
        ``theta`` still to be stacked (finiteness is not tested here)."""
        if not (type(x) is _ndarray and x.shape == (self.n,) and x.dtype.kind == "f"):
            return None
        if self.d > 1:
            if not (type(u_past) is _ndarray and u_past.shape == (self.d - 1, self.nu) and u_past.dtype.kind == "f"):
                return None
            prev = u_past[0]
            history = u_past.reshape(-1)
        elif u_past is None or (type(u_past) is _ndarray and u_past.shape == (0, self.nu)):
            prev, history = u_last, self._r0[:0]
        else:
            return None
        if y_ref is None:
            return x, history, self._r0, prev, self._zero_ref
        if type(y_ref) is _ndarray and y_ref.dtype.kind == "f" and y_ref.shape == (self.N, self.ny):
            return x, history, y_ref.reshape(-1), prev, None
        if type(y_ref) is _ndarray and y_ref.dtype.kind == "f" and y_ref.shape == (self.ny,):
            return x, history, np.tile(y_ref, self.N), prev, None
        return None

    def __call__(self, x, u_past, y_ref, u_last: np.ndarray):
        """``(theta, y_ref preview, u(k-1))``, or ``None`` when an argument needs the full checks."""
        parts = self.parts(x, u_past, y_ref, u_last)
        if parts is None:
            return None
        x, history, ref, prev, r = parts
        theta = _concatenate((x, history, ref, prev))
        if not _isfinite(theta.dot(theta)):  # NaN/inf (or entries beyond 1e154): the full checks name it
            return None
        return theta, (self.preview(theta) if r is None else r), theta[theta.size - self.nu :]

    def preview(self, theta: np.ndarray) -> np.ndarray:
        """The (N, ny) reference preview of ``theta``, a view (``theta`` is the step's own array)."""
        return theta[self._ref_slice].reshape(self.N, self.ny)


def previous_input(plant: Plant, u_past: np.ndarray, u_prev, u_last: np.ndarray) -> np.ndarray:
    """``u(k-1)`` of a step: ``u_past[0]`` for ``d > 1`` (no ``u_prev`` then), else ``u_prev`` or the last input."""
    if plant.delay > 1:
        if u_prev is not None:
            raise InvalidParameterError(
                f"u_prev is only for delay 1; with delay {plant.delay} the last issued input "
                "u(k-1) is u_past[0]. Drop u_prev or put it in u_past[0]."
            )
        return u_past[0]
    if u_prev is None:
        return u_last
    return plant.check_input(u_prev, "u_prev")
