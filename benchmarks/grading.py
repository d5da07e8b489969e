"""Grading throughput: a class graded by ``rlcourse grade`` with 1 worker and with 2.

    python -m benchmarks.grading                       # every assignment, 6 students each
    python -m benchmarks.grading --students 4 --assignments sac,ppo

For each assignment, a temporary nbgrader course: the source released (``generate_assignment``),
the solution handed in by every student; then, for each number of workers, a fresh copy of that
course graded by ``rlcourse.grader.batch.grade`` (``autograde`` and ``generate_feedback`` of
every partition, processes and kernels started included), timed as a whole. Throughput is
notebooks graded per minute of wall time. Each number of workers is timed ``--repeats`` times,
in turn with the other (1, 2, then 2, 1, …): this machine's speed drifts by a third within
minutes, and a drift between two single runs would pass for a speed-up or hide one. Every
student must get every autograded point, or the run counts as failed. Results:
benchmarks/results/grading.json and the speed appendix.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks import report
from benchmarks.course import chosen_assignments, quiet_env

ROOT = report.ROOT
WORKERS = (1, 2)


def base_course(assignment: str, workdir: Path, students: int) -> Path:
    """A course with ``assignment`` released and its solution handed in by every student."""
    course = workdir / f"{assignment}-base"
    shutil.copytree(ROOT / "solutions" / assignment, course / "solutions" / assignment)
    shutil.copy(ROOT / "nbgrader_config.py", course)
    subprocess.run([sys.executable, "-m", "nbgrader", "generate_assignment", assignment,
                    "--force"], cwd=course, env=quiet_env(), check=True, capture_output=True)
    for k in range(students):
        folder = course / "submitted" / f"student{k:02d}" / assignment
        folder.mkdir(parents=True)
        shutil.copy(ROOT / "solutions" / assignment / f"{assignment}.ipynb", folder)
    return course


def measure(assignment: str, base: Path, workers: int, timeout: float) -> dict[str, Any]:
    """One timed ``rlcourse grade --workers N`` of a fresh copy of the course."""
    from nbgrader.api import Gradebook

    from rlcourse.grader import batch

    course = base.with_name(f"{assignment}-{workers}")
    shutil.copytree(base, course)
    start = time.perf_counter()
    runs = batch.grade(course, assignment, workers, timeout=timeout)
    seconds = time.perf_counter() - start
    students = sum(len(run.students) for run in runs)
    row = {"assignment": assignment, "workers": workers, "students": students,
           "seconds": seconds, "per_minute": students / seconds * 60, "ok": True}
    failed = [run.log[-3000:] for run in runs if run.returncode != 0]
    if failed:
        return dict(row, ok=False, error="rlcourse grade failed:\n" + failed[0])
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gb:
        short = [s.student.id for s in gb.find_assignment(assignment).submissions
                 if s.score < sum(g.max_score for nb in s.notebooks for g in nb.grades
                                  if not g.needs_manual_grade)]
    if short:
        row.update(ok=False, error=f"the solution lost points for {', '.join(short)}")
    shutil.rmtree(course, ignore_errors=True)
    return row


def in_turn(workers: tuple[int, ...], repeats: int) -> list[tuple[int, int]]:
    """(repeat, workers) in the order they are timed: every number of workers once per repeat,
    the order reversed every other repeat, so that a steady drift of the machine falls on each
    number of workers alike."""
    return [(k, w) for k in range(repeats) for w in (workers if k % 2 == 0 else workers[::-1])]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.grading",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--students", type=int, default=6, help="students per class (default 6)")
    parser.add_argument("--assignments", help="comma-separated (default: every one in solutions/)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed runs of each number of workers, in turn (default 3)")
    parser.add_argument("--timeout", type=float, default=3600, help="seconds per grading run")
    parser.add_argument("--results", type=Path,
                        help="folder for grading.json (default benchmarks/results; for a "
                             "partial run, a temporary folder)")
    parser.add_argument("--appendix", type=Path, help="the page to regenerate (default "
                        "book/appendix_speed.md; for a partial run, one in the results folder)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    assignments = chosen_assignments(parser, args.assignments)
    full = not args.assignments
    if args.results is None:
        args.results = report.RESULTS if full else Path(tempfile.gettempdir()) / "rlcourse-bench"
    if args.appendix is None:
        args.appendix = report.APPENDIX if full else args.results / "appendix_speed.md"

    meta = report.machine(" ".join(["python -m benchmarks.grading", *sys.argv[1:]]))
    print(report.describe_run(meta), flush=True)
    results: dict[str, Any] = {"kind": "grading", "machine": meta, "rows": [], "errors": []}
    workdir = Path(tempfile.mkdtemp(prefix="rlcourse-bench-grading-"))
    try:
        for a in assignments:
            base = base_course(a, workdir, args.students)
            for repeat, workers in in_turn(WORKERS, args.repeats):
                row = dict(measure(a, base, workers, args.timeout), repeat=repeat)
                results["rows"].append(row)
                if not row["ok"]:
                    results["errors"].append(f"{a}, {workers} workers, run {repeat + 1}: "
                                             f"{row['error']}")
                print(f"{a}: {row['students']} notebooks, {workers} worker(s), run {repeat + 1}: "
                      f"{row['seconds']:.0f} s, {row['per_minute']:.1f} per minute"
                      + ("" if row["ok"] else " (FAILED)"), flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    return report.finish(results, report.grading_markdown(results), args.results, args.appendix)


if __name__ == "__main__":
    sys.exit(main())
