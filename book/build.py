"""Build the executed HTML book, running chapters side by side: ``python book/build.py``.

This is ``jupyter-book build book --warningiserror --keep-going --quiet`` with Sphinx's parallel
read, which Jupyter Book 1's command line does not expose: each of ``--jobs`` processes (one per
core by default) reads its share of the pages, and myst-nb executes a chapter when its page is
read, so two cores execute two chapters at once. The HTML, the executed notebooks and the
jupyter-cache are those of the plain command (``book/_build/``). Where Sphinx cannot fork
(Windows) it reads the pages one after another.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from jupyter_book.sphinx import build_sphinx

BOOK = Path(__file__).resolve().parent
# A chapter's kernel and its worker processes hold one to two GiB: four at once fit a laptop.
MAX_JOBS = 4


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=min(os.cpu_count() or 1, MAX_JOBS),
                        help=f"pages read (chapters executed) at once (default: one per core, "
                             f"at most {MAX_JOBS})")
    jobs = parser.parse_args(argv).jobs
    result = build_sphinx(
        BOOK, BOOK / "_build" / "html", noconfig=True, path_config=BOOK / "_config.yml",
        confoverrides={"external_toc_path": (BOOK / "_toc.yml").as_posix(),
                       "latex_individualpages": False},
        builder="html", warningiserror=True, keep_going=True, quiet=True, jobs=jobs)
    if result != 0:  # a failed build returns its exception (printed above) or Sphinx's status
        print(f"The book did not build: {result}", file=sys.stderr)
        return 1
    print(f"The book is built: open {BOOK / '_build' / 'html' / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
