"""The closed loops of :func:`~perfect_control.core.simulate.simulate_batch`: blocked matrix products over a batch.

A linear law ``u(k) = G [x(k); vec(u_past); y_ref(k+d)]`` run from many
initial states is one matrix product per step over the whole batch instead of
one Python call per run. :func:`batch_loop` takes any gain;
:func:`predicted_state_loop` is used when the gain acts on the plant's own
prediction of ``x(k+d-1)`` (the perfect control law does), which needs
``d - 1`` times fewer products on the history. Both are the same recursion
as :func:`~perfect_control.core.simulate.simulate` (the same state update,
the same inputs up to rounding); the tests compare them with a loop of it.
"""

from __future__ import annotations

import numpy as np

from .plant import Plant

__all__ = ["batch_loop", "predicted_state_gain", "predicted_state_loop"]


def batch_loop(plant: Plant, G: np.ndarray, X0: np.ndarray, hist: np.ndarray, reference, steps: int):
    r"""The batch's closed loop by blocked matrix products: ``(xs, inputs)``, batch-major.

    The states of the batch at step k are the rows of ``xs[:, k]`` (a
    (batch, n) block, unit inner stride) and the inputs sit in time order,
    ``inputs[:, j + d - 1] = u(j)``, so the ``d - 1`` inputs the law needs,
    ``u(k-d+1), ..., u(k-1)``, are one (batch, (d-1) nu) block of each row
    (a strided view, no copy) and the history gain is reordered to match.
    Each step is four matrix products over the whole batch:

    .. math::  U_k = X_k G_x^T + [u(k-d+1), ..., u(k-1)] G_u^T + (G_r\, y_{ref}(k+d))^T,
               \quad X_{k+1} = X_k A^T + u(k-d+1) B^T .
    """
    d, n, nu = plant.delay, plant.n, plant.nu
    batch = X0.shape[0]
    Gx_T = np.ascontiguousarray(G[:, :n].T)
    # G_u multiplies [u(k-1), ..., u(k-d+1)] (newest first); its blocks reversed multiply them in time order.
    Gu_time_T = np.ascontiguousarray(G[:, n : n + (d - 1) * nu].reshape(nu, d - 1, nu)[:, ::-1].reshape(nu, -1).T)
    Gr = G[:, n + (d - 1) * nu :]
    A_T, B_T = np.ascontiguousarray(plant.A.T), np.ascontiguousarray(plant.B.T)
    xs = np.empty((batch, steps + 1, n))
    inputs = np.empty((batch, steps + d - 1, nu))  # u(j) at index j + d - 1
    inputs[:, : d - 1] = hist[:, ::-1]
    xs[:, 0] = X0
    u, tmp_u, x_next, tmp_x = (np.empty((batch, m)) for m in (nu, nu, n, n))
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused by the caller, naming its step and run
        for k in range(steps):
            x = xs[:, k]
            np.matmul(x, Gx_T, out=u)
            if d > 1:
                np.matmul(inputs[:, k : k + d - 1].reshape(batch, (d - 1) * nu), Gu_time_T, out=tmp_u)
                u += tmp_u
            u += Gr @ reference(k + d)
            inputs[:, k + d - 1] = u
            np.matmul(x, A_T, out=x_next)
            np.matmul(inputs[:, k], B_T, out=tmp_x)  # inputs[:, k] is u(k-d+1)
            np.add(x_next, tmp_x, out=xs[:, k + 1])
    return xs, inputs


#: The gain factors through the predicted state when ``[G_x, G_u] = K M`` holds to this many roundings of
#: ``K M`` (:func:`predicted_state_gain`); the inputs of the two orders then differ by rounding only.
_FACTOR_ROUNDINGS = 64.0


