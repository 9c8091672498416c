"""The delayed discrete-time MIMO plant of the paper (eq. 1).

.. math::

    x(k+1) = A x(k) + B u(k-d+1), \\qquad y(k) = C x(k),

with ``A`` (n x n), ``B`` (n x nu), ``C`` (ny x n) and input delay ``d >= 1``.
Inputs before the start are zero unless an input history is given. A history
``u_past`` has shape (d-1, nu), newest first: ``u_past[0] = u(k-1)``, ...,
``u_past[d-2] = u(k-d+1)``.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from .._validation import (
    as_history,
    as_matrix,
    as_nonnegative_float,
    as_positive_int,
    as_sample_time,
    as_vector,
    read_only,
    restore_read_only,
)
from ..errors import DimensionError, InvalidParameterError, InvalidTypeError
from ._budget import augmented_bytes, plant_bytes, require_memory
from .delays import DelayStructure, lift_state, resolve_discrete_delays

__all__ = ["Plant", "as_plant"]


class Plant:
    """A discrete-time state-space plant with input delay, validated once here.

    Parameters
    ----------
    A, B, C:
        Real finite matrices of shapes (n, n), (n, nu) and (ny, n).
    delay:
        The input delay ``d >= 1``; ``d = 1`` is the ordinary one-step plant
        (default). One per input gives per-channel delays (see below).
    input_delay:
        MATLAB's convention instead of ``delay``: the dead time ``m >= 0`` in
        samples, ``d = m + 1`` (``InputDelay = 0`` is ``delay = 1``). Giving
        both is an error unless they agree.
    dt:
        The sample time (any time unit), or ``None``: time is counted in steps.
        Trajectories, tables and figures then carry ``t = k dt``.
    name, description:
        Free text used in tables and figures.

    Raises
    ------
    DimensionError, NonFiniteError, InvalidTypeError, InvalidParameterError
        On inconsistent shapes, NaN/inf, complex or text entries, or a delay
        that is not an integer >= 1.

    Notes
    -----
    Per-channel delays (``delay`` or ``input_delay`` given one per input) are
    realised exactly: the smallest is the plant's ``delay``, the rest delay-line
    states after the model's states, so ``A``, ``B``, ``C`` and ``n`` are those of the
    realised plant (:attr:`structure` says how; :meth:`lift_state` turns a model
    state into a realised one). The law and MPC act on that realised state.
    """

    def __init__(
        self, A, B, C, delay: int | None = None, *, input_delay=None, dt=None, name: str = "", description: str = ""
    ) -> None:
        A = as_matrix(A, "A")
        if A.shape[0] != A.shape[1] or A.shape[0] == 0:
            raise DimensionError(
                f"A must be a non-empty square matrix (n, n), got shape {A.shape}. "
                "A maps the state to the next state, so it has as many rows as columns."
            )
        n = A.shape[0]
        B = as_matrix(B, "B")
        if B.shape[0] != n or B.shape[1] == 0:
            raise DimensionError(
                f"B must have shape (n, nu) = ({n}, nu >= 1) to match A, got {B.shape}. "
                "B has one row per state and one column per input; transpose it if you wrote it the other way."
            )
        C = as_matrix(C, "C")
        if C.shape[1] != n or C.shape[0] == 0:
            raise DimensionError(
                f"C must have shape (ny, n) = (ny >= 1, {n}) to match A, got {C.shape}. "
                "C has one row per output and one column per state; transpose it if you wrote it the other way."
            )
        self.dt = None if dt is None else as_nonnegative_float(dt, "dt", positive=True)
        A, B, C, delay, self._structure = resolve_discrete_delays(A, B, C, delay, input_delay, self.dt)
        self.A, self.B, self.C = A, B, C
        self.delay = as_positive_int(delay, "delay")
        nu, ny, d = B.shape[1], C.shape[0], self.delay
        require_memory(
            plant_bytes(n, nu, ny, d),
            f"delay d = {d} (an augmented state of dimension n + (d-1) nu = {n + (d - 1) * nu})",
            "Use a smaller delay: the plant's free response and its law are sized by it.",
        )
        self.name = str(name)
        self.description = str(description)

    def __setstate__(self, state: dict) -> None:
        restore_read_only(self, state)  # the matrices (and the products cached from them) stay read-only

    @classmethod
    def from_statespace(
        cls, sys, delay: int | None = None, *, input_delay=None, dt=None, name: str | None = None, description: str = ""
    ) -> Plant:
        """A plant from a python-control or scipy.signal system, discrete time or (with ``dt``) continuous.

        The system ``x(k+1) = A x(k) + B u(k)``, ``y = C x + D u`` becomes the
        paper's ``x(k+1) = A x(k) + B u(k-d+1)``, ``y = C x``: ``delay = 1``
        is the system as given, ``delay = d`` holds every input back by
        ``d - 1`` more steps.

        Parameters
        ----------
        sys:
            A python-control ``StateSpace`` (or ``TransferFunction``, realised
            with ``control.ss``) or a scipy.signal ``dlti`` / ``StateSpace``
            (transfer functions realised with ``to_ss()``). It must be
            discrete time and have ``D = 0``. python-control is not needed
            for scipy systems.
        delay:
            The input delay ``d >= 1`` of a discrete-time system (one per input
            for per-channel delays).
        input_delay:
            MATLAB's ``InputDelay`` instead of ``delay``: for a discrete-time
            system the dead time ``m`` in samples, ``d = m + 1``; for a
            continuous-time system the dead time in the time unit of ``dt``.
            One number or one per input.
        dt:
            For a continuous-time system (scipy ``lti``, python-control
            ``dt = 0``): the sample time of the zero-order-hold discretisation,
            see :meth:`from_continuous`. For a discrete-time system it is taken
            from the system (python-control's ``dt = True`` means "steps"); a
            different value is an error.
        name, description:
            Free text; by default python-control's system name is kept.

        Raises
        ------
        InvalidTypeError
            If ``sys`` is not a state-space or transfer-function object of those libraries.
        InvalidParameterError
            If ``sys`` is continuous time (or its time base is unspecified), or
            ``D != 0`` (a direct feedthrough is outside the paper's model).
        """
        kind = type(sys).__name__
        if not hasattr(sys, "A") and hasattr(sys, "to_ss"):  # scipy TransferFunction / ZerosPolesGain
            sys = sys.to_ss()
        elif not hasattr(sys, "A") and type(sys).__module__.split(".")[0] == "control":
            import control

            sys = control.ss(sys)
        if not all(hasattr(sys, attr) for attr in ("A", "B", "C", "D", "dt")):
            raise InvalidTypeError(
                f"from_statespace needs a python-control or scipy.signal system with A, B, C, D and dt, got {kind}."
            )
        as_sample_time(sys.dt, f"the {kind}'s dt")
        A, B, C = (as_matrix(getattr(sys, key), key) for key in ("A", "B", "C"))
        D = as_matrix(np.atleast_2d(sys.D), "D")
        if np.any(D != 0):
            i, j = np.argwhere(D != 0)[0]
            raise InvalidParameterError(
                f"the {kind} has a direct feedthrough D != 0 (D[{i}, {j}] = {D[i, j]:g}); the paper's plant is "
                "y = C x with no D term. Remove D, or add a state that holds u if the feedthrough is real."
            )
        if name is None:
            name = getattr(sys, "name", "") or ""
        if _is_continuous(sys) and dt is not None:
            if delay is not None:
                raise InvalidParameterError(
                    f"the {kind} is continuous time: give its dead time as input_delay, in the time unit of dt, "
                    "not as delay (samples)."
                )
            return cls.from_continuous(A, B, C, dt, input_delay, name=name, description=description)
        _require_discrete_time(sys, kind)
        dt = _system_sample_time(sys, dt, kind)
        return cls(A, B, C, delay, input_delay=input_delay, dt=dt, name=name, description=description)

    @classmethod
    def from_continuous(
        cls, A, B, C, dt, input_delay=None, *, name: str = "", description: str = ""
    ) -> Plant:
        """A plant from a continuous-time model ``x' = A x + B u(t - tau)``, ``y = C x``, sampled at ``dt``.

        The inputs are held constant over each sample (zero-order hold,
        scipy's ``cont2discrete``). A dead time that is a multiple of ``dt``
        becomes that many samples; one that is not, ``tau = (m + f) dt`` with
        ``0 < f < 1``, is realised exactly by the modified z-transform (the
        held input splits into two parts acting on ``u(k-m)`` and
        ``u(k-m-1)``; one extra delay-line state for that input), see
        :mod:`perfect_control.core.continuous`. The state keeps the model's
        coordinates, ``x(k) = x(k dt)``, followed by the delay-line states.

        Parameters
        ----------
        A, B, C:
            The continuous-time matrices, shapes (n, n), (n, nu), (ny, n).
        dt:
            The sample time, > 0; the plant keeps it.
        input_delay:
            Dead time in the time unit of ``dt`` (MATLAB's ``InputDelay`` of a
            continuous-time model): ``None`` (none), one number, or one per input.
        """
        from .continuous import continuous_realisation

        model = cls(A, B, C)  # the shape and value checks, with the plant's own messages
        Az, Bz, Cz, d, structure = continuous_realisation(model.A, model.B, model.C, dt, input_delay)
        return cls._realised(Az, Bz, Cz, d, structure, name=name, description=description)

    @classmethod
    def from_transfer_function(
        cls,
        num,
        den,
        dt=None,
        continuous: bool = True,
        input_delay=None,
        io_delay=None,
        *,
        name: str = "",
        description: str = "",
    ) -> Plant:
        """A plant from a MIMO transfer-function matrix with dead times; slycot is not needed.

        Parameters
        ----------
        num, den:
            ``num[i][j]``, ``den[i][j]``: coefficient lists (highest power first,
            as python-control and scipy) of output ``i`` / input ``j``; a zero
            numerator is an absent element. Every element must be strictly
            proper (``D = 0``).
        dt:
            The sample time: the zero-order-hold discretisation step when
            ``continuous`` (required), else the sample time of the ``z``-domain
            matrix (optional, ``None`` = steps).
        continuous:
            ``True`` for ``G(s)``, ``False`` for ``G(z)``.
        input_delay, io_delay:
            Dead times per input (one number or ``nu``) and per element
            (``io_delay[i][j]``, ny x nu); they add up. In the time unit of
            ``dt`` when continuous, in samples when discrete (MATLAB's
            ``InputDelay`` / ``IODelay``). Dead times that are not multiples of
            ``dt`` are realised exactly (:meth:`from_continuous`).

        Notes
        -----
        The realisation (per-element canonical forms, reduced to a minimal
        one, dead times as the common delay and delay lines) is described in
        :mod:`perfect_control.core.transfer`.
        """
        from .transfer import transfer_realisation

        Az, Bz, Cz, d, structure = transfer_realisation(num, den, dt, continuous, input_delay, io_delay)
        return cls._realised(Az, Bz, Cz, d, structure, name=name, description=description)

    @classmethod
    def _realised(cls, A, B, C, delay, structure, *, name: str, description: str) -> Plant:
        plant = cls(A, B, C, delay, dt=structure.dt, name=name, description=description)
        plant._structure = structure
        return plant

    # ------------------------------------------------------ delay structure
    @property
    def structure(self) -> DelayStructure:
        """How the state was built: model states, delay-line states, per-channel dead times (in samples)."""
        if self._structure is not None:
            return self._structure
        return DelayStructure(
            n_model=self.n,
            delay_states=0,
            delay=self.delay,
            input_delays=(float(self.delay - 1),) * self.nu,
            io_delays=None,
            line_lengths=(0,) * self.nu,
            dt=self.dt,
            source="discrete-time state space",
        )

    @property
    def input_delay(self):
        """MATLAB's ``InputDelay`` in samples, per input: ``delay - 1`` plus each input's delay line."""
        return self.structure.input_delays

    def lift_state(self, x0, u_past=None) -> np.ndarray:
        """The realised state (length ``n``) of a model state (length ``structure.n_model``), delay lines at rest.

        ``u_past`` (optional) fills the delay lines: shape (longest line, nu),
        newest first, ``u(-d)`` first. A state already of length ``n`` is
        returned as it is.
        """
        return lift_state(self._structure, self.n, x0, u_past)

    # ------------------------------------------------------------------ sizes
    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

    def __repr__(self) -> str:
        label = f" {self.name!r}" if self.name else ""
        return f"<Plant{label}: n={self.n}, nu={self.nu}, ny={self.ny}, delay={self.delay}>"

    # --------------------------------------------------------- the predictor
    @cached_property
    def CB(self) -> np.ndarray:
        """The matrix ``M = C B`` (ny x nu) that the perfect control law inverts (inf where it overflows:
        the law and the diagnosis refuse it by name, so no numpy warning is printed)."""
        with np.errstate(over="ignore", invalid="ignore"):
            return read_only(self.C @ self.B)

    @cached_property
    def free_response_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, H)`` with ``f(k) = Phi x(k) + H vec(u_past)`` (eq. 21).

        ``Phi = C A^d`` (ny x n) and ``H = [C A B, C A^2 B, ..., C A^{d-1} B]``
        (ny x (d-1) nu), whose p-th block multiplies ``u(k-p) = u_past[p-1]``.
        """
        d = self.delay
        powers = [np.eye(self.n)]
        for _ in range(d):
            powers.append(powers[-1] @ self.A)
        Phi = self.C @ powers[d]
        H = np.hstack([self.C @ powers[p] @ self.B for p in range(1, d)]) if d > 1 else np.zeros((self.ny, 0))
        return read_only(Phi), read_only(H)

    def check_state(self, x, name: str = "x") -> np.ndarray:
        """Validate a state vector (length n, finite) and return it as floats."""
        return as_vector(x, name, self.n)

    def check_input(self, u, name: str = "u") -> np.ndarray:
        """Validate an input vector (length nu, finite) and return it as floats."""
        return as_vector(u, name, self.nu)

    def check_output(self, y, name: str = "y_ref") -> np.ndarray:
        """Validate an output-sized vector (length ny, finite) and return it as floats."""
        return as_vector(y, name, self.ny)

    def check_history(self, u_past, name: str = "u_past") -> np.ndarray:
        """Validate an input history of shape (d-1, nu), newest first; ``None`` means zeros."""
        return as_history(u_past, name, self.delay - 1, self.nu)

    def free_response(self, x, u_past=None) -> np.ndarray:
        """The free response ``f(k)`` of eq. (21): the output ``y(k+d)`` if ``u(k) = 0``.

        .. math::  f(k) = C \\Big( A^d x(k) + \\sum_{p=1}^{d-1} A^p B u(k-p) \\Big)

        so that ``y(k+d) = f(k) + C B u(k)``.
        """
        x = self.check_state(x)
        u_past = self.check_history(u_past)
        Phi, H = self.free_response_matrices
        return Phi @ x + H @ u_past.reshape(-1)

    # ------------------------------------------------------------- one step
    def step(self, x, u_delayed, disturbance=None) -> np.ndarray:
        """One step of the state equation: ``A x(k) + B u(k-d+1) [+ w(k)]``.

        ``u_delayed`` is the input that reaches the plant now, ``u(k-d+1)``;
        for ``d = 1`` it is ``u(k)`` itself.
        """
        x = self.check_state(x)
        u = self.check_input(u_delayed, "u_delayed")
        x_next = self.A @ x + self.B @ u
        if disturbance is not None:
            x_next = x_next + as_vector(disturbance, "disturbance", self.n)
        return x_next

    def output(self, x) -> np.ndarray:
        """The output ``y = C x``."""
        return self.C @ self.check_state(x)

    # ------------------------------------------------ augmented realisation
    def augmented(self) -> Plant:
        """The delay-free realisation on ``z(k) = [x(k); u(k-1); ...; u(k-d+1)]``.

        ``z(k+1) = A_z z(k) + B_z u(k)``, ``y(k) = C_z z(k)``, with state
        dimension ``n + (d-1) nu``::

            A_z = [[A, 0, ..., 0, B],      B_z = [[0],     C_z = [C, 0, ..., 0]
                   [0, 0, ..., 0, 0],             [I],
                   [0, I, ..., 0, 0],             [0],
                   ...                            ...
                   [0, 0, ..., I, 0]]             [0]]

        For ``d = 1`` this is the plant itself (with delay 1). The returned
        plant has delay 1 and the same input-output behaviour.
        """
        n, nu, d = self.n, self.nu, self.delay
        if d == 1:
            return Plant(self.A, self.B, self.C, 1, dt=self.dt, name=self.name, description=self.description)
        nz = n + (d - 1) * nu
        require_memory(
            augmented_bytes(n, nu, d),
            f"the augmented realisation of delay d = {d} (dense matrices of dimension n + (d-1) nu = {nz})",
            "Its closed loop and poles need a smaller delay; simulation and the law do not use it.",
        )
        Az = np.zeros((nz, nz))
        Az[:n, :n] = self.A
        Az[:n, n + (d - 2) * nu :] = self.B
        Az[n + nu :, n : nz - nu] = np.eye((d - 2) * nu)
        Bz = np.zeros((nz, nu))
        Bz[n : n + nu] = np.eye(nu)
        Cz = np.hstack([self.C, np.zeros((self.ny, (d - 1) * nu))])
        label = f"{self.name} (augmented)" if self.name else ""
        return Plant(Az, Bz, Cz, 1, dt=self.dt, name=label, description=self.description)

    def augmented_state(self, x, u_past=None) -> np.ndarray:
        """Stack ``z = [x; u(k-1); ...; u(k-d+1)]`` from a state and a history."""
        return np.concatenate([self.check_state(x), self.check_history(u_past).reshape(-1)])

    def diagnose(self, tol: float | None = None, inverse="pinv"):
        """Ranks, the rank case, the paper's theorem conditions, controllability and the law's closed loop.

        See :func:`perfect_control.core.diagnosis.diagnose`.
        """
        from .diagnosis import diagnose

        return diagnose(self, tol=tol, inverse=inverse)


def as_plant(value, name: str = "plant") -> Plant:
    """Return ``value`` if it is a :class:`Plant`; every public entry point checks its plant here.

    It lives here rather than in :mod:`perfect_control._validation` because
    this module imports that one.

    Raises
    ------
    InvalidTypeError
        ``value`` is not a :class:`Plant`.
    """
    if not isinstance(value, Plant):
        raise InvalidTypeError(f"{name} must be a perfect_control.Plant, got {type(value).__name__}.")
    return value


def _require_discrete_time(sys, kind: str) -> None:
    """Refuse continuous-time systems (scipy ``lti``, python-control ``dt = 0``) and unknown time bases."""
    dt = sys.dt
    hint = "Pass dt= (the sample time) to discretise it by zero-order hold, or discretise it first."
    module = type(sys).__module__.split(".")[0]
    if module == "scipy":
        from scipy import signal

        if not isinstance(sys, signal.dlti):
            raise InvalidParameterError(
                f"the {kind} is continuous time (scipy.signal.lti); the plant is discrete. {hint}"
            )
        return
    if dt is None:
        raise InvalidParameterError(
            f"the {kind} has an unspecified time base (dt = None); create it with dt=True or its sample time "
            "if it is discrete time."
        )
    if isinstance(dt, bool) and dt:
        return
    if dt == 0:
        raise InvalidParameterError(f"the {kind} is continuous time (dt = 0); the plant is discrete. {hint}")




def _is_continuous(sys) -> bool:
    """A scipy ``lti`` that is not a ``dlti``, or a python-control system with ``dt = 0``."""
    if type(sys).__module__.split(".")[0] == "scipy":
        from scipy import signal

        return not isinstance(sys, signal.dlti)
    dt = sys.dt
    return dt is not None and not isinstance(dt, bool) and dt == 0


def _system_sample_time(sys, dt, kind: str):
    """A discrete-time system's sample time (``None`` for python-control's ``dt = True``), checked against ``dt``."""
    own = sys.dt
    own = None if own is None or isinstance(own, bool) else float(own)
    if dt is None:
        return own
    dt = as_nonnegative_float(dt, "dt", positive=True)
    if own is not None and not np.isclose(own, dt, rtol=1e-12, atol=0.0):
        raise InvalidParameterError(
            f"dt = {dt:g} disagrees with the {kind}'s own sample time {own:g}; leave dt out for a discrete-time system."
        )
    return dt
