"""``rlcourse check NOTEBOOK``: grade a notebook exactly as the instructor's autograder would.
(``rlcourse grade ASSIGNMENT``, the instructor's command for a whole class: rlcourse.grader.batch.)

The learner's file is only read. A temporary nbgrader course directory gets the instructor's
source (``solutions/<assignment>/``, hidden tests included) and a copy of the notebook as the
submission of a student ``self``; then the real ``nbgrader generate_assignment`` runs there,
and nbgrader's ``autograde`` and ``generate_feedback`` (in one process, through nbgrader's Python
API, as Formgrader runs them). The score comes from that course's gradebook, so it is the
instructor's score by construction. Afterwards the temporary course is deleted, all but the
feedback page. The generated assignment is kept in ``~/.cache/rlcourse/`` for the next check,
under a digest of the source, the config and nbgrader's version. The report says which
protections of the grading sandbox this machine provides (none on Windows).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import nbformat
from traitlets.config import PyFileConfigLoader

from rlcourse.grader import batch
from rlcourse.grader.kernel import LimitedKernelManager
from rlcourse.grader.read import unreadable

STUDENT = "self"
# On a learner's own machine the check may grade unconfined (it says so): it is their code.
SELF_CHECK = ["--LimitedKernelManager.require_bubblewrap=False"]
# Messages of the grader (rlcourse.grader.read, .execute) that concern the whole notebook.
WHOLE_NOTEBOOK = ("NotGraded: ", "NotRun: ")


class CheckError(Exception):
    """The notebook can't be graded; the message says why in plain words."""


@dataclass
class TestRow:
    grade_id: str
    score: float
    max_score: float
    message: str
    manual: bool = False  # a written answer: the instructor grades it by hand, later

    @property
    def passed(self) -> bool:
        return self.score >= self.max_score


@dataclass
class Report:
    assignment: str
    rows: list[TestRow]
    feedback: Path | None  # None: nbgrader generate_feedback failed (``feedback_error`` says how)
    sandbox: str  # what confines the grading kernel here (rlcourse.grader.sandbox.describe)
    notebook: Path | None = None
    feedback_error: str = ""

    @property
    def score(self) -> float:
        """Points earned in the autograded tests."""
        return sum(r.score for r in self.rows if not r.manual)

    @property
    def max_score(self) -> float:
        """Points the autograded tests can give."""
        return sum(r.max_score for r in self.rows if not r.manual)

    @property
    def manual_points(self) -> float:
        """Points of the written answers, which the instructor grades by hand."""
        return sum(r.max_score for r in self.rows if r.manual)


def course_root() -> Path:
    """The course directory: the repository that holds this package, ``nbgrader_config.py``
    and ``solutions/``."""
    root = Path(__file__).resolve().parents[2]
    if not (root / "nbgrader_config.py").is_file() or not (root / "solutions").is_dir():
        raise CheckError(f"no course directory at {root}: rlcourse check needs the repository "
                         "(nbgrader_config.py and solutions/), installed with `pip install -e .`")
    return root


def read_notebook(path: Path) -> nbformat.NotebookNode:
    """The notebook at ``path``, or a :class:`CheckError` naming what is wrong with the file."""
    if not path.is_file():
        raise CheckError(f"{path}: no such file")
    reason = unreadable(path)  # the same words the instructor's autograder puts in the feedback
    if reason:
        raise CheckError(f"{path}: {reason}. Open the exercise again (download or fetch it anew "
                         "if the file is broken) and copy your solutions into it.")
    return nbformat.read(path, as_version=4)


def grade_ids(nb: nbformat.NotebookNode) -> set[str]:
    ids = set()
    for cell in nb.cells:
        meta = cell.get("metadata", {}).get("nbgrader")
        if isinstance(meta, dict) and isinstance(meta.get("grade_id"), str):
            ids.add(meta["grade_id"])
    return ids


def find_assignment(nb: nbformat.NotebookNode, path: Path, root: Path) -> str:
    """The assignment a notebook belongs to: the one whose graded cells it carries."""
    ids = grade_ids(nb)
    if not ids:
        raise CheckError(f"{path}: this notebook has no nbgrader cells — is it an exercise "
                         "notebook from exercises/?")
    overlap = {}
    for source in sorted(root.glob("solutions/*/*.ipynb")):
        overlap[source.parent.name] = len(ids & grade_ids(read_notebook(source)))
    best = max(overlap, key=overlap.get, default=None)
    if best is None or overlap[best] == 0:
        raise CheckError(f"{path}: its graded cells match no assignment in {root / 'solutions'}")
    return best


