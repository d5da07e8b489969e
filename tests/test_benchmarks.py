"""The benchmark harness's bookkeeping on synthetic runs: no training, no subprocess."""

from __future__ import annotations

import math
import re

import pytest

from benchmarks import agents, grading, report

INF = math.inf


def episodes(*returns: float, length: int = 100) -> list[tuple[int, float]]:
    """A training history: episode i ends at env step (i + 1) · length."""
    return [((i + 1) * length, r) for i, r in enumerate(returns)]


# ---- one run: its summary and its numbers ------------------------------------------------------


def summarized(run: dict, threshold: float = 475) -> dict:
    return report.summarize_run(run, threshold)[0]


def test_a_summary_keeps_the_numbers_and_drops_the_history():
    run = {"task": "ppo", "wall_s": 20.0, "budget": 10_000, "final_returns": [500.0],
           "history": episodes(*[500.0] * 20, length=250)}
    summary, history = report.summarize_run(run, 475)
    assert history == run["history"] and "history" not in summary
    assert summary == {"task": "ppo", "wall_s": 20.0, "budget": 10_000, "final_returns": [500.0],
                       "steps_to_threshold": 5000, "episodes": 20}
    failed = {"task": "ppo", "error": "crashed"}
    assert report.summarize_run(failed, 475) == (failed, None)


def test_run_numbers_scale_the_threshold_step_by_seconds_per_step():
    run = {"wall_s": 20.0, "budget": 10_000, "final_returns": [400.0, 500.0],
           "history": episodes(100, 500, 500, length=2_000)}
    got = report.run_numbers(summarized(run), 475)
    # the window of 20 is never full here
    assert got == {"wall_s": 20.0, "steps_per_s": 500.0, "final_return": 450.0,
                   "time_to_threshold_s": INF}
    run["history"] = episodes(*[500.0] * 20, length=250)  # reached at step 5000 = half the budget
    assert report.run_numbers(summarized(run), 475)["time_to_threshold_s"] == pytest.approx(10.0)


def test_a_final_policy_above_the_threshold_counts_at_the_end_of_the_run():
    # Exploration kept every training episode below 475; the greedy policy scores 490.
    run = {"wall_s": 20.0, "budget": 10_000, "final_returns": [480.0, 500.0],
           "history": episodes(*[300.0] * 30, length=300)}
    assert report.run_numbers(summarized(run), 475)["time_to_threshold_s"] == pytest.approx(20.0)
    run["final_returns"] = [400.0, 500.0]  # mean 450: not met in either way
    assert report.run_numbers(summarized(run), 475)["time_to_threshold_s"] == INF


# ---- spreads, ratios, formatting ----------------------------------------------------------------


def test_format_spread():
    assert report.format_spread([2.0, 1.0, 3.0]) == "1.0 / 2.0 / 3.0"
    assert report.format_spread([7.25, 7.25], digits=2) == "7.25"
    assert report.format_spread([12_345.0], digits=0) == "12,345"
    assert report.format_spread([1.0, INF, INF]) == "1.0 / never / never"  # never is the largest
    assert report.format_spread([]) == "—"
    assert report.format_spread([-3.0, 0.0, 2.0], signed=True) == "-3.0 / 0.0 / +2.0"


def test_ten_seeds_give_an_interquartile_mean_with_its_interval():
    values = [float(v) for v in range(1, 11)]  # IQM: the mean of 3 … 8
    cell = report.format_spread(values)
    estimate, low, high = (float(x) for x in re.findall(r"[\d.]+", cell))
    assert cell.startswith("5.5 [") and low < estimate < high
    assert report.format_spread(values) == cell  # the same page from the same results
    assert " / " in report.format_spread([*values[:-1], INF])  # a run that never got there
    assert "interquartile mean" in report.cell_meaning(10)
    assert "min / median / max" in report.cell_meaning(3)


def test_paired_ratios_pair_by_seed_and_skip_unreached():
    rl = {0: 5.0, 1: INF, 2: 6.0, 3: 1.0}
    sb = {0: 10.0, 1: 4.0, 2: 3.0}  # no seed 3
    assert report.paired_ratios(rl, sb) == [0.5, 2.0]
    assert report.paired_ratios({0: 1.0}, {0: INF}) == []


