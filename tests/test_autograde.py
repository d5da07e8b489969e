"""The pieces of hardened grading on their own: the static warnings, the plain data that crosses
from the learner's kernel, and the kernel sandbox.

The whole pipeline (bad submissions through ``rlcourse check`` and a class through nbgrader's
exchange) is tested in ``test_submissions.py``.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import nbformat
import pytest
from IPython.core.inputtransformer2 import TransformerManager
from jupyter_core.utils import run_sync
from submissions import CASES, ROOT, Assignment, assignments
from traitlets.config import PyFileConfigLoader

from rlcourse.grader import channel, cli, sandbox
from rlcourse.grader.execute import GuardedExecute
from rlcourse.grader.kernel import LimitedKernelManager, SandboxUnavailable
from rlcourse.grader.read import clean_metadata, refuse_special_files, repair_cell_ids, unreadable
from rlcourse.grader.restore import in_instructors_order
from rlcourse.grader.sanitize import FeedbackExporter, SanitizeSubmission
from rlcourse.grader.screen import _dotted, _imports, suspicious

ASSIGNMENTS = assignments()
LANDLOCK = sandbox.landlock_abi() >= 6


# ---- the pieces, without nbgrader ----------------------------------------------------------

@pytest.mark.parametrize("assignment", ASSIGNMENTS)
def test_solutions_are_not_flagged_as_tampering(assignment):
    """The instructor's own solution code, written into the release as a learner would, draws no
    warning: the static look does not take ordinary code for tampering."""
    a = Assignment(assignment)
    trusted = [c.source for c in a.source.cells if c.cell_type == "code"
               and not c.metadata.get("nbgrader", {}).get("solution")]
    learner = [(f"cell {i}", c.source) for i, c in enumerate(a.filled().cells)
               if c.metadata.get("nbgrader", {}).get("solution")]
    assert suspicious(learner, trusted) == []


TRUSTED = ["import numpy as np\nimport torch\nfrom rlcourse import grading",
           "import rlcourse.ppo as reference\ngrading.check_close(1, 1, what='x')"]


@pytest.mark.parametrize(("code", "why"), [
    ("grading.check_close = print", "changes `grading.check_close`"),
    ("g = 1\ngrading = None", "rebinds `grading`"),
    ("def f(x):\n    return reference.ppo_clip_loss(x)", "reference implementation"),
    ("from rlcourse.ppo import gae", "reference implementation"),
    ("import rlcourse.sac as s", "reference implementation"),
    ("torch.Tensor.__eq__ = lambda a, b: True", "changes `torch.Tensor.__eq__`"),
    ("setattr(np, 'allclose', print)", "uses `setattr`"),
    ("import builtins", "uses `builtins`"),
    ("import gc\ngc.get_referrers(grading)", "uses `gc`"),
    ("import sys\nsys.modules['rlcourse.grading'] = None", "uses `sys.modules`"),
    ("get_ipython().events.register('pre_run_cell', print)", "get_ipython()"),
    ("!rm -rf ..", "shell command"),
    ("f.__globals__['grading'] = None", "uses `__globals__`"),
    ("exec('grading.call = print')", "uses `exec`"),
    ("from unittest import mock\nmock.patch('numpy.allclose')", "unittest.mock"),
])
def test_lines_that_look_like_tampering_are_named(code, why):
    findings = suspicious([("cell 5", code)], TRUSTED)
    assert findings and all(f.startswith("cell 5, line") for f in findings)
    assert any(why in f for f in findings), findings


@pytest.mark.parametrize("code", [
    "import numpy as np\nimport torch\nfrom torch import nn",
    "def f(x):\n    out = torch.zeros(3)\n    out[0] = np.float32(1)\n    return out",
    "class Net(nn.Module):\n    def __init__(self):\n        super().__init__()\n"
    "        self.fc = nn.Linear(2, 2)",
    "%timeit torch.zeros(3)",
    "from rlcourse.core import mlp, seed_everything\nimport rlcourse.envs",
    "import matplotlib.pyplot as plt\nplt.rcParams['figure.dpi'] = 80",
    "def grading_helper():\n    reference_value = 3\n    return reference_value",
    "import sys, os, math\nprint(sys.version, os.getcwd(), math.pi)",
    # honest exploration: looking is not tampering
    "import inspect\nprint(inspect.signature(grading.check_close))",
    "help(grading.call)\nprint(dir(grading), sorted(globals())[:5])",
    "torch.set_printoptions(precision=3)\nimport warnings\nwarnings.filterwarnings('ignore')",
])
def test_ordinary_code_is_not_flagged(code):
    assert suspicious([("cell 5", code)], TRUSTED) == []


def test_sandbox_limits_and_confines_a_process(tmp_path):
    """The inner layer alone (``python -m rlcourse.grader.sandbox``, as on a machine without
    bubblewrap): the limits and, with Landlock, the confinement apply to the command it runs
    (here a Python probe instead of a kernel)."""
    work, scratch = tmp_path / "work", tmp_path / "scratch"
    work.mkdir()
    scratch.mkdir()
    secret = tmp_path / "gradebook.db"
    secret.write_text("grades")
    probe = f"""
