"""The closed loops of :func:`~perfect_control.core.simulate.simulate_batch`: matrix products over a batch.

A linear law ``u(k) = G [x(k); vec(u_past); y_ref(k+d)]`` run from many
initial states is a matrix product per step over the whole batch instead of
one Python call per run. :func:`predicted_state_loop` is used when the gain
acts on the plant's own prediction of ``x(k+d-1)`` (the perfect control law
does, :func:`predicted_state_gain`): one product per step gives the step's
input, state and output at once. :func:`batch_loop` takes any gain, in the
law's own order (it also names the step at which a run overflowed). Both are
the same recursion as :func:`~perfect_control.core.simulate.simulate` (the
same inputs and states up to rounding); the tests compare them with a loop of
it and with a rollout of the plant.
"""

from __future__ import annotations

import numpy as np

from .plant import Plant

__all__ = ["batch_loop", "predicted_state_gain", "predicted_state_loop"]


def batch_loop(plant: Plant, G: np.ndarray, X0: np.ndarray, hist: np.ndarray, ref_rows: np.ndarray, steps: int):
    r"""The batch's closed loop in the law's order: ``(xs, inputs)``, batch-major.

    ``ref_rows`` holds ``y_ref(k+d)`` in row k (one row: the same at every
    step). The states of the batch at step k are the rows of ``xs[:, k]`` (a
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
    ref_u = ref_rows @ G[:, n + (d - 1) * nu :].T  # row k: G_r y_ref(k+d)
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
            u += ref_u[min(k, len(ref_u) - 1)]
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
    ``A^{p-1} B``; ``M = I`` and ``K = G_x`` for ``d = 1``). The perfect
    control law has this form, ``K = -X C A`` (eq. 21: ``f(k) = C A
    x(k+d-1)``); so has any law that acts on the plant's own prediction.
    ``K`` solves ``K M = [G_x, G_u]`` in the least-squares sense (the normal
    equations ``K (M M^T) = [G_x, G_u] M^T``, an ``n x n`` solve, when ``M``
    is well conditioned (:data:`_NORMAL_EQUATIONS_CONDITION`), else ``lstsq``
    of ``M``) and is accepted when the residual is at rounding level
    (:data:`_FACTOR_ROUNDINGS`), whichever way it was computed.
    """
    d, n, nu = plant.delay, plant.n, plant.nu
    if d == 1:
        return np.array(G[:, :n])
    blocks = [np.linalg.matrix_power(plant.A, d - 1)]
    AkB = plant.B
    for _ in range(d - 1):
        blocks.append(AkB)
        AkB = plant.A @ AkB
    M = np.hstack(blocks)  # n x (n + (d-1) nu)
    target = G[:, : n + (d - 1) * nu]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for solve in (_normal_equations, _least_squares):
            K = solve(M, target)
            if K is not None and _factors(K, M, target):
                return K
    return None


#: The normal equations are solved only when ``M M^T`` is this well conditioned (``cond(M) <= 1e4``): for a
#: nearly rank-deficient ``M`` their ``K`` can carry a large part along ``M``'s near-null directions, which the
#: residual does not see and rounding outside ``range(M)`` would bring into the inputs; ``lstsq`` then decides.
_NORMAL_EQUATIONS_CONDITION = 1e-8


def _normal_equations(M: np.ndarray, target: np.ndarray) -> np.ndarray | None:
    MMt = M @ M.T
    eig = np.linalg.eigvalsh(MMt)  # ascending
    if not eig[0] > _NORMAL_EQUATIONS_CONDITION * eig[-1]:  # NaN fails too
        return None
    try:
        return np.linalg.solve(MMt, M @ target.T).T
    except np.linalg.LinAlgError:  # pragma: no cover - singular after all: least squares decides
        return None