def test_markdown_table_of_rows_under_a_header_pads_columns():
    table = report.markdown_table(["a", "bb"], [["xxx", "y"]])
    assert table.splitlines() == ["| a   | bb  |", "| --- | --- |", "| xxx | y   |"]
    with pytest.raises(ValueError):
        report.markdown_table(["a", "bb"], [["only one cell"]])


def test_the_committed_summary_regenerates_the_committed_appendix():
    # The summaries are all the appendix needs: no history is committed, none is read.
    results = report.load("agents")
    assert all("history" not in run for run in results["runs"])
    assert report.appendix(results, report.load("course"), report.load("grading")) == (
        report.APPENDIX.read_text(encoding="utf-8"))


# ---- the agents table on a synthetic benchmark --------------------------------------------------


def synthetic_results(rl_walls=(10.0, 12.0, 11.0), sb_walls=(30.0, 20.0, 40.0),
                      rl_reach=(True, True, True), sb_reach=(True, True, False)):
    """A 3-seed PPO comparison: each run solved halfway through its budget when it reaches."""

    def run(lib, seed, wall, reach):
        history = episodes(*([500.0] * 20 if reach else [100.0] * 20), length=2_500)
        return summarized({"task": "ppo", "library": lib, "seed": seed, "budget": 100_000,
                           "wall_s": wall, "history": history,
                           "final_returns": [500.0 if reach else 200.0] * 20})

    runs = []
    for seed in range(3):
        runs.append(run("rlcourse", seed, rl_walls[seed], rl_reach[seed]))
        runs.append(run("sb3", seed, sb_walls[seed], sb_reach[seed]))
    task = {"title": "PPO, CartPole-v1, 8 envs", "budget": 100_000, "threshold": 475.0,
            "target_ratio": 0.5, "note": "same settings"}
    return {"kind": "agents", "seeds": [0, 1, 2], "libraries": ["rlcourse", "sb3"],
            "options": {"budget_scale": 1.0}, "tasks": {"ppo": task}, "runs": runs,
            "env_rates": [{"env_id": "ArmReach-v0", "how": "single env", "target": 20_000,
                           "steps_per_s": 25_000.0}]}


def test_summary_ratios_reached_counts_and_verdict():
    entry = report.summarize_agents(synthetic_results())["ppo"]
    assert entry["libraries"]["rlcourse"]["reached"] == 3
    assert entry["libraries"]["sb3"]["reached"] == 2
    assert entry["ratios"]["wall_s"] == pytest.approx([10 / 30, 12 / 20, 11 / 40])
    # time to threshold is half of each wall time; seed 2 is skipped (SB3 never reached)
    assert entry["ratios"]["time_to_threshold_s"] == pytest.approx([10 / 30, 12 / 20])
    assert entry["return_diff"] == [0.0, 0.0, 300.0]
    # The IQM of two ratios is their mean (nothing is trimmed from so few)
    assert entry["verdict"]["iqm_ratio"] == pytest.approx((10 / 30 + 12 / 20) / 2)
    assert entry["verdict"]["met"]


def test_verdict_fails_on_a_slow_ratio_or_on_fewer_seeds_reached():
    slow = report.summarize_agents(synthetic_results(rl_walls=(20.0, 15.0, 30.0)))["ppo"]
    assert slow["verdict"]["iqm_ratio"] == pytest.approx((20 / 30 + 15 / 20) / 2)
    assert not slow["verdict"]["met"]
    fewer = report.summarize_agents(synthetic_results(rl_reach=(True, False, False)))["ppo"]
    assert not fewer["verdict"]["seeds_ok"] and not fewer["verdict"]["met"]
    none = report.summarize_agents(synthetic_results(rl_reach=(False,) * 3,
                                                     sb_reach=(False,) * 3))["ppo"]
    assert not none["verdict"]["seeds_ok"]  # 0 vs 0 is not "at least as many"


def test_different_networks_get_no_verdict_however_fast():
    results = synthetic_results()
    results["tasks"]["ppo"]["same_networks"] = False
    entry = report.summarize_agents(results)["ppo"]
    assert entry["verdict"]["seeds_ok"] and not entry["verdict"]["met"]
    assert "— (different networks)" in report.agents_markdown(results)


