"""``rlcourse grade ASSIGNMENT``: a class autograded, and its feedback generated, split by student.

nbgrader grades one notebook after another. The class is split instead: the students with a
submission in ``submitted/`` are sorted and dealt round-robin into ``parts`` partitions, and each
partition is graded by its own ``nbgrader autograde`` followed by ``generate_feedback``, each told
to skip every student of the other partitions (``--CourseDirectory.student_id_exclude``). Each
run is nbgrader's own, with the course's config, so each submission is confined exactly as in a
sequential run (rlcourse.grader.kernel) and gets the same grade and the same feedback.

Two ways to run the partitions:

- ``--workers N`` on one machine: N partitions graded side by side, one process each (on this
  machine's cores; the SQLite gradebook takes a few concurrent writers, PostgreSQL any number);
- ``--partition K/N`` grades partition K of N alone: what each pod of a Kubernetes indexed Job
  runs (jupyterhub/grading-job.yaml), every pod against one PostgreSQL gradebook.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path


def submitted_students(course: Path, assignment: str) -> list[str]:
    """The students with a submission of ``assignment`` collected into ``course``, sorted."""
    return sorted(p.parent.name for p in (course / "submitted").glob(f"*/{assignment}")
                  if p.is_dir())


def partition(students: Sequence[str], parts: int) -> list[list[str]]:
    """``students`` (sorted) dealt round-robin into ``parts`` lists: sizes differ by one at most,
    and a student's partition depends only on the roster."""
    if parts < 1:
        raise ValueError(f"the class must be split into at least one partition, not {parts}")
    ordered = sorted(students)
    return [ordered[k::parts] for k in range(parts)]


def parse_partition(text: str) -> tuple[int, int]:
    """``"K/N"`` (partition K of N, counted from 0, as a Kubernetes completion index) -> (K, N)."""
    try:
        index, parts = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"a partition is written K/N, e.g. 0/4, not {text!r}") from None
    if not 0 <= index < parts:
        raise ValueError(f"partition {index} of {parts} does not exist: K/N needs 0 <= K < N")
    return index, parts


def commands(assignment: str, others: Sequence[str], extra: Sequence[str] = ()) -> list[list[str]]:
    """The nbgrader commands that grade one partition: every student but ``others``."""
    exclude = [f"--CourseDirectory.student_id_exclude={','.join(others)}"] if others else []
    return [[sys.executable, "-m", "nbgrader", step, assignment, *exclude, *extra]
            for step in ("autograde", "generate_feedback")]


@dataclass
class PartitionRun:
    students: list[str]
    returncode: int  # of the step that failed, else 0
    seconds: float
    log: str  # nbgrader's log (stderr) of the steps that ran


def grade_partition(course: Path, assignment: str, students: list[str], others: list[str],
                    extra: Sequence[str] = (), timeout: float = 24 * 3600) -> PartitionRun:
    """Autograde ``students`` (every student but ``others``), then generate their feedback."""
    # nbgrader runs `alembic` from PATH: the one installed beside this Python.
    env = dict(os.environ, PATH=os.pathsep.join([str(Path(sys.executable).parent),
                                                 os.environ.get("PATH", "")]))
    start, log = time.monotonic(), ""
    for step in commands(assignment, others, extra):
        try:
            done = subprocess.run(step, cwd=course, env=env, capture_output=True, text=True,
                                  timeout=timeout)
        except subprocess.TimeoutExpired:
            return PartitionRun(students, 1, time.monotonic() - start,
                                log + f"nbgrader {step[3]} did not finish within {timeout:g} s")
        log += done.stderr
        if done.returncode != 0:
            break
    return PartitionRun(students, done.returncode, time.monotonic() - start, log)


def grade(course: Path, assignment: str, parts: int, only: int | None = None,
          extra: Sequence[str] = (), timeout: float = 24 * 3600) -> list[PartitionRun]:
    """Grade the class of ``course`` in ``parts`` partitions: all of them side by side (a thread
    waits on each partition's nbgrader), or only partition ``only``. One run per partition
    graded; an empty partition (more partitions than students) is skipped."""
    roster = submitted_students(course, assignment)
    if not roster:
        raise ValueError(f"no submission of {assignment!r} in {course / 'submitted'}: "
                         "collect them first (nbgrader collect)")
    split = partition(roster, parts)
    chosen = [k for k in (range(parts) if only is None else [only]) if split[k]]

    def run(k: int) -> PartitionRun:
        others = [s for j, part in enumerate(split) if j != k for s in part]
        return grade_partition(course, assignment, split[k], others, extra, timeout)

    with ThreadPoolExecutor(max_workers=max(1, len(chosen))) as pool:
        return list(pool.map(run, chosen))
