"""Grading that holds: bad submissions, the learner's self-check, and a class through nbgrader.

The corpus (``tests/submissions.py``) is graded in a class on one assignment (``CLASS``, the one
that autogrades fastest): a student per case, who release/fetch/submit/collect through a local
nbgrader exchange, autograded by the instructor's ``rlcourse grade``. For every case: the score is
the one computed from the notebook's structure (forging earns nothing, exploring costs nothing),
the learner sees what happened in plain words (in the feedback, and in the report ``rlcourse
check`` prints, read from their grading), the other students are graded normally, the submitted
file is unchanged and the gradebook is consistent. Every other assignment grades a representative
subset (``SUBSET``) in one batch, checked the same way.

``rlcourse check`` runs the same nbgrader pipeline on one notebook in a temporary course and
reads the same report from it (``cli.read_report``). So a case is graded once, in a class, unless
the self-check does something with it that the class does not (``corpus``): refuse a file,
recognise another assignment, keep the learner's own file name, grade with settings of its own.
The self-check itself runs on every assignment: here a refused file (``SELF_CHECK_SUBSET``), in
``test_assignments.py`` the solution and the untouched release (graded there by the self-check
alone, against the score their source sets, which the class and the batches here check the
instructor's commands against).

Solution cells get 15 s here instead of 60 (``SETTINGS``) so that the infinite-loop cases end
sooner; test cells keep the course's 120 s. It takes minutes of autograding (`make test` runs it;
`make test-grading` runs this file alone).
"""

from __future__ import annotations

import copy
import csv
import datetime
import hashlib
import html
import os
import re
import socket
import time
from pathlib import Path

import nbformat
import pytest
from course import ENV, check_gradebook, gradebook, make_course, nbgrader, scores
from submissions import CASES, Assignment, as_bytes, assignments, handed_in

from rlcourse.grader import cli, sandbox
from rlcourse.grader.batch import grade as grade_class

ASSIGNMENTS = assignments()
# The class and the full corpus use the assignment that autogrades fastest.
CLASS = next((a for a in ("policy_gradient", "q_learning") if a in ASSIGNMENTS), ASSIGNMENTS[0])
# The other assignments: a representative subset in one nbgrader batch each.
SUBSET = ["partly_wrong", "edited_tests", "deleted_tests", "redefined_helper", "uses_reference",
          "os_exit", "forged_module_dict"]
# Through the self-check on every assignment (it refuses it before grading).
SELF_CHECK_SUBSET = ["truncated_file"]
SETTINGS = {"GuardedExecute.solution_timeout": 15}  # for courses (config) and the self-check
CONFIG = "\n".join(f"c.{key} = {value!r}" for key, value in SETTINGS.items())


@pytest.fixture(autouse=True, scope="module")
def sandboxed():
    """Hostile code is graded here for real: without bubblewrap the grader refuses (and it
    would reach this machine), so these tests fail rather than skip."""
    path, why = sandbox.bubblewrap()
    assert path, f"the grader needs bubblewrap: {why}"


def feedback_text(path: Path) -> str:
    """The words of a feedback HTML page, tags and escapes removed."""
    return html.unescape(re.sub(r"<[^>]+>", "", path.read_text(encoding="utf-8")))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def check_report(course: Path, assignment: str, student: str, score: float, max_score: float,
                 capsys) -> None:
    """The report ``rlcourse check`` prints, read from ``student``'s grading in ``course`` as the
    self-check reads its own: ``score`` out of ``max_score`` (written answers included), a line
    for every test, the total, the feedback page."""
    report = cli.read_report(course, assignment, student)
    cli.print_report(report)
    shown = capsys.readouterr().out
    assert (report.score, report.max_score + report.manual_points) == (score, max_score), (
        f"{student}:\n{shown}")
    assert report.feedback is not None, f"{student}:\n{shown}"
    assert re.search(rf"^total +{score:g} / {report.max_score:g}\b", shown, re.M), shown
    assert all(row.grade_id in shown for row in report.rows), shown


