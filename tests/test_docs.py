"""The documentation: the site builds with warnings as errors, covers the API, and its examples run.

The build runs ``sphinx-build -W -b html`` on a copy of ``docs/`` in a temporary folder (so the
source tree is left alone) and is skipped, with the reason, only when Sphinx or one of the
site's extensions is not installed (they come with the ``test`` extra, through ``docs``). The
code examples of the pages are run whatever is installed: every ``python`` block of a page in
one namespace, every ``perfect-control`` line of a ``bash`` block through the console script.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import pkgutil
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io as scipy_io

import perfect_control
from perfect_control import paper_example
from perfect_control.cli.main import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts and p.name != "README.md")
DOCS_MODULES = ("sphinx", "myst_parser", "sphinxarg", "sphinx_gallery", "pydata_sphinx_theme")
MISSING = [m for m in DOCS_MODULES if importlib.util.find_spec(m) is None]

#: The public modules: every module of the package whose name has no part starting with "_".
PUBLIC_MODULES = sorted(
    m.name
    for m in pkgutil.walk_packages(perfect_control.__path__, "perfect_control.")
    if not any(part.startswith("_") for part in m.name.split("."))
)
PUBLIC_NAMES = [n for n in perfect_control.__all__ if n != "__version__"]


def _blocks(page: Path, language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", page.read_text(encoding="utf-8"), re.M | re.S)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    if MISSING:
        pytest.skip(f"the docs tools are not installed ({', '.join(MISSING)}): pip install -e '.[docs]'")
    work = tmp_path_factory.mktemp("docs")
    src = work / "docs"
    ignore = shutil.ignore_patterns("_build", "auto_examples", "generated", "__pycache__")
    shutil.copytree(DOCS, src, ignore=ignore)
    out = work / "html"
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html"]
    result = subprocess.run(
        [*command, "-d", str(work / "doctrees"), str(src), str(out)],
        cwd=work,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, f"sphinx-build -W failed:\n{result.stdout}\n{result.stderr}"
    return out


def _text(html: str) -> str:
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", html))


def test_site_builds_without_warnings(site):
    assert (site / "index.html").exists()
    for page in ("getting-started", "theory/law", "theory/qp", "theory/mpc", "theory/acceptance", "cli"):
        assert (site / f"{page}.html").exists(), page


def _summary_words(name: str) -> list[str]:
    """The first words of a name's own documentation: its docstring, or the ``#:`` comment of a constant."""
    obj = getattr(perfect_control, name)
    if isinstance(obj, (tuple, dict, str, int, float)):
        from sphinx.pycode import ModuleAnalyzer

        module = next(m for m in PUBLIC_MODULES if name in getattr(importlib.import_module(m), "__all__", ()))
        doc = " ".join(ModuleAnalyzer.for_module(module).find_attr_docs().get(("", name), []))
    else:
        doc = inspect.getdoc(obj) or ""
    first = re.sub(r":[a-z]+:", "", doc.split("\n")[0])  # roles (:func:, :class:) render as their target only
    return re.findall(r"[A-Za-z]{3,}", first)[:4]


def test_every_top_level_name_has_a_rendered_docstring(site):
    """Each name of ``perfect_control.__all__`` has its own page showing the start of its own docstring."""
    missing = []
    for name in PUBLIC_NAMES:
        page = site / "api" / "generated" / f"perfect_control.{name}.html"
        words = _summary_words(name)
        text = _text(page.read_text(encoding="utf-8")) if page.exists() else ""
        if not words or f"perfect_control.{name}" not in text or not all(w in text for w in words):
            missing.append(name)
    rendered = len(PUBLIC_NAMES) - len(missing)
    print(f"{rendered} of {len(PUBLIC_NAMES)} public names have a page with their docstring")
    assert not missing, f"{rendered} of {len(PUBLIC_NAMES)} names rendered; missing {missing}"


def test_every_public_module_has_a_reference_section(site):
    html = "".join(p.read_text(encoding="utf-8") for p in (site / "api" / "modules").glob("*.html"))
    missing = [m for m in PUBLIC_MODULES if f'id="module-{m}"' not in html]
    assert not missing, f"modules without a reference section: {missing}"


def test_the_cli_reference_lists_every_subcommand(site):
    from perfect_control.cli.parser import COMMANDS

    text = _text((site / "cli.html").read_text(encoding="utf-8"))
    assert all(name in text for name in COMMANDS) and "--version" in text


def test_the_examples_figures_are_in_the_built_pages(site):
    gallery = site / "auto_examples"
    pages = sorted(gallery.glob("plot_*.html"))
    assert len(pages) >= 3
    for page in pages:
        images = re.findall(r'src="(\.\./_images/sphx_glr_plot_[^"]+\.png)"', page.read_text(encoding="utf-8"))
        assert images, f"{page.name} shows no figure"
        for image in images:
            assert (page.parent / image).resolve().stat().st_size > 10_000, image


@pytest.mark.parametrize("page", [p for p in PAGES if _blocks(p, "python")], ids=lambda p: str(p.relative_to(DOCS)))
def test_python_examples_of_the_pages_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": "__docs__"}
    for i, code in enumerate(_blocks(page, "python")):
        exec(compile(code, f"{page.name}, python block {i + 1}", "exec"), namespace)  # noqa: S102


def _commands(page: Path) -> list[str]:
    lines = []
    for block in _blocks(page, "bash"):
        for line in block.splitlines():
            line = line.split("  #", 1)[0].strip()
            if line.startswith("perfect-control "):
                lines.append(line)
    return lines


@pytest.mark.parametrize("page", [p for p in PAGES if _commands(p)], ids=lambda p: str(p.relative_to(DOCS)))
def test_command_line_examples_of_the_pages_run(page, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    # pages that use a plant file of their own get paper-c's (as TOML, and as MATLAB saves it in a .mat)
    assert cli_main(["examples", "--toml", "paper-c"]) == 0
    (tmp_path / "my-plant.toml").write_text(capsys.readouterr().out)
    plant, _ = paper_example("C")
    scipy_io.savemat(
        tmp_path / "plant.mat",
        {
            "A": plant.A,
            "B": plant.B,
            "C": plant.C,
            "D": np.zeros((plant.ny, plant.nu)),
            "Ts": 1.0,
            "InputDelay": float(plant.delay - 1),
        },
    )
    # a TOML block that names its file in its first line ("# wood-berry.toml") is that file
    for block in _blocks(page, "toml"):
        first = block.splitlines()[0].strip() if block.strip() else ""
        if first.startswith("# ") and first.endswith(".toml"):
            (tmp_path / first[2:]).write_text(block)
    for line in _commands(page):
        argv = shlex.split(line)[1:]
        target = None
        if ">" in argv:
            argv, target = argv[: argv.index(">")], argv[argv.index(">") + 1]
        code = cli_main(argv)
        out = capsys.readouterr().out
        assert code == 0, f"{line!r} exited with {code}:\n{out}"
        if target:
            (tmp_path / target).write_text(out)
