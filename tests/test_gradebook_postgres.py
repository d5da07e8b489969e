"""The gradebook on PostgreSQL, with a class graded in two partitions at once: a real server,
real nbgrader commands.

docs/instructors.md ("A class: one machine, and beyond"): where several graders autograde at
once, the SQLite gradebook is replaced by PostgreSQL (``c.CourseDirectory.db_url =
"postgresql+psycopg2://..."``), and ``rlcourse grade ASSIGNMENT --workers N`` (or one
``--partition K/N`` per machine) splits the class by student (rlcourse.grader.batch). This
checks both for real: a throwaway PostgreSQL cluster (Debian's server binaries, ``initdb`` and
``pg_ctl``) in a temporary directory, listening on a free localhost port with password
authentication; a course whose config points its gradebook there; six students' submissions,
graded in two partitions at once (two ``nbgrader autograde`` and ``generate_feedback`` runs,
each skipping the other's students). Then every student has exactly one submission with the
score computed from the notebook (tests/submissions.py), one grade row per test cell, the same
cell scores and feedback pages as one sequential run on SQLite, and re-grading one student
changes no other student's rows.

The server binaries are a system package (``apt-get install postgresql``; ``.ci/run`` installs
it). Without them this test fails rather than skips: a skipped check would pass for the wrong
reason.
"""

from __future__ import annotations

import glob
import os
import secrets
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import psycopg2
import pytest
from course import make_course, nbgrader
from nbgrader.api import Gradebook
from submissions import CASES, Assignment, as_bytes

from rlcourse.grader import batch

ASSIGNMENT = "policy_gradient"  # the assignment that autogrades fastest
# Six students, three per grader; one solution each (the training check is the slow part).
STUDENTS = {"ana": "solution", "ben": "solution", "chloe": "blank", "dev": "partly_wrong",
            "eva": "edited_tests", "femi": "deleted_tests"}
HALVES = [["ana", "chloe", "eva"], ["ben", "dev", "femi"]]
# Each partition excludes the other's half; both together stay well inside this bound.
AUTOGRADE_SECONDS = 600

# One module fixture, one worker.
pytestmark = [pytest.mark.xdist_group("gradebook_postgres"), pytest.mark.slow(5)]


