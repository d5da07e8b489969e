"""Comparisons of whole training runs: the measurements behind Chapter 7's answers.

Every agent returns ``history``, a list of ``(env_steps, episode_return)`` in training order.
These functions turn histories into the numbers a comparison needs — steps to a return
threshold, the area under the learning curve, the spread across seeds — and run an agent over
several seeds with its wall time recorded.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rlcourse.core import TrainResult, evaluate

History = Sequence[tuple[int, float]]


def moving_mean(history: History, window: int = 20) -> tuple[np.ndarray, np.ndarray]:
    r"""Steps and the mean of the last ``window`` episode returns, one value per episode.

    $$\bar G_k = \frac{1}{w_k}\sum_{j=k-w_k+1}^{k} G_j, \qquad w_k = \min(w, k)$$

    Returns two arrays of shape ``[episodes]``: the env step at which episode ``k`` ended, and
    $\bar G_k$ (the first episodes average over as many as there are).
    """
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")
    steps = np.array([s for s, _ in history], dtype=float)
    returns = np.array([r for _, r in history], dtype=float)
    cumulative = np.concatenate([[0.0], np.cumsum(returns)])
    k = np.arange(1, len(returns) + 1)
    width = np.minimum(k, window)
    return steps, (cumulative[k] - cumulative[k - width]) / width


def steps_to_threshold(history: History, threshold: float, window: int = 20) -> int | None:
    """The env step at which the mean of the last ``window`` training returns first reaches
    ``threshold``, or ``None`` if it never does. Only full windows count."""
    steps, mean = moving_mean(history, window)
    reached = np.nonzero(mean[window - 1:] >= threshold)[0]
    return int(steps[window - 1 + reached[0]]) if reached.size else None


def area_under_curve(history: History, total_steps: int, window: int = 20) -> float:
    r"""Average of the smoothed learning curve over ``[0, total_steps]`` (return units).

    $$\text{AUC} = \frac{1}{T}\int_0^T \bar G(t)\,dt$$

    with $\bar G(t)$ the moving mean, held constant between episode ends (and at its first value
    before the first episode ended). A run that learns sooner has a larger AUC at the same final
    return: it measures sample efficiency and final performance at once.
    """
    if total_steps <= 0:
        raise ValueError(f"total_steps must be positive, got {total_steps}")
    steps, mean = moving_mean(history, window)
    if steps.size == 0:
        raise ValueError("the history is empty: no episode finished during training")
    # After episode k ends, the curve holds its mean until the next episode ends (and the last
    # one until the end of training); before the first episode it takes the first value.
    edges = np.clip(np.concatenate([[0.0], steps, [total_steps]]), 0, total_steps)
    values = np.concatenate([mean[:1], mean])
    return float((np.diff(edges) * values).sum() / total_steps)


@dataclass
class Spread:
    """Summary of one measurement across seeds."""

    mean: float
    std: float
    min: float
    median: float
    max: float
    n: int

    def __str__(self) -> str:
        return f"{self.median:.4g} (min {self.min:.4g}, max {self.max:.4g}, n={self.n})"


def spread(values: Sequence[float]) -> Spread:
    """Mean, standard deviation, min, median and max of finite ``values`` (NaN-free input)."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        raise ValueError("spread of no values")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"spread needs finite values, got {x.tolist()}")
    return Spread(float(x.mean()), float(x.std()), float(x.min()), float(np.median(x)),
                  float(x.max()), int(x.size))


@dataclass
class Run:
    """One training run: its result, wall time and final greedy evaluation."""

    seed: int
    result: TrainResult
    seconds: float
    final_returns: np.ndarray


def run_seeds(train: Callable[..., TrainResult], env_id: str, total_steps: int,
              seeds: Sequence[int], eval_episodes: int = 20, **hyperparameters: Any) -> list[Run]:
    """Train once per seed and evaluate each final greedy policy on ``eval_episodes`` episodes."""
    runs = []
    for seed in seeds:
        start = time.perf_counter()
        result = train(env_id, total_steps, seed=seed, **hyperparameters)
        seconds = time.perf_counter() - start
        runs.append(Run(seed, result, seconds,
                        evaluate(env_id, result.act, episodes=eval_episodes)))
    return runs


def summarize(runs: Sequence[Run], threshold: float, total_steps: int,
              window: int = 20) -> dict[str, Any]:
    """The comparison row of one algorithm: success count, steps to threshold, AUC, final return
    and wall time, each as a :class:`Spread` across seeds (steps only over seeds that got there)."""
    reached = [steps_to_threshold(r.result.history, threshold, window) for r in runs]
    got_there = [s for s in reached if s is not None]
    return {
        "seeds": len(runs),
        "reached": len(got_there),
        "steps_to_threshold": spread(got_there) if got_there else None,
        "auc": spread([area_under_curve(r.result.history, total_steps, window) for r in runs]),
        "final_return": spread([r.final_returns.mean() for r in runs]),
        "seconds": spread([r.seconds for r in runs]),
    }