def test_agents_markdown_shows_each_library_the_ratio_row_and_the_targets():
    text = report.agents_markdown(synthetic_results())
    assert "PPO, CartPole-v1, 8 envs, 100,000 steps, ≥ 475" in text
    assert "| rlcourse " in text and "| Stable-Baselines3 " in text
    assert "10.0 / 11.0 / 12.0" in text  # rlcourse wall times
    assert "5.0 / 5.5 / 6.0" in text  # rlcourse times to threshold
    assert "10.0 / 15.0 / never" in text  # SB3's: one seed never reached
    assert "| 3/3 " in text and "| 2/3 " in text and "3 vs 2" in text
    assert "**met**" in text and "same settings" in text
    assert "25,000" in text  # the env step rate table


def test_notes_show_the_rlcourse_defaults_a_run_recorded():
    results = synthetic_results()
    results["runs"][0]["defaults"] = {"hidden": "(64, 64)"}
    assert "same settings rlcourse's defaults: `hidden=(64, 64)`." in report.agents_markdown(
        results)


def test_failed_runs_are_listed_and_left_out_of_the_numbers():
    results = synthetic_results()
    results["runs"][0] = {"task": "ppo", "library": "rlcourse", "seed": 0, "budget": 100_000,
                          "error": "rlcourse.ppo.train_ppo is not available"}
    entry = report.summarize_agents(results)["ppo"]
    assert sorted(entry["libraries"]["rlcourse"]["numbers"]) == [1, 2]
    assert entry["libraries"]["rlcourse"]["reached"] == 2
    assert "seed 0: rlcourse.ppo.train_ppo is not available" in report.agents_markdown(results)


# ---- the course table and the appendix ----------------------------------------------------------


def course_results():
    return {"kind": "course", "targets": {"cold_build_s": 480, "warm_build_s": 30,
                                          "autograde_s": 30, "ci_s": 1500,
                                          "chapter_s": {"01_q_learning": 60},
                                          "other_chapter_s": 90},
            "book": {"cold_s": 400.0, "cold_ok": True, "warm_s": 35.0, "warm_ok": True,
                     # in the parallel build, and alone: the verdict is on the latter
                     "chapters": [{"notebook": "01_q_learning", "seconds": 70.0},
                                  {"notebook": "05_sac", "seconds": 120.0}],
                     "chapters_alone": [{"notebook": "01_q_learning", "seconds": 42.0},
                                        {"notebook": "05_sac", "seconds": 95.0}]},
            "autograde": [{"assignment": "ppo", "seconds": 25.0, "ok": True, "score": 10,
                           "max_score": 10},
                          {"assignment": "big_picture", "seconds": 12.0, "ok": True,
                           "score": 12, "max_score": 12, "manual_points": 15}],
            "ci": None, "errors": []}


def test_course_markdown_verdicts():
    text = report.course_markdown(course_results())
    rows = {line.split("|")[1].strip(): line for line in text.splitlines()[2:]
            if line.startswith("|")}
    assert "the budgets apply to this" in text
    assert "**met**" in rows["whole book, cold build (no cache, every chapter executed)"]
    assert "not met" in rows["whole book, warm rebuild (nothing changed)"]
    chapter_1, chapter_5 = (rows[f"chapter `{name}`, cold execution alone"]
                            for name in ("01_q_learning", "05_sac"))
    assert "42.0 s (in the build, beside another: 70.0 s)" in chapter_1
    assert "≤ 60 s" in chapter_1 and "**met**" in chapter_1
    assert "≤ 90 s" in chapter_5 and "not met" in chapter_5
    assert "10/10 points" in rows["autograde `ppo` (solution, kernel start included)"]
    assert "12/12 points (+ 15 graded by hand)" in rows[
        "autograde `big_picture` (solution, kernel start included)"]