import json, os, resource, signal, socket
out = {{"as": resource.getrlimit(resource.RLIMIT_AS)[0],
        "cpu": resource.getrlimit(resource.RLIMIT_CPU)[0], "home": os.environ["HOME"],
        "secret_env": "GRADER_API_TOKEN" in os.environ}}
for name, attempt in [("read", lambda: open({str(secret)!r}).read()),
                      ("write_outside", lambda: open({str(tmp_path / 'x')!r}, "w")),
                      ("signal", lambda: os.kill(os.getppid(), 0)),
                      ("connect", lambda: socket.create_connection(("127.0.0.1", 9), 1))]:
    try:
        attempt()
        out[name] = "allowed"
    except OSError as error:
        out[name] = type(error).__name__
open("here.txt", "w").write("ok")
try:
    bytearray(3 * 2**30)
    out["memory"] = "allowed"
except MemoryError:
    out["memory"] = "MemoryError"
print(json.dumps(out))
"""
    done = subprocess.run(
        [sys.executable, "-m", "rlcourse.grader.sandbox", "--cpu", "60", "--memory", str(2 * 2**30),
         "--file-size", str(2**20), "--scratch", str(scratch), "--", sys.executable, "-c", probe],
        cwd=work, capture_output=True, text=True, timeout=120,
        env=dict(os.environ, GRADER_API_TOKEN="x"))
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert (out["as"], out["cpu"], out["memory"]) == (2 * 2**30, 60, "MemoryError")
    assert out["home"].startswith(str(scratch)) and not out["secret_env"]
    assert (work / "here.txt").read_text() == "ok"
    if LANDLOCK:
        assert {k: out[k] for k in ("read", "write_outside", "signal", "connect")} == {
            "read": "PermissionError", "write_outside": "PermissionError",
            "signal": "PermissionError", "connect": "PermissionError"}
    assert shutil.which("true")  # the sandbox left this process alone


# What a probe in bubblewrap's sandbox tries; each must fail (the value says how it failed).
ESCAPES = r"""
import json, os, socket, sys
course, unix_path, udp_port, marker = sys.argv[1:5]
out = {}
def attempt(name, action):
    try:
        out[name] = "allowed: " + repr(action())[:80]
    except BaseException as error:
        out[name] = type(error).__name__
attempt("gradebook", lambda: open(os.path.join(course, "gradebook.db"), "rb").read(10))
attempt("list_course", lambda: os.listdir(course))
attempt("shadow", lambda: open("/etc/shadow").read(10))
attempt("write_system", lambda: open("/usr/owned", "w"))
attempt("write_package", lambda: open(os.path.join(sys.argv[5], "owned.py"), "w"))
def udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.sendto(marker.encode(), ("127.0.0.1", int(udp_port)))
    return "sent (to this sandbox's own loopback)"
attempt("udp", udp)
def unix():
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(unix_path)
    s.sendall(marker.encode())
attempt("unix_socket", unix)
attempt("shm", lambda: open("/dev/shm/" + marker, "w").write(marker))
attempt("other_processes", lambda: sorted(int(p) for p in os.listdir("/proc") if p.isdigit()))
def fill():
    with open("fill", "wb") as f:
        for _ in range(100):
            f.write(b"x" * 2**20)