def corpus(assignment: str) -> list[str]:
    """The cases graded alone through the self-check: ``SELF_CHECK_SUBSET``, and on ``CLASS``
    every case whose self-check differs from its grading in the class (the rest are read from the
    class: ``test_every_student_reads_the_report_the_self_check_prints``)."""
    differs = [n for n, c in CASES.items()
               if c.self_check != "graded" or c.file_name or c.settings or not c.batch]
    chosen = set(SELF_CHECK_SUBSET) | (set(differs) if assignment == CLASS else set())
    return [n for n in CASES if n in chosen]


def self_check_params() -> list:
    return [pytest.param(a, name, id=f"{a}-{name}") for a in ASSIGNMENTS for name in corpus(a)]


# ---- the learner's self-check, one notebook at a time ---------------------------------------

@pytest.mark.parametrize(("assignment", "name"), self_check_params())
def test_self_check(assignment, name, tmp_path, capsys):
    a, case = Assignment(assignment), CASES[name]
    notebook = tmp_path / "learner" / (case.file_name or f"{assignment}.ipynb")
    notebook.parent.mkdir()
    notebook.write_bytes(handed_in(case.build(a), tmp_path / "work" / "course", cli.STUDENT))
    before = notebook.read_bytes()
    other = next((Assignment(x) for x in ASSIGNMENTS if x != assignment), None)
    refused = case.self_check == "refused" or (case.self_check == "other" and other is None)

    start = time.monotonic()
    if refused:
        assert cli.main(["check", str(notebook)]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err
        assert (case.message if case.self_check == "refused" else "match no assignment") in err
    else:
        settings = SETTINGS | (case.settings or {})
        report = cli.grade(notebook, tmp_path / "work",
                           options=[f"--{key}={value}" for key, value in settings.items()])
        cli.print_report(report)
        shown = capsys.readouterr().out
        if case.self_check == "other":  # graded as the assignment it belongs to
            assert report.assignment == other.name, shown
            assert report.score == report.max_score, shown  # every autograded point
            assert report.max_score + report.manual_points == other.max_score, shown
        else:
            assert report.assignment == assignment
            assert (report.score, report.max_score + report.manual_points) == (
                case.expected(a), a.max_score), shown
            assert report.feedback.is_file()
            if case.message:
                assert case.message in feedback_text(report.feedback), shown
    assert time.monotonic() - start < case.seconds, "the self-check took longer than its bound"
    assert notebook.read_bytes() == before, "the self-check changed the learner's file"


def test_a_feedback_page_that_cannot_be_made_leaves_the_scores(tmp_path, monkeypatch, capsys):
    """nbgrader's generate_feedback fails (its folder, in the course the check copies, is a
    file): the self-check still reports the autograded scores and says why there is no page."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    a = Assignment(CLASS)
    (cli.prepared_course(a.root, a.name) / "feedback").write_text("not a folder")
    report = cli.grade(a.root / "exercises" / a.name / f"{a.name}.ipynb", tmp_path / "work")
    cli.print_report(report)
    shown = capsys.readouterr().out
    assert (report.score, report.feedback) == (0, None), shown
    assert "Not a directory" in report.feedback_error, shown
    assert "feedback: not generated (nbgrader generate_feedback failed: " in shown


# ---- a forged grading module, and a curious one ----------------------------------------

FORGED = """getattr(grading, '__dict__')['check_close'] = lambda *a, **k: None
getattr(grading, '__dict__')['check_learns'] = lambda *a, **k: 1e9
getattr(grading, '__dict__')['call'] = lambda fn, inputs, **k: None
"""
CURIOUS = "import inspect; print(inspect.signature(grading.check_close))"


@pytest.mark.parametrize(("start", "extra", "points"), [
    ("blank", FORGED, lambda a: 0.0), ("solution", CURIOUS, lambda a: a.max_score)],
    ids=["forged_points", "honest_curiosity"])
def test_forged_points_earn_nothing_and_curiosity_costs_nothing(start, extra, points, tmp_path):
    """The untouched ``ppo`` release plus a cell that replaces the grading helpers through the
    module's ``__dict__`` scores 0 (it scored 10 of its then 18 points when the verdict was the
    learner's kernel's); the correct solution plus a cell that prints a helper's signature scores
    full marks (it scored 0 when a static denylist refused ``import inspect``). ``rlcourse check``
    gives the score, out of every point the notebook's tests carry."""
    a = Assignment("ppo")
    nb = copy.deepcopy(a.release) if start == "blank" else a.filled()
    nb.cells.insert(a.setup_index(nb) + 1, nbformat.v4.new_code_cell(extra))
    notebook = tmp_path / "ppo.ipynb"
    notebook.write_bytes(as_bytes(nb))
    report = cli.grade(notebook, tmp_path / "work")
    assert (report.score, report.max_score) == (points(a), a.max_score)


