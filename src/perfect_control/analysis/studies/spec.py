"""A study as data: plant sources x controllers x scenarios x seeds, expanded into cells.

A study is a mapping (read from a TOML file by :func:`load_study`, or built in
Python and given to :meth:`Study.from_dict`) with four lists and a header::

    [study]
    name = "rank-deficient"
    seeds = [0]                 # one cell per seed (the scenario's random draws)
    steps = 20                  # default length of a closed loop

    [[plants]]                  # random family, built-in example or plant file
    kind = "random"
    family = "rank_deficient"   # "random" | "theorem" | "rank_deficient"
    count = 500
    seed = 2026
    n = [2, 4]                  # an integer, or [lo, hi] drawn per plant (inclusive)
    nu = [2, 4]
    ny = [2, 4]
    delay = [1, 3]
    spectral_radius = [0.5, 1.1]  # of A; a number or [lo, hi] drawn uniformly

    [[controllers]]
    kind = "mpc"                # "law" | "qp" | "mpc"
    horizon = [2, 5, 10]        # a sweep: one controller per value
    R = 1e-3

    [[scenarios]]
    name = "mismatch"
    mismatch = [0.0, 0.05]      # a sweep: one scenario per value

Sweeps: in a controller, ``horizon``, ``solver``, ``formulation`` and ``inverse``
may be lists (the grid of all combinations); in a scenario, ``mismatch``,
``noise`` and ``disturbance``. Every other list is a value (a bound per input,
an initial state).

Each cell is one plant, one controller, one scenario and one seed, written
out in full as a plain JSON-able mapping (its *definition*); its id is a hash
of that definition (:func:`cell_id`), so the same cell has the same id in every
run and in every study that contains it. A plant file enters the definition by
its content hash and file name (where it lies is kept beside, not hashed).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import InvalidParameterError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "StudyError",
    "Study",
    "Cell",
    "load_study",
    "cell_id",
    "canonical_json",
    "controller_label",
    "FAMILIES",
    "CONTROLLER_KINDS",
]

FAMILIES = ("random", "theorem", "rank_deficient")
CONTROLLER_KINDS = ("law", "qp", "mpc")
PLANT_KINDS = ("random", "example", "file")
MODES = ("closed-loop", "states")

_CONTROLLER_SWEEPS = ("horizon", "solver", "formulation", "inverse")
_SCENARIO_SWEEPS = ("mismatch", "noise", "disturbance")

#: The fields each kind accepts, with their defaults (``None``: left to the package's own default).
_CONTROLLER_FIELDS: dict[str, dict[str, Any]] = {
    "law": {"inverse": "pinv"},
    "qp": {"formulation": "min-norm", "solver": "osqp", "u_min": None, "u_max": None, "eps": None},
    "mpc": {
        "horizon": None,
        "Q": None,
        "R": None,
        "R_delta": None,
        "u_min": None,
        "u_max": None,
        "du_min": None,
        "du_max": None,
        "y_min": None,
        "y_max": None,
        "formulation": "auto",
        "solver": "osqp",
    },
}
_SCENARIO_FIELDS: dict[str, Any] = {
    "name": None,
    "mode": "closed-loop",
    "steps": None,
    "x0": "random",
    "x0_scale": 1.0,
    "y_ref": 0.0,
    "y_ref_scale": 1.0,
    "disturbance": 0.0,
    "noise": 0.0,
    "mismatch": 0.0,
    "states": 20,
    "settle_tol": 1e-6,
}
_RANDOM_FIELDS = ("family", "count", "seed", "n", "nu", "ny", "delay", "spectral_radius", "rank", "rank_B", "rank_C")


class StudyError(InvalidParameterError):
    """A study definition that cannot be run: names the file, the field and the problem."""

    def __init__(self, where: str, message: str, source: str | None = None) -> None:
        self.where, self.source = where, source
        prefix = f"{source}: " if source else ""
        field_name = "" if where.startswith("<") else f"field {where!r}: "
        super().__init__(f"{prefix}{field_name}{message}")


def canonical_json(value: Any) -> str:
    """The one JSON text of a definition: sorted keys, no spaces, floats as Python writes them."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True)


def cell_id(definition: Mapping[str, Any]) -> str:
    """A stable id: the first 16 hex digits of SHA-256 of the definition's canonical JSON.

    A plant file's ``path`` is left out (the content hash stands for the file).
    """
    plant = {k: v for k, v in definition["plant"].items() if k != "path"}
    return hashlib.sha256(canonical_json({**definition, "plant": plant}).encode()).hexdigest()[:16]