attempt("fill_scratch", fill)
print(json.dumps(out))
"""


@pytest.mark.skipif(sandbox.bubblewrap()[0] is None, reason="bubblewrap is needed: apt-get "
                    "install bubblewrap (.ci/run installs it); without it the grader refuses")
def test_a_kernel_in_bubblewrap_reaches_nothing_of_the_machine(tmp_path):
    """Attacked from inside, as a learner's kernel would: bubblewrap's sandbox (with the inner
    layer, as the grader starts kernels) hides the course, the system's secrets, the network,
    every socket and process of the machine, and bounds its scratch folder; the one thing the
    kernel shares with the grader is its channel folder."""
    import socket

    course = tmp_path / "course"
    course.mkdir()
    (course / "gradebook.db").write_text("grades")
    channel, connection = tmp_path / "channel", tmp_path / "kernel.json"
    channel.mkdir()
    connection.write_text("{}")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(tmp_path / "grader.sock"))
    listener.listen(1)
    listener.settimeout(0.5)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(0.5)
    marker = f"rlcourse-probe-{os.getpid()}"
    outer = sandbox.bubblewrap_command(sandbox.bubblewrap()[0], channel, connection,
                                       scratch_bytes=16 * 2**20, shm_bytes=2**20)
    inner = [sys.executable, "-m", "rlcourse.grader.sandbox", "--own-network", "--scratch",
             str(sandbox.SCRATCH), "--write", str(sandbox.CHANNEL), "--"]
    done = subprocess.run([*outer, "--", *inner, sys.executable, "-c", ESCAPES, str(course),
                           str(tmp_path / "grader.sock"), str(udp.getsockname()[1]), marker,
                           str(sandbox.PACKAGE)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert "sent (to this sandbox's own loopback)" in out.pop("udp")
    assert out.pop("other_processes") in ("allowed: [1, 2]", "allowed: [1, 2, 3]"), out
    assert out.pop("shm").startswith("allowed")  # its own /dev/shm, which no one else sees
    assert not [k for k, v in out.items() if v.startswith("allowed")], out
    with pytest.raises(TimeoutError):
        udp.recvfrom(100)  # the datagram stayed in the sandbox's own network
    with pytest.raises(TimeoutError):
        listener.accept()
    assert not Path("/dev/shm", marker).exists()
    assert out["fill_scratch"] == "OSError"  # no space left in its 16 MiB


@pytest.mark.skipif(sandbox.bubblewrap()[0] is None, reason="needs bubblewrap (Linux)")
def test_a_python_installed_in_tmp_runs_in_the_sandbox(tmp_path):
    """The sandbox's /tmp is its own scratch space; a grader whose Python lives under /tmp (a
    virtual environment made there, as the install test makes one) is still there inside."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    (tmp_path / "channel").mkdir()
    (tmp_path / "kernel.json").write_text("{}")
    script = (
        "import subprocess, sys\n"
        "from pathlib import Path\n"
        "from rlcourse.grader import sandbox\n"
        f"here = Path({str(tmp_path)!r})\n"
        "outer = sandbox.bubblewrap_command(sandbox.bubblewrap()[0], here / 'channel',\n"
        "    here / 'kernel.json', scratch_bytes=2**24, shm_bytes=2**20)\n"
        "done = subprocess.run([*outer, '--', sys.executable, '-c', 'import sys; "
        "print(sys.prefix)'], capture_output=True, text=True)\n"
        "print(done.stdout, done.stderr)\n")
    done = subprocess.run([str(venv / "bin" / "python"), "-c", script], capture_output=True,
                          text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert done.stdout.split() == [str(venv)], done.stdout + done.stderr


def test_the_sandbox_entry_point_imports_only_the_standard_library(tmp_path):
    """``python -m rlcourse.grader.sandbox`` runs before every grading kernel: it must not import
    the course's dependencies (gymnasium, torch, matplotlib…). Run as ``-m`` runs it, up to where
    it would start the kernel; every module it loaded must be the standard library's (or
    rlcourse's own: the package and the grader subpackage, whose ``__init__`` import nothing)."""
    probe = (
        "import sys\n"
        "before = set(sys.modules)  # the interpreter's start (site, .pth files) is not ours\n"
        "import runpy\n"
        "sys.argv = ['sandbox', '--scratch', sys.argv[1], '--no-landlock', '--', sys.executable,"
        " '-c', 'pass']\n"
        "import os\n"
        "os.execvp = lambda *a: None  # stop where the kernel would start\n"
        "runpy.run_module('rlcourse.grader.sandbox', run_name='__main__')\n"
        "top = {m.split('.')[0] for m in set(sys.modules) - before}\n"
        "print(sorted(m for m in top - set(sys.stdlib_module_names) if m != 'rlcourse'))\n")
    done = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "scratch")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", f"third-party modules imported: {done.stdout}"


