"""The plant-file keys beyond ``A, B, C, delay``: sample time, dead times, continuous time, transfer functions.

Plant files (:mod:`perfect_control.io.plant_files`) may also hold::

    dt = 0.5                  # the sample time (time unit of your choice); figures and tables use it
    input_delay = [0, 2]      # MATLAB's InputDelay per input (or one number): samples for a discrete-time
                              #   plant (d = m + 1), the time unit of dt for a continuous one
    continuous = true         # A, B, C (or num, den) are continuous time: sampled by zero-order hold at dt

    # a transfer-function matrix instead of A, B, C: num[i][j] / den[i][j] of output i / input j,
    # coefficients highest power first; io_delay[i][j] the dead time of each element
    num = [[[12.8], [-18.9]], [[6.6], [-19.4]]]
    den = [[[16.7, 1.0], [21.0, 1.0]], [[10.9, 1.0], [14.4, 1.0]]]
    io_delay = [[1.0, 3.0], [7.0, 3.0]]

``.mat`` files hold the variables a MATLAB user saves from a state-space
model, ``[A, B, C, D] = ssdata(sys); Ts = sys.Ts; InputDelay = sys.InputDelay;
save plant.mat A B C D Ts InputDelay`` (``D`` must be zero; ``Ts = 0`` is
continuous time and then needs a variable ``dt``, the sample time to
discretise with; ``Ts = -1``, MATLAB's unspecified sample time, is steps).
``.npz`` files (``numpy.savez``) hold the same names, or the plant-file keys
(``A, B, C, delay, input_delay, dt, continuous, x0``, bounds).
"""

from __future__ import annotations

import numbers
from pathlib import Path
from typing import Any

import numpy as np

from ..core.plant import Plant
from ..errors import PerfectControlError

__all__ = ["MODEL_KEYS", "ARRAY_SUFFIXES", "FieldProblem", "is_model_data", "read_array_file", "plant_from_fields"]

#: Keys that make a plant file one of this module's.
MODEL_KEYS = ("dt", "input_delay", "continuous", "num", "den", "io_delay")
#: Binary plant files.
ARRAY_SUFFIXES = (".mat", ".npz")
_FIELDS = ("A", "B", "C", "D", "delay", *MODEL_KEYS, "Ts", "InputDelay", "x0")


class FieldProblem(Exception):
    """A problem with one key of a plant file (``field`` is ``None`` for the file as a whole)."""

    def __init__(self, field: str | None, problem: str) -> None:
        super().__init__(problem)
        self.field, self.problem = field, problem


def is_model_data(data: dict[str, Any]) -> bool:
    """Whether a parsed plant file uses any of :data:`MODEL_KEYS`."""
    return any(key in data for key in MODEL_KEYS)


def _field_of(message: str) -> str | None:
    """The key a package error names first (``"input_delay[1] must ..."`` -> ``input_delay``)."""
    head = message.split(" ", 1)[0].split("[", 1)[0].rstrip(":,")
    return head if head in _FIELDS else None


def plant_from_fields(data: dict[str, Any], name: str, description: str) -> Plant:
    """The plant a plant file's keys describe (state space or transfer functions, discrete or continuous)."""
    continuous = data.get("continuous", "num" in data or "den" in data)
    if not isinstance(continuous, (bool, np.bool_)):
        raise FieldProblem("continuous", f"must be true or false, got {continuous!r}")
    dt = data.get("dt")
    if dt is not None and (isinstance(dt, bool) or not isinstance(dt, numbers.Real)):
        raise FieldProblem("dt", f"must be a number > 0 (the sample time), got {dt!r}")
    try:
        if "num" in data or "den" in data:
            for key in ("num", "den"):
                if key not in data:
                    raise FieldProblem(key, "missing; a transfer-function plant file needs num and den")
            for key in ("A", "B", "C", "delay"):
                if key in data:
                    raise FieldProblem(key, "not allowed next to num and den; give A, B, C or num, den")
            return Plant.from_transfer_function(
                data["num"],
                data["den"],
                dt,
                continuous=bool(continuous),
                input_delay=data.get("input_delay"),
                io_delay=data.get("io_delay"),
                name=name,
                description=description,
            )
        for key in ("A", "B", "C"):
            if key not in data:
                raise FieldProblem(key, "missing; a plant file needs A, B, C (or num, den for transfer functions)")
        if "io_delay" in data:
            raise FieldProblem("io_delay", "only for transfer-function plant files (num, den); use input_delay")
        if continuous:
            if dt is None:
                raise FieldProblem("dt", "missing; a continuous-time plant needs dt, the sample time to discretise")
            if "delay" in data:
                raise FieldProblem(
                    "delay", "not for a continuous-time plant; give the dead time as input_delay, in the unit of dt"
                )
            return Plant.from_continuous(
                data["A"], data["B"], data["C"], dt, data.get("input_delay"), name=name, description=description
            )
        return Plant(
            data["A"],
            data["B"],
            data["C"],
            data.get("delay"),
            input_delay=data.get("input_delay"),
            dt=dt,
            name=name,
            description=description,
        )
    except PerfectControlError as exc:
        raise FieldProblem(_field_of(str(exc)), str(exc)) from None


