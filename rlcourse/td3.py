r"""TD3 (Twin Delayed DDPG): the deterministic policy gradient with three fixes against an
overestimating critic — clipped double Q-learning, target policy smoothing and delayed actor
updates — and an agent for continuous-action Gymnasium envs. DDPG is this agent with the three
fixes switched off (``TD3Config(twin_critics=False, target_noise=0.0, policy_delay=1)``); the
course keeps no separate DDPG agent.

Shapes: a batch of ``B`` states of dimension ``o``, actions of dimension ``d`` in the unit box
:math:`[-1, 1]^d` (the agent rescales them to the env's bounds). The actor maps ``[B, o]`` to
``[B, d]``; the critic ``(obs, action)`` to ``[n, B]``, one row per critic (``sac.TwinQ``'s
convention); rewards and done flags are ``[B]``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rlcourse.core import (
    EnvId,
    Hyperparameters,
    TrainResult,
    check_same_shape,
    configure,
    mlp,
    seed_everything,
    torch_threads,
)
from rlcourse.q_learning import soft_update
from rlcourse.replay import Batch, ReplayBuffer, store
from rlcourse.rollout import RolloutCollector
from rlcourse.sac import TwinQ, frozen, twin_critic_loss


def _check_finite(**tensors: torch.Tensor) -> None:
    for name, x in tensors.items():
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} holds NaN or infinite values")


def td3_target(reward: torch.Tensor, done: torch.Tensor, next_obs: torch.Tensor,
               model: Mapping[str, Any], noise: torch.Tensor, noise_clip: float,
               gamma: float) -> torch.Tensor:
    r"""TD3's Bellman target: the target actor's action, smoothed, scored by the smaller critic.

    $$\tilde a' = \operatorname{clip}\big(\bar\mu(s') + \operatorname{clip}(\epsilon, -c, c),
      -1, 1\big),\qquad
      y = r + \gamma\,(1 - d)\,\min_k \bar Q_k(s', \tilde a')$$

    :math:`\bar\mu` is ``model["target_actor"]``, :math:`\bar Q` ``model["target_critic"]``
    (the target networks, never the online ones). ``noise`` (ε, already scaled by the smoothing
    σ) is clipped to ±``noise_clip`` (:math:`c`)
    so the target looks at actions *near* :math:`\bar\mu(s')`, not anywhere; the sum is clipped
    to the action bounds, where the critic was trained. The minimum runs over the rows
    the target critic returns: two rows give clipped double Q, one row (critic 1 alone) the
    single-critic target of DDPG. ``done`` (:math:`d`) is 1 only where the episode *terminated*;
    a truncation still bootstraps. The target is returned detached.
    ``model``: ``{"target_actor", "target_critic", ...}`` (``TrainResult.model``);
    ``reward``, ``done`` ``[B]``; ``next_obs`` ``[B, o]``; ``noise`` ``[B, d]``; returns ``[B]``.
    """
    check_same_shape(reward=reward, done=done)
    if noise_clip < 0:
        raise ValueError(f"noise_clip must be >= 0, got {noise_clip}")
    _check_finite(reward=reward, next_obs=next_obs, noise=noise)
    with torch.no_grad():
        action = model["target_actor"](next_obs)
        check_same_shape(target_action=action, noise=noise)
        smoothed = (action + noise.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)
        next_q = model["target_critic"](next_obs, smoothed)
        if next_q.dim() != 2 or next_q.shape[1] != reward.shape[0]:
            raise ValueError(f"target_critic must return [n_critics, B] = [n, {reward.shape[0]}]"
                             f", got shape {tuple(next_q.shape)}")
        return reward + gamma * (1.0 - done) * next_q.min(dim=0).values


def deterministic_actor_loss(model: Mapping[str, Any], obs: torch.Tensor) -> torch.Tensor:
    r"""The deterministic policy gradient as a loss: climb critic 1 along the actor's action.

    $$L_\mu(\theta) = -\frac1B\sum_j Q_1\big(s_j, \mu_\theta(s_j)\big),\qquad
      \nabla_\theta L_\mu = -\frac1B\sum_j \nabla_a Q_1(s_j, a)\big|_{a=\mu_\theta(s_j)}
      \nabla_\theta\mu_\theta(s_j)$$

    Critic 1 alone, by TD3's design: the pessimism lives in the target, and the actor follows
    the critic that is regressed on it (SAC's actor takes the minimum of both instead; either
    works). The online actor and critic (``model["actor"]``, ``model["critic"]``), not the
    targets. The caller freezes the critic (:func:`rlcourse.sac.frozen`) so that this loss moves
    the actor only. ``obs`` ``[B, o]``; returns a scalar.
    """
    return -model["critic"](obs, model["actor"](obs))[0].mean()


class DeterministicActor(nn.Module):
    """An MLP from the observation to an action in :math:`(-1, 1)^d` (tanh output)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp([obs_dim, *hidden, act_dim], nn.ReLU)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