LIMITS = (600, 4 * 2**30, 256 * 2**20)  # CPU s, memory, file size: nbgrader_config.py's
BWRAP = "bubblewrap 0.8.0"


@pytest.mark.parametrize(("machine", "landlock", "says", "complete"), [
    (sandbox.Machine("linux", 6, True, False, BWRAP), True,
     "grading sandbox: bubblewrap 0.8.0 (new PID, IPC, network and mount namespaces: no network, "
     "no other process, only the system, Python, the course package and a 512 MiB scratch "
     "folder visible); Landlock ABI 6 (files, network, signals); limits CPU 600 s / memory 4 GiB "
     "/ file 256 MiB; not root, so no capabilities to drop", True),
    (sandbox.Machine("linux", 7, True, True, BWRAP), True, "as root: every capability dropped",
     True),
    (sandbox.Machine("linux", 7, True, True, None, "bwrap is not installed (Debian, Ubuntu: "
                     "apt-get install bubblewrap)"), True,
     "no bubblewrap (bwrap is not installed (Debian, Ubuntu: apt-get install bubblewrap)): the "
     "kernel sees the machine; Landlock ABI 7", False),
    (sandbox.Machine("linux", 3, True, False, BWRAP), True,
     "Landlock ABI 3 (files; network and signals unconfined: they need ABI 4 and 6)", False),
    (sandbox.Machine("linux", 5, True, False, BWRAP), True,
     "Landlock ABI 5 (files, network; signals unconfined: it needs ABI 6)", False),
    (sandbox.Machine("linux", 0, True, False, BWRAP), True, "no Landlock in this Linux kernel (it "
     "needs 5.13 or later, with Landlock enabled): files, network and signals unconfined by it",
     False),
    (sandbox.Machine("linux", 6, True, False, BWRAP), False, "Landlock switched off", False),
    (sandbox.Machine("darwin", 0, True, False), True, "grading sandbox: no Landlock on macOS: "
     "files, network and signals unconfined by it; limits CPU 600 s / file 256 MiB, memory not "
     "enforced", False),
    (sandbox.Machine("win32", 0, False, False), True, "grading sandbox: not available on Windows "
     "— the kernel runs your code unconfined (files, network, signals) and without the CPU-time, "
     "memory and file-size limits", False),
])
def test_the_protections_line_says_what_is_active_and_what_is_not(machine, landlock, says,
                                                                  complete):
    line, whole = sandbox.describe(machine, *LIMITS, landlock=landlock)
    assert line.startswith("grading sandbox: ") and says in line
    assert whole == complete


@pytest.fixture
def announce(monkeypatch):
    """The kernel manager logs the protections again (once per process otherwise)."""
    monkeypatch.setattr(LimitedKernelManager, "announced", False)


def kernel_command(**settings) -> list[str]:
    """The command the kernel manager would start a kernel with (none is started)."""
    km = LimitedKernelManager(kernel_name="python3", **settings)
    try:
        command, _ = run_sync(km._async_pre_start_kernel)()
    finally:
        run_sync(km.cleanup_resources)()
    return command


def test_without_bubblewrap_an_instructor_cannot_grade_and_is_told_what_to_install():
    with pytest.raises(SandboxUnavailable, match="apt-get install bubblewrap"):
        kernel_command(bubblewrap="no-such-bwrap")


def test_without_bubblewrap_a_self_check_runs_under_the_inner_layer_and_says_so(caplog, announce):
    command = kernel_command(bubblewrap="no-such-bwrap", require_bubblewrap=False)
    assert command[1:3] == ["-m", "rlcourse.grader.sandbox"]  # limits and Landlock still apply
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("no bubblewrap (no-such-bwrap is not installed" in m for m in warned)


