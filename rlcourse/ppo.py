r"""Proximal policy optimisation (PPO): the probability ratio, the clipped surrogate, the value and
entropy terms, the diagnostics that watch the trust region, and a vectorised PPO agent; then the
trust region made explicit: TRPO's natural-gradient step (Fisher-vector products, conjugate
gradient, step size, line search) and PPO's adaptive KL penalty.

The rules work elementwise on tensors of any shape (a minibatch ``[B]``, a rollout ``[T, N]``)
and reduce with a mean over *every* sample. ``log_probs`` are $\log\pi_\theta(a|s)$ of the
policy being optimised (with gradient); ``old_log_probs`` are $\log\pi_{\theta_\text{old}}(a|s)$
of the policy that collected the data, stored with the rollout: constants of the update.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rlcourse.actor_critic import gae
from rlcourse.core import (
    EnvId,
    Hyperparameters,
    TrainResult,
    check_same_shape,
    clip_grad_norm_,
    configure,
    linear_schedule,
    mlp,
    seed_everything,
    torch_threads,
)
from rlcourse.rollout import Rollout, RolloutCollector, bootstrap_values, rollouts_for


def probability_ratio(log_probs: torch.Tensor, old_log_probs: torch.Tensor) -> torch.Tensor:
    r"""The probability ratio of the new policy to the old one, from log-probabilities.

    $$r_t(\theta) = \frac{\pi_\theta(a_t|s_t)}{\pi_{\theta_\text{old}}(a_t|s_t)}
      = \exp\big(\log\pi_\theta(a_t|s_t) - \text{sg}[\log\pi_{\theta_\text{old}}(a_t|s_t)]\big)$$

    ``sg`` stops the gradient: the old policy is the fixed data distribution, only
    $\pi_\theta$ moves. The difference of logs is exact where a quotient of two tiny
    probabilities would underflow. ``log_probs`` and ``old_log_probs`` share one shape (any);
    returns ``r`` with that shape.
    """
    check_same_shape(log_probs=log_probs, old_log_probs=old_log_probs)
    return torch.exp(log_probs - old_log_probs.detach())


def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor,
                      clip_eps: float) -> torch.Tensor:
    r"""The clipped surrogate objective of every sample (to be maximised), no reduction.

    $$L^\text{CLIP}_t = \min\big(r_t \hat A_t,\
      \operatorname{clip}(r_t, 1-\epsilon, 1+\epsilon)\,\hat A_t\big)$$

    ``min`` takes the smaller (more pessimistic) term. For $\hat A_t > 0$ that is the clipped
    one once $r_t > 1+\epsilon$; for $\hat A_t < 0$ once $r_t < 1-\epsilon$.
    There the term is the constant $(1\pm\epsilon)\hat A_t$ and its gradient is zero: the
    sample stops pushing. ``ratio`` and ``advantages`` share one shape; returns that shape.
    """
    check_same_shape(ratio=ratio, advantages=advantages)
    if clip_eps < 0:
        raise ValueError(f"clip_eps must be >= 0, got {clip_eps}")
    clipped = torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    return torch.min(ratio * advantages, clipped * advantages)


def ppo_clip_loss(ratio: torch.Tensor, advantages: torch.Tensor,
                  clip_eps: float = 0.2) -> torch.Tensor:
    r"""PPO's policy loss: the clipped surrogate, averaged over every sample and negated.

    $$L_\text{policy}(\theta) = -\frac{1}{B}\sum_{t} \min\big(r_t \hat A_t,\
      \operatorname{clip}(r_t, 1-\epsilon, 1+\epsilon)\,\hat A_t\big)$$

    The optimiser *minimises*, PPO *maximises* $L^\text{CLIP}$, hence the minus sign.
    ``ratio`` and ``advantages`` share one shape (``[B]``, ``[T, N]``, …); returns a scalar.
    """
    return -clipped_surrogate(ratio, advantages, clip_eps).mean()


def value_loss(values: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor | None = None,
               clip_eps: float | None = None) -> torch.Tensor:
    r"""The critic's squared error against the λ-returns, optionally clipped around the old values.

    $$L^\text{VF} = \frac{1}{B}\sum_t \big(V_\theta(s_t) - \hat R_t\big)^2$$

    With ``clip_eps`` (value clipping, as in OpenAI baselines' PPO2), the new value may move at
    most ``clip_eps`` from the value the rollout stored, and the *larger* of the two errors counts:

    $$V^\text{clip}_t = V_\text{old}(s_t)
        + \operatorname{clip}\big(V_\theta(s_t) - V_\text{old}(s_t), -\epsilon_V, \epsilon_V\big)$$
    $$L^\text{VF} = \frac{1}{B}\sum_t
        \max\big((V_\theta(s_t) - \hat R_t)^2,\ (V^\text{clip}_t - \hat R_t)^2\big)$$

    ``values``, ``returns`` (and ``old_values``) share one shape; returns a scalar. The returns
    and old values are constants (computed without gradient during the rollout).
    """
    check_same_shape(values=values, returns=returns)
    unclipped = (values - returns).pow(2)
    if clip_eps is None:
        return unclipped.mean()
    if old_values is None:
        raise ValueError("value clipping (clip_eps given) needs old_values")
    check_same_shape(values=values, old_values=old_values)
    clipped = old_values + torch.clamp(values - old_values, -clip_eps, clip_eps)
    return torch.max(unclipped, (clipped - returns).pow(2)).mean()


def entropy_bonus(logits: torch.Tensor) -> torch.Tensor:
    r"""Mean entropy of categorical policies given by their logits.

    $$H = \frac{1}{B}\sum_{t} \Big(-\sum_{a} \pi(a|s_t)\,\log\pi(a|s_t)\Big),\qquad
      \log\pi(\cdot|s) = \operatorname{log\_softmax}(\text{logits})$$

    The inner sum runs over the actions (the last axis), the mean over the samples (all other
    axes). ``log_softmax`` keeps $\log\pi$ finite where ``softmax`` underflows to 0.
    ``logits`` is ``[..., n_actions]``; returns a scalar (in nats), to be *added* to the objective.
    """
    if logits.dim() < 1:
        raise ValueError(f"logits must have an action axis, got shape {tuple(logits.shape)}")
    log_pi = torch.log_softmax(logits, dim=-1)
    return -(log_pi.exp() * log_pi).sum(-1).mean()


def approx_kl(log_probs: torch.Tensor, old_log_probs: torch.Tensor) -> torch.Tensor:
    r"""Sample estimate of $\mathrm{KL}(\pi_{\theta_\text{old}} \,\|\, \pi_\theta)$ (low variance).

    $$\widehat{\mathrm{KL}} = \frac{1}{B}\sum_t \big((r_t - 1) - \log r_t\big),\qquad
      \log r_t = \log\pi_\theta(a_t|s_t) - \log\pi_{\theta_\text{old}}(a_t|s_t)$$

    Why this estimator (Schulman, "Approximating KL divergence", 2020): the actions were drawn
    from the old policy, so $\mathbb E[r_t] = 1$ and the term $r_t - 1$ has mean 0:
    the estimate is unbiased like the naive $-\log r_t$, but every term is
    $\ge 0$ (since $\log x \le x - 1$) and its variance is far lower when the
    policies are close. ``log_probs`` and ``old_log_probs`` share one shape; returns a scalar.
    """
    check_same_shape(log_probs=log_probs, old_log_probs=old_log_probs)
    log_ratio = log_probs - old_log_probs
    return (torch.expm1(log_ratio) - log_ratio).mean()


def clip_fraction(ratio: torch.Tensor, clip_eps: float) -> torch.Tensor:
    r"""Fraction of samples whose ratio lies outside the clip range, $|r_t - 1| > \epsilon$.

    Any shape; returns a float scalar. (Outside the range the clipped term *can* be the active
    one; whether it is depends on the sign of the advantage.)
    """
    return ((ratio - 1.0).abs() > clip_eps).float().mean()


def ppo_loss(policy_loss: torch.Tensor, value_loss: torch.Tensor, entropy: torch.Tensor, *,
             vf_coef: float = 0.5, ent_coef: float = 0.0) -> torch.Tensor:
    r"""The total loss one optimiser step minimises (actor and critic trained together).

    $$L = -L^\text{CLIP} + c_1 L^\text{VF} - c_2 H$$

    with ``policy_loss`` $= -L^\text{CLIP}$ (:func:`ppo_clip_loss`), ``value_loss``
    $= L^\text{VF}$ (:func:`value_loss`), ``entropy`` $= H$ (:func:`entropy_bonus`),
    $c_1$ = ``vf_coef``, $c_2$ = ``ent_coef``. All scalars; returns a scalar.
    """
    return policy_loss + vf_coef * value_loss - ent_coef * entropy


def _orthogonal_init(net: nn.Sequential, last_gain: float) -> nn.Sequential:
    """Orthogonal weights (gain √2 for the tanh layers, ``last_gain`` for the output), zero biases.

    As in OpenAI baselines and SB3: a policy head of gain 0.01 starts near the uniform policy.
    """
    linears = [m for m in net if isinstance(m, nn.Linear)]
    for i, layer in enumerate(linears):
        nn.init.orthogonal_(layer.weight, last_gain if i == len(linears) - 1 else math.sqrt(2))
        nn.init.zeros_(layer.bias)
    return net


class CategoricalHead(nn.Module):
    """Discrete actions: logits from an MLP; ``entropy_fn`` is the rule on those logits."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = _orthogonal_init(mlp([obs_dim, *hidden, n_actions]), 0.01)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)  # the logits

    def sample(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.multinomial(torch.softmax(self.net(obs), -1), 1).squeeze(-1)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor,
                         entropy_fn: Callable[..., torch.Tensor]):
        """``log π(a|s)`` per sample and a closure giving the mean entropy (built on demand)."""
        logits = self.net(obs)
        log_probs = torch.log_softmax(logits, -1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        return log_probs, lambda: entropy_fn(logits)

    def greedy(self, obs: torch.Tensor) -> Any:
        return int(self.net(obs).argmax())


class GaussianHead(nn.Module):
    """Continuous actions: a diagonal Gaussian, mean from an MLP, a learned state-free log σ.

    The env receives the sample clipped to its bounds; the log-probability is that of the
    unclipped sample, which is what the policy drew (as in SB3 and CleanRL).
    """

    def __init__(self, obs_dim: int, space: gym.spaces.Box, hidden: tuple[int, ...],
                 log_std_init: float):
        super().__init__()
        act_dim = int(np.prod(space.shape))
        self.net = _orthogonal_init(mlp([obs_dim, *hidden, act_dim]), 0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))
        self.low, self.high = space.low.astype(np.float32), space.high.astype(np.float32)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)  # the mean

    def sample(self, obs: torch.Tensor) -> torch.Tensor:
        mean = self.net(obs)
        return mean + self.log_std.exp() * torch.randn_like(mean)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor,
                         entropy_fn: Callable[..., torch.Tensor]):
        mean = self.net(obs)
        log_std = self.log_std.expand_as(mean)
        z = (actions - mean) / log_std.exp()
        log_probs = (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # Closed form: H = Σ_i ½ log(2πe) + log σ_i, the same for every state.
        return log_probs, lambda: (0.5 * math.log(2 * math.pi * math.e) + self.log_std).sum()

    def greedy(self, obs: torch.Tensor) -> Any:
        return np.clip(self.net(obs).numpy(), self.low, self.high)


# ---- the agent ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class PPOConfig(Hyperparameters):
    """PPO's hyperparameters. The defaults are rl-zoo's tuned CartPole-v1 values for
    Stable-Baselines3's PPO (separate 64-64 tanh actor and critic, orthogonal init, Adam ε 1e-5).
    """

    n_envs: int = 8
    """env copies stepped together"""
    n_steps: int = 32
    """steps of every env per rollout: a rollout holds n_steps × n_envs transitions"""
    batch_size: int = 256
    """transitions per minibatch, at most one rollout"""
    n_epochs: int = 20
    """passes over each rollout"""
    gamma: float = 0.98
    """discount γ"""
    lam: float = 0.8
    """GAE's λ"""
    learning_rate: float = 1e-3
    """Adam's learning rate"""
    anneal_lr: bool = True
    """the learning rate falls linearly to 0 over training"""
    clip_eps: float = 0.2
    """the clip range ε of the surrogate"""
    anneal_clip: bool = True
    """ε falls linearly to 0 over training"""
    vf_coef: float = 0.5
    """weight c₁ of the value loss"""
    ent_coef: float = 0.0
    """weight c₂ of the entropy bonus"""
    value_clip: float | None = None
    """clip range of the value loss around the rollout's values; None: no value clipping"""
    max_grad_norm: float = 0.5
    """gradients are clipped to this global norm"""
    target_kl: float | None = None
    """an update stops its epochs once a minibatch's KL exceeds 1.5 × this; None: never"""
    hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths of the actor and of the critic"""
    log_std_init: float = 0.0
    """initial log σ of the Gaussian policy (Box actions)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        rollout = self.n_steps * self.n_envs
        if not 1 <= self.batch_size <= rollout:
            raise ValueError(f"batch_size must lie in [1, n_steps * n_envs = {rollout}], "
                             f"got {self.batch_size}")


class PPORules(NamedTuple):
    """The learner's rules an update is built from (the references by default)."""

    ratio_fn: Callable[..., torch.Tensor]
    policy_loss_fn: Callable[..., torch.Tensor]
    value_loss_fn: Callable[..., torch.Tensor]
    entropy_fn: Callable[..., torch.Tensor]
    kl_fn: Callable[..., torch.Tensor]


# The reference rules, for what only reads a rollout (its log-probabilities and advantages).
_REFERENCE_RULES = PPORules(probability_ratio, ppo_clip_loss, value_loss, entropy_bonus,
                            approx_kl)


class _Batch(NamedTuple):
    """One rollout, flattened from [T, N] to [T·N] (minibatches mix time steps and envs), with
    what the old policy and critic said about it."""

    obs: torch.Tensor
    actions: torch.Tensor
    old_log_probs: torch.Tensor
    old_values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor


def train_ppo(env_id: EnvId, total_steps: int, seed: int = 0, *,
              ratio_fn: Callable[..., torch.Tensor] = probability_ratio,
              policy_loss_fn: Callable[..., torch.Tensor] = ppo_clip_loss,
              value_loss_fn: Callable[..., torch.Tensor] = value_loss,
              entropy_fn: Callable[..., torch.Tensor] = entropy_bonus,
              kl_fn: Callable[..., torch.Tensor] = approx_kl,
              progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """PPO with the clipped surrogate, ``n_envs`` envs in step; hyperparameters: :class:`PPOConfig`.

    Discrete actions use a softmax policy (:class:`CategoricalHead`, entropy by ``entropy_fn``
    on its logits); Box actions a diagonal Gaussian (:class:`GaussianHead`, entropy in closed
    form). Every iteration collects ``n_steps × n_envs`` transitions with the current policy (the
    "old" policy of this update), computes GAE(γ, λ) advantages and λ-returns
    (:func:`rlcourse.actor_critic.gae`), then runs ``n_epochs`` passes of shuffled minibatches
    over the rollout, each an Adam step on :func:`ppo_loss` built from the rules:
    ``ratio_fn(log_probs, old_log_probs)``, ``policy_loss_fn(ratio, advantages, clip_eps)`` on
    per-minibatch normalised advantages, ``value_loss_fn(values, returns, old_values,
    value_clip)``, ``entropy_fn(logits)`` and, with ``target_kl``, ``kl_fn(log_probs,
    old_log_probs)`` for the early stop. The run takes whole rollouts until ``total_steps``.

    ``result.act(obs)`` is the greedy action; ``result.model`` is ``{"actor", "critic"}``;
    ``result.info`` holds per update (after its epochs, measured on its whole rollout):
    ``"update_steps"`` (env steps so far), ``"kl"`` (``kl_fn`` of the updated policy against
    the rollout's), ``"clip_fraction"``, ``"entropy"``, ``"epochs"`` (completed; fewer than
    ``n_epochs`` when ``target_kl`` stopped the update); and ``"wall_time"`` in seconds.
    """
    config = configure(PPOConfig, hyperparameters)
    rules = PPORules(ratio_fn, policy_loss_fn, value_loss_fn, entropy_fn, kl_fn)
    start = time.perf_counter()
    seed_everything(seed)
    collector = RolloutCollector(env_id, config.n_envs, seed, who="train_ppo",
                                 actions=(gym.spaces.Discrete, gym.spaces.Box),
                                 total_steps=total_steps, progress=progress)
    actor, critic = _actor_critic(collector.observation_space, collector.action_space, config)
    params = [*actor.parameters(), *critic.parameters()]
    # fused: one kernel updates every parameter (the per-tensor loop costs more than the math here)
    optimizer = torch.optim.Adam(params, lr=config.learning_rate, eps=1e-5, fused=True)
    info: dict[str, Any] = {k: [] for k in ("update_steps", "kl", "clip_fraction", "entropy",
                                            "epochs")}

    @torch.inference_mode()  # acting needs no graph; the actions leave as NumPy
    def explore(obs: np.ndarray, steps: int) -> np.ndarray:
        return actor.sample(torch.from_numpy(obs)).numpy()

    n_updates = rollouts_for(total_steps, config.n_envs, config.n_steps)
    with torch_threads(1):
        for update in range(n_updates):
            for group in optimizer.param_groups:
                group["lr"] = (linear_schedule(update, config.learning_rate, 0.0, n_updates)
                               if config.anneal_lr else config.learning_rate)
            clip_eps = (linear_schedule(update, config.clip_eps, 0.0, n_updates)
                        if config.anneal_clip else config.clip_eps)
            rollout = collector.collect(explore, config.n_steps)
            batch = _advantages(rollout, actor, critic, config, rules)
            epochs = _update(batch, actor, critic, optimizer, params, clip_eps, config, rules)
            _diagnose(info, batch, actor, clip_eps, rules, epochs, collector.steps)
    collector.close()
    info["wall_time"] = time.perf_counter() - start
    return TrainResult(act=_greedy(actor), history=collector.history,
                       model={"actor": actor, "critic": critic}, info=info, config=config)


def _actor_critic(observation_space: gym.spaces.Box, action_space: gym.Space,
                  config: PPOConfig) -> tuple[nn.Module, nn.Sequential]:
    obs_dim = observation_space.shape[0]
    if isinstance(action_space, gym.spaces.Discrete):
        actor = CategoricalHead(obs_dim, int(action_space.n), config.hidden)
    else:
        actor = GaussianHead(obs_dim, action_space, config.hidden, config.log_std_init)
    return actor, _orthogonal_init(mlp([obs_dim, *config.hidden, 1]), 1.0)


@torch.no_grad()  # the old policy and values: constants of the update
def _advantages(rollout: Rollout, actor: nn.Module, critic: nn.Sequential,
                config: PPOConfig | TRPOConfig, rules: PPORules) -> _Batch:
    """The rollout with its old log-probabilities, values, GAE advantages and λ-returns (of the
    config's ``gamma``, ``lam`` and ``n_envs``)."""
    obs, actions = torch.from_numpy(rollout.obs), torch.from_numpy(rollout.actions)
    old_log_probs, _ = actor.log_prob_entropy(obs, actions, rules.entropy_fn)
    values = critic(obs).squeeze(-1)
    next_values = bootstrap_values(values, rollout, lambda o: critic(o).squeeze(-1))
    advantages = gae(torch.from_numpy(rollout.rewards), values, next_values,
                     torch.from_numpy(rollout.terminated), torch.from_numpy(rollout.truncated),
                     config.gamma, config.lam)
    n = len(rollout) * config.n_envs
    return _Batch(obs.reshape(n, -1), actions.reshape(n, *actions.shape[2:]),
                  old_log_probs.reshape(-1), values.reshape(-1), advantages.reshape(-1),
                  (advantages + values).reshape(-1))


def _update(batch: _Batch, actor: nn.Module, critic: nn.Sequential,
            optimizer: torch.optim.Optimizer, params: list[nn.Parameter], clip_eps: float,
            config: PPOConfig, rules: PPORules) -> int:
    """``n_epochs`` passes of minibatch Adam steps on the PPO loss; the epochs completed (an
    epoch that ``target_kl`` cut short does not count)."""
    n = len(batch.obs)
    for epoch in range(config.n_epochs):
        # A single minibatch is the whole rollout: the order of a mean's terms is moot.
        minibatches = ([slice(None)] if config.batch_size == n
                       else torch.randperm(n).split(config.batch_size))
        for idx in minibatches:
            log_probs, entropy_of = actor.log_prob_entropy(batch.obs[idx], batch.actions[idx],
                                                           rules.entropy_fn)
            old_log_probs = batch.old_log_probs[idx]
            if config.target_kl is not None:  # as SB3: no step once the policy moved too far
                with torch.no_grad():
                    if float(rules.kl_fn(log_probs, old_log_probs)) > 1.5 * config.target_kl:
                        return epoch
            adv = batch.advantages[idx]
            if adv.numel() > 1:  # normalised per minibatch: the loss's scale stays fixed
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            # With ent_coef = 0 the entropy adds no gradient: don't build its graph.
            entropy = entropy_of() if config.ent_coef else torch.zeros(())
            loss = ppo_loss(
                rules.policy_loss_fn(rules.ratio_fn(log_probs, old_log_probs), adv, clip_eps),
                rules.value_loss_fn(critic(batch.obs[idx]).squeeze(-1), batch.returns[idx],
                                    batch.old_values[idx], config.value_clip),
                entropy, vf_coef=config.vf_coef, ent_coef=config.ent_coef)
            optimizer.zero_grad()
            loss.backward()
            clip_grad_norm_(params, config.max_grad_norm)
            optimizer.step()
    return config.n_epochs


@torch.no_grad()
def _diagnose(info: dict[str, list], batch: _Batch, actor: nn.Module, clip_eps: float,
              rules: PPORules, epochs: int, steps: int) -> None:
    """How far the update moved the policy, measured on its whole rollout."""
    log_probs, entropy_of = actor.log_prob_entropy(batch.obs, batch.actions, rules.entropy_fn)
    info["update_steps"].append(steps)
    info["kl"].append(float(rules.kl_fn(log_probs, batch.old_log_probs)))
    info["clip_fraction"].append(float(clip_fraction(
        rules.ratio_fn(log_probs, batch.old_log_probs), clip_eps)))
    info["entropy"].append(float(entropy_of()))
    info["epochs"].append(epochs)


def _greedy(actor: nn.Module) -> Callable[[Any], Any]:
    @torch.inference_mode()  # no autograd bookkeeping at all: evaluation calls this per step
    def act(observation: Any) -> Any:
        return actor.greedy(torch.as_tensor(observation, dtype=torch.float32))

    return act


# ---- trust regions: TRPO's natural-gradient step and PPO's adaptive KL penalty ----------------


def categorical_kl(old_logits: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    r"""Exact mean KL of two categorical policies given by their logits, over the states.

    $$\overline{\mathrm{KL}} = \frac{1}{B}\sum_s \sum_a \pi_\text{old}(a|s)
      \big(\log\pi_\text{old}(a|s) - \log\pi_\theta(a|s)\big)$$

    Unlike :func:`approx_kl` it sums over every action, so it needs no samples of the old
    policy. ``old_logits`` and ``logits`` are ``[..., n_actions]``; returns a scalar (nats).
    """
    check_same_shape(old_logits=old_logits, logits=logits)
    if logits.dim() < 1:
        raise ValueError(f"logits must have an action axis, got shape {tuple(logits.shape)}")
    old_log_pi = torch.log_softmax(old_logits, -1)
    return (old_log_pi.exp() * (old_log_pi - torch.log_softmax(logits, -1))).sum(-1).mean()


def _flat(tensors: Any) -> torch.Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def fisher_vector_product(logits: torch.Tensor, params: Any, vector: torch.Tensor,
                          damping: float = 0.0) -> torch.Tensor:
    r"""$(F + \lambda I)\,v$ without forming $F$: the Hessian of the mean KL times ``vector``.

    $$F = \nabla^2_\theta\,\overline{\mathrm{KL}}\big(\text{sg}[\pi_\theta] \,\|\, \pi_\theta\big)
      \Big|_{\theta}, \qquad F v = \nabla_\theta\big((\nabla_\theta\overline{\mathrm{KL}})^\top
      v\big)$$

    The old policy is the current one with its gradient stopped, so the KL is 0 with gradient 0
    here and only its curvature, the Fisher information matrix of the policy, is left. Two
    backward passes (the second through the graph of the first) cost about as much as two
    gradients, where $F$ itself would take $n^2$ numbers. ``logits`` ``[B, n_actions]`` come from
    ``params`` (a sequence of tensors, with graph); ``vector`` is ``[n]``, ``n`` the parameters'
    total size, in the order of ``params``; ``damping`` $\lambda \ge 0$ keeps $F + \lambda I$
    invertible (an $F$ estimated from a batch is often singular). Returns ``[n]``, no graph.
    """
    params = list(params)
    n = sum(p.numel() for p in params)
    if vector.shape != (n,):
        raise ValueError(f"vector must have shape ({n},), the parameters' total size, got "
                         f"{tuple(vector.shape)}")
    if not bool(torch.isfinite(vector).all()):
        raise ValueError("vector contains NaN or inf")
    if not damping >= 0:
        raise ValueError(f"damping must be >= 0, got {damping}")
    kl = categorical_kl(logits.detach(), logits)
    # create_graph: the gradient must itself be differentiable for the second pass; the graph is
    # kept so that conjugate gradient can ask for many products on the same logits.
    grad = _flat(torch.autograd.grad(kl, params, create_graph=True))
    product = _flat(torch.autograd.grad(grad @ vector.detach(), params, retain_graph=True))
    return product + damping * vector.detach()


def conjugate_gradient(matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor,
                       max_iters: int = 10, tol: float = 1e-10) -> torch.Tensor:
    r"""Solve $A x = b$ for a symmetric positive-definite $A$ given only as ``matvec(v)`` = $Av$.

    Conjugate gradient, from $x_0 = 0$: each iteration moves along a direction conjugate
    ($p_i^\top A p_j = 0$) to all earlier ones, so in exact arithmetic it solves an $n$-dimensional
    system in at most $n$ iterations, one ``matvec`` each, and after $k$ it has minimised
    $\tfrac12 x^\top A x - b^\top x$ over the first $k$ directions. It stops once the residual
    $\|b - Ax\| \le$ ``tol`` $\cdot \|b\|$ (so $b = 0$ returns $0$ at once) or after
    ``max_iters`` iterations. ``b`` is ``[n]``; returns ``x`` ``[n]``. A direction with
    $p^\top A p \le 0$ means $A$ is not positive definite: a ``ValueError``, not a wrong $x$.
    """
    if b.dim() != 1:
        raise ValueError(f"b must be a vector [n], got shape {tuple(b.shape)}")
    if not bool(torch.isfinite(b).all()):
        raise ValueError("b contains NaN or inf")
    if max_iters < 1 or tol < 0:
        raise ValueError(f"need max_iters >= 1 and tol >= 0, got {max_iters} and {tol}")
    b = b.detach()
    x, r = torch.zeros_like(b), b.clone()  # r = b - A·0
    p, rr = r.clone(), r @ r
    stop = tol**2 * rr
    for _ in range(max_iters):
        if rr <= stop:  # converged (also b = 0): another step would divide 0 by 0
            break
        Ap = matvec(p)
        if Ap.shape != b.shape:
            raise ValueError(f"matvec returned shape {tuple(Ap.shape)}, expected "
                             f"{tuple(b.shape)}")
        curvature = p @ Ap
        if not curvature > 0:
            raise ValueError(f"the matrix is not positive definite: pᵀAp = {float(curvature):.3g} "
                             "along a search direction")
        alpha = rr / curvature
        x, r = x + alpha * p, r - alpha * Ap
        rr_next = r @ r
        p, rr = r + (rr_next / rr) * p, rr_next
    return x


def natural_step_size(direction: torch.Tensor, fisher_direction: torch.Tensor,
                      max_kl: float) -> float:
    r"""How far to go along ``direction`` $x$ so that the quadratic model of the KL equals $\delta$.

    $$\tfrac12 (\beta x)^\top F (\beta x) = \delta \iff \beta = \sqrt{\frac{2\delta}{x^\top F x}}$$

    ``fisher_direction`` is $Fx$ (:func:`fisher_vector_product`), ``max_kl`` is $\delta > 0$.
    """
    check_same_shape(direction=direction, fisher_direction=fisher_direction)
    if not max_kl > 0:
        raise ValueError(f"max_kl must be > 0, got {max_kl}")
    curvature = float(direction @ fisher_direction)
    if not curvature > 0:
        raise ValueError(f"xᵀFx must be > 0 for a step size, got {curvature:.3g}")
    return math.sqrt(2 * max_kl / curvature)


def backtracking_line_search(evaluate: Callable[[torch.Tensor], tuple[float, float]],
                             full_step: torch.Tensor, max_kl: float, *, shrink: float = 0.5,
                             max_backtracks: int = 10) -> tuple[torch.Tensor, float]:
    r"""The largest step $\text{shrink}^k \cdot$ ``full_step`` ($k = 0, 1, \dots$) that improves the
    surrogate and keeps the mean KL within ``max_kl``; zero if none does.

    The quadratic model behind :func:`natural_step_size` is only a model: the true KL of the full
    step can exceed $\delta$ and the surrogate can fall. ``evaluate(step)`` returns (the
    surrogate's improvement, the mean KL) of the parameters moved by ``step``; a step is
    accepted only if the improvement is $> 0$ and the KL $\le \delta$, so the constraint holds
    by construction. Returns ``(step, fraction)``, ``(zeros, 0.0)`` when every try failed.
    """
    if not 0 < shrink < 1 or max_backtracks < 0:
        raise ValueError(f"need 0 < shrink < 1 and max_backtracks >= 0, got {shrink} and "
                         f"{max_backtracks}")
    for k in range(max_backtracks + 1):
        fraction = shrink**k
        improvement, kl = evaluate(fraction * full_step)
        if math.isfinite(improvement) and math.isfinite(kl) and improvement > 0 and kl <= max_kl:
            return fraction * full_step, fraction
    return torch.zeros_like(full_step), 0.0


def adaptive_kl_coefficient(beta: float, kl: float, target_kl: float) -> float:
    r"""PPO's adaptive KL penalty (Schulman et al., 2017, section 4): the next $\beta$.

    $\beta \leftarrow 2\beta$ if $\mathrm{KL} > 1.5\,d_\text{targ}$ (the update moved too far:
    penalise more), $\beta/2$ if $\mathrm{KL} < d_\text{targ}/1.5$ (too timid), else unchanged.
    The factors 1.5 and 2 are the paper's; it notes the method is not sensitive to them.
    """
    if not (beta > 0 and target_kl > 0 and math.isfinite(kl) and kl >= 0):
        raise ValueError(f"need beta > 0, target_kl > 0 and a finite kl >= 0, got {beta}, "
                         f"{target_kl} and {kl}")
    if kl > 1.5 * target_kl:
        return 2.0 * beta
    if kl < target_kl / 1.5:
        return beta / 2.0
    return beta


def kl_penalty_loss(ratio: torch.Tensor, advantages: torch.Tensor, kl: torch.Tensor,
                    beta: float) -> torch.Tensor:
    r"""The policy loss of PPO's adaptive-KL variant: the unclipped surrogate minus $\beta$ KL.

    $$L^\text{KLPEN} = \hat{\mathbb E}_t\big[r_t \hat A_t\big] - \beta\,\overline{\mathrm{KL}}
      \big(\pi_{\theta_\text{old}} \,\|\, \pi_\theta\big)$$

    negated for the optimiser. ``ratio`` and ``advantages`` share one shape; ``kl`` is a scalar
    with graph (e.g. :func:`categorical_kl`); returns a scalar.
    """
    check_same_shape(ratio=ratio, advantages=advantages)
    return -(ratio * advantages).mean() + beta * kl


def _log_probs(logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    return torch.log_softmax(logits, -1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)


def trpo_step(actor: CategoricalHead, obs: torch.Tensor, actions: torch.Tensor,
              advantages: torch.Tensor, *, max_kl: float = 0.01, damping: float = 0.1,
              cg_iters: int = 10,
              fisher_vector_product_fn: Callable[..., torch.Tensor] = fisher_vector_product,
              conjugate_gradient_fn: Callable[..., torch.Tensor] = conjugate_gradient,
              ) -> dict[str, float]:
    r"""One TRPO update of a categorical ``actor`` on a batch, in place; what it did.

    Maximise the surrogate $\hat{\mathbb E}[r_t \hat A_t]$ subject to
    $\overline{\mathrm{KL}}(\pi_\text{old}\|\pi_\theta) \le \delta$: the gradient $g$ of the
    surrogate, $x \approx (F + \lambda I)^{-1} g$ by ``conjugate_gradient_fn`` on
    ``fisher_vector_product_fn`` (the references :func:`conjugate_gradient` and
    :func:`fisher_vector_product` by default, each product on a fresh forward pass, so a rule
    that frees its graph works too), the step $\beta x$ of :func:`natural_step_size`, then
    :func:`backtracking_line_search` on the exact KL (:func:`categorical_kl`) of the batch's
    states. Returns ``{"kl", "improvement", "fraction"}`` of the accepted step.
    """
    params = list(actor.parameters())
    start = torch.nn.utils.parameters_to_vector(params).detach()
    with torch.no_grad():
        old_logits = actor(obs)
    old_log_probs = _log_probs(old_logits, actions)
    surrogate = (probability_ratio(_log_probs(actor(obs), actions), old_log_probs)
                 * advantages).mean()
    gradient = _flat(torch.autograd.grad(surrogate, params))

    def fvp(v: torch.Tensor) -> torch.Tensor:
        return fisher_vector_product_fn(actor(obs), params, v, damping)

    direction = conjugate_gradient_fn(fvp, gradient, max_iters=cg_iters, tol=1e-10)
    full_step = natural_step_size(direction, fvp(direction), max_kl) * direction

    @torch.no_grad()
    def evaluate(step: torch.Tensor) -> tuple[float, float]:
        torch.nn.utils.vector_to_parameters(start + step, params)
        new_logits = actor(obs)
        ratio = torch.exp(_log_probs(new_logits, actions) - old_log_probs)
        return (float((ratio * advantages).mean() - surrogate.detach()),
                float(categorical_kl(old_logits, new_logits)))

    step, fraction = backtracking_line_search(evaluate, full_step, max_kl)
    improvement, kl = evaluate(step)  # leaves the actor at the accepted parameters
    return {"kl": kl, "improvement": improvement, "fraction": fraction}


@dataclass(frozen=True)
class TRPOConfig(Hyperparameters):
    """TRPO's hyperparameters: Schulman et al.'s (2015) step (δ = 0.01, CG with damping 0.1, a
    halving line search) on GAE advantages (Schulman et al., 2016), the critic fitted by Adam."""

    n_envs: int = 8
    """env copies stepped together"""
    n_steps: int = 128
    """steps of every env per rollout: one TRPO step per n_steps × n_envs transitions"""
    gamma: float = 0.99
    """discount γ"""
    lam: float = 0.95
    """GAE's λ"""
    max_kl: float = 0.01
    """δ, the bound on the mean KL of one update (on the rollout's states)"""
    damping: float = 0.1
    """λ of the damped system (F + λI)x = g"""
    cg_iters: int = 10
    """conjugate-gradient iterations per update"""
    learning_rate: float = 1e-3
    """the critic's Adam learning rate"""
    critic_epochs: int = 5
    """passes of the critic over each rollout"""
    batch_size: int = 256
    """transitions per critic minibatch"""
    hidden: tuple[int, ...] = (64, 64)
    """hidden layer widths of the actor and of the critic"""


def train_trpo(env_id: EnvId, total_steps: int, seed: int = 0, *,
               fisher_vector_product_fn: Callable[..., torch.Tensor] = fisher_vector_product,
               conjugate_gradient_fn: Callable[..., torch.Tensor] = conjugate_gradient,
               progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """TRPO on a discrete action space; hyperparameters: :class:`TRPOConfig`.

    Every iteration collects ``n_steps × n_envs`` transitions with the current policy, computes
    GAE(γ, λ) advantages and λ-returns (:func:`rlcourse.actor_critic.gae`, as :func:`train_ppo`
    does), normalises the advantages over the rollout, and takes one :func:`trpo_step` of the
    actor with the rules ``fisher_vector_product_fn(logits, params, vector, damping)`` and
    ``conjugate_gradient_fn(matvec, b, max_iters=, tol=)``; then ``critic_epochs`` passes of
    Adam minibatches fit the critic to the λ-returns.

    ``result.act(obs)`` is the greedy action; ``result.model`` is ``{"actor", "critic"}``;
    ``result.info`` holds per update ``"update_steps"``, ``"kl"`` (the exact mean KL of the step
    on its rollout), ``"improvement"`` (of the surrogate), ``"fraction"`` (of the natural step
    the line search kept, 0 when it took none), and ``"wall_time"`` in seconds.
    """
    config = configure(TRPOConfig, hyperparameters)
    start = time.perf_counter()
    seed_everything(seed)
    collector = RolloutCollector(env_id, config.n_envs, seed, who="train_trpo",
                                 actions=(gym.spaces.Discrete,), total_steps=total_steps,
                                 progress=progress)
    actor = CategoricalHead(collector.observation_space.shape[0], int(collector.action_space.n),
                            config.hidden)
    critic = _orthogonal_init(mlp([collector.observation_space.shape[0], *config.hidden, 1]), 1.0)
    optimizer = torch.optim.Adam(critic.parameters(), lr=config.learning_rate, eps=1e-5)
    info: dict[str, Any] = {k: [] for k in ("update_steps", "kl", "improvement", "fraction")}

    @torch.inference_mode()
    def explore(obs: np.ndarray, steps: int) -> np.ndarray:
        return actor.sample(torch.from_numpy(obs)).numpy()

    with torch_threads(1):
        for _ in range(rollouts_for(total_steps, config.n_envs, config.n_steps)):
            batch = _advantages(collector.collect(explore, config.n_steps), actor, critic,
                                config, _REFERENCE_RULES)
            adv = batch.advantages
            if adv.numel() > 1:  # normalised over the rollout: δ, not the reward scale, sets a step
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            step = trpo_step(actor, batch.obs, batch.actions, adv, max_kl=config.max_kl,
                             damping=config.damping, cg_iters=config.cg_iters,
                             fisher_vector_product_fn=fisher_vector_product_fn,
                             conjugate_gradient_fn=conjugate_gradient_fn)
            for _ in range(config.critic_epochs):
                for idx in torch.randperm(len(batch.obs)).split(config.batch_size):
                    loss = value_loss(critic(batch.obs[idx]).squeeze(-1), batch.returns[idx])
                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
            info["update_steps"].append(collector.steps)
            for key, value in step.items():
                info[key].append(value)
    collector.close()
    info["wall_time"] = time.perf_counter() - start
    return TrainResult(act=_greedy(actor), history=collector.history,
                       model={"actor": actor, "critic": critic}, info=info, config=config)


def update_batch(env_id: EnvId, actor: nn.Module, critic: nn.Sequential, seed: int,
                 **hyperparameters: Any) -> _Batch:
    """One rollout of ``actor`` (``n_steps × n_envs`` transitions of :class:`PPOConfig`), flattened,
    with its log-probabilities, the critic's values, GAE advantages and λ-returns: the data one
    update works on, for experiments that compare update rules on the same batch."""
    config = configure(PPOConfig, hyperparameters)
    collector = RolloutCollector(env_id, config.n_envs, seed, who="update_batch",
                                 actions=(gym.spaces.Discrete, gym.spaces.Box),
                                 total_steps=config.n_steps * config.n_envs, progress=False)
    seed_everything(seed)
    with torch_threads(1), torch.inference_mode():
        rollout = collector.collect(lambda obs, steps: actor.sample(torch.from_numpy(obs)).numpy(),
                                    config.n_steps)
    collector.close()
    with torch_threads(1):
        return _advantages(rollout, actor, critic, config, _REFERENCE_RULES)
