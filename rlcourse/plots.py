"""Every figure of the book, one function each, so that a chapter stays prose plus one call.

Functions take data (arrays, histories) and return the matplotlib ``Figure``; they never
train or compute the thing they show.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

# ---- shared ------------------------------------------------------------------------------------


def learning_curves(curves: dict[str, list[list[tuple[int, float]]]], *, title: str = "",
                    window: int = 20, ax=None):
    """Mean ± spread (min–max over seeds) of smoothed episode returns against env steps.

    ``curves`` maps a label to a list of histories (one per seed), each ``[(env_steps, return)]``.
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
    else:
        fig = ax.figure
    for label, histories in curves.items():
        grid_end = min(h[-1][0] for h in histories if h)
        grid = np.linspace(0, grid_end, 200)
        rows = []
        for h in histories:
            steps = np.array([s for s, _ in h], dtype=float)
            rets = np.array([r for _, r in h], dtype=float)
            kernel = np.ones(min(window, len(rets))) / min(window, len(rets))
            smooth = np.convolve(rets, kernel, mode="valid")
            rows.append(np.interp(grid, steps[len(steps) - len(smooth):], smooth))
        rows = np.array(rows)
        (line,) = ax.plot(grid, rows.mean(0), label=f"{label} ({len(histories)} seeds)")
        ax.fill_between(grid, rows.min(0), rows.max(0), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"episode return (moving mean of {window})")
    if title:
        ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return fig


# ---- chapter 1: q_learning ---------------------------------------------------------------------

# ---- chapter 2: policy_gradient ----------------------------------------------------------------

# ---- chapter 3: actor_critic -------------------------------------------------------------------

# ---- chapter 4: ppo ----------------------------------------------------------------------------

# ---- chapter 5: sac ----------------------------------------------------------------------------

# ---- chapter 6: gradient_flow ------------------------------------------------------------------

# ---- chapter 7: big_picture --------------------------------------------------------------------