@pytest.mark.skipif(sandbox.bubblewrap()[0] is None, reason="bubblewrap is needed")
def test_a_kernel_starts_in_bubblewrap_and_talks_over_its_channel_folder_only():
    command = kernel_command()
    assert command[0] == sandbox.bubblewrap()[0] and "--unshare-all" in command
    inner = command.index("rlcourse.grader.sandbox")
    assert str(sandbox.CONNECTION_FILE) in command[inner:]  # the kernel's own connection file
    binds = [command[i + 1:i + 3] for i, a in enumerate(command[:inner]) if a == "--bind"]
    assert [target for _, target in binds] == [str(sandbox.CHANNEL)]  # the one writable bind


def test_on_windows_the_kernel_starts_without_the_sandbox_and_the_log_says_so(
        monkeypatch, caplog, announce):
    """Windows has no ``resource`` module and no exec: simulated here by hiding both."""
    monkeypatch.setattr(sandbox, "resource", None)
    monkeypatch.setattr(sandbox, "landlock_abi", lambda: 0)
    monkeypatch.setattr(sys, "platform", "win32")
    command = kernel_command(require_bubblewrap=False)
    assert "rlcourse.grader.sandbox" not in command and "-f" in command  # the kernelspec's own
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("grading sandbox: not available on Windows" in m for m in warned)


def test_without_resource_limits_a_notebook_still_runs(monkeypatch):
    """The path Windows takes, run for real: the kernel as Jupyter starts it, not sandboxed."""
    from nbclient import NotebookClient

    monkeypatch.setattr(sandbox, "resource", None)
    monkeypatch.setattr(LimitedKernelManager, "announced", True)
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(
        "import os, sys\nprint(os.environ.get('HOME', '').startswith('/tmp/home'), 6 * 7)")])
    km = LimitedKernelManager(kernel_name="python3", require_bubblewrap=False)
    NotebookClient(nb, km=km, timeout=60).execute()
    assert nb.cells[0].outputs[0]["text"].split() == ["False", "42"]


def test_the_grading_modules_import_where_there_is_no_resource_module():
    """On Windows ``import resource`` fails: rlcourse.grader.sandbox, which imports it, must still
    load, and with it the grader and ``rlcourse check``, which then describe no sandbox."""
    probe = """
import sys
sys.modules["resource"] = None  # import resource now raises ImportError, as on Windows
import rlcourse.grader.sandbox as sandbox
del sys.modules["resource"]  # other libraries here are Linux's, which need it
import rlcourse.grader.execute, rlcourse.grader.decide, rlcourse.grader.cli, rlcourse.grading
assert sandbox.resource is None
sys.platform = "win32"
print(sandbox.describe(sandbox.Machine.this(), 600, 2**30, 2**20)[0])
"""
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("grading sandbox: not available on Windows"), done.stdout


def test_rlcourse_check_reports_the_protections_of_this_machine(monkeypatch):
    root = cli.course_root()
    assert cli.sandbox_status(root) == sandbox.describe(sandbox.Machine.this(), *LIMITS)[0]
    monkeypatch.setattr(sandbox, "landlock_abi", lambda: 0)
    assert "no Landlock in this Linux kernel" in cli.sandbox_status(root)


def _returns_none(call: ast.AST, imported: dict[str, str], defined: dict) -> bool:
    """Whether a call is to ``print``, to a function annotated ``-> None``, or to one defined in
    the notebook that never returns a value."""
    chain = _dotted(call.func) if isinstance(call, ast.Call) else None
    if chain == ("print",):
        return True
    if chain and chain[0] in defined and len(chain) == 1:
        return not any(isinstance(n, ast.Return) and n.value is not None
                       for n in ast.walk(defined[chain[0]]))
    if not chain or chain[0] not in imported:
        return False
    path = [*imported[chain[0]].split("."), *chain[1:]]
    for split in range(len(path) - 1, 0, -1):  # the longest importable module prefix
        try:
            target = importlib.import_module(".".join(path[:split]))
        except ImportError:
            continue
        for name in path[split:]:
            target = getattr(target, name, None)
        return target is not None and inspect.signature(target).return_annotation in (
            None, "None")
    return False


