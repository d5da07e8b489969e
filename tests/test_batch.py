"""``rlcourse grade``: how a class is split by student (rlcourse.grader.batch). The split graded
for real, against the sequential run, is in tests/test_gradebook_postgres.py."""

from __future__ import annotations

import random

import pytest

from rlcourse.grader import batch, cli


@pytest.mark.parametrize("parts", [1, 2, 3, 7, 40])
def test_every_student_is_in_exactly_one_partition_of_nearly_equal_size(parts):
    students = [f"s{k:03d}" for k in range(34)]
    split = batch.partition(students, parts)
    assert len(split) == parts
    assert sorted(s for part in split for s in part) == students
    sizes = [len(part) for part in split]
    assert max(sizes) - min(sizes) <= 1


def test_a_students_partition_depends_on_the_roster_not_on_its_order():
    students = [f"s{k:03d}" for k in range(20)]
    shuffled = random.Random(0).sample(students, len(students))
    assert batch.partition(shuffled, 3) == batch.partition(students, 3)


def test_no_partition_at_all_is_refused():
    with pytest.raises(ValueError, match="at least one partition"):
        batch.partition(["ana"], 0)


@pytest.mark.parametrize("text, message", [("3/3", "does not exist"), ("-1/2", "does not exist"),
                                           ("1", "written K/N"), ("a/b", "written K/N")])
def test_a_wrong_partition_is_named(text, message):
    with pytest.raises(ValueError, match=message):
        batch.parse_partition(text)


def test_the_partition_of_a_kubernetes_pod():
    assert batch.parse_partition("7/8") == (7, 8)


def test_the_other_partitions_are_excluded_and_options_reach_nbgrader():
    autograde, feedback = batch.commands("ppo", ["ben", "dev"], ["--force"])
    assert autograde[-4:] == ["autograde", "ppo", "--CourseDirectory.student_id_exclude=ben,dev",
                              "--force"]
    assert feedback[-4:-2] == ["generate_feedback", "ppo"]
    assert feedback[-2:] == autograde[-2:]
    (alone, _) = batch.commands("ppo", [])
    assert not any("student_id_exclude" in word for word in alone)


def test_a_course_without_submissions_is_told_to_collect_first(tmp_path, capsys):
    (tmp_path / "submitted").mkdir()
    assert cli.main(["grade", "ppo", "--course", str(tmp_path), "--workers", "2"]) == 2
    err = capsys.readouterr().err
    assert "no submission of 'ppo'" in err and "nbgrader collect" in err


def test_options_after_the_separator_go_to_nbgrader_only_for_grade():
    args = cli.parse_args(["grade", "ppo", "--workers", "3", "--", "--force"])
    assert (args.workers, args.nbgrader_options) == (3, ["--force"])
    with pytest.raises(SystemExit):
        cli.parse_args(["check", "a.ipynb", "--", "--force"])
