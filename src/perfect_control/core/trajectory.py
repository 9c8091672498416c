"""The record of a closed loop: :class:`Trajectory` (one run) and :class:`BatchTrajectory` (many).

Arrays are time-major: ``x`` (steps+1, n), ``u`` (steps, nu), ``y`` and ``y_ref`` (steps+1, ny), the
input history ``u_history`` (d-1, nu) newest first; ``t = k dt`` when the plant has a sample time.
:func:`trajectory_columns` and :func:`trajectory_table` are the table every file format writes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Trajectory", "BatchTrajectory", "trajectory_columns", "trajectory_table"]


@dataclass(frozen=True)
class Trajectory:
    """A closed-loop run, time-major.

    Attributes
    ----------
    x: (steps+1, n)
        States ``x(0) ... x(steps)``.
    u: (steps, nu)
        Inputs ``u(0) ... u(steps-1)`` as the controller issued them (each
        reaches the plant ``d-1`` steps later).
    y: (steps+1, ny)
        Outputs ``y(k) = C x(k)``.
    y_ref: (steps+1, ny)
        The reference at each time ``k``, aligned with ``y``; at step k the
        controller was given ``y_ref(k+d)``.
    u_history: (d-1, nu)
        Inputs before the start, newest first (``u(-1)`` first).
    delay:
        The plant's delay d.
    dt:
        The plant's sample time, or ``None`` (time in steps).
    y_measured: (steps+1, ny) or None
        With measurement noise: what an output-feedback controller measured,
        ``y + v``; ``None`` otherwise.
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    u_history: np.ndarray
    delay: int
    dt: float | None = None
    y_measured: np.ndarray | None = None

    @property
    def t(self) -> np.ndarray:
        """The times of ``x`` and ``y``: ``k * dt``, or ``k`` when ``dt`` is ``None``."""
        k = np.arange(self.steps + 1)
        return k * self.dt if self.dt is not None else k

    @property
    def steps(self) -> int:
        """Number of control steps."""
        return self.u.shape[0]

    @property
    def time(self) -> np.ndarray:
        """The time indices ``k = 0, 1, ..., steps`` of ``x`` and ``y``."""
        return np.arange(self.steps + 1)

    @property
    def output_error(self) -> np.ndarray:
        """``y(k) - y_ref(k)``, shape (steps+1, ny)."""
        return self.y - self.y_ref

    def to_pandas(self):
        """The run as a ``pandas.DataFrame`` indexed by ``k``, columns ``x1.., u1.., y1.., y_ref1..``.

        ``u`` is NaN in the last row (``u(steps)`` is never computed). Needs
        pandas (``pip install pandas``); the columns are those of
        :func:`trajectory_table`, as in the CSV files of :mod:`perfect_control.io.results`.
        """
        try:
            import pandas as pd
        except ImportError:
            raise ImportError(
                "Trajectory.to_pandas() needs pandas, which is not installed; install it with `pip install pandas`."
            ) from None
        columns, table = trajectory_table(self)
        frame = pd.DataFrame(table[:, 1:], columns=columns[1:], index=pd.RangeIndex(self.steps + 1, name="k"))
        return frame


def trajectory_columns(n: int, nu: int, ny: int, *, time: bool = False) -> list[str]:
    """The column names ``k, x1.., u1.., y1.., y_ref1..`` for the given sizes (``k, t, x1..`` with ``time``)."""
    return (
        ["k"]
        + (["t"] if time else [])
        + [f"x{i + 1}" for i in range(n)]
        + [f"u{i + 1}" for i in range(nu)]
        + [f"y{i + 1}" for i in range(ny)]
        + [f"y_ref{i + 1}" for i in range(ny)]
    )


def trajectory_table(traj: Trajectory) -> tuple[list[str], np.ndarray]:
    """``(columns, table)``: the trajectory as one float table of shape (steps+1, columns).

    One row per time ``k = 0 ... steps``, columns :func:`trajectory_columns`,
    with a ``t = k dt`` column after ``k`` when the trajectory has a sample time.
    The ``u`` cells of the last row (``u(steps)`` is never computed) are NaN.
    """
    u = np.vstack([traj.u, np.full((1, traj.u.shape[1]), np.nan)])
    timed = getattr(traj, "dt", None) is not None
    times = [traj.time[:, None].astype(float)] + ([traj.t[:, None]] if timed else [])
    table = np.hstack([*times, traj.x, u, traj.y, traj.y_ref])
    return trajectory_columns(traj.x.shape[1], traj.u.shape[1], traj.y.shape[1], time=timed), table


@dataclass(frozen=True)
class BatchTrajectory:
    """Closed-loop runs from many initial states at once, batch-major then time-major.

    ``x`` (batch, steps+1, n), ``u`` (batch, steps, nu), ``y`` (batch, steps+1, ny),
    ``y_ref`` (steps+1, ny) shared by the batch. ``run(i)`` is run i as a
    :class:`Trajectory`.
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    u_history: np.ndarray
    delay: int
    dt: float | None = None

    @property
    def batch_size(self) -> int:
        return self.x.shape[0]

    def run(self, i: int) -> Trajectory:
        """Run ``i`` of the batch as an ordinary :class:`Trajectory`."""
        return Trajectory(self.x[i], self.u[i], self.y[i], self.y_ref, self.u_history[i], self.delay, self.dt)