def _run(args: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    """This Python with ``args`` (nbgrader's steps) in ``cwd``, bounded by ``timeout``."""
    # nbgrader runs `alembic` from PATH: the one installed beside this Python.
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    env = dict(os.environ, RLCOURSE_PROGRESS="0", PATH=path)
    try:
        return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise CheckError(f"grading did not finish within {timeout:g} s") from None


def _last_line(text: str) -> str:
    """The last non-empty line of a command's output: usually its error."""
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[-1].strip()[:300] if lines else ""


def _cell_message(cell: nbformat.NotebookNode) -> str:
    """Why a test cell failed, from its outputs: the error, or the stderr nbgrader penalises."""
    for output in cell.get("outputs", []):
        if output.output_type == "error":
            return f"{output.ename}: {output.evalue}"
    for output in cell.get("outputs", []):
        if output.output_type == "stream" and output.name == "stderr":
            return "the cell printed to stderr (nbgrader fails it): " + output.text.strip()[:300]
    return ""


def sandbox_status(root: Path) -> str:
    """The line that says what confines the grading kernel on this machine, with the limits of
    the course's ``nbgrader_config.py``."""
    config = PyFileConfigLoader("nbgrader_config.py", path=str(root)).load_config()
    return LimitedKernelManager(config=config).protections()[0]


def cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rlcourse" / "check"


def _source_digest(root: Path, assignment: str) -> str:
    """What ``generate_assignment`` makes depends on: the source, the config, nbgrader."""
    import nbgrader

    digest = hashlib.sha256(nbgrader.__version__.encode())
    for path in [root / "nbgrader_config.py",
                 *sorted(p for p in (root / "solutions" / assignment).rglob("*") if p.is_file())]:
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


def prepared_course(root: Path, assignment: str, timeout: float = 600) -> Path:
    """A course directory in which ``assignment`` is generated (its gradebook knows the cells),
    made once per version of the source and reused: generating costs seconds per check."""
    prepared = cache_dir() / f"{assignment}-{_source_digest(root, assignment)}"
    if (prepared / "gradebook.db").is_file():
        return prepared
    prepared.parent.mkdir(parents=True, exist_ok=True)
    building = Path(tempfile.mkdtemp(prefix=f".{assignment}-", dir=prepared.parent))
    try:
        shutil.copytree(root / "solutions" / assignment, building / "solutions" / assignment)
        shutil.copy(root / "nbgrader_config.py", building / "nbgrader_config.py")
        done = _run(["-m", "nbgrader", "generate_assignment", assignment, "--force"], building,
                    timeout)
        if done.returncode != 0:
            raise CheckError(f"could not prepare the assignment {assignment}:\n"
                             f"{done.stderr[-2000:]}")
        if prepared.exists() and not (prepared / "gradebook.db").is_file():
            shutil.rmtree(prepared, ignore_errors=True)  # a broken copy (say, emptied by hand)
        try:
            building.rename(prepared)  # atomic: a check running at the same time sees all or none
        except OSError:  # another check made it first; it is the same
            pass
    finally:
        shutil.rmtree(building, ignore_errors=True)
    return prepared


def grade(notebook: Path, workdir: Path, timeout: float = 600,
          options: Sequence[str] = ()) -> Report:
    """Grade a copy of ``notebook`` in a fresh course directory under ``workdir``.

    ``options`` are extra command-line settings for ``nbgrader autograde`` (e.g. a shorter
    ``--GuardedExecute.solution_timeout`` in tests); ``timeout`` bounds each nbgrader command.
    """
    root = course_root()
    nb = read_notebook(notebook)
    assignment = find_assignment(nb, notebook, root)
    course = workdir / "course"
    shutil.copytree(prepared_course(root, assignment, timeout), course)
    submitted = course / "submitted" / STUDENT / assignment
    submitted.mkdir(parents=True)
    shutil.copy(notebook, submitted / f"{assignment}.ipynb")

    done = _run(["-c", STEPS, assignment, *SELF_CHECK, *options], course, timeout)
    if done.returncode not in (0, FEEDBACK_FAILED) or not graded_files(
            course, assignment, STUDENT)[0].is_file():
        raise CheckError(f"nbgrader autograde failed on {notebook}:\n{done.stderr[-2000:]}")
    return read_report(course, assignment, STUDENT, notebook, feedback_error=_last_line(
        done.stderr) if done.returncode == FEEDBACK_FAILED else "")


# The self-check's two nbgrader steps in one process, through nbgrader's Python API (as
# Formgrader runs them): nbgrader's start (its imports, the config, the gradebook) costs one to
# two seconds, which a learner would otherwise wait for twice.
STEPS = "import sys; from rlcourse.grader.cli import autograde_and_feedback as run; " \
        "sys.exit(run(sys.argv[1], sys.argv[2:]))"
FEEDBACK_FAILED = 3  # the exit of STEPS when autograde succeeded and generate_feedback did not


def autograde_and_feedback(assignment: str, options: Sequence[str]) -> int:
    """In the course directory that is the working folder: ``nbgrader autograde`` of the
    self-check's student with ``options`` (command-line settings), then ``generate_feedback``.
    nbgrader logs to stderr, and a failed step's last line there is its reason; the exit is 0,
    1 (autograde failed) or ``FEEDBACK_FAILED``."""
    from nbgrader.apps import NbGraderAPI
    from nbgrader.apps.baseapp import NbGrader

    app = NbGrader.instance()  # reads nbgrader_config.py as the nbgrader command does
    app.initialize(list(options))
    # The API first looks at the exchange, which a self-check has none of, and would log a
    # critical "Unwritable directory, please contact your instructor" that is not true here.
    logging.disable(logging.CRITICAL)
    try:
        api = NbGraderAPI(app.coursedir, app.authenticator, parent=app)
    finally:
        logging.disable(logging.NOTSET)
    for step, failed in ((api.autograde, 1), (api.generate_feedback, FEEDBACK_FAILED)):
        result = step(assignment, STUDENT, force=True)
        if not result["success"]:
            print(failure_reason(result.get("log", "") + result.get("error", "")),
                  file=sys.stderr)
            return failed
    return 0


def failure_reason(log: str) -> str:
    """The last exception a failed nbgrader step's log names, other than nbgrader's own, which
    only points back at the traceback above it."""
    named = [line.strip() for line in log.splitlines()
             if re.match(r"\s*(\w+\.)*\w+(Error|Exception|Exit)\b", line)
             and "NbGraderException" not in line]
    return named[-1] if named else "nbgrader gave no reason"


def graded_files(course: Path, assignment: str, student: str) -> tuple[Path, Path]:
    """Where nbgrader writes ``student``'s autograded notebook and feedback page."""
    name = f"{assignment}/{assignment}"
    return (course / "autograded" / student / f"{name}.ipynb",
            course / "feedback" / student / f"{name}.html")


def read_report(course: Path, assignment: str, student: str, notebook: Path | None = None,
                feedback_error: str = "") -> Report:
    """The report of ``student``'s graded ``assignment`` in the nbgrader ``course``: the scores
    from its gradebook, the reasons from the autograded notebook, the feedback page unless
    ``feedback_error`` says why it could not be made. The self-check reads its temporary course
    so; any graded course (a class's) reads the same, one student at a time."""
    from nbgrader.api import Gradebook

    autograded, feedback = graded_files(course, assignment, student)
    graded = nbformat.read(autograded, as_version=4)
    cells = {c.metadata["nbgrader"]["grade_id"]: c for c in graded.cells
             if c.metadata.get("nbgrader", {}).get("grade")}
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gradebook:
        submission = gradebook.find_submission_notebook(assignment, assignment, student)
        rows = [TestRow(g.name, float(g.score), float(g.max_score),
                        _cell_message(cells[g.name]) if g.name in cells else "cell missing",
                        manual=bool(g.needs_manual_grade))
                for g in sorted(submission.grades, key=lambda g: list(cells).index(g.name)
                                if g.name in cells else len(cells))]
    failed = bool(feedback_error) or not feedback.is_file()
    return Report(assignment, rows, None if failed else feedback, sandbox_status(course),
                  notebook, feedback_error=feedback_error)


def print_report(report: Report) -> None:
    print(f"{report.notebook}: assignment {report.assignment} (recognised by its graded cells)")
    print(report.sandbox)
    # A reason that applies to the whole notebook (not graded, kernel stopped) is shown once.
    shared = {r.message for r in report.rows if r.message.startswith(WHOLE_NOTEBOOK)}
    if len(shared) == 1:
        print(shared.pop().split(": ", 1)[1])
    width = max(len(r.grade_id) for r in report.rows)
    print(f"{'test':<{width}}  points      result  message")
    for r in report.rows:
        verdict = "later" if r.manual else "pass" if r.passed else "FAIL"
        first, *rest = (r.message or "").splitlines() or [""]
        if r.manual:
            first, rest = "a written answer: your instructor grades it by hand", []
        if first.startswith(WHOLE_NOTEBOOK):
            first, rest = first.split(":", 1)[0] + " (see above)", []
        print(f"{r.grade_id:<{width}}  {r.score:>4g} / {r.max_score:<4g}  {verdict:<6}  {first}")
        for line in rest[:8]:
            print(f"{'':<{width}}  {'':11}  {'':6}  {line}")
    pending = (f"  (autograded; + {report.manual_points:g} points of written answers, graded "
               "by hand)" if report.manual_points else "")
    print(f"{'total':<{width}}  {report.score:>4g} / {report.max_score:<4g}{pending}")
    if report.feedback is None:
        print(f"feedback: not generated (nbgrader generate_feedback failed: "
              f"{report.feedback_error or 'no reason given'}); the scores above stand")
    else:
        print(f"feedback (a temporary copy; your notebook is unchanged): {report.feedback}")


def grade_class(args: argparse.Namespace) -> int:
    try:
        only, parts = batch.parse_partition(args.partition) if args.partition else (None,
                                                                                    args.workers)
        runs = batch.grade(args.course.resolve(), args.assignment, parts, only,
                           args.nbgrader_options)
    except ValueError as error:
        print(f"rlcourse grade: {error}", file=sys.stderr)
        return 2
    for run in runs:
        status = "done" if run.returncode == 0 else f"FAILED (exit {run.returncode})"
        print(f"partition of {len(run.students)} students: {status} in {run.seconds:.0f} s")
        if run.returncode != 0:
            print(run.log[-4000:], file=sys.stderr)
    return 0 if all(run.returncode == 0 for run in runs) else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rlcourse", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check", help="grade a notebook as the autograder would")
    check.add_argument("notebook", type=Path)
    klass = sub.add_parser("grade", help="autograde a class and generate its feedback, split by "
                           "student into partitions graded side by side (rlcourse.grader.batch)")
    klass.add_argument("assignment")
    klass.add_argument("--course", type=Path, default=Path.cwd(),
                       help="the nbgrader course directory (default: this folder)")
    split = klass.add_mutually_exclusive_group()
    split.add_argument("--workers", type=int, default=1,
                       help="partitions graded at once on this machine (default 1)")
    split.add_argument("--partition", metavar="K/N",
                       help="grade partition K of N alone (one pod of a Kubernetes indexed Job)")
    klass.epilog = ("Options for nbgrader go after --, e.g. "
                    "rlcourse grade q_learning -- --CourseDirectory.db_url=...")
    return parser


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """The command line; what follows ``--`` is passed to nbgrader (``grade`` only)."""
    argv = list(argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    parser = build_parser()
    args = parser.parse_args(argv[:cut])
    args.nbgrader_options = argv[cut + 1:]
    if args.nbgrader_options and args.command != "grade":
        parser.error("only `rlcourse grade` passes options after -- to nbgrader")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.command == "grade":
        return grade_class(args)

    workdir = Path(tempfile.mkdtemp(prefix="rlcourse-check-"))
    try:
        report = keep_only_the_feedback(grade(args.notebook.resolve(), workdir), workdir)
    except CheckError as error:
        print(f"rlcourse check: {error}", file=sys.stderr)
        return 2
    finally:  # what is left: the feedback page, or nothing
        shutil.rmtree(workdir / "course", ignore_errors=True)
        if not any(workdir.iterdir()):
            workdir.rmdir()
    print_report(report)
    return 0 if report.score == report.max_score else 1


def keep_only_the_feedback(report: Report, workdir: Path) -> Report:
    """The report, its feedback page moved out of the temporary course (which is then deleted:
    a copy of the instructor's source and a gradebook per check would pile up in the temporary
    folder) to ``workdir``, the one file a check leaves behind."""
    if report.feedback is None:
        return report
    kept = workdir / report.feedback.name
    report.feedback.replace(kept)
    return replace(report, feedback=kept)


if __name__ == "__main__":
    sys.exit(main())
