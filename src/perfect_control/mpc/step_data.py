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

__all__ = ["FastTheta"]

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

    __slots__ = ("n", "nu", "ny", "d", "N", "_r0", "_zero_ref", "_ref_slice")

    def __init__(self, plant: Plant, horizon: int, zero_ref: np.ndarray, ref_slice: slice) -> None:
        self.n, self.nu, self.ny, self.d, self.N = plant.n, plant.nu, plant.ny, plant.delay, horizon
        self._r0 = np.zeros(horizon * plant.ny)
        self._zero_ref = zero_ref
        self._ref_slice = ref_slice

    def __call__(self, x, u_past, y_ref, u_last: np.ndarray):
        """``(theta, y_ref preview, u(k-1))``, or ``None`` when an argument needs the full checks."""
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
            ref, r = self._r0, self._zero_ref
        elif type(y_ref) is _ndarray and y_ref.dtype.kind == "f" and y_ref.shape == (self.N, self.ny):
            ref, r = y_ref.reshape(-1), None
        elif type(y_ref) is _ndarray and y_ref.dtype.kind == "f" and y_ref.shape == (self.ny,):
            ref, r = np.tile(y_ref, self.N), None
        else:
            return None
        theta = _concatenate((x, history, ref, prev))
        if not _isfinite(theta.dot(theta)):  # NaN/inf (or entries beyond 1e154): the full checks name it
            return None
        if r is None:  # a view of theta, which is this step's own array
            r = theta[self._ref_slice].reshape(self.N, self.ny)
        return theta, r, theta[theta.size - self.nu :]