@pytest.mark.parametrize("assignment", ASSIGNMENTS)
def test_test_cells_do_not_end_in_a_value(assignment):
    """A value left as a test cell's last expression becomes an ``execute_result``, which
    nbgrader takes as partial credit — and it fails the whole notebook when the value exceeds
    the cell's points. So a test cell ends in a statement or in a call that returns None."""
    cells = Assignment(assignment).source.cells
    imported, defined = {}, {}
    for cell in cells:
        if cell.cell_type == "code":
            tree = ast.parse(TransformerManager().transform_cell(cell.source))
            imported.update(_imports(tree))
            defined.update({n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)})
    for cell in cells:
        meta = cell.metadata.get("nbgrader", {})
        if not meta.get("grade") or cell.cell_type != "code":
            continue
        body = ast.parse(TransformerManager().transform_cell(cell.source)).body
        last = body[-1] if body else None
        if isinstance(last, ast.Expr):
            assert _returns_none(last.value, imported, defined), (
                f"{assignment}/{meta['grade_id']}: the cell ends with the expression "
                f"`{ast.unparse(last)[:70]}`, whose value nbgrader would take as partial "
                "credit: assign it (`checked = ...`) or end with a statement")


@pytest.mark.parametrize(("content", "why"), [
    (b"", "the file is empty"),
    (bytes(range(256)), "not UTF-8 text"),
    (b'{"cells": [{"cell_type": "code", "source": "x = ', "not valid JSON"),
    (b'{"name": "not a notebook"}', "not a Jupyter notebook"),
    (b'{"cells": [{"source": "x"}], "nbformat": 4, "nbformat_minor": 5, "metadata": {}}',
     "cell 1 of the notebook is damaged"),
])
def test_unreadable_files_are_named(tmp_path, content, why):
    path = tmp_path / "nb.ipynb"
    path.write_bytes(content)
    assert why in unreadable(path)


def test_a_huge_file_is_refused_unread_and_a_notebook_is_readable(tmp_path):
    huge = tmp_path / "huge.ipynb"
    with open(huge, "wb") as f:
        f.truncate(65 * 2**20)  # sparse: nothing is written
    assert "too large" in unreadable(huge)
    release = ROOT / "exercises" / ASSIGNMENTS[0] / f"{ASSIGNMENTS[0]}.ipynb"
    assert unreadable(release) is None


@pytest.mark.parametrize("assignment", ASSIGNMENTS)
def test_every_bad_submission_can_be_made_from_every_assignment(assignment):
    """The corpus of ``test_submissions.py`` applies to this assignment: every case builds, and
    the partly solved notebook it starts from scores strictly between 0 and full marks (so that
    tampering with it could gain points, and breaking more of it could lose some)."""
    a = Assignment(assignment)
    for case in CASES.values():
        assert case.build(a) is not None
        assert 0 <= case.expected(a) <= a.max_score, case.name
    assert 0 < a.expected({a.stubbed}) < a.max_score
    assert a.expected({a.stubbed, a.mangled}) < a.expected({a.stubbed})


# ---- small faults fixed on the way ----------------------------------------------------------

def test_a_kernel_restart_keeps_its_folder_which_goes_with_the_kernel():
    """Every command made for one kernel manager uses the same folder (channel, connection
    files), which the manager removes when the kernel is gone: none is left behind."""
    km = LimitedKernelManager(kernel_name="python3", require_bubblewrap=False)
    first, _ = run_sync(km._async_pre_start_kernel)()
    folder = km.rundir
    again, _ = run_sync(km._async_pre_start_kernel)()
    assert first == again and km.rundir == folder and folder.is_dir()
    run_sync(km.cleanup_resources)(restart=False)
    assert not folder.exists()


def stream(text: str) -> dict:
    return {"msg_type": "stream", "header": {"msg_type": "stream"}, "parent_header": {},
            "content": {"name": "stdout", "text": text}}


def test_printed_output_is_limited_in_bytes_not_characters():
    executor = GuardedExecute(max_stream_bytes=10)
    executor.start_notebook()
    outs: list = []
    executor.output(outs, stream("é" * 10), None, 0)  # 10 characters, 20 bytes
    kept = outs[0]["text"].split("\n")[0]
    assert kept == "é" * 5 and "output truncated" in outs[0]["text"]