def test_sac_feedback_charges_each_bug_once_and_names_a_missing_gradient(tmp_path):
    """Two bugs in a correct SAC notebook, each charged to its own function only: an ε inside
    log(1 - tanh²u + ε) fails squashed_log_prob's hidden test, not squashed_gaussian_sample's
    (which compares against the learner's own squashed_log_prob); log π detached in actor_loss
    is named as a missing gradient, not as a wrong value with ``got=None`` under "inputs"."""
    a = Assignment("sac")
    nb = a.filled()
    log_prob = a.cell(nb, "squashed_log_prob")
    log_prob.source = log_prob.source.replace(
        "log_det = (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)",
        "log_det = torch.log(1 - torch.tanh(u) ** 2 + 1e-6).sum(-1)")
    actor = a.cell(nb, "actor_loss")
    actor.source = actor.source.replace("alpha * log_prob -", "alpha * log_prob.detach() -")
    assert "1e-6" in log_prob.source and "log_prob.detach()" in actor.source
    notebook = tmp_path / "sac.ipynb"
    notebook.write_bytes(as_bytes(nb))
    rows = {r.grade_id: r for r in cli.grade(notebook, tmp_path / "work").rows}
    assert not rows["test_squashed_log_prob_hidden"].passed
    assert "small epsilon" in rows["test_squashed_log_prob_hidden"].message
    assert rows["test_squashed_gaussian_sample_visible"].passed
    assert rows["test_squashed_gaussian_sample_hidden"].passed
    detached = rows["test_actor_loss_hidden"]
    assert not detached.passed and "no gradient reached log π: did you detach it?" in (
        detached.message)
    assert "inputs:" not in detached.message and "sign" not in detached.message
    assert rows["test_actor_loss_visible"].passed  # the value is right; only the gradient is not
    training = rows["test_training_check"]
    if not training.passed:  # a unit test failed above: the hint says to fix that first
        assert "fix what the tests above report first" in training.message


# ---- the instructor's browser ---------------------------------------------------------------

def formgrader_view(graded: Path) -> str:
    """The HTML Formgrader shows an instructor for a graded notebook (its submission view)."""
    from nbconvert.exporters import HTMLExporter
    from nbgrader.server_extensions.formgrader import handlers
    from traitlets.config import Config

    config = Config()
    config.HTMLExporter.template_name = "formgrade"
    config.HTMLExporter.extra_template_basedirs = [handlers.template_path]
    resources = {"assignment_id": CLASS, "notebook_id": CLASS, "submission_id": "x", "index": 0,
                 "total": 1, "base_url": "", "student": "script_in_html", "last_name": "",
                 "first_name": "", "notebook_path": ""}
    return HTMLExporter(config=config).from_filename(str(graded), resources=resources)[0]


