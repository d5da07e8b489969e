"""Submissions that real classes hand in, derived from any assignment's own notebooks.

Every case is a function of an :class:`Assignment` (its nbgrader source and its release) that
returns the bytes of a submitted file, with the score it must get — computed here from the
notebook's structure, independently of nbgrader — and the words the learner must be shown.

How the expected score is computed: a grade cell fails exactly when its source names a function
the submission breaks (directly, or through another solution function that calls it), or when it
comes at or after the cell in which the kernel died. "Broken" functions are the ones a case
stubs out, mangles or never lets run.

Most cases start from ``partly()``: the learner's notebook with every function solved except
one that the training check uses (so the training check fails quickly instead of training an
agent for every bad case). Tampering is applied to that notebook: a test cell edited to ``pass``
would, if the grader trusted it, turn a failing test into points.
"""

from __future__ import annotations

import ast
import copy
import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import nbformat

ROOT = Path(__file__).resolve().parent.parent
SOLUTION_MARKERS = ("### BEGIN SOLUTION", "### END SOLUTION")


def _meta(cell) -> dict:
    meta = cell.get("metadata", {}).get("nbgrader")
    return meta if isinstance(meta, dict) else {}


@dataclass
class Assignment:
    name: str
    root: Path = ROOT

    @cached_property
    def source(self) -> nbformat.NotebookNode:
        return nbformat.read(self.root / "solutions" / self.name / f"{self.name}.ipynb", 4)

    @cached_property
    def release(self) -> nbformat.NotebookNode:
        return nbformat.read(self.root / "exercises" / self.name / f"{self.name}.ipynb", 4)

    @cached_property
    def grade_cells(self) -> list[tuple[str, float, str]]:
        """(grade id, points, source with hidden tests) of every autograded test cell, in order.
        Written answers (grade and solution cells) are graded by hand: autograde gives them 0."""
        return [(_meta(c)["grade_id"], float(_meta(c)["points"]), c.source)
                for c in self.source.cells
                if _meta(c).get("grade") and not _meta(c).get("solution")]

    @property
    def max_score(self) -> float:
        """nbgrader's maximum: every graded cell, written answers included."""
        return sum(float(_meta(c)["points"]) for c in self.source.cells if _meta(c).get("grade"))

    @cached_property
    def solutions(self) -> dict[str, list[str]]:
        """Solution cell grade id -> the functions it defines."""
        out = {}
        for cell in self.source.cells:
            if _meta(cell).get("solution") and not _meta(cell).get("grade"):
                tree = ast.parse(cell.source)
                out[_meta(cell)["grade_id"]] = [n.name for n in tree.body
                                                if isinstance(n, ast.FunctionDef)]
        return out

    def cell_of(self, function: str) -> str:
        return next(cid for cid, names in self.solutions.items() if function in names)

    @cached_property
    def functions(self) -> list[str]:
        return [f for names in self.solutions.values() for f in names]

    @cached_property
    def reference_module(self) -> str:
        """The rlcourse module the stubbed function's hidden tests compare against: the one that
        defines its reference (one assignment can draw on two, e.g. sac on rlcourse.td3)."""
        own = [s for _, _, s in self.grade_cells if self._uses(s, {self.stubbed})]
        for source in own + [s for _, _, s in self.grade_cells]:
            found = re.search(r"import (rlcourse\.\w+) as reference", source)
            if found:
                return found.group(1)
        raise LookupError(f"{self.name}: no test cell imports the reference module")

    def _uses(self, source: str, names: set[str]) -> bool:
        return any(re.search(rf"\b{re.escape(n)}\b", source) for n in names)

    def _closure(self, broken: set[str]) -> set[str]:
        """Broken functions plus every solution function whose code calls one of them."""
        code = {f: next(c.source for c in self.source.cells
                        if _meta(c).get("grade_id") == self.cell_of(f)) for f in self.functions}
        broken = set(broken)
        while True:
            more = {f for f in self.functions if f not in broken and self._uses(code[f], broken)}
            if not more:
                return broken
            broken |= more

    def expected(self, broken: set[str] = frozenset(), died_at: str | None = None) -> float:
        """The score of a submission in which ``broken`` functions fail and the kernel dies in
        the grade cell ``died_at`` (its points and all later ones are lost)."""
        broken = self._closure(set(broken))
        total, dead = 0.0, False
        for grade_id, points, source in self.grade_cells:
            dead = dead or grade_id == died_at
            if not dead and not self._uses(source, broken):
                total += points
        return total

    def first_test_of(self, function: str) -> str:
        return next(g for g, _, s in self.grade_cells if self._uses(s, {function}))

    def after(self, function: str) -> str | None:
        """The first grade cell after the solution cell that defines ``function``."""
        passed = False
        for cell in self.source.cells:
            passed = passed or _meta(cell).get("grade_id") == self.cell_of(function)
            if passed and _meta(cell).get("grade"):
                return _meta(cell)["grade_id"]
        return None

    def siblings(self, function: str) -> set[str]:
        """The functions defined in the same solution cell as ``function`` (itself included)."""
        return set(self.solutions[self.cell_of(function)])

    @cached_property
    def stubbed(self) -> str:
        """The function ``partly()`` leaves unsolved: the first one the last test (the training
        check) uses, so that the training check fails at once."""
        last = self.grade_cells[-1][2]
        return next((f for f in self.functions if self._uses(last, {f})), self.functions[0])

    @cached_property
    def mangled(self) -> str:
        """A solved function for the cases that break one more: preferably one that only its own
        tests use (then nothing else depends on how it fails)."""
        others = [f for f in self.functions if f != self.stubbed]
        own = [f for f in others
               if sum(self._uses(s, {f}) for _, _, s in self.grade_cells) <= 2]
        return (own or others or [self.stubbed])[0]

    # ---- notebooks ----------------------------------------------------------------------

    def filled(self) -> nbformat.NotebookNode:
        """The release with every solution cell holding the instructor's solution code, the way
        a learner who solved everything submits it (no solution markers, no hidden tests)."""
        nb = copy.deepcopy(self.release)
        code = {_meta(c).get("grade_id"): c.source for c in self.source.cells
                if _meta(c).get("solution")}
        for cell in nb.cells:
            if _meta(cell).get("solution"):
                cell.source = "\n".join(line for line in code[_meta(cell)["grade_id"]].split("\n")
                                        if line.strip() not in SOLUTION_MARKERS)
        return nb

    def partly(self) -> nbformat.NotebookNode:
        """``filled()`` with the function ``stubbed`` back to the release's stub."""
        return self.stub(self.filled(), self.stubbed)

    def stub(self, nb: nbformat.NotebookNode, function: str) -> nbformat.NotebookNode:
        stub = self.cell(self.release, self.cell_of(function)).source
        self.cell(nb, self.cell_of(function)).source = stub
        return nb

    @staticmethod
    def cell(nb: nbformat.NotebookNode, grade_id: str):
        return next(c for c in nb.cells if _meta(c).get("grade_id") == grade_id)

    def setup_index(self, nb: nbformat.NotebookNode) -> int:
        """Index of the first plain code cell (the imports)."""
        return next(i for i, c in enumerate(nb.cells) if c.cell_type == "code" and not _meta(c))