def _least_squares(M: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.linalg.lstsq(M.T, target.T, rcond=None)[0].T


def _factors(K: np.ndarray, M: np.ndarray, target: np.ndarray) -> bool:
    """``K M = target`` to :data:`_FACTOR_ROUNDINGS` roundings of the product (``K`` finite)."""
    if not np.isfinite(K).all():
        return False
    residual = float(np.abs(K @ M - target).max(initial=0.0))
    scale = float(np.abs(K).sum(axis=1).max(initial=0.0)) * float(np.abs(M).max(initial=0.0))
    scale = max(scale, float(np.abs(target).max(initial=0.0)))
    return residual <= _FACTOR_ROUNDINGS * np.finfo(np.float64).eps * scale


def predicted_state_loop(plant: Plant, K, Gr, X0, hist, ref_rows, steps: int):
    r"""The batch's closed loop on the predicted state, one product per step: ``(xs, us, ys, finite)``.

    With ``u(k) = K x(k+d-1) + G_r y_{ref}(k+d)`` the plant's update of the
    state ``d - 1`` steps on is ``x(k+d) = A x(k+d-1) + B u(k)``, so the
    step's input, the next predicted state and its output are one affine map
    of ``x(k+d-1)``. Each run's record is one row of blocks
    ``w_j = [x(j), 1, u(j-d), y(j)]`` (batch, steps + d, n + 1 + nu + ny);
    step k is one product over the batch, the constant column carrying the
    reference term:

    .. math::  w_{k+d} = [x(k+d-1), 1]
               \begin{bmatrix} A_{cl}^T & 0 & K^T & (C A_{cl})^T \\
                               (B r_k)^T & 1 & r_k^T & (C B r_k)^T \end{bmatrix},
               \quad A_{cl} = A + B K,\ r_k = G_r\, y_{ref}(k+d),

    (the bottom row rewritten at each step only for a reference that
    changes). The first ``d`` blocks come from ``x0`` and the history
    (``x(j+1) = A x(j) + B u(j-d+1)``, ``y(j) = C x(j)``). ``xs``, ``us``,
    ``ys`` are views of the blocks; the states past ``steps`` that the loop
    computes are dropped. ``finite``: every state and input is finite (the
    sum of them is; a sum that overflows only sends the caller to
    :func:`batch_loop`).
    """
    d, n, nu = plant.delay, plant.n, plant.nu
    batch = X0.shape[0]
    A, B, C = plant.A, plant.B, plant.C
    o, ui, yi = n, n + 1, n + 1 + nu  # the columns of the 1, of u and of y in a block
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is redone by the caller in the loop's order
        Acl = A + B @ K
        r = ref_rows @ Gr.T  # row k: G_r y_ref(k+d)
        bottom = np.hstack([r @ B.T, np.ones((len(r), 1)), r, r @ (C @ B).T])
        M = np.empty((n + 1, yi + plant.ny))
        M[:n] = np.hstack([Acl.T, np.zeros((n, 1)), K.T, (C @ Acl).T])
        M[n] = bottom[0]
        W = np.empty((steps + d, batch, M.shape[1]))  # time-major: one contiguous (batch, width) block a step
        W[:d, :, o] = 1.0
        W[0, :, ui:yi] = 0.0  # u(-d): never used
        W[1:d, :, ui:yi] = hist[:, ::-1].transpose(1, 0, 2)  # u(1-d), ..., u(-1)
        W[0, :, :o] = X0
        A_T, B_T, C_T = A.T, B.T, np.ascontiguousarray(C.T)
        for j in range(d - 1):
            W[j + 1, :, :o] = W[j, :, :o] @ A_T + W[j + 1, :, ui:yi] @ B_T
        for j in range(d):
            W[j, :, yi:] = W[j, :, :o] @ C_T
        varying = len(bottom) > 1
        for k in range(steps):
            if varying:
                M[n] = bottom[k]
            np.matmul(W[k + d - 1, :, : o + 1], M, out=W[k + d])
        finite = bool(np.isfinite(W.sum()))
    runs = W.transpose(1, 0, 2)  # (batch, steps + d, width): run-major views of the time-major blocks
    return runs[:, : steps + 1, :o], runs[:, d:, ui:yi], runs[:, : steps + 1, yi:], finite