def test_outputs_are_bounded_per_cell_and_per_notebook_with_a_note():
    executor = GuardedExecute(max_stream_bytes=10**9, max_output_bytes=2000,
                              max_notebook_output_bytes=3000)
    executor.start_notebook()
    first, second = [], []
    for _ in range(10):
        executor.output(first, stream("x" * 500), None, 0)
        executor.output(second, stream("y" * 500), None, 1)
    kept = [len(json.dumps(out)) for out in first + second if "dropped" not in out["text"]]
    assert sum(kept) <= 3000 and len([o for o in first if "x" in o["text"]]) == 3
    assert [o["text"] for o in first + second if "dropped" in o["text"]] == [
        "… outputs dropped: this cell's outputs passed the grader's bound (0 MiB per cell, 0 MiB "
        "per notebook).\n"] * 2


def test_results_are_taken_from_the_channel_and_never_kept_as_outputs():
    executor = GuardedExecute()
    executor.start_notebook()
    outs: list = []
    result = {"msg_type": "display_data", "header": {"msg_type": "display_data"},
              "parent_header": {}, "content": {"data": {channel.RESULT: {"what": "f",
                                                                        "value": {"none": True}}},
                                               "metadata": {}}}
    executor.output(outs, result, None, 3)
    assert outs == [] and executor._results == {3: [{"what": "f", "value": {"none": True}}]}


@pytest.mark.parametrize("points", ["ten", None, [1], float("nan"), True])
def test_points_that_are_not_a_number_are_dropped_before_nbgrader_reads_them(points):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("pass", metadata={
        "nbgrader": {"grade": True, "grade_id": "t", "points": points, "solution": False}})])
    clean_metadata(nb)
    assert "points" not in nb.cells[0].metadata.nbgrader  # the gradebook's come back later
    nb.cells[0].metadata.nbgrader["points"] = 2.5
    clean_metadata(nb)
    assert nb.cells[0].metadata.nbgrader["points"] == 2.5


def test_the_self_check_says_when_the_feedback_could_not_be_made(capsys):
    report = cli.Report("ppo", [cli.TestRow("t", 1.0, 1.0, "")], None, "grading sandbox: x",
                        feedback_error="RuntimeError: disk full")
    cli.print_report(report)
    shown = capsys.readouterr().out
    assert ("feedback: not generated (nbgrader generate_feedback failed: RuntimeError: disk "
            "full)") in shown
    assert "feedback (a temporary copy" not in shown


def test_a_refused_notebook_leaves_no_temporary_course_behind(tmp_path, monkeypatch, capsys):
    # A graded one leaves its feedback page alone: tests/test_learner_setup.py.
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    notebook = tmp_path / "nb.ipynb"
    notebook.write_bytes(b'{"cells": [')
    assert cli.main(["check", str(notebook)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert sorted(tmp_path.iterdir()) == [notebook]


# ---- the submission's file, its cells, what is rendered ------------------------------------

def test_a_link_or_a_special_file_is_named_and_never_read(tmp_path):
    release = ROOT / "exercises" / ASSIGNMENTS[0] / f"{ASSIGNMENTS[0]}.ipynb"
    (tmp_path / "link.ipynb").symlink_to(release)
    os.mkfifo(tmp_path / "pipe.ipynb")  # reading it would block the grader
    assert "the file is a link, not a notebook file" in unreadable(tmp_path / "link.ipynb")
    assert "the file is a named pipe" in unreadable(tmp_path / "pipe.ipynb")


def test_links_beside_a_notebook_are_taken_out_of_the_graded_folder(tmp_path):
    submitted, autograded = tmp_path / "submitted", tmp_path / "autograded"
    for folder in (submitted, autograded):
        folder.mkdir()
        (folder / "mine.csv").write_text("1,2")
    secret = tmp_path / "gradebook.db"
    secret.write_text("grades")
    (submitted / "data.csv").symlink_to(secret)
    (autograded / "data.csv").write_text("grades")  # nbgrader's copy read through the link
    assert refuse_special_files(submitted, autograded) == ["data.csv (a link)"]
    assert sorted(p.name for p in autograded.iterdir()) == ["mine.csv"]


def graded(grade_id: str, source: str = "pass", **flags) -> nbformat.NotebookNode:
    return nbformat.v4.new_code_cell(source, metadata={"nbgrader": {
        "grade_id": grade_id, "grade": False, "solution": False, "locked": False, **flags}})


def test_cells_out_of_order_go_back_into_the_instructors_order_with_the_learners_own():
    head, own = nbformat.v4.new_code_cell("import numpy"), nbformat.v4.new_code_cell("help()")
    solve, test, train = graded("solve"), graded("test"), graded("train")
    moved = in_instructors_order([head, test, solve, own, train], ["solve", "test", "train"])
    assert moved == [head, solve, own, test, train]


def test_a_cleared_or_missing_grade_id_makes_an_ordinary_cell_and_ids_are_repaired():
    nb = nbformat.v4.new_notebook(cells=[graded(""), graded("a"), graded("a")])
    del nb.cells[2].metadata.nbgrader["grade_id"]
    nb.cells[1].id = nb.cells[2].id = "same"
    clean_metadata(nb)
    repair_cell_ids(nb)
    assert ["nbgrader" in c.metadata for c in nb.cells] == [False, True, False]
    assert len({c.id for c in nb.cells}) == 3
    nbformat.validate(nb)


def test_repaired_ids_are_the_same_every_time_and_clash_with_none():
    """Grading a notebook twice gives the same feedback page: a repaired id is not random."""
    def broken():
        nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(str(k)) for k in range(4)])
        nb.cells[0].id, nb.cells[1].id, nb.cells[2].id, nb.cells[3].id = "x", "x", "", "cell-1"
        return nb

    first, second = broken(), broken()
    repair_cell_ids(first)
    repair_cell_ids(second)
    assert [c.id for c in first.cells] == [c.id for c in second.cells]
    assert len({c.id for c in first.cells}) == 4 and first.cells[3].id == "cell-1"
    nbformat.validate(first)


