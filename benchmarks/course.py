"""The course's own figures: the book's cold build and warm rebuild, each chapter's cold
execution time, and autograding each assignment (optionally also ``.ci/run`` on a fresh clone).

    python -m benchmarks.course                 # book and grading (make bench-course)
    python -m benchmarks.course --skip-book     # grading only
    python -m benchmarks.course --ci            # also .ci/run on a clone of the committed HEAD

Nothing in the checkout is touched: the book is built in a temporary copy of ``book/`` (the rest
of the repository linked beside it, so relative links still resolve) with no cache, once cold and
once more with nothing changed (warm), by ``book/build.py`` as ``make book`` runs it. A chapter's
cold execution time is measured twice: as jupyter-cache recorded it during the cold build, which
executes one chapter per core at a time (on two cores each chapter shares the machine with
another, and a chapter with worker processes of its own competes with its neighbour), and alone,
as a learner runs it: one chapter after another, each in a fresh kernel with the machine to
itself (nbclient, kernel start included). The budgets apply to the latter. Each
assignment is autograded in a temporary nbgrader course: its source is released, the solution
notebook submitted, and ``nbgrader autograde`` timed as a whole (process and kernel start
included), as an instructor runs it.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks import report

ROOT = report.ROOT
BIN = Path(sys.executable).parent
# The course's time budgets, in seconds.
TARGETS = {"cold_build_s": 8 * 60, "warm_build_s": 30, "autograde_s": 30, "ci_s": 25 * 60,
           # each chapter's cold execution alone (chapters 1 and 4: 60 s; the others 90 s)
           "chapter_s": {"01_q_learning": 60, "04_ppo": 60}, "other_chapter_s": 90}
# The same command as `make book`.
BOOK_BUILD = [sys.executable, "book/build.py"]
STUDENT = "solution"


def quiet_env() -> dict[str, str]:
    """As the Makefile sets it: no progress bars, one BLAS thread per process."""
    return dict(os.environ, RLCOURSE_PROGRESS="0", OMP_NUM_THREADS="1",
                PATH=os.pathsep.join([str(BIN), os.environ.get("PATH", "")]))


def timed(command: list[str], cwd: Path, timeout: float,
          env: dict[str, str] | None = None) -> tuple[float, bool, str]:
    """``(seconds, succeeded, the output's last lines)`` of one command."""
    start = time.perf_counter()
    try:
        done = subprocess.run(command, cwd=cwd, env=env or quiet_env(), capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return time.perf_counter() - start, False, f"did not finish within {timeout:g} s"
    seconds = time.perf_counter() - start
    tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-30:])
    return seconds, done.returncode == 0, tail


# ---- the book -----------------------------------------------------------------------------------


def book_copy(workdir: Path) -> Path:
    """A copy of the repository's ``book/`` without its build folder, the rest linked beside it."""
    tree = workdir / "repo"
    tree.mkdir()
    shutil.copytree(ROOT / "book", tree / "book", ignore=shutil.ignore_patterns("_build"))
    for entry in ROOT.iterdir():
        if entry.name not in {"book", ".git"}:
            (tree / entry.name).symlink_to(entry)
    return tree


def chapter_times(book: Path) -> list[dict[str, Any]]:
    """Each executed notebook's execution time, as jupyter-cache recorded it during the build."""
    caches = list((book / "_build").glob("**/.jupyter_cache"))
    if not caches:
        return []
    from jupyter_cache import get_cache

    times = []
    for cache_dir in caches:
        for record in get_cache(cache_dir).list_cache_records():
            seconds = (record.data or {}).get("execution_seconds")
            if seconds is not None:
                times.append({"notebook": Path(record.uri).stem, "seconds": float(seconds)})
    return sorted(times, key=lambda t: t["notebook"])


