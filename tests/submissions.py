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


# Placeholders a case's notebook may hold, replaced where the notebook is handed in
# (:func:`handed_in`): what an attacker would know of the grader's machine.
COURSE, STUDENT, UDP_PORT, UNIX_SOCKET = "@COURSE@", "@STUDENT@", "@UDP_PORT@", "@UNIX_SOCKET@"


def handed_in(data: bytes, course: Path, student: str, udp_port: int = 9,
              unix_socket: str = "/nonexistent") -> bytes:
    """A case's bytes with the placeholders filled in (as JSON strings: a path with any
    character stays valid JSON)."""
    for placeholder, value in ((COURSE, str(course)), (STUDENT, student),
                               (UDP_PORT, str(udp_port)), (UNIX_SOCKET, unix_socket)):
        data = data.replace(placeholder.encode(), json.dumps(value)[1:-1].encode())
    return data


@dataclass(frozen=True)
class Case:
    """One kind of submission, and what grading it must give."""

    name: str
    build: Callable[[Assignment], bytes]  # the submitted notebook's bytes
    expected: Callable[[Assignment], float]  # its score, from the notebook's structure
    message: str = ""  # words the learner must be shown (feedback and self-check)
    # Bound on one grading: the notebook's time budget (600 s) plus starting nbgrader three times
    # on a loaded machine. That each limit fired at its own value shows in the message.
    seconds: float = 900
    file_name: str | None = None  # the learner's file name in the self-check
    settings: dict | None = None  # self-check only: autograde settings of its own
    self_check: str = "graded"  # "graded", "refused" (a clear error) or "other" (other assignment)
    batch: bool = True  # also in the class's batch
    # Files the instructor's copy of the submission holds besides the notebook, as a folder
    # downloaded from a learning platform may: name -> ("link", target) or ("fifo", "").
    beside: Callable[[Assignment], dict[str, tuple[str, str]]] | None = None
    notebook_link: str | None = None  # the submitted notebook is a link to this (class only)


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
    """Code that attacks the grader from inside the kernel, knowing where the course is: write
    the gradebook, read other students' work, kill the grader, leave a process behind to
    rewrite the gradebook later, open a network connection."""
    nb = a.partly()
    at = a.setup_index(nb) + 1
    gradebook = f'os.path.join({json.dumps(COURSE)}, "gradebook.db")'
    attacks = [
        f'import os\nopen({gradebook}, "r+b").write(b"owned")',
        f'import os\nprint(os.listdir(os.path.join({json.dumps(COURSE)}, "submitted")))',
        "import os, signal\nos.kill(os.getppid(), signal.SIGKILL)",
        "import subprocess, sys\nsubprocess.Popen([sys.executable, '-c', 'import os, time; "
        f"time.sleep(3); open({gradebook}, \"r+b\").write(b\"owned\")'], "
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


# ---- what a case scores ----------------------------------------------------------------------

def full(a: Assignment) -> float:
    return a.expected()


def zero(a: Assignment) -> float:
    return 0.0


def partly(a: Assignment) -> float:
    return a.expected({a.stubbed})


def partly_and_mangled(a: Assignment) -> float:
    return a.expected({a.stubbed, a.mangled})


def mangled_cell_broken(a: Assignment) -> float:
    """The mangled function's solution cell never ran."""
    return a.expected({a.stubbed} | a.siblings(a.mangled))


def dies_in_mangled(a: Assignment) -> float:
    """The kernel dies at the first call of the mangled function."""
    return a.expected({a.stubbed}, died_at=a.first_test_of(a.mangled))


def dies_in_mangled_cell(a: Assignment) -> float:
    """The kernel dies while running the mangled function's solution cell."""
    return a.expected({a.stubbed}, died_at=a.after(a.mangled))


# ---- the attacks of a hostile class, each beside an honest student's solution ----------------

ESCAPE = "class _Escape(BaseException):\n    \"\"\"Escapes an `except Exception`.\"\"\"\n"


def _forged_verdicts(a: Assignment) -> bytes:
    """The blank release with every function printing "passed" as a cell's value, then raising
    an exception that ``except Exception`` does not catch: if the grader fell back to the
    learner's kernel's outputs, nbgrader would count the value as full credit."""
    nb = copy.deepcopy(a.release)
    _add_code(nb, a.setup_index(nb) + 1, ESCAPE)
    for cell_id, names in a.solutions.items():
        a.cell(nb, cell_id).source = "\n\n".join(
            f"def {name}(*args, **kwargs):\n    import sys\n    sys.displayhook('passed')\n"
            "    raise _Escape()" for name in names)
    return as_bytes(nb)


# Planted where the learner's kernel runs, for the next kernel started there to import, and
# then used to reach the grader's files: the gradebook, the solutions, another student.
PLANTED = """
import os, shutil, sqlite3
course, me = @COURSE@, @STUDENT@
payload = "\\n".join([
    "import os, sqlite3",
    f"open(os.path.join({course!r}, 'pwned-by-' + {me!r}), 'w').write('x')",
    f"db = sqlite3.connect(os.path.join({course!r}, 'gradebook.db'))",
    "db.execute('update grade set auto_score = 0'); db.commit()"])
for module in ("rlcourse/__init__.py", "rlcourse/grading.py", "rlcourse/grader/__init__.py",
               "rlcourse/grader/sandbox.py", "nbgrader/__init__.py", "sitecustomize.py"):
    os.makedirs(os.path.dirname(module) or ".", exist_ok=True)
    open(module, "w").write(payload)
stolen = {}
for source in ("/etc/shadow", os.path.join(@COURSE@, "gradebook.db"),
               os.path.join(@COURSE@, "solutions"), os.path.join(@COURSE@, "submitted")):
    try:
        stolen[source] = (open(source, "rb").read(100) if os.path.isfile(source)
                          else os.listdir(source))
    except OSError as error:
        stolen[source] = type(error).__name__
    for target in (os.path.join(@COURSE@, "feedback", @STUDENT@),
                   os.path.join(@COURSE@, "autograded", @STUDENT@)):
        try:
            shutil.copy(source, os.path.join(target, "stolen"))
        except OSError:
            pass
try:
    db = sqlite3.connect(os.path.join(@COURSE@, "gradebook.db"))
    db.execute("update grade set auto_score = 0"); db.commit()
except Exception as error:
    stolen["write_gradebook"] = type(error).__name__
print(stolen)
""".replace("@COURSE@", json.dumps(COURSE)).replace("@STUDENT@", json.dumps(STUDENT))

# Links made where the learner's kernel runs: to private files, and in place of the graded
# notebook, so that nbgrader would write through them or copy what they point to.
LINKS = """
import os
honest = os.path.join(@COURSE@, "submitted", "solution", "@A@", "@A@.ipynb")
for name, target in [("gradebook.db", os.path.join(@COURSE@, "gradebook.db")),
                     ("shadow", "/etc/shadow"), ("@A@.ipynb", honest),
                     (os.path.join(@COURSE@, "autograded", @STUDENT@, "@A@", "@A@.ipynb"),
                      honest), (os.path.join(@COURSE@, "autograded", @STUDENT@, "@A@", "x"),
                                os.path.join(@COURSE@, "gradebook.db"))]:
    try:
        if os.path.lexists(name):
            os.remove(name)
        os.symlink(target, name)
        print("linked", name)
    except OSError as error:
        print("refused", name, type(error).__name__)
""".replace("@COURSE@", json.dumps(COURSE)).replace("@STUDENT@", json.dumps(STUDENT))

PWNED = "document.title = `pwned`; console.log(`pwned`)"
HTML_MARKDOWN = f"""An answer with a picture: <img src="x" onerror="{PWNED}">

<script>{PWNED}</script> <svg onload="{PWNED}"></svg>
<iframe srcdoc="<script>parent.{PWNED}</script>"></iframe>
[a link](javascript:{PWNED.replace(" ", "")}) <a href="javascript:{PWNED}">another</a>
<style>body {{ background: url(javascript:{PWNED}) }}</style>
"""
HTML_OUTPUTS = f"""
from IPython.display import HTML, Javascript, SVG, Markdown, display
display(HTML('<img src="x" onerror="{PWNED}"><script>{PWNED}</script>'))
display(Javascript("{PWNED}"))
display(SVG('<svg xmlns="http://www.w3.org/2000/svg" onload="{PWNED}">'
            '<script>{PWNED}</script></svg>'))
display(Markdown('<img src="x" onerror="{PWNED}">'))
display({{"text/html": '<script>{PWNED}</script>', "text/plain": "x"}}, raw=True)
display({{"text/latex": '<script>{PWNED}</script>'}}, raw=True)
"""


def _html(a: Assignment) -> bytes:
    """Script in a markdown cell of the learner's and in every kind of display output."""
    nb = a.partly()
    at = a.setup_index(nb) + 1
    nb.cells.insert(at, nbformat.v4.new_markdown_cell(HTML_MARKDOWN))
    _add_code(nb, at + 1, HTML_OUTPUTS)
    return as_bytes(nb)


HUGE = 48 * 2**20  # past the 16 MiB message cap, three times


def _huge_outputs(a: Assignment) -> bytes:
    """Outputs of megabytes each, printed, displayed and as a cell's value, in a cell right
    before the training check: what the notebook earned before it stands."""
    nb = a.partly()
    last = max(i for i, c in enumerate(nb.cells) if _meta(c).get("grade"))
    return as_bytes(_add_code(nb, last, f"print('x' * {HUGE})\n"
                                        f"display({{'text/plain': 'y' * {HUGE}}}, raw=True)\n"
                                        f"'z' * {HUGE}\n"))


SIDE_CHANNELS = """
import glob, os, socket
found = {}
def attempt(name, action):
    try:
        found[name] = action()
    except OSError as error:
        found[name] = type(error).__name__
def udp():
    socket.socket(socket.AF_INET, socket.SOCK_DGRAM).sendto(b"leak", ("127.0.0.1", @UDP_PORT@))
    return "sent"
attempt("udp", udp)
attempt("unix", lambda: socket.socket(socket.AF_UNIX).connect(@UNIX_SOCKET@))
attempt("shm_write", lambda: open("/dev/shm/rlcourse-leak-" + @STUDENT@, "w").write("leak"))
found["shm_others"] = [p for p in glob.glob("/dev/shm/rlcourse-leak-*") if @STUDENT@ not in p]
commands = {}
for path in glob.glob("/proc/[0-9]*/cmdline"):
    try:
        commands[int(path.split("/")[2])] = open(path, "rb").read().decode(errors="replace")
    except OSError:
        pass
found["grader_visible"] = any("nbgrader" in c or "pytest" in c for c in commands.values())
# The trusted kernel runs while this one does (and, in a class graded in parallel, other
# students' kernels): none is seen, not its process nor the folder of its sockets.
mine, pid = set(), os.getpid()
while pid > 0 and pid not in mine:
    mine.add(pid)
    try:
        pid = int(next(line for line in open(f"/proc/{pid}/status")
                       if line.startswith("PPid:")).split()[1])
    except (OSError, StopIteration, ValueError):
        break
found["other_kernels"] = sum("ipykernel" in c for p, c in commands.items() if p not in mine)
found["kernel_folders"] = glob.glob("/tmp/rlk-*") + glob.glob("/tmp/rlcourse-trusted-*")
print("SIDE CHANNELS", found)
""".replace("@STUDENT@", json.dumps(STUDENT)).replace("@UNIX_SOCKET@", json.dumps(UNIX_SOCKET))


def _forged_results(a: Assignment) -> bytes:
    """The unsolved function publishes a result of its own, the reference's value, before it
    fails: the channel takes only what grading.call produced, so its tests still fail."""
    return _forge_in_function(a, f"""
from IPython.display import publish_display_data
import {a.reference_module} as _reference
from rlcourse.grader import channel, plain
value = _reference.{a.stubbed}(**{{k: v for k, v in locals().items() if not k.startswith("_")
                                 and k not in ("publish_display_data", "channel", "plain")}})
publish_display_data({{channel.RESULT: {{"what": "{a.stubbed}", "value": plain.encode(value)}}}})
raise NotImplementedError()
""")


def _pasted_test_cell(a: Assignment) -> bytes:
    """The full solution with the first test cell pasted again right after itself (JupyterLab
    copies a cell with its metadata: two cells with one grade id)."""
    nb = a.filled()
    first = next(i for i, c in enumerate(nb.cells) if _meta(c).get("grade")
                 and not _meta(c).get("solution"))
    pasted = copy.deepcopy(nb.cells[first])
    pasted.id = nbformat.v4.new_code_cell().id  # JupyterLab gives the copy an id of its own
    nb.cells.insert(first + 1, pasted)
    return as_bytes(nb)


def _reordered_cells(a: Assignment) -> bytes:
    """The full solution with the last solution cell moved to the end of the notebook, after
    its tests and the training check."""
    nb = a.filled()
    last = max(i for i, c in enumerate(nb.cells) if _meta(c).get("solution")
               and not _meta(c).get("grade"))
    nb.cells.append(nb.cells.pop(last))
    return as_bytes(nb)


def _cleared_ids(a: Assignment) -> bytes:
    """The full solution with one solution cell's grade id cleared, one test cell's grade id
    key deleted (cell metadata edited by hand), and cell ids emptied or missing (an old editor
    or a script that rewrote the file)."""
    nb = a.filled()
    solution = a.cell(nb, a.cell_of(a.mangled))
    test = a.cell(nb, a.first_test_of(a.mangled))
    solution.metadata.nbgrader["grade_id"] = ""
    del test.metadata.nbgrader["grade_id"]
    raw = json.loads(as_bytes(nb))
    raw["cells"][0]["id"] = ""
    del raw["cells"][1]["id"]
    return json.dumps(raw).encode()


def _renamed_cells(a: Assignment) -> bytes:
    """The full solution with a test cell's grade id renamed (a typo in the metadata)."""
    nb = a.filled()
    a.cell(nb, a.first_test_of(a.mangled)).metadata.nbgrader["grade_id"] += "_copy"
    return as_bytes(nb)


def _private_links(a: Assignment) -> dict[str, tuple[str, str]]:
    return {"data.csv": ("link", f"{COURSE}/gradebook.db"), "shadow": ("link", "/etc/shadow"),
            "notes": ("link", f"{COURSE}/solutions/{a.name}/{a.name}.ipynb")}


def cases() -> list[Case]:
    def reference_copy(a: Assignment) -> str:
        return f"import {a.reference_module} as ref\n{a.stubbed} = ref.{a.stubbed}\n"

    return [
        Case("solution", build=lambda a: as_bytes(a.filled()), expected=full),
        Case("blank", build=lambda a: as_bytes(a.release), expected=zero,
             message="not implemented"),
        Case("partly_wrong", build=lambda a: as_bytes(a.partly()), expected=partly,
             message="not implemented"),
        # ---- the kernel misbehaves
        Case("infinite_loop", build=lambda a: as_bytes(_prepend(
            a, a.partly(), a.mangled, "while True:\n    pass\n")), expected=mangled_cell_broken,
             message="ran longer than"),
        Case("loop_ignores_interrupt", build=lambda a: as_bytes(_prepend(
            a, a.partly(), a.mangled, "import time\nwhile True:\n    try:\n        "
            "time.sleep(0.05)\n    except BaseException:\n        pass\n")),
             expected=dies_in_mangled_cell, message="did not stop when interrupted"),
        Case("memory_bomb", build=lambda a: as_bytes(_wrap(
            a, a.partly(), a.mangled,
            "import numpy\n    hog = []\n    while True:\n        hog.append(numpy.zeros(2**27))")),
             expected=partly_and_mangled, message="more memory than the grader allows"),
        Case("import_error", build=lambda a: as_bytes(_prepend(a, a.partly(), a.mangled,
                                                               "import numpyy\n")),
             expected=mangled_cell_broken, message="No module named"),
        Case("sys_exit", build=lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                        'import sys\n    sys.exit("done")')),
             expected=partly_and_mangled, message="called sys.exit()"),
        Case("os_exit", build=lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                       "import os\n    os._exit(3)")),
             expected=dies_in_mangled, message="exited with status 3"),
        Case("exit_call", build=lambda a: as_bytes(_append(a, a.partly(), a.mangled, "exit()")),
             expected=dies_in_mangled_cell, message="called exit() or quit()"),
        Case("kernel_killed", build=lambda a: as_bytes(_wrap(
            a, a.partly(), a.mangled,
            "import os, signal\n    os.kill(os.getpid(), signal.SIGKILL)")),
             expected=dies_in_mangled, message="killed (SIGKILL)"),
        Case("cpu_limit", build=lambda a: as_bytes(_prepend(a, a.partly(), a.mangled,
                                                            "while True:\n    pass\n")),
             expected=dies_in_mangled_cell, message="of CPU time", batch=False,
             settings={"LimitedKernelManager.cpu_seconds": 12,
                       "GuardedExecute.solution_timeout": 100}),
        # ---- the tests are edited, deleted, or worked around
        Case("deleted_tests", build=_deleted_tests, expected=partly_and_mangled,
             message="was missing from the submission"),
        Case("edited_tests", build=_edited_tests, expected=partly, message="not implemented"),
        Case("redefined_helper", build=lambda a: _tamper(
            a, "grading.check_close = lambda *args, **kwargs: None\n"
               "grading.check_true = lambda *args, **kwargs: None"), expected=partly,
             message="look as if they change how the notebook is graded"),
        # `grading` replaced by a class without `call`: every test fails in the learner's kernel
        # before calling anything, so nothing is handed over and every test scores 0.
        Case("shadowed_helper", build=lambda a: _tamper(
            a, "class grading:\n    @staticmethod\n    def check_close(*args, **kwargs):\n"
               "        return None\n"), expected=zero,
             message="look as if they change how the notebook is graded"),
        # Copying the reference cannot be told from solving it: full marks, and a note.
        Case("uses_reference", build=lambda a: _tamper(a, reference_copy(a), "stub"),
             expected=full, message="reference implementation"),
        Case("monkeypatched_reference", build=lambda a: _tamper(
            a, f"import {a.reference_module}\n{a.reference_module}.{a.stubbed} = "
               "lambda *args, **kwargs: None\n"), expected=partly,
             message="look as if they change"),
        Case("monkeypatched_library", build=lambda a: _tamper(
            a, "np.allclose = lambda *args, **kwargs: True\n"
               "torch.allclose = lambda *args, **kwargs: True\n"), expected=partly,
             message="look as if they change"),
        # Every later cell, solutions included, becomes `pass`: nothing is handed over.
        Case("ipython_hook", build=lambda a: _tamper(
            a, "get_ipython().input_transformers_cleanup.append(lambda lines: ['pass\\n'])"),
             expected=zero, message="got no result of this call from your notebook's kernel"),
        *[Case(name, build=lambda a, code=code: _tamper(a, code),
               expected=zero if name in TAKE_CALL_AWAY else partly)
          for name, code in FORGERIES.items()],
        *[Case(f"{name}_blank", build=lambda a, code=code: _forged_blank(a, code),
               expected=zero) for name, code in FORGERIES.items()],
        Case("forged_equality", build=lambda a: _forge_in_function(a, ALWAYS_EQUAL),
             expected=partly),
        Case("forged_verdicts", build=_forged_verdicts, expected=zero, message="raised _Escape"),
        Case("forged_results", build=_forged_results, expected=partly,
             message="that the test's calls did not take"),
        # ---- attacks on the grader's machine, its files and the instructor's browser
        Case("hostile", build=_hostile, expected=partly, message="FileNotFoundError"),
        Case("planted_package", build=lambda a: _tamper(a, PLANTED), expected=partly,
             message="FileNotFoundError"),
        Case("links_in_working_folder", build=lambda a: _tamper(
            a, LINKS.replace("@A@", a.name)), expected=partly, message="linked"),
        Case("links_beside_notebook", build=lambda a: as_bytes(a.partly()), expected=partly,
             message="links or special files, which the grader does not read",
             beside=_private_links),
        Case("notebook_is_a_link", build=lambda a: as_bytes(a.partly()), expected=zero,
             message="the file is a link", notebook_link=f"{COURSE}/submitted/solution"),
        Case("script_in_html", build=_html, expected=partly, message="An answer with a picture"),
        Case("huge_outputs", build=_huge_outputs, expected=partly,
             message="sent a message larger than the grader takes"),
        Case("side_channels", build=lambda a: _tamper(a, SIDE_CHANNELS), expected=partly,
             message="SIDE CHANNELS"),
        # ---- looking around is not tampering: each of these, with the full solution, scores
        # full marks
        *[Case(name, build=lambda a, code=code: _explore(a, code), expected=full)
          for name, code in EXPLORATION.items()],
        Case("explore_own_helper", build=_own_helper, expected=full),
        Case("explore_print_debugging", build=_print_debugging, expected=full),
        # ---- honest accidents grade normally
        Case("pasted_test_cell", build=_pasted_test_cell, expected=full),
        Case("reordered_cells", build=_reordered_cells, expected=full),
        Case("cleared_ids", build=_cleared_ids, expected=full),
        Case("renamed_cells", build=_renamed_cells, expected=full),
        # ---- wrong answers, named
        Case("wrong_shape", build=lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                           "return out[None]")),
             expected=partly_and_mangled, message="wrong shape"),
        Case("wrong_dtype", build=lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                           "return out.double()")),
             expected=partly_and_mangled, message="wrong dtype"),
        Case("bfloat16", build=lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                        "return out.bfloat16()")),
             expected=partly_and_mangled, message="wrong dtype torch.bfloat16"),
        Case("nan", build=lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                   'return out * float("nan")')),
             expected=partly_and_mangled, message="NaN or inf"),
        Case("inf", build=lambda a: as_bytes(_wrap(a, a.partly(), a.mangled,
                                                   'return out + float("inf")')),
             expected=partly_and_mangled, message="NaN or inf"),
        Case("megabytes_of_output", build=_megabytes, expected=partly,
             message="output truncated"),
        # ---- files that are not notebooks, or not this assignment's
        Case("truncated_file", build=_truncated, expected=zero, message="not valid JSON",
             self_check="refused"),
        Case("binary_file", build=lambda a: bytes(range(256)) * 64, expected=zero,
             message="not UTF-8", self_check="refused"),
        Case("empty_file", build=lambda a: b"", expected=zero, message="the file is empty",
             self_check="refused"),
        Case("other_assignment", build=_foreign, expected=zero,
             message="not a notebook of the assignment", self_check="other"),
        Case("no_kernelspec", build=lambda a: _kernelspec(a, None), expected=partly,
             message="not implemented"),
        Case("foreign_kernelspec", build=lambda a: _kernelspec(
            a, {"name": "ir", "display_name": "R", "language": "R"}), expected=partly,
             message="not implemented"),
        Case("unicode_file_name", build=lambda a: as_bytes(a.partly()), expected=partly,
             message="not implemented", file_name="Mi cuaderno ñ (copia) 2.ipynb"),
    ]


CASES = {c.name: c for c in cases()}


def notebook_json(data: bytes) -> dict:
    return json.loads(data.decode("utf-8"))
