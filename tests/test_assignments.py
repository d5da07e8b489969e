"""The autograder round trip of every assignment, with the real nbgrader and a real gradebook.

Both notebooks of each assignment go through ``rlcourse check`` as a learner runs it (the
course's nbgrader config, the real ``generate_assignment``, ``autograde`` and
``generate_feedback``, a real gradebook), with a cache of its own so that the assignment is
generated afresh in this run: the regenerated release must reproduce the committed
``exercises/`` (stale exercises fail); the solution autogrades to full marks; the untouched
release autogrades to 0, every test cell failing cleanly (the learner's ``NotImplementedError``,
not a crash or a timeout); and the report the self-check prints gives the score the source's
points set. The self-check's autograde is the instructor's command with the instructor's config,
so it is graded once here; the instructor's class commands are checked against the same scores
computed from the source in ``test_submissions.py`` (the class and a batch per assignment).
"""

from __future__ import annotations

import ast
import contextlib
import json
import shutil
from pathlib import Path

import nbformat
import pytest
from IPython.core.inputtransformer2 import TransformerManager
from nbgrader.api import Gradebook
from submissions import Assignment

from rlcourse.grader import cli

ROOT = Path(__file__).resolve().parent.parent
ASSIGNMENTS = sorted(p.parent.name for p in ROOT.glob("solutions/*/*.ipynb"))
STUDENTS = {"solution": "solutions", "blank": "exercises"}  # notebook -> where it is


