"""The three plants of the paper's Section V (Feliks & Hunek, IEEE Access 2020).

All three share ``A`` and have ``n = 2``, ``rank B = rank C = 2`` and
``rank CB = 2 < min(nu, ny)``: non-full rank, yet deadbeat for ``y_ref = 0``
by Theorems 2 and 4.

- ``"A"``: nu = 3 < ny = 4, d = 1 (Figs. 1-2), x0 = [8, -6].
- ``"B"``: nu = ny = 3, d = 2 (Figs. 3-4), x0 = [-4, 5].
- ``"C"``: nu = 4 > ny = 3, d = 3 (Figs. 5-6), x0 = [8, -6].
"""

from __future__ import annotations

import numpy as np

from ..errors import InvalidParameterError
from .plant import Plant

__all__ = ["PAPER_EXAMPLES", "paper_example"]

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
