"""The README's way in without make, followed step by step in a fresh venv: install, JupyterLab
on the exercises, and the self-check.

The commands are the Linux/macOS ones of README.md ("For learners"), run from the repository
root; pip uses this machine's configuration (its local torch wheel among the packages), as a
learner's pip uses theirs. The venv is built once, in a temporary directory.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


# The README's commands for Linux and macOS, which the test below runs.
README_COMMANDS = ["python3 -m venv .venv",
                   ".venv/bin/python -m pip install -c requirements.lock -e .",
                   ".venv/bin/jupyter lab exercises/",
                   ".venv/bin/rlcourse check exercises/ppo/ppo.ipynb"]


def test_the_readme_gives_these_commands():
    readme = (ROOT / "README.md").read_text()
    missing = [command for command in README_COMMANDS if command not in readme]
    assert not missing, f"README.md no longer says {missing}: update this test with it"


def run(step: str, command: list[str], timeout: float, **kwargs) -> subprocess.CompletedProcess:
    """Run one documented step; a failure names the step and shows what the command said."""
    done = subprocess.run([str(c) for c in command], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, **kwargs)
    assert done.returncode == 0, (f"step '{step}' failed (exit {done.returncode}):\n"
                                  f"$ {' '.join(map(str, command))}\n{done.stderr[-3000:]}")
    return done


@pytest.fixture(scope="module")
def learner_bin(tmp_path_factory) -> Path:
    """The bin directory of a venv made as the README says: `python3 -m venv .venv`, then
    `.venv/bin/python -m pip install -c requirements.lock -e .` (no dev extra)."""
    venv = tmp_path_factory.mktemp("learner") / ".venv"
    run("python3 -m venv .venv", [sys.executable, "-m", "venv", venv], timeout=300)
    run("pip install -c requirements.lock -e .",
        [venv / "bin" / "python", "-m", "pip", "install", "--quiet", "-c", "requirements.lock",
         "-e", "."], timeout=1800)
    return venv / "bin"


def get(url: str) -> tuple[int, str]:
    with urllib.request.urlopen(url, timeout=30) as response:
        return response.status, response.read().decode()


def start_lab(bin_dir: Path, home: Path, token: str) -> tuple[subprocess.Popen, int]:
    """`jupyter lab exercises/` on a free port of 127.0.0.1; its runtime file gives the port."""
    runtime = home / "runtime"
    env = dict(os.environ, JUPYTER_RUNTIME_DIR=str(runtime),
               JUPYTER_CONFIG_DIR=str(home / "config"), JUPYTER_DATA_DIR=str(home / "data"))
    command = [bin_dir / "jupyter", "lab", "exercises/", "--no-browser", "--port=0",
               "--ServerApp.ip=127.0.0.1", f"--IdentityProvider.token={token}"]
    if os.geteuid() == 0:  # this machine's CI runs as root, which Jupyter refuses by default
        command.append("--allow-root")
    log = (home / "lab.log").open("w")
    lab = subprocess.Popen([str(c) for c in command], cwd=ROOT, env=env, stdout=log,
                           stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        servers = list(runtime.glob("jpserver-*.json"))
        if servers:
            return lab, json.loads(servers[0].read_text())["port"]
        if lab.poll() is not None:
            break
        time.sleep(0.5)
    lab.kill()
    pytest.fail(f"step 'jupyter lab exercises/' failed: no server after 120 s "
                f"(exit {lab.poll()}):\n{(home / 'lab.log').read_text()[-3000:]}")


@pytest.mark.slow(3)
def test_the_documented_install_serves_jupyterlab_and_runs_the_self_check(learner_bin,
                                                                         tmp_path):
    token = secrets.token_hex(16)
    lab, port = start_lab(learner_bin, tmp_path, token)
    base = f"http://127.0.0.1:{port}"
    try:
        status, page = get(f"{base}/lab?token={token}")
        assert status == 200 and "jupyter-config-data" in page, (
            f"step 'jupyter lab exercises/': /lab did not serve JupyterLab ({status})")
        status, listing = get(f"{base}/api/contents/ppo?token={token}")
        notebooks = {item["name"] for item in json.loads(listing)["content"]
                     if item["type"] == "notebook"}
        assert "ppo.ipynb" in notebooks, (
            f"step 'jupyter lab exercises/': /api/contents/ppo lists {sorted(notebooks)}")
        request = urllib.request.Request(f"{base}/api/shutdown?token={token}", method="POST")
        urllib.request.urlopen(request, timeout=30).close()
        lab.wait(timeout=60)
    finally:
        if lab.poll() is None:
            lab.kill()
            lab.wait()

    # The unimplemented release: every test fails, so the check exits 1 with a total of 0.
    done = subprocess.run([str(learner_bin / "rlcourse"), "check", "exercises/ppo/ppo.ipynb"],
                          capture_output=True, text=True, timeout=900, cwd=ROOT,
                          env=dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache")))
    step = "rlcourse check exercises/ppo/ppo.ipynb"
    assert done.returncode == 1, (f"step '{step}': exit {done.returncode}, expected 1 (not all "
                                  f"points):\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    lines = done.stdout.splitlines()
    assert lines[1].startswith("grading sandbox: "), f"step '{step}':\n{done.stdout}"
    total = next((line.split() for line in lines if line.startswith("total")), None)
    assert total is not None and total[1:3] == ["0", "/"] and float(total[3]) > 0, (
        f"step '{step}': no total of 0 points in its report:\n{done.stdout}")
    # The check's temporary course is gone; its feedback page, the one file left, is named.
    feedback = Path(lines[-1].rsplit(": ", 1)[-1])
    assert feedback.is_file() and list(feedback.parent.iterdir()) == [feedback], (
        f"step '{step}': left more than its feedback page:\n{done.stdout}")
    shutil.rmtree(feedback.parent)
