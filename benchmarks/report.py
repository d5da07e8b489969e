"""From measured runs to tables: time to threshold, spreads, ratios, the machine, the appendix.

Everything here is pure bookkeeping on the result dictionaries that :mod:`benchmarks.agents` and
:mod:`benchmarks.course` save, so it is tested on synthetic data (``tests/test_benchmarks.py``)
and the appendix can be regenerated from saved results without measuring anything again.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import statistics
import subprocess
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from rlcourse import stats

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
APPENDIX = ROOT / "book" / "appendix_speed.md"
# The per-episode returns behind the committed summaries, rewritten by every `make bench` and
# git-ignored: the summaries (agents.json) hold every number the tables need.
HISTORIES = "agents-histories"

NEVER = math.inf  # the time to threshold of a run that never reached it


def time_to_threshold_note(results: dict[str, Any]) -> str:
    """How *time to threshold* is measured, as the appendix says it."""
    if results.get("options", {}).get("episode_statistics") == "RecordEpisodeStatistics":
        counted = ("Gymnasium's `RecordEpisodeStatistics` wrapper on every env copy, for both "
                   "libraries: rlcourse's `result.history`, SB3's episodes read by a callback at "
                   "the env step they finish")
    else:  # results saved before both libraries counted episodes with the same wrapper
        counted = ("rlcourse: `result.history`; SB3: the `Monitor` wrapper's episode returns, "
                   "read by a callback at the env step they finish")
    return (
        f"*Time to threshold* is defined the same way for both libraries, from the returns of "
        f"the training episodes in the order they finished ({counted}): the first env step at "
        f"which the mean of the last {stats.WINDOW} training-episode returns reaches the "
        f"threshold (`rlcourse.stats.steps_to_threshold`, as in chapter 7), times the run's "
        f"measured seconds per env step (wall time / budget). Training episodes include "
        f"exploration (DQN's ε-greedy, the stochastic policies), so it is a conservative "
        f"measure, and equally so for both. A run whose training curve never gets there but "
        f"whose final policy does (mean deterministic return over the evaluation episodes at or "
        f"above the threshold) is known to meet it only at the end: its time is its whole wall "
        f"time. A run that meets it in neither way counts as never (∞) in the median.")


# ---- the numbers of one run ---------------------------------------------------------------------


def summarize_run(run: dict[str, Any], threshold: float) -> tuple[dict[str, Any], list | None]:
    """A measured run split into what the tables need and its history.

    The summary keeps everything but the per-episode history, and adds ``steps_to_threshold``
    (the env step of :func:`rlcourse.stats.steps_to_threshold`, None if never) and ``episodes``
    (how many finished): the summaries are committed, the histories are not.
    """
    summary = {k: v for k, v in run.items() if k != "history"}
    history = run.get("history")
    if history is not None:
        summary["steps_to_threshold"] = stats.steps_to_threshold(history, threshold)
        summary["episodes"] = len(history)
    return summary, history


def run_numbers(run: dict[str, Any], threshold: float) -> dict[str, float]:
    """Wall time, env steps/s, final mean return and time to threshold of one summarised run."""
    wall, budget = run["wall_s"], run["budget"]
    step = run["steps_to_threshold"]
    final = statistics.fmean(run["final_returns"])
    if step is None and stats.reaches(final, threshold):
        step = budget  # the training curve never showed it; the final policy does
    return {
        "wall_s": wall,
        "steps_per_s": budget / wall,
        "final_return": final,
        "time_to_threshold_s": NEVER if step is None else step * wall / budget,
    }


# ---- summaries across seeds ---------------------------------------------------------------------


def paired_ratios(numerator: dict[int, float], denominator: dict[int, float]) -> list[float]:
    """``numerator[seed] / denominator[seed]`` for each seed both have with finite values.

    Pairs are by seed because the two runs of one seed ran back to back, under the same load.
    """
    return [numerator[s] / denominator[s] for s in sorted(numerator.keys() & denominator.keys())
            if math.isfinite(numerator[s]) and math.isfinite(denominator[s])
            and denominator[s] != 0]


def _number(x: float, digits: int) -> str:
    if math.isinf(x):
        return "never"
    return f"{x:,.{digits}f}"


SEEDS_FOR_INTERVALS = 10
"""From this many seeds on, a cell is an IQM with its 95 % bootstrap interval (Agarwal et al.,
2021); below it, a bootstrap over a handful of runs says little, and the cell shows the range."""


def format_spread(values: Iterable[float], digits: int = 1, signed: bool = False) -> str:
    """One value as is; from :data:`SEEDS_FOR_INTERVALS` finite values on, ``IQM [low, high]``
    (a 95 % bootstrap interval of one task's seeds, with a fixed generator so that the page is
    the same from the same results); otherwise ``min / median / max``; "—" when there are none."""
    values = list(values)
    if not values:
        return "—"
    s = stats.spread(values)
    fmt = (lambda x: ("+" if x > 0 else "") + _number(x, digits)) if signed else (
        lambda x: _number(x, digits))
    if s.min == s.max:
        return fmt(s.min)
    if len(values) >= SEEDS_FOR_INTERVALS and math.isfinite(s.max):
        iv = stats.bootstrap_ci(stats.interquartile_mean, values, rng=np.random.default_rng(0))
        return f"{fmt(iv.estimate)} [{fmt(iv.low)}, {fmt(iv.high)}]"
    return " / ".join(fmt(x) for x in (s.min, s.median, s.max))


def cell_meaning(seeds: int) -> str:
    if seeds >= SEEDS_FOR_INTERVALS:
        return ("the interquartile mean with its 95 % bootstrap interval in brackets "
                "({cite:t}`agarwal2021`; the seeds of one task, so a plain bootstrap) "
                "(min / median / max where some run never reached the threshold)")
    return (f"min / median / max (with fewer than {SEEDS_FOR_INTERVALS} seeds a bootstrap "
            f"interval would say little; `--seeds {SEEDS_FOR_INTERVALS}` gives IQMs with 95 % "
            f"intervals)")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """:func:`rlcourse.stats.markdown_table` of rows given as lists under one header."""
    return stats.markdown_table([dict(zip(header, row, strict=True)) for row in rows])


def summarize_agents(results: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per task: per library the per-seed numbers and errors; the paired ratios; the verdict."""
    summary: dict[str, dict[str, Any]] = {}
    for name, task in results["tasks"].items():
        runs = [r for r in results["runs"] if r["task"] == name]
        if not runs:
            continue
        per_lib: dict[str, dict[str, Any]] = {}
        for lib in results["libraries"]:
            mine = [r for r in runs if r["library"] == lib]
            if not mine:
                continue
            ok = [r for r in mine if not r.get("error")]
            numbers = {r["seed"]: run_numbers(r, task["threshold"]) for r in ok}
            per_lib[lib] = {
                "seeds": len(mine),
                "numbers": numbers,
                "errors": [f"seed {r['seed']}: {r['error']}" for r in mine if r.get("error")],
                "reached": sum(math.isfinite(n["time_to_threshold_s"]) for n in numbers.values()),
            }
        entry: dict[str, Any] = {"libraries": per_lib}
        if "rlcourse" in per_lib and "sb3" in per_lib:
            rl, sb = per_lib["rlcourse"]["numbers"], per_lib["sb3"]["numbers"]

            def col(numbers: dict[int, dict[str, float]], key: str) -> dict[int, float]:
                return {seed: n[key] for seed, n in numbers.items()}

            entry["ratios"] = {k: paired_ratios(col(rl, k), col(sb, k))
                               for k in ("wall_s", "steps_per_s", "time_to_threshold_s")}
            entry["return_diff"] = [rl[s]["final_return"] - sb[s]["final_return"]
                                    for s in sorted(rl.keys() & sb.keys())]
            ratios = entry["ratios"]["time_to_threshold_s"]
            # The IQM of the per-seed ratios, as the tables summarise every other number.
            iqm = stats.interquartile_mean(ratios) if ratios else None
            # At least as many seeds as SB3, and at least one: "0 vs 0" meets nothing.
            reached = per_lib["rlcourse"]["reached"]
            enough = reached >= per_lib["sb3"]["reached"] and reached > 0
            target = task.get("target_ratio")
            # A ratio between different networks measures the networks as much as the code.
            like_for_like = task.get("same_networks", True)
            entry["verdict"] = {
                "iqm_ratio": iqm,
                "seeds_ok": enough,
                "like_for_like": like_for_like,
                "met": like_for_like and enough and (
                    target is None or (iqm is not None and iqm <= target)),
            }
        summary[name] = entry
    return summary


