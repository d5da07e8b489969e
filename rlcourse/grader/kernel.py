"""The grading kernels: started confined, talked to over a channel that survives no network.

:class:`LimitedKernelManager` starts every grading kernel — the learner's and the trusted one —
inside the sandbox of :mod:`rlcourse.grader.sandbox`: under bubblewrap where the machine has it
(required for an instructor's grading: ``require_bubblewrap``), else under the sandbox module's
second layer alone (a learner's own laptop), and on Windows as Jupyter starts it. The kernel's
ZeroMQ channels are IPC sockets in a folder of the grader's, bound into the sandbox: the kernel
has no network at all. Messages bigger than ``max_message_bytes`` are dropped by the sockets
that read them, the client's included. An interrupt is a message on the control channel (a
signal does not cross into the sandbox's PID namespace).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import zmq
from jupyter_client.manager import AsyncKernelManager
from jupyter_core.utils import run_sync
from traitlets import Bool, Integer, List, Unicode

from rlcourse.grader import sandbox


class SandboxUnavailable(RuntimeError):
    """The grading sandbox the course requires is missing on this machine."""


class LimitedKernelManager(AsyncKernelManager):
    """Starts a kernel confined, with the limits below (``nbgrader_config.py`` sets them)."""

    cpu_seconds = Integer(600, help="CPU time of the kernel, s, and as much again for each "
                          "process it starts (RLIMIT_CPU is per process; 0: none)"
                          ).tag(config=True)
    memory_bytes = Integer(4 * 2**30, help="address space of the kernel, bytes (0: none)"
                           ).tag(config=True)
    file_bytes = Integer(256 * 2**20, help="largest file the kernel may write, bytes (0: none)"
                         ).tag(config=True)
    scratch_bytes = Integer(512 * 2**20, help="size of the kernel's scratch folder (its /tmp, "
                            "working folder and HOME), bytes").tag(config=True)
    shm_bytes = Integer(64 * 2**20, help="size of the kernel's /dev/shm, bytes").tag(config=True)
    landlock = Bool(True, help="confine the kernel's files, network and signals with Landlock "
                    "too (the second layer)").tag(config=True)
    bubblewrap = Unicode("bwrap", help="the bubblewrap program").tag(config=True)
    require_bubblewrap = Bool(True, help="refuse to grade without bubblewrap (Linux only; "
                              "`rlcourse check`, a learner's self-check, sets it False)"
                              ).tag(config=True)
    max_message_bytes = Integer(16 * 2**20, help="largest message the grader accepts from the "
                                "kernel (ZeroMQ drops bigger ones), bytes").tag(config=True)
    files = List(Unicode(), help="regular files (the instructor's) put read-only into the "
                 "kernel's working folder")

    rundir: Path | None = None  # the grader's folder for this kernel: channel, connection files
    announced = False  # the protections are logged once per process, not once per notebook

    def machine(self) -> sandbox.Machine:
        return sandbox.Machine.this(self.bubblewrap)

    def protections(self, machine: sandbox.Machine | None = None) -> tuple[str, bool]:
        """What confines the kernel on ``machine`` (this one by default), in one line, and
        whether that is all of it (:func:`rlcourse.grader.sandbox.describe`)."""
        return sandbox.describe(machine or self.machine(), self.cpu_seconds, self.memory_bytes,
                                self.file_bytes, self.landlock, self.scratch_bytes)

    def required_sandbox(self, machine: sandbox.Machine) -> None:
        """Raise :class:`SandboxUnavailable` where the course requires bubblewrap and it is not
        there."""
        if self.require_bubblewrap and machine.bubblewrap is None:
            raise SandboxUnavailable(
                "The grader runs every submission inside bubblewrap, which is not available "
                f"here: {machine.why_no_bubblewrap}. Install it (Debian, Ubuntu: apt-get install "
                "bubblewrap; Fedora: dnf install bubblewrap) and grade on Linux; see "
                "ARCHITECTURE.md, 'The trust boundary'.")

    async def _async_pre_start_kernel(self, **kw: Any):
        machine = self.machine()
        if not LimitedKernelManager.announced:
            line, complete = self.protections(machine)
            (self.log.info if complete else self.log.warning)(line)
            LimitedKernelManager.announced = True
        self.required_sandbox(machine)
        if machine.can_sandbox and self.rundir is None:  # a restart keeps its folder
            # Short: a Unix socket's path has at most ~100 bytes.
            self.rundir = Path(tempfile.mkdtemp(prefix="rlk-"))
            (self.rundir / "channel").mkdir()
            (self.rundir / "scratch").mkdir()
            self.transport = "ipc"
            self.ip = str(self.rundir / "channel" / "k")
            self.connection_file = str(self.rundir / "kernel.json")
        return await super()._async_pre_start_kernel(**kw)

    def format_kernel_cmd(self, extra_arguments: list[str] | None = None) -> list[str]:
        command = super().format_kernel_cmd(extra_arguments)
        self.context.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
        machine = self.machine()
        if not machine.can_sandbox:  # Windows: the kernel as Jupyter starts it, unconfined
            return command
        limits = ["--cpu", str(self.cpu_seconds), "--memory", str(self.memory_bytes),
                  "--file-size", str(self.file_bytes)] + ([] if self.landlock
                                                          else ["--no-landlock"])
        inner = [sys.executable, "-m", "rlcourse.grader.sandbox", *limits]
        if machine.bubblewrap is None:
            return [*inner, "--scratch", str(self.rundir / "scratch"), "--read",
                    self.connection_file, "--write", str(self.rundir / "channel"), "--",
                    *command]
        # The kernel's own connection file names its sockets where it sees them.
        inside = json.loads(Path(self.connection_file).read_text())
        inside["ip"] = str(sandbox.CHANNEL / "k")
        (self.rundir / "inside.json").write_text(json.dumps(inside))
        kernel = [sandbox.CONNECTION_FILE.as_posix() if arg == self.connection_file else arg
                  for arg in command]
        self.kernel_spec.interrupt_mode = "message"  # no signal crosses into the sandbox
        outer = sandbox.bubblewrap_command(
            sandbox.bubblewrap(self.bubblewrap)[0], self.rundir / "channel",
            self.rundir / "inside.json", scratch_bytes=self.scratch_bytes,
            shm_bytes=self.shm_bytes, files=[Path(f) for f in self.files])
        return [*outer, "--", *inner, "--own-network", "--scratch", str(sandbox.SCRATCH),
                "--read", str(sandbox.CONNECTION_FILE), "--write", str(sandbox.CHANNEL),
                "--fonts", str(sandbox.FONT_CACHE), "--", *kernel]

    def client(self, **kwargs: Any):
        """A client whose sockets, like the manager's, drop messages over the size limit."""
        kc = super().client(**kwargs)
        kc.context.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
        return kc

    async def cleanup_resources(self, restart: bool = False) -> None:
        await super().cleanup_resources(restart=restart)
        if self.rundir is not None and not restart:
            shutil.rmtree(self.rundir, ignore_errors=True)
            self.rundir = None


