"""Restore the instructor's cells: what a submission's graded cells are is the gradebook's word.

:class:`RestoreCells` is nbgrader's ``OverwriteCells`` made to hold for what learners do by
accident or on purpose. Grade and solution flags, points and locked sources come back from the
gradebook whatever the submission's metadata says; a cell claiming a grade id the instructor
never wrote loses its nbgrader metadata (a learner cannot add a test worth points); deleted
test cells are put back where the instructor's notebook has them, even when the cells around
them were deleted too; a pasted copy of a graded cell (a duplicate grade id) and a cell whose id
was cleared become ordinary cells instead of crashing nbgrader; and graded cells moved out of
order go back into the instructor's order, each with the learner's own cells that followed it.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import nbformat
from nbformat.notebooknode import NotebookNode
from nbgrader.api import MissingEntry
from nbgrader.coursedir import CourseDirectory
from nbgrader.preprocessors import OverwriteCells

from rlcourse.grader.read import unused_id


def source_notebook(config: Any, assignment: str, notebook: str) -> NotebookNode | None:
    """The instructor's notebook in the course's source directory, if it is there."""
    coursedir = CourseDirectory(config=config)
    path = Path(coursedir.format_path(coursedir.source_directory, ".", assignment),
                f"{notebook}.ipynb")
    return nbformat.read(path, as_version=4) if path.is_file() else None


def source_files(config: Any, assignment: str) -> list[Path]:
    """The regular files beside the instructor's notebooks (data a test may read): both kernels
    find them, read-only, in their working folder."""
    coursedir = CourseDirectory(config=config)
    folder = Path(coursedir.format_path(coursedir.source_directory, ".", assignment))
    return sorted(p for p in folder.glob("*") if p.suffix != ".ipynb" and p.is_file()
                  and not p.is_symlink()) if folder.is_dir() else []


def grade_id(cell: NotebookNode) -> str | None:
    meta = cell.get("metadata", {}).get("nbgrader")
    return meta.get("grade_id") if isinstance(meta, dict) else None


def source_order(config: Any, assignment: str, notebook: str) -> list[str]:
    """The grade ids of the instructor's notebook, in the order of its cells."""
    nb = source_notebook(config, assignment, notebook)
    return [grade_id(c) for c in nb.cells if grade_id(c)] if nb is not None else []


def _without_empty_metadata(nb: NotebookNode) -> None:
    """nbgrader leaves ``{}`` or a dict without a grade id where it drops a duplicate or an
    unknown id, and then crashes on it (``KeyError: 'grade_id'``): make those ordinary cells."""
    for cell in nb.cells:
        if "nbgrader" in cell.get("metadata", {}) and not grade_id(cell):
            del cell.metadata["nbgrader"]


def in_instructors_order(cells: list[NotebookNode], order: list[str]) -> list[NotebookNode]:
    """``cells`` with the graded ones in ``order``, each followed by the ungraded cells that
    followed it (the learner's own); the cells before the first graded one stay first."""
    head, blocks = [], []
    for cell in cells:
        if grade_id(cell) in order:
            blocks.append([cell])
        elif blocks:
            blocks[-1].append(cell)
        else:
            head.append(cell)
    blocks.sort(key=lambda block: order.index(grade_id(block[0])))  # stable: ties keep places
    return head + [cell for block in blocks for cell in block]


class RestoreCells(OverwriteCells):
    """``OverwriteCells`` that also restores flags, survives deleted neighbours and duplicates,
    and puts graded cells back in the instructor's order."""

    def preprocess(self, nb: NotebookNode, resources: dict):
        _without_empty_metadata(nb)
        nb, resources = super().preprocess(nb, resources)
        _without_empty_metadata(nb)
        order = source_order(self.config, self.assignment_id, self.notebook_id)
        if order:
            moved = in_instructors_order(nb.cells, order)
            if [id(c) for c in moved] != [id(c) for c in nb.cells]:
                self.log.warning("Graded cells out of the instructor's order: put back in it")
            nb.cells = moved
        return nb, resources

    def preprocess_cell(self, cell: NotebookNode, resources: dict, cell_index: int):
        meta = cell.metadata.get("nbgrader")
        name = grade_id(cell)
        if meta is not None and name is not None:
            ids = (name, self.notebook_id, self.assignment_id)
            try:
                self.gradebook.find_source_cell(*ids)
            except MissingEntry:  # a cell the instructor never wrote: no points for it
                self.log.warning("Cell '%s' is not in the gradebook: removing its metadata", name)
                del cell.metadata["nbgrader"]
                return cell, resources
            for flag, find in (("grade", self.gradebook.find_graded_cell),
                               ("solution", self.gradebook.find_solution_cell)):
                try:
                    find(*ids)
                    is_flag = True
                except MissingEntry:
                    is_flag = False
                if bool(meta.get(flag)) != is_flag:
                    self.report_change(name, flag, is_flag, meta.get(flag))
                meta[flag] = is_flag
            if meta["grade"] and "points" not in meta:
                meta["points"] = 0  # the real value comes back from the gradebook just below
        return super().preprocess_cell(cell, resources, cell_index)

    def add_missing_grade_cells(self, nb: NotebookNode, resources: dict):
        """Put every missing grade cell back where the instructor's notebook has it: after the
        nearest earlier graded cell that is present and the learner's own cells that follow
        it (where a cleared solution cell's code may be), before the next graded one.

        "Earlier" as in the instructor's notebook: the gradebook does not keep the cells' order
        (nbgrader's own version assumes it does), and a hidden test often uses what the visible
        test before it defined.
        """
        source = self.gradebook.find_notebook(self.notebook_id, self.assignment_id)
        order = source_order(self.config, self.assignment_id, self.notebook_id) or [
            c.name for c in source.source_cells]
        grade_cells = {c.name: c for c in source.grade_cells}
        solutions = {c.name for c in source.solution_cells}

        def position(name: str) -> int | None:
            return next((i for i, cell in enumerate(nb.cells) if grade_id(cell) == name), None)

        for name in order:
            if name not in grade_cells or position(name) is not None:
                continue
            self.log.warning("Missing grade cell %s: adding it back", name)
            cell = self.missing_cell_transform(
                next(c for c in source.source_cells if c.name == name),
                grade_cells[name].max_score, is_solution=name in solutions)
            if (nb.nbformat, nb.nbformat_minor) >= (4, 5):  # nbgrader's cell gets an id only
                # when the notebook is written, drawn at random: one made from the name instead
                cell.id = unused_id(nb, "restored-" + re.sub(r"[^a-zA-Z0-9_-]", "-", name)[:48])
            at = order.index(name)
            earlier = [p for p in map(position, order[:at]) if p is not None]
            later = [p for p in map(position, order[at + 1:]) if p is not None]
            after = max(earlier) if earlier else -1
            following = [p for p in later if p > after]
            nb.cells.insert(min(following) if following else len(nb.cells), cell)
        return nb, resources
