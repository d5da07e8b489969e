"""A class on JupyterHub, driven in a real browser (README, "A class on JupyterHub").

A real JupyterHub on 127.0.0.1 runs the repository's own config (``jupyterhub/``): PAM login
with Linux accounts, one JupyterLab server per user started as that user, nbgrader's extensions
as its JupyterHub guide sets them up, one filesystem exchange. This test makes the accounts (an
instructor and three students, with passwords) and removes them afterwards, whether it passes or
not. Headless Chromium (Debian's), driven by Playwright, then does what the class does:

- the instructor logs in, opens Formgrader, generates and releases ``ppo``;
- each student logs in, fetches ``ppo`` from the Assignments list, opens it, pastes their code
  into the solution cells (one right: the solutions of ``solutions/ppo``; one with the clip's
  ``min`` taken as ``max``; one leaves it blank), runs all cells and reads the first failing
  test's message, presses Validate, saves and submits;
- the instructor collects, autogrades each submission and releases the feedback in Formgrader
  (the course's ``nbgrader_config.py``: grading limits, the sandbox);
- each student fetches their feedback and reads their score in it.

Every score, in Formgrader and in each student's feedback, equals what ``rlcourse check`` gives
the very notebook that student submitted. A screenshot of every step goes to
``tests/output/jupyterhub/`` (git-ignored; kept after the run), with the hub's log and each
user's server log; a failure adds a screenshot of every open page (``failed-*.png``) and prints
the logs' ends and the last step's screenshot.

Needs root (it makes Linux users; CI runs as root), Debian's ``chromium`` and ``acl``, and
npm's ``configurable-http-proxy`` (``.ci/run`` installs all three): without one it fails, it
does not skip. It takes three to five minutes on two busy cores.
"""

from __future__ import annotations

import grp
import os
import pwd
import re
import secrets
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import nbformat
import pytest
import yaml
from playwright.sync_api import Page, sync_playwright

ROOT = Path(__file__).resolve().parent.parent
HUB_CONFIG = ROOT / "jupyterhub" / "jupyterhub_config.py"
OUTPUT = ROOT / "tests" / "output" / "jupyterhub"
BASE = Path(tempfile.gettempdir()) / "rlcourse-jupyterhub"  # homes, exchange, the hub's state
CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]
ASSIGNMENT = "ppo"
MARKER = "rlcourse JupyterHub test"  # the accounts' full name: this test made them
GROUPS = {"RLCOURSE_STUDENTS": "rlchub-students", "RLCOURSE_INSTRUCTORS": "rlchub-instructors"}
INSTRUCTOR = "rlchub-instructor"
STUDENTS = {"rlchub-right": "right", "rlchub-wrong": "max instead of min",
            "rlchub-blank": "blank"}
USERS = [INSTRUCTOR, *STUDENTS]
# What each student reads after running all cells: the training check's result, or the message
# of the first test that fails (the run stops there).
AFTER_RUN_ALL = {"right": ("test_training_check",
                           "mean return over 10 episodes, actions sampled"),
                 "max instead of min": ("test_ppo_clip_loss_visible", "max instead of min"),
                 "blank": ("test_probability_ratio_visible", "is not implemented yet")}
SCORE = re.compile(r"Score: ([\d.]+) / ([\d.]+)")
# Generous bounds for one step on a busy two-core machine; the whole test takes minutes.
STEP_MS = 240_000

pytestmark = [pytest.mark.xdist_group("jupyterhub"), pytest.mark.slow(8)]


def run(*command: str) -> None:
    done = subprocess.run(command, capture_output=True, text=True)
    assert done.returncode == 0, f"{' '.join(command)} failed: {done.stderr.strip()}"


