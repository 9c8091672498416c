"""The terminal cost's maps: the steady state of a reference and the last predicted state, from ``A, B, C``.

Used by :mod:`perfect_control.mpc.problem` for ``terminal_weight="lqr"``:
the cost ``(x(k+d+N-1) - x_s)' P (x(k+d+N-1) - x_s)`` needs the last predicted
state and the steady state ``x_s`` of the last previewed reference as affine
maps of the step data ``theta`` (``L`` is the QP's layout of ``theta``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from ..core.plant import Plant
from .settings import MPCWeights

__all__ = ["steady_state_map"]


def _output_weights(weights: MPCWeights, N: int) -> sp.csr_matrix:
    """``blkdiag(Q, ..., Q, Q_last)``: ``Q_last`` is the terminal output weight (``Q`` unless one is given)."""
    Q_last = sp.csr_matrix(weights.terminal_output_weight)
    if N == 1:
        return Q_last
    return sp.block_diag([sp.kron(sp.eye(N - 1), sp.csr_matrix(weights.Q)), Q_last], format="csr")


def steady_state_map(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """``(Mx, Mu)``: the steady state ``x_s = Mx r``, ``u_s = Mu r`` of a constant output ``r``.

    The minimum-norm solution of ``x_s = A x_s + B u_s``, ``C x_s = r``
    (``pinv([[I - A, -B], [C, 0]])``): exact where ``r`` is reachable, the
    least-squares compromise where it is not (more outputs than inputs, or
    a transmission zero at 1). The delay does not change a steady state.
    """
    n, nu, ny = plant.n, plant.nu, plant.ny
    K = np.block([[np.eye(n) - plant.A, -plant.B], [plant.C, np.zeros((ny, nu))]])
    M = np.linalg.pinv(K)[:, n:]
    return M[:n], M[n:]


def _last_state_maps(plant: Plant, L: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(Xtheta, XU)`` with ``x(k+d+N-1) = Xtheta theta + XU U`` (numpy, from ``A, B`` directly).

    ``x(k+d) = A^d x + sum_p A^p B u(k-p) + B u(k)``, then ``x(k+d+i) = A x(k+d+i-1) + B u(k+i)``.
    """
    n, N = L.n, L.N
    sx, sp_, _, _ = L.slices
    Ad, Hx = Plant(plant.A, plant.B, np.eye(n), L.d).free_response_matrices
    AN = np.linalg.matrix_power(plant.A, N - 1)
    Xtheta = np.zeros((n, L.n_theta))
    Xtheta[:, sx] = AN @ Ad
    Xtheta[:, sp_] = AN @ Hx
    XU = np.hstack([np.linalg.matrix_power(plant.A, N - 1 - i) @ plant.B for i in range(N)])
    return Xtheta, XU


def _terminal_target_theta(plant: Plant, L: Any) -> np.ndarray:
    """``x_s`` of the last previewed reference ``y_ref(k+d+N-1)`` as a map from theta."""
    Mx, _ = steady_state_map(plant)
    T = np.zeros((L.n, L.n_theta))
    start = L.slices[2].start + (L.N - 1) * L.ny
    T[:, start : start + L.ny] = Mx
    return T