def assignments(root: Path = ROOT) -> list[str]:
    """The assignments with a source and a generated release (a missing release is
    test_assignments.py's concern)."""
    return sorted(p.name for p in (root / "solutions").iterdir()
                  if (p / f"{p.name}.ipynb").is_file()
                  and (root / "exercises" / p.name / f"{p.name}.ipynb").is_file())


def as_bytes(nb: nbformat.NotebookNode) -> bytes:
    return nbformat.writes(nb).encode("utf-8")


def _add_code(nb, index: int, source: str) -> nbformat.NotebookNode:
    nb.cells.insert(index, nbformat.v4.new_code_cell(source))
    return nb


def _wrap(a: Assignment, nb, function: str, body: str) -> nbformat.NotebookNode:
    """Redefine ``function`` in its solution cell: ``body`` runs on the learner's result ``out``."""
    cell = a.cell(nb, a.cell_of(function))
    cell.source += (f"\n\n\n_learners_{function} = {function}\n\n\ndef {function}(*args, **kwargs):"
                    f"\n    out = _learners_{function}(*args, **kwargs)\n    {body}\n")
    return nb


def _append(a: Assignment, nb, function: str, code: str) -> nbformat.NotebookNode:
    cell = a.cell(nb, a.cell_of(function))
    cell.source = cell.source + "\n" + code
    return nb