def _plain(value: np.ndarray) -> Any:
    """A loaded array as the plant-file value: a number, a list, or a list of rows."""
    arr = np.asarray(value)
    if arr.dtype.kind in "US":
        return str(arr.reshape(-1)[0]) if arr.size else ""
    if arr.dtype.kind not in "biuf":
        raise FieldProblem(None, f"holds a variable of type {arr.dtype} that is not numbers")
    arr = arr.astype(float)
    return float(arr.reshape(-1)[0]) if arr.size == 1 and arr.ndim <= 2 and arr.shape[-1:] != (0,) else arr.tolist()


def read_array_file(path: Path) -> dict[str, Any]:
    """A ``.mat`` or ``.npz`` plant file as plant-file keys (MATLAB's names translated)."""
    suffix = path.suffix.lower()
    if not path.is_file():
        raise FieldProblem(None, "no such file")
    try:
        if suffix == ".mat":
            from scipy.io import loadmat

            raw = {k: v for k, v in loadmat(str(path)).items() if not k.startswith("__")}
        else:
            with np.load(path, allow_pickle=False) as archive:
                raw = {k: archive[k] for k in archive.files}
    except (OSError, ValueError, NotImplementedError) as exc:
        raise FieldProblem(None, f"cannot be read as a {suffix} file ({exc})") from None
    data = {key: _plain(value) for key, value in raw.items()}
    for key in ("A", "B", "C"):  # MATLAB saves a 1 x 1 matrix as a number; keep matrices 2-D
        if key in data and not isinstance(data[key], list):
            data[key] = [[data[key]]]
        elif key in data and data[key] and not isinstance(data[key][0], list):
            data[key] = [data[key]] if key != "B" else [[v] for v in data[key]]
    if "D" in data:
        D = np.atleast_2d(np.asarray(data.pop("D"), dtype=float))
        if np.any(D != 0):
            i, j = np.argwhere(D != 0)[0]
            raise FieldProblem(
                "D", f"D[{i}, {j}] = {D[i, j]:g} != 0: the paper's plant y = C x has no direct feedthrough"
            )
    if "Ts" in data:
        Ts = data.pop("Ts")
        if not isinstance(Ts, float):
            raise FieldProblem("Ts", f"must be one number (MATLAB's sample time), got {Ts!r}")
        if Ts == 0:
            data["continuous"] = True
            if "dt" not in data:
                raise FieldProblem(
                    "Ts", "is 0 (continuous time): save a variable dt too, the sample time to discretise with"
                )
        elif Ts > 0:
            if "dt" in data and data["dt"] != Ts:
                raise FieldProblem("dt", f"= {data['dt']:g} disagrees with Ts = {Ts:g} of a discrete-time model")
            data["dt"] = Ts
        elif Ts != -1:
            raise FieldProblem("Ts", f"must be > 0, 0 (continuous) or -1 (unspecified), got {Ts:g}")
    if "InputDelay" in data:
        if "input_delay" in data:
            raise FieldProblem("InputDelay", "give InputDelay or input_delay, not both")
        delay = data.pop("InputDelay")
        data["input_delay"] = delay if isinstance(delay, float) else np.ravel(delay).tolist()
    for key in ("delay",):
        if isinstance(data.get(key), float) and data[key] == int(data[key]):
            data[key] = int(data[key])
        elif isinstance(data.get(key), list):
            data[key] = [int(v) if v == int(v) else v for v in np.ravel(data[key])]
    if isinstance(data.get("continuous"), float):
        data["continuous"] = bool(data["continuous"])
    for key in ("x0", "input_delay", "u_min", "u_max", "du_min", "du_max", "y_min", "y_max"):
        if isinstance(data.get(key), list):
            data[key] = np.ravel(data[key]).tolist()
    if isinstance(data.get("x0"), float):
        data["x0"] = [data["x0"]]
    return data