class StartedKernel:
    """A confined kernel started now, in a fresh empty folder of its own, that runs ``preload``
    (its ``exec_lines``) on its own while the caller goes on; a client connects when it is
    needed (``km``), and :meth:`stop` ends it and removes the folder.

    The trusted kernel starts this way as the learner's notebook begins: its start (the kernel,
    then torch with the course package: ~2 s here) overlaps the learner's run instead of
    following it. The two kernels are as apart as two students' in a class graded in parallel:
    each in a sandbox of its own."""

    def __init__(self, config: Any, log: Any, kernel_name: str, files: list[str], preload: str):
        self.folder = tempfile.mkdtemp(prefix="rlcourse-trusted-")
        self.km = LimitedKernelManager(kernel_name=kernel_name, config=config, log=log)
        self.km.files = files
        try:
            run_sync(self.km.start_kernel)(cwd=self.folder,
                                           extra_arguments=[f"--IPKernelApp.exec_lines={preload}"])
        except BaseException:
            run_sync(self.km.cleanup_resources)()
            shutil.rmtree(self.folder, ignore_errors=True)
            raise

    def stop(self) -> None:
        """End the kernel, if it still runs, and remove its folder."""
        if self.km.has_kernel:
            run_sync(self.km.shutdown_kernel)(now=True)  # its channel folder goes with it
        shutil.rmtree(self.folder, ignore_errors=True)


def watch_disconnect(socket: zmq.Socket) -> zmq.Socket:
    """A socket that receives an event when ``socket`` loses its connection: ZeroMQ ends a
    connection for good when the peer sends a message over ``MAXMSGSIZE``, silently otherwise.
    (A plain socket in the same context: it is polled between cells, without the event loop.)"""
    address = f"inproc://disconnects-{id(socket)}"
    socket.monitor(address, zmq.EVENT_DISCONNECTED)
    watcher = zmq.Socket(socket.context, zmq.PAIR)
    watcher.connect(address)
    return watcher


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def exit_reason(km: Any) -> str:
    """What ended the kernel of ``km``, in plain words (call it after the kernel died)."""
    process = getattr(getattr(km, "provisioner", None), "process", None)
    code = None
    for _ in range(20):  # the process may take a moment to be reaped
        code = process.poll() if process is not None else None
        if code is not None:
            break
        time.sleep(0.1)
    if code is None:
        return "it stopped answering"
    # bubblewrap exits with 128 + N when the kernel died of signal N; by name: Windows has none
    # of these signals (and no negative exit codes).
    number = -code if code < 0 else code - 128 if code > 128 and os.name == "posix" else None
    name = _signal_name(number) if number else None
    if name == "SIGXCPU":
        return (f"it used up its {getattr(km, 'cpu_seconds', '?')} s of CPU time (the grader's "
                "limit) and was stopped")
    if name == "SIGKILL":
        return ("it was killed (SIGKILL) — by your code (os.kill, a crash of a library) or "
                "by the system when the machine ran out of memory")
    if name == "SIGXFSZ":
        return "it wrote a file larger than the grader allows"
    if name is not None:
        return f"it crashed ({name}) — e.g. ctypes or a C extension misused"
    return (f"it exited with status {code} — does your code call os._exit(), exit() or "
            "quit()? A notebook must not end its own kernel")
