"""Comparisons of whole training runs: the experiments behind Chapter 7's answers.

These functions run agents over several seeds (in parallel worker processes when asked) with
their wall and CPU time recorded, and summarise each algorithm's runs by the statistics of
:mod:`rlcourse.stats` (steps to a return threshold, the area under the learning curve, the spread
across seeds) — the same functions, window and tolerance the benchmarks use.
"""

from __future__ import annotations

import math
import multiprocessing
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
from gymnasium.wrappers import DiscretizeAction

from rlcourse.core import TrainResult, evaluate
from rlcourse.stats import WINDOW, area_under_curve, spread, steps_to_threshold


@dataclass
class Run:
    """One training run: its result, wall and CPU time, and final greedy evaluation.

    ``cpu_seconds`` is the CPU time of the training alone; on a core of its own a single-threaded
    run's wall time equals it, and unlike the wall time it does not grow when other programs
    share the machine.
    """

    seed: int
    result: TrainResult
    seconds: float
    final_returns: np.ndarray
    cpu_seconds: float


@dataclass(frozen=True)
class Experiment:
    """One algorithm on one task with one step budget: ``train(env_id, total_steps, seed=…,
    **hyperparameters)``. ``env_id`` may be an env factory such as :class:`Discretized`."""

    train: Callable[..., TrainResult]
    env_id: str | Callable[[], gym.Env]
    total_steps: int
    hyperparameters: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Discretized:
    """Env factory: ``env_id`` with each of its ``d`` action dimensions cut into ``bins`` values,
    flattened into one ``Discrete(bins ** d)`` space (Gymnasium's ``DiscretizeAction``)."""

    env_id: str
    bins: int

    def __call__(self) -> gym.Env:
        return DiscretizeAction(gym.make(self.env_id), bins=self.bins)


def _train_and_evaluate(experiment: Experiment, seed: int, eval_episodes: int) -> Run:
    start, cpu_start = time.perf_counter(), time.process_time()
    result = experiment.train(experiment.env_id, experiment.total_steps, seed=seed,
                              **experiment.hyperparameters)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    return Run(seed, result, seconds, evaluate(experiment.env_id, result.act,
                                               episodes=eval_episodes), cpu_seconds)


def _run_share(payload: bytes) -> bytes:
    # cloudpickle both ways: a lambda env factory goes in, a TrainResult whose act() is a
    # closure over the trained network comes out; the standard pickle handles neither.
    jobs, eval_episodes = cloudpickle.loads(payload)
    return cloudpickle.dumps([_train_and_evaluate(e, seed, eval_episodes) for e, seed in jobs])


def run_experiments(experiments: Mapping[str, Experiment], seeds: Sequence[int], *,
                    workers: int = 1, eval_episodes: int = 20) -> dict[str, list[Run]]:
    """Train every experiment once per seed and evaluate each final greedy policy.

    With ``workers > 1`` the runs go to that many fresh worker processes (one core each: every
    agent trains on one thread), each a fixed share — every ``workers``-th run of the order
    experiment × seed, so list the longest first to balance them; progress bars are off there.
    The share is fixed, not taken from a queue, because a run's numbers depend on what its process
    ran before (the BLAS's results depend on memory alignment): a queue hands the runs to
    whichever worker is free, and the chapter would not give the same numbers twice. Returns
    ``{name: [Run per seed]}`` in the order given.
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    jobs = [(name, experiment, seed) for name, experiment in experiments.items()
            for seed in seeds]
    if workers == 1:
        runs = [_train_and_evaluate(e, seed, eval_episodes) for _, e, seed in jobs]
    else:
        # spawn, not fork: forking a process that runs threads (a Jupyter kernel) can deadlock.
        quiet = [(Experiment(e.train, e.env_id, e.total_steps,
                             {"progress": False, **e.hyperparameters}), seed)
                 for _, e, seed in jobs]
        shares = [quiet[w::workers] for w in range(workers)]
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            done = [cloudpickle.loads(b) for b in pool.map(
                _run_share, [cloudpickle.dumps((share, eval_episodes)) for share in shares])]
        runs = [done[i % workers][i // workers] for i in range(len(jobs))]
    out: dict[str, list[Run]] = {name: [] for name in experiments}
    for (name, _, _), run in zip(jobs, runs, strict=True):
        out[name].append(run)
    return out


def run_seeds(train: Callable[..., TrainResult], env_id: str | Callable[[], gym.Env],
              total_steps: int, seeds: Sequence[int], eval_episodes: int = 20,
              **hyperparameters: Any) -> list[Run]:
    """Train once per seed (in this process) and evaluate each final greedy policy on
    ``eval_episodes`` episodes."""
    experiment = Experiment(train, env_id, total_steps, hyperparameters)
    return run_experiments({"": experiment}, seeds, eval_episodes=eval_episodes)[""]


def summarize(runs: Sequence[Run], threshold: float, total_steps: int,
              window: int = WINDOW) -> dict[str, Any]:
    """The comparison row of one algorithm: success count, steps to threshold, AUC, final return,
    wall and CPU time, each as a :class:`rlcourse.stats.Spread` across seeds (steps only over the
    seeds that got there)."""
    reached = [steps_to_threshold(r.result.history, threshold, window) for r in runs]
    got_there = [s for s in reached if s is not None]
    return {
        "seeds": len(runs),
        "reached": len(got_there),
        "steps_to_threshold": spread(got_there) if got_there else None,
        "auc": spread([area_under_curve(r.result.history, total_steps, window) for r in runs]),
        "final_return": spread([r.final_returns.mean() for r in runs]),
        "seconds": spread([r.seconds for r in runs]),
        "cpu_seconds": spread([r.cpu_seconds for r in runs]),
    }


def timed_history(run: Run, total_steps: int) -> list[tuple[float, float]]:
    """``run``'s history against CPU seconds instead of env steps: ``(t, episode_return)``.

    Assumes every one of the run's ``total_steps`` env steps cost the same time:
    ``t = steps · run.cpu_seconds / total_steps``.
    """
    if total_steps <= 0:
        raise ValueError(f"total_steps must be positive, got {total_steps}")
    return [(s * run.cpu_seconds / total_steps, r) for s, r in run.result.history]


def break_even_sample_cost(steps_a: float, compute_a: float, steps_b: float,
                           compute_b: float) -> float:
    r"""The cost of one real env step at which algorithms A and B reach a goal in equal time.

    A needs $N_A$ env steps to reach the goal and spends $c_A$ seconds of computation per step
    (its learning, plus the simulator's step when that was timed with it); a *real* step costs
    $e$ seconds more (a robot moving). Then

    $$T_A(e) = N_A\,(c_A + e),\qquad T_A(e^\ast) = T_B(e^\ast) \iff
      e^\ast = \frac{N_B c_B - N_A c_A}{N_A - N_B}.$$

    For $e > e^\ast$ the algorithm with fewer steps is faster, for $e < e^\ast$ the other.
    $e^\ast \le 0$: the one with fewer steps is faster at any cost; ``inf`` when
    $N_A = N_B$ (the one with less compute is always faster).
    """
    for name, value in {"steps_a": steps_a, "compute_a": compute_a, "steps_b": steps_b,
                        "compute_b": compute_b}.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value}")
    if steps_a == steps_b:
        return math.inf
    return (steps_b * compute_b - steps_a * compute_a) / (steps_a - steps_b)