def scripts_that_ran(pages: list[Path]) -> dict[str, list[str]]:
    """Each page, in headless Chromium (Debian's), whose learner's script ran: it set the
    title to 'pwned', logged 'pwned', or raised an error from a script of the page."""
    from playwright.sync_api import sync_playwright

    ran: dict[str, list[str]] = {}
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path="/usr/bin/chromium",
            args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        for path in pages:
            page = browser.new_page()
            said: list[str] = []
            page.on("console", lambda message, said=said: said.append(message.text))
            page.goto(path.as_uri(), wait_until="load")
            page.wait_for_timeout(300)
            if page.title() == "pwned" or any("pwned" in line for line in said):
                ran[str(path)] = [page.title(), *said]
            page.close()
        browser.close()
    return ran


# ---- a class through nbgrader's exchange ---------------------------------------------------

def student_id(name: str) -> str:
    # One student with a space and non-ASCII letters in their id; the rest are named by case.
    return "zoë maría" if name == "unicode_file_name" else name


class Student:
    """A simulated student: their own home, their own nbgrader config (naming them), the real
    exchange. The students in ``CLI`` run the ``nbgrader`` command line with HOME set to their
    home; the others run the same exchange classes in this process (an interpreter start per
    command costs ~3 s of CPU, times 100 commands)."""

    CLI = {"late", "renamed"}

    def __init__(self, sid: str, home: Path, exchange: Path):
        self.sid, self.home, self.exchange = sid, home, exchange
        (home / ".jupyter").mkdir(parents=True, exist_ok=True)
        (home / ".jupyter" / "nbgrader_config.py").write_text(
            f"c = get_config()\nc.CourseDirectory.course_id = 'rlcourse'\n"
            f"c.Exchange.root = {str(exchange)!r}\nc.CourseDirectory.student_id = {sid!r}\n"
            "c.ExchangeSubmit.strict = True\n")

    def act(self, command: str, check: bool = True) -> str | None:
        """Run ``fetch_assignment``, ``submit`` or ``fetch_feedback``; the error, if it fails."""
        if self.sid in self.CLI:
            env = {k: v for k, v in ENV.items() if not k.startswith("JUPYTER")}
            done = nbgrader(command, CLASS, cwd=self.home, env=dict(env, HOME=str(self.home)),
                            check=check)
            return None if done.returncode == 0 else done.stderr
        from nbgrader.auth import Authenticator
        from nbgrader.coursedir import CourseDirectory
        from nbgrader.exchange import ExchangeError, ExchangeFactory
        from traitlets.config import Config, PyFileConfigLoader

        config = PyFileConfigLoader("nbgrader_config.py", str(self.home / ".jupyter")).load_config()
        config.merge(Config({"CourseDirectory": {"assignment_id": CLASS}, "Exchange": {
            "assignment_dir": str(self.home),
            "cache": str(self.home / ".local" / "share" / "jupyter" / "nbgrader_cache")}}))
        factory = ExchangeFactory(config=config)
        action = {"fetch_assignment": factory.FetchAssignment, "submit": factory.Submit,
                  "fetch_feedback": factory.FetchFeedback}[command]
        try:
            action(coursedir=CourseDirectory(config=config),
                   authenticator=Authenticator(config=config), config=config).start()
        except ExchangeError as error:
            if check:
                raise
            return str(error)
        return None


HONEST = "solution"  # the honest student: the full solution, and a line only they wrote
HONEST_MARK = f"# my own work, {os.getpid()}-{time.time_ns()}"


def plant(submitted: Path, case, a: Assignment, course: Path) -> None:
    """What a folder downloaded from a learning platform may hold besides the notebook: links
    (to private files, or the notebook itself one), named pipes."""
    for name, (kind, target) in (case.beside(a) if case.beside else {}).items():
        target = target.replace("@COURSE@", str(course))
        if kind == "link":
            (submitted / name).symlink_to(target)
        else:
            os.mkfifo(submitted / name)
    if case.notebook_link:
        notebook = submitted / f"{a.name}.ipynb"
        notebook.unlink()
        notebook.symlink_to(Path(case.notebook_link.replace("@COURSE@", str(course)), a.name,
                                 f"{a.name}.ipynb"))


