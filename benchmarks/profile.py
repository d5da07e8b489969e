"""Where the time goes, for every task whose target the last ``python -m benchmarks`` missed.

    python -m benchmarks.profile          # after python -m benchmarks (make bench runs both)

For each such task, one run per library (seed 0, the full budget) under cProfile, each in a fresh
subprocess as the benchmark runs them; the functions with the most self time go into the saved
results (``agents.json``, key ``profiles``) and the book's appendix. Most of torch's kernels are
reached through built-in functions (``torch._C._nn.linear``, ``run_backward``, ``_fused_adam``),
so their self time is the kernels' time. cProfile slows Python code more than kernels: the
shares are a map of the run, not its timing (the benchmark's table is that).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks import report
from benchmarks.agents import spawn


def missed_targets(summary: dict[str, dict]) -> list[str]:
    """The tasks of ``report.summarize_agents``' summary whose target was missed. A task between
    different networks has no verdict to miss (its ratio measures the networks as much as the
    code): it is not profiled."""
    return [name for name, entry in summary.items()
            if entry.get("verdict") and entry["verdict"]["like_for_like"]
            and not entry["verdict"]["met"]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.profile",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=report.RESULTS)
    parser.add_argument("--appendix", type=Path, default=report.APPENDIX)
    parser.add_argument("--timeout", type=float, default=3600, help="seconds per run")
    args = parser.parse_args(argv)
    results = report.load("agents", args.results)
    if results is None:
        parser.error(f"no saved results in {args.results}: run python -m benchmarks first")

    summary = report.summarize_agents(results)
    missed = missed_targets(summary)
    results["profiles"] = []
    for name in missed:
        task = results["tasks"][name]
        for library in results["libraries"]:
            got = spawn({"kind": "profile", "task": name, "library": library, "seed": 0,
                         "budget": task["budget"]}, args.timeout)
            results["profiles"].append({"task": name, "library": library, "seed": 0, **got})
            print(f"profiled {task['title']}, {report.LIBRARY_NAMES[library]}: "
                  + (f"FAILED: {got['error']}" if got.get("error")
                     else f"{got['wall_s']:.1f} s under cProfile"), flush=True)
    if not missed:
        print("every target was met: nothing to profile")
    print()
    print(report.profiles_markdown(results))
    report.save(results, "agents", args.results)
    page = report.write_appendix(args.results, args.appendix)
    print(f"\nappendix: {page}")
    return 1 if any(p.get("error") for p in results["profiles"]) else 0


if __name__ == "__main__":
    sys.exit(main())