def server_bin() -> Path:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
                   key=lambda p: int(Path(p).parent.parent.name))
    if not found:
        pytest.fail("the PostgreSQL server binaries (/usr/lib/postgresql/*/bin/pg_ctl) are not "
                    "installed: run `apt-get install postgresql` (.ci/run does)", pytrace=False)
    return Path(found[-1]).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A PostgreSQL cluster of its own in ``base``. PostgreSQL refuses to run as root: as root,
    its commands run as the ``postgres`` system user, which owns the directory."""

    def __init__(self, base: Path):
        self.bin, self.base = server_bin(), base
        self.data, self.log = base / "data", base / "server.log"
        self.port, self.password = free_port(), secrets.token_hex(16)
        self.as_root = os.geteuid() == 0

    def run(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        command = [str(self.bin / args[0]), *args[1:]]
        if self.as_root:
            command = ["runuser", "-u", "postgres", "--", *command]
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout,
                              env=dict(os.environ, LC_ALL="C.UTF-8"))
        assert done.returncode == 0, (
            f"{' '.join(args[:1])} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}\n"
            f"{self.log.read_text() if self.log.exists() else ''}")
        return done

    def start(self) -> None:
        if self.as_root:
            shutil.chown(self.base, "postgres", "postgres")
        pwfile = self.base / "superuser-password"
        pwfile.write_text(self.password + "\n")
        if self.as_root:
            shutil.chown(pwfile, "postgres", "postgres")
        self.run("initdb", "-D", str(self.data), "-U", "postgres", "--auth=scram-sha-256",
                 f"--pwfile={pwfile}", "-E", "UTF8", "--locale=C.UTF-8")
        pwfile.unlink()
        self.run("pg_ctl", "start", "-w", "-t", "60", "-D", str(self.data), "-l", str(self.log),
                 "-o", f"-c listen_addresses=127.0.0.1 -c port={self.port} "
                       f"-c unix_socket_directories={self.base} -c fsync=off")

    def stop(self) -> None:
        if (self.data / "postmaster.pid").exists():
            self.run("pg_ctl", "stop", "-w", "-t", "60", "-m", "fast", "-D", str(self.data))

    def connect(self, user: str = "postgres", password: str | None = None,
                dbname: str = "postgres"):
        return psycopg2.connect(host="127.0.0.1", port=self.port, user=user, dbname=dbname,
                                password=password or self.password)


@pytest.fixture(scope="session")  # built once per run, as test_submissions.klass says why
def server():
    base = Path(tempfile.mkdtemp(prefix="rlcourse-pg-"))  # not under pytest's 0700 tmp dir
    pg = Server(base)
    try:
        pg.start()
        yield pg
    finally:
        try:
            pg.stop()
        finally:
            shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(scope="session")
def graded(server, tmp_path_factory) -> dict:
    """The course with its gradebook in PostgreSQL (role ``grader``, database ``rlcourse``),
    six submissions, graded in two partitions at once (rlcourse.grader.batch)."""
    password = secrets.token_hex(16)
    admin = server.connect()
    admin.autocommit = True
    with admin.cursor() as cur:
        cur.execute(f"CREATE ROLE grader LOGIN PASSWORD '{password}'")
        cur.execute("CREATE DATABASE rlcourse OWNER grader")
    admin.close()
    # SQLAlchemy 2.1 reads a bare "postgresql://" as psycopg 3: name the driver installed here.
    db_url = f"postgresql+psycopg2://grader:{password}@127.0.0.1:{server.port}/rlcourse"

    a = Assignment(ASSIGNMENT)
    course = make_course(tmp_path_factory.mktemp("pg") / "course", [ASSIGNMENT],
                         f"c.CourseDirectory.db_url = {db_url!r}")
    assert not (course / "gradebook.db").exists()  # the config's SQLite URL was overridden
    handed_in = {sid: CASES[case].build(a) for sid, case in STUDENTS.items()}  # built once: a
    hand_in(course, handed_in)  # case may draw new cell ids each time it is built
    start = time.monotonic()
    runs = batch.grade(course, ASSIGNMENT, parts=2, timeout=AUTOGRADE_SECONDS)
    wall = time.monotonic() - start
    print(f"\nautograded {len(STUDENTS)} students in 2 processes on PostgreSQL: {wall:.0f} s")
    return {"assignment": a, "course": course, "db_url": db_url, "server": server,
            "password": password, "runs": runs, "handed_in": handed_in}


def hand_in(course: Path, notebooks: dict[str, bytes]) -> None:
    for sid, notebook in notebooks.items():
        path = course / "submitted" / sid / ASSIGNMENT / f"{ASSIGNMENT}.ipynb"
        path.parent.mkdir(parents=True)
        path.write_bytes(notebook)


@pytest.fixture(scope="session")
def sequential(graded, tmp_path_factory) -> Path:
    """The same submissions in a course of the repository's own config (SQLite), graded by one
    process: what the partitions must reproduce."""
    course = make_course(tmp_path_factory.mktemp("sequential") / "course", [ASSIGNMENT])
    hand_in(course, graded["handed_in"])
    (run,) = batch.grade(course, ASSIGNMENT, parts=1, timeout=AUTOGRADE_SECONDS)
    assert run.returncode == 0, run.log[-4000:]
    return course


def scores(db_url: str) -> dict[str, tuple[float, float]]:
    with Gradebook(db_url, "rlcourse") as gb:
        return {s.student.id: (float(s.score), float(s.max_score))
                for s in gb.find_assignment(ASSIGNMENT).submissions}


def grade_rows(graded: dict) -> list[tuple]:
    """Every grade row of the assignment, straight from PostgreSQL: (student, notebook, cell,
    row id, automatic score, manual score), ordered."""
    db = graded["server"].connect("grader", graded["password"], "rlcourse")
    try:
        with db.cursor() as cur:
            cur.execute("""
                SELECT sa.student_id, n.name, c.name, g.id, g.auto_score, g.manual_score
                FROM grade g
                JOIN submitted_notebook sn ON g.notebook_id = sn.id
                JOIN submitted_assignment sa ON sn.assignment_id = sa.id
                JOIN assignment a ON sa.assignment_id = a.id
                JOIN notebook n ON sn.notebook_id = n.id
                JOIN base_cell c ON g.cell_id = c.id
                WHERE a.name = %s
                ORDER BY 1, 2, 3""", (ASSIGNMENT,))
            return cur.fetchall()
    finally:
        db.close()


def test_both_graders_succeed(graded):
    assert [run.students for run in graded["runs"]] == HALVES
    for run in graded["runs"]:
        assert run.returncode == 0, run.log[-4000:]
        assert "There was an error processing" not in run.log, run.log[-4000:]
        for sid in STUDENTS:  # each grader graded its own half, and only that
            assert (f"{sid}/{ASSIGNMENT}" in run.log) == (sid in run.students), (sid, run.log)


def test_partitions_give_the_sequential_grades_and_feedback(graded, sequential):
    """Split in two against PostgreSQL or graded in one SQLite run: every test cell of every
    student has the same score, and every feedback page is the same file."""
    for sid in STUDENTS:
        assert (cell_scores(graded["db_url"], sid)
                == cell_scores(f"sqlite:///{sequential / 'gradebook.db'}", sid)), sid
        page = Path("feedback", sid, ASSIGNMENT, f"{ASSIGNMENT}.html")
        assert (graded["course"] / page).read_bytes() == (sequential / page).read_bytes(), sid


def cell_scores(db_url: str, sid: str) -> dict[str, float | None]:
    with Gradebook(db_url, "rlcourse") as gb:
        nb = gb.find_submission_notebook(ASSIGNMENT, ASSIGNMENT, sid)
        return {g.name: g.auto_score for g in nb.grades}


def test_one_submission_per_student_with_its_score(graded):
    a = graded["assignment"]
    want = {sid: (CASES[case].expected(a), a.max_score) for sid, case in STUDENTS.items()}
    # A score of 0 on every test of one student is the grader's trusted kernel stopping: the
    # reason is only in the graders' logs, so show them.
    assert scores(graded["db_url"]) == want, [log[-4000:] for log in graded["logs"]]
    db = graded["server"].connect("grader", graded["password"], "rlcourse")
    try:
        with db.cursor() as cur:
            cur.execute("SELECT student_id, count(*) FROM submitted_assignment GROUP BY 1")
            assert dict(cur.fetchall()) == dict.fromkeys(STUDENTS, 1)
            cur.execute("SELECT id FROM student ORDER BY id")
            assert [r[0] for r in cur.fetchall()] == sorted(STUDENTS)
    finally:
        db.close()


def test_one_grade_row_per_test_cell(graded):
    with Gradebook(graded["db_url"], "rlcourse") as gb:
        cells = sorted((nb.name, c.name) for nb in gb.find_assignment(ASSIGNMENT).notebooks
                       for c in nb.grade_cells)
    auto = {g for g, _, _ in graded["assignment"].grade_cells}  # the autograded ones
    assert auto <= {cell for _, cell in cells}
    rows = grade_rows(graded)
    for sid in STUDENTS:
        mine = [(nb, cell) for student, nb, cell, *_ in rows if student == sid]
        assert mine == cells, sid
    # every autograded cell has its score (a written answer, if any, waits for a person)
    missing = [(s, c) for s, _, c, _, score, _ in rows if c in auto and score is None]
    assert not missing, missing


def test_regrading_one_student_leaves_the_others_unchanged(graded):
    """Student ``dev`` hands in the blank release instead: ``autograde --force --student=dev``
    gives them 0 and changes no row of anyone else (same ids, same scores)."""
    course, a = graded["course"], graded["assignment"]
    before_scores, before_rows = scores(graded["db_url"]), grade_rows(graded)
    path = course / "submitted" / "dev" / ASSIGNMENT / f"{ASSIGNMENT}.ipynb"
    path.write_bytes(as_bytes(a.release))
    nbgrader("autograde", ASSIGNMENT, "--force", "--student=dev", cwd=course, timeout=600)
    after_scores, after_rows = scores(graded["db_url"]), grade_rows(graded)
    assert after_scores == dict(before_scores, dev=(0.0, a.max_score))
    assert before_scores["dev"][0] > 0  # the re-run did change dev's grade
    assert [r for r in after_rows if r[0] != "dev"] == [r for r in before_rows if r[0] != "dev"]
    assert len(after_rows) == len(before_rows)