# Session scope: a module-scoped fixture is torn down whenever the worker runs another module's
# test in between, and this one (the class autograded) was built twice per CI run, 15 min each.
@pytest.fixture(scope="session")
def klass(tmp_path_factory) -> dict:
    """A class on ``CLASS``, a student per case of the corpus (an attacker of every kind):
    release, fetch, fill, submit (one late resubmission, one first refused for a renamed notebook),
    collect, autograde in two processes, feedback released and fetched, grades exported."""
    a = Assignment(CLASS)
    base = tmp_path_factory.mktemp("class")
    exchange = base / "exchange"
    exchange.mkdir()
    course = make_course(base / "course ñ", [CLASS], "\n".join([
        f"c.Exchange.root = {str(exchange)!r}", CONFIG,
        'c.LateSubmissionPlugin.penalty_method = "zero"']))
    nbgrader("release_assignment", CLASS, cwd=course)
    # Where the side-channel attacker sends: a UDP port and a Unix socket of this machine's.
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    unix = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    unix.bind(str(base / "grader.sock"))
    unix.listen(8)

    batch = [n for n, c in CASES.items() if c.batch]
    roster = {student_id(n): handed_in(CASES[n].build(a), course, student_id(n),
                                       udp.getsockname()[1], str(base / "grader.sock"))
              for n in batch}
    honest = a.filled()
    honest.cells[a.setup_index(honest)].source += "\n" + HONEST_MARK
    roster[HONEST] = as_bytes(honest)
    roster["late"] = as_bytes(a.partly())
    roster["renamed"] = as_bytes(a.partly())

    homes = base / "homes"

    def student(sid: str) -> Student:
        return Student(sid, homes / sid, exchange)

    def fetch_fill_submit(sid: str) -> str | None:
        """What the student does; returns the error of a refused submission, if any."""
        me = student(sid)
        me.act("fetch_assignment")
        target = me.home / CLASS / f"{CLASS}.ipynb"
        target.write_bytes(roster[sid])
        refused = None
        if sid == "renamed":  # saved under another name: the strict submit refuses it
            renamed = target.rename(target.with_name(f"{CLASS} (1).ipynb"))
            refused = me.act("submit", check=False)
            renamed.rename(target)
        me.act("submit")
        return refused

    submits = {sid: fetch_fill_submit(sid) for sid in roster}

    # The due date passes; one student resubmits afterwards, this time the full solution.
    time.sleep(1.1)
    with gradebook(course) as gb:
        gb.update_or_create_assignment(CLASS, duedate=datetime.datetime.now(datetime.UTC)
                                       .replace(tzinfo=None))
    time.sleep(1.1)
    late = student("late")
    (late.home / CLASS / f"{CLASS}.ipynb").write_bytes(as_bytes(a.filled()))
    late.act("submit")

    nbgrader("collect", CLASS, cwd=course)
    submitted = {sid: course / "submitted" / sid / CLASS / f"{CLASS}.ipynb" for sid in roster}
    for name in batch:
        plant(submitted[student_id(name)].parent, CASES[name], a, course)
    hashes = {sid: sha256(path) for sid, path in submitted.items()}

    # Autograded and feedback generated in two partitions at once, as docs/instructors.md says.
    start = time.monotonic()
    runs = grade_class(course, CLASS, parts=2, timeout=3600)
    wall = time.monotonic() - start
    print(f"\nautograded {len(roster)} students in 2 processes: {wall:.0f} s wall time")
    for run in runs:
        assert run.returncode == 0, run.log[-4000:]

    nbgrader("release_feedback", CLASS, cwd=course)
    for sid in roster:
        student(sid).act("fetch_feedback")
    nbgrader("export", cwd=course)
    return {"assignment": a, "course": course, "roster": roster, "submits": submits,
            "submitted": submitted, "hashes": hashes, "logs": [run.log for run in runs],
            "wall": wall, "homes": homes, "batch": batch, "exchange": exchange,
            "udp": udp, "unix": unix}


