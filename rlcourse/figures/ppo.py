"""The figures of Chapter 4, PPO (``book/04_ppo.md``)."""

from __future__ import annotations

import numpy as np

from rlcourse import plots


def clip_objective(ratio, panels: dict[str, dict[str, np.ndarray]], clip_eps: float):
    """L^CLIP and r·A against r (top) and dL^CLIP/dr (bottom), one column per advantage sign.

    ``panels`` maps a title ("A = +1") to arrays over ``ratio``: ``objective`` (L^CLIP),
    ``unclipped`` (r·A) and ``gradient`` (autograd's dL^CLIP/dr). Where the gradient is exactly
    0 the range is shaded: there the clipped term is the min and the sample stops pushing.
    """
    ratio = np.asarray(ratio)
    with plots.figure(2, len(panels), size=(4.2 * len(panels), 5.2), sharex=True,
                      squeeze=False) as (fig, axes):
        for col, (title, p) in enumerate(panels.items()):
            top, bottom = axes[0, col], axes[1, col]
            zero = np.asarray(p["gradient"]) == 0.0
            for ax in (top, bottom):
                ax.fill_between(ratio, 0, 1, where=zero, transform=ax.get_xaxis_transform(),
                                color="tab:red", alpha=0.15, linewidth=0,
                                label="gradient exactly 0")
                for edge in (1 - clip_eps, 1 + clip_eps):
                    ax.axvline(edge, color="grey", linestyle=":", linewidth=1)
            top.plot(ratio, p["unclipped"], color="grey", linestyle="--", label=r"$r\,A$")
            top.plot(ratio, p["objective"], color="tab:blue", linewidth=2, label=r"$L^{CLIP}$")
            bottom.plot(ratio, p["gradient"], color="tab:orange", linewidth=2,
                        label=r"$\partial L^{CLIP}/\partial r$ (autograd)")
            top.set_title(title)
            top.set_ylabel("objective")
            bottom.set_ylabel("gradient")
            bottom.set_xlabel(r"probability ratio $r$")
            top.legend(loc="best", fontsize=8)
            bottom.legend(loc="best", fontsize=8)
    return fig


def importance_sampling(shifts, empirical, analytic, *, n_samples: int):
    """Variance of the importance-sampling estimate against the shift of q from p (log scale).

    ``empirical`` and ``analytic`` are the variances of the n-sample estimate at each shift.
    """
    with plots.figure() as (fig, ax):
        ax.semilogy(shifts, analytic, color="tab:blue", label="exact variance")
        ax.semilogy(shifts, empirical, "o", color="tab:orange",
                    label="measured over repeated estimates")
        ax.set_xlabel(r"shift $\mu$ of the sampling distribution $q = N(\mu, 1)$ from "
                      r"$p = N(0, 1)$")
        ax.set_ylabel(f"variance of the {n_samples}-sample estimate")
        ax.legend()
    return fig


def surrogate_gap(kl, true_gain, surrogate):
    """The true gain J(π) − J(π_old) and PPO's surrogate for a family of policies, against KL.

    The three arrays run over the same policies; ``kl`` is each one's KL(π_old ‖ π).
    """
    with plots.figure() as (fig, ax):
        ax.plot(kl, true_gain, color="tab:blue", linewidth=2,
                label=r"true gain $J(\pi) - J(\pi_{old})$")
        ax.plot(kl, surrogate, color="tab:orange", linestyle="--", linewidth=2,
                label=r"surrogate $L_{\pi_{old}}(\pi)$ (states of $\pi_{old}$)")
        ax.set_xlabel(r"KL($\pi_{old}\,\|\,\pi$), averaged over the states of $\pi_{old}$")
        ax.set_ylabel("improvement")
        ax.legend()
    return fig


def trust_region(runs: dict[str, dict], *, window: int = 20):
    """Two panels per run label: smoothed training return, and the KL of each update (log scale).

    ``runs`` maps a label to ``{"history": [(steps, return)], "update_steps": [...],
    "kl": [...]}``, as in ``TrainResult.history`` and ``TrainResult.info``.
    """
    with plots.figure(ncols=2, size=(10, 3.6)) as (fig, (left, right)):
        plots.learning_curves({label: [r["history"]] for label, r in runs.items()},
                              window=window, ax=left, title="return while training")
        floor = 1e-5
        for label, r in runs.items():
            right.semilogy(r["update_steps"], np.maximum(r["kl"], floor), label=label)
        right.set_xlabel("environment steps")
        right.set_ylabel(r"KL($\pi_{old}\,\|\,\pi$) after each update"
                         + f"\n(values < {floor:g} drawn at {floor:g})")
        right.set_title("how far each update moved the policy")
        right.legend()
    return fig


def epochs_sweep(epochs, *, kl, clip_fraction, returns, labels=("clipped",)):
    """KL, clip fraction and final return against the number of epochs per rollout.

    ``kl``, ``clip_fraction`` and ``returns`` are lists with one sequence per label (each as long
    as ``epochs``): the mean over training of each update's KL and clip fraction, and the final
    greedy return.
    """
    with plots.figure(ncols=3, size=(12, 3.4)) as (fig, axes):
        for k, label in enumerate(labels):
            axes[0].plot(epochs, kl[k], "o-", label=label)
            axes[1].plot(epochs, clip_fraction[k], "o-", label=label)
            axes[2].plot(epochs, returns[k], "o-", label=label)
        axes[0].set_yscale("log")
        for ax, name in zip(axes, ("mean KL(π_old ‖ π) per update", "mean clip fraction",
                                   "greedy return after training"), strict=True):
            ax.set_xscale("log")
            ax.set_xticks(epochs, [str(e) for e in epochs])
            ax.set_xlabel("epochs per rollout")
            ax.set_title(name)
        axes[0].legend()
    return fig


def kl_control(kl: dict[str, np.ndarray], improvement: dict[str, np.ndarray], *,
               trpo_kl: float, trpo_improvement: float, max_kl: float):
    """Mean KL from the old policy (left, log scale) and the surrogate's improvement (right) after
    each epoch on one batch, one line per label; TRPO's single step as a star at epoch 1, and the
    bound δ = ``max_kl`` as a dotted line.

    ``kl`` and ``improvement`` map a label to one value per epoch (the same labels, lengths).
    """
    with plots.figure(ncols=2, size=(10, 3.6)) as (fig, (left, right)):
        for label, values in kl.items():
            epochs = np.arange(1, len(values) + 1)
            left.semilogy(epochs, values, label=label)
            right.plot(epochs, improvement[label], label=label)
        left.semilogy([1], [trpo_kl], "k*", markersize=12, label="TRPO, one step")
        right.plot([1], [trpo_improvement], "k*", markersize=12, label="TRPO, one step")
        left.axhline(max_kl, color="grey", linestyle=":", label=rf"$\delta$ = {max_kl:g}")
        left.set_ylabel(r"mean KL($\pi_{old}\,\|\,\pi$) over the batch")
        right.set_ylabel(r"surrogate improvement $\hat E[r\hat A] - \hat E[\hat A]$")
        left.set_title("how far the policy moved")
        right.set_title("what it gained on the surrogate")
        for ax in (left, right):
            ax.set_xlabel("epochs on the batch")
            ax.legend(fontsize=8)
    return fig