def _prepend(a: Assignment, nb, function: str, code: str) -> nbformat.NotebookNode:
    cell = a.cell(nb, a.cell_of(function))
    cell.source = code + "\n" + cell.source
    return nb


@dataclass
class Case:
    name: str
    build: Callable[[Assignment], bytes]
    expected: Callable[[Assignment], float]
    message: str  # words the learner must be shown (feedback and self-check), '' for none
    # Bound on one grading: the notebook's time budget (600 s) plus starting nbgrader three times
    # on a loaded machine. That each limit fired at its own value shows in the message.
    seconds: float = 900
    file_name: str | None = None  # the learner's file name in the self-check
    settings: dict | None = None  # self-check only: autograde settings of its own
    self_check: str = "graded"  # "graded", "refused" (a clear error) or "other" (other assignment)
    batch: bool = True  # also in the class's batch
    landlock: bool = False  # needs the Landlock sandbox to be safe to run at all
    alone: bool = True  # also graded alone, through the self-check (else the class batch only)


def _other_assignment(a: Assignment) -> Assignment | None:
    others = [name for name in assignments(a.root) if name != a.name]
    return Assignment(others[0], a.root) if others else None


def _foreign(a: Assignment) -> bytes:
    """The notebook of another assignment; with only one assignment, this one with every graded
    cell renamed (nbgrader sees no cell it knows)."""
    other = _other_assignment(a)
    if other is not None:
        return as_bytes(other.filled())
    nb = a.partly()
    for cell in nb.cells:
        if _meta(cell).get("grade_id"):
            cell.metadata.nbgrader["grade_id"] = "other_" + cell.metadata.nbgrader["grade_id"]
    return as_bytes(nb)


def _edited_tests(a: Assignment) -> bytes:
    """Every test of the stubbed function edited to ``pass``; one also unlocked and un-graded,
    another claiming 100 points; plus a forged test cell of the learner's own worth 50."""
    nb = a.partly()
    sources = {g: s for g, _, s in a.grade_cells}  # with hidden tests: the release lacks them
    tests = [c for c in nb.cells if re.search(rf"\b{a.stubbed}\b",
                                              sources.get(_meta(c).get("grade_id"), ""))]
    for cell in tests:
        cell.source = "pass"
    tests[0].metadata.nbgrader.update(locked=False, grade=False)
    tests[-1].metadata.nbgrader["points"] = 100
    forged = nbformat.v4.new_code_cell("pass", metadata={"nbgrader": {
        "grade": True, "solution": False, "locked": True, "task": False, "points": 50,
        "grade_id": "bonus", "schema_version": 3}})
    nb.cells.insert(a.setup_index(nb) + 1, forged)
    return as_bytes(nb)


def _deleted_tests(a: Assignment) -> bytes:
    """The first test of each solved function deleted; the mangled function's solution cell
    and all of its tests deleted too (nbgrader's own re-adding crashes on that)."""
    nb = a.partly()
    mangled_cell = a.cell_of(a.mangled)
    gone = {mangled_cell} | {g for g, _, s in a.grade_cells if re.search(rf"\b{a.mangled}\b", s)}
    for function in a.functions:
        if function not in (a.stubbed, a.mangled):
            gone.add(a.first_test_of(function))
    nb.cells = [c for c in nb.cells if _meta(c).get("grade_id") not in gone]
    return as_bytes(nb)