def test_appendix_has_both_sections_dated_and_the_commands(tmp_path):
    meta = {"date": "2026-01-02 03:04 UTC", "uname": "Linux box", "cpu": "Some CPU", "cores": 2,
            "load_average": [0.1, 0.2, 0.3], "python": "3.11.7", "commit": "abc123",
            "versions": {k: "1" for k in ("torch", "gymnasium", "stable-baselines3",
                                          "rlcourse", "jupyter-book", "nbgrader")},
            "command": "python -m benchmarks"}
    agents_results = {**synthetic_results(), "machine": meta}
    report.save(agents_results, "agents", tmp_path)
    page = report.write_appendix(tmp_path, tmp_path / "appendix.md").read_text(encoding="utf-8")
    assert page.startswith("# How fast is it")
    assert "measured 2026-01-02 03:04 UTC on `Linux box`" in page
    assert "Not measured yet on this checkout: run `make bench-course`" in page
    assert "make bench" in page and "python -m benchmarks.course" in page
    report.save({**course_results(), "machine": meta}, "course", tmp_path)
    assert "Not measured yet on this checkout: run `make bench-grading`" in page
    page = report.appendix(report.load("agents", tmp_path), report.load("course", tmp_path))
    assert "autograde `ppo`" in page and "run `make bench-course`" not in page
    grading = {"kind": "grading", "machine": meta, "errors": [], "rows": [
        {"assignment": "ppo", "workers": w, "students": 6, "seconds": s, "per_minute": 360 / s,
         "ok": True} for w, s in ((1, 120.0), (2, 80.0))]}
    report.save(grading, "grading", tmp_path)
    page = report.write_appendix(tmp_path, tmp_path / "appendix.md").read_text(encoding="utf-8")
    assert "Not measured yet" not in page
    assert "| `ppo`      | 6         | 3.0 (120 s)" in page and "| 1.50×" in page
    assert "in turn" not in page  # one run each: nothing was repeated


def test_a_reduced_run_says_so():
    results = synthetic_results()
    results["options"]["budget_scale"] = 0.1
    assert any("reduced run" in fact for fact in report.agents_run_facts(results))
    results["options"]["budget_scale"] = 1.0
    assert not any("reduced run" in fact for fact in report.agents_run_facts(results))


# ---- the tasks and the command line -------------------------------------------------------------


def test_tasks_have_the_budgets_and_thresholds_the_appendix_reports():
    t = agents.TASKS
    assert (t["ppo"].budget, t["ppo"].threshold, t["ppo"].n_envs) == (100_000, 475, 8)
    assert (t["dqn"].budget, t["dqn"].threshold) == (50_000, 475)
    assert (t["sac"].budget, t["sac"].threshold, t["sac"].env_id) == (20_000, -200, "Pendulum-v1")
    assert t["a2c"].threshold == 475 and t["a2c"].n_envs == 8
    for name in ("dqn", "dqn_256"):  # one network for both libraries in each DQN comparison
        hidden = list(t[name].rlcourse_hp["hidden"])
        assert t[name].sb3_hp["policy_kwargs"]["net_arch"] == hidden


def test_zoo_linear_schedules_become_sb3_schedules():
    schedule = agents._sb3_value("lin_0.2")
    assert schedule(1.0) == pytest.approx(0.2) and schedule(0.25) == pytest.approx(0.05)
    assert agents._sb3_value(0.98) == 0.98


def test_command_line_options():
    args = agents.parse_args(["--seeds", "1", "--tasks", "ppo", "--budget-scale", "0.1"])
    assert (args.seeds, args.tasks, args.budget_scale) == (1, ["ppo"], 0.1)
    # a reduced run writes elsewhere: the saved results and the book's page stay as they are
    assert report.RESULTS not in (args.results, args.results.parent)
    assert args.appendix != report.APPENDIX
    full = agents.parse_args([])
    assert full.tasks == list(agents.TASKS)
    assert (full.results, full.appendix) == (report.RESULTS, report.APPENDIX)
    with pytest.raises(SystemExit):
        agents.parse_args(["--tasks", "ppo,trpo"])
    with pytest.raises(SystemExit):
        agents.parse_args(["--seeds", "0"])


def test_a_profiled_run_lists_where_its_time_went():
    got = agents.profiled(agents.run_rlcourse, agents.TASKS["ppo"], seed=0, budget=512)
    assert 0 < sum(row["self_s"] for row in got["top"]) <= got["profiled_s"]
    assert len(got["top"]) == 12 and all(row["calls"] >= 1 for row in got["top"])
    # torch's kernels show up under their built-in names, not as "<built-in method ...>"
    assert any(row["function"].startswith("torch.") for row in got["top"]), got["top"]
    assert not any(row["function"].startswith("<") for row in got["top"])

    results = {"tasks": {"ppo": {"title": "PPO, CartPole-v1"}},
               "profiles": [{"task": "ppo", "library": "rlcourse", "seed": 0, **got}]}
    text = report.profiles_markdown(results)
    assert "**PPO, CartPole-v1, rlcourse**" in text and got["top"][0]["function"] in text
    assert report.profiles_markdown({"tasks": {}, "profiles": []}) == ""