def deterministic_policy(actor: nn.Module, env_action: Callable[[np.ndarray], np.ndarray]
                         ) -> Callable[[Any], np.ndarray]:
    """``act(obs)``: the actor's action μ(s) without exploration noise, rescaled by
    ``env_action`` from the unit box to the env's bounds (``RolloutCollector.env_action``)."""

    @torch.inference_mode()
    def act(observation: Any) -> np.ndarray:
        return env_action(actor(torch.as_tensor(observation, dtype=torch.float32)).numpy())

    return act


# ---- the agent ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TD3Config(Hyperparameters):
    """TD3's hyperparameters: the paper's (Fujimoto et al., 2018) noise, clip and delay, with
    the networks, learning rate, batch and τ of this course's SAC (:class:`rlcourse.sac.SACConfig`)
    so that the two agents compare on equal terms. Noise scales are in the unit action box.
    """

    hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths of the actor and of each critic (ReLU MLPs)"""
    learning_rate: float = 1e-3
    """Adam's learning rate, for the actor and the critics"""
    batch_size: int = 256
    """transitions per minibatch, drawn uniformly from the replay buffer"""
    buffer_size: int = 1_000_000
    """capacity of the replay buffer"""
    gamma: float = 0.99
    """discount γ"""
    tau: float = 0.005
    """Polyak averaging rate of the target actor and critics, after every actor update"""
    learning_starts: int = 100
    """env steps of uniformly random actions before the first update"""
    updates_per_step: int = 1
    """critic updates per env step (the update-to-data ratio)"""
    exploration_noise: float = 0.1
    """σ of the Gaussian noise added to μ(s) when acting in the env (then clipped to the box)"""
    twin_critics: bool = True
    """fix 1, clipped double Q: the target takes the smaller of two critics; False: critic 1"""
    target_noise: float = 0.2
    """fix 2, target policy smoothing: σ of the noise on the target action; 0 switches it off"""
    noise_clip: float = 0.5
    """the smoothing noise is clipped to ±noise_clip before it is added"""
    policy_delay: int = 2
    """fix 3, delayed updates: the actor and targets move once per policy_delay critic updates"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.batch_size < 1 or self.updates_per_step < 1 or self.learning_starts < 0:
            raise ValueError(f"need batch_size, updates_per_step >= 1 and learning_starts >= 0; "
                             f"got batch_size={self.batch_size}, "
                             f"updates_per_step={self.updates_per_step}, "
                             f"learning_starts={self.learning_starts}")
        if not (isinstance(self.policy_delay, int) and self.policy_delay >= 1):
            raise ValueError(f"policy_delay must be an integer >= 1, got {self.policy_delay!r}")
        for name in ("exploration_noise", "target_noise", "noise_clip"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")


DDPG = {"twin_critics": False, "target_noise": 0.0, "policy_delay": 1}
"""The hyperparameters that turn TD3 into DDPG: ``train_td3(..., **DDPG)``."""

_LOGGED = ("q", "critic_loss")  # what train_td3 logs of a critic update


class TD3Rules(NamedTuple):
    """The learner's rules an update is built from (the references by default)."""

    target_fn: Callable[..., torch.Tensor]
    actor_loss_fn: Callable[..., torch.Tensor]