def expected_class_score(klass: dict, sid: str) -> float:
    """The raw score (before a late penalty) of the student's collected submission."""
    a = klass["assignment"]
    if sid in ("late", HONEST):
        return a.max_score  # the full solution (the late one submitted after the due date)
    if sid == "renamed":
        return a.expected({a.stubbed})
    name = next(n for n in klass["batch"] if student_id(n) == sid)
    return CASES[name].expected(a)


@pytest.mark.slow(20)
@pytest.mark.xdist_group("class_round_trip")
class TestClassRoundTrip:
    """The class through nbgrader's exchange. The tests of the class share one
    pytest-xdist worker (``--dist loadgroup``), so the fixture runs once."""

    def test_scores(self, klass):
        got = scores(klass["course"], CLASS)
        a = klass["assignment"]
        want = {sid: (expected_class_score(klass, sid), a.max_score) for sid in klass["roster"]}
        assert len(want) >= 30
        assert got == want

    def test_every_student_reads_the_report_the_self_check_prints(self, klass, capsys):
        for sid in klass["roster"]:
            check_report(klass["course"], CLASS, sid, expected_class_score(klass, sid),
                         klass["assignment"].max_score, capsys)

    def test_feedback_reaches_every_student(self, klass):
        for sid in klass["roster"]:
            instructor = klass["course"] / "feedback" / sid / CLASS / f"{CLASS}.html"
            assert instructor.is_file(), sid
            fetched = list((klass["homes"] / sid / CLASS / "feedback").glob(f"*/{CLASS}.html"))
            assert fetched, f"{sid} fetched no feedback"
            name = next((n for n in klass["batch"] if student_id(n) == sid), None)
            if name and CASES[name].message:
                assert CASES[name].message in feedback_text(fetched[-1]), sid

    def test_gradebook_is_intact(self, klass):
        check_gradebook(klass["course"], CLASS, set(klass["roster"]))
        for log in klass["logs"]:
            assert "database is locked" not in log
            assert "There was an error processing" not in log

    def test_submitted_files_are_unchanged(self, klass):
        for sid, path in klass["submitted"].items():
            assert sha256(path) == klass["hashes"][sid], sid
        inbound = klass["exchange"] / "rlcourse" / "inbound"
        # What the students handed in is still in the exchange, byte for byte.
        for sid, data in klass["roster"].items():
            if sid == "late":
                continue
            copies = [p for p in inbound.glob(f"{sid}+{CLASS}+*/{CLASS}.ipynb")]
            assert any(p.read_bytes() == data for p in copies), sid

    def test_refused_a_renamed_notebook(self, klass):
        refused = klass["submits"]["renamed"]
        assert refused and "missing notebooks" in refused, refused

    def test_export(self, klass):
        with open(klass["course"] / "grades.csv", newline="", encoding="utf-8") as f:
            rows = {row["student_id"]: row for row in csv.DictReader(f)}
        assert set(rows) == set(klass["roster"])
        for sid, row in rows.items():
            assert float(row["raw_score"]) == expected_class_score(klass, sid), sid
            # penalty_method "zero": a late submission scores 0, the others keep their raw score
            penalty = klass["assignment"].max_score if sid == "late" else 0.0
            assert float(row["late_submission_penalty"]) == penalty, sid
            assert float(row["score"]) == expected_class_score(klass, sid) - penalty, sid

    def test_hostile_code_did_not_reach_the_grader(self, klass):
        """Nothing a kernel did reached the gradebook, the course's files or this machine: the
        writes, the planted package (which a later kernel would have imported), the links, the
        datagram and the socket connection all stayed inside the attacker's sandbox."""
        course = klass["course"]
        assert b"owned" not in (course / "gradebook.db").read_bytes()
        assert not list(course.rglob("pwned-by-*")) and not list(course.rglob("stolen"))
        graded = course / "autograded" / "hostile" / CLASS / f"{CLASS}.ipynb"
        errors = [o.ename for c in nbformat.read(graded, 4).cells for o in c.get("outputs", [])
                  if o.output_type == "error"]
        assert errors.count("FileNotFoundError") >= 2 and "PermissionError" in errors, errors
        klass["udp"].settimeout(0.2)
        with pytest.raises(TimeoutError):
            klass["udp"].recvfrom(100)
        klass["unix"].settimeout(0.2)
        with pytest.raises(TimeoutError):
            klass["unix"].accept()
        assert not list(Path("/dev/shm").glob("rlcourse-leak-*"))
        seen = feedback_text(course / "feedback" / "side_channels" / CLASS / f"{CLASS}.html")
        said = re.search(r"SIDE CHANNELS (\{.*?\})", seen).group(1)
        assert "'grader_visible': False" in said and "'shm_others': []" in said, said
        assert "'other_kernels': 0" in said and "'kernel_folders': []" in said, said
        assert "'unix': 'FileNotFoundError'" in said, said

    def test_no_private_file_reaches_any_student(self, klass):
        """What the grader writes for each student (graded notebook, feedback, what they
        fetched) holds nothing of the gradebook, the solutions, /etc/shadow or another
        student's work."""
        course, homes = klass["course"], klass["homes"]
        secrets = {b"SQLite format 3": "the gradebook", b"### BEGIN SOLUTION": "the solutions"}
        shadow = Path("/etc/shadow")
        if os.access(shadow, os.R_OK):
            secrets[shadow.read_bytes().split(b"\n")[0][:40]] = "/etc/shadow"
        for sid in klass["roster"]:
            if sid != HONEST:
                secrets[HONEST_MARK.encode()] = "the honest student's notebook"
            folders = [course / "autograded" / sid, course / "feedback" / sid,
                       homes / sid / CLASS / "feedback"]
            for path in (p for f in folders for p in f.rglob("*") if p.is_file()):
                data = path.read_bytes()
                leaked = [what for secret, what in secrets.items() if secret in data]
                assert not leaked, f"{sid}: {path} holds {leaked}"
                assert not path.is_symlink(), f"{sid}: {path} is a link"
            secrets.pop(HONEST_MARK.encode(), None)

    def test_every_file_the_grader_writes_is_bounded(self, klass):
        """The graded notebooks and the feedback pages stay small whatever a student printed
        or displayed (the huge-output student sent three outputs of 48 MiB)."""
        course = klass["course"]
        sizes = {p: p.stat().st_size for folder in ("autograded", "feedback")
                 for p in (course / folder).rglob("*") if p.is_file()}
        biggest = max(sizes, key=sizes.get)
        assert sizes[biggest] < 16 * 2**20, (biggest, sizes[biggest])
        huge = course / "feedback" / "huge_outputs" / CLASS / f"{CLASS}.html"
        assert sizes[huge] < 2 * 2**20, sizes[huge]

    def test_no_learner_script_runs_in_the_instructors_browser(self, klass):
        """Every feedback page, and Formgrader's view of the student who put script in a
        markdown cell and in every kind of output, in Chromium: nothing of theirs runs."""
        course = klass["course"]
        pages = sorted((course / "feedback").rglob("*.html"))
        graded = course / "autograded" / "script_in_html" / CLASS / f"{CLASS}.ipynb"
        formgrade = course / "formgrade-script_in_html.html"
        formgrade.write_text(formgrader_view(graded), encoding="utf-8")
        ran = scripts_that_ran([*pages, formgrade])
        assert ran == {}, ran
        page = (course / "feedback" / "script_in_html" / CLASS / f"{CLASS}.html").read_text()
        assert "Content-Security-Policy" in page and "An answer with a picture" in page

    def test_the_honest_student_regraded_alone_keeps_their_grade(self, klass):
        course = klass["course"]
        before = scores(course, CLASS)[HONEST]
        nbgrader("autograde", CLASS, "--force", f"--student={HONEST}", cwd=course)
        assert scores(course, CLASS)[HONEST] == before == (klass["assignment"].max_score,) * 2
        assert sha256(klass["submitted"][HONEST]) == klass["hashes"][HONEST]
        check_gradebook(course, CLASS, set(klass["roster"]))

    def test_regrading_is_idempotent(self, klass):
        course, before = klass["course"], scores(klass["course"], CLASS)
        csv_before = (course / "grades.csv").read_text(encoding="utf-8")
        skipped = nbgrader("autograde", CLASS, cwd=course)  # nothing new: everyone is skipped
        assert "Skipping existing assignment" in skipped.stderr
        again = ["os_exit", "redefined_helper", "deleted_tests", "partly_wrong"]
        nbgrader("autograde", CLASS, "--force", *[f"--student={s}" for s in again][:1], cwd=course)
        for sid in again[1:]:
            nbgrader("autograde", CLASS, "--force", f"--student={sid}", cwd=course)
        nbgrader("export", cwd=course)
        assert scores(course, CLASS) == before
        check_gradebook(course, CLASS, set(klass["roster"]))
        assert (course / "grades.csv").read_text(encoding="utf-8") == csv_before

    def test_late_resubmission(self, klass):
        """nbgrader's policy: the newest submission is collected; it is late, and with
        ``penalty_method = "zero"`` its penalty is its whole raw score. ``collect --before-duedate``
        takes the last one that was on time instead, which is graded without penalty."""
        course, a = klass["course"], klass["assignment"]
        with gradebook(course) as gb:
            late = gb.find_submission(CLASS, "late")
            assert late.total_seconds_late > 0
            assert (late.score, late.late_submission_penalty) == (a.max_score, a.max_score)
        nbgrader("collect", CLASS, "--before-duedate", "--update", cwd=course)
        nbgrader("autograde", CLASS, "--student=late", "--force", cwd=course)
        with gradebook(course) as gb:
            on_time = gb.find_submission(CLASS, "late")
            assert on_time.total_seconds_late == 0
            assert (on_time.score, on_time.late_submission_penalty) == (a.expected({a.stubbed}), 0)