def controller_label(c: Mapping[str, Any]) -> str:
    """A short readable name: ``law``, ``qp:min-norm:osqp``, ``mpc:10:osqp`` (``name`` wins when given)."""
    if c.get("name"):
        return str(c["name"])
    if c["kind"] == "law":
        return "law" if c.get("inverse", "pinv") == "pinv" else f"law:{c['inverse']}"
    if c["kind"] == "qp":
        return f"qp:{c['formulation']}:{c['solver']}"
    return f"mpc:{c['horizon']}:{c['solver']}"


@dataclass(frozen=True)
class Cell:
    """One closed loop (or per-state comparison) of a study: its id and its full definition."""

    id: str
    definition: dict[str, Any]

    @property
    def plant_key(self) -> str:
        """The canonical JSON of the plant definition: cells of one plant share it (and the cache)."""
        return canonical_json(self.definition["plant"])


@dataclass
class Study:
    """A study: the header, the plant sources, controllers and scenarios, expanded on demand.

    Build it with :meth:`from_dict` (a mapping as a TOML file holds it) or :func:`load_study`.
    :meth:`cells` lists every cell, plant-major (all cells of one plant follow each other, so
    a batch of neighbouring cells reuses one plant's controllers).
    """

    name: str
    plants: list[dict[str, Any]]
    controllers: list[dict[str, Any]]
    scenarios: list[dict[str, Any]]
    seeds: list[int]
    steps: int = 20
    tolerances: dict[str, float] = field(default_factory=dict)
    source: str | None = None
    text: str = ""

    # ------------------------------------------------------------ reading
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base_dir: str | Path | None = None, source: str | None = None):
        """Check a study mapping and expand its plant sources and sweeps; raises :class:`StudyError`."""
        if not isinstance(data, Mapping):
            raise StudyError("<top>", f"a study is a mapping of tables, got {type(data).__name__}", source)
        unknown = set(data) - {"study", "plants", "controllers", "scenarios", "tolerances"}
        if unknown:
            raise StudyError(sorted(unknown)[0], "unknown table; a study has [study], [[plants]], "
                             "[[controllers]], [[scenarios]] and [tolerances]", source)
        head = dict(data.get("study", {}))
        name = str(head.pop("name", "study"))
        steps = _positive_int(head.pop("steps", 20), "study.steps", source)
        seeds = head.pop("seeds", [0])
        seeds = [seeds] if isinstance(seeds, int) else seeds
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
            raise StudyError("study.seeds", f"a non-empty list of integers >= 0, got {seeds!r}", source)
        if head:
            raise StudyError(f"study.{sorted(head)[0]}", "unknown field; [study] has name, seeds, steps", source)
        base = Path(base_dir) if base_dir is not None else Path(".")
        plants = [p for i, raw in enumerate(_table_list(data, "plants", source))
                  for p in _expand_plant(raw, i, base, source)]
        controllers = [c for i, raw in enumerate(_table_list(data, "controllers", source))
                       for c in _expand_controller(raw, i, source)]
        scenarios = [s for i, raw in enumerate(data.get("scenarios") or [{"name": "nominal"}])
                     for s in _expand_scenario(raw, i, steps, source)]
        tolerances = dict(data.get("tolerances", {}))
        for key, value in tolerances.items():
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value >= 0:
                raise StudyError(f"tolerances.{key}", f"a number >= 0, got {value!r}", source)
        labels = [controller_label(c) for c in controllers]
        if len(set(labels)) != len(labels):
            dup = next(lab for lab in labels if labels.count(lab) > 1)
            raise StudyError("controllers", f"two controllers are both named {dup!r}; give one a name = ...", source)
        return cls(name, plants, controllers, scenarios, seeds, steps, tolerances, source)

    # ------------------------------------------------------------ the cells
    def cells(self) -> list[Cell]:
        """Every cell, plant-major, then scenario, seed and controller."""
        out = []
        for plant, scenario, seed, controller in itertools.product(
            self.plants, self.scenarios, self.seeds, self.controllers
        ):
            d = {"plant": plant, "controller": controller, "scenario": scenario, "seed": seed}
            out.append(Cell(cell_id(d), d))
        return out

    def __len__(self) -> int:
        return len(self.plants) * len(self.controllers) * len(self.scenarios) * len(self.seeds)


