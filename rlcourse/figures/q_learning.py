"""The figures of Chapter 1, Q-learning (``book/01_q_learning.md``)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from rlcourse import plots


def bellman_residuals(residuals: dict[str, np.ndarray], *, gamma: float | None = None):
    """Bellman residual ‖TQ_k − Q_k‖∞ against the iteration k (log scale), one line per label.

    With ``gamma``, a dashed γ^k line (scaled to the first residual) shows the contraction rate.
    """
    with plots.figure(size=(6.4, 3.4)) as (fig, ax):
        for label, values in residuals.items():
            ax.semilogy(np.arange(len(values)), values, label=label)
        if gamma is not None:
            first = next(iter(residuals.values()))
            k = np.arange(len(first))
            ax.semilogy(k, first[0] * gamma ** k, "k--", lw=1, label=f"$\\gamma^k$, γ = {gamma}")
        ax.set_xlabel("iteration k")
        ax.set_ylabel(r"$\|TQ_k - Q_k\|_\infty$")
        ax.legend()
    return fig


def td_errors(deltas: np.ndarray, pair_means: np.ndarray):
    """Histograms of single-transition TD errors and of their mean per (s, a) pair, under Q*."""
    with plots.figure(ncols=2, size=(8.4, 3.2)) as (fig, axes):
        axes[0].hist(deltas, bins=60, color="tab:blue")
        axes[0].set_title("one sampled transition: δ")
        axes[1].hist(pair_means, bins=30, color="tab:green")
        axes[1].set_title("mean δ per (s, a) pair")
        for ax in axes:
            ax.set_xlabel("TD error under Q*")
        axes[0].set_ylabel("count")
    return fig


def epsilon_schedules(steps: np.ndarray, schedules: dict[str, np.ndarray]):
    """ε against the training step, one line per schedule."""
    with plots.figure(size=(6.4, 3.0)) as (fig, ax):
        for label, values in schedules.items():
            ax.plot(steps, np.broadcast_to(values, steps.shape), label=label)
        ax.set_xlabel("training step")
        ax.set_ylabel("ε")
        ax.set_ylim(-0.03, 1.03)
        ax.legend(fontsize="small")
    return fig


def replay_correlation(stream: np.ndarray, batch: np.ndarray, *, feature: str):
    """Scatter of a feature of transition i against transition i + 1: the stream vs a batch."""
    with plots.figure(ncols=2, size=(8.4, 3.6), sharex=True, sharey=True) as (fig, axes):
        for ax, values, title in [(axes[0], stream, "consecutive transitions (as collected)"),
                                  (axes[1], batch, "neighbours in a replayed batch")]:
            r = np.corrcoef(values[:-1], values[1:])[0, 1]
            ax.scatter(values[:-1], values[1:], s=4, alpha=0.4)
            ax.set_title(f"{title}\ncorrelation {r:.2f}", fontsize="medium")
            ax.set_xlabel(f"{feature} of transition i")
        axes[0].set_ylabel(f"{feature} of transition i + 1")
    return fig


def target_lag(distances: dict[str, np.ndarray]):
    """‖θ − θ⁻‖ (online vs target parameters) against the gradient step, one line per scheme."""
    with plots.figure(size=(6.4, 3.0)) as (fig, ax):
        for label, values in distances.items():
            ax.plot(np.arange(1, len(values) + 1), values, label=label)
        ax.set_xlabel("gradient step")
        ax.set_ylabel(r"$\|\theta - \theta^-\|$")
        ax.legend()
    return fig


def cliff_paths(paths: dict[str, list[int]], shape: tuple[int, int] = (4, 12)):
    """Greedy paths on the CliffWalking grid (cliff in grey, start S, goal G), one colour each."""
    rows, cols = shape
    with plots.figure(size=(7.2, 2.8)) as (fig, ax):
        # Row 0 of the grid is drawn at the top: the cliff, row rows-1 between S and G, at y = 0.
        ax.add_patch(plt.Rectangle((0.5, -0.5), cols - 2, 1, color="0.6"))
        ax.text((cols - 1) / 2, 0, "cliff (−100)", ha="center", va="center", color="white")
        for (label, path), offset in zip(paths.items(), np.linspace(-0.12, 0.12, len(paths)),
                                         strict=True):
            r, c = np.divmod(np.asarray(path), cols)
            ax.plot(c + offset, rows - 1 - r + offset, "-o", ms=3,
                    label=f"{label} ({len(path) - 1} steps)")
        ax.text(0, 0, "S", ha="center", va="center", fontweight="bold")
        ax.text(cols - 1, 0, "G", ha="center", va="center", fontweight="bold")
        ax.set_xlim(-0.5, cols - 0.5)
        ax.set_ylim(-0.5, rows - 0.5)
        ax.set_xticks(range(cols))
        ax.set_yticks(range(rows))
        ax.grid(True, lw=0.5)
        ax.set_aspect("equal")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=len(paths))
    return fig


def maximization_bias(curves: dict[str, np.ndarray], *, optimal: float = 0.05, runs: int = 0):
    """Sutton & Barto's Figure 6.5: % of episodes that go left from A, against the episode."""
    with plots.figure(title=f"mean over {runs:,} runs" if runs else "") as (fig, ax):
        for label, values in curves.items():
            ax.plot(np.arange(1, len(values) + 1), 100 * values, label=label)
        ax.axhline(100 * optimal, color="k", ls="--", lw=1, label="optimal (ε/2)")
        ax.set_xlabel("episode")
        ax.set_ylabel("% left actions from A")
        ax.set_ylim(0, 100)
        ax.legend()
    return fig


def deadly_triad(value_errors: dict[str, np.ndarray]):
    """Baird's counterexample: the value error (log scale) against the update, one line per
    method — the median over seeds, the band from the lowest to the highest seed."""
    with plots.figure(size=(6.4, 3.2)) as (fig, ax):
        for label, runs in value_errors.items():
            steps = np.arange(runs.shape[1])
            line, = ax.plot(steps, np.median(runs, axis=0), label=label)
            ax.fill_between(steps, runs.min(axis=0), runs.max(axis=0), alpha=0.2,
                            color=line.get_color())
        ax.set_yscale("log")
        ax.set_xlabel("update (one transition of the behaviour policy)")
        ax.set_ylabel(r"value error $\|Xw - v_\pi\|_\mu$")
        ax.legend()
    return fig