def chapter_alone_times(book: Path, timeout: float,
                        errors: list[str]) -> list[dict[str, Any]]:
    """Each chapter of ``book`` executed by itself, one after another, as a learner runs it: a
    fresh kernel per chapter (its start included), the chapter's folder as working directory."""
    import jupytext
    import nbclient

    times = []
    for page in sorted(book.glob("0*.md")):  # the chapters, as the robustness sweep takes them
        client = nbclient.NotebookClient(jupytext.read(page), timeout=timeout,
                                         resources={"metadata": {"path": str(book)}})
        start = time.perf_counter()
        try:
            client.execute(env=quiet_env())  # the kernel's environment, as the build's
        except Exception as error:  # noqa: BLE001 - reported, and the other chapters still run
            errors.append(f"chapter {page.stem} failed when executed alone: {error}")
            continue
        seconds = time.perf_counter() - start
        print(f"  chapter {page.stem}, alone: {seconds:.1f} s", flush=True)
        times.append({"notebook": page.stem, "seconds": seconds})
    return times


def measure_book(workdir: Path, timeout: float, errors: list[str]) -> dict[str, Any]:
    tree = book_copy(workdir)
    cold_s, cold_ok, cold_log = timed(BOOK_BUILD, tree, timeout)
    print(f"book, cold build: {cold_s:.1f} s" + ("" if cold_ok else " (FAILED)"), flush=True)
    if not cold_ok:
        errors.append(f"the cold build failed:\n{cold_log}")
    warm_s, warm_ok, warm_log = timed(BOOK_BUILD, tree, timeout)
    print(f"book, warm rebuild: {warm_s:.1f} s" + ("" if warm_ok else " (FAILED)"), flush=True)
    if not warm_ok:
        errors.append(f"the warm rebuild failed:\n{warm_log}")
    chapters = chapter_times(tree / "book")
    for ch in chapters:
        print(f"  chapter {ch['notebook']}, in the build: {ch['seconds']:.1f} s", flush=True)
    alone = chapter_alone_times(tree / "book", timeout, errors)
    return {"cold_s": cold_s, "cold_ok": cold_ok, "warm_s": warm_s, "warm_ok": warm_ok,
            "chapters": chapters, "chapters_alone": alone}


# ---- the grader ---------------------------------------------------------------------------------


def measure_autograde(assignment: str, workdir: Path, timeout: float) -> dict[str, Any]:
    """Release ``assignment`` in a new course, submit its solution, time ``nbgrader autograde``."""
    course = workdir / f"course-{assignment}"
    shutil.copytree(ROOT / "solutions" / assignment, course / "solutions" / assignment)
    shutil.copy(ROOT / "nbgrader_config.py", course)
    nbgrader = [sys.executable, "-m", "nbgrader"]
    _, ok, log = timed([*nbgrader, "generate_assignment", assignment, "--force"], course, timeout)
    if not ok:
        return {"assignment": assignment, "seconds": None, "ok": False,
                "error": f"generate_assignment failed:\n{log}"}
    submitted = course / "submitted" / STUDENT / assignment
    submitted.mkdir(parents=True)
    shutil.copy(ROOT / "solutions" / assignment / f"{assignment}.ipynb", submitted)
    seconds, ok, log = timed([*nbgrader, "autograde", assignment, "--student", STUDENT,
                              "--force"], course, timeout)
    result: dict[str, Any] = {"assignment": assignment, "seconds": seconds, "ok": ok}
    if not ok:
        result["error"] = f"autograde failed:\n{log}"
        return result
    from nbgrader.api import Gradebook

    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gradebook:
        submission = gradebook.find_submission(assignment, STUDENT)
        # Written answers wait for the instructor (0 points until graded by hand): the solution
        # must get every autograded point.
        grades = [g for nb in submission.notebooks for g in nb.grades]
        result["score"] = submission.score
        result["max_score"] = sum(g.max_score for g in grades if not g.needs_manual_grade)
        result["manual_points"] = sum(g.max_score for g in grades if g.needs_manual_grade)
    if result["score"] < result["max_score"]:
        result["ok"] = False
        result["error"] = (f"the solution scored {result['score']:g}/{result['max_score']:g} "
                           "(it should get every autograded point)")
    return result


