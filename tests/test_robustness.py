"""The robustness sweep's machinery (benchmarks/robustness.py) on small inputs, and the committed
appendix against the committed results. The sweep itself is not run here: it takes hours."""

import json

import pytest

from benchmarks import robustness as rb


def test_soft_asserts_record_each_claim_and_go_on():
    labels: dict[str, str] = {}
    source = "x = 1\nassert x == 1\nassert x == 2\nassert 1 / 0\ny = x + 1\nassert y == 2\n"
    run = rb.execute([("t cell 0", source)], labels)
    outcomes = {labels[k]: o for k, o in run["outcomes"].items()}
    assert [o["passed"] for o in outcomes.values()] == [True, False, False, True]
    assert outcomes["1 / 0"]["error"].startswith("ZeroDivisionError")
    assert run["errors"] == {}  # a failing claim stops nothing


def test_a_cell_that_raises_marks_its_later_claims_not_reached():
    labels: dict[str, str] = {}
    run = rb.execute([("t cell 0", "raise RuntimeError('boom')\nassert True\n")], labels)
    assert run["errors"]["t cell 0"] == "RuntimeError: boom"
    assert [o["error"] for o in run["outcomes"].values()] == ["not reached"]


def test_seed_line_is_set_and_its_absence_is_an_error():
    assert rb.with_seed("SEED = 0  # try another\nx = SEED\n", 3000, "cell") \
        == "SEED = 3000  # try another\nx = SEED\n"
    with pytest.raises(ValueError, match="has no line `SEED = 0`"):
        rb.with_seed("seed = 0\n", 1, "chapter 9's first code cell")


def test_a_claim_is_filed_under_the_last_heading_before_it(tmp_path):
    chapter = tmp_path / "09_demo.md"
    chapter.write_text("# Demo\n\n```{code-cell} ipython3\nSEED = 0\n```\n\n"
                       "## First\n\ntext\n\n### Second\n\nmore text\n\n"
                       "```{code-cell} ipython3\nassert SEED >= 0\n```\n", encoding="utf-8")
    cells = rb.chapter_cells(chapter, 0)
    assert [prefix.split(" cell ")[0] for prefix, _ in cells] == ["09_demo intro",
                                                                  "09_demo Second"]


def test_each_pass_count_shows_the_failure_rate_it_still_allows():
    assert rb.rate_and_bound({"passed": 10, "runs": 10}) == "10/10 (≤ 26 %)"
    assert rb.rate_and_bound({"passed": 1, "runs": 1}) == "1/1 (≤ 95 %)"
    assert rb.rate_and_bound({"passed": 19, "runs": 20}) == "19/20 (≤ 22 %)"
    assert rb.rate_and_bound(None) == "–"


@pytest.mark.parametrize("chapter", sorted(p.stem for p in rb.BOOK.glob("0*.md")))
def test_every_chapter_can_be_swept(chapter):
    cells = rb.chapter_cells(rb.BOOK / f"{chapter}.md", 7000)
    assert cells[0][1].startswith("SEED = 7000") or "\nSEED = 7000" in cells[0][1]
    assert all("SEED = 0" not in source for _, source in cells)


def test_plan_runs_other_settings_at_fewer_seeds():
    jobs = rb.plan(["01_q_learning"], ["ppo"], False, seeds=10, check_seeds=20, other_seeds=2,
                   settings=["1 thread", "no SIMD"])
    count = {(kind, setting): sum(j[0] == kind and j[3] == setting for j in jobs)
             for kind in ("chapter", "check") for setting in ("1 thread", "no SIMD")}
    assert count == {("chapter", "1 thread"): 10, ("chapter", "no SIMD"): 2,
                     ("check", "1 thread"): 20, ("check", "no SIMD"): 2}
    assert len({j[2] for j in jobs}) == 20 and all(j[2] % rb.SEED_STRIDE == 0 for j in jobs)


def _results(kind, key, seeds, command):
    row = {"kind": kind, "key": key, "label": key, "settings": {
        "1 thread": {"passed": 1, "runs": 1, "failing_seeds": [], "first_means": [],
                     "retried": 0}}}
    return {"kind": "robustness", "machine": {"command": command}, "settings": {"1 thread": {}},
            "seeds": seeds, "wall_s": 60.0, "rows": [row], "crashed": [], "seconds": {}}


def test_merge_keeps_each_runs_rows_and_seed_counts():
    chapters = _results("chapter", "01 Q1 cell 2:5", {"book": 10, "checks": 20, "other": 2}, "a")
    checks = _results("check", "ppo:check", {"book": 10, "checks": 30, "other": 1}, "b")
    merged = rb.merge(chapters, checks)
    assert [r["kind"] for r in merged["rows"]] == ["chapter", "check"]
    assert merged["seeds"] == {"book": 10, "checks": 30, "other": 2}
    assert merged["wall_s"] == 120.0 and merged["machine"]["command"] == "a` and `b"
    again = rb.merge(merged, _results("check", "ppo:check", {"checks": 5}, "c"))
    assert len(again["rows"]) == 2 and again["seeds"]["checks"] == 5  # the later run wins
    # A chapter measured again replaces all its old rows: a claim whose line moved is gone.
    moved = rb.merge(merged, _results("chapter", "01 Q1 cell 2:9", {"book": 3}, "d"))
    assert [r["key"] for r in moved["rows"]] == ["01 Q1 cell 2:9", "ppo:check"]


def test_committed_appendix_is_generated_from_the_committed_results():
    saved = rb.ROOT / "benchmarks" / "results" / "robustness.json"
    results = json.loads(saved.read_text(encoding="utf-8"))
    page = rb.APPENDIX.read_text(encoding="utf-8")
    assert page == rb.robustness_markdown(results), (
        f"{rb.APPENDIX.name} differs from what {saved.name} gives: regenerate it with "
        "python -m benchmarks.robustness (do not edit it by hand)")
    unpassed = [r["label"] for r in results["rows"]
                if any(c["passed"] < c["runs"] for c in r["settings"].values())]
    assert not unpassed, f"the latest sweep has claims that did not hold on every run: {unpassed}"
    assert not results["crashed"]


def test_every_chapter_and_every_training_check_has_been_swept():
    # A chapter or a training check added without a sweep would be missing from the appendix,
    # and nothing else would say so.
    import nbformat

    results = json.loads((rb.ROOT / "benchmarks" / "results" / "robustness.json").read_text(
        encoding="utf-8"))
    main_runs = {r["key"]: r["settings"].get(rb.MAIN_SETTING, {}).get("runs", 0)
                 for r in results["rows"]}
    swept_chapters = {r["key"].split(" ")[0] for r in results["rows"] if r["kind"] == "chapter"}
    chapters = {p.stem for p in rb.BOOK.glob("0*.md")}
    assert chapters <= swept_chapters, f"never swept: {sorted(chapters - swept_chapters)}"
    checks = [f"{path.stem} {cell.metadata['nbgrader']['grade_id']}:check"
              for path in sorted(rb.SOLUTIONS.glob("*/*.ipynb"))
              for cell in nbformat.read(path, as_version=4).cells if rb.is_training_check(cell)]
    assert checks, "no training check found in solutions/"
    unswept = [c for c in checks if main_runs.get(c, 0) < results["seeds"]["checks"]]
    assert not unswept, f"training checks without a full sweep in robustness.json: {unswept}"
