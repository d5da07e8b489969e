"""The figures of Chapter 7, The big picture (``book/07_big_picture.md``)."""

from __future__ import annotations

import numpy as np

from rlcourse import plots


def steps_and_time(by_steps: dict[str, list], by_time: dict[str, list], *, window: int = 20,
                   titles: tuple[str, str] = ("equal env steps", "equal compute time")):
    """Two panels of learning curves: against env steps (left) and CPU seconds (right).

    Both map a label to one history per seed: ``by_steps`` as ``[(env_steps, episode_return)]``,
    ``by_time`` as ``[(seconds, episode_return)]``.
    """
    with plots.figure(ncols=2, size=(10.4, 3.8)) as (fig, (left, right)):
        plots.learning_curves(by_steps, title=titles[0], window=window, ax=left)
        plots.learning_curves(by_time, title=titles[1], window=window, ax=right)
        right.set_xlabel("CPU seconds of training")
    return fig


def break_even(step_costs: np.ndarray, times: dict[str, np.ndarray], *, crossover: float,
               marks: dict[str, float]):
    """Time to reach a goal against the cost of one env step (log–log), one line per algorithm.

    ``times[label]`` holds the time to the goal for each cost in ``step_costs``; a dotted line
    marks the ``crossover`` cost, and ``marks`` names costs worth pointing at ("a 20 Hz robot").
    """
    with plots.figure(size=(6.4, 3.8)) as (fig, ax):
        for label, values in times.items():
            ax.loglog(step_costs, values, label=label)
        ax.axvline(crossover, color="black", ls=":", lw=1)
        ax.text(crossover, ax.get_ylim()[1], f" break-even\n {crossover * 1e3:.2g} ms/step",
                va="top", fontsize="small")
        for name, cost in marks.items():
            ax.axvline(cost, color="0.6", lw=1)
            ax.text(cost, ax.get_ylim()[0], f" {name}", rotation=90, va="bottom",
                    fontsize="small", color="0.35")
        ax.set_xlabel("seconds per env step spent outside the learner (simulator or robot)")
        ax.set_ylabel("seconds to reach the goal")
        ax.legend(loc="upper left")
    return fig


def discretization(n_actions: list[int], dqn_returns: np.ndarray, sac_returns: np.ndarray, *,
                   random_return: float, budget: int):
    """Final greedy return of a discretised DQN against its number of actions (log x), one dot
    per seed (``dqn_returns [settings, seeds]``), with SAC's seeds as a band."""
    dqn_returns = np.asarray(dqn_returns)
    with plots.figure() as (fig, ax):
        for i, n in enumerate(n_actions):
            ax.scatter(np.full(dqn_returns.shape[1], n), dqn_returns[i], color="tab:blue", s=18)
        ax.plot(n_actions, dqn_returns.mean(1), "-o", color="tab:blue",
                label=f"DQN, discretised ({dqn_returns.shape[1]} seeds, mean)")
        ax.axhspan(np.min(sac_returns), np.max(sac_returns), color="tab:orange", alpha=0.3,
                   label=f"SAC, continuous ({len(sac_returns)} seeds, min–max)")
        ax.axhline(random_return, color="0.4", ls="--", lw=1, label="uniformly random actions")
        ax.set_xscale("log")
        ax.set_xticks(n_actions, [str(n) for n in n_actions])
        ax.minorticks_off()
        ax.set_xlabel("number of discrete actions = bins^2")
        ax.set_ylabel("greedy return (20 episodes)")
        ax.set_title(f"ArmReach-v0 after {budget:,} env steps", fontsize="medium")
        ax.legend(fontsize="small")
    return fig


def interval_estimates(intervals: dict[str, dict[str, tuple[float, float, float]]]):
    """Point estimates with their confidence intervals, one panel per statistic.

    ``intervals[statistic][label] = (estimate, low, high)``, e.g. the IQM and the median of
    each agent's scores; a dot for the estimate, a bar for the interval.
    """
    with plots.figure(ncols=len(intervals), size=(3.4 * len(intervals), 2.6)) as (fig, axes):
        for ax, (statistic, by_label) in zip(np.atleast_1d(axes), intervals.items(), strict=True):
            labels = list(by_label)
            estimate, low, high = (np.array(v) for v in zip(*by_label.values(), strict=True))
            y = np.arange(len(labels))
            ax.errorbar(estimate, y, xerr=[estimate - low, high - estimate], fmt="o", capsize=4)
            ax.set_yticks(y, labels)
            ax.set_ylim(-0.5, len(labels) - 0.5)
            ax.set_xlabel(statistic)
    return fig


def performance_profiles(thresholds: np.ndarray,
                         profiles: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], *,
                         score: str = "normalised score"):
    """The fraction of runs scoring above each threshold, with its confidence band, one line per
    agent: ``profiles[label] = (fraction, low, high)``, each of ``thresholds``' shape."""
    with plots.figure(size=(6.4, 3.4)) as (fig, ax):
        for label, (fraction, low, high) in profiles.items():
            line, = ax.plot(thresholds, fraction, label=label)
            ax.fill_between(thresholds, low, high, alpha=0.2, color=line.get_color())
        ax.set_xlabel(f"threshold τ ({score})")
        ax.set_ylabel("fraction of runs with score > τ")
        ax.set_ylim(-0.02, 1.02)
        ax.legend()
    return fig
