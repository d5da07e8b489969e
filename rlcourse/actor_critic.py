"""Actor-critic: TD residuals, generalised advantage estimation (GAE), the critic's loss, the
one-step actor-critic losses, and two agents built from them: A2C and the one-step actor-critic.

Rollouts are *time-major*: row ``t`` of a ``[T]`` or ``[T, N]`` tensor is step ``t`` of ``N``
vectorised environments. For every step the rollout stores the reward ``r_t``, the critic's
``V(s_t)``, the critic's ``V(s_{t+1})`` of the *real* next observation (for an episode that ended,
its final observation, not the first observation of the next episode), and two flags:
``terminated`` (the MDP reached a terminal state: nothing follows, V(s') counts as 0) and
``truncated`` (a time limit cut the episode: the state is not terminal, so we bootstrap from V(s')).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical

from rlcourse.core import (
    EnvId,
    Hyperparameters,
    TrainResult,
    clip_grad_norm_,
    configure,
    greedy,
    linear_schedule,
    mlp,
    seed_everything,
    torch_threads,
)
from rlcourse.policy_gradient import reinforce_loss
from rlcourse.rollout import Rollout, RolloutCollector, bootstrap_values, rollouts_for


def _check_rollout(**tensors: torch.Tensor) -> torch.Size:
    """The common shape ``[T]`` or ``[T, N]`` of the rollout tensors; ValueError otherwise."""
    shapes = {}
    for name, x in tensors.items():
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        shapes[name] = tuple(x.shape)
    first = next(iter(shapes.values()))
    if len(first) not in (1, 2) or any(s != first for s in shapes.values()):
        raise ValueError(f"rollout tensors must share one shape [T] or [T, N]; got {shapes}")
    return torch.Size(first)


def _check_unit(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must lie in [0, 1], got {value}")


def td_residuals(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                 terminated: torch.Tensor, gamma: float) -> torch.Tensor:
    r"""One-step TD residuals of a rollout.

    $$\delta_t = r_t + \gamma\, V(s_{t+1})\,(1 - \text{terminated}_t) - V(s_t)$$

    ``rewards``, ``values`` (V(s_t)), ``next_values`` (V(s_{t+1}) of the real next observation)
    and ``terminated`` (bool or 0/1) all have shape ``[T]`` or ``[T, N]``. A truncated step is not
    terminated, so it bootstraps from ``next_values``. Returns ``δ`` with that shape and the dtype
    of ``values``.
    """
    _check_rollout(rewards=rewards, values=values, next_values=next_values,
                   terminated=terminated)
    _check_unit("gamma", gamma)
    not_terminal = 1.0 - terminated.to(values.dtype)
    return rewards.to(values.dtype) + gamma * next_values * not_terminal - values


def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
        terminated: torch.Tensor, truncated: torch.Tensor, gamma: float,
        lam: float) -> torch.Tensor:
    r"""Generalised advantage estimates of a time-major rollout from vectorised envs.

    $$\delta_t = r_t + \gamma\, V(s_{t+1})\,(1 - \text{terminated}_t) - V(s_t)$$
    $$\hat A_t = \delta_t + \gamma\lambda\,(1 - \text{done}_t)\,\hat A_{t+1},
      \qquad \text{done}_t = \text{terminated}_t \lor \text{truncated}_t,
      \qquad \hat A_T = 0$$

    i.e. $\hat A_t = \sum_{l \ge 0} (\gamma\lambda)^l \delta_{t+l}$ summed up to the end of
    ``s_t``'s episode or of the rollout, whichever comes first.

    Shapes: ``rewards``, ``values`` (V(s_t)), ``next_values``, ``terminated``, ``truncated`` are
    ``[T]`` or ``[T, N]`` (N envs, time along dim 0). ``next_values[t]`` holds V(s_{t+1}) of the
    real next observation: at an episode end, V of the episode's *final* observation, not of the
    reset observation. The recursion resets at every episode end (terminated OR truncated); a
    truncated step bootstraps from V of its final observation, a terminated one does not. After the
    last row the rollout's future is summarised by ``next_values[T-1]`` alone.

    Returns the advantages, shape ``[T]`` or ``[T, N]``, dtype of ``values``. The critic's
    λ-return targets are ``returns = advantages + values``. Pass detached values (rollouts are
    collected under ``torch.no_grad()``): advantages are constants for the actor and the critic.
    """
    _check_rollout(rewards=rewards, values=values, next_values=next_values,
                   terminated=terminated, truncated=truncated)
    _check_unit("lam", lam)
    deltas = td_residuals(rewards, values, next_values, terminated, gamma)
    # A sample's future stops at its episode's end, whichever way the episode ended.
    carry = gamma * lam * (1.0 - (terminated.bool() | truncated.bool()).to(values.dtype))
    advantages = torch.empty_like(deltas)
    running = torch.zeros_like(deltas[0])
    for t in range(deltas.shape[0] - 1, -1, -1):  # backward: A_t needs A_{t+1}
        running = deltas[t] + carry[t] * running
        advantages[t] = running
    return advantages


def critic_loss(values: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    r"""Mean squared error of the critic against a fixed target.

    $$L_\text{critic} = \frac{1}{B}\sum_{i=1}^{B} \big(V_\phi(s_i) - \text{sg}[y_i]\big)^2$$

    where ``sg`` stops the gradient: the target ``y`` (a Monte Carlo return ``G_t``, a bootstrapped
    ``r + γV(s')`` or a λ-return ``Â_t + V(s_t)``) is treated as a constant, so the loss only
    moves ``V(s_i)`` towards it. ``values`` and ``targets`` have the same shape (any); returns a
    scalar.
    """
    if values.shape != targets.shape:
        raise ValueError(f"values {tuple(values.shape)} and targets {tuple(targets.shape)} must "
                         "have the same shape (broadcasting [B, 1] against [B] gives a wrong loss)")
    return (values - targets.detach()).pow(2).mean()


def actor_critic_losses(log_probs: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                        rewards: torch.Tensor, terminated: torch.Tensor,
                        gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The one-step actor-critic losses, with the two stop-gradients that make them correct.

    $$\delta_t = r_t + \gamma\,(1-d_t)\,V_\phi(s_{t+1}) - V_\phi(s_t)$$
    $$L_\text{actor}(\theta) = -\frac1B\sum_t \log\pi_\theta(a_t|s_t)\;\text{sg}[\delta_t],\qquad
      L_\text{critic}(\phi) = \frac1B\sum_t \big(V_\phi(s_t) - \text{sg}[r_t + \gamma(1-d_t)
      V_\phi(s_{t+1})]\big)^2$$

    ``sg`` stops the gradient: the advantage δ is a constant weight for the actor (its gradient
    reaches θ only through log π, never the critic), and the TD target is a constant for the
    critic (a semi-gradient: V(s_{t+1}) gets no gradient). Built from :func:`td_residuals`,
    :func:`rlcourse.policy_gradient.reinforce_loss` and :func:`critic_loss`. ``log_probs``,
    ``values`` (V(s_t)), ``next_values`` (V(s_{t+1})), ``rewards``, ``terminated`` (d): ``[B]``.
    Returns two scalars ``(actor_loss, critic_loss)``; chapter 6 (Q41) shows what each
    stop-gradient prevents.
    """
    deltas = td_residuals(rewards, values, next_values, terminated, gamma)
    return reinforce_loss(log_probs, deltas), critic_loss(values, deltas + values)


# ---- the agents ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class A2CConfig(Hyperparameters):
    """A2C's hyperparameters: Stable-Baselines3's A2C settings for CartPole (rl-zoo: 8 envs, 5
    steps, λ = 1, lr 7e-4, no entropy bonus) with Adam for RMSprop, and a critic that learns
    faster than the actor (``critic_learning_rate``)."""

    n_envs: int = 8
    """env copies stepped together"""
    n_steps: int = 5
    """steps of every env per rollout, one gradient step per rollout"""
    gamma: float = 0.99
    """discount γ"""
    lam: float = 1.0
    """GAE's λ"""
    learning_rate: float = 7e-4
    """Adam's learning rate for the actor"""
    critic_learning_rate: float = 3e-3
    """Adam's learning rate for the critic: its targets grow to about 1/(1 − γ) = 100 on CartPole
    and Adam moves each weight by about its learning rate per step, so at 7e-4 it lags far behind
    V^π and the advantages stay biased; 1e-2 learns faster at first but collapses more often"""
    anneal_lr: bool = True
    """both learning rates fall linearly to 0 over training"""
    vf_coef: float = 0.5
    """weight of the critic's loss"""
    ent_coef: float = 0.0
    """weight of the entropy bonus"""
    max_grad_norm: float = 0.5
    """gradients are clipped to this global norm"""
    hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths of the actor and of the critic (separate tanh MLPs)"""


def train_a2c(env_id: EnvId, total_steps: int, seed: int = 0, *,
              gae_fn: Callable[..., torch.Tensor] = gae,
              critic_loss_fn: Callable[..., torch.Tensor] = critic_loss,
              progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """Synchronous advantage actor-critic (A2C) on a discrete-action env; hyperparameters:
    :class:`A2CConfig`.

    ``n_envs`` copies of the env step together; every ``n_steps`` steps the rollout of
    ``n_steps × n_envs`` transitions gives advantages ``Â = gae_fn(...)`` (see :func:`gae`) and
    one gradient step on

        -mean(Â · log π(a|s)) + vf_coef · critic_loss_fn(V(s), Â + V(s)) − ent_coef · entropy

    with Adam, gradients clipped to ``max_grad_norm``. The run takes whole rollouts until
    ``total_steps``. ``result.act(obs)`` is the greedy action; ``result.model`` is
    ``{"actor", "critic"}``; ``result.info["wall_time"]`` is in seconds.
    """
    config = configure(A2CConfig, hyperparameters)
    start = time.perf_counter()
    seed_everything(seed)
    collector = RolloutCollector(env_id, config.n_envs, seed, who="train_a2c",
                                 actions=(gym.spaces.Discrete,), total_steps=total_steps,
                                 progress=progress)
    actor, critic = _actor_and_critic(collector, config.hidden)
    optimizer = torch.optim.Adam([{"params": actor.parameters()},
                                  {"params": critic.parameters(),
                                   "lr": config.critic_learning_rate}],
                                 lr=config.learning_rate, eps=1e-5)
    n_updates = rollouts_for(total_steps, config.n_envs, config.n_steps)
    base_rates = [group["lr"] for group in optimizer.param_groups]
    with torch_threads(1):
        for update in range(n_updates):
            _anneal(optimizer, base_rates, update, n_updates, config.anneal_lr)
            rollout = collector.collect(_sampler(actor), config.n_steps)
            obs, actions = torch.from_numpy(rollout.obs), torch.from_numpy(rollout.actions)
            values = critic(obs).squeeze(-1)  # [T, N], with gradient for the critic loss
            with torch.no_grad():  # advantages are constants for the actor and the critic
                next_values = bootstrap_values(values, rollout, lambda o: critic(o).squeeze(-1))
                advantages = gae_fn(torch.from_numpy(rollout.rewards), values.detach(),
                                    next_values, torch.from_numpy(rollout.terminated),
                                    torch.from_numpy(rollout.truncated), config.gamma,
                                    config.lam)
            log_pi = actor(obs).log_softmax(-1)  # [T, N, actions]
            log_probs = log_pi.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
            entropy = -(log_pi.exp() * log_pi).sum(-1).mean()
            loss = (-(advantages * log_probs).mean() - config.ent_coef * entropy
                    + config.vf_coef * critic_loss_fn(values, advantages + values.detach()))
            _gradient_step(optimizer, loss, actor, critic, config.max_grad_norm)
    collector.close()
    return TrainResult(act=greedy(actor), history=collector.history,
                       model={"actor": actor, "critic": critic},
                       info={"wall_time": time.perf_counter() - start}, config=config)


@dataclass(frozen=True)
class ActorCriticConfig(Hyperparameters):
    """The one-step actor-critic's hyperparameters. They learn CartPole-v1 in about 20k steps on
    every seed we tried: one-step TD advantages need a shorter horizon (γ = 0.98) and more
    frequent updates than A2C's GAE, and a small entropy bonus keeps an early run of positive
    advantages from collapsing the policy."""

    n_envs: int = 8
    """env copies stepped together"""
    n_steps: int = 4
    """steps of every env per rollout, one gradient step per rollout"""
    gamma: float = 0.98
    """discount γ"""
    learning_rate: float = 3e-3
    """Adam's learning rate, for the actor and the critic"""
    anneal_lr: bool = True
    """the learning rate falls linearly to 0 over training"""
    vf_coef: float = 0.5
    """weight of the critic's loss"""
    ent_coef: float = 0.01
    """weight of the entropy bonus"""
    max_grad_norm: float = 0.5
    """gradients are clipped to this global norm"""
    hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths of the actor and of the critic (separate tanh MLPs)"""


def train_actor_critic(env_id: EnvId, total_steps: int, seed: int = 0, *,
                       losses_fn: Callable[..., tuple[torch.Tensor, torch.Tensor]] =
                       actor_critic_losses,
                       progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """One-step actor-critic on a discrete-action env, whose losses ``losses_fn`` decides;
    hyperparameters: :class:`ActorCriticConfig`.

    Unlike :func:`train_a2c` (which computes advantages under ``no_grad``, so nothing there
    *can* leak), every value here reaches the losses with its graph: ``losses_fn(log π(a|s),
    V(s), V(s'), r, terminated, γ)`` on the flat batch of an ``n_steps × n_envs`` rollout
    decides what is detached (chapter 6, Q41). One Adam step on ``actor_loss + vf_coef ·
    critic_loss − ent_coef · entropy`` over the actor's and the critic's parameters. ``V(s')`` is
    V of the real next observation (the final one where an episode ended); ``terminated`` stops
    the bootstrap, truncation does not.

    ``result.act(obs)`` is the greedy action; ``result.model`` is ``{"actor", "critic"}``;
    ``result.info["start_values"]`` lists ``(env_steps, V(s_0), G_0)`` for every finished
    episode: the critic's value of the episode's first state (when it began) and the discounted
    return that followed; ``"td_bias"`` and ``"log_prob"`` list ``(env_steps, mean)`` of the TD
    residual δ and of log π(a|s) over each update's batch; ``"wall_time"`` in seconds.
    """
    config = configure(ActorCriticConfig, hyperparameters)
    start = time.perf_counter()
    seed_everything(seed)
    collector = RolloutCollector(env_id, config.n_envs, seed, who="train_actor_critic",
                                 actions=(gym.spaces.Discrete,), total_steps=total_steps,
                                 progress=progress)
    actor, critic = _actor_and_critic(collector, config.hidden)
    optimizer = torch.optim.Adam([*actor.parameters(), *critic.parameters()],
                                 lr=config.learning_rate, eps=1e-5)
    n_updates = rollouts_for(total_steps, config.n_envs, config.n_steps)
    base_rates = [group["lr"] for group in optimizer.param_groups]
    starts = _EpisodeStarts(critic, collector.obs, config.gamma)
    td_bias, mean_log_prob = [], []
    with torch_threads(1):
        for update in range(n_updates):
            _anneal(optimizer, base_rates, update, n_updates, config.anneal_lr)
            steps_before = collector.steps
            rollout = collector.collect(_sampler(actor), config.n_steps)
            starts.record(rollout, steps_before, collector.obs)
            # With graph: whatever losses_fn does not detach, the optimiser will move.
            dist = Categorical(logits=actor(torch.from_numpy(rollout.obs)))
            log_probs = dist.log_prob(torch.from_numpy(rollout.actions)).reshape(-1)
            values = critic(torch.from_numpy(rollout.obs)).reshape(-1)
            next_values = critic(torch.from_numpy(rollout.next_obs)).reshape(-1)
            rewards = torch.from_numpy(rollout.rewards).reshape(-1)
            terminated = torch.from_numpy(rollout.terminated).float().reshape(-1)
            a_loss, c_loss = losses_fn(log_probs, values, next_values, rewards, terminated,
                                       config.gamma)
            with torch.no_grad():
                deltas = td_residuals(rewards, values, next_values, terminated, config.gamma)
                td_bias.append((collector.steps, float(deltas.mean())))
                mean_log_prob.append((collector.steps, float(log_probs.mean())))
            loss = a_loss + config.vf_coef * c_loss - config.ent_coef * dist.entropy().mean()
            _gradient_step(optimizer, loss, actor, critic, config.max_grad_norm)
    collector.close()
    return TrainResult(act=greedy(actor), history=collector.history,
                       model={"actor": actor, "critic": critic},
                       info={"start_values": starts.log, "td_bias": td_bias,
                             "log_prob": mean_log_prob,
                             "wall_time": time.perf_counter() - start}, config=config)


def _actor_and_critic(collector: RolloutCollector,
                      hidden: tuple[int, ...]) -> tuple[nn.Sequential, nn.Sequential]:
    """Separate tanh MLPs: the actor's logits, the critic's V(s)."""
    obs_dim = collector.observation_space.shape[0]
    return (mlp([obs_dim, *hidden, int(collector.action_space.n)]),
            mlp([obs_dim, *hidden, 1]))


def _sampler(actor: nn.Sequential) -> Callable[[np.ndarray, int], np.ndarray]:
    """The stochastic policy as the collector calls it: actions sampled from softmax(logits)."""

    @torch.no_grad()  # multinomial: a Categorical per step costs more than the net
    def explore(obs: np.ndarray, steps: int) -> np.ndarray:
        return torch.multinomial(actor(torch.from_numpy(obs)).softmax(-1), 1).squeeze(-1).numpy()

    return explore


def _anneal(optimizer: torch.optim.Optimizer, base_rates: list[float], update: int,
            n_updates: int, anneal: bool) -> None:
    """Every group's learning rate for update number ``update`` (from 0): falling linearly from
    its base rate to 0 over ``n_updates`` updates, or the base rate without ``anneal``."""
    for group, rate in zip(optimizer.param_groups, base_rates, strict=True):
        group["lr"] = linear_schedule(update, rate, 0.0, n_updates) if anneal else rate


def _gradient_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, actor: nn.Module,
                   critic: nn.Module, max_grad_norm: float) -> None:
    optimizer.zero_grad()
    loss.backward()
    clip_grad_norm_([*actor.parameters(), *critic.parameters()], max_grad_norm)
    optimizer.step()


class _EpisodeStarts:
    """``(env_steps, V(s_0), G_0)`` of every finished episode: the critic's value of its first
    state when it began, and the discounted return that followed (chapter 6's check that the
    critic learns V^π)."""

    def __init__(self, critic: nn.Sequential, first_obs: np.ndarray, gamma: float):
        self.critic, self.gamma = critic, gamma
        self.value = self._values(first_obs)
        self.discounted, self.discount = np.zeros(len(first_obs)), np.ones(len(first_obs))
        self.log: list[tuple[int, float, float]] = []

    @torch.no_grad()
    def _values(self, obs: np.ndarray) -> np.ndarray:
        return self.critic(torch.from_numpy(obs)).squeeze(-1).numpy().copy()

    def record(self, rollout: Rollout, steps_before: int, obs_after: np.ndarray) -> None:
        """Account for a rollout, with the critic that was current while it was collected."""
        n_envs = rollout.rewards.shape[1]
        for t in range(len(rollout)):
            self.discounted += self.discount * rollout.rewards[t]
            self.discount *= self.gamma
            ended = np.flatnonzero(rollout.ended[t])
            if not len(ended):
                continue
            first_obs = rollout.obs[t + 1] if t + 1 < len(rollout) else obs_after
            new_values = self._values(first_obs[ended])
            for j, i in enumerate(ended):
                self.log.append((steps_before + (t + 1) * n_envs, float(self.value[i]),
                                 float(self.discounted[i])))
                self.value[i], self.discounted[i], self.discount[i] = new_values[j], 0.0, 1.0


# ---- a small episodic MDP with known values (the book's bias–variance experiments) --------------
# P and R follow rlcourse.mdp's convention (built by mdp.random_episodic_mdp, solved exactly by
# mdp.policy_evaluation); these sample it and compute what GAE should give on it.


def sample_rollouts(P: np.ndarray, R: np.ndarray, pi: np.ndarray, start: int, T: int, N: int,
                    *, reward_std: float, seed: int,
                    first_action: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """``N`` time-major rollouts of ``T`` steps (float64 / long / bool tensors ``[T, N]``).

    Every rollout starts in ``start``; an episode that ends restarts there (like a vector env's
    autoreset). Rewards are ``R[s, a]`` plus Gaussian noise of std ``reward_std``. The first
    action is drawn from ``pi`` unless ``first_action [N]`` fixes it. Keys: ``states``,
    ``actions``, ``rewards``, ``next_states`` (``S`` after a termination), ``terminated``.
    """
    rng = np.random.default_rng(seed)
    n_states = len(R)
    # Inverse-CDF sampling; the extra outcome n_states of the next-state draw is "terminated".
    next_cdf = np.concatenate([P, (1.0 - P.sum(-1, keepdims=True))], -1).cumsum(-1)
    pi_cdf = pi.cumsum(-1)
    out = {k: np.empty((T, N), dtype=int) for k in ("states", "actions", "next_states")}
    out["rewards"] = np.empty((T, N))
    s = np.full(N, start)
    for t in range(T):
        a = (rng.random((N, 1)) > pi_cdf[s]).sum(-1).clip(max=pi.shape[1] - 1)
        if t == 0 and first_action is not None:
            a = np.asarray(first_action)
        nxt = (rng.random((N, 1)) > next_cdf[s, a]).sum(-1).clip(max=n_states)
        out["states"][t], out["actions"][t], out["next_states"][t] = s, a, nxt
        out["rewards"][t] = R[s, a] + reward_std * rng.normal(size=N)
        s = np.where(nxt == n_states, start, nxt)
    rollout = {k: torch.from_numpy(v) for k, v in out.items()}
    rollout["terminated"] = rollout["next_states"] == n_states
    return rollout


def expected_gae(P: np.ndarray, R: np.ndarray, pi: np.ndarray, v_hat: np.ndarray, gamma: float,
                 lam: float, start: int, T: int) -> np.ndarray:
    r"""Exact $\mathbb{E}[\hat A_0 \mid s_0 = \text{start}, a_0 = a]$ for every action: ``[A]``.

    The GAE of :func:`gae` at the first step of a ``T``-step rollout with critic ``v_hat [S]``:

    $$\mathbb{E}[\hat A_0] = \sum_{l=0}^{T-1} (\gamma\lambda)^l\,
      \sum_{s,a} d_l(s,a)\Big(R(s,a) + \gamma \sum_{s'} P(s'|s,a)\,\hat V(s') - \hat V(s)\Big)$$

    with $d_l(s,a)$ the probability that the first episode is still running at step ``l`` in
    ``(s, a)`` (the recursion stops at the episode's end).
    """
    n_actions = R.shape[1]
    expected_delta = R + gamma * P @ v_hat - v_hat[:, None]  # E[δ | s, a], [S, A]
    d = np.zeros((n_actions, *R.shape))  # d[a0, s, a]
    d[np.arange(n_actions), start, np.arange(n_actions)] = 1.0
    total = np.zeros(n_actions)
    for step in range(T):
        total += (gamma * lam) ** step * (d * expected_delta).sum((1, 2))
        d = np.einsum("bsa,sat->bt", d, P)[:, :, None] * pi[None]
    return total


def fit_tabular_critic(P: np.ndarray, R: np.ndarray, pi: np.ndarray, gamma: float, *,
                       steps: int, batch: int = 64, learning_rate: float = 0.05,
                       reward_std: float = 0.0, seed: int = 0,
                       loss_fn: Callable[..., torch.Tensor] = critic_loss) -> np.ndarray:
    r"""A tabular critic ``V [S]`` fitted by SGD on ``loss_fn(V(s), r + γ(1 − term) V(s'))``.

    Each step draws ``batch`` states uniformly, ``a ~ π``, ``r = R(s,a) + noise`` and ``s' ~ P``,
    and descends the loss. With :func:`critic_loss` (detached target: the semi-gradient) this is
    TD(0), whose fixed point is ``V^π``; a loss that lets the gradient flow into the target
    minimises the squared TD error instead, a different point in a stochastic MDP.
    """
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    n_states = len(R)
    next_cdf = np.concatenate([P, (1.0 - P.sum(-1, keepdims=True))], -1).cumsum(-1)
    v = torch.zeros(n_states + 1, dtype=torch.float64, requires_grad=True)  # v[S]: terminal
    optimizer = torch.optim.SGD([v], lr=learning_rate)
    for _ in range(steps):
        s = rng.integers(n_states, size=batch)
        a = (rng.random((batch, 1)) > pi.cumsum(-1)[s]).sum(-1).clip(max=pi.shape[1] - 1)
        nxt = (rng.random((batch, 1)) > next_cdf[s, a]).sum(-1).clip(max=n_states)
        r = torch.from_numpy(R[s, a] + reward_std * rng.normal(size=batch))
        not_terminal = torch.from_numpy(nxt != n_states).double()
        target = r + gamma * not_terminal * v[torch.from_numpy(nxt)]
        loss = loss_fn(v[torch.from_numpy(s)], target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return v.detach()[:n_states].numpy()