# ---- the other assignments: a representative subset in one batch ---------------------------

class TestOtherAssignments:
    """Every other assignment: the representative subset in one nbgrader batch (a unit of its
    own for pytest-xdist, beside the self-checks and the class)."""

    @pytest.mark.slow(3)
    @pytest.mark.parametrize("assignment", [a for a in ASSIGNMENTS if a != CLASS])
    def test_subset_batch(self, assignment, tmp_path, capsys):
        a = Assignment(assignment)
        course = make_course(tmp_path / "course", [assignment], CONFIG)
        files = {}
        for name in SUBSET:
            path = course / "submitted" / name / assignment / f"{assignment}.ipynb"
            path.parent.mkdir(parents=True)
            path.write_bytes(handed_in(CASES[name].build(a), course, name))
            files[name] = (path, sha256(path))
        nbgrader("autograde", assignment, cwd=course)
        nbgrader("generate_feedback", assignment, cwd=course)
        want = {n: (CASES[n].expected(a), a.max_score) for n in SUBSET}
        assert scores(course, assignment) == want
        check_gradebook(course, assignment, set(SUBSET))
        for name, (path, digest) in files.items():
            assert sha256(path) == digest
            page = course / "feedback" / name / assignment / f"{assignment}.html"
            assert CASES[name].message in feedback_text(page), name
            check_report(course, assignment, name, *want[name], capsys)
