"""The N-step output predictor of a delayed plant, built in CasADi.

Over a horizon of N steps the outputs that the inputs ``u(k), ..., u(k+N-1)``
can still influence are ``y(k+d), ..., y(k+d+N-1)``. Stacked time-major,

.. math::

    Y = \\Phi \\, x(k) + H \\, \\mathrm{vec}(u_{past}) + \\Gamma \\, U,

with ``U = [u(k); ...; u(k+N-1)]`` and ``vec(u_past) = [u(k-1); ...; u(k-d+1)]``
(newest first, the package's convention). Block row i of ``Phi`` is
``C A^{d+i}``; block (i, j) of ``Gamma`` is ``C A^{i-j} B`` for ``j <= i``
and zero otherwise; block (i, p-1) of ``H`` is ``C A^{i+p} B``. For N = 1 the
first block row is eq. (21): ``Phi = C A^d``, ``H = [C A B, ..., C A^{d-1} B]``,
``Gamma = C B``.

The model is a CasADi ``Function`` obtained by rolling the plant forward
symbolically; the numeric matrices are its Jacobians (exact, the model being
linear), so every QP in the package is built from this one model.
"""

from __future__ import annotations

from functools import cached_property

import casadi as ca
import numpy as np

from .._validation import as_positive_int, as_real_array
from ..core._budget import prediction_bytes, require_memory
from ..core.plant import Plant, as_plant
from ..errors import DimensionError, NonFiniteError

__all__ = ["PredictionModel"]


class PredictionModel:
    """CasADi prediction model ``(x, u_past, U) -> Y`` of a plant over ``horizon`` steps.

    Attributes
    ----------
    plant, horizon:
        The plant and N.
    function:
        The ``casadi.Function`` named ``"predict"`` with inputs ``x`` (n),
        ``u_past`` ((d-1) nu, newest first), ``u_future`` (N nu, time-major)
        and output ``y`` (N ny, time-major: ``y(k+d)`` first).
    Phi, H, Gamma:
        The condensed matrices, ``Y = Phi x + H vec(u_past) + Gamma U``
        (read-only numpy arrays taken from the CasADi Jacobians).
    """

    def __init__(self, plant: Plant, horizon: int = 1) -> None:
        self.plant = as_plant(plant)
        self.horizon = as_positive_int(horizon, "horizon")
        p, N = self.plant, self.horizon
        require_memory(
            prediction_bytes(p.n, p.nu, p.ny, p.delay, N),
            f"horizon N = {N} (a prediction of N ny = {N * p.ny} outputs over N nu = {N * p.nu} inputs)",
            "Use a shorter horizon.",
        )
        self.function = self._build_function()

    def _build_function(self) -> ca.Function:
        p, N = self.plant, self.horizon
        n, nu, d = p.n, p.nu, p.delay
        A, B, C = ca.DM(p.A), ca.DM(p.B), ca.DM(p.C)
        # MX (matrix-valued nodes): one node per matrix product, so the graph has O(d + N)
        # nodes and its Jacobians cost O(d + N) sparse sweeps; an SX graph has a node per
        # scalar operation, O((d + N) n (n + nu)) of them, and is much slower to differentiate
        # for plants of realistic size.
        x = ca.MX.sym("x", n)
        u_past = ca.MX.sym("u_past", (d - 1) * nu)
        u_future = ca.MX.sym("u_future", N * nu)
        # Inputs in time order: u(k-d+1), ..., u(k-1), u(k), ..., u(k+N-1).
        past = [u_past[(p_ - 1) * nu : p_ * nu] for p_ in range(d - 1, 0, -1)]
        future = [u_future[i * nu : (i + 1) * nu] for i in range(N)]
        inputs = past + future
        xk = x
        outputs = []
        for j in range(d + N - 1):  # x(k+j+1) = A x(k+j) + B u(k+j-d+1)
            xk = ca.mtimes(A, xk) + ca.mtimes(B, inputs[j])
            if j + 1 >= d:
                outputs.append(ca.mtimes(C, xk))
        y = ca.vertcat(*outputs)
        return ca.Function("predict", [x, u_past, u_future], [y], ["x", "u_past", "u_future"], ["y"])

    @cached_property
    def _jacobians(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = self.function
        x, up, U = f.mx_in()
        (y,) = f.call([x, up, U])
        jac = ca.Function("predict_jacobians", [x, up, U], [ca.jacobian(y, x), ca.jacobian(y, up), ca.jacobian(y, U)])
        zeros = [np.zeros(s.numel()) for s in (x, up, U)]
        mats = []
        for m, cols in zip(jac(*zeros), (x.numel(), up.numel(), U.numel())):
            a = np.array(ca.DM(m).full(), dtype=np.float64).reshape(y.numel(), cols)
            a.setflags(write=False)
            mats.append(a)
        return tuple(mats)

    @property
    def Phi(self) -> np.ndarray:
        """``dY/dx``, shape (N ny, n)."""
        return self._jacobians[0]

    @property
    def H(self) -> np.ndarray:
        """``dY/dvec(u_past)``, shape (N ny, (d-1) nu)."""
        return self._jacobians[1]

    @property
    def Gamma(self) -> np.ndarray:
        """``dY/dU``, shape (N ny, N nu), block lower triangular."""
        return self._jacobians[2]

    def free_response(self, x, u_past=None) -> np.ndarray:
        """``Phi x + H vec(u_past)``: the stacked outputs if ``U = 0``, shape (N ny,)."""
        x = self.plant.check_state(x)
        u_past = self.plant.check_history(u_past)
        return self.Phi @ x + self.H @ u_past.reshape(-1)

    def predict(self, x, u_past=None, u_future=None) -> np.ndarray:
        """Evaluate the CasADi function: ``y(k+d), ..., y(k+d+N-1)`` as a (N, ny) array.

        ``u_future`` has shape (N, nu), time-major; ``None`` means zeros.
        """
        p, N = self.plant, self.horizon
        x = p.check_state(x)
        u_past = p.check_history(u_past)
        if u_future is None:
            U = np.zeros((N, p.nu))
        else:
            U = as_real_array(u_future, "u_future")
            if U.shape != (N, p.nu):
                raise DimensionError(f"u_future must have shape (horizon, nu) = ({N}, {p.nu}), got {U.shape}.")
            if not np.isfinite(U).all():
                raise NonFiniteError("u_future must be finite; it holds NaN or inf.")
        y = self.function(x, u_past.reshape(-1), U.reshape(-1))
        return np.array(y.full()).reshape(N, p.ny)

    def __repr__(self) -> str:
        return f"PredictionModel({self.plant!r}, horizon={self.horizon})"