def notebook_json(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def gradebook_rows(course: Path, assignment: str) -> tuple[tuple[float, float], list[dict]]:
    """(score, max score) of the self-check's student in ``course``, and one row per grade."""
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gradebook:
        submission = gradebook.find_submission(assignment, cli.STUDENT)
        # Code grade cells are tests (autograded); markdown ones are written answers, graded
        # by hand (`grade` and `solution` both set).
        grades = [{"name": g.name, "manual": g.cell.cell_type == "markdown", "auto": g.auto_score,
                   "score": g.score, "max": g.max_score, "pending": g.needs_manual_grade}
                  for nb in submission.notebooks for g in nb.grades]
        return (submission.score, submission.max_score), grades


@pytest.fixture(scope="module")
def graded(request, tmp_path_factory) -> dict:
    """The solution and the untouched release of one assignment, each graded by the self-check
    (``cli.grade``) in a fresh cache, with the learner's file as it was before."""
    assignment = request.param
    work = tmp_path_factory.mktemp(f"check-{assignment}")
    result = {"assignment": assignment, "scores": {}, "grades": {}, "reports": {},
              "courses": {}, "unchanged": {}}
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("XDG_CACHE_HOME", str(work / "cache"))  # generated here, not reused
        result["prepared"] = cli.prepared_course(ROOT, assignment)
        for student, folder in STUDENTS.items():
            notebook = ROOT / folder / assignment / f"{assignment}.ipynb"
            before = notebook.read_bytes()
            result["reports"][student] = cli.grade(notebook, work / student)
            result["unchanged"][student] = notebook.read_bytes() == before
            course = result["courses"][student] = work / student / "course"
            result["scores"][student], result["grades"][student] = gradebook_rows(course,
                                                                                  assignment)
    return result


def per_assignment(assignments: list[str]) -> list:
    # One xdist worker per assignment, so its module-scoped grading runs once.
    return [pytest.param(a, marks=[pytest.mark.xdist_group(a), pytest.mark.slow(3)])
            for a in assignments]


@pytest.mark.parametrize("graded", per_assignment(ASSIGNMENTS), indirect=True)
def test_release_is_generated_from_the_source(graded):
    a = graded["assignment"]
    regenerated = graded["prepared"] / "exercises" / a / f"{a}.ipynb"
    committed = ROOT / "exercises" / a / f"{a}.ipynb"
    assert committed.is_file(), f"exercises/{a}/{a}.ipynb is missing: run `make exercises`"
    assert notebook_json(regenerated) == notebook_json(committed), (
        f"exercises/{a} is stale: it differs from what solutions/{a} generates; "
        "run `make exercises` and commit the result")


@pytest.mark.parametrize("graded", per_assignment(ASSIGNMENTS), indirect=True)
def test_solution_gets_full_marks(graded):
    """Every test cell gives the solution full marks; written answers are pending, not failed."""
    a = graded["assignment"]
    score, max_score = graded["scores"]["solution"]
    grades = graded["grades"]["solution"]
    tests = [g for g in grades if not g["manual"]]
    assert tests and max_score > 0
    failed = [f"{g['name']} ({g['score']}/{g['max']})" for g in tests if g["score"] != g["max"]]
    assert not failed, f"{a}: the solution lost points in {', '.join(failed)}"
    # nbgrader leaves a manually graded answer that differs from the release without an automatic
    # score and flagged for the instructor; until graded it counts 0 of its points.
    not_pending = [g["name"] for g in grades if g["manual"]
                   and (g["auto"] is not None or not g["pending"] or g["score"] != 0)]
    assert not not_pending, f"{a}: written answers not pending for manual grading: {not_pending}"
    assert score == sum(g["max"] for g in tests), f"{a}: the solution scored {score}"
    assert max_score == sum(g["max"] for g in grades) == Assignment(a).max_score


@pytest.mark.parametrize("graded", per_assignment(ASSIGNMENTS), indirect=True)
def test_untouched_release_scores_zero_and_fails_cleanly(graded):
    a = graded["assignment"]
    score, max_score = graded["scores"]["blank"]
    assert (score, max_score > 0) == (0, True), f"{a}: the untouched release scored {score}"
    autograded = nbformat.read(cli.graded_files(graded["courses"]["blank"], a, cli.STUDENT)[0], 4)
    test_cells = [c for c in autograded.cells if c.cell_type == "code"
                  and c.metadata.get("nbgrader", {}).get("grade")]
    assert test_cells
    # An untouched written answer is "No response": 0 points at once, nothing left to grade.
    unanswered = [g for g in graded["grades"]["blank"] if g["manual"]]
    assert all(g["auto"] == 0 and not g["pending"] for g in unanswered), unanswered
    for cell in test_cells:
        errors = [o for o in cell.outputs if o.output_type == "error"]
        grade_id = cell.metadata.nbgrader.grade_id
        assert errors, f"{a}/{grade_id}: no error output, yet no points"
        # The learner's stub says it is not implemented, directly or through grading.call.
        assert "NotImplementedError" in errors[0].ename + errors[0].evalue or (
            "not implemented" in errors[0].evalue), (
            f"{a}/{grade_id} failed for another reason: {errors[0].ename}: {errors[0].evalue}")


@pytest.mark.parametrize("graded", per_assignment(ASSIGNMENTS), indirect=True)
@pytest.mark.parametrize("student", STUDENTS)
def test_self_check_reports_the_score_the_source_sets(graded, student):
    a = graded["assignment"]
    report, source = graded["reports"][student], Assignment(a)
    # Every test's points for the solution, none for the release; written answers wait for the
    # instructor: the self-check lists them apart and they count 0 of their points until then.
    expected = source.expected() if student == "solution" else 0
    assert (report.score, report.max_score + report.manual_points) == (
        expected, source.max_score) == graded["scores"][student]
    pending = {g["name"] for g in graded["grades"][student] if g["pending"]}
    assert {r.grade_id for r in report.rows if r.manual} == pending
    assert [r.grade_id for r in report.rows] == [g["name"] for g in graded["grades"][student]]
    assert report.feedback.is_file()
    assert graded["unchanged"][student], "the self-check changed the learner's file"


def test_self_check_generates_an_assignment_once_per_version_of_its_source(tmp_path,
                                                                             monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    root = tmp_path / "course"
    root.mkdir()
    shutil.copy(ROOT / "nbgrader_config.py", root / "nbgrader_config.py")
    shutil.copytree(ROOT / "solutions" / "policy_gradient", root / "solutions" / "policy_gradient")
    first = cli.prepared_course(root, "policy_gradient")
    assert (first / "gradebook.db").is_file()
    stamp = (first / "gradebook.db").stat().st_mtime_ns
    assert cli.prepared_course(root, "policy_gradient") == first  # reused, not regenerated
    assert (first / "gradebook.db").stat().st_mtime_ns == stamp
    source = root / "solutions" / "policy_gradient" / "policy_gradient.ipynb"
    source.write_text(source.read_text(encoding="utf-8").replace("REINFORCE", "REINFORCE "),
                      encoding="utf-8")
    second = cli.prepared_course(root, "policy_gradient")  # an edited source: made anew
    assert second != first and (second / "gradebook.db").is_file()


# Finished expressions that a hint once handed out: a hint points at the idea instead.
ANSWERS = (".mean()", ".sum(-1).mean", "torch.min(q1", "mean((", "; mean(", "V_clip =",
           ".detach()ed", "y = r", "δ = r", "a* =", "-mean(min(", "(alpha * log_prob",
           "log_prob.detach() + target_entropy", "exp(log_probs - old_log_probs)")


def hints(source: nbformat.NotebookNode) -> list[tuple[str, str]]:
    """(grade id, text) of every literal ``hint=...`` in the notebook's test cells."""
    found = []
    for cell in source.cells:
        meta = cell.metadata.get("nbgrader", {})
        if not (meta.get("grade") and cell.cell_type == "code"):
            continue
        for node in ast.walk(ast.parse(TransformerManager().transform_cell(cell.source))):
            if isinstance(node, ast.keyword) and node.arg == "hint":
                with contextlib.suppress(ValueError):
                    text = ast.literal_eval(node.value)
                    if isinstance(text, str):
                        found.append((meta["grade_id"], text))
    return found


@pytest.mark.parametrize("assignment", ASSIGNMENTS)
def test_hints_point_at_the_idea_not_the_answer(assignment):
    source = nbformat.read(ROOT / "solutions" / assignment / f"{assignment}.ipynb", 4)
    given = [f"{grade_id}: {text!r}" for grade_id, text in hints(source)
             if any(answer in text for answer in ANSWERS)]
    assert not given, "hints that hand out the finished expression:\n" + "\n".join(given)


def test_the_exercises_say_what_they_train_and_accept():
    """SAC's training check uses four of the learner's functions (not six); actor_critic accepts
    NumPy inside a function, so it does not tell the learner to keep everything in torch."""
    sac = (ROOT / "exercises" / "sac" / "sac.ipynb").read_text(encoding="utf-8")
    assert "your six" not in sac and "plugs in four of" in sac
    actor_critic = (ROOT / "exercises" / "actor_critic" / "actor_critic.ipynb").read_text(
        encoding="utf-8")
    assert "Keep everything in torch" not in actor_critic
    assert "computing in NumPy" in actor_critic