def require() -> None:
    """Fail, naming the missing piece, unless everything this test needs is here."""
    if os.geteuid() != 0:
        pytest.fail("the JupyterHub test makes Linux users and starts their servers: run it as "
                    "root (CI does)", pytrace=False)
    missing = [f"{tool} ({how})" for tool, how in [
        ("configurable-http-proxy", "npm install -g configurable-http-proxy@5.2.0"),
        ("setfacl", "apt-get install acl"), ("getfacl", "apt-get install acl"),
        ("useradd", "apt-get install passwd"), ("chpasswd", "apt-get install passwd"),
        ("runuser", "apt-get install util-linux")] if shutil.which(tool) is None]
    if not Path(CHROMIUM).exists():
        missing.append("chromium (apt-get install chromium)")
    if missing:
        pytest.fail(f"the JupyterHub test needs {', '.join(missing)}; .ci/run installs them",
                    pytrace=False)


def free_ports(n: int) -> list[int]:
    """``n`` different free ports of 127.0.0.1."""
    sockets = [socket.socket() for _ in range(n)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


def tail(path: Path, lines: int = 60) -> str:
    if not path.is_file():
        return f"({path}: no such file)"
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


# ---- the accounts: Linux users in two groups, removed afterwards --------------------------

def kill_processes(uid: int) -> None:
    """End every process of ``uid`` (a user this test made), by its process id."""
    for _ in range(50):
        pids = [int(p.name) for p in Path("/proc").iterdir()
                if p.name.isdigit() and _owner(p) == uid]
        if not pids:
            return
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        time.sleep(0.1)


def _owner(proc: Path) -> int | None:
    try:
        return proc.stat().st_uid
    except FileNotFoundError:
        return None


def untraversable(paths: list[Path]) -> list[Path]:
    """The directories on the way to ``paths`` that other users may not enter. Here that is
    ``/root``: the virtual environment's Python is pyenv's, in root's home."""
    found: list[Path] = []
    for path in paths:
        for folder in [path, *path.parents]:
            if (folder.is_dir() and not folder.stat().st_mode & stat.S_IXOTH
                    and folder not in found):
                found.append(folder)
    return found


def end_stale_hub() -> None:
    """Stop the hub of an earlier run that was killed before it could (its process id is in
    ``BASE``); the hub stops its proxy and the users' servers on its way out."""
    pid_file = BASE / "hub" / "hub.pid"
    if not pid_file.is_file():
        return
    pid = int(pid_file.read_text())
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes()
    except FileNotFoundError:
        return
    if b"jupyterhub" in command and b"test_config.py" in command:
        os.kill(pid, signal.SIGTERM)
        for _ in range(300):
            if not Path(f"/proc/{pid}").exists():
                break
            time.sleep(0.1)


def remove_accounts(folders: list[Path]) -> None:
    """Remove this test's users, groups and ACL entries: this run's, or those of an earlier run
    that was killed. Refuses to touch an account of the same name that it did not make."""
    end_stale_hub()
    for name in USERS:
        try:
            user = pwd.getpwnam(name)
        except KeyError:
            continue
        if user.pw_gecos != MARKER:
            pytest.fail(f"a user {name!r} exists that this test did not make", pytrace=False)
        kill_processes(user.pw_uid)
        run("userdel", name)
    for group in GROUPS.values():
        try:
            members = set(grp.getgrnam(group).gr_mem)
        except KeyError:
            continue
        if members - set(USERS):
            pytest.fail(f"a group {group!r} exists that this test did not make", pytrace=False)
        for folder in folders:
            subprocess.run(["setfacl", "-x", f"g:{group}", str(folder)], capture_output=True)
        run("groupdel", group)
    for folder in folders:
        acl = subprocess.run(["getfacl", "--omit-header", "--absolute-names", str(folder)],
                             capture_output=True, text=True, check=True).stdout
        # Only the owner, group, other and mask entries left (the test's were the only others):
        # back to the plain mode bits, as before.
        if all(e.split(":")[1] == "" for e in acl.split() if not e.startswith("#")):
            run("setfacl", "--remove-all", str(folder))
    shutil.rmtree(BASE, ignore_errors=True)


@pytest.fixture(scope="module")
def accounts():
    """The instructor and the students: Linux users with passwords and homes under ``BASE``.
    Every user may enter the folders on the way to the course's Python and this repository
    (an ACL entry for the two groups, removed afterwards)."""
    require()
    shutil.rmtree(OUTPUT, ignore_errors=True)
    OUTPUT.mkdir(parents=True)
    folders = untraversable([Path(os.path.realpath(sys.executable)), Path(sys.base_prefix),
                             Path(sys.prefix), ROOT, BASE.parent])
    remove_accounts(folders)
    passwords = {name: secrets.token_urlsafe(12) for name in USERS}
    try:
        for group in GROUPS.values():
            run("groupadd", group)
        (BASE / "home").mkdir(parents=True)
        BASE.chmod(0o755)
        (BASE / "home").chmod(0o755)
        for name in USERS:
            group = GROUPS["RLCOURSE_INSTRUCTORS" if name == INSTRUCTOR else "RLCOURSE_STUDENTS"]
            run("useradd", "--create-home", "--home-dir", str(BASE / "home" / name),
                "--comment", MARKER, "--groups", group, "--shell", "/bin/bash", name)
        subprocess.run(["chpasswd"], input="".join(f"{n}:{p}\n" for n, p in passwords.items()),
                       text=True, check=True)
        for folder in folders:
            run("setfacl", "-m", ",".join(f"g:{g}:x" for g in GROUPS.values()), str(folder))
        probe = subprocess.run(["runuser", "-u", INSTRUCTOR, "--", sys.executable, "-c",
                                "import jupyterhub, nbgrader, rlcourse"],
                               capture_output=True, text=True)
        assert probe.returncode == 0, (
            f"the test's users cannot run the course's Python ({sys.executable}): every user "
            f"must be able to read the checkout and its virtual environment\n{probe.stderr}")
        yield passwords
    finally:
        for name in USERS:  # each user's server log, kept beside the screenshots
            log = BASE / "home" / name / ".jupyterhub-singleuser.log"
            if log.is_file():
                shutil.copy(log, OUTPUT / f"{name}.log")
        remove_accounts(folders)


# ---- the hub ---------------------------------------------------------------------------------

def make_course() -> Path:
    """The instructor's course directory ``~/rlcourse`` (jupyterhub/instructor/): this
    repository's nbgrader config and the assignment's source, owned by the instructor."""
    home = Path(pwd.getpwnam(INSTRUCTOR).pw_dir)
    course = home / "rlcourse"
    (course / "solutions").mkdir(parents=True)
    shutil.copy(ROOT / "nbgrader_config.py", course)
    shutil.copytree(ROOT / "solutions" / ASSIGNMENT, course / "solutions" / ASSIGNMENT)
    run("chown", "-R", f"{INSTRUCTOR}:", str(course))
    return course


@pytest.fixture(scope="module")
def hub(accounts):
    """JupyterHub with the repository's config, on free ports of 127.0.0.1. The only additions
    (a config file of this test that loads the repository's): the ports, and each user's
    server writing its log to ``~/.jupyterhub-singleuser.log``."""
    exchange = BASE / "exchange"
    exchange.mkdir()
    exchange.chmod(0o777)  # nbgrader's exchange: everyone writes into it
    course = make_course()
    state = BASE / "hub"
    state.mkdir()
    port, hub_port, proxy_api_port = free_ports(3)
    (state / "test_config.py").write_text("\n".join([
        f"load_subconfig({str(HUB_CONFIG)!r})",
        f"c.JupyterHub.port = {port}",
        f"c.JupyterHub.hub_port = {hub_port}",
        f"c.ConfigurableHTTPProxy.api_url = 'http://127.0.0.1:{proxy_api_port}'",
        "c.Spawner.cmd = ['/bin/sh', '-c', "
        "'exec \"$0\" \"$@\" >>\"$HOME/.jupyterhub-singleuser.log\" 2>&1', *c.Spawner.cmd]"]))
    env = dict(os.environ, **GROUPS, RLCOURSE_EXCHANGE=str(exchange),
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    log = OUTPUT / "hub.log"
    with open(log, "w") as out:
        process = subprocess.Popen([sys.executable, "-m", "jupyterhub", "-f", "test_config.py"],
                                   cwd=state, env=env, stdout=out, stderr=subprocess.STDOUT)
    (state / "hub.pid").write_text(str(process.pid))  # for the next run, if this one is killed
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            assert process.poll() is None, f"JupyterHub exited:\n{tail(log)}"
            assert time.monotonic() < deadline, f"JupyterHub did not start:\n{tail(log)}"
            try:
                with urllib.request.urlopen(f"{url}/hub/api", timeout=5) as answer:
                    if answer.status == 200:
                        break
            except OSError:
                time.sleep(0.5)
        yield {"url": url, "passwords": accounts, "course": course, "exchange": exchange}
    finally:
        process.terminate()  # the hub stops the users' servers on its way out
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


# ---- what the students type ------------------------------------------------------------------

def solution_cells() -> dict[str, str]:
    """grade_id -> the code of each solution cell of the instructor's notebook, as a student
    who solved it would have written it (the solution markers dropped)."""
    nb = nbformat.read(ROOT / "solutions" / ASSIGNMENT / f"{ASSIGNMENT}.ipynb", as_version=4)
    cells = {}
    for cell in nb.cells:
        meta = cell.metadata.get("nbgrader", {})
        if cell.cell_type == "code" and meta.get("solution") and not meta.get("grade"):
            lines = [line for line in cell.source.splitlines()
                     if line.strip() not in ("### BEGIN SOLUTION", "### END SOLUTION")]
            cells[meta["grade_id"]] = "\n".join(lines)
    return cells


def typed(kind: str) -> dict[str, str]:
    """The solution cells a student of ``kind`` pastes in: none (blank), all right, or all
    right but the clipped surrogate's min taken as max."""
    if kind == "blank":
        return {}
    cells = solution_cells()
    if kind == "max instead of min":
        right = cells["ppo_clip_loss"]
        cells["ppo_clip_loss"] = right.replace("torch.min(", "torch.max(")
        assert cells["ppo_clip_loss"].count("torch.max(") == 1, right
    return cells


# ---- the browser -------------------------------------------------------------------------------

class Screens:
    """Numbered screenshots of every step, in ``OUTPUT``, and of every open page on failure."""

    def __init__(self):
        self.count, self.last, self.start, self.pages = 0, None, time.monotonic(), {}

    def take(self, page: Page, name: str) -> None:
        self.count += 1
        self.last = OUTPUT / f"{self.count:02d}-{name}.png"
        page.screenshot(path=self.last)
        print(f"{time.monotonic() - self.start:6.1f} s  {self.last.name}")

    def failed(self) -> None:
        for name, page in self.pages.items():
            try:
                page.screenshot(path=OUTPUT / f"failed-{name}.png")
            except Exception as error:  # a page that crashed or closed says so, in the log
                print(f"no screenshot of {name}'s page: {error}")
        print(f"last step's screenshot: {self.last}; every open page: {OUTPUT}/failed-*.png")


def log_in(browser, url: str, user: str, password: str) -> Page:
    """A browser of the user's own: the hub's login form, then their JupyterLab."""
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    # The students paste their code: the page may write the clipboard, Ctrl+V reads it.
    context.grant_permissions(["clipboard-read", "clipboard-write"], origin=url)
    page = context.new_page()
    page.set_default_timeout(60_000)
    page.goto(f"{url}/hub/login")
    page.fill("#username_input", user)
    page.fill("#password_input", password)
    page.click("#login_submit")
    page.wait_for_selector("#jp-main-dock-panel", timeout=STEP_MS)  # spawned, JupyterLab up
    page.locator(".jp-Launcher").wait_for()
    return page


def menu(page: Page, top: str, item: str) -> None:
    page.locator(".lm-MenuBar-itemLabel", has_text=top).click()
    page.locator(".lm-Menu-itemLabel").get_by_text(item, exact=True).click()


def nbgrader_menu(page: Page) -> list[str]:
    """Open JupyterLab's Nbgrader menu; the items it shows (a hidden item has no text)."""
    page.locator(".lm-MenuBar-itemLabel", has_text="Nbgrader").click()
    items = page.locator(".lm-Menu-content .lm-Menu-itemLabel")
    items.first.wait_for()
    return [text for text in items.all_inner_texts() if text.strip()]


def code_cell(page: Page, line: str):
    """The open notebook's code cell with a line of code that contains ``line``."""
    return page.locator(".jp-NotebookPanel:visible .jp-CodeCell").filter(
        has=page.locator(".cm-line").filter(has_text=line))


def paste_into(page: Page, grade_id: str, code: str) -> None:
    """What a student does with code they wrote elsewhere: click into the cell, select all,
    paste (Ctrl+V from the clipboard; CodeMirror takes pasted text as it is)."""
    editor = graded_cell(page, grade_id).locator(".cm-content")
    page.evaluate("text => navigator.clipboard.writeText(text)", code)
    editor.click()
    page.keyboard.press("Control+A")
    page.keyboard.press("Control+V")


def graded_cell(page: Page, grade_id: str):
    """A solution or test cell of the open notebook, found by the first of its lines of code
    that no other code cell contains (two training checks of ``ppo`` open alike)."""
    nb = nbformat.read(ROOT / "solutions" / ASSIGNMENT / f"{ASSIGNMENT}.ipynb", as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    cell = next(c for c in code if c.metadata.get("nbgrader", {}).get("grade_id") == grade_id)
    others = [c.source for c in code if c is not cell]
    line = next(line.strip() for line in cell.source.splitlines()
                if line.strip() and not any(line.strip() in source for source in others))
    return code_cell(page, line)


def kernel_idle(page: Page) -> None:
    """Wait for the status bar to say that the open notebook's kernel is connected and idle.
    (The toolbar's indicator says idle before the kernel is even there; and Run All, clicked
    while the session is still starting, runs nothing.)"""
    page.locator(".jp-StatusBar-TextItem", has_text=re.compile(r"\(ipykernel\) \| Idle$")
                 ).wait_for(timeout=STEP_MS)


def show(element) -> None:
    """Scroll ``element`` to the middle of the screen and let the page paint it (JupyterLab
    skips painting what is off screen), for the screenshot."""
    element.evaluate("e => e.scrollIntoView({block: 'center'})")
    element.page.evaluate("() => new Promise(r => requestAnimationFrame(() => "
                          "requestAnimationFrame(r)))")


def student_works(page: Page, kind: str, screens: Screens, name: str) -> list[str]:
    """Fetch, open, fill in, run, save, validate and submit; what Validate said."""
    # A student's server has the Assignment List and Validate, not the instructor's extensions.
    assert page.request.get(page.url.split("/lab")[0] + "/formgrader").status == 404
    assert nbgrader_menu(page) == ["Assignment List"], name
    page.locator(".lm-Menu-itemLabel").get_by_text("Assignment List", exact=True).click()
    page.locator("#released_assignments_list").get_by_role("button", name="Fetch").click()
    fetched = page.locator("#fetched_assignments_list .list_item", has_text=ASSIGNMENT).first
    fetched.wait_for()
    screens.take(page, f"{name}-fetched")
    fetched.locator("a.assignment-notebooks-link").click()
    page.locator(f"#nbgrader-rlcourse-{ASSIGNMENT} .item_name a").click()
    # Opened: its cells are in (JupyterLab shows an empty cell first) and its kernel is up.
    graded_cell(page, "probability_ratio").wait_for()
    kernel_idle(page)

    for grade_id, code in typed(kind).items():
        paste_into(page, grade_id, code)
    screens.take(page, f"{name}-typed")

    menu(page, "Run", "Run All Cells")
    cell_id, message = AFTER_RUN_ALL[kind]
    output = graded_cell(page, cell_id).locator(".jp-OutputArea")
    output.get_by_text(message).first.wait_for(timeout=STEP_MS)
    kernel_idle(page)
    show(output)
    screens.take(page, f"{name}-ran")

    page.keyboard.press("Control+S")
    page.locator(".lm-DockPanel-tabBar .jp-mod-current.jp-mod-dirty").wait_for(state="detached")
    page.locator(".jp-NotebookPanel:visible .validate-button").click()
    dialog = page.locator(".jp-Dialog")
    dialog.wait_for(timeout=STEP_MS)
    # Validate's answer: "Success! ...", or "The following cell failed:", its code, its error,
    # for each failing cell. Kept: the success line, or the errors.
    verdict = dialog.evaluate("""d => [...d.querySelectorAll('p')].map(p =>
        p.innerText.includes('cell failed')
            ? p.parentElement.nextElementSibling.nextElementSibling.innerText : p.innerText)""")
    if dialog.locator("pre").count() > 1:
        show(dialog.locator("pre").nth(1))  # the first error
    screens.take(page, f"{name}-validated")
    dialog.locator(".jp-Dialog-button.jp-mod-accept").click()
    dialog.wait_for(state="detached")

    page.locator(".lm-DockPanel-tabBar .lm-TabBar-tab", has_text="Assignments").click()
    fetched.get_by_role("button", name="Submit").click()
    page.locator("#submitted_assignments_list .list_item", has_text=ASSIGNMENT).first.wait_for(
        timeout=STEP_MS)
    screens.take(page, f"{name}-submitted")
    return verdict


def read_feedback(page: Page, screens: Screens, name: str) -> tuple[float, float]:
    """Fetch the feedback from the Assignments list, open it, read the score at its top."""
    page.locator("#refresh_assignments_list").click()
    submitted = page.locator("#submitted_assignments_list .list_item", has_text=ASSIGNMENT).first
    submitted.get_by_role("button", name="Fetch Feedback").click(timeout=STEP_MS)
    submitted.get_by_text("(view feedback)").click(timeout=STEP_MS)
    page.locator(".jp-DirListing-item", has_text=f"{ASSIGNMENT}.html").dblclick()
    heading = page.frame_locator(".jp-HTMLViewer iframe").locator("h4").first
    text = heading.inner_text()
    screens.take(page, f"{name}-feedback")
    found = SCORE.search(text)
    assert found, f"{name}'s feedback shows no score: {text!r}"
    return float(found[1]), float(found[2])


def formgrader_says(page: Page, screens: Screens, name: str) -> str:
    """Formgrader answers an action with a dialog: wait for it, keep it, close it."""
    modal = page.locator("#success-modal, #error-modal")
    modal.wait_for(timeout=STEP_MS)
    text = modal.inner_text()
    screens.take(page, name)
    assert modal.get_attribute("id") == "success-modal", f"Formgrader: {text}"
    modal.locator(".modal-footer button").click()
    modal.wait_for(state="detached")
    return text


def assignment_action(page: Page, icon: str, screens: Screens, name: str) -> str:
    """Click one of the assignment's buttons on Manage Assignments (a glyph of its row)."""
    row = page.locator("#main-table tr", has=page.locator("td a", has_text=ASSIGNMENT))
    row.locator(f".glyphicon-{icon}").click()
    return formgrader_says(page, screens, name)


# ---- the class -------------------------------------------------------------------------------

def test_a_class_on_jupyterhub(hub):
    url, passwords, course = hub["url"], hub["passwords"], hub["course"]
    screens = Screens()
    with sync_playwright() as p, ThreadPoolExecutor(len(STUDENTS)) as checks:
        try:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
            lab = screens.pages["instructor-lab"] = log_in(
                browser, url, INSTRUCTOR, passwords[INSTRUCTOR])
            instructor_menu = nbgrader_menu(lab)
            assert {"Assignment List", "Course List", "Formgrader"} <= set(instructor_menu), (
                instructor_menu)
            screens.take(lab, "instructor-lab")
            lab.keyboard.press("Escape")
            # Formgrader in a tab of its own: JupyterHub (>= 4.1) forbids framing a user's
            # server, so the Formgrader panel inside JupyterLab stays blank (nbgrader's docs).
            grader = screens.pages["instructor-formgrader"] = lab.context.new_page()
            grader.set_default_timeout(60_000)
            grader.goto(f"{url}/user/{INSTRUCTOR}/formgrader")
            assignment_action(grader, "education", screens, "instructor-generated")
            assignment_action(grader, "cloud-upload", screens, "instructor-released")

            students, verdicts, handed_in, checked = {}, {}, {}, {}
            for name, kind in STUDENTS.items():
                students[name] = screens.pages[name] = log_in(browser, url, name,
                                                              passwords[name])
                verdicts[name] = student_works(students[name], kind, screens, name)
                # The self-check of the notebook in the exchange, while the class goes on.
                handed_in[name] = inbound(hub["exchange"], name)
                checked[name] = checks.submit(self_check, handed_in[name])

            grader.reload()
            assignment_action(grader, "cloud-download", screens, "instructor-collected")
            grader.goto(f"{url}/user/{INSTRUCTOR}/formgrader/manage_submissions/{ASSIGNMENT}")
            shown = {}
            for name in STUDENTS:
                row = grader.locator("#main-table tr", has=grader.locator(
                    ".student-id", has_text=name))
                row.locator(".autograde a").click()
                formgrader_says(grader, screens, f"instructor-autograded-{name}")
                row.locator(".status", has_text="graded").wait_for()  # the row shows the score
                found = SCORE.search("Score: " + row.locator(".score").inner_text())
                shown[name] = (float(found[1]), float(found[2]))
            screens.take(grader, "instructor-scores")
            grader.goto(f"{url}/user/{INSTRUCTOR}/formgrader/manage_assignments")
            assignment_action(grader, "comment", screens, "instructor-feedback-generated")
            assignment_action(grader, "envelope", screens, "instructor-feedback-released")

            feedback = {n: read_feedback(page, screens, n) for n, page in students.items()}
            expected = {n: future.result() for n, future in checked.items()}
        except BaseException:
            screens.failed()
            print(f"--- {OUTPUT / 'hub.log'} (end)\n{tail(OUTPUT / 'hub.log')}")
            for name in USERS:
                log = BASE / "home" / name / ".jupyterhub-singleuser.log"
                print(f"--- {name}'s server log (end; kept as {OUTPUT / name}.log)\n{tail(log)}")
            raise

    # Every score equals the self-check's of the notebook the student handed in, which is the
    # one Formgrader collected and graded.
    for name, path in handed_in.items():
        collected = course / "submitted" / name / ASSIGNMENT / f"{ASSIGNMENT}.ipynb"
        assert collected.read_bytes() == path.read_bytes(), name
    assert shown == expected, f"Formgrader {shown}, rlcourse check {expected}"
    assert feedback == expected, f"feedback {feedback}, rlcourse check {expected}"
    full = expected["rlchub-right"][1]
    assert expected["rlchub-right"] == (full, full)
    assert 0 < expected["rlchub-wrong"][0] < full
    assert expected["rlchub-blank"] == (0, full)
    # What the students handed in is what they pasted, character for character.
    for name, kind in STUDENTS.items():
        nb = nbformat.read(handed_in[name], as_version=4)
        cells = {c.metadata["nbgrader"]["grade_id"]: c.source for c in nb.cells
                 if c.metadata.get("nbgrader", {}).get("solution")}
        for grade_id, code in typed(kind).items():
            assert cells[grade_id] == code, (name, grade_id)
    # Validate told each of them the same before they submitted: all passed, or this failure.
    for name, kind in STUDENTS.items():
        said = ("Success! Your notebook passes all the tests." if kind == "right"
                else AFTER_RUN_ALL[kind][1])
        assert any(said in line for line in verdicts[name]), (
            f"{name} pressed Validate and read: {verdicts[name]}")


def inbound(exchange: Path, name: str) -> Path:
    """The notebook a student submitted, in the exchange's inbound folder."""
    found = list((exchange / "rlcourse" / "inbound").glob(
        f"{name}+{ASSIGNMENT}+*/{ASSIGNMENT}.ipynb"))
    assert len(found) == 1, f"{name}'s submissions in the exchange: {found}"
    return found[0]


def self_check(notebook: Path) -> tuple[float, float]:
    """What ``rlcourse check NOTEBOOK`` says: (score, max score). It runs with one BLAS thread,
    as every server of the hub does (jupyterhub_config.py)."""
    done = subprocess.run([str(Path(sys.executable).with_name("rlcourse")), "check",
                           str(notebook)], capture_output=True, text=True, timeout=900,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    total = re.search(r"^total\s+([\d.]+) / ([\d.]+)", done.stdout, re.MULTILINE)
    assert done.returncode in (0, 1) and total, f"rlcourse check {notebook}:\n{done.stderr}"
    return float(total[1]), float(total[2])


def test_helm_values_mount_the_class_config():
    """``jupyterhub/zero-to-jupyterhub.yaml`` (Kubernetes; not run here) mounts every file of
    ``class/`` and ``instructor/`` under ``/etc/rlcourse``, each under the key that README's
    ``--set-file`` loop gives it, and grades with one thread, as the hub here does."""
    folder = HUB_CONFIG.parent
    values = yaml.safe_load((folder / "zero-to-jupyterhub.yaml").read_text())
    files = [str(p.relative_to(folder)) for role in ("class", "instructor")
             for p in sorted((folder / role).rglob("*")) if p.is_file()]
    mounted = {key: f["mountPath"] for key, f in values["singleuser"]["extraFiles"].items()}
    assert mounted == {re.sub(r"[/._]", "-", f): f"/etc/rlcourse/{f}" for f in files}
    assert values["singleuser"]["extraEnv"]["OMP_NUM_THREADS"] == "1"


def test_helm_values_let_the_instructors_pods_run_bubblewrap_and_only_theirs():
    """The chart's hub config (Python, run by the hub) gives an instructor's pod what
    bubblewrap needs — a user namespace of its own, /proc unmasked, unshare allowed — and no
    capability; a student's pod stays as the chart makes it."""
    from types import SimpleNamespace

    values = yaml.safe_load((HUB_CONFIG.parent / "zero-to-jupyterhub.yaml").read_text())
    c = SimpleNamespace(KubeSpawner=SimpleNamespace(environment={}, pre_spawn_hook=None))
    exec(values["hub"]["extraConfig"]["rlcourse-grading-sandbox"], {"c": c})  # noqa: S102

    def spawner(group: str) -> SimpleNamespace:
        user = SimpleNamespace(groups=[SimpleNamespace(name=group)])
        return SimpleNamespace(user=user, extra_pod_config={}, extra_container_config={})

    instructor, student = spawner("instructors"), spawner("students")
    c.KubeSpawner.pre_spawn_hook(instructor)
    c.KubeSpawner.pre_spawn_hook(student)
    context = instructor.extra_container_config["securityContext"]
    assert instructor.extra_pod_config == {"hostUsers": False}
    assert context["procMount"] == "Unmasked" and context["capabilities"] == {"drop": ["ALL"]}
    assert context["allowPrivilegeEscalation"] is False
    assert (student.extra_pod_config, student.extra_container_config) == ({}, {})