# ---- tables -------------------------------------------------------------------------------------


LIBRARY_NAMES = {"rlcourse": "rlcourse", "sb3": "Stable-Baselines3"}


def agents_markdown(results: dict[str, Any]) -> str:
    """The agents table, the targets, the notes and the environment step rates, as markdown."""
    summary = summarize_agents(results)
    rows, targets, notes, errors = [], [], [], []
    for name, entry in summary.items():
        task = results["tasks"][name]
        title = f"{task['title']}, {task['budget']:,} steps, ≥ {task['threshold']:g}"
        for lib, data in entry["libraries"].items():
            n = data["numbers"].values()
            rows.append([title, LIBRARY_NAMES[lib],
                         format_spread([x["wall_s"] for x in n]),
                         format_spread([x["steps_per_s"] for x in n], 0),
                         format_spread([x["final_return"] for x in n]),
                         format_spread([x["time_to_threshold_s"] for x in n]),
                         f"{data['reached']}/{data['seeds']}"])
            title = ""
            errors += [f"{task['title']}, {LIBRARY_NAMES[lib]}, {e}" for e in data["errors"]]
        if "ratios" in entry:
            r = entry["ratios"]
            rows.append(["", "**rlcourse / SB3**", format_spread(r["wall_s"], 2),
                         format_spread(r["steps_per_s"], 2),
                         "Δ " + format_spread(entry["return_diff"], 1, signed=True),
                         format_spread(r["time_to_threshold_s"], 2),
                         f"{entry['libraries']['rlcourse']['reached']} vs "
                         f"{entry['libraries']['sb3']['reached']}"])
            v, target = entry["verdict"], task.get("target_ratio")
            measured = "—" if v["iqm_ratio"] is None else f"{v['iqm_ratio']:.2f}×"
            verdict = ("**met**" if v["met"] else "not met") if v["like_for_like"] else (
                "— (different networks)")
            targets.append([task["title"],
                            "—" if target is None else f"≤ {target:g}×", measured,
                            "yes" if v["seeds_ok"] else "no", verdict])
        if task.get("note"):
            defaults = next((r["defaults"] for r in results["runs"] if r["task"] == name
                             and r["library"] == "rlcourse" and r.get("defaults")), {})
            shown = ", ".join(f"`{k}={v}`" for k, v in defaults.items())
            notes.append(f"- {task['title']}: {task['note']}"
                         + (f" rlcourse's defaults: {shown}." if shown else ""))

    seeds = "seed" if len(results["seeds"]) == 1 else "seeds"
    out = [markdown_table(["task", "library", "wall time (s)", "env steps/s", "final return",
                           "time to threshold (s)", "reached"], rows),
           "",
           f"Each cell is {cell_meaning(len(results['seeds']))} over "
           f"{len(results['seeds'])} {seeds} (one value when they agree). *Final return*: mean "
           f"deterministic return of 20 evaluation episodes after training (the same "
           f"`rlcourse.core.evaluate` for both libraries). "
           f"*Reached*: seeds whose training reached the threshold. Ratios are taken per seed "
           f"(the runs of one seed ran back to back) and summarised the same way; Δ is "
           f"rlcourse's final return minus SB3's."]
    if targets:
        out += ["", markdown_table(["task", "target: time to threshold", "measured (IQM)",
                                    "reached on ≥ as many seeds", "verdict"], targets),
                "",
                "*Measured*: the interquartile mean of the per-seed ratios of time to threshold "
                "(over the seeds both libraries reached), the summary the table above gives in "
                "its ratio row. A task whose two libraries train networks of different sizes gets "
                "no verdict: its ratio measures the networks as much as the code."]
    out += ["", time_to_threshold_note(results)]
    if notes:
        out += ["", "Settings (rl-zoo's tuned values for both where it has them):", "", *notes]
    if errors:
        out += ["", "Runs that failed:", "", *[f"- {e}" for e in errors]]
    if results.get("env_rates"):
        out += ["", env_rates_markdown(results["env_rates"])]
    return "\n".join(out)


