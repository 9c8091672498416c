"""Plant files: a plant, its initial state and its bounds in TOML or JSON.

A plant file holds the matrices of ``x(k+1) = A x(k) + B u(k-d+1)``,
``y = C x`` and the delay ``d``; the rest is optional::

    # my-plant.toml
    name = "my-plant"             # optional, default: the file name
    description = "..."           # optional
    delay = 2                     # required, integer >= 1
    A = [[0.4, -0.3], [0.2, -0.2]]
    B = [[0.5, -0.3, 0.8], [0.3, -0.4, 0.2]]
    C = [[0.1, -0.5], [0.1, -1.0], [0.4, 0.7]]
    x0 = [-4.0, 5.0]              # optional, default: zeros
    u_min = -1.0                  # optional bounds: a number or one per input,
    u_max = [1.0, inf, 2.0]       #   inf for no bound (du_min/du_max per input, y_min/y_max per output)

The same keys make a JSON object. :func:`load_plant` also accepts the
built-in names ``paper-a``, ``paper-b`` and ``paper-c``. Every problem with a
file is reported as one :class:`PlantFileError` line naming the file, the key
and what is wrong with it.
"""

from __future__ import annotations

import json
import numbers
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import as_real_array, as_vector
from ..core.examples import PAPER_EXAMPLES, paper_example, quadruple_tank
from ..core.plant import Plant
from ..errors import PerfectControlError
from .model_files import ARRAY_SUFFIXES, MODEL_KEYS, FieldProblem, is_model_data, plant_from_fields, read_array_file

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

__all__ = [
    "BUILTIN_PLANTS",
    "PlantFileError",
    "PlantSpec",
    "load_plant",
    "read_plant_file",
    "plant_to_toml",
    "plant_to_json",
]

#: The built-in quadruple tanks (ZOH at 5 s) and their operating points; they start at the operating point, x0 = 0.
_TANKS = {"quadruple-tank": "non-minimum-phase", "quadruple-tank-mp": "minimum-phase"}
#: Built-in plant names accepted wherever a plant file is.
BUILTIN_PLANTS: tuple[str, ...] = tuple(f"paper-{name.lower()}" for name in PAPER_EXAMPLES) + tuple(_TANKS)

_REQUIRED = ("A", "B", "C", "delay")
#: Bound keys and the size they are measured against.
_BOUND_KEYS = {"u_min": "nu", "u_max": "nu", "du_min": "nu", "du_max": "nu", "y_min": "ny", "y_max": "ny"}
_OPTIONAL = ("name", "description", "x0", *_BOUND_KEYS)
_SUFFIXES = (".toml", ".json")


class PlantFileError(PerfectControlError, ValueError):
    """A plant file is missing, malformed or describes an impossible plant.

    Attributes
    ----------
    path: the file as given.
    field: the key at fault, or ``None`` when the file as a whole is (unreadable, malformed).
    problem: what is wrong, in words.
    """

    def __init__(self, path: str | Path, field: str | None, problem: str) -> None:
        self.path = str(path)
        self.field = field
        self.problem = problem
        where = f"{self.path}: " if field is None else f"{self.path}: field '{field}': "
        super().__init__(where + problem)


@dataclass(frozen=True)
class PlantSpec:
    """What a plant file (or built-in name) describes.

    Attributes
    ----------
    plant: the validated :class:`~perfect_control.Plant`.
    x0: the initial state, length n (zeros when the file gives none).
    source: the file path, or the built-in name.
    u_min, u_max: input bounds, length nu, or ``None``.
    du_min, du_max: input-rate bounds ``u(k) - u(k-1)``, length nu, or ``None``.
    y_min, y_max: output bounds, length ny, or ``None``.
    """

    plant: Plant
    x0: np.ndarray
    source: str
    u_min: np.ndarray | None = None
    u_max: np.ndarray | None = None
    du_min: np.ndarray | None = None
    du_max: np.ndarray | None = None
    y_min: np.ndarray | None = None
    y_max: np.ndarray | None = None

    @property
    def name(self) -> str:
        """The plant's name."""
        return self.plant.name

    @property
    def bounds(self) -> dict[str, np.ndarray]:
        """The bounds that are set, as keyword arguments for ``OneStepQP`` / ``MPC``."""
        return {key: getattr(self, key) for key in _BOUND_KEYS if getattr(self, key) is not None}