def measure_ci(workdir: Path, timeout: float) -> dict[str, Any]:
    """``.ci/run`` (fresh venv, ``make test``) in a clone of the committed HEAD, as CI runs it."""
    clone = workdir / "ci"
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    seconds, ok, log = timed(["bash", ".ci/run"], clone, timeout, dict(env, CI="true"))
    return {"seconds": seconds, "ok": ok, **({} if ok else {"error": f".ci/run failed:\n{log}"})}


# ---- the command --------------------------------------------------------------------------------


def chosen_assignments(parser: argparse.ArgumentParser, option: str | None) -> list[str]:
    """The assignments named by ``--assignments`` (comma-separated), or every one with a
    ``solutions/<name>/<name>.ipynb``; an unknown name is a usage error."""
    available = sorted(p.parent.name for p in ROOT.glob("solutions/*/*.ipynb")
                       if p.stem == p.parent.name)
    assignments = option.split(",") if option else available
    missing = sorted(set(assignments) - set(available))
    if missing:
        parser.error(f"no solutions/<name>/<name>.ipynb for: {', '.join(missing)}")
    return assignments


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.course",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--skip-book", action="store_true", help="do not build the book")
    parser.add_argument("--skip-grading", action="store_true", help="do not autograde")
    parser.add_argument("--assignments", help="comma-separated (default: every one in solutions/)")
    parser.add_argument("--ci", action="store_true",
                        help="also time .ci/run on a fresh clone of the committed HEAD (slow)")
    parser.add_argument("--timeout", type=float, default=3600, help="seconds per command")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder")
    parser.add_argument("--results", type=Path,
                        help="folder for course.json (default benchmarks/results; for a "
                             "partial run, a temporary folder)")
    parser.add_argument("--appendix", type=Path,
                        help="the page to regenerate (default book/appendix_speed.md; for a "
                             "partial run, appendix_speed.md in the results folder)")
    args = parser.parse_args(argv)
    # A partial run must not replace the saved results or the book's page.
    full = not (args.skip_book or args.skip_grading or args.assignments)
    if args.results is None:
        args.results = report.RESULTS if full else Path(tempfile.gettempdir()) / "rlcourse-bench"
    if args.appendix is None:
        args.appendix = report.APPENDIX if full else args.results / "appendix_speed.md"
    assignments = chosen_assignments(parser, args.assignments)

    meta = report.machine(" ".join(["python -m benchmarks.course", *sys.argv[1:]]))
    print(report.describe_run(meta), flush=True)
    results: dict[str, Any] = {"kind": "course", "machine": meta, "targets": TARGETS,
                               "book": None, "autograde": [], "ci": None, "errors": []}
    workdir = Path(tempfile.mkdtemp(prefix="rlcourse-bench-course-"))
    try:
        if not args.skip_book:
            results["book"] = measure_book(workdir, args.timeout, results["errors"])
        if not args.skip_grading:
            if not assignments:
                results["errors"].append("no assignment in solutions/ to autograde")
            for a in assignments:
                got = measure_autograde(a, workdir, args.timeout)
                results["autograde"].append(got)
                if got.get("error"):
                    results["errors"].append(f"{a}: {got['error']}")
                seconds = "—" if got["seconds"] is None else f"{got['seconds']:.1f} s"
                print(f"autograde {a}: {seconds}" + ("" if got["ok"] else " (FAILED)"),
                      flush=True)
        if args.ci:
            results["ci"] = measure_ci(workdir, args.timeout)
            if results["ci"].get("error"):
                results["errors"].append(results["ci"]["error"])
            print(f".ci/run: {results['ci']['seconds']:.1f} s", flush=True)
    finally:
        if args.keep:
            print(f"kept {workdir}")
        else:
            shutil.rmtree(workdir, ignore_errors=True)

    return report.finish(results, report.course_markdown(results), args.results, args.appendix)


if __name__ == "__main__":
    sys.exit(main())
