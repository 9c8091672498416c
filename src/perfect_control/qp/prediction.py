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
symbolically. The numeric matrices come from the same CasADi model without
differentiating the whole horizon: the Jacobians of its one-step function
``(x, u) -> (A x + B u, C x)`` are evaluated numerically once (exact, the
model being linear) and stacked with blocked numpy products, ``C A^j`` by
repeated right multiplication and the Markov parameters ``C A^j B``, then
laid out by index arithmetic (:func:`condensed_blocks`). That costs
``O((d + N) ny n^2)`` flops instead of the ``O(N)`` sparse sweeps of a
symbolic Jacobian of the rolled-out graph (3.5 s at n = 50, nu = ny = 10,
N = 100). :meth:`PredictionModel.predict` evaluates the rolled-out CasADi
function itself, an independent route to the same outputs, and the tests
check the matrices against it and against a brute-force rollout of the plant.
"""

from __future__ import annotations

from functools import cached_property

import casadi as ca
import numpy as np

from .._validation import as_positive_int, as_real_array
from ..core._budget import prediction_bytes, require_memory
from ..core.plant import Plant, as_plant
from ..errors import DimensionError, NonFiniteError

__all__ = ["PredictionModel", "condensed_blocks"]


class PredictionModel:
    """CasADi prediction model ``(x, u_past, U) -> Y`` of a plant over ``horizon`` steps.

    Attributes
    ----------
    plant, horizon:
        The plant and N.
    Phi, H, Gamma:
        The condensed matrices, ``Y = Phi x + H vec(u_past) + Gamma U``
        (read-only numpy arrays, :func:`condensed_blocks` of the one-step
        Jacobians of the CasADi model).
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

    @cached_property
    def function(self) -> ca.Function:
        """The rolled-out CasADi ``Function`` named ``"predict"`` (built on first use).

        Inputs ``x`` (n), ``u_past`` ((d-1) nu, newest first), ``u_future``
        (N nu, time-major); output ``y`` (N ny, time-major: ``y(k+d)`` first).
        """
        return self._build_function()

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
    def step_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(A, B, C)``: the Jacobians of the CasADi one-step function ``(x, u) -> (A x + B u, C x)``,
        evaluated once (numerically; exact, the step being linear)."""
        p = self.plant
        x, u = ca.MX.sym("x", p.n), ca.MX.sym("u", p.nu)
        x_next = ca.mtimes(ca.DM(p.A), x) + ca.mtimes(ca.DM(p.B), u)
        y = ca.mtimes(ca.DM(p.C), x)
        jac = ca.Function("step_jacobians", [x, u], [ca.jacobian(x_next, x), ca.jacobian(x_next, u), ca.jacobian(y, x)])
        shapes = ((p.n, p.n), (p.n, p.nu), (p.ny, p.n))
        return tuple(
            np.array(ca.DM(m).full(), dtype=np.float64).reshape(shape)
            for m, shape in zip(jac(np.zeros(p.n), np.zeros(p.nu)), shapes)
        )

    @cached_property
    def _jacobians(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        A, B, C = self.step_matrices
        mats = condensed_blocks(A, B, C, self.plant.delay, self.horizon)
        for a in mats:
            a.setflags(write=False)
        return mats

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


def condensed_blocks(A: np.ndarray, B: np.ndarray, C: np.ndarray, delay: int, horizon: int):
    """``(Phi, H, Gamma)`` of ``Y = Phi x + H vec(u_past) + Gamma U`` from the step matrices, by blocked products.

    With ``M_j = C A^j`` (``ny x n``, ``j = 0 .. d + N - 1``, by repeated
    right multiplication) and the Markov parameters ``G_j = M_j B``: block row ``i`` of ``Phi`` is ``M_{d+i}``,
    block ``(i, p-1)`` of ``H`` is ``G_{i+p}``, block ``(i, j)`` of ``Gamma``
    is ``G_{i-j}`` for ``j <= i`` and zero above the diagonal (block
    Toeplitz, laid out by an index array). ``O((d + N) ny n^2)`` flops.
    """
    n, nu, ny = A.shape[0], B.shape[1], C.shape[0]
    d, N = delay, horizon
    M = np.empty((d + N, ny, n))  # M[j] = C A^j
    M[0] = C
    for j in range(1, d + N):
        M[j] = M[j - 1] @ A
    n_markov = N + d - 1  # G_0 .. G_{N+d-2}
    # One (ny x n)(n x nu) product per block, not one stacked product: G_0 is then C @ B to the bit, the same
    # rounding as Plant.CB (a stacked product may take another BLAS kernel, and a C B that is small against
    # ||C|| ||B|| carries its rounding relative to ||C|| ||B||, 1e-7 of itself in a near rank-deficient case).
    G = np.stack([M[j] @ B for j in range(n_markov)]) if n_markov else np.zeros((0, ny, nu))
    Phi = M[d:].reshape(N * ny, n).copy()
    i = np.arange(N)[:, None]
    padded = np.concatenate([np.zeros((1, ny, nu)), G[:N]])  # padded[0] = 0, padded[k + 1] = G_k
    toeplitz = np.where(i >= i.T, i - i.T + 1, 0)  # (i, j) -> i - j + 1 on and below the diagonal, else 0
    Gamma = padded[toeplitz].transpose(0, 2, 1, 3).reshape(N * ny, N * nu)
    if d > 1:
        H = G[i + np.arange(1, d)[None, :]].transpose(0, 2, 1, 3).reshape(N * ny, (d - 1) * nu)
    else:
        H = np.zeros((N * ny, 0))
    return Phi, H, Gamma
