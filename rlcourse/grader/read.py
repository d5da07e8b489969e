"""Read a submission: a notebook nbgrader can grade, or an empty one with a message saying why.

:class:`ReadAnyNotebook` is the exporter nbgrader reads each submitted notebook with
(``Autograde.exporter_class``). A file that is not a readable notebook — truncated, binary,
empty, too large, not JSON, a notebook of nbformat's own kind of broken — and a notebook that is
a link or a special file rather than a regular file, is graded as an empty notebook: every test
scores 0 and the feedback says why. Nothing is followed: the file is opened with
``O_NOFOLLOW``, and what a link points to is never read.

The other entries of the submission folder take no part in grading: no kernel sees them (a
kernel starts in an empty folder of its own, :mod:`rlcourse.grader.sandbox`). nbgrader copies
them into the autograded folder, and from there into the feedback; a link or a special file
among them is taken out of the autograded folder again — nbgrader's copy has read through the
link — and the feedback names it. (nbgrader copies before any plug-in runs: the grader's
file-size limit, ``GuardedExecute.grader_file_bytes``, ends a copy that reads without end.)
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
from pathlib import Path
from typing import Any

import nbformat
from nbconvert.exporters import NotebookExporter
from nbformat.notebooknode import NotebookNode

NOT_GRADED = "not_graded"  # key in notebook.metadata["rlcourse"]: why the notebook was not run
REFUSED = "refused_files"  # key in notebook.metadata["rlcourse"]: links and special files
MAX_NOTEBOOK_BYTES = 32 * 2**20  # an exercise notebook is well under 1 MB without outputs


def not_graded(nb: NotebookNode, message: str) -> None:
    """Mark ``nb`` as not to be run: every test will score 0 with ``message``."""
    nb.metadata.setdefault("rlcourse", {})[NOT_GRADED] = message
    note_cell(nb, "**Not graded.** " + message.replace("\n", "\n\n"), "rlcourse-not-graded")


def _kind(mode: int) -> str:
    return ("a link" if stat.S_ISLNK(mode) else "a named pipe" if stat.S_ISFIFO(mode)
            else "a socket" if stat.S_ISSOCK(mode) else "a device" if stat.S_ISCHR(mode)
            or stat.S_ISBLK(mode) else "not a regular file")


def _read_regular(path: Path) -> bytes | str:
    """The bytes of the regular file at ``path``, or why it is not one (never following a link)."""
    try:
        mode = os.lstat(path).st_mode
        if not stat.S_ISREG(mode):
            return f"the file is {_kind(mode)}, not a notebook file"
        size = os.lstat(path).st_size
        if size > MAX_NOTEBOOK_BYTES:
            return (f"the file is {size / 2**20:.0f} MB, too large for a notebook of this course "
                    "(clear its outputs: Edit > Clear Outputs of All Cells, then save)")
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK",
                                                                                  0))
        with os.fdopen(fd, "rb") as file:
            return file.read(MAX_NOTEBOOK_BYTES + 1)[:MAX_NOTEBOOK_BYTES]
    except OSError as error:
        return f"the file cannot be read ({error.strerror})"


def unreadable(path: Path | str) -> str | None:
    """Why the file at ``path`` is not a notebook nbgrader can grade, in plain words; or None."""
    data = _read_regular(Path(path))
    if isinstance(data, str):
        return data
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return "the file is not UTF-8 text, so it is not a notebook"
    if not text.strip():
        return "the file is empty"
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as error:
        return (f"the file is not valid JSON (line {error.lineno}, column {error.colno}: "
                f"{error.msg}); it was probably cut off while saving or uploading")
    if not isinstance(raw, dict) or not isinstance(raw.get("cells", []), list) or (
            "cells" not in raw and "worksheets" not in raw):
        return "the file is JSON but not a Jupyter notebook (it has no list of cells)"
    for i, cell in enumerate(raw.get("cells", [])):
        if not isinstance(cell, dict) or "cell_type" not in cell or "source" not in cell:
            return f"cell {i + 1} of the notebook is damaged (it has no cell type or source)"
    try:
        nbformat.reads(text, as_version=4)
    except Exception as error:  # nbformat's own reasons, e.g. an unknown format version
        return f"nbformat cannot read it ({type(error).__name__}: {error})"
    return None


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def clean_metadata(nb: NotebookNode) -> None:
    """Drop nbgrader metadata that nbgrader would crash on: not a dict, or without a grade id
    that is a non-empty string (a cell whose id was cleared is then an ordinary cell, and the
    instructor's cell comes back from the gradebook); and points that are not a number (nbgrader
    takes ``float(points)``; the real points come back from the gradebook)."""
    for cell in nb.cells:
        meta = cell.get("metadata", {}).get("nbgrader")
        if meta is None:
            continue
        grade_id = meta.get("grade_id") if isinstance(meta, dict) else None
        if not (isinstance(grade_id, str) and grade_id.strip()):
            del cell.metadata["nbgrader"]
        elif "points" in meta and not _is_number(meta["points"]):
            del meta["points"]


def repair_cell_ids(nb: NotebookNode) -> None:
    """Give every cell a valid id of its own (nbformat's rule): a cell id that is missing, empty
    or a copy of another's (a pasted cell, an old editor) would otherwise fail the graded
    notebook's validation when nbgrader writes it. The new id is made from the cell's position,
    not drawn at random, so that grading a notebook twice gives the same feedback page."""
    if (nb.nbformat, nb.nbformat_minor) < (4, 5):  # no cell ids before nbformat 4.5
        return
    seen = set()
    for index, cell in enumerate(nb.cells):
        if not re.fullmatch(r"[a-zA-Z0-9_-]{1,64}", str(cell.get("id", ""))) or cell.id in seen:
            cell.id = unused_id(nb, f"cell-{index}")
        seen.add(cell.id)


def unused_id(nb: NotebookNode, base: str) -> str:
    """``base``, or ``base-1``, ``base-2``, … : the first that no cell of ``nb`` has."""
    taken = {str(cell.get("id", "")) for cell in nb.cells}
    new, k = base, 0
    while new in taken:
        k += 1
        new = f"{base}-{k}"
    return new


def note_cell(nb: NotebookNode, text: str, name: str) -> None:
    """A markdown cell of the grader's on top of ``nb``, with an id made from ``name``."""
    if (nb.nbformat, nb.nbformat_minor) >= (4, 5):
        cell = nbformat.v4.new_markdown_cell(text, id=unused_id(nb, name))
    else:  # no cell ids before nbformat 4.5
        cell = nbformat.v4.new_markdown_cell(text)
        del cell["id"]
    nb.cells.insert(0, cell)


def refuse_special_files(submitted: Path, autograded: Path) -> list[str]:
    """The entries of the ``submitted`` folder that are links or special files, each with what
    it is; their copies in ``autograded`` (nbgrader's, made by reading through them) removed."""
    refused = []
    for folder, dirnames, filenames in os.walk(submitted):
        for name in sorted(dirnames + filenames):
            path = Path(folder, name)
            mode = os.lstat(path).st_mode
            if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
                continue
            relative = path.relative_to(submitted)
            refused.append(f"{relative} ({_kind(mode)})")
            copy = autograded / relative
            if copy.is_file() or copy.is_symlink():
                copy.unlink()
    return refused


class ReadAnyNotebook(NotebookExporter):
    """An exporter that grades an unreadable file as an empty notebook, with a message."""

    def from_filename(self, filename: str, resources: dict | None = None, **kw: Any):
        path = Path(filename)
        reason = unreadable(path)
        nb = nbformat.v4.new_notebook() if reason else nbformat.reads(
            _read_regular(path).decode("utf-8"), as_version=4)
        if reason:
            self.log.warning("%s is not a readable notebook: %s", filename, reason)
            not_graded(nb, f"The submitted file {path.name} could not be read: {reason}. "
                       "Every test scores 0. Open the exercise again (download or fetch it "
                       "anew if the file is broken), copy your solutions into it, save, and "
                       "submit again.")
        resources = resources or {}
        resources.setdefault("metadata", {})
        resources["metadata"].update(name=path.stem, path=str(path.parent))
        return self.from_notebook_node(nb, resources, **kw)

    def from_notebook_node(self, nb: NotebookNode, resources: dict | None = None, **kw: Any):
        clean_metadata(nb)
        repair_cell_ids(nb)
        return super().from_notebook_node(nb, resources, **kw)
