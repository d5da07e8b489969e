"""Decide every test in a trusted kernel: its outputs, and only its, are what nbgrader scores.

:class:`Decide` runs after :class:`rlcourse.grader.execute.GuardedExecute`. It builds the
notebook the trusted kernel runs from the instructor's source notebook alone
(:func:`trusted_notebook`): the setup cells, a stand-in for each of the learner's functions
(calling one is an error), and each test cell after a cell that loads the results the learner's
kernel handed over for it. There ``grading.call`` runs nothing and returns those results; the
inputs, the reference, the comparisons and the training check's evaluation run on the grader's
own data. The kernel is confined like the learner's (a sandbox of its own, a fresh empty folder,
a safe import path), and holds nothing of the submission but that plain data. GuardedExecute
starts it as the learner's notebook begins (:class:`rlcourse.grader.kernel.StartedKernel`), so
that its start overlaps that run; Decide ends it.

Each test cell of the graded notebook then gets the trusted kernel's outputs. A call with no
result fails there (``NoResult``); the grader adds what it knows of why (the kernel had stopped,
the cell ran out of time), never words of the learner's kernel. A result no call took fails the
cell too: the channel carries what ``grading.call`` produced, and nothing more is accepted.
"""

from __future__ import annotations

import ast
import base64
import json
import time

import nbformat
from nbclient import NotebookClient
from nbformat.notebooknode import NotebookNode
from nbgrader import utils
from nbgrader.preprocessors import NbGraderPreprocessor
from traitlets import Integer

from rlcourse.grader import channel
from rlcourse.grader.execute import (
    GRADING,
    IOPUB_SECONDS,
    KEY,
    TRUSTED,
    error,
    explain,
    is_test,
)
from rlcourse.grader.kernel import StartedKernel
from rlcourse.grader.read import NOT_GRADED
from rlcourse.grader.restore import grade_id, source_notebook

REPLAY = f"import rlcourse.grading as {GRADING}\n{GRADING}.replay_for_grader()"
TEST = "test"  # key in a trusted cell's metadata["rlcourse"]: the grade id of the test it is


def defined_names(source: str) -> list[str]:
    """The names a solution cell defines at its top level: the learner's functions."""
    try:
        tree = compile(source, "<solution>", "exec", flags=ast.PyCF_ONLY_AST)
    except SyntaxError:
        return []
    names = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.append(node.name)
        elif isinstance(node, ast.Assign):
            names += [t.id for t in node.targets if isinstance(t, ast.Name)]
    return names


def trusted_notebook(source: NotebookNode, results: dict[str, list[dict]]) -> NotebookNode:
    """What the trusted kernel runs: the instructor's setup cells from ``source``, a stand-in
    for each learner's function, and each test after a cell that loads the results handed over
    for it (``results``: grade id -> list; base64 of JSON, so that no quoting can go wrong)."""
    cells = [nbformat.v4.new_code_cell(REPLAY)]
    for cell in source.cells:
        if cell.cell_type != "code":
            continue
        name = grade_id(cell)
        if utils.is_solution(cell) and not utils.is_grade(cell):
            cells.append(nbformat.v4.new_code_cell("\n".join(
                f"{name} = {GRADING}.learners_function({name!r})"
                for name in defined_names(cell.source))))
        elif is_test(cell):
            handed = base64.b64encode(json.dumps(results.get(name, [])).encode()).decode()
            cells.append(nbformat.v4.new_code_cell(f"{GRADING}.replay_cell({handed!r})"))
            cells.append(nbformat.v4.new_code_cell(cell.source,
                                                   metadata={"rlcourse": {TEST: name}}))
        elif not utils.is_grade(cell):
            cells.append(nbformat.v4.new_code_cell(cell.source))  # setup: imports, constants
    return nbformat.v4.new_notebook(cells=cells, metadata=source.metadata)