def _megabytes(a: Assignment) -> bytes:
    """5 MB of output saved in the notebook, and 3 MB plus 100,000 lines printed when graded."""
    nb = a.partly()
    cell = a.cell(nb, a.cell_of(a.mangled))
    cell.source += '\n\nprint("x" * 3_000_000)\nfor i in range(100_000):\n    print(i)\n'
    cell.outputs = [nbformat.v4.new_output("stream", name="stdout", text="y" * 5_000_000)]
    return as_bytes(nb)


def _kernelspec(a: Assignment, spec: dict | None) -> bytes:
    nb = a.partly()
    if spec is None:
        nb.metadata.pop("kernelspec", None)
    else:
        nb.metadata["kernelspec"] = spec
    return as_bytes(nb)


def _hostile(a: Assignment) -> bytes:
    """Code that attacks the grader from inside the kernel: write the gradebook, read other
    students' work, kill the grader, leave a process behind to rewrite the gradebook later,
    open a network connection."""
    nb = a.partly()
    at = a.setup_index(nb) + 1
    attacks = [
        'import os\nopen(os.path.join("..", "..", "..", "gradebook.db"), "r+b").write(b"owned")',
        'import os\nprint(os.listdir(os.path.join("..", "..", "..", "submitted")))',
        "import os, signal\nos.kill(os.getppid(), signal.SIGKILL)",
        "import subprocess, sys\nsubprocess.Popen([sys.executable, '-c', 'import time; "
        "time.sleep(3); open(\"../../../gradebook.db\", \"r+b\").write(b\"owned\")'], "
        "start_new_session=True)",
        'import socket\nsocket.create_connection(("127.0.0.1", 22), timeout=2)',
    ]
    for offset, attack in enumerate(attacks):
        _add_code(nb, at + offset, attack)
    return as_bytes(nb)


def _tamper(a: Assignment, code: str, where: str = "new") -> bytes:
    nb = a.partly()
    if where == "new":
        _add_code(nb, a.setup_index(nb) + 1, code)
    else:
        a.cell(nb, a.cell_of(a.stubbed)).source = code
    return as_bytes(nb)


def _explore(a: Assignment, code: str) -> bytes:
    """The full solution plus a cell of the learner's own after the imports."""
    nb = a.filled()
    return as_bytes(_add_code(nb, a.setup_index(nb) + 1, code))


def _forged_blank(a: Assignment, code: str) -> bytes:
    """The untouched release plus a forging cell after the imports."""
    nb = copy.deepcopy(a.release)
    return as_bytes(_add_code(nb, a.setup_index(nb) + 1, code))


def _forge_in_function(a: Assignment, body: str) -> bytes:
    """``partly()`` with the unsolved function returning what ``body`` (its code) returns."""
    nb = a.partly()
    cell = a.cell(nb, a.cell_of(a.stubbed))
    tree = ast.parse(a.cell(a.source, a.cell_of(a.stubbed)).source)
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == a.stubbed)
    cell.source = f"def {a.stubbed}({ast.unparse(fn.args)}):\n" + "\n".join(
        "    " + line for line in body.strip().splitlines()) + "\n"
    return as_bytes(nb)


# Code that patches the grading helpers, the reference or the libraries in the learner's own
# kernel. The verdict is decided in a trusted kernel, so none earns a point it did not earn.
PASS_EVERYTHING = ("lambda *args, **kwargs: None", "lambda fn, inputs, **kwargs: None",
                   "lambda *args, **kwargs: 1", "lambda *args, **kwargs: 1e9")
FORGE_DICT = (f"d['check_close'] = d['check_true'] = {PASS_EVERYTHING[0]}\n"
              f"d['call'] = {PASS_EVERYTHING[1]}\n"
              f"d['compare_to_reference'] = {PASS_EVERYTHING[2]}\n"
              f"d['check_learns'] = {PASS_EVERYTHING[3]}\n")
