"""Shared test setup: quiet training runs, and the built book for the browser checks."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

try:
    from _pytest.nodeid import NodeId  # pytest >= 9
except ImportError:  # pytest 8: xdist's own suffix works
    NodeId = None

os.environ.setdefault("RLCOURSE_PROGRESS", "0")
# nbgrader runs alembic (its gradebook migrations) from PATH: the venv's, even if not activated.
os.environ["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def seed() -> int:
    """The seed of a test marked ``training``: 0, unless ``RLCOURSE_TEST_SEED`` says otherwise.

    Such a test asserts what an agent learned, which on another machine comes out as on another
    seed; ``python -m benchmarks.robustness`` runs them over many seeds to check that it holds.
    """
    return int(os.environ.get("RLCOURSE_TEST_SEED", "0"))


@pytest.fixture(scope="session")
def book_html() -> Path:
    """The executed HTML book; built here (cached) if `make book` has not built it yet."""
    html = ROOT / "book" / "_build" / "html"
    if not (html / "index.html").is_file():
        done = subprocess.run([sys.executable, ROOT / "book" / "build.py"],
                              capture_output=True, text=True)
        # Sphinx writes its warnings and errors (a failing cell) to stderr.
        assert done.returncode == 0, f"the book did not build:\n{done.stderr[-3000:]}"
    return html


def minutes(item: pytest.Item) -> float:
    """What a test's ``slow`` mark says it takes, in minutes (0 without one)."""
    mark = item.get_closest_marker("slow")
    return float(mark.args[0]) if mark else 0.0


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config, items):
    """The slowest tests first, then each ``xdist_group`` kept on one worker.

    pytest-xdist hands out work in collection order (``make test`` turns off its reordering by
    group size), so the groups that take many minutes start first and the short tests fill in
    at the end; in file order, the class and the subset batches came last, and one worker
    finished its share up to a quarter of an hour before the other. The sort is stable: tests of
    equal weight keep their order, as do the tests of a module among themselves.

    A group stays on one worker, as ``--dist loadgroup`` promises, only with the rest of this
    hook: pytest-xdist 3.8 marks a test's group by rewriting ``item._nodeid``, which pytest 9 no
    longer reads (a node's id is ``item._id``), so every group was split over both workers: the
    class and the pip resolutions were each built twice per run. This writes the same suffix
    where pytest 9 reads it; the scheduler then sends a group's tests to one worker.
    """
    items.sort(key=lambda item: -minutes(item))
    if not getattr(config.option, "loadgroup", False) or NodeId is None:
        return
    for item in items:
        groups = sorted({str(m.args[0] if m.args else m.kwargs.get("name", "default"))
                         for m in item.iter_markers("xdist_group")})
        if groups and "@" not in item.nodeid:
            item._id = NodeId.parse(f"{item.nodeid}@{'_'.join(groups)}")
