"""Run the submission in the learner's kernel: its results are handed over, its outputs bounded.

:class:`GuardedExecute` is nbgrader's ``Execute`` made to survive what the learner's code does
to its kernel. The notebook runs as written, in a kernel confined by the sandbox
(:class:`rlcourse.grader.kernel.LimitedKernelManager`), after a hidden cell that makes every
``grading.call`` hand its result to the grader (:mod:`rlcourse.grader.channel`). Those results
are the one thing taken from this kernel: they are kept, per test cell, in
``resources["rlcourse"]`` for :class:`rlcourse.grader.decide.Decide`, which alone scores. The
test cells' outputs here are dropped; the other cells' outputs stay for the feedback, within a
bound per cell and per notebook (sanitized later, :mod:`rlcourse.grader.sanitize`). Decide's
trusted kernel is started here, as the notebook begins, so that its start overlaps this run.

A kernel that exits, crashes or is killed, a cell that ignores the interrupt at its time limit,
a notebook over its total time budget — each becomes an error in the cell it concerns, the
remaining cells are not run (and their tests score 0 with the reason), and nbgrader goes on to
the next student. The grader's own process gets limits too (memory, file size), set once.
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import nbformat
from jupyter_core.utils import run_sync
from nbclient.exceptions import CellTimeoutError, DeadKernelError
from nbformat.notebooknode import NotebookNode
from nbgrader import utils
from nbgrader.preprocessors import Execute
from traitlets import Integer

from rlcourse.grader import channel, sandbox
from rlcourse.grader.kernel import (
    LimitedKernelManager,
    SandboxUnavailable,
    StartedKernel,
    exit_reason,
    watch_disconnect,
)
from rlcourse.grader.read import NOT_GRADED
from rlcourse.grader.restore import grade_id, source_files

GRADING = "_rlcourse_grading"  # the name rlcourse.grading has in the grader's hidden cells
RECORD = f"import rlcourse.grading as {GRADING}\n{GRADING}.record_for_grader()"
KEY = "rlcourse"  # resources[KEY]: what the learner's kernel handed over, and why not
TRUSTED = "trusted"  # resources[KEY][TRUSTED]: the trusted kernel, started for decide.Decide
# What the trusted kernel imports as it starts: what its notebook imports first (decide.REPLAY),
# and torch with it, the longest part of a kernel's start.
TRUSTED_PRELOAD = "import rlcourse.grading"
IOPUB_SECONDS = 60  # how long a cell's outputs may trail its reply (a kernel interrupted: 4)
DISCONNECT_POLL_SECONDS = 0.2  # how often a cell waiting for outputs looks for a lost connection

EXPLAIN = {
    "SystemExit": "your code called sys.exit() (or exit()/quit()), which would stop the "
                  "program; in a notebook nothing after it in this cell runs — remove the call",
    "MemoryError": "your code asked for more memory than the grader allows",
    "KeyboardInterrupt": "the grader interrupted this cell because it ran past its time limit",
    "NameError": "a name the code needs is not defined — did you delete or rename the cell "
                 "that defines it? The grader runs every cell once, top to bottom",
}


def error(ename: str, message: str) -> NotebookNode:
    """An error output the grader writes (nbgrader scores a test cell with one as 0)."""
    return nbformat.v4.new_output("error", ename=ename, evalue=message, traceback=[
        f"{ename}: {line}" if i == 0 else line for i, line in enumerate(message.splitlines())])


def explain(outputs: list, timeout: int | None, out_of_budget: bool = False) -> None:
    """Say in plain words what the error outputs mean."""
    for output in outputs:
        if output.output_type != "error":
            continue
        if output.ename == "CellTimeoutError" and not output.evalue:
            output.evalue = (f"this cell ran longer than {timeout} s and was stopped"
                             + (" (the notebook's total time budget ran out)" if out_of_budget
                                else " — look for a loop that never ends"))
            output.traceback = [f"CellTimeoutError: {output.evalue}"]
            continue
        for name, explanation in EXPLAIN.items():
            # the error itself, or one that grading.call reports ("raised MemoryError")
            if (output.ename == name or f"raised {name}" in output.evalue) and (
                    explanation not in output.evalue):
                output.evalue = f"{output.evalue}\n({explanation})".lstrip("\n")
                output.traceback = [*output.get("traceback", []), f"({explanation})"]


def is_test(cell: NotebookNode) -> bool:
    """An autograded test cell (not a written answer, which is graded by hand)."""
    return cell.cell_type == "code" and utils.is_grade(cell) and not utils.is_solution(cell)


def _size(output: NotebookNode) -> int:
    return len(json.dumps(output, default=str))


class GuardedExecute(Execute):
    """nbgrader's ``Execute`` that survives what the learner's code does to the kernel."""

    notebook_timeout = Integer(600, help="total time for all cells of one notebook, s"
                               ).tag(config=True)
    solution_timeout = Integer(60, help="time limit of a cell that is not a test cell (the "
                               "learner's code: it defines functions), s; test cells get "
                               "Execute.timeout").tag(config=True)
    max_stream_bytes = Integer(100_000, help="printed output kept per cell, bytes"
                               ).tag(config=True)
    max_output_bytes = Integer(2 * 2**20, help="all outputs kept per cell (printed text, "
                               "images, HTML), bytes").tag(config=True)
    max_notebook_output_bytes = Integer(8 * 2**20, help="all outputs kept per notebook, bytes"
                                        ).tag(config=True)
    max_result_bytes = Integer(128 * 2**20, help="all results the learner's kernel hands over "
                               "per notebook, bytes (per cell: rlcourse.grader.channel)"
                               ).tag(config=True)
    grader_memory_bytes = Integer(8 * 2**30, help="address space of the grader's own process "
                                  "(nbgrader), bytes; 0: none").tag(config=True)
    grader_file_bytes = Integer(2 * 2**30, help="largest file the grader's own process "
                                "writes (the gradebook included), bytes; 0: none"
                                ).tag(config=True)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("kernel_manager_class", LimitedKernelManager)
        super().__init__(*args, **kwargs)
        self.store_widget_state = False  # a learner's widgets are not graded, nor kept
        # Nothing of the kernel is needed once its last cell is done: ending it at once saves
        # a second or more of ipykernel's graceful shutdown per notebook, and gives the
        # learner's code no moment of its own at exit.
        self.shutdown_kernel = "immediate"
        # A message over the size limit is dropped with its connection, and every later one
        # with it (the cell's "idle" first): the cell ends all the same, and the kernel is
        # stopped with the reason, instead of being taken for hung. A cell that hands over
        # thousands of results may keep its "idle" back a long time behind them: it is waited
        # for, unless the connection is gone.
        self.raise_on_iopub_timeout = False
        self.iopub_timeout = IOPUB_SECONDS

    def preprocess(self, nb: NotebookNode, resources: dict, km=None):
        resources[KEY] = {"results": {}, "reasons": {}}
        reason = nb.metadata.get("rlcourse", {}).get(NOT_GRADED)
        if reason:
            for cell in nb.cells:
                if cell.cell_type == "code":
                    cell.outputs = [error("NotGraded", reason)] if is_test(cell) else []
            return nb, resources
        self._limit_this_process()
        trusted = self._start_trusted_kernel(nb, resources)
        self.start_notebook()
        start = time.monotonic()
        try:
            nb, resources = super().preprocess(nb, resources, km)
        except BaseException:
            if trusted is not None:
                trusted.stop()  # Decide will not run for this notebook
            raise
        self.log.info("learner's kernel %.1f s", time.monotonic() - start)
        return nb, resources

    def _start_trusted_kernel(self, nb: NotebookNode, resources: dict) -> StartedKernel | None:
        """Start the trusted kernel of decide.Decide now, so that its start overlaps this run;
        one that cannot start leaves every test undecided (scored 0, the reason logged)."""
        try:
            trusted = StartedKernel(self.config, self.log,
                                    nb.metadata.get("kernelspec", {}).get("name", "python3"),
                                    self._files(resources), TRUSTED_PRELOAD)
        except Exception as problem:
            self.log.error("The trusted kernel did not start: %s: %s", type(problem).__name__,
                           problem)
            return None
        resources[KEY][TRUSTED] = trusted
        return trusted

    def start_notebook(self) -> None:
        """What this notebook's run keeps track of, from its start."""
        self._stopped: str | None = None  # why the kernel is gone, once it is
        self._deadline: float | None = None
        self._asked_exit = self._timed_out = False
        self._printed: dict[int, int] = {}  # cell index -> bytes of printed text
        self._shown: dict[int, int] = {}  # cell index -> bytes of all its outputs
        self._shown_total = self._handed_total = 0
        self._results: dict[int, list[dict]] = {}  # cell index -> what its calls handed over
        self._result_bytes: dict[int, int] = {}  # cell index -> bytes of its results taken
        self._refused: set[int] = set()  # cells whose results were refused from one on
        self._reasons: dict[int, str] = {}  # cell index -> why its results may be missing
        self._finished: set[int] = set()  # cells whose end (status "idle") came through
        self.clear_before_next_output = False

    def _limit_this_process(self) -> None:
        """Check that the sandbox is there, and bound this process's own memory and files."""
        km = self.kernel_manager_class(config=self.config)
        try:
            km.required_sandbox(km.machine())
        except SandboxUnavailable as error_:
            self.log.error("%s", error_)
            raise SystemExit(f"nbgrader autograde stopped: {error_}") from None
        if sandbox.resource is not None:
            sandbox.set_limits(0, self.grader_memory_bytes, self.grader_file_bytes)

    def create_kernel_manager(self):
        km = super().create_kernel_manager()
        km.files = self._files(self.resources)
        return km

    def _files(self, resources: dict) -> list[str]:
        """The instructor's files every kernel of this assignment gets in its folder."""
        return [str(f) for f in source_files(self.config, resources["nbgrader"]["assignment"])]

    async def _async_handle_timeout(self, timeout: int, cell: NotebookNode | None = None):
        self._timed_out = True
        self.iopub_timeout = 4  # an interrupted cell that does not end soon will not end
        return await super()._async_handle_timeout(timeout, cell)

    async def async_start_new_kernel_client(self):
        kc = await super().async_start_new_kernel_client()
        self._disconnects = watch_disconnect(kc.iopub_channel.socket)
        return kc

    start_new_kernel_client = run_sync(async_start_new_kernel_client)

    async def _async_poll_output_msg(self, parent_msg_id: str, cell: NotebookNode,
                                     cell_index: int) -> None:
        """nbclient's wait for a cell's outputs, which also ends once ZeroMQ has dropped the
        connection for good (a message over the size limit): nothing more will arrive, and
        nbclient would go on waiting ``IOPUB_SECONDS`` past the reply. ``_run`` says why."""
        outputs = asyncio.ensure_future(
            super()._async_poll_output_msg(parent_msg_id, cell, cell_index))
        try:
            while not self._disconnects.poll(0):
                done, _ = await asyncio.wait([outputs], timeout=DISCONNECT_POLL_SECONDS)
                if done:
                    return outputs.result()
        finally:
            outputs.cancel()  # a no-op once it is done

    async def _async_cleanup_kernel(self) -> None:
        if getattr(self, "_disconnects", None) is not None:  # before the context goes
            self._disconnects.close(linger=0)
            self._disconnects = None
        await super()._async_cleanup_kernel()

    _cleanup_kernel = run_sync(_async_cleanup_kernel)

    def on_cell_executed(self, **kwargs: Any) -> None:
        super().on_cell_executed(**kwargs)
        # IPython's exit()/quit() asks the kernel to stop after the cell, a moment later: how
        # many more cells would run depends on the machine's load. End it now instead.
        payload = kwargs["execute_reply"]["content"].get("payload", [])
        self._asked_exit = any(isinstance(p, dict) and p.get("source") == "ask_exit"
                               and not p.get("keepkernel") for p in payload)

    def _get_timeout(self, cell: NotebookNode | None) -> int | None:
        timeout = super()._get_timeout(cell)
        if timeout is None or cell is None:
            return timeout
        if not (utils.is_grade(cell) or utils.is_locked(cell)):
            timeout = min(timeout, self.solution_timeout)
        if self._deadline is not None:
            timeout = min(timeout, int(self._deadline - time.monotonic()))
        return max(1, timeout)

    def preprocess_cell(self, cell: NotebookNode, resources: dict, index: int):
        if cell.cell_type != "code" or not cell.source.strip():
            return cell, resources
        if self._deadline is None:
            self._deadline = time.monotonic() + self.notebook_timeout
            # Every result of the tests' grading.call goes to the grader as plain data.
            self.execute_cell(nbformat.v4.new_code_cell(RECORD), index, store_history=False)
        if self._stopped is None and time.monotonic() >= self._deadline:
            self._stopped = (f"the notebook used up its total time of {self.notebook_timeout} s "
                             "before this cell")
        if self._stopped is None and not run_sync(self.km.is_alive)():
            self._stopped = f"the kernel had stopped before this cell: {exit_reason(self.km)}"
            self._mark_stopped(cell, index, self._stopped, here=True)
        elif self._stopped is not None:
            self._mark_stopped(cell, index, self._stopped, here=False)
        else:
            self._run(cell, resources, index)
        if is_test(cell):
            handed = resources[KEY]
            handed["results"][grade_id(cell)] = self._results.pop(index, [])
            if index in self._reasons:
                handed["reasons"][grade_id(cell)] = self._reasons.pop(index)
            cell.outputs = []  # the verdict's outputs come from the trusted kernel
        return cell, resources

    def _run(self, cell: NotebookNode, resources: dict, index: int) -> None:
        timeout = self._get_timeout(cell)
        self._timed_out, self.iopub_timeout = False, IOPUB_SECONDS
        try:
            super().preprocess_cell(cell, resources, index)
            if self._timed_out:
                self._reasons.setdefault(index, f"this cell ran past its time limit of {timeout} "
                                         "s and was interrupted")
            if index not in self._finished and self._stopped is None:
                # Interrupted, the cell never finished; or ZeroMQ ended the connection for good
                # at a message over the limit, and the rest of the notebook would not be heard.
                # Asked before the kernel is stopped, whose end also closes the connection
                # (as a kernel's own death does: then its exit is the reason).
                disconnected = bool(self._disconnects.poll(0))
                died = None if run_sync(self.km.is_alive)() else self._died(index)
                run_sync(self.km.shutdown_kernel)(now=True)
                self._stopped = (
                    died or
                    f"cell {index + 1} sent a message larger than the grader takes "
                    f"({self.km.max_message_bytes // 2**20} MiB: printed or displayed at once), "
                    "after which the grader could not hear the kernel, so it ended it"
                    if disconnected else
                    self._not_stopped(index, timeout) if self._timed_out else
                    f"cell {index + 1} finished, but its outputs did not all arrive within "
                    f"{IOPUB_SECONDS} s, so the grader ended the kernel")
                self._mark_stopped(cell, index, self._stopped, here=True)
        except DeadKernelError:
            self._stopped = self._died(index)
            self._mark_stopped(cell, index, self._stopped, here=True)
        except CellTimeoutError:
            run_sync(self.km.shutdown_kernel)(now=True)
            self._stopped = self._not_stopped(index, timeout)
            self._mark_stopped(cell, index, self._stopped, here=True)
        if self._asked_exit and self._stopped is None:
            run_sync(self.km.shutdown_kernel)(now=True)
            self._stopped = (f"cell {index + 1} called exit() or quit(), which ends the kernel "
                             "— a notebook must not end its own kernel; remove the call")
            self._mark_stopped(cell, index, self._stopped, here=True)
        explain(cell.get("outputs", []), timeout, self._deadline is not None
                and time.monotonic() >= self._deadline - 1)

    def _died(self, index: int) -> str:
        return f"the kernel stopped while running cell {index + 1}: {exit_reason(self.km)}"

    @staticmethod
    def _not_stopped(index: int, timeout: int | None) -> str:
        return (f"cell {index + 1} ran past its time limit of {timeout} s and did not stop when "
                "interrupted, so the grader ended the kernel")

    def _mark_stopped(self, cell: NotebookNode, index: int, reason: str, here: bool) -> None:
        cell.setdefault("outputs", [])
        if here:
            said = reason[0].upper() + reason[1:] + "."
            cell.outputs.append(error("KernelStopped", said))
        else:
            said = f"This cell was not run: {reason}."
            cell.outputs = [error("NotRun", said)]
        self._reasons[index] = said

    # ---- what the learner's kernel sends: results taken, outputs bounded ---------------------

    def process_message(self, msg: dict, cell: NotebookNode, cell_index: int):
        content = msg.get("content")
        if msg.get("msg_type") == "status" and isinstance(content, dict) and content.get(
                "execution_state") == "idle":
            self._finished.add(cell_index)
        return super().process_message(msg, cell, cell_index)

    def output(self, outs: list, msg: dict, display_id: str | None, cell_index: int):
        content = msg.get("content", {})
        data = content.get("data") if isinstance(content, dict) else None
        if msg["msg_type"] == "display_data" and isinstance(data, dict) and channel.RESULT in data:
            return self._take_result(data[channel.RESULT], cell_index)
        if msg["msg_type"] == "stream":
            used = self._printed.get(cell_index, 0)
            text = str(content.get("text", ""))
            size = len(text.encode("utf-8"))
            self._printed[cell_index] = used + size
            if used >= self.max_stream_bytes:
                return None
            if used + size > self.max_stream_bytes:
                kept = text.encode("utf-8")[: self.max_stream_bytes - used]
                content["text"] = kept.decode("utf-8", errors="ignore") + (
                    f"\n… output truncated: this cell printed more than "
                    f"{self.max_stream_bytes // 1000} kB; the grader keeps only the start.\n")
        out = super().output(outs, msg, None, cell_index)  # no display id: updates are not kept
        if out is not None:
            self._bound(outs, out, cell_index)
        return out

    def _take_result(self, result: Any, cell_index: int) -> None:
        # Checked one at a time as they come: a cell may hand over thousands.
        size = channel.size_of(result)
        taken = self._results.setdefault(cell_index, [])
        self._handed_total += size
        if self._handed_total > self.max_result_bytes:
            self._reasons[cell_index] = (
                f"your notebook's kernel handed over more than {self.max_result_bytes // 2**20} "
                "MiB of results in all, past the grader's bound: the rest were refused")
            return None
        if cell_index in self._refused:  # the results after a refused one are out of order
            return None
        cell_bytes = self._result_bytes.get(cell_index, 0)
        why = channel.refusal(result, size, cell_bytes)
        if why:
            self._reasons[cell_index] = f"your notebook's kernel handed over {why}"
            self._refused.add(cell_index)
            return None
        self._result_bytes[cell_index] = cell_bytes + size
        taken.append(result)
        return None

    def _bound(self, outs: list, out: NotebookNode, cell_index: int) -> None:
        """Keep ``out`` only within the cell's and the notebook's bound, with one note."""
        size = _size(out)
        used = self._shown.get(cell_index, 0)
        if used + size <= self.max_output_bytes and (
                self._shown_total + size <= self.max_notebook_output_bytes):
            self._shown[cell_index] = used + size
            self._shown_total += size
            return
        outs.remove(out)
        if used <= self.max_output_bytes:  # the first output past the bound leaves a note
            self._shown[cell_index] = self.max_output_bytes + 1
            outs.append(nbformat.v4.new_output("stream", name="stdout", text=(
                f"… outputs dropped: this cell's outputs passed the grader's bound "
                f"({self.max_output_bytes // 2**20} MiB per cell, "
                f"{self.max_notebook_output_bytes // 2**20} MiB per notebook).\n")))

    def _update_display_id(self, display_id: str, msg: dict) -> None:
        """Display updates are not kept: an output stays as it was first shown (and counted)."""

    def handle_comm_msg(self, outs: list, msg: dict, cell_index: int) -> None:
        """Widgets' messages are not kept (nor their state, which could grow without bound)."""
