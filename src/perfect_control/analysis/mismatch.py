"""A linear controller designed on a model, run on a true plant that differs from it.

Model mismatch and measurement noise, exactly: a controller that is a static
feedback on the model's augmented state ``z(k) = [x(k); u(k-1); ...;
u(k-d+1)]`` (:meth:`~perfect_control.core.plant.Plant.augmented`),

.. math::  u(k) = -K z(k) + G \\, y_{ref},

keeps its gains ``K``, ``G`` (computed from the model) when the plant it
drives is another one, ``(A', B', C')`` with the same sizes and delay. The
true closed loop is then

.. math::  z(k+1) = (A'_z - B'_z K) \\, z(k) + B'_z G \\, y_{ref},
           \\qquad y(k) = C'_z z(k),

and everything below is a property of that matrix (:func:`closed_loop_matrix`):
stability (:func:`spectral_radius`), the steady output for a constant
reference (:func:`steady_output`) and the stationary response to white
measurement noise (:func:`noise_gain`, :func:`noise_rollout`).

Two controllers are linear in this sense (:func:`linear_feedback`):

- the perfect control law :class:`~perfect_control.core.law.PerfectControl`
  with any inverse: ``K`` is its ``feedback_gain``, ``G`` its
  ``reference_gain``;
- unconstrained :class:`~perfect_control.mpc.controller.MPC` with
  ``R_delta = 0`` (no bounds, no target, no state terminal weight): with
  ``Y = [y(k+d); ...; y(k+d+N-1)] = Phi z + Gamma U`` (``Phi`` block ``i``
  is ``C_z A_z^(d+i)``, ``Gamma`` block ``(i, m)`` is ``C_z A_z^(d+i-1-m)
  B_z`` for ``m <= i``) and a reference held over the horizon, the minimiser
  of ``sum_i ||y(k+d+i) - y_ref||^2_Q + ||u(k+i)||^2_R`` is ``U = H^-1
  Gamma' Q_N (1 (x) y_ref - Phi z)`` with ``H = Gamma' Q_N Gamma + R_N``;
  ``u(k)`` is its first block (:func:`mpc_feedback`). It is computed here
  from ``A, B, C`` alone, without the package's QP, so the two are
  independent checks of each other.

Measurement noise
    ``"state"``: the controller is handed ``x(k) + v(k)`` with ``v`` white,
    ``E v v' = sigma^2 I_n``, and the true past inputs; ``"output"``: it is
    handed ``y(k) + v(k)``, ``E v v' = sigma^2 I_ny``, and reconstructs the
    state as ``C^+ (y + v)`` with the model's ``C`` (``rank C = n`` is
    required, so that ``C^+ C = I``; on a true plant with another ``C'`` the
    state gain becomes ``K_x C^+ C'``). Either way ``u = -K z - K_x E v + G
    y_ref`` with ``E = I`` or ``C^+`` and ``K_x`` the first ``n`` columns of
    ``K``, so the noise enters the loop through ``N = -B'_z K_x E``. The *noise gain* is
    the stationary total output variance per unit noise variance,
    ``lim_k E ||y(k)||^2 / sigma^2 = trace(C'_z S C'_z^T)`` with ``S = A_cl S
    A_cl^T + N N^T`` (the discrete Lyapunov equation), infinite for an
    unstable loop.

Closed forms (the study ``comparisons/robustness.py`` checks them)
    When ``B X C = I`` (Theorem 2: ``rank B = rank C = n``, every inverse
    ``X`` with ``M X M = M``) and the plant is the model, the law's
    prediction of ``x(k+d-1)`` is exact, so ``x(k+d) = (I - B X C) A x(k+d-1)
    - B X C A^d v(k) = -A^d v(k)`` for state noise: ``y(k+d) = -C A^d v(k)``
    is white and the noise gain is ``||C A^d||_F^2`` (``||C A||_F^2`` for
    ``d = 1``); for output noise it is ``||C A^d C^+||_F^2``. With the scalar
    mismatch ``A' = A``, ``B' = (1 + delta) B``, the loop's poles are the
    ``n d`` roots of ``lambda^d = -delta mu^d`` over the eigenvalues ``mu`` of
    ``A``, and ``(d - 1)(nu - n)`` zeros: writing ``w = B u``, the law gives
    ``sum_{p=0}^{d-1} A^p w(k-p) = -A^d x(k)`` and the plant ``x(k+1) = A x(k)
    + (1 + delta) w(k-d+1)``; a mode ``lambda^k`` then needs
    ``(lambda^d I - A^d) x = -(1 + delta) A^d x``. For ``d = 1``: ``x(k+1) =
    -delta A x(k)``. The spectral radius is ``|delta|^(1/d) rho(A)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .._validation import read_only
from ..core.inverses import numerical_rank
from ..core.law import PerfectControl
from ..core.plant import Plant, as_plant
from ..errors import DimensionError, InvalidParameterError, InvalidTypeError, RankConditionError
from ..mpc.controller import MPC

__all__ = [
    "NOISE_KINDS",
    "LinearFeedback",
    "linear_feedback",
    "mpc_feedback",
    "closed_loop_matrix",
    "spectral_radius",
    "steady_output",
    "noise_gain",
    "noise_rollout",
]

#: Where the measurement noise enters: on the state the controller reads, or on the output it reconstructs it from.
NOISE_KINDS = ("state", "output")


@dataclass(frozen=True)
class LinearFeedback:
    """``u(k) = -K z(k) + G y_ref(k+d)`` on the model's augmented state ``z = [x; u(k-1); ...; u(k-d+1)]``.

    A controller (``control(x, u_past, y_ref)``) that
    :func:`~perfect_control.core.simulate.simulate` and
    :func:`~perfect_control.core.simulate.simulate_batch` can run on any plant
    of the model's sizes and delay.

    Attributes
    ----------
    model:
        The plant the gains were computed on.
    K:
        (nu, n + (d-1) nu), the feedback gain.
    G:
        (nu, ny), the gain of a constant reference.
    name:
        A label for tables.
    """

    model: Plant
    K: np.ndarray
    G: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        p = as_plant(self.model, "model")
        nz = p.n + (p.delay - 1) * p.nu
        for what, gain, shape in (("K", self.K, (p.nu, nz)), ("G", self.G, (p.nu, p.ny))):
            if np.shape(gain) != shape:
                raise DimensionError(
                    f"LinearFeedback: {what} must have shape {shape} for the model (n = {p.n}, nu = {p.nu}, "
                    f"ny = {p.ny}, d = {p.delay}), got {np.shape(gain)}."
                )
            object.__setattr__(self, what, read_only(gain))  # a frozen result: its gains too

    @property
    def gain(self) -> np.ndarray:
        """``[-K, G]``: ``u = gain @ [x; vec(u_past); y_ref]`` (the layout of ``PerfectControl.gain``)."""
        return np.hstack([-self.K, self.G])

    def control(self, x, u_past=None, y_ref=None) -> np.ndarray:
        """``u(k) = -K [x(k); vec(u_past)] + G y_ref``; ``u_past`` newest first, ``None`` means zeros."""
        p = self.model
        z = p.augmented_state(x, u_past)
        u = -self.K @ z
        return u if y_ref is None else u + self.G @ p.check_output(y_ref)


def _augmented(plant: Plant) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    aug = plant.augmented()
    return aug.A, aug.B, aug.C


def mpc_feedback(plant: Plant, horizon: int, Q, R, Q_N=None, name: str = "") -> LinearFeedback:
    """The gains of unconstrained MPC with ``R_delta = 0`` on ``plant`` (module docstring).

    Parameters
    ----------
    plant:
        The model.
    horizon:
        N >= 1.
    Q, R:
        (ny, ny) and (nu, nu) weights, symmetric; ``Gamma' Q_N Gamma + R_N`` must be positive definite.
    Q_N:
        The weight of the last predicted output; ``None`` means ``Q``.
    name:
        A label.
    """
    p = as_plant(plant)
    N = int(horizon)
    if N < 1:
        raise InvalidParameterError(f"horizon must be at least 1, got {horizon!r}.")
    Az, Bz, Cz = _augmented(p)
    d, nu, ny = p.delay, p.nu, p.ny
    Q, R = np.asarray(Q, float), np.asarray(R, float)
    QN = Q if Q_N is None else np.asarray(Q_N, float)
    powers = [Cz]  # C_z A_z^j
    for _ in range(d + N - 1):
        powers.append(powers[-1] @ Az)
    Phi = np.vstack([powers[d + i] for i in range(N)])
    Gamma = np.zeros((N * ny, N * nu))
    for i in range(N):
        for m in range(i + 1):
            Gamma[i * ny : (i + 1) * ny, m * nu : (m + 1) * nu] = powers[d + i - 1 - m] @ Bz
    Qbar = scipy.linalg.block_diag(*([Q] * (N - 1) + [QN]))
    H = Gamma.T @ Qbar @ Gamma + np.kron(np.eye(N), R)
    try:
        L = scipy.linalg.cho_factor(H)
    except np.linalg.LinAlgError:
        raise RankConditionError(
            f"mpc_feedback: the Hessian Gamma' Q Gamma + R of horizon {N} is not positive definite, so the "
            "unconstrained minimiser is not unique. Give R > 0 (or a Q that sees every input direction)."
        ) from None
    F = scipy.linalg.cho_solve(L, Gamma.T @ Qbar)  # U = F (1 (x) y_ref - Phi z)
    first = F[:nu]
    K = first @ Phi
    G = first @ np.kron(np.ones((N, 1)), np.eye(ny))
    return LinearFeedback(p, K, G, name or f"MPC N={N}")


def linear_feedback(controller, name: str = "") -> LinearFeedback:
    """The gains ``K``, ``G`` of a linear controller: the law with any inverse, or unconstrained MPC.

    Raises
    ------
    InvalidTypeError
        Neither a :class:`~perfect_control.core.law.PerfectControl` nor an
        :class:`~perfect_control.mpc.controller.MPC`.
    InvalidParameterError
        An MPC that is not a static linear feedback on ``z``: bounds, a rate
        weight ``R_delta`` (for ``d = 1`` its ``u(k-1)`` is the controller's
        own memory), a target or input reference, or a state terminal weight.
    """
    if isinstance(controller, PerfectControl):
        return LinearFeedback(controller.plant, controller.feedback_gain, controller.reference_gain, name or "law")
    if isinstance(controller, MPC):
        w, b = controller.weights, controller.bounds
        bounded = [
            k for k in ("u_min", "u_max", "du_min", "du_max", "y_min", "y_max") if np.isfinite(getattr(b, k)).any()
        ]
        reasons = [f"bounds {', '.join(bounded)}"] if bounded else []
        reasons += ["R_delta != 0"] if np.any(w.R_delta) else []
        reasons += ["a state terminal weight"] if w.P_N is not None else []
        reasons += ["a target or u_ref"] if controller.target is not None or controller.u_ref is not None else []
        if reasons:
            raise InvalidParameterError(
                f"linear_feedback: this MPC is not a static linear feedback on z = [x; u_past] ({'; '.join(reasons)}). "
                "Build it with R_delta=0 and no bounds, target or terminal_weight='lqr', or study it by simulation."
            )
        return mpc_feedback(controller.plant, controller.horizon, w.Q, w.R, w.terminal_output_weight, name)
    raise InvalidTypeError(f"linear_feedback takes a PerfectControl or an MPC, got {type(controller).__name__}.")


def _matching(feedback: LinearFeedback, plant: Plant) -> Plant:
    p, m = as_plant(plant), feedback.model
    if (p.n, p.nu, p.ny, p.delay) != (m.n, m.nu, m.ny, m.delay):
        raise DimensionError(
            f"the true plant must have the model's sizes and delay (n, nu, ny, d) = {(m.n, m.nu, m.ny, m.delay)}, "
            f"got {(p.n, p.nu, p.ny, p.delay)}. Perturb the model's matrices, keep their shapes."
        )
    return p


def closed_loop_matrix(feedback: LinearFeedback, plant: Plant | None = None) -> np.ndarray:
    """``A'_z - B'_z K``: the model's gains on the true plant's augmented realisation (default: the model)."""
    Az, Bz, _ = _augmented(_matching(feedback, feedback.model if plant is None else plant))
    return Az - Bz @ feedback.K


def spectral_radius(feedback: LinearFeedback, plant: Plant | None = None) -> float:
    """``max |eig(A'_z - B'_z K)|``; the loop is unstable when it exceeds 1."""
    Acl = closed_loop_matrix(feedback, plant)
    return float(np.abs(np.linalg.eigvals(Acl)).max()) if Acl.size else 0.0


def steady_output(feedback: LinearFeedback, y_ref, plant: Plant | None = None) -> np.ndarray:
    """``C'_z (I - A_cl)^-1 B'_z G y_ref``: where a stable loop settles for a constant reference.

    Raises
    ------
    RankConditionError
        The loop is not stable (spectral radius >= 1): it settles nowhere.
    """
    plant = feedback.model if plant is None else plant
    Az, Bz, Cz = _augmented(_matching(feedback, plant))
    Acl = Az - Bz @ feedback.K
    rho = float(np.abs(np.linalg.eigvals(Acl)).max()) if Acl.size else 0.0
    if not rho < 1.0:
        raise RankConditionError(
            f"steady_output: the closed loop is not stable (spectral radius {rho:.4g} >= 1), it has no steady state."
        )
    r = feedback.model.check_output(y_ref)
    return Cz @ np.linalg.solve(np.eye(Acl.shape[0]) - Acl, Bz @ (feedback.G @ r))


def _noisy_loop(feedback: LinearFeedback, plant: Plant, noise: str):
    """``(A_cl, N, C'_z)`` of the loop under measurement noise: ``z(k+1) = A_cl z(k) + N v(k)``, ``y = C'_z z``.

    For output noise the controller's state is ``C^+ (C' x + v)``: its gain on
    the true state is ``K_x C^+ C'`` (``K_x`` when ``C' = C`` and ``rank C = n``).
    """
    if noise not in NOISE_KINDS:
        raise InvalidParameterError(f"noise must be one of {NOISE_KINDS}, got {noise!r}.")
    m = feedback.model
    Az, Bz, Cz = _augmented(plant)
    K = feedback.K
    Kx = K[:, : m.n]
    if noise == "state":
        return Az - Bz @ K, -Bz @ Kx, Cz
    rank = numerical_rank(m.C)
    if rank != m.n:
        raise RankConditionError(
            f"output noise needs the state from the output, x = C^+ y, so rank C = n = {m.n}; the model's C "
            f"({m.ny} x {m.n}) has rank {rank}. Use noise='state', or an observer "
            "(perfect_control.core.estimation)."
        )
    Cp = np.linalg.pinv(m.C)
    K_true = np.hstack([Kx @ Cp @ plant.C, K[:, m.n :]])
    return Az - Bz @ K_true, -Bz @ Kx @ Cp, Cz


def noise_gain(feedback: LinearFeedback, plant: Plant | None = None, noise: str = "state") -> float:
    """The stationary ``E ||y||^2 / sigma^2`` under white measurement noise (module docstring); ``inf`` if unstable."""
    plant = _matching(feedback, feedback.model if plant is None else plant)
    Acl, Nm, Cz = _noisy_loop(feedback, plant, noise)
    if Acl.size and not np.abs(np.linalg.eigvals(Acl)).max() < 1.0:
        return float("inf")
    S = scipy.linalg.solve_discrete_lyapunov(Acl, Nm @ Nm.T)
    return float(np.trace(Cz @ S @ Cz.T))


def noise_rollout(
    feedback: LinearFeedback,
    plant: Plant | None,
    steps: int,
    runs: int,
    rng: np.random.Generator,
    noise: str = "state",
    sigma: float = 1.0,
) -> np.ndarray:
    """True outputs ``y(0..steps)`` of ``runs`` closed loops from rest under white measurement noise.

    Each run starts at ``z = 0`` with ``y_ref = 0``; at step ``k`` the
    controller reads ``x(k) + v(k)`` (``noise="state"``) or reconstructs the
    state from ``y(k) + v(k)`` (``"output"``), ``v ~ N(0, sigma^2 I)`` drawn
    from ``rng``, all runs at once. Returns an array (steps + 1, runs, ny).
    """
    plant = _matching(feedback, feedback.model if plant is None else plant)
    Acl, Nm, Cz = _noisy_loop(feedback, plant, noise)
    z = np.zeros((runs, Acl.shape[0]))
    out = np.empty((steps + 1, runs, plant.ny))
    out[0] = 0.0
    for k in range(steps):
        v = sigma * rng.standard_normal((runs, Nm.shape[1]))
        z = z @ Acl.T + v @ Nm.T
        out[k + 1] = z @ Cz.T
    return out