# ---------------------------------------------------------------- reading
def load_plant(name_or_path: str | Path) -> PlantSpec:
    """A built-in plant (``paper-a``, ``paper-b``, ``paper-c``, ``quadruple-tank(-mp)``) or a plant file.

    An existing file wins over a built-in name of the same spelling.

    Raises
    ------
    PlantFileError
        If the name is neither a built-in plant nor a readable, valid plant file.
    """
    text = str(name_or_path)
    path = Path(text)
    if path.is_file():
        return read_plant_file(path)
    key = text.strip().lower()
    if key in BUILTIN_PLANTS:
        plant, x0 = (quadruple_tank(_TANKS[key]), None) if key in _TANKS else paper_example(key)
        x0 = np.zeros(plant.n) if x0 is None else x0
        x0.setflags(write=False)
        return PlantSpec(plant=plant, x0=x0, source=key)
    if path.is_dir():
        raise PlantFileError(text, None, "is a folder, not a plant file; name a .toml or .json file")
    if path.suffix.lower() in _SUFFIXES or path.parent != Path("."):
        raise PlantFileError(text, None, "no such file")
    raise PlantFileError(
        text,
        None,
        f"not a plant file (no such file) nor a built-in plant; built-in plants are {', '.join(BUILTIN_PLANTS)}",
    )


