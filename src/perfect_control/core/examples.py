"""The three plants of the paper's Section V (Feliks & Hunek, IEEE Access 2020), and the quadruple tank.

All three share ``A`` and have ``n = 2``, ``rank B = rank C = 2`` and
``rank CB = 2 < min(nu, ny)``: non-full rank, yet deadbeat for ``y_ref = 0``
by Theorems 2 and 4.

- ``"A"``: nu = 3 < ny = 4, d = 1 (Figs. 1-2), x0 = [8, -6].
- ``"B"``: nu = ny = 3, d = 2 (Figs. 3-4), x0 = [-4, 5].
- ``"C"``: nu = 4 > ny = 3, d = 3 (Figs. 5-6), x0 = [8, -6].

:func:`quadruple_tank` is a third-party plant: Johansson's laboratory process
(IEEE Trans. Control Syst. Technol. 8(3), 2000), whose operating point decides
whether it has a transmission zero outside the unit circle.
"""

from __future__ import annotations

import numpy as np

from ..errors import InvalidParameterError
from .plant import Plant

__all__ = ["PAPER_EXAMPLES", "QUADRUPLE_TANK_POINTS", "paper_example", "quadruple_tank"]

_A = [[0.4, -0.3], [0.2, -0.2]]
_B_AB = [[0.5, -0.3, 0.8], [0.3, -0.4, 0.2]]
_C_BC = [[0.1, -0.5], [0.1, -1.0], [0.4, 0.7]]

_DATA = {
    "A": dict(
        B=_B_AB,
        C=_C_BC + [[-1.4, 0.9]],
        delay=1,
        x0=[8.0, -6.0],
        description="Section V.A: nu = 3 < ny = 4, delay d = 1, rank CB = 2 (non-full rank).",
    ),
    "B": dict(
        B=_B_AB,
        C=_C_BC,
        delay=2,
        x0=[-4.0, 5.0],
        description="Section V.B: nu = ny = 3, delay d = 2, rank CB = 2 (non-full rank).",
    ),
    "C": dict(
        B=[[0.5, -0.3, 2.8, 0.1], [1.3, -1.4, 0.2, -0.5]],
        C=_C_BC,
        delay=3,
        x0=[8.0, -6.0],
        description="Section V.C: nu = 4 > ny = 3, delay d = 3, rank CB = 2 (non-full rank).",
    ),
}

#: The names of the paper's examples, ``("A", "B", "C")`` (Section V), as :func:`paper_example` takes them.
PAPER_EXAMPLES: tuple[str, ...] = tuple(_DATA)


def paper_example(name: str) -> tuple[Plant, np.ndarray]:
    """The plant and initial state of the paper's example ``"A"``, ``"B"`` or ``"C"``.

    Returns ``(plant, x0)``; ``plant.description`` says which case it is.
    Also accepts ``"paper-a"`` style names, in any case.
    """
    key = str(name).strip().upper().removeprefix("PAPER-").removeprefix("PAPER_")
    if key not in _DATA:
        raise InvalidParameterError(f"unknown paper example {name!r}; choose one of {', '.join(PAPER_EXAMPLES)}.")
    data = _DATA[key]
    plant = Plant(_A, data["B"], data["C"], data["delay"], name=f"paper-{key.lower()}", description=data["description"])
    return plant, np.array(data["x0"])


#: Johansson's linearised quadruple tank (2000, Section 3), pump voltages to the lower levels, as transfer
#: functions ``num / den`` (highest power first, time in seconds): ``G11 = c1 / (T1 s + 1)``, ``G12 = c /
#: ((T3 s + 1)(T1 s + 1))``, ``G21 = c / ((T4 s + 1)(T2 s + 1))``, ``G22 = c2 / (T2 s + 1)`` at the operating
#: points P- (minimum phase, gamma1 = 0.70, gamma2 = 0.60) and P+ (non-minimum phase, gamma1 = 0.43, gamma2 = 0.34).
QUADRUPLE_TANK_POINTS: dict[str, dict[str, list]] = {
    "minimum-phase": {
        "num": [[[2.6], [1.5]], [[1.4], [2.8]]],
        "den": [[[62.0, 1.0], [1426.0, 85.0, 1.0]], [[2700.0, 120.0, 1.0], [90.0, 1.0]]],
    },
    "non-minimum-phase": {
        "num": [[[1.5], [2.5]], [[2.5], [1.6]]],
        "den": [[[63.0, 1.0], [2457.0, 102.0, 1.0]], [[5096.0, 147.0, 1.0], [91.0, 1.0]]],
    },
}


def quadruple_tank(operating_point: str = "non-minimum-phase", dt: float = 5.0) -> Plant:
    """Johansson's quadruple tank at an operating point, sampled by zero-order hold every ``dt`` seconds.

    The 2 x 2 transfer matrix of :data:`QUADRUPLE_TANK_POINTS` realised
    minimally (four states, ``d = 1``) by
    :meth:`~perfect_control.Plant.from_transfer_function`. At the
    non-minimum-phase point P+ the sampled plant has a transmission zero at
    about 1.067 for ``dt = 5``: the law's loop has that pole whatever the
    inverse (``C B`` is square), and its input grows while its output is
    exact.

    Parameters
    ----------
    operating_point:
        ``"non-minimum-phase"`` (P+, default) or ``"minimum-phase"`` (P-).
    dt:
        Sample time in seconds (> 0).

    Examples
    --------
    >>> from perfect_control import quadruple_tank
    >>> round(quadruple_tank().diagnose().spectral_radius, 4)
    1.0673
    """
    if operating_point not in QUADRUPLE_TANK_POINTS:
        raise InvalidParameterError(
            f"quadruple_tank: operating_point must be one of {', '.join(map(repr, QUADRUPLE_TANK_POINTS))}, "
            f"got {operating_point!r}."
        )
    data = QUADRUPLE_TANK_POINTS[operating_point]
    short = "nmp" if operating_point == "non-minimum-phase" else "mp"
    return Plant.from_transfer_function(
        data["num"],
        data["den"],
        dt,
        name=f"quadruple-tank-{short}",
        description=f"Johansson's quadruple tank, {operating_point} point, ZOH at {dt:g} s",
    )