def env_rates_markdown(rates: list[dict[str, Any]]) -> str:
    rows = []
    for r in rates:
        if r.get("error"):
            measured, met = f"failed: {r['error']}", "—"
        else:
            measured = f"{r['steps_per_s']:,.0f}"
            met = "—" if r.get("target") is None else (
                "**met**" if r["steps_per_s"] >= r["target"] else "not met")
        target = "—" if r.get("target") is None else f"≥ {r['target']:,}"
        rows.append([r["env_id"], r["how"], measured, target, met])
    return "\n".join([
        markdown_table(["environment", "stepped as", "env steps/s (random actions)", "target",
                        "verdict"], rows),
        "",
        "The raw step rate is the ceiling for any agent on that environment: best of 3 timed "
        "passes, random actions drawn before timing, `gym.make` with its default wrappers (as "
        "the agents use it), one thread."])


def course_markdown(results: dict[str, Any]) -> str:
    """The book, chapter and grading timings against their targets, as markdown."""
    rows = []

    def row(what: str, seconds: float | None, ok: bool, target: float | None, extra: str = ""):
        measured = "—" if seconds is None else f"{seconds:,.1f} s"
        if not ok:
            measured += " (**failed**)"
        verdict = "—" if target is None or seconds is None else (
            "**met**" if ok and seconds <= target else "not met")
        rows.append([what, measured + extra, "—" if target is None else f"≤ {target:g} s",
                     verdict])

    book = results.get("book")
    if book:
        row("whole book, cold build (no cache, every chapter executed)", book["cold_s"],
            book["cold_ok"], results["targets"]["cold_build_s"])
        row("whole book, warm rebuild (nothing changed)", book["warm_s"], book["warm_ok"],
            results["targets"]["warm_build_s"])
        targets = results["targets"]
        in_build = {ch["notebook"]: ch["seconds"] for ch in book["chapters"]}
        for ch in book.get("chapters_alone", []):
            target = targets.get("chapter_s", {}).get(ch["notebook"],
                                                      targets.get("other_chapter_s"))
            shared = in_build.get(ch["notebook"])
            row(f"chapter `{ch['notebook']}`, cold execution alone", ch["seconds"], True, target,
                "" if shared is None else f" (in the build, beside another: {shared:,.1f} s)")
    for a in results.get("autograde", []):
        score = f", {a['score']:g}/{a['max_score']:g} points" if a.get("max_score") else ""
        if a.get("manual_points"):
            score += f" (+ {a['manual_points']:g} graded by hand)"
        row(f"autograde `{a['assignment']}` (solution, kernel start included)", a["seconds"],
            a["ok"], results["targets"]["autograde_s"], score)
    if results.get("ci"):
        row("`.ci/run` on a fresh clone (fresh venv, then `make test`)", results["ci"]["seconds"],
            results["ci"]["ok"], results["targets"]["ci_s"])
    text = markdown_table(["what", "measured", "target", "verdict"], rows)
    if book and book.get("chapters_alone"):
        text += ("\n\n*Alone*: the chapter executed by itself in a fresh kernel (its start "
                 "included), one chapter after another, as a learner runs it; the budgets apply "
                 "to this. *In the build*: the time jupyter-cache recorded while the build "
                 "executed two chapters at once, one per core; a chapter that trains in two "
                 "worker processes of its own then shares both cores with its neighbour.")
    if results.get("errors"):
        text += "\n\nFailures:\n\n" + "\n".join(map(_failure_item, results["errors"]))
    return text


