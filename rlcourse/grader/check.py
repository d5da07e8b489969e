"""Check a submission before it runs: the right assignment, what it handed in, what it looks like.

:class:`CheckSubmission` refuses to run a notebook of another assignment (every test scores 0,
and the message says why); takes links and special files handed in beside the notebook out of
the autograded folder (:func:`rlcourse.grader.read.refuse_special_files`) and names them; and
names lines that look like tampering (:mod:`rlcourse.grader.screen`) in a note at the top of the
feedback and in the log — a warning, never a zero.
"""

from __future__ import annotations

from pathlib import Path

from nbformat.notebooknode import NotebookNode
from nbgrader import utils
from nbgrader.api import Gradebook
from nbgrader.coursedir import CourseDirectory
from nbgrader.preprocessors import NbGraderPreprocessor

from rlcourse.grader.read import NOT_GRADED, not_graded, note_cell, refuse_special_files
from rlcourse.grader.restore import grade_id, source_notebook
from rlcourse.grader.screen import suspicious


def _note(nb: NotebookNode, title: str, lines: list[str], after: str) -> None:
    shown = "\n".join(f"- {line}" for line in lines[:6])
    more = f"\n- … and {len(lines) - 6} more" if len(lines) > 6 else ""
    note_cell(nb, f"**A note from the grader.** {title}\n\n" + (shown + more).replace("\n", "\n\n")
              + f"\n\n{after}", "rlcourse-note")


class CheckSubmission(NbGraderPreprocessor):
    """Refuse a notebook of another assignment; refuse links; note lines that look like
    tampering."""

    def preprocess(self, nb: NotebookNode, resources: dict):
        info = resources["nbgrader"]
        notebook, assignment, student = info["notebook"], info["assignment"], info["student"]
        coursedir = CourseDirectory(config=self.config)
        refused = refuse_special_files(
            Path(coursedir.format_path(coursedir.submitted_directory, student, assignment)),
            Path(coursedir.format_path(coursedir.autograded_directory, student, assignment)))
        if refused:
            self.log.warning("%s/%s handed in links or special files, not used: %s",
                             assignment, student, ", ".join(refused))
            _note(nb, "These files beside your notebook are links or special files, which the "
                  "grader does not read:", refused, "Only regular files are accepted; none of "
                  "the files beside the notebook is used in grading.")
        if nb.metadata.get("rlcourse", {}).get(NOT_GRADED):
            return nb, resources
        with Gradebook(info["db_url"]) as gradebook:
            solution_ids = [c.name for c in
                            gradebook.find_notebook(notebook, assignment).solution_cells]
        present = {grade_id(c) for c in nb.cells}
        if solution_ids and not present & set(solution_ids):
            not_graded(nb, f"This is not a notebook of the assignment {assignment}: none of the "
                       f"cells in which you write your solutions ({', '.join(solution_ids)}) "
                       "is in it — did you submit the notebook of another assignment, or "
                       "delete those cells? Every test scores 0. Submit the notebook you "
                       f"fetched for {assignment}, with your solutions in it.")
            return nb, resources

        source = source_notebook(self.config, assignment, notebook)
        trusted = [c.source for c in source.cells  # the instructor's setup and tests
                   if c.cell_type == "code" and not utils.is_solution(c)] if source else []
        locked = {c.source for c in nb.cells if utils.is_locked(c)}  # restored just before
        learner = []
        for i, cell in enumerate(nb.cells):
            if cell.cell_type != "code" or cell.source in trusted or cell.source in locked:
                continue
            name = grade_id(cell)
            learner.append((f"cell {i + 1}" + (f" ({name})" if name else ""), cell.source))
        findings = suspicious(learner, trusted + sorted(locked))
        if findings:
            self.log.warning("%s/%s has lines that look like tampering (graded as usual; "
                             "review them):\n%s", assignment, student,
                             "\n".join(f"- {f}" for f in findings))
            _note(nb, "These lines look as if they change how the notebook is graded:", findings,
                  "They cannot change your grade: every test's verdict is computed outside your "
                  "notebook's kernel, from what your functions return. Your instructor sees this "
                  "note too; if the lines are only exploring (printing, timing), nothing is "
                  "wrong.")
        return nb, resources