def load_study(path: str | Path) -> Study:
    """Read a study TOML file (plant files named in it are found relative to it)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise StudyError("<file>", f"cannot read the file ({exc.strerror or exc})", str(path)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise StudyError("<file>", f"not valid TOML ({exc})", str(path)) from None
    study = Study.from_dict(data, base_dir=path.parent, source=str(path))
    study.text = text
    return study


# ------------------------------------------------------------------ checks
def _positive_int(value, where: str, source) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise StudyError(where, f"an integer >= 1, got {value!r}", source)
    return value


def _table_list(data, key: str, source) -> list[Mapping[str, Any]]:
    items = data.get(key)
    if not isinstance(items, list) or not items:
        raise StudyError(key, f"at least one [[{key}]] table is needed", source)
    for i, item in enumerate(items):
        if not isinstance(item, Mapping):
            raise StudyError(f"{key}[{i}]", f"a table, got {type(item).__name__}", source)
    return items


def _int_range(value, where: str, source, low: int = 1) -> tuple[int, int]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value, value]
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        or not low <= value[0] <= value[1]
    ):
        raise StudyError(where, f"an integer >= {low} or [lo, hi] with {low} <= lo <= hi, got {value!r}", source)
    return value[0], value[1]


def _float_range(value, where: str, source) -> tuple[float, float]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value, value]
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
        or not 0 < value[0] <= value[1]
    ):
        raise StudyError(where, f"a number > 0 or [lo, hi] with 0 < lo <= hi, got {value!r}", source)
    return float(value[0]), float(value[1])


def _expand_plant(raw: Mapping[str, Any], i: int, base: Path, source) -> list[dict[str, Any]]:
    where = f"plants[{i}]"
    kind = raw.get("kind", "random")
    if kind not in PLANT_KINDS:
        raise StudyError(f"{where}.kind", f"one of {', '.join(PLANT_KINDS)}, got {kind!r}", source)
    if kind == "example":
        name = str(raw.get("name", "")).strip().upper().removeprefix("PAPER-")
        if name not in ("A", "B", "C") or set(raw) - {"kind", "name"}:
            raise StudyError(f"{where}.name", f"an example has only name = 'A' | 'B' | 'C', got {dict(raw)!r}", source)
        return [{"kind": "example", "name": name}]
    if kind == "file":
        if not isinstance(raw.get("path"), str) or set(raw) - {"kind", "path"}:
            raise StudyError(f"{where}.path", "a plant file has only path = '...' (relative to the study)", source)
        path = (base / raw["path"]).resolve()
        try:
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError as exc:
            raise StudyError(f"{where}.path", f"cannot read {raw['path']!r} ({exc.strerror or exc})", source) from None
        return [{"kind": "file", "name": path.name, "sha256": digest, "path": str(path)}]
    extra = set(raw) - {"kind", *_RANDOM_FIELDS}
    if extra:
        raise StudyError(f"{where}.{sorted(extra)[0]}", f"unknown field; a random family has {_RANDOM_FIELDS}", source)
    family = raw.get("family", "random")
    if family not in FAMILIES:
        raise StudyError(f"{where}.family", f"one of {', '.join(FAMILIES)}, got {family!r}", source)
    count = _positive_int(raw.get("count", 1), f"{where}.count", source)
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise StudyError(f"{where}.seed", f"an integer >= 0, got {seed!r}", source)
    ranges = {k: _int_range(raw.get(k, 2 if k != "delay" else 1), f"{where}.{k}", source) for k in
              ("n", "nu", "ny", "delay")}
    rho = _float_range(raw.get("spectral_radius", 0.9), f"{where}.spectral_radius", source)
    ranks = {}
    for k in ("rank", "rank_B", "rank_C"):
        if k in raw:
            if family != ("rank_deficient" if k == "rank" else "random"):
                raise StudyError(f"{where}.{k}", f"not a field of family {family!r}", source)
            ranks[k] = _int_range(raw[k], f"{where}.{k}", source, low=0)
    out = []
    for index in range(count):
        rng = np.random.default_rng([seed, index, 0])  # the sizes; the matrices use [seed, index] (see cell)
        sizes = {k: int(rng.integers(lo, hi + 1)) for k, (lo, hi) in ranges.items()}
        sizes.update({k: int(rng.integers(lo, hi + 1)) for k, (lo, hi) in ranks.items()})
        radius = float(rng.uniform(*rho)) if rho[0] < rho[1] else rho[0]
        plant = {"kind": "random", "family": family, "seed": seed, "index": index, **sizes, "spectral_radius": radius}
        _check_family(plant, f"{where} (plant {index})", source)
        out.append(plant)
    return out


def _check_family(p: dict[str, Any], where: str, source) -> None:
    n, nu, ny = p["n"], p["nu"], p["ny"]
    if p["family"] == "theorem" and (nu < n or ny < n):
        raise StudyError(where, f"family 'theorem' needs nu >= n and ny >= n; drew n={n}, nu={nu}, ny={ny}", source)
    if p["family"] == "rank_deficient":
        r = p.get("rank", min(n, nu, ny) - 1)
        if not 0 <= r < min(n, nu, ny):
            raise StudyError(where, f"family 'rank_deficient' needs rank < min(n, nu, ny); drew n={n}, nu={nu}, "
                             f"ny={ny}, rank={r} (make the smallest of n, nu, ny at least 2)", source)
    for k, limit in (("rank_B", min(n, nu)), ("rank_C", min(n, ny))):
        if k in p and p[k] > limit:
            raise StudyError(where, f"{k} = {p[k]} exceeds its largest possible value {limit}", source)


def _sweep(raw: Mapping[str, Any], keys: tuple[str, ...]) -> list[dict[str, Any]]:
    """The grid of a table whose sweep keys hold lists: one table per combination."""
    axes = [(k, raw[k]) for k in keys if isinstance(raw.get(k), list)]
    if not axes:
        return [dict(raw)]
    return [{**raw, **dict(zip([k for k, _ in axes], combo))} for combo in itertools.product(*[v for _, v in axes])]


def _number(value, where: str, source, *, nonnegative: bool = False, optional: bool = False):
    """A number, or a list of numbers (a vector); ``None`` when optional."""
    if value is None and optional:
        return None
    items = value if isinstance(value, list) else [value]
    ok = items and all(isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v) for v in items)
    if not ok or (nonnegative and any(v < 0 for v in items)):
        sign = ">= 0 " if nonnegative else ""
        raise StudyError(where, f"a number {sign}or a list of numbers, got {value!r}", source)
    return [float(v) for v in value] if isinstance(value, list) else float(value)


def _expand_controller(raw: Mapping[str, Any], i: int, source) -> list[dict[str, Any]]:
    where = f"controllers[{i}]"
    kind = raw.get("kind")
    if kind not in CONTROLLER_KINDS:
        raise StudyError(f"{where}.kind", f"one of {', '.join(CONTROLLER_KINDS)}, got {kind!r}", source)
    allowed = _CONTROLLER_FIELDS[kind]
    extra = set(raw) - {"kind", "name", *allowed}
    if extra:
        raise StudyError(f"{where}.{sorted(extra)[0]}", f"unknown field; a {kind} controller has "
                         f"{', '.join(allowed)} (and name)", source)
    out = []
    for one in _sweep(raw, _CONTROLLER_SWEEPS):
        c: dict[str, Any] = {"kind": kind}
        for key, default in allowed.items():
            value = one.get(key, default)
            if key == "horizon":
                value = _positive_int(value, f"{where}.horizon", source)
            elif key in ("solver", "formulation", "inverse"):
                if not isinstance(value, str):
                    raise StudyError(f"{where}.{key}", f"a string, got {value!r}", source)
            else:
                value = _number(value, f"{where}.{key}", source, optional=True)
            c[key] = value
        if one.get("name"):
            c["name"] = str(one["name"]) + (f"[{len(out)}]" if len(_sweep(raw, _CONTROLLER_SWEEPS)) > 1 else "")
        out.append(c)
    return out


def _expand_scenario(raw: Mapping[str, Any], i: int, steps: int, source) -> list[dict[str, Any]]:
    where = f"scenarios[{i}]"
    if not isinstance(raw, Mapping):
        raise StudyError(where, f"a table, got {type(raw).__name__}", source)
    extra = set(raw) - set(_SCENARIO_FIELDS)
    if extra:
        raise StudyError(f"{where}.{sorted(extra)[0]}", f"unknown field; a scenario has {', '.join(_SCENARIO_FIELDS)}",
                         source)
    out = []
    for one in _sweep(raw, _SCENARIO_SWEEPS):
        s = {**_SCENARIO_FIELDS, **one}
        s["name"] = str(s["name"] or f"scenario{i}")
        if s["mode"] not in MODES:
            raise StudyError(f"{where}.mode", f"one of {', '.join(MODES)}, got {s['mode']!r}", source)
        s["steps"] = _positive_int(s["steps"] if s["steps"] is not None else steps, f"{where}.steps", source)
        s["states"] = _positive_int(s["states"], f"{where}.states", source)
        for key in ("x0", "y_ref"):
            if s[key] not in ("random", "plant") or (key == "y_ref" and s[key] == "plant"):
                s[key] = _number(s[key], f"{where}.{key}", source)
        for key in ("x0_scale", "y_ref_scale", "disturbance", "noise", "mismatch", "settle_tol"):
            s[key] = _number(s[key], f"{where}.{key}", source, nonnegative=True)
            if isinstance(s[key], list):
                raise StudyError(f"{where}.{key}", f"a number, got {s[key]!r}", source)
        out.append(s)
    return out
