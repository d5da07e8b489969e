"""The figures of DDPG and TD3, the first page of Chapter 5 (``book/05_td3.md``)."""

from __future__ import annotations

import numpy as np

from rlcourse import plots


def td3_beside_sac(curves: dict[str, dict[str, list]]):
    """Learning curves of the agents on each env, one panel per env.

    ``curves`` maps an env's name to what :func:`rlcourse.plots.learning_curves` draws: a label
    (the agent) to a list of histories ``[(env_steps, return)]``, one per seed.
    """
    with plots.figure(ncols=len(curves), size=(5.2 * len(curves), 3.6),
                      squeeze=False) as (fig, axes):
        for ax, (env, agents) in zip(axes[0], curves.items(), strict=True):
            plots.learning_curves(agents, window=5, ax=ax)
            ax.set_title(env, fontsize=10)
    return fig


def ablation(values: dict[str, np.ndarray], *, ylabel: str, truth: float | None = None):
    """One value per seed for each variant of an agent (a dot each, the mean as a bar).

    ``values`` maps a variant's label to its values ``[seeds]``; ``truth``, if given, is drawn
    as a line (what an unbiased estimate would give).
    """
    with plots.figure(size=(6.4, 3.6)) as (fig, ax):
        for i, v in enumerate(values.values()):
            v = np.asarray(v, dtype=float)
            ax.bar(i, v.mean(), color="tab:blue", alpha=0.3)
            ax.plot(np.full(v.shape, i), v, "o", color="tab:blue", markersize=4)
        if truth is not None:
            ax.axhline(truth, color="black", linewidth=0.8, label="the true value")
            ax.legend(fontsize=8)
        ax.set_xticks(range(len(values)), list(values), rotation=15, fontsize=8)
        ax.set_ylabel(ylabel)
    return fig