def grading_markdown(results: dict[str, Any]) -> str:
    """Notebooks graded per minute by ``rlcourse grade`` with each number of workers: the median
    run of each, and the speed-up as the median of the ratios of runs made back to back (the same
    ``repeat``), with their range when there are several."""
    runs: dict[str, dict[int, dict[int, dict[str, Any]]]] = {}  # assignment -> workers -> repeat
    for r in results["rows"]:
        runs.setdefault(r["assignment"], {}).setdefault(r["workers"], {})[r.get("repeat", 0)] = r
    counts = sorted({r["workers"] for r in results["rows"]})

    def cell(by_repeat: dict[int, dict[str, Any]] | None) -> str:
        if not by_repeat:
            return "—"
        rows = list(by_repeat.values())
        ok = [r["seconds"] for r in rows if r["ok"]]
        if not ok:
            return "**failed**"
        seconds = statistics.median(ok)
        return (f"{rows[0]['students'] / seconds * 60:.1f} ({seconds:.0f} s)"
                + ("" if len(ok) == len(rows) else " (**failed**)"))

    def speedup(first: dict[int, dict[str, Any]], last: dict[int, dict[str, Any]]) -> str:
        ratios = sorted(first[k]["seconds"] / last[k]["seconds"] for k in first.keys() & last.keys()
                        if first[k]["ok"] and last[k]["ok"])
        if not ratios:
            return "—"
        spread = f" ({ratios[0]:.2f}–{ratios[-1]:.2f})" if len(ratios) > 1 else ""
        return f"{statistics.median(ratios):.2f}×{spread}"

    rows = []
    for a, by_workers in runs.items():
        first, last = by_workers.get(counts[0]), by_workers.get(counts[-1])
        students = next(r["students"] for by_repeat in by_workers.values()
                        for r in by_repeat.values())
        rows.append([f"`{a}`", str(students),
                     *(cell(by_workers.get(w)) for w in counts),
                     speedup(first, last) if first and last and len(counts) > 1 else "—"])
    head = ["assignment", "notebooks",
            *(f"{w} worker{'s' if w > 1 else ''}: per minute (wall)" for w in counts),
            f"speed-up, {counts[-1]} vs {counts[0]}"]
    text = markdown_table(head, rows)
    repeats = 1 + max(r.get("repeat", 0) for r in results["rows"])
    if repeats > 1:
        text += (f"\n\nEach number of workers was timed {repeats} times, in turn with the other "
                 "(1, 2, then 2, 1, …), so that a machine that slows down or speeds up between "
                 "runs weighs on both: each cell is the median run, the speed-up the median (and "
                 "range) of the ratios of runs made back to back.")
    if results.get("errors"):
        text += "\n\nFailures:\n\n" + "\n".join(map(_failure_item, results["errors"]))
    return text