def test_merge_keeps_the_saved_runs_of_the_tasks_not_run_again():
    saved = {"machine": {"command": "python -m benchmarks", "date": "2026-12-18 09:57 UTC",
                         "commit": "500d5b9"}, "seeds": [0, 1, 2],
             "options": {"tasks": ["ppo", "sac"]}, "tasks": {"ppo": {"t": 1}, "sac": {"t": 2}},
             "runs": [{"task": "ppo", "seed": 0}, {"task": "sac", "seed": 0}],
             "env_rates": [{"env_id": "CartPole-v1"}]}
    fresh = {"machine": {"command": "python -m benchmarks --tasks sac"}, "seeds": [0, 1, 2],
             "options": {"tasks": ["sac"]}, "tasks": {}, "runs": [], "env_rates": []}
    merged = agents.merged_with(saved, fresh, ["sac"], keep_env_rates=True)
    assert merged["runs"] == [{"task": "ppo", "seed": 0}] and list(merged["tasks"]) == ["ppo"]
    assert merged["options"]["tasks"] == ["ppo", "sac"]
    assert merged["env_rates"] == saved["env_rates"]
    assert "--tasks sac" in merged["machine"]["command"]
    assert "measured 2026-12-18 09:57 UTC, commit 500d5b9" in merged["machine"]["command"]
    assert agents.merged_with(saved, fresh, ["sac"], keep_env_rates=False)["env_rates"] == []
    saved["machine"]["commit"] = None  # measured outside a git checkout
    assert "(its runs kept: measured 2026-12-18 09:57 UTC) and" in agents.merged_with(
        saved, fresh, ["sac"], keep_env_rates=True)["machine"]["command"]


def test_a_merged_run_lists_its_tasks_in_the_order_they_are_defined():
    results = {"options": {"tasks": ["sac_64", "ppo", "a2c"]},
               "tasks": {"sac_64": {"t": 1}, "ppo": {"t": 2}, "a2c": {"t": 3}}}
    agents.in_task_order(results)
    assert list(results["tasks"]) == results["options"]["tasks"] == ["ppo", "a2c", "sac_64"]
    assert results["tasks"]["ppo"] == {"t": 2}


def test_only_a_missed_target_between_equal_networks_is_profiled():
    from benchmarks import profile

    def entry(met, like_for_like=True):
        return {"verdict": {"met": met, "like_for_like": like_for_like}}

    summary = {"ppo": entry(False), "a2c": entry(True), "sac": entry(False, like_for_like=False),
               "sac_64": entry(False), "dqn": {}}
    assert profile.missed_targets(summary) == ["ppo", "sac_64"]


def test_grading_runs_alternate_the_number_of_workers():
    assert grading.in_turn((1, 2), 3) == [(0, 1), (0, 2), (1, 2), (1, 1), (2, 1), (2, 2)]
    assert grading.in_turn((1, 2), 1) == [(0, 1), (0, 2)]


def test_the_grading_speed_up_pairs_runs_made_back_to_back():
    # The machine is twice as fast in the second pair: paired ratios stay 1.5, and the failed
    # run of the third pair counts in neither the median nor the ratios. The medians alone
    # (120 s against 60 s) would make it 2.0.
    runs = [(0, 1, 120.0, True), (0, 2, 80.0, True), (1, 2, 40.0, True), (1, 1, 60.0, True),
            (2, 1, 150.0, True), (2, 2, 50.0, False)]
    results = {"rows": [{"assignment": "ppo", "repeat": k, "workers": w, "students": 6,
                         "seconds": s, "per_minute": 360 / s, "ok": ok}
                        for k, w, s, ok in runs], "errors": []}
    table = report.grading_markdown(results)
    row = next(line for line in table.splitlines() if "`ppo`" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells == ["`ppo`", "6", "3.0 (120 s)", "6.0 (60 s) (**failed**)", "1.50× (1.50–1.50)"]
    assert "Each number of workers was timed 3 times, in turn with the other" in table