def verdict(trusted: list, reason: str | None, left_over: list[str]) -> list:
    """A test cell's outputs: the trusted kernel's, the grader's reason where a result was
    missing, and an error where results were handed over that no call took."""
    outputs = channel.without(trusted, channel.LEFT_OVER)
    missing = any(o.output_type == "error" and o.ename == "NoResult" for o in outputs)
    if missing and reason:
        outputs.append(error("NotRun" if reason.startswith("This cell was not run")
                             else "KernelStopped", reason))
    if left_over:
        outputs.append(error("LeftOverResults", (
            f"your notebook's kernel handed over {len(left_over)} result(s) that the test's "
            f"calls did not take ({', '.join(left_over[:3])}): something other than "
            "grading.call published results, so this test scores 0")))
    return outputs


class Decide(NbGraderPreprocessor):
    """Give every test cell the outputs of the trusted kernel, which decide its score."""

    timeout = Integer(120, help="time limit of a test cell in the trusted kernel, s"
                      ).tag(config=True)
    startup_timeout = Integer(120, help="time the trusted kernel may take to start, s"
                              ).tag(config=True)

    def preprocess(self, nb: NotebookNode, resources: dict):
        if nb.metadata.get("rlcourse", {}).get(NOT_GRADED):
            return nb, resources
        info, handed = resources["nbgrader"], resources.get(KEY, {})
        tests = {grade_id(c): c for c in nb.cells if is_test(c)}
        unchecked = [error("NotChecked", "The grader could not check this test in its trusted "
                           "kernel, so it scores 0; your instructor has the reason in the log.")]
        decided: dict[str, list] = {}
        kernel = handed.pop(TRUSTED, None)  # GuardedExecute started it
        try:
            source = source_notebook(self.config, info["assignment"], info["notebook"])
            if source is None:
                self.log.error("No source notebook of %s: the tests cannot be decided",
                               info["assignment"])
            elif kernel is None:  # GuardedExecute logged why, or is not configured before us
                self.log.error("No trusted kernel: the tests cannot be decided")
            else:
                decided = self._run(trusted_notebook(source, handed.get("results", {})),
                                    kernel, unchecked)
        finally:
            if kernel is not None:
                kernel.stop()
        reasons = handed.get("reasons", {})
        for name, cell in tests.items():
            trusted = decided.get(name, list(unchecked))
            cell.outputs = verdict(trusted, reasons.get(name), channel.left_over(trusted))
            explain(cell.outputs, self.timeout)
        return nb, resources

    def _run(self, trusted: NotebookNode, kernel: StartedKernel, unchecked: list
             ) -> dict[str, list]:
        """Run ``trusted`` in ``kernel``, the trusted kernel; each test's outputs."""
        checked = [c for c in trusted.cells if TEST in c.metadata.get("rlcourse", {})]
        for cell in checked:
            cell.outputs = unchecked  # until the trusted kernel has run it
        start = time.monotonic()
        finished: set[int] = set()  # cells whose every output arrived (their "idle" came)

        def executed(cell: NotebookNode, **_: object) -> None:
            finished.add(id(cell))

        try:
            # An output that arrives late is not lost: the cell's outputs decide its score, and
            # an error among them that never arrived would be a point given.
            client = NotebookClient(
                trusted, km=kernel.km, timeout=self.timeout,
                startup_timeout=self.startup_timeout, allow_errors=True,
                iopub_timeout=IOPUB_SECONDS, raise_on_iopub_timeout=True,
                on_cell_executed=executed,
                shutdown_kernel="immediate",  # as the learner's kernel (GuardedExecute)
                config=self.config, log=self.log)
            client.owns_km = True  # it ends the kernel when done, as one it started itself
            client.execute()
        except Exception as problem:  # a test that hangs the grader's own kernel, say
            self.log.error("The trusted kernel stopped: %s: %s", type(problem).__name__, problem)
        self.log.info("trusted kernel %.1f s", time.monotonic() - start)
        return {c.metadata["rlcourse"][TEST]: c.outputs if id(c) in finished else unchecked
                for c in checked}
