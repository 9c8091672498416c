"""Plant files: round trips through TOML and JSON, built-in names, and one clear line per bad file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from perfect_control import PAPER_EXAMPLES, PerfectControlError, paper_example
from perfect_control.io.plant_files import (
    BUILTIN_PLANTS,
    PlantFileError,
    load_plant,
    plant_to_json,
    plant_to_toml,
    read_plant_file,
)

GOOD_TOML = """
name = "two-tank"
delay = 2
A = [[0.9, 0.1], [0.0, 0.8]]
B = [[1.0, 0.0], [0.5, 1.0]]
C = [[1.0, 0.0]]
x0 = [1.0, -2.0]
u_min = -1
u_max = [1.0, 2.0]
y_max = [3.0]
"""


def _write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_builtin_names_are_the_paper_examples_and_the_quadruple_tanks():
    assert BUILTIN_PLANTS == ("paper-a", "paper-b", "paper-c", "quadruple-tank", "quadruple-tank-mp")
    for key, name in zip(PAPER_EXAMPLES, BUILTIN_PLANTS):
        spec = load_plant(name.upper())  # names are case-insensitive
        plant, x0 = paper_example(key)
        np.testing.assert_array_equal(spec.plant.B, plant.B)
        np.testing.assert_array_equal(spec.plant.C, plant.C)
        np.testing.assert_array_equal(spec.x0, x0)
        assert spec.plant.delay == plant.delay and spec.bounds == {}


@pytest.mark.parametrize("name", BUILTIN_PLANTS)
@pytest.mark.parametrize("fmt", ["toml", "json"])
def test_written_plant_files_read_back_exactly(tmp_path, name, fmt):
    spec = load_plant(name)
    text = plant_to_toml(spec) if fmt == "toml" else plant_to_json(spec)
    back = read_plant_file(_write(tmp_path, f"p.{fmt}", text))
    for key in "ABC":
        np.testing.assert_array_equal(getattr(back.plant, key), getattr(spec.plant, key))  # bit for bit
    np.testing.assert_array_equal(back.x0, spec.x0)
    assert (back.plant.delay, back.plant.name, back.plant.description) == (
        spec.plant.delay,
        spec.plant.name,
        spec.plant.description,
    )


def test_a_file_with_bounds(tmp_path):
    spec = load_plant(_write(tmp_path, "tank.toml", GOOD_TOML))
    assert spec.name == "two-tank" and spec.plant.delay == 2
    np.testing.assert_array_equal(spec.u_min, [-1.0, -1.0])  # a number applies to every input
    np.testing.assert_array_equal(spec.u_max, [1.0, 2.0])
    np.testing.assert_array_equal(spec.y_max, [3.0])
    assert spec.y_min is None and set(spec.bounds) == {"u_min", "u_max", "y_max"}
    # the bounds survive a round trip through JSON, and the name defaults to the file's stem without one
    data = json.loads(plant_to_json(spec))
    del data["name"]
    back = load_plant(_write(tmp_path, "tank2.json", json.dumps(data)))
    assert back.name == "tank2"
    np.testing.assert_array_equal(back.u_min, spec.u_min)


def test_x0_defaults_to_zeros_and_an_existing_file_wins_over_a_builtin_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write(tmp_path, "paper-a", "not read: a file without a .toml/.json suffix")
    with pytest.raises(PlantFileError, match="unknown plant file type"):
        load_plant("paper-a")
    spec = load_plant(_write(tmp_path, "p.json", '{"A": [[0.5]], "B": [[1.0]], "C": [[2.0]], "delay": 1}'))
    np.testing.assert_array_equal(spec.x0, [0.0])


BASE = {"A": [[1.0, 0.0], [0.0, 1.0]], "B": [[1.0], [2.0]], "C": [[1.0, 0.0]], "delay": 1}

# (case, file name, contents, field named in the message (None: the file as a whole), words of the problem)
BAD_FILES = [
    ("wrong shape", "p.json", {**BASE, "B": [[1.0], [2.0], [3.0]]}, "B", "shape"),
    ("A not square", "p.json", {**BASE, "A": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]}, "A", "square"),
    ("C columns", "p.json", {**BASE, "C": [[1.0, 0.0, 1.0]]}, "C", "shape"),
    ("missing key", "p.json", {k: v for k, v in BASE.items() if k != "C"}, "C", "missing"),
    ("missing delay", "p.json", {k: v for k, v in BASE.items() if k != "delay"}, "delay", "missing"),
    ("non-number", "p.json", {**BASE, "A": [[1.0, 0.0], [0.0, "x"]]}, "A", "not a number"),
    ("boolean", "p.json", {**BASE, "B": [[True], [2.0]]}, "B", "not a number"),
    ("ragged", "p.json", {**BASE, "A": [[1.0, 0.0], [0.0]]}, "A", "row 1"),
    ("scalar matrix", "p.json", {**BASE, "A": 3.0}, "A", "list of rows"),
    ("delay zero", "p.json", {**BASE, "delay": 0}, "delay", "integer >= 1"),
    ("delay float", "p.json", {**BASE, "delay": 1.5}, "delay", "integer >= 1"),
    ("x0 length", "p.json", {**BASE, "x0": [1.0, 2.0, 3.0]}, "x0", "n = 2"),
    ("bound length", "p.json", {**BASE, "u_max": [1.0, 2.0]}, "u_max", "nu = 1"),
    ("bounds crossed", "p.json", {**BASE, "u_min": 2.0, "u_max": 1.0}, "u_min", "above u_max"),
    ("unknown key", "p.json", {**BASE, "delays": 3}, "delays", "unknown key"),
    ("name not text", "p.json", {**BASE, "name": 5}, "name", "text"),
    ("NaN", "p.json", '{"A": [[1, 0], [0, NaN]], "B": [[1], [2]], "C": [[1, 0]], "delay": 1}', "A", "finite"),
    ("malformed JSON", "p.json", '{"A": [[1, 0], [0, 1]], "delay": 1,', None, "malformed JSON"),
    ("malformed TOML", "p.toml", "delay = 1\nA = [[1, 0], [0, 1]\nB = 1\n", None, "malformed TOML"),
    ("not an object", "p.json", "[1, 2]", None, "JSON object"),
    ("wrong suffix", "p.yaml", "A: 1", None, "use .toml or .json"),
    # deeper than the JSON parser's recursion: RecursionError before; nesting deeper than a matrix
    ("deeply nested JSON", "p.json", '{"delay": 1, "A": ' + "[" * 100_000 + "]" * 100_000 + "}", None, "nested"),
    ("deeply nested TOML", "p.toml", "delay = 1\nA = " + "[" * 100_000 + "]" * 100_000 + "\n", None, "nested"),
    ("nested entry", "p.json", {**BASE, "A": [[[[1.0]]], [0.0, 1.0]]}, "A", "A[0][0] is a nested list"),
    ("lower bound +inf", "p.json", {**BASE, "u_min": float("inf")}, "u_min", "+inf, which no value can satisfy"),
    ("upper bound -inf", "p.json", {**BASE, "y_max": [-float("inf")]}, "y_max", "-inf, which no value can satisfy"),
    ("rate bound +inf", "p.toml", "delay = 1\nA = [[1.0]]\nB = [[1.0]]\nC = [[1.0]]\ndu_min = inf\n", "du_min", "+inf"),
    ("delay too large", "p.json", {**BASE, "delay": 10**9}, "delay", "more than the limit"),
]


@pytest.mark.parametrize("case,name,contents,field,words", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_bad_files_get_one_line_naming_file_field_and_problem(tmp_path, case, name, contents, field, words):
    text = contents if isinstance(contents, str) else json.dumps(contents)
    path = _write(tmp_path, name, text)
    with pytest.raises(PlantFileError) as info:
        load_plant(path)
    err = info.value
    message = str(err)
    assert "\n" not in message
    assert message.startswith(str(path) + ": ")
    assert err.field == field
    if field is not None:
        assert f"field '{field}'" in message
    assert words in message
    assert isinstance(err, PerfectControlError) and isinstance(err, ValueError)


def test_missing_files_and_unknown_names(tmp_path):
    with pytest.raises(PlantFileError, match="no such file"):
        load_plant(tmp_path / "absent.toml")
    (tmp_path / "folder.toml").mkdir()  # a folder is not reported as missing
    for path in (tmp_path / "folder.toml", tmp_path):
        with pytest.raises(PlantFileError, match="is a folder, not a plant file"):
            load_plant(path)
    with pytest.raises(PlantFileError, match="is a folder, not a plant file"):
        read_plant_file(tmp_path / "folder.toml")
    with pytest.raises(PlantFileError, match="built-in plants are paper-a, paper-b, paper-c"):
        load_plant("paper-z")


def test_inf_is_a_missing_side_of_a_bound_and_survives_both_formats(tmp_path):
    text = GOOD_TOML.replace("u_max = [1.0, 2.0]", "u_max = [1.0, inf]")
    spec = load_plant(_write(tmp_path, "inf.toml", text))
    np.testing.assert_array_equal(spec.u_max, [1.0, np.inf])
    for fmt, writer in (("toml", plant_to_toml), ("json", plant_to_json)):
        back = load_plant(_write(tmp_path, f"back.{fmt}", writer(spec)))
        np.testing.assert_array_equal(back.u_max, [1.0, np.inf])
    with pytest.raises(PlantFileError, match="field 'u_max'"):
        load_plant(_write(tmp_path, "nan.json", json.dumps({**BASE, "u_max": [float("nan")]})))
