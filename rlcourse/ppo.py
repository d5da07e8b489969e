r"""Proximal policy optimisation (PPO): the probability ratio, the clipped surrogate, the value and
entropy terms, the diagnostics that watch the trust region, and a vectorised PPO agent.

The rules work elementwise on tensors of any shape (a minibatch ``[B]``, a rollout ``[T, N]``)
and reduce with a mean over *every* sample. ``log_probs`` are $\log\pi_\theta(a|s)$ of the
policy being optimised (with gradient); ``old_log_probs`` are $\log\pi_{\theta_\text{old}}(a|s)$
of the policy that collected the data, stored with the rollout: constants of the update.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rlcourse.actor_critic import gae
from rlcourse.core import Progress, TrainResult, mlp, seed_everything, torch_threads


def _same_shape(**tensors: torch.Tensor) -> None:
    shapes = {name: tuple(x.shape) for name, x in tensors.items()}
    if len(set(shapes.values())) > 1:
        raise ValueError(f"expected tensors of one shape, got {shapes} "
                         "(broadcasting [B, 1] against [B] would silently give a [B, B] result)")


def probability_ratio(log_probs: torch.Tensor, old_log_probs: torch.Tensor) -> torch.Tensor:
    r"""The probability ratio of the new policy to the old one, from log-probabilities.

    $$r_t(\theta) = \frac{\pi_\theta(a_t|s_t)}{\pi_{\theta_\text{old}}(a_t|s_t)}
      = \exp\big(\log\pi_\theta(a_t|s_t) - \text{sg}[\log\pi_{\theta_\text{old}}(a_t|s_t)]\big)$$

    ``sg`` stops the gradient: the old policy is the fixed data distribution, only
    $\pi_\theta$ moves. The difference of logs is exact where a quotient of two tiny
    probabilities would underflow. ``log_probs`` and ``old_log_probs`` share one shape (any);
    returns ``r`` with that shape.
    """
    _same_shape(log_probs=log_probs, old_log_probs=old_log_probs)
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
    _same_shape(ratio=ratio, advantages=advantages)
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
    _same_shape(values=values, returns=returns)
    unclipped = (values - returns).pow(2)
    if clip_eps is None:
        return unclipped.mean()
    if old_values is None:
        raise ValueError("value clipping (clip_eps given) needs old_values")
    _same_shape(values=values, old_values=old_values)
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
    _same_shape(log_probs=log_probs, old_log_probs=old_log_probs)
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

    def __init__(self, obs_dim: int, n_actions: int, hidden: int):
        super().__init__()
        self.net = _orthogonal_init(mlp([obs_dim, hidden, hidden, n_actions]), 0.01)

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

    def __init__(self, obs_dim: int, space: gym.spaces.Box, hidden: int, log_std_init: float):
        super().__init__()
        act_dim = int(np.prod(space.shape))
        self.net = _orthogonal_init(mlp([obs_dim, hidden, hidden, act_dim]), 0.01)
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


def train_ppo(env_id: str, total_steps: int, seed: int = 0, *, n_envs: int = 8,
              n_steps: int = 32, batch_size: int = 256, n_epochs: int = 20, gamma: float = 0.98,
              lam: float = 0.8, learning_rate: float = 1e-3, clip_eps: float = 0.2,
              anneal: bool = True, vf_coef: float = 0.5, ent_coef: float = 0.0,
              value_clip: float | None = None, max_grad_norm: float = 0.5,
              target_kl: float | None = None, hidden: int = 64, log_std_init: float = 0.0,
              ratio_fn: Callable[..., torch.Tensor] = probability_ratio,
              policy_loss_fn: Callable[..., torch.Tensor] = ppo_clip_loss,
              value_loss_fn: Callable[..., torch.Tensor] = value_loss,
              entropy_fn: Callable[..., torch.Tensor] = entropy_bonus,
              kl_fn: Callable[..., torch.Tensor] = approx_kl,
              progress: bool | None = None) -> TrainResult:
    """PPO with the clipped surrogate on a Gymnasium env, ``n_envs`` envs in step.

    Discrete actions use a softmax policy (:class:`CategoricalHead`, entropy by ``entropy_fn``
    on its logits); Box actions a diagonal Gaussian (:class:`GaussianHead`, log σ starting at
    ``log_std_init``, entropy in closed form).

    Every iteration collects ``n_steps × n_envs`` transitions with the current policy (the "old"
    policy of this update), computes GAE(γ, λ) advantages (:func:`rlcourse.actor_critic.gae`) and
    λ-returns, then runs ``n_epochs`` passes of shuffled minibatches of ``batch_size`` over the
    rollout, each an Adam step on :func:`ppo_loss` built from the rules passed in:
    ``ratio_fn(log_probs, old_log_probs)``, ``policy_loss_fn(ratio, advantages, clip_eps)`` on
    per-minibatch normalised advantages, ``value_loss_fn(values, returns, old_values, value_clip)``
    and ``entropy_fn(logits)``. With ``anneal`` the learning rate and ``clip_eps`` decay linearly
    to 0 over training. With ``target_kl``, an update stops its epochs early once
    ``kl_fn(log_probs, old_log_probs)`` on a minibatch exceeds ``1.5 · target_kl``.

    The defaults are rl-zoo's tuned CartPole-v1 values for Stable-Baselines3's PPO (8 envs, 32
    steps, batch 256, 20 epochs, γ 0.98, λ 0.8, lr and clip linear from 0.001 and 0.2, separate
    64-64 tanh actor and critic, orthogonal init, max grad norm 0.5, Adam ε 1e-5).

    ``result.act(obs)`` is the greedy action; ``result.model`` is ``{"actor", "critic"}``;
    ``result.info`` holds per update (after its epochs, measured on its whole rollout):
    ``"update_steps"`` (env steps so far), ``"kl"`` (``kl_fn`` of the updated policy against
    the rollout's), ``"clip_fraction"``, ``"entropy"``, ``"epochs"`` (completed; fewer than
    ``n_epochs`` when ``target_kl`` stopped the update); and ``"wall_time"`` in seconds.
    """
    start = time.perf_counter()
    seed_everything(seed)
    # SAME_STEP autoreset: step() returns the reset observation of a finished env and puts the
    # episode's final observation in info["final_obs"], which a truncated step bootstraps from.
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    space = envs.single_action_space
    if not isinstance(space, (gym.spaces.Discrete, gym.spaces.Box)):
        raise ValueError(f"train_ppo needs a Discrete or Box action space, {env_id} has {space}")
    rollout = n_steps * n_envs
    if not 1 <= batch_size <= rollout:
        raise ValueError(f"batch_size must lie in [1, n_steps * n_envs = {rollout}], "
                         f"got {batch_size}")
    obs_dim = envs.single_observation_space.shape[0]
    if isinstance(space, gym.spaces.Discrete):
        actor = CategoricalHead(obs_dim, int(space.n), hidden)
        actions = np.zeros((n_steps, n_envs), dtype=np.int64)
    else:
        actor = GaussianHead(obs_dim, space, hidden, log_std_init)
        actions = np.zeros((n_steps, n_envs, *space.shape), dtype=np.float32)
    critic = _orthogonal_init(mlp([obs_dim, hidden, hidden, 1]), 1.0)
    params = [*actor.parameters(), *critic.parameters()]
    # fused: one kernel updates every parameter (the per-tensor loop costs more than the math here)
    optimizer = torch.optim.Adam(params, lr=learning_rate, eps=1e-5, fused=True)
    n_updates = max(1, math.ceil(total_steps / rollout))

    # One rollout buffer, filled in place every iteration. NumPy arrays: writing a step into them
    # costs far less than a torch op, and torch.from_numpy shares their memory for the update.
    obs_buf = np.zeros((n_steps, n_envs, obs_dim), dtype=np.float32)
    final_obs = np.zeros((n_steps, n_envs, obs_dim), dtype=np.float32)  # real next obs at an end
    rewards = np.zeros((n_steps, n_envs), dtype=np.float32)
    terminated = np.zeros((n_steps, n_envs), dtype=bool)
    truncated = np.zeros((n_steps, n_envs), dtype=bool)

    history: list[tuple[int, float]] = []
    info: dict[str, Any] = {k: [] for k in ("update_steps", "kl", "clip_fraction", "entropy",
                                            "epochs")}
    episode_return = np.zeros(n_envs)
    bar = Progress(total_steps, progress, desc="PPO")
    obs, _ = envs.reset(seed=seed)
    steps = 0
    with torch_threads(1):
        for update in range(n_updates):
            frac = 1.0 - update / n_updates if anneal else 1.0
            for group in optimizer.param_groups:
                group["lr"] = learning_rate * frac
            eps = clip_eps * frac

            with torch.no_grad():  # neither acting nor the rollout's old values need a graph
                for t in range(n_steps):
                    obs_buf[t] = obs
                    with torch.inference_mode():  # cheaper still; the action leaves as NumPy
                        actions[t] = actor.sample(torch.from_numpy(obs_buf[t])).numpy()
                    env_actions = (actions[t] if isinstance(actor, CategoricalHead)
                                   else np.clip(actions[t], actor.low, actor.high))
                    obs, rewards[t], terminated[t], truncated[t], step_info = envs.step(env_actions)
                    steps += n_envs
                    episode_return += rewards[t]
                    for i in np.flatnonzero(terminated[t] | truncated[t]):
                        final_obs[t, i] = step_info["final_obs"][i]
                        history.append((steps, float(episode_return[i])))
                        episode_return[i] = 0.0
                    bar.update(n_envs, history[-1][1] if history else None)

                # The old policy and values, evaluated once on the whole rollout.
                b_obs, b_actions = torch.from_numpy(obs_buf), torch.from_numpy(actions)
                old_log_probs, _ = actor.log_prob_entropy(b_obs, b_actions, entropy_fn)
                values = critic(b_obs).squeeze(-1)
                # V(s_{t+1}) is the next row's V(s) inside an episode, V(final obs) at its end.
                next_values = torch.empty_like(values)
                next_values[:-1] = values[1:]
                next_values[-1] = critic(torch.from_numpy(obs)).squeeze(-1)
                ended = torch.from_numpy(terminated | truncated)
                if ended.any():
                    next_values[ended] = critic(torch.from_numpy(final_obs)[ended]).squeeze(-1)
                advantages = gae(torch.from_numpy(rewards), values, next_values,
                                 torch.from_numpy(terminated), torch.from_numpy(truncated),
                                 gamma, lam)
                returns = advantages + values

            # Minibatches mix time steps and envs: flatten [T, N] to [T·N].
            b_obs = b_obs.reshape(rollout, obs_dim)
            b_actions = b_actions.reshape(rollout, *b_actions.shape[2:])
            b_old_log_probs, b_values = old_log_probs.reshape(-1), values.reshape(-1)
            b_advantages, b_returns = advantages.reshape(-1), returns.reshape(-1)
            epochs_run, kl_exceeded = 0, False
            while epochs_run < n_epochs and not kl_exceeded:
                # A single minibatch is the whole rollout: the order of a mean's terms is moot.
                batches = ([slice(None)] if batch_size == rollout
                           else torch.randperm(rollout).split(batch_size))
                for idx in batches:
                    mb_obs, mb_old_log_probs = b_obs[idx], b_old_log_probs[idx]
                    log_probs, entropy_of = actor.log_prob_entropy(mb_obs, b_actions[idx],
                                                                   entropy_fn)
                    if target_kl is not None:  # as SB3: no step once the policy moved too far
                        with torch.no_grad():
                            kl = float(kl_fn(log_probs, mb_old_log_probs))
                        kl_exceeded = kl > 1.5 * target_kl
                        if kl_exceeded:
                            break
                    adv = b_advantages[idx]
                    if adv.numel() > 1:  # normalised per minibatch: the loss's scale stays fixed
                        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                    ratio = ratio_fn(log_probs, mb_old_log_probs)
                    # With ent_coef = 0 the entropy adds no gradient: don't build its graph.
                    entropy = entropy_of() if ent_coef else torch.zeros(())
                    loss = ppo_loss(
                        policy_loss_fn(ratio, adv, eps),
                        value_loss_fn(critic(mb_obs).squeeze(-1), b_returns[idx], b_values[idx],
                                      value_clip),
                        entropy, vf_coef=vf_coef, ent_coef=ent_coef)
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(params, max_grad_norm)
                    optimizer.step()
                epochs_run += not kl_exceeded  # count the epochs that ran to the end

            with torch.no_grad():  # how far this update moved the policy, on its whole rollout
                log_probs, entropy_of = actor.log_prob_entropy(b_obs, b_actions, entropy_fn)
                info["update_steps"].append(steps)
                info["kl"].append(float(kl_fn(log_probs, b_old_log_probs)))
                info["clip_fraction"].append(float(clip_fraction(
                    ratio_fn(log_probs, b_old_log_probs), eps)))
                info["entropy"].append(float(entropy_of()))
                info["epochs"].append(epochs_run)
    bar.close()
    envs.close()

    @torch.inference_mode()  # no autograd bookkeeping at all: evaluation calls this per step
    def act(observation: Any) -> Any:
        return actor.greedy(torch.as_tensor(observation, dtype=torch.float32))

    info["wall_time"] = time.perf_counter() - start
    return TrainResult(act=act, history=history, model={"actor": actor, "critic": critic},
                       info=info)
