"""Offset-free output feedback: a steady-state Kalman filter on the plant with a disturbance model.

A controller of this package wants the state ``x(k)``; a real loop measures
``y(k)`` only, and a constant unmeasured disturbance leaves every
state-feedback controller with a steady offset. The standard remedy (as
MATLAB's MPC toolbox does by default) augments the plant with a constant
disturbance ``p`` and estimates both:

``"output"`` (integrated output disturbance, the default, one per output)
    ``x(k+1) = A x + B u(k-d+1)``, ``p(k+1) = p``, ``y = C x + p``;
``"input"`` (integrated input disturbance, one per input)
    ``x(k+1) = A x + B (u(k-d+1) + p)``, ``p(k+1) = p``, ``y = C x``.

The augmented plant (:func:`augmented_plant`) is an ordinary
:class:`~perfect_control.core.plant.Plant`, so the law, the one-step QP and
the MPC built on it predict with the disturbance estimate and need no
change: the law's free response becomes ``f + p`` (output model), the MPC's
predicted outputs carry ``p`` over the horizon, and when the estimate
converges the output meets a reachable constant reference with no offset.

:class:`KalmanObserver` is the current-form steady-state Kalman filter of
the augmented plant, gain from :func:`scipy.linalg.solve_discrete_are`:

.. math::

    \\hat x(k|k) = \\hat x(k|k-1) + L\\,(y(k) - C_a \\hat x(k|k-1)), \\qquad
    \\hat x(k+1|k) = A_a \\hat x(k|k) + B_a u(k-d+1),

``L = P C_a' (C_a P C_a' + R_v)^{-1}``, ``P`` the prior covariance.
:class:`OutputFeedback` joins a controller (built on ``observer.augmented``)
and an observer: :func:`~perfect_control.core.simulate.simulate` detects its
``control_from_output(y, u_past, y_ref)`` and hands it the measured output.

The augmented pair is detectable exactly when
``rank [[I - A, -B_p], [C, C_p]] = n + n_p`` (and ``(C, A)`` is detectable):
no plant pole at 1 for the output model; no more inputs than outputs and no
transmission zero at 1 for the input model. :class:`KalmanObserver` checks
it and says which.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .._validation import as_vector, as_weight
from ..errors import InvalidParameterError, InvalidTypeError
from .inverses import numerical_rank
from .plant import Plant, as_plant

__all__ = ["DISTURBANCE_MODELS", "augmented_plant", "KalmanObserver", "OutputFeedback"]

#: The disturbance models of :func:`augmented_plant`.
DISTURBANCE_MODELS = ("output", "input")


def _check_model(disturbance: Any) -> str:
    if disturbance not in DISTURBANCE_MODELS:
        raise InvalidParameterError(f"disturbance must be one of {DISTURBANCE_MODELS}, got {disturbance!r}.")
    return disturbance


def augmented_plant(plant: Plant, disturbance: str = "output") -> Plant:
    """The plant with a constant disturbance appended to its state: ``[x; p]`` (see the module docstring)."""
    plant = as_plant(plant)
    kind = _check_model(disturbance)
    n, nu, ny = plant.n, plant.nu, plant.ny
    if kind == "output":
        A = np.block([[plant.A, np.zeros((n, ny))], [np.zeros((ny, n)), np.eye(ny)]])
        B = np.vstack([plant.B, np.zeros((ny, nu))])
        C = np.hstack([plant.C, np.eye(ny)])
    else:
        A = np.block([[plant.A, plant.B], [np.zeros((nu, n)), np.eye(nu)]])
        B = np.vstack([plant.B, np.zeros((nu, nu))])
        C = np.hstack([plant.C, np.zeros((ny, nu))])
    name = f"{plant.name}+{kind}-disturbance" if plant.name else f"{kind}-disturbance"
    return Plant(A, B, C, plant.delay, dt=plant.dt, name=name, description=f"{plant.name} with a {kind} disturbance")


class KalmanObserver:
    """Steady-state Kalman filter of the plant augmented with a constant disturbance.

    Parameters
    ----------
    plant:
        The plant (not augmented).
    disturbance:
        ``"output"`` (default) or ``"input"``: the disturbance model.
    process_noise:
        Covariance of the noise driving the plant states, a weight on the n
        states (scalar, diagonal or matrix; default ``1e-4 I``).
    disturbance_noise:
        Covariance of the noise driving the disturbance states (default ``I``:
        as MATLAB's default of unit white noise into an integrator). Larger
        against ``measurement_noise`` makes the estimate faster and noisier.
    measurement_noise:
        Covariance of the measurement noise, (ny, ny), positive definite (default ``I``).
    x0:
        The first prior estimate of the augmented state (default zeros).

    Attributes
    ----------
    augmented:
        The augmented :class:`Plant`; build the controller on it.
    gain:
        ``L``, (n + n_p, ny).
    covariance:
        The steady prior covariance ``P``.
    estimate:
        The latest estimate of the augmented state.
    """

    def __init__(
        self,
        plant: Plant,
        disturbance: str = "output",
        process_noise=None,
        disturbance_noise=None,
        measurement_noise=None,
        x0=None,
    ) -> None:
        from scipy.linalg import solve_discrete_are

        self.plant = plant = as_plant(plant)
        self.disturbance = _check_model(disturbance)
        self.augmented = aug = augmented_plant(plant, disturbance)
        n, na, ny = plant.n, aug.n, plant.ny
        n_p = na - n
        Bp = np.zeros((n, n_p)) if disturbance == "output" else plant.B
        Cp = np.eye(ny) if disturbance == "output" else np.zeros((ny, n_p))
        rank = numerical_rank(np.block([[np.eye(n) - plant.A, -Bp], [plant.C, Cp]]))
        if rank < n + n_p:
            why = (
                "the plant has a pole at 1 (an integrator), which an output step cannot be told apart from"
                if disturbance == "output"
                else "it needs nu <= ny and no transmission zero at 1"
            )
            raise InvalidParameterError(
                f"disturbance={disturbance!r}: the disturbance is not observable from y "
                f"(rank [[I - A, -B_p], [C, C_p]] = {rank} < n + n_p = {n + n_p}): {why}. "
                "Try the other disturbance model."
            )
        Qx = as_weight(process_noise, "process_noise", n, 1e-4)
        Qp = as_weight(disturbance_noise, "disturbance_noise", n_p, 1.0)
        Rv = as_weight(measurement_noise, "measurement_noise", ny, 1.0)
        if numerical_rank(Rv) < ny:
            raise InvalidParameterError("measurement_noise must be positive definite (the filter divides by it).")
        W = np.block([[Qx, np.zeros((n, n_p))], [np.zeros((n_p, n)), Qp]])
        try:
            P = solve_discrete_are(aug.A.T, aug.C.T, W, Rv)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise InvalidParameterError(
                f"the Kalman filter's Riccati equation has no stabilising solution ({exc}): (C, A) must be "
                "detectable; raise process_noise or disturbance_noise."
            ) from None
        P = 0.5 * (P + P.T)
        self.covariance = P
        self.gain = P @ aug.C.T @ np.linalg.inv(aug.C @ P @ aug.C.T + Rv)
        for a in (self.covariance, self.gain):
            a.setflags(write=False)
        self._x0 = np.zeros(na) if x0 is None else as_vector(x0, "x0", na)
        self.estimate = self._x0.copy()

    @property
    def error_poles(self) -> np.ndarray:
        """Eigenvalues of the estimation error dynamics ``(I - L C_a) A_a`` (inside the unit circle)."""
        aug = self.augmented
        return np.linalg.eigvals((np.eye(aug.n) - self.gain @ aug.C) @ aug.A)

    def reset(self, x0=None) -> None:
        """Start again from the prior ``x0`` (default: the one given at construction)."""
        self.estimate = self._x0.copy() if x0 is None else as_vector(x0, "x0", self.augmented.n)

    def correct(self, y) -> np.ndarray:
        """The measurement update: ``x(k|k)`` from the prior and ``y(k)``."""
        y = as_vector(y, "y", self.plant.ny)
        aug = self.augmented
        self.estimate = self.estimate + self.gain @ (y - aug.C @ self.estimate)
        return self.estimate

    def predict(self, u_applied) -> np.ndarray:
        """The time update with the input that reaches the plant now, ``u(k-d+1)``: ``x(k+1|k)``."""
        aug = self.augmented
        self.estimate = aug.A @ self.estimate + aug.B @ np.asarray(u_applied, dtype=float)
        return self.estimate

    def __repr__(self) -> str:
        return f"KalmanObserver({self.plant!r}, disturbance={self.disturbance!r})"


class OutputFeedback:
    """A controller that measures ``y`` only: an observer's estimate fed to a state-feedback controller.

    ``controller`` must be built on ``observer.augmented`` (its state is the
    augmented estimate). :func:`~perfect_control.core.simulate.simulate` calls
    :meth:`control_from_output` with the measured output; :meth:`control`
    (the common protocol, for code that hands a state) measures ``C x``
    noise-free. The estimate used at the latest step is :attr:`estimate`;
    ``preview`` and ``last_record`` are the controller's.
    """

    def __init__(self, controller: Any, observer: KalmanObserver) -> None:
        if not isinstance(observer, KalmanObserver):
            raise InvalidTypeError(f"observer must be a KalmanObserver, got {type(observer).__name__}.")
        if not callable(getattr(controller, "control", None)):
            raise InvalidTypeError(f"controller must have control(x, u_past, y_ref), got {type(controller).__name__}.")
        cp = getattr(controller, "plant", None)
        if isinstance(cp, Plant) and cp.n != observer.augmented.n:
            raise InvalidParameterError(
                f"the controller's plant has n = {cp.n} states; build it on observer.augmented (n = "
                f"{observer.augmented.n}), the plant with its disturbance states."
            )
        self.controller = controller
        self.observer = observer
        self.plant = observer.plant
        self.estimate: np.ndarray | None = None

    @property
    def preview(self) -> int | None:
        return getattr(self.controller, "preview", None)

    @property
    def last_record(self):
        return getattr(self.controller, "last_record", None)

    def reset(self) -> None:
        self.observer.reset()
        self.estimate = None
        if callable(getattr(self.controller, "reset", None)):
            self.controller.reset()

    def control_from_output(self, y, u_past, y_ref) -> np.ndarray:
        """``u(k)`` from the measured ``y(k)``: correct the estimate, ask the controller, predict."""
        xh = self.observer.correct(y)
        self.estimate = xh.copy()
        u = np.asarray(self.controller.control(xh, u_past, y_ref), dtype=float)
        d = self.plant.delay
        self.observer.predict(u if d == 1 else np.asarray(u_past)[d - 2])
        return u

    def control(self, x, u_past, y_ref) -> np.ndarray:
        """As :meth:`control_from_output` with the noise-free measurement ``C x``."""
        return self.control_from_output(self.plant.C @ np.asarray(x, dtype=float), u_past, y_ref)

    def __repr__(self) -> str:
        return f"OutputFeedback({self.controller!r}, {self.observer!r})"
