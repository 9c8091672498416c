"""What a pip user relies on: the version, the licence, the metadata, and what the sdist carries.

Here the declarations are checked. The archive itself is checked by hand before a release:
``python -m build --sdist``, ``pip install "dist/perfect_control-X.Y.Z.tar.gz[test]"`` into a fresh
venv, then ``python -m pytest`` in the unpacked archive."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

import perfect_control
from perfect_control.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def test_version_option_prints_the_package_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"perfect-control {perfect_control.__version__}"


def test_version_option_of_the_module_entry_point():
    out = subprocess.run([sys.executable, "-m", "perfect_control", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"perfect-control {perfect_control.__version__}"


def test_project_metadata_is_complete():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    assert project["authors"] == [{"name": "perfect-control developers"}]
    assert project["keywords"] and len(project["classifiers"]) >= 5
    assert "version" in project["dynamic"]  # from perfect_control.__version__, one place
    # no placeholder URLs ("docs/" is not a URL): the project has no public home yet
    assert all(url.startswith("https://") for url in project.get("urls", {}).values())
    assert "perfect-control[docs]" in project["optional-dependencies"]["test"]


def test_the_licence_file_is_mit():
    text = (ROOT / "LICENSE").read_text(encoding="utf-8")
    assert text.startswith("MIT License") and "perfect-control developers" in text


def test_the_sdist_manifest_carries_what_the_tests_need():
    manifest = (ROOT / "MANIFEST.in").read_text(encoding="utf-8")
    for line in (
        "recursive-include tests *.py",
        "recursive-include benchmarks",
        "recursive-include comparisons",
        "recursive-include docs",
        "CHANGELOG.md",
        "LICENSE",
    ):
        assert line in manifest, line
