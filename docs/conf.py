"""Sphinx configuration of the perfect-control documentation.

Build from the repository root (after ``pip install -e ".[docs]"``)::

    sphinx-build -W -b html docs docs/_build/html

Why Sphinx and not MkDocs: the reference is generated from the package's docstrings with
autodoc, the console script's reference from its own argparse parser (sphinx-argparse), and
the example scripts are executed at build time with their figures (sphinx-gallery); all three
exist for Sphinx, and ``-W`` turns every warning into an error so that the test suite can hold
the site to the code. The prose pages are Markdown (MyST) with LaTeX mathematics. The
docstrings use numpy-style sections written ``name:`` without a type; the built-in
``sphinx.ext.napoleon`` reads those as intended (numpydoc would print the colon as part of the
name), so napoleon renders them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import perfect_control

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # docs/_ext

os.environ.setdefault("MPLBACKEND", "Agg")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

project = "perfect-control"
author = "perfect-control developers"
copyright = "perfect-control developers"
version = release = perfect_control.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.doctest",
    "myst_parser",
    "sphinxarg.ext",
    "sphinx_gallery.gen_gallery",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
smartquotes = False  # command lines ("--toml") must not become en dashes
exclude_patterns = ["_build", "README.md", "examples/README.txt", "auto_examples/*.ipynb", "auto_examples/*.py"]
templates_path = ["_templates"]

myst_enable_extensions = ["dollarmath", "amsmath", "deflist", "colon_fence"]
myst_heading_anchors = 3

# --------------------------------------------------------------------------- API reference
autosummary_generate = True
autosummary_imported_members = False
autodoc_default_options = {"members": True, "member-order": "bysource", "show-inheritance": True}
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented"
autodoc_preserve_defaults = True
autodoc_class_signature = "mixed"
napoleon_numpy_docstring = True
napoleon_google_docstring = False
napoleon_use_rtype = False
napoleon_use_ivar = False
napoleon_attr_annotations = True
napoleon_custom_sections = [("Parameters and attributes", "params_style")]

# The names of perfect_control.__all__ are documented once, on their own pages under
# perfect_control.<name>; the module pages document the rest of each module and list these.
_TOP_LEVEL = {id(getattr(perfect_control, name)) for name in perfect_control.__all__ if name != "__version__"}


def _attributes_section(cls) -> set[str]:
    """The names listed in a class docstring's ``Attributes`` section (napoleon renders them)."""
    import inspect
    import re

    doc = inspect.getdoc(cls) or ""
    match = re.search(r"^Attributes\n-+\n(.*?)(?=^\S[^\n]*\n-+\n|\Z)", doc, re.M | re.S)
    if not match:
        return set()
    names = set()
    for line in match.group(1).splitlines():
        if line and not line[0].isspace() and ":" in line:
            names.update(n.strip() for n in line.split(":", 1)[0].split(","))
    return names


def _skip_member(app, what, name, obj, skip, options):
    # re-exported names: documented on their own top-level page, not again on the module page
    if what == "module" and id(obj) in _TOP_LEVEL and not isinstance(obj, (int, float, str, bool, tuple)):
        return True
    # a property also listed in its class's Attributes section would be documented twice
    if what == "class" and isinstance(obj, property):
        owner = getattr(obj.fget, "__qualname__", "").rsplit(".", 1)[0]
        module = sys.modules.get(getattr(obj.fget, "__module__", ""), None)
        cls = getattr(module, owner, None) if module else None
        if cls is not None and name in _attributes_section(cls):
            return True
    return None


# Unqualified cross-references in docstrings (``Plant``) can match both perfect_control.Plant
# and the defining module's entry; the python domain then warns about the ambiguity. The
# docstrings are written for help() too, so they keep short names.
suppress_warnings = ["ref.python"]

#: Pages other parts of the project may add; each is listed in the how-to guides when it exists.
OPTIONAL_HOWTO_PAGES = ("bring-your-own-plant",)


def _add_optional_pages(app, docname, source):
    if docname == "howto/index":
        present = [p for p in OPTIONAL_HOWTO_PAGES if (HERE / f"{p}.md").exists() or (HERE / f"{p}.rst").exists()]
        if present:
            source[0] += "\n```{toctree}\n:maxdepth: 1\n\n" + "\n".join(f"/{p}" for p in present) + "\n```\n"

# --------------------------------------------------------------------------- examples gallery
sphinx_gallery_conf = {
    "examples_dirs": "examples",
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/plot_",
    "download_all_examples": False,
    "remove_config_comments": True,
    "within_subsection_order": "FileNameSortKey",
    "matplotlib_animations": False,
    "image_scrapers": ("matplotlib",),
    "show_memory": False,
    "write_computation_times": False,
}

# --------------------------------------------------------------------------- HTML
html_theme = "pydata_sphinx_theme"
html_title = f"perfect-control {release}"
html_static_path = []
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "secondary_sidebar_items": ["page-toc"],
    "footer_start": ["copyright"],
    "footer_end": [],
}
html_show_sourcelink = False
html_copy_source = False


def _data_docstring(app, what, name, obj, options, lines):
    """A top-level constant shows its ``#:`` comment from the module that defines it, not its type's docstring."""
    if what != "data" or not name.startswith("perfect_control.") or name.count(".") != 1:
        return
    from sphinx.pycode import ModuleAnalyzer

    short = name.split(".", 1)[1]
    for module in list(sys.modules.values()):
        modname = getattr(module, "__name__", "")
        if modname.startswith("perfect_control.") and short in getattr(module, "__all__", ()):
            if getattr(module, short, None) is obj:
                comment = ModuleAnalyzer.for_module(modname).find_attr_docs().get(("", short))
                if comment:
                    lines[:] = list(comment)
                    return


def _examples_as_literal_blocks():
    """The parser's epilogs ("examples:" and indented command lines) shown as code, not as a paragraph.

    sphinx-argparse reads each epilog as reStructuredText, which would join the lines of the
    examples into one paragraph; a literal block keeps them as the ``--help`` text shows them.
    """
    import sphinxarg.ext

    original = sphinxarg.ext.parse_parser

    def parse_parser(*args, **kwargs):
        data = original(*args, **kwargs)
        stack = [data]
        while stack:
            item = stack.pop()
            epilog = item.get("epilog") or ""
            if epilog.startswith("examples:\n"):
                item["epilog"] = "examples::\n\n" + epilog.split("\n", 1)[1]
            stack.extend(item.get("children", []))
        return data

    sphinxarg.ext.parse_parser = parse_parser


def setup(app):
    _examples_as_literal_blocks()
    app.connect("autodoc-process-docstring", _data_docstring)
    app.connect("autodoc-skip-member", _skip_member)
    app.connect("source-read", _add_optional_pages)