def train_td3(env_id: EnvId, total_steps: int, seed: int = 0, *,
              target_fn: Callable[..., torch.Tensor] = td3_target,
              actor_loss_fn: Callable[..., torch.Tensor] = deterministic_actor_loss,
              callback: Callable[[int, dict[str, Any]], None] | None = None,
              callback_every: int = 1000, log_every: int = 100,
              progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    r"""TD3 on a Box-action env; hyperparameters: :class:`TD3Config` (DDPG: ``**DDPG``).

    One env step with :math:`a = \operatorname{clip}(\mu(s) + \mathcal N(0, \sigma^2), -1, 1)`,
    then ``updates_per_step`` critic updates on minibatches of the replay buffer
    (:class:`rlcourse.replay.ReplayBuffer`), after ``learning_starts`` steps of uniformly random
    actions. Every ``policy_delay``-th critic update also takes an actor step and moves the
    target actor and critics by Polyak averaging (``q_learning.soft_update``). ``d`` is
    *terminated*: truncated episodes bootstrap. Separate Adam optimisers for actor and critics;
    the critics are :func:`rlcourse.sac.frozen` in the actor's loss.

    ``result.act(obs)`` is :math:`\mu(s)` rescaled (:func:`deterministic_policy`);
    ``result.model`` is ``{"actor", "critic", "target_actor", "target_critic"}`` (the critic is
    a two-member :class:`rlcourse.sac.TwinQ` even when ``twin_critics`` is off: the target then
    reads critic 1 only, and critic 2 trains unused); ``result.info`` has, every ``log_every``
    critic updates, ``"update_steps"``, ``"q"`` (mean :math:`Q_1(s,a)` on the minibatch),
    ``"critic_loss"``; ``"actor_updates"``, the number of actor steps; and ``"wall_time"``.
    ``callback(steps, model)`` runs every ``callback_every`` env steps (for diagnostics).
    """
    config = configure(TD3Config, hyperparameters)
    rules = TD3Rules(target_fn, actor_loss_fn)
    if total_steps < 1:
        raise ValueError(f"total_steps must be at least 1, got {total_steps}")
    start = time.perf_counter()
    rng = seed_everything(seed)
    collector = RolloutCollector(env_id, 1, seed, who="train_td3", actions=(gym.spaces.Box,),
                                 total_steps=total_steps, progress=progress, unit_actions=True)
    space = collector.action_space
    model = _networks(collector.observation_space.shape[0], space.shape[0], config)
    actor_optimizer = torch.optim.Adam(model["actor"].parameters(), lr=config.learning_rate)
    critic_optimizer = torch.optim.Adam(model["critic"].parameters(), lr=config.learning_rate)
    # The buffer shares the agent's generator: warm-up actions, exploration and minibatches.
    buffer = ReplayBuffer(min(config.buffer_size, total_steps), collector.observation_space.shape,
                          seed=rng, action_shape=space.shape, action_dtype=torch.float32)
    info: dict[str, Any] = {k: [] for k in ("update_steps", *_LOGGED)}

    def explore(obs: np.ndarray, steps: int) -> np.ndarray:
        if steps < config.learning_starts:  # uniformly random actions fill the buffer first
            return rng.uniform(-1.0, 1.0, space.shape).astype(np.float32)[None]
        with torch.no_grad():
            action = model["actor"](torch.from_numpy(obs[0])).numpy()
        noise = rng.normal(0.0, config.exploration_noise, space.shape)
        return np.clip(action + noise, -1.0, 1.0).astype(np.float32)[None]

    updates = actor_updates = 0
    with torch_threads(1):
        while collector.steps < total_steps:
            store(buffer, collector.collect(explore, 1))
            for _ in range(config.updates_per_step if collector.steps > config.learning_starts
                           else 0):
                updates += 1
                delayed = updates % config.policy_delay == 0
                logged = _update(buffer.sample(config.batch_size), model, actor_optimizer,
                                 critic_optimizer, rules, config, update_actor=delayed)
                actor_updates += delayed
                if (updates - 1) % log_every == 0:
                    info["update_steps"].append(collector.steps)
                    for key, value in zip(_LOGGED, logged, strict=True):
                        info[key].append(float(value))
            if callback is not None and collector.steps % callback_every == 0:
                callback(collector.steps, model)
    collector.close()
    info["actor_updates"] = actor_updates
    info["wall_time"] = time.perf_counter() - start
    return TrainResult(act=deterministic_policy(model["actor"], collector.env_action),
                       history=collector.history, model=model, info=info, config=config)


def _networks(obs_dim: int, act_dim: int, config: TD3Config) -> dict[str, Any]:
    """The actor, the twin critics and their target copies (no gradient)."""
    actor = DeterministicActor(obs_dim, act_dim, config.hidden)  # first: torch's seed order
    critic = TwinQ(obs_dim, act_dim, config.hidden)
    target_actor = DeterministicActor(obs_dim, act_dim, config.hidden)
    target_critic = TwinQ(obs_dim, act_dim, config.hidden)
    for target, online in ((target_actor, actor), (target_critic, critic)):
        target.load_state_dict(online.state_dict())
        target.requires_grad_(False)
    return {"actor": actor, "critic": critic, "target_actor": target_actor,
            "target_critic": target_critic}


def _update(batch: Batch, model: dict[str, Any], actor_optimizer: torch.optim.Optimizer,
            critic_optimizer: torch.optim.Optimizer, rules: TD3Rules, config: TD3Config, *,
            update_actor: bool) -> tuple[torch.Tensor, torch.Tensor]:
    r"""One critic update on a minibatch, and, if ``update_actor``, an actor step and the
    Polyak step of both targets; returns mean Q1(s, a) and the critics' loss.

    1. the target, ``target_fn(r, d, s', model, ε, noise_clip, γ)`` with
       :math:`\varepsilon \sim \mathcal N(0, \sigma_\text{target}^2)`; when ``twin_critics``
       is off, the model it sees has a target critic that returns critic 1 alone;
    2. both critics regress on it (``sac.twin_critic_loss``);
    3. every ``policy_delay`` updates, ``actor_loss_fn(model, s)`` with the critics frozen, then
       the targets follow with ``tau``.
    """
    actor, critic = model["actor"], model["critic"]
    s, a, r, s2, d = batch
    networks = model
    if not config.twin_critics:  # DDPG's target: the target critic 1 alone
        def critic_1(obs, action, both=model["target_critic"]):
            return both(obs, action)[:1]
        networks = {**model, "target_critic": critic_1}
    noise = config.target_noise * torch.randn_like(a)
    y = rules.target_fn(r, d, s2, networks, noise, config.noise_clip, config.gamma).detach()
    q = critic(s, a)
    critic_loss = twin_critic_loss(q[0], q[1], y)
    critic_optimizer.zero_grad(set_to_none=True)
    critic_loss.backward()
    critic_optimizer.step()
    if update_actor:
        with frozen(critic):  # the actor's loss moves the actor, not the critics
            loss = rules.actor_loss_fn(model, s)
        actor_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        actor_optimizer.step()
        soft_update(model["target_actor"], actor, config.tau)
        soft_update(model["target_critic"], critic, config.tau)
    return q[0].detach().mean(), critic_loss.detach()


def q_estimate_vs_return(model: dict[str, Any], env_id: str, *, gamma: float = 0.99,
                         episodes: int = 10, horizon: int = 400,
                         seed: int = 20_000) -> dict[str, np.ndarray]:
    r"""Critic 1's estimate :math:`Q_1(s_0, \mu(s_0))` against the discounted return
    :math:`G = \sum_{t<\text{horizon}} \gamma^t r_t` the deterministic policy then collects.

    From each of ``episodes`` start states (reset with ``seed + i``) the actor acts for
    ``horizon`` steps without noise; truncated training episodes bootstrap, so the critic
    estimates an unending task and ``horizon`` should make :math:`\gamma^\text{horizon}` small.
    ``model`` is ``TrainResult.model`` of :func:`train_td3`. Returns ``{"q", "return"}``, each
    ``[episodes]``; ``q − return`` is the critic's overestimation.
    """
    actor, critic = model["actor"], model["critic"]
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id, max_episode_steps=horizon)
                                     for _ in range(episodes)])
    low, high = envs.single_action_space.low, envs.single_action_space.high
    obs, _ = envs.reset(seed=seed)
    returns, discount, alive = np.zeros(episodes), 1.0, np.ones(episodes, dtype=bool)
    with torch.no_grad(), torch_threads(1):
        for t in range(horizon):
            s = torch.as_tensor(obs, dtype=torch.float32)
            action = actor(s)
            if t == 0:
                q = critic(s, action)[0].numpy()
            obs, reward, terminated, _, _ = envs.step(low + (action.numpy() + 1) * (high - low) / 2)
            returns += alive * discount * reward
            alive &= ~terminated
            discount *= gamma
    envs.close()
    return {"q": q, "return": returns}
