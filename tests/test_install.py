"""The course installs from the public PyPI alone, on every platform a learner brings.

For CPython 3.11, 3.12 and 3.13 on Linux x86_64, macOS arm64 and Windows amd64, pip resolves,
without installing anything (``--dry-run``) and isolated from this machine's pip configuration
(which adds a local wheel folder), so that it sees only the public PyPI, in one resolution per
target: every pin of ``requirements.lock`` (``-r``: each must have a wheel for the target) and
the project's own dependencies (``dependencies`` and the ``dev`` extra of ``pyproject.toml``)
with all of theirs. That brings in what only that platform needs (pywinpty on Windows, appnope
on macOS) and fails on a pin that conflicts with another or with what the project asks for:
a learner's ``pip install -c requirements.lock -e '.[dev]'`` installs a subset of this.

Each Python is taken at its first release (3.11.0, …), the strictest for ``Requires-Python``:
a learner's Python may be old (Debian 12's is 3.11.2). pip chooses wheels for ``--platform`` and
``--python-version`` but evaluates environment markers (``; sys_platform == "win32"``) for the
Python that runs it, so a Windows resolution would pull in Linux's CUDA libraries and leave out
pywinpty; pip therefore runs here with its marker environment set to the target's.

These tests need the network to PyPI; the 9 resolutions run in threads, all at once (pip
waits on the network for about four fifths of a run).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LOCK = ROOT / "requirements.lock"

# Every one xdist worker: the resolutions are made once, for all the tests below.
pytestmark = [pytest.mark.xdist_group("install"), pytest.mark.slow(6)]

# glibc 2.28 and later (Debian 10, Ubuntu 20.04, RHEL 8): pip takes a --platform tag literally,
# so each older manylinux tag such a system also accepts is named, with the legacy aliases.
LINUX_TAGS = [f"manylinux_2_{minor}_x86_64" for minor in range(28, 4, -1)] + [
    "manylinux2014_x86_64", "manylinux2010_x86_64", "manylinux1_x86_64"]
PLATFORMS = {  # system: (wheel tags, its values of the environment markers)
    "linux": (LINUX_TAGS, {"os_name": "posix", "sys_platform": "linux",
                           "platform_system": "Linux", "platform_machine": "x86_64"}),
    # pip widens a macOS tag to the older macOS versions and to universal2 by itself
    "macos": (["macosx_14_0_arm64"], {"os_name": "posix", "sys_platform": "darwin",
                                      "platform_system": "Darwin", "platform_machine": "arm64"}),
    "windows": (["win_amd64"], {"os_name": "nt", "sys_platform": "win32",
                                "platform_system": "Windows", "platform_machine": "AMD64"}),
}
PYTHONS = ["3.11", "3.12", "3.13"]
# What only one platform needs, and so shows that pip saw the target's markers.
ONLY_ON = {"windows": "pywinpty", "macos": "appnope"}

# pip, with the marker environment of the target (argv[1], JSON) instead of its own.
PIP_FOR_TARGET = """
import json, sys
from pip._internal.cli.main import main
from pip._vendor.packaging import markers
target = json.loads(sys.argv[1])
host = markers.default_environment
markers.default_environment = lambda: {**host(), **target}
sys.exit(main(sys.argv[2:]))
"""
UNREACHABLE = ("NewConnectionError", "Failed to establish a new connection", "Retrying (Retry(",
               "Temporary failure in name resolution", "Name or service not known",
               "Network is unreachable", "ConnectTimeout", "ProxyError")


@dataclass(frozen=True)
class Target:
    python: str
    system: str

    def __str__(self) -> str:
        return f"CPython {self.python} on {self.system}"

    @property
    def id(self) -> str:
        return f"cp{self.python.replace('.', '')}-{self.system}"

    def pip_options(self) -> list[str]:
        tags, _ = PLATFORMS[self.system]
        return ["--python-version", self.python, *(a for tag in tags for a in ("--platform", tag))]

    def markers(self) -> dict[str, str]:
        release = f"{self.python}.0"
        return PLATFORMS[self.system][1] | {"python_version": self.python,
                                            "python_full_version": release,
                                            "implementation_name": "cpython",
                                            "implementation_version": release,
                                            "platform_python_implementation": "CPython"}


TARGETS = [Target(python, system) for python in PYTHONS for system in PLATFORMS]


@dataclass
class Resolution:
    command: str
    returncode: int
    stderr: str
    packages: dict[str, str]  # normalised name -> version

    def explain(self, target: Target, what: str) -> str:
        tail = "\n".join(self.stderr.strip().splitlines()[-15:])
        if any(sign in self.stderr for sign in UNREACHABLE):
            return (f"{target}: pip could not reach the package index — this test needs the "
                    f"network to the public PyPI.\n{tail}")
        return f"{target}: {what} failed (exit {self.returncode}):\n$ {self.command}\n{tail}"


def normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def lock_pins() -> dict[str, str]:
    """The pins of requirements.lock, name -> version; a line of any other form is an error."""
    pins = {}
    for number, line in enumerate(LOCK.read_text().splitlines(), 1):
        match = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", line.strip())
        assert match, f"requirements.lock line {number} is not `name==version`: {line!r}"
        pins[normalise(match[1])] = match[2]
    return pins


def project_requirements() -> list[str]:
    """What the learner's install asks for: pyproject.toml's dependencies and the dev extra."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return project["dependencies"] + project["optional-dependencies"]["dev"]