def _failure_item(error: str) -> str:
    """A list item: the first line, then the rest of a (log) message in a code block."""
    first, *rest = re.sub(r"\x1b\[[0-9;]*m", "", error).strip().splitlines() or [""]
    if not rest:
        return f"- {first}"
    return "\n".join([f"- {first}", "", "  ```text", *(f"  {line}" for line in rest), "  ```"])


# ---- how a run was made -------------------------------------------------------------------------


def _command(args: list[str]) -> str:
    try:
        done = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return done.stdout.strip() if done.returncode == 0 else ""


def _version(module: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(module)
    except PackageNotFoundError:
        return "not installed"


def machine(command: str) -> dict[str, Any]:
    """Date, machine, CPU, load, versions, the code's git state and the ``command`` run."""
    cpu = ""
    with open("/proc/cpuinfo", encoding="utf-8") as f:
        for line in f:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    commit = _command(["git", "rev-parse", "--short", "HEAD"])
    if commit and _command(["git", "status", "--porcelain", "--untracked-files=no"]):
        commit += " + uncommitted changes"
    return {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "uname": _command(["uname", "-a"]) or " ".join(filter(None, platform.uname())),
        "cpu": cpu or platform.processor(),
        "cores": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
        "versions": {m: _version(m) for m in ("torch", "gymnasium", "stable-baselines3",
                                              "rlcourse", "jupyter-book", "nbgrader")},
        "commit": commit,
        "command": command,
    }


def describe_run(meta: dict[str, Any], extra: Sequence[str] = ()) -> str:
    v = meta["versions"]
    lines = [
        f"- measured {meta['date']} on `{meta['uname']}`",
        f"- CPU: {meta['cpu']}, {meta['cores']} cores; load average when the run started: "
        + " / ".join(f"{x:g}" for x in meta["load_average"]),
        f"- Python {meta['python']}, torch {v['torch']}, gymnasium {v['gymnasium']}, "
        f"Stable-Baselines3 {v['stable-baselines3']}, rlcourse {v['rlcourse']}"
        + (f" (commit {meta['commit']})" if meta.get("commit") else "")
        + f", jupyter-book {v['jupyter-book']}, nbgrader {v['nbgrader']}",
        *[f"- {e}" for e in extra],
        f"- command: `{meta['command']}`",
    ]
    return "\n".join(lines)


def profiles_markdown(results: dict[str, Any]) -> str:
    """Per profiled run: the functions with the most self time, and their share of the run."""
    profiles = [p for p in results.get("profiles", []) if not p.get("error")]
    if not profiles:
        return ""
    out = ["Where the time goes in the tasks whose target was missed: one run per library "
           "(seed 0, full budget) under cProfile, the functions with the most self time. "
           "Built-ins such as `torch._C._nn.linear` or `run_backward` are torch's kernels; "
           "cProfile slows Python code more than kernels, so read the shares as a map, not as "
           "timings."]
    for p in profiles:
        title = results["tasks"][p["task"]]["title"]
        rows = [[f"`{row['function']}`", f"{row['calls']:,}", f"{row['self_s']:.1f}",
                 f"{100 * row['self_s'] / p['profiled_s']:.0f} %"] for row in p["top"]]
        out += ["", f"**{title}, {LIBRARY_NAMES[p['library']]}** ({p['wall_s']:.0f} s under "
                f"cProfile)", "",
                markdown_table(["function", "calls", "self time (s)", "share"], rows)]
    return "\n".join(out)


def agents_run_facts(results: dict[str, Any]) -> list[str]:
    o = results["options"]
    facts = [f"one fresh subprocess per run, one after another, `OMP_NUM_THREADS=1` and "
             f"`torch.set_num_threads(1)`; seeds {', '.join(map(str, results['seeds']))}, "
             f"interleaved (rlcourse seed 0, SB3 seed 0, rlcourse seed 1, …)"]
    if o["budget_scale"] != 1:
        facts.append(f"**a reduced run: every budget × {o['budget_scale']:g}** — the numbers "
                     f"check the harness, they do not measure the agents")
    return facts


# ---- saving and the appendix --------------------------------------------------------------------


def save(results: dict[str, Any], name: str, directory: Path = RESULTS) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.json"
    path.write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    return path


def load(name: str, directory: Path = RESULTS) -> dict[str, Any] | None:
    path = directory / f"{name}.json"
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None


def appendix(agents: dict[str, Any] | None, course: dict[str, Any] | None,
             grading: dict[str, Any] | None = None) -> str:
    """The "How fast is it" page, from the latest saved results of both commands."""
    parts = [
        "# How fast is it",
        "",
        "Measured, not estimated: this page is generated by the course's benchmarks "
        "(`benchmarks/`) from their latest saved results (`benchmarks/results/*.json`); do not "
        "edit it by hand. Timings depend on the machine and on what else runs on it, so each "
        "table says when, where and how it was measured.",
        "",
        "## The agents against Stable-Baselines3",
        "",
        "The course's reference agents and [Stable-Baselines3](https://stable-baselines3."
        "readthedocs.io/), the library a learner would otherwise use, train on the same "
        "environment with the same step budget and, where SB3's rl-zoo has tuned "
        "hyperparameters for the task, the same hyperparameters.",
        "",
    ]
    if agents:
        parts += [describe_run(agents["machine"], agents_run_facts(agents)), "",
                  agents_markdown(agents), ""]
        profiles = profiles_markdown(agents)
        if profiles:
            parts += ["### Where the time goes", "", profiles, ""]
    else:
        parts += ["Not measured yet on this checkout: run `make bench`.", ""]
    parts += ["## The book and the grader", ""]
    if course:
        parts += [describe_run(course["machine"]), "", course_markdown(course), ""]
    else:
        parts += ["Not measured yet on this checkout: run `make bench-course`.", ""]
    parts += [
        "### A class graded in parallel",
        "",
        "`rlcourse grade ASSIGNMENT --workers N` splits a class by student and grades the "
        "partitions side by side (the instructors' guide, \"A class: one machine, and beyond\"). "
        "Each assignment's solution handed in by every student of a class, graded from scratch "
        "(`autograde` and `generate_feedback`, processes and kernels started included) with one "
        "worker and with two: notebooks per minute of wall time, and the wall time in brackets.",
        "",
    ]
    if grading:
        parts += [describe_run(grading["machine"]), "", grading_markdown(grading), ""]
    else:
        parts += ["Not measured yet on this checkout: run `make bench-grading`.", ""]
    parts += [
        "## Reproduce",
        "",
        "```bash",
        "make bench          # agents against SB3: every task, 10 seeds (python -m benchmarks),",
        "                    # then profiles of missed targets (python -m benchmarks.profile)",
        "make bench-course   # book build, chapters, autograding (python -m benchmarks.course)",
        "make bench-grading  # a class graded with 1 and 2 workers (python -m benchmarks.grading)",
        "# fewer or more: .venv/bin/python -m benchmarks --seeds 5 --tasks ppo,sac",
        "# a quick check of the harness: .venv/bin/python -m benchmarks --seeds 1 --tasks ppo "
        "--budget-scale 0.1",
        "```",
        "",
        "Run them on an otherwise idle machine: other processes on the same cores slow both "
        "libraries, but not necessarily by the same factor.",
        "",
    ]
    return "\n".join(parts)


def finish(results: dict[str, Any], markdown: str, results_dir: Path, page: Path) -> int:
    """The end of a benchmark command: its table printed, its results saved under their kind,
    the appendix regenerated; exit 1 if anything failed."""
    print()
    print(markdown)
    path = save(results, results["kind"], results_dir)
    written = write_appendix(results_dir, page)
    print(f"\nresults: {path}\nappendix: {written}")
    return 1 if results["errors"] else 0


def write_appendix(results_dir: Path = RESULTS, path: Path = APPENDIX) -> Path:
    path.write_text(appendix(load("agents", results_dir), load("course", results_dir),
                             load("grading", results_dir)), encoding="utf-8")
    return path