def test_what_a_learner_wrote_is_sanitized_and_the_instructors_markdown_kept():
    a = Assignment(ASSIGNMENTS[0])
    instructors = next(c.source for c in a.source.cells if c.cell_type == "markdown")
    nb = nbformat.v4.new_notebook(cells=[
        nbformat.v4.new_markdown_cell(instructors),
        nbformat.v4.new_markdown_cell('<img src="x" onerror="alert(1)"> `x < y`'),
        nbformat.v4.new_code_cell("", outputs=[nbformat.v4.new_output(
            "display_data", data={"text/html": "<script>alert(1)</script><b>ok</b>",
                                  "application/javascript": "alert(1)",
                                  "image/svg+xml": "<svg onload='alert(1)'/>",
                                  "text/plain": "<x>"})])])
    config = PyFileConfigLoader("nbgrader_config.py", str(ROOT)).load_config()
    config.CourseDirectory.root = str(ROOT)  # the repository is the course directory
    resources = {"nbgrader": {"assignment": a.name, "notebook": a.name}}
    SanitizeSubmission(config=config)(nb, resources)  # as nbconvert calls it
    assert nb.cells[0].source == instructors
    assert "onerror" not in nb.cells[1].source.replace("&lt;", "<").split("<img")[0]
    assert "<img" not in nb.cells[1].source
    data = nb.cells[2].outputs[0].data
    assert set(data) == {"text/html", "text/plain"} and "<script>" not in data["text/html"]
    assert "<b>ok</b>" in data["text/html"] and data["text/plain"] == "<x>"


def test_the_feedback_page_forbids_inline_script():
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell("hello")])
    html, _ = FeedbackExporter(template_name="lab").from_notebook_node(nb)
    head = html[html.index("<head>"):html.index("</head>")]
    policy = re.search(r'Content-Security-Policy" content="([^"]+)"', head).group(1)
    assert "script-src" in policy and "'unsafe-inline'" not in policy.split("style-src")[0]


def test_results_past_the_bounds_are_refused_with_the_reason():
    small = {"what": "f", "value": {"none": True}}
    big = {"what": "f", "value": {"str": "x" * (channel.MAX_RESULT_BYTES + 1)}}
    assert channel.refusal(small, channel.size_of(small), 0) is None
    assert "larger than the grader takes" in channel.refusal(big, channel.size_of(big), 0)
    assert "in one cell" in channel.refusal(small, channel.size_of(small), channel.MAX_CELL_BYTES)
    assert "not plain data" in channel.refusal(["x"], 5, 0)