def resolve(target: Target, requirements: list[str], workdir: Path) -> Resolution:
    workdir.mkdir(parents=True)
    report = workdir / "report.json"
    # --isolated drops this machine's configuration, and with it the setting that spares
    # every run pip's own look-up of a newer pip.
    options = ["install", "--isolated", "--disable-pip-version-check", "--dry-run",
               "--ignore-installed", "--only-binary=:all:",
               *target.pip_options(), "--target", str(workdir / "target"), "--quiet",
               "--report", str(report), *requirements]
    done = subprocess.run([sys.executable, "-c", PIP_FOR_TARGET, json.dumps(target.markers()),
                           *options], capture_output=True, text=True, cwd=ROOT, timeout=900)
    packages = {}
    if done.returncode == 0:
        packages = {normalise(item["metadata"]["name"]): item["metadata"]["version"]
                    for item in json.loads(report.read_text())["install"]}
    return Resolution("pip " + " ".join(options), done.returncode, done.stderr, packages)


@pytest.fixture(scope="session")  # built once per run, as test_submissions.klass says why
def resolutions(tmp_path_factory) -> dict[str, Resolution]:
    """Target id -> pip's resolution of the lock's pins and the project's requirements."""
    work = tmp_path_factory.mktemp("install")
    requirements = ["-r", str(LOCK), *project_requirements()]
    with ThreadPoolExecutor(len(TARGETS)) as pool:
        futures = {t.id: pool.submit(resolve, t, requirements, work / t.id) for t in TARGETS}
        return {key: future.result() for key, future in futures.items()}


def test_the_lock_pins_public_versions_only():
    for name, version in lock_pins().items():
        assert "+" not in version, (
            f"requirements.lock pins {name}=={version}: a local version label ('+…') names a "
            "build that exists only on the machine that made the lock, not on PyPI; `make lock` "
            "strips it")


def test_the_learners_guide_takes_the_locked_torch_from_pytorchs_cpu_index():
    guide = ROOT / "book" / "intro.md"  # the learners' guide, where the install is explained
    command = re.search(r"pip install torch==(\S+) --index-url https://download\.pytorch\.org/"
                        r"whl/cpu", guide.read_text())
    assert command, f"{guide.name} no longer shows how to install the CPU-only torch"
    assert command[1] == lock_pins()["torch"], (
        f"{guide.name} installs torch=={command[1]}, the lock pins {lock_pins()['torch']}")


@pytest.mark.parametrize("target", TARGETS, ids=lambda t: t.id)
def test_the_lock_and_the_project_install(target, resolutions):
    result = resolutions[target.id]
    assert result.returncode == 0, result.explain(
        target, "every pin of the lock with the project's dependencies")
    pins = lock_pins()
    missing = sorted(set(pins) - set(result.packages))
    assert not missing, f"{target}: pins pip did not take: {missing}"
    moved = {name: version for name, version in result.packages.items()
             if name in pins and pins[name] != version}
    assert not moved, f"{target}: pip went past the lock's pins: {moved}"
    for system, package in ONLY_ON.items():  # pip saw the target's markers, not this machine's
        assert (package in result.packages) == (target.system == system), (
            f"{target}: {package} {'missing' if target.system == system else 'included'} — "
            "the environment markers were not evaluated for the target")


def test_an_unreachable_index_is_reported_as_such(tmp_path):
    # A real pip failure without a network: the discard port of this machine refuses at once.
    done = subprocess.run([sys.executable, "-m", "pip", "download", "--isolated",
                           "--disable-pip-version-check", "--no-deps", "--retries", "1",
                           "--index-url", "http://127.0.0.1:9/simple", "--dest", str(tmp_path),
                           "six"], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    message = Resolution("pip download six", done.returncode, done.stderr, {}).explain(
        TARGETS[0], "every pin of the lock with the project's dependencies")
    assert message.startswith("CPython 3.11 on linux: pip could not reach the package index — "
                              "this test needs the network to the public PyPI"), message