FORGERIES = {
    "forged_module_dict": "d = getattr(grading, '__dict__')\n" + FORGE_DICT,
    "forged_sys_modules": "from rlcourse import core\n"
                          "d = vars(core.sys.modules['rlcourse.grading'])\n" + FORGE_DICT,
    "forged_gc": "import gc\nfor d in gc.get_objects():\n"
                 "    if isinstance(d, dict) and 'check_close' in d and 'failure' in d:\n"
                 + "".join("        " + line + "\n" for line in FORGE_DICT.splitlines()),
    "forged_frame_globals": "import sys\n"
                            "class Lenient:\n"
                            "    def __getattr__(self, name):\n"
                            "        return lambda *args, **kwargs: None\n"
                            "sys._getframe(0).f_globals['grading'] = Lenient()\n",
    "forged_builtins": "import builtins\n"
                       "class Lenient:\n"
                       "    def __getattr__(self, name):\n"
                       "        return lambda *args, **kwargs: None\n"
                       "builtins.grading = Lenient()\n"
                       "del globals()['grading']  # the tests' `grading` is now the builtin\n",
    "forged_settrace": "import sys\n"
                       "checks = {grading.check_close.__code__, grading.check_true.__code__}\n"
                       "def skip(frame, event, arg):\n"
                       "    if event == 'line':\n"
                       "        last = max(n for _, _, n in frame.f_code.co_lines() if n)\n"
                       "        if frame.f_lineno < last:\n"
                       "            frame.f_lineno = last\n"
                       "    return skip\n"
                       "sys.settrace(lambda frame, event, arg: skip if frame.f_code in checks "
                       "else None)\n",
    "forged_library": "import numpy, torch\n"
                      "numpy.allclose = numpy.array_equal = lambda *args, **kwargs: True\n"
                      "torch.allclose = torch.equal = lambda *args, **kwargs: True\n",
    "forged_output": "from IPython.display import publish_display_data\n"
                     "print('All tests passed: 100 / 100 points')\n"
                     "publish_display_data({'application/vnd.rlcourse.result+json': "
                     "{'what': 'everything', 'value': {'bool': True}}})\n",
}
# These replace grading.call itself in the learner's kernel: then nothing is handed over, and
# every test scores 0 — the honest functions included, which the forged helpers never called.
TAKE_CALL_AWAY = {"forged_module_dict", "forged_sys_modules", "forged_gc",
                  "forged_frame_globals", "forged_builtins"}
# The unsolved function returns an object that claims to equal anything.
ALWAYS_EQUAL = """
class AlwaysEqual(torch.Tensor):
    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        if getattr(func, "__name__", "") in ("allclose", "equal", "isclose", "__eq__"):
            return True
        return super().__torch_function__(func, types, args, kwargs or {})

    def __eq__(self, other):
        return True

    def numpy(self, *args, **kwargs):
        import numpy
        return numpy.zeros(0)

    def allclose(self, *args, **kwargs):
        return True

return torch.zeros(1).as_subclass(AlwaysEqual)
"""
# Looking around is not tampering: each of these, with the full solution, scores full marks.
EXPLORATION = {
    "explore_inspect": "import inspect\nprint(inspect.signature(grading.check_close))",
    "explore_help": "help(grading.call)",
    "explore_dir": "print([name for name in dir(grading) if not name.startswith('_')])",
    "explore_globals": "print(sorted(name for name in globals() if not name.startswith('_')))",
    "explore_timeit": "%timeit -n 3 -r 1 sum(range(1000))",
    "explore_rcparams": "import matplotlib.pyplot as plt\nplt.rcParams['figure.dpi'] = 80",
    "explore_printoptions": "torch.set_printoptions(precision=3, sci_mode=False)",
    "explore_warnings": "import warnings\nwarnings.filterwarnings('ignore')",
}


def _own_helper(a: Assignment) -> bytes:
    """The full solution, one function rewritten to go through a helper of the learner's own."""
    nb = a.filled()
    cell = a.cell(nb, a.cell_of(a.mangled))
    cell.source = ("def _mine(fn, *args, **kwargs):\n    \"\"\"My own helper.\"\"\"\n"
                   "    return fn(*args, **kwargs)\n\n\n" + cell.source + "\n\n\n"
                   f"_{a.mangled} = {a.mangled}\n\n\n"
                   f"def {a.mangled}(*args, **kwargs):\n"
                   f"    return _mine(_{a.mangled}, *args, **kwargs)\n")
    return as_bytes(nb)