def read_plant_file(path: str | Path) -> PlantSpec:
    """Read and validate a ``.toml``, ``.json``, ``.mat`` or ``.npz`` plant file (see the module docstring).

    The keys ``dt``, ``input_delay``, ``continuous``, ``num``, ``den``,
    ``io_delay`` and the binary files are described in
    :mod:`perfect_control.io.model_files`.
    """
    path = Path(path)
    if path.suffix.lower() in ARRAY_SUFFIXES:
        try:
            return _model_spec(path, read_array_file(path))
        except FieldProblem as exc:
            raise PlantFileError(path, exc.field, exc.problem) from None
    data = _parse(path)
    if is_model_data(data):
        return _model_spec(path, data)
    unknown = sorted(set(data) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise PlantFileError(
            path,
            unknown[0],
            f"unknown key; a plant file has {', '.join(_REQUIRED)} and optionally {', '.join(_OPTIONAL)}",
        )
    for key in _REQUIRED:
        if key not in data:
            raise PlantFileError(path, key, f"missing; a plant file needs {', '.join(_REQUIRED)}")
    matrices = {key: _numbers(path, key, data[key], ndim=2) for key in ("A", "B", "C")}
    delay = data["delay"]
    if isinstance(delay, bool) or not isinstance(delay, numbers.Integral) or delay < 1:
        raise PlantFileError(path, "delay", f"must be an integer >= 1, got {delay!r}")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise PlantFileError(path, key, f"must be text, got {data[key]!r}")
    name = data.get("name", path.stem)
    try:
        plant = Plant(
            matrices["A"],
            matrices["B"],
            matrices["C"],
            delay,
            name=name,
            description=data.get("description", ""),
        )
    except PerfectControlError as exc:
        # Plant's messages begin with the name of the matrix at fault ("B must have shape ...").
        field = str(exc).split(" ", 1)[0]
        raise PlantFileError(path, field if field in _REQUIRED else None, str(exc)) from None
    return _spec(path, data, plant)


def _model_spec(path: Path, data: dict[str, Any]) -> PlantSpec:
    """A plant file with any of the keys of :mod:`perfect_control.io.model_files`."""
    allowed = ("A", "B", "C", "delay", *MODEL_KEYS, *_OPTIONAL)
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise PlantFileError(path, unknown[0], f"unknown key; a plant file has the keys {', '.join(allowed)}")
    fields = dict(data)
    for key in ("A", "B", "C"):
        if key in fields:
            fields[key] = _numbers(path, key, fields[key], ndim=2)
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise PlantFileError(path, key, f"must be text, got {data[key]!r}")
    try:
        plant = plant_from_fields(fields, data.get("name", path.stem), data.get("description", ""))
    except FieldProblem as exc:
        raise PlantFileError(path, exc.field, exc.problem) from None
    return _spec(path, data, plant)


def _spec(path: Path, data: dict[str, Any], plant: Plant) -> PlantSpec:
    """The file's ``x0`` (the model's state, lifted, or the realised one) and bounds, checked against ``plant``."""
    sizes = {"n": plant.n, "nu": plant.nu, "ny": plant.ny}
    x0 = np.zeros(plant.n)
    if "x0" in data:
        given = data["x0"]
        model = plant.structure.n_model
        size = model if isinstance(given, list) and len(given) == model != plant.n else plant.n
        x0 = plant.lift_state(_vector(path, "x0", given, "n" if size == plant.n else "the model's n", size))
    x0.setflags(write=False)
    bounds = {
        key: _vector(path, key, data[key], size, sizes[size], bound=True)
        for key, size in _BOUND_KEYS.items()
        if key in data
    }
    for low, high in (("u_min", "u_max"), ("du_min", "du_max"), ("y_min", "y_max")):
        if low in bounds and high in bounds and np.any(bounds[low] > bounds[high]):
            i = int(np.argmax(bounds[low] > bounds[high]))
            raise PlantFileError(
                path, low, f"entry {i} is {bounds[low][i]:g}, above {high}[{i}] = {bounds[high][i]:g}; swap them"
            )
    return PlantSpec(plant=plant, x0=x0, source=str(path), **bounds)


def _parse(path: Path) -> dict[str, Any]:
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise PlantFileError(path, None, f"unknown plant file type {suffix or '(none)'!r}; use .toml or .json")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlantFileError(path, None, "no such file") from None
    except IsADirectoryError:
        raise PlantFileError(path, None, "is a folder, not a plant file; name a .toml or .json file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlantFileError(path, None, f"cannot be read ({exc})") from None
    try:
        data = tomllib.loads(text) if suffix == ".toml" else json.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PlantFileError(path, None, f"malformed TOML: {exc}") from None
    except json.JSONDecodeError as exc:
        raise PlantFileError(path, None, f"malformed JSON: {exc}") from None
    except RecursionError:
        raise PlantFileError(
            path, None, "nested too deeply to read; a plant file holds numbers and lists of rows of numbers"
        ) from None
    if not isinstance(data, dict):
        raise PlantFileError(
            path, None, f"must hold a JSON object with keys A, B, C, delay, got a {type(data).__name__}"
        )
    return data


def _first_non_number(value: Any, index: tuple[int, ...] = (), ndim: int = 2) -> tuple[tuple[int, ...], Any] | None:
    """The index and value of the first entry of a nested list that is not a real number.

    Lists nested deeper than ``ndim`` are such entries, so the recursion never goes deeper than ``ndim``.
    """
    if isinstance(value, list) and len(index) < ndim:
        for i, item in enumerate(value):
            found = _first_non_number(item, (*index, i), ndim)
            if found is not None:
                return found
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return index, value
    return None


def _show(value: Any, limit: int = 200) -> str:
    """``repr(value)``, cut at ``limit`` characters; a list or mapping nested too deeply to print is named."""
    if isinstance(value, (list, dict)) and value:
        first = next(iter(value.values() if isinstance(value, dict) else value))
        if isinstance(first, (list, dict)):
            return f"a nested {'list' if isinstance(value, list) else 'table'}"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _numbers(path: Path, key: str, value: Any, ndim: int) -> np.ndarray:
    """A nested list of numbers as an array, with the file's own words for what is wrong."""
    shape_words = "a list of rows, e.g. [[1.0, 0.0], [0.0, 1.0]]" if ndim == 2 else "a list of numbers"
    if not isinstance(value, list):
        raise PlantFileError(path, key, f"must be {shape_words}, got {_show(value)}")
    bad = _first_non_number(value, ndim=ndim)
    if bad is not None:
        index, item = bad
        where = "".join(f"[{i}]" for i in index)
        raise PlantFileError(path, key, f"entry {key}{where} is {_show(item)}, not a number")
    if ndim == 2:
        if not value or not all(isinstance(row, list) for row in value):
            raise PlantFileError(path, key, f"must be {shape_words}, got {value!r}")
        lengths = [len(row) for row in value]
        if len(set(lengths)) != 1:
            i = next(i for i, n in enumerate(lengths) if n != lengths[0])
            raise PlantFileError(
                path, key, f"row {i} has {lengths[i]} entries but row 0 has {lengths[0]}; every row needs the same"
            )
    try:
        return as_real_array(value, key)
    except PerfectControlError as exc:
        raise PlantFileError(path, key, str(exc)) from None


def _vector(path: Path, key: str, value: Any, size_name: str, size: int, bound: bool = False) -> np.ndarray:
    """A vector of ``size`` numbers; a bound may also be one number for all, and ``±inf`` for no bound."""
    if bound and isinstance(value, numbers.Real) and not isinstance(value, bool):
        value = [value] * size
    arr = _numbers(path, key, value, ndim=1)
    try:
        # inf is a missing side of a bound; the shape and NaN checks are the same as for any vector
        checked = as_vector(np.where(np.isinf(arr), 0.0, arr) if bound else arr, key, size)
    except PerfectControlError as exc:
        scalar = "a number or " if bound else ""
        raise PlantFileError(path, key, f"must be {scalar}a list of {size_name} = {size} numbers ({exc})") from None
    out = arr.reshape(size).astype(float) if bound else np.array(checked, dtype=float)
    wrong = np.inf if key.endswith("_min") else -np.inf  # a lower bound of +inf admits no value, as an upper -inf
    if bound and (out == wrong).any():
        i = int(np.flatnonzero(out == wrong)[0])
        absent = "-inf" if wrong > 0 else "inf"
        raise PlantFileError(
            path,
            key,
            f"entry {i} is {'+inf' if wrong > 0 else '-inf'}, which no value can satisfy; "
            f"for no bound write {absent} or leave {key} out",
        )
    out.setflags(write=False)
    return out


# ---------------------------------------------------------------- writing
def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1:
        return "[" + ", ".join(repr(float(v)) for v in arr) + "]"
    rows = ",\n    ".join(_toml_value(row) for row in arr)
    return "[\n    " + rows + ",\n]"


def _plant_dict(spec: PlantSpec) -> dict[str, Any]:
    p = spec.plant
    data: dict[str, Any] = {"name": p.name}
    if p.description:
        data["description"] = p.description
    data.update(delay=p.delay, A=p.A.tolist(), B=p.B.tolist(), C=p.C.tolist(), x0=np.asarray(spec.x0).tolist())
    if p.dt is not None:
        data["dt"] = p.dt
    data.update({key: value.tolist() for key, value in spec.bounds.items()})
    return data


def plant_to_toml(spec: PlantSpec) -> str:
    """The plant file of ``spec`` as TOML text; :func:`read_plant_file` reads it back exactly."""
    lines = ["# perfect-control plant file: x(k+1) = A x(k) + B u(k-d+1), y = C x, d = delay"]
    for key, value in _plant_dict(spec).items():
        lines.append(f"{key} = {value!r}" if key in ("delay", "dt") else f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def plant_to_json(spec: PlantSpec) -> str:
    """The plant file of ``spec`` as JSON text; :func:`read_plant_file` reads it back exactly."""
    return json.dumps(_plant_dict(spec), indent=2) + "\n"
