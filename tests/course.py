"""A temporary nbgrader course for tests: the repository's config and sources, the real nbgrader
commands (as subprocesses, like an instructor runs them) and read-outs of its gradebook."""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

from nbgrader.api import Gradebook

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
# nbgrader itself runs `alembic` from PATH; make it the one beside this Python.
ENV = dict(os.environ, RLCOURSE_PROGRESS="0", PATH=f"{BIN}{os.pathsep}{os.environ['PATH']}")


def make_course(path: Path, assignments: list[str], config: str = "") -> Path:
    """A course directory at ``path`` with the repository's nbgrader config (plus ``config``
    lines) and the sources of ``assignments``; the releases are generated."""
    path.mkdir(parents=True, exist_ok=True)
    text = (ROOT / "nbgrader_config.py").read_text()
    (path / "nbgrader_config.py").write_text(text + ("\n" + config if config else ""))
    for a in assignments:
        shutil.copytree(ROOT / "solutions" / a, path / "solutions" / a)
        nbgrader("generate_assignment", a, "--force", cwd=path)
    return path


def nbgrader(*args: str, cwd: Path, check: bool = True, env: dict | None = None,
             timeout: float = 1800) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=cwd, env=env or ENV,
                          capture_output=True, text=True, timeout=timeout)
    if check:
        assert done.returncode == 0, (
            f"nbgrader {' '.join(args)} failed ({done.returncode}):\n{done.stderr[-4000:]}")
    return done


def gradebook(course: Path) -> Gradebook:
    return Gradebook(f"sqlite:///{course / 'gradebook.db'}")


def scores(course: Path, assignment: str) -> dict[str, tuple[float, float]]:
    """Student id -> (score, max score) of their submission of ``assignment``."""
    with gradebook(course) as gb:
        return {s.student.id: (float(s.score), float(s.max_score))
                for s in gb.find_assignment(assignment).submissions}


def cell_scores(course: Path, assignment: str, student: str) -> dict[str, float | None]:
    with gradebook(course) as gb:
        nb = gb.find_submission_notebook(assignment, assignment, student)
        return {g.name: g.auto_score for g in nb.grades}


def check_gradebook(course: Path, assignment: str, students: set[str]) -> None:
    """The SQLite file is intact and holds exactly one complete, autograded submission per
    student: one grade row per test cell, each with an automatic score."""
    db = sqlite3.connect(course / "gradebook.db")
    try:
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        assert db.execute("PRAGMA foreign_key_check").fetchall() == []
    finally:
        db.close()
    with gradebook(course) as gb:
        a = gb.find_assignment(assignment)
        n_tests = sum(len(nb.grade_cells) for nb in a.notebooks)
        submissions = {s.student.id: s for s in a.submissions}
        assert set(submissions) == students, set(submissions) ^ students
        for student, submission in submissions.items():
            grades = [g for nb in submission.notebooks for g in nb.grades]
            assert len(grades) == n_tests, (student, len(grades), n_tests)
            # a written answer is left for manual grading; every other cell has its score
            missing = [g.name for g in grades if g.auto_score is None and not g.needs_manual_grade]
            assert not missing, f"{student}: tests without an automatic score: {missing}"