def predicted_state_gain(plant: Plant, G: np.ndarray) -> np.ndarray | None:
    """``K`` with ``G_x x(k) + G_u vec(u_past) = K x(k+d-1)`` for every state and history, or ``None``.

    The predicted state is ``x(k+d-1) = M [x(k); vec(u_past)]`` with
    ``M = [A^{d-1}, B, A B, ..., A^{d-2} B]`` (the block of ``u(k-p)`` is
    ``A^{p-1} B``). The perfect control law has this form, ``K = -X C A``
    (eq. 21: ``f(k) = C A x(k+d-1)``); so has any law that acts on the
    plant's own prediction. ``K`` is the least-squares solution of
    ``K M = [G_x, G_u]``, accepted when the residual is at rounding level
    (:data:`_FACTOR_ROUNDINGS`). ``None`` for ``d = 1`` (nothing to gain).
    """
    d, n, nu = plant.delay, plant.n, plant.nu
    if d == 1:
        return None
    blocks = [np.linalg.matrix_power(plant.A, d - 1)]
    AkB = plant.B
    for _ in range(d - 1):
        blocks.append(AkB)
        AkB = plant.A @ AkB
    M = np.hstack(blocks)  # n x (n + (d-1) nu)
    target = G[:, : n + (d - 1) * nu]
    K = np.linalg.lstsq(M.T, target.T, rcond=None)[0].T
    if not np.isfinite(K).all():
        return None
    residual = float(np.abs(K @ M - target).max(initial=0.0))
    scale = float(np.abs(K).sum(axis=1).max(initial=0.0)) * float(np.abs(M).max(initial=0.0))
    scale = max(scale, float(np.abs(target).max(initial=0.0)))
    return K if residual <= _FACTOR_ROUNDINGS * np.finfo(np.float64).eps * scale else None


def predicted_state_loop(plant: Plant, K, G, X0, hist, reference, steps: int):
    r"""The batch's closed loop on the predicted state ``xi(k) = x(k+d-1)``: ``(xs, inputs, last)``.

    ``xs`` and ``inputs`` as :func:`batch_loop`; ``last`` the last state computed, ``x(steps + d - 1)``.

    The first ``d - 1`` states come from the history alone; then each step is
    two matrix products over the batch,

    .. math::  U_k = \xi_k K^T + (G_r\, y_{ref}(k+d))^T, \qquad
               \xi_{k+1} = x(k+d) = \xi_k A^T + U_k B^T ,

    the plant's own state update (the state ``d - 1`` steps on is the
    predicted one), with ``(d - 1)`` times fewer products than the law's
    gain on ``[x(k); vec(u_past)]``. The states past ``steps`` that this
    computes are dropped.
    """
    d, n, nu = plant.delay, plant.n, plant.nu
    batch = X0.shape[0]
    Gr = G[:, n + (d - 1) * nu :]
    K_T, A_T, B_T = (np.ascontiguousarray(M.T) for M in (K, plant.A, plant.B))
    xs = np.empty((batch, steps + 1, n))  # x(0), ..., x(steps): returned, contiguous
    beyond = np.empty((batch, d - 1, n))  # x(steps + 1), ..., x(steps + d - 1): computed, dropped
    inputs = np.empty((batch, steps + d - 1, nu))  # u(j) at index j + d - 1
    inputs[:, : d - 1] = hist[:, ::-1]
    xs[:, 0] = X0

    def state(j: int) -> np.ndarray:  # x(j), a (batch, n) view
        return xs[:, j] if j <= steps else beyond[:, j - steps - 1]

    tmp_x = np.empty((batch, n))
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is redone by the caller in the loop's order
        for j in range(d - 1):  # x(j+1) = A x(j) + B u(j-d+1), from the history
            np.matmul(state(j), A_T, out=tmp_x)
            tmp_x += inputs[:, j] @ B_T
            state(j + 1)[...] = tmp_x
        u = np.empty((batch, nu))
        for k in range(steps):
            xi = state(k + d - 1)
            np.matmul(xi, K_T, out=u)
            u += Gr @ reference(k + d)
            inputs[:, k + d - 1] = u
            np.matmul(xi, A_T, out=tmp_x)
            tmp_x += u @ B_T
            state(k + d)[...] = tmp_x
    return xs, inputs, state(steps + d - 1)
