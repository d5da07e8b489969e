"""Sphinx extension: let the book's pages be read in parallel (``book/build.py``).

Sphinx reads pages in parallel only when every loaded extension declares that it may, and three
that Jupyter Book 1 loads declare nothing (their ``setup`` returns None), so Sphinx would warn
and read serially: sphinx-mathjax-offline (it copies MathJax's files once the build has
finished), sphinx_multitoc_numbering (it replaces how the main process numbers sections, after
every page is read) and sphinx_jupyterbook_latex (transforms for the LaTeX builder alone). None
of them keeps anything in the environment that a reading process would have to hand back to
the main one, which is what parallel reading needs; this declares it for them.

The reading processes share one jupyter-cache, an SQLite file each creates with its tables on
first use if it does not exist: two at once on a cold build both create the tables, and the
second fails ("table settings already exists"). So the main process creates it first. Two pages
whose code is the same would still race, for one cache record (jupyter-cache keys a notebook by
its code cells: "Notebook file does not exist for cache record"); no two chapters share theirs.
"""

from __future__ import annotations

from jupyter_cache import get_cache

UNDECLARED = ("sphinx-mathjax-offline", "sphinx_multitoc_numbering", "sphinx_jupyterbook_latex")


def declare_parallel_read_safe(app, config) -> None:
    for name in UNDECLARED:
        extension = app.extensions.get(name)
        if extension is not None and extension.parallel_read_safe is None:
            extension.parallel_read_safe = True


def create_cache(app, env, docnames) -> None:
    """Create the execution cache's database before the pages are read (in parallel)."""
    if env.mystnb_config.execution_mode == "cache":
        get_cache(env.mystnb_config.execution_cache_path).list_cache_records()


def setup(app):
    app.connect("config-inited", declare_parallel_read_safe)
    app.connect("env-before-read-docs", create_cache)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