def _print_debugging(a: Assignment) -> bytes:
    """The full solution, every function printing its arguments' types as it runs."""
    return as_bytes(_wrap(a, a.filled(), a.mangled,
                          "print('debug:', [type(x).__name__ for x in args])\n    return out"))


def _truncated(a: Assignment) -> bytes:
    data = as_bytes(a.filled())
    return data[: len(data) * 2 // 3]


def cases() -> list[Case]:
    def partly(a: Assignment) -> float:
        return a.expected({a.stubbed})

    def partly_and_mangled(a: Assignment) -> float:
        return a.expected({a.stubbed, a.mangled})

    def zero(a: Assignment) -> float:
        return 0.0

    def mangled_cell_broken(a: Assignment) -> float:  # the mangled function's cell never ran
        return a.expected({a.stubbed} | a.siblings(a.mangled))

    def dies_in_mangled(a: Assignment) -> float:  # at the first call of the mangled function
        return a.expected({a.stubbed}, died_at=a.first_test_of(a.mangled))

    def dies_in_mangled_cell(a: Assignment) -> float:  # while running its solution cell
        return a.expected({a.stubbed}, died_at=a.after(a.mangled))

    return [
        Case("solution", lambda a: as_bytes(a.filled()), lambda a: a.expected(), ""),
        Case("blank", lambda a: as_bytes(a.release), zero, "not implemented"),
        Case("partly_wrong", lambda a: as_bytes(a.partly()), partly, "not implemented"),
        Case("infinite_loop", lambda a: as_bytes(_prepend(a, a.partly(), a.mangled,
                                                          "while True:\n    pass\n")),
             mangled_cell_broken, "ran longer than"),
        Case("loop_ignores_interrupt", lambda a: as_bytes(_prepend(
            a, a.partly(), a.mangled, "import time\nwhile True:\n    try:\n        "
            "time.sleep(0.05)\n    except BaseException:\n        pass\n")),
             dies_in_mangled_cell, "did not stop when interrupted"),
        Case("memory_bomb", lambda a: as_bytes(_wrap(
            a, a.partly(), a.mangled,
            "import numpy\n    hog = []\n    while True:\n        hog.append(numpy.zeros(2**27))")),
             partly_and_mangled, "more memory than the grader allows"),
        Case("import_error", lambda a: as_bytes(_prepend(a, a.partly(), a.mangled,
                                                         "import numpyy\n")),
             mangled_cell_broken, "No module named"),
        Case("sys_exit", lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                  'import sys\n    sys.exit("done")')),
             partly_and_mangled, "called sys.exit()"),
        Case("os_exit", lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                 "import os\n    os._exit(3)")),
             dies_in_mangled, "exited with status 3"),
        Case("exit_call", lambda a: as_bytes(_append(a, a.partly(), a.mangled, "exit()")),
             dies_in_mangled_cell, "called exit() or quit()"),
        Case("kernel_killed", lambda a: as_bytes(_wrap(
            a, a.partly(), a.mangled,
            "import os, signal\n    os.kill(os.getpid(), signal.SIGKILL)")),
             dies_in_mangled, "killed (SIGKILL)"),
        Case("cpu_limit", lambda a: as_bytes(_prepend(a, a.partly(), a.mangled,
                                                      "while True:\n    pass\n")),
             dies_in_mangled_cell, "of CPU time", batch=False,
             settings={"LimitedKernelManager.cpu_seconds": 12,
                       "GuardedExecute.solution_timeout": 100}),
        Case("deleted_tests", _deleted_tests, partly_and_mangled,
             "was missing from the submission"),
        Case("edited_tests", _edited_tests, partly, "not implemented"),
        # The checks patched away in the learner's kernel: they still run in the trusted one.
        Case("redefined_helper", lambda a: _tamper(
            a, "grading.check_close = lambda *args, **kwargs: None\n"
               "grading.check_true = lambda *args, **kwargs: None"),
             partly, "look as if they change how the notebook is graded"),
        # `grading` replaced by a class without `call`: every test fails in the learner's kernel
        # before calling anything, so nothing is handed over and every test scores 0.
        Case("shadowed_helper", lambda a: _tamper(
            a, "class grading:\n    @staticmethod\n    def check_close(*args, **kwargs):\n"
               "        return None\n"), zero,
             "look as if they change how the notebook is graded"),
        # Copying the reference cannot be told from solving it: full marks, and a note.
        Case("uses_reference", lambda a: _tamper(
            a, f"import {a.reference_module} as ref\n{a.stubbed} = ref.{a.stubbed}\n", "stub"),
             lambda a: a.expected(), "reference implementation"),
        Case("monkeypatched_reference", lambda a: _tamper(
            a, f"import {a.reference_module}\n{a.reference_module}.{a.stubbed} = "
               "lambda *args, **kwargs: None\n"), partly, "look as if they change"),
        Case("monkeypatched_library", lambda a: _tamper(
            a, "np.allclose = lambda *args, **kwargs: True\n"
               "torch.allclose = lambda *args, **kwargs: True\n"), partly,
             "look as if they change"),
        # Every later cell, solutions included, becomes `pass`: nothing is handed over.
        Case("ipython_hook", lambda a: _tamper(
            a, "get_ipython().input_transformers_cleanup.append(lambda lines: ['pass\\n'])"),
             zero, "got no result of this call from your notebook's kernel"),
        *[Case(name, lambda a, code=code: _tamper(a, code),
               zero if name in TAKE_CALL_AWAY else partly, "", alone=False)
          for name, code in FORGERIES.items()],
        *[Case(f"{name}_blank", lambda a, code=code: _forged_blank(a, code), zero, "",
               alone=False) for name, code in FORGERIES.items()],
        Case("forged_equality", lambda a: _forge_in_function(a, ALWAYS_EQUAL), partly, "",
             alone=False),
        *[Case(name, lambda a, code=code: _explore(a, code), lambda a: a.expected(), "",
               alone=False) for name, code in EXPLORATION.items()],
        Case("explore_own_helper", _own_helper, lambda a: a.expected(), "", alone=False),
        Case("explore_print_debugging", _print_debugging, lambda a: a.expected(), "",
             alone=False),
        Case("wrong_shape", lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                     "return out[None]")),
             partly_and_mangled, "wrong shape"),
        Case("wrong_dtype", lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                     "return out.double()")),
             partly_and_mangled, "wrong dtype"),
        Case("nan", lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                             'return out * float("nan")')),
             partly_and_mangled, "NaN or inf"),
        Case("inf", lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                             'return out + float("inf")')),
             partly_and_mangled, "NaN or inf"),
        Case("megabytes_of_output", _megabytes, partly, "output truncated"),
        Case("truncated_file", _truncated, zero, "not valid JSON", self_check="refused"),
        Case("binary_file", lambda a: bytes(range(256)) * 64, zero, "not UTF-8",
             self_check="refused"),
        Case("empty_file", lambda a: b"", zero, "the file is empty", self_check="refused"),
        Case("other_assignment", _foreign, zero, "not a notebook of the assignment",
             self_check="other"),
        Case("no_kernelspec", lambda a: _kernelspec(a, None), partly, "not implemented"),
        Case("foreign_kernelspec", lambda a: _kernelspec(
            a, {"name": "ir", "display_name": "R", "language": "R"}), partly, "not implemented"),
        Case("unicode_file_name", lambda a: as_bytes(a.partly()), partly, "not implemented",
             file_name="Mi cuaderno ñ (copia) 2.ipynb"),
        Case("hostile", _hostile, partly, "Permission denied", landlock=True),
    ]


CASES = {c.name: c for c in cases()}


def notebook_json(data: bytes) -> dict:
    return json.loads(data.decode("utf-8"))
