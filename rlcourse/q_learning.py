"""Chapter 1: Q-learning — tabular TD control, DQN's targets and target networks, and the agents.

Notation (the book's): a transition is (s, a, r, s', d) with d = 1 when the episode *terminated*
at s' (a terminal state: no future reward), and d = 0 otherwise — in particular when the episode
was merely *truncated* by a time limit, which says nothing about the value of s'. Every target
below bootstraps with (1 - d), so truncation bootstraps and termination does not.

The chapter's exact solutions (Bellman backups and value iteration on FrozenLake's and
CliffWalking's tables) are in :mod:`rlcourse.mdp`, DQN's replay buffer in :mod:`rlcourse.replay`,
its loop and target-network updates in :mod:`rlcourse.off_policy`, ε's linear schedule in
:func:`rlcourse.core.linear_schedule`.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rlcourse.core import (
    EnvId,
    Hyperparameters,
    Progress,
    TrainResult,
    clip_grad_norm_,
    configure,
    linear_schedule,
    make_env,
    mlp,
    require_spaces,
    seed_everything,
)
from rlcourse.off_policy import OffPolicyConfig, hard_update, soft_update, train_loop
from rlcourse.replay import ReplayBuffer
from rlcourse.rollout import RolloutCollector, recorded_env

# ---- tabular TD rules -------------------------------------------------------------------------


def td_error(q: np.ndarray, s, a, r, s_next, terminated, gamma: float):
    """Q-learning's TD error of a transition (or of arrays of transitions).

    $$\\delta = r + \\gamma\\,(1 - d)\\,\\max_{a'} Q(s', a') - Q(s, a)$$

    ``q`` [S, A]; ``s, a, r, s_next, terminated`` scalars or equal-shape arrays (d = terminated).
    Returns a float (or an array of that shape). Truncated transitions pass ``terminated=False``.
    """
    # np.where, not (1 - d) * max: a terminal state's row may hold -inf (masked actions).
    bootstrap = np.where(terminated, 0.0, q[s_next].max(axis=-1))
    delta = r + gamma * bootstrap - q[s, a]
    return float(delta) if np.ndim(delta) == 0 else delta


def q_learning_update(q: np.ndarray, s: int, a: int, r: float, s_next: int, terminated: bool,
                      alpha: float, gamma: float) -> float:
    """The new value of Q(s, a) after one Q-learning step (the caller writes it into the table).

    $$Q(s, a) \\leftarrow Q(s, a) + \\alpha\\,\\big[r + \\gamma\\,(1 - d)\\,\\max_{a'} Q(s', a')
    - Q(s, a)\\big]$$

    ``q`` [S, A] is not modified. With α = 1 the new value is the target itself.
    """
    return float(q[s, a] + alpha * td_error(q, s, a, r, s_next, terminated, gamma))


def sarsa_update(q: np.ndarray, s: int, a: int, r: float, s_next: int, a_next: int,
                 terminated: bool, alpha: float, gamma: float) -> float:
    """The new value of Q(s, a) after one SARSA step: the action actually taken next, not the max.

    $$Q(s, a) \\leftarrow Q(s, a) + \\alpha\\,\\big[r + \\gamma\\,(1 - d)\\,Q(s', a')
    - Q(s, a)\\big]$$
    """
    bootstrap = 0.0 if terminated else q[s_next, a_next]
    return float(q[s, a] + alpha * (r + gamma * bootstrap - q[s, a]))


def double_q_learning_update(q_a: np.ndarray, q_b: np.ndarray, s: int, a: int, r: float,
                             s_next: int, terminated: bool, alpha: float, gamma: float) -> float:
    """The new value of Q_A(s, a) in Double Q-learning: Q_A selects, Q_B evaluates.

    $$Q_A(s, a) \\leftarrow Q_A(s, a) + \\alpha\\,\\big[r + \\gamma\\,(1 - d)\\,
    Q_B\\big(s', \\arg\\max_{a'} Q_A(s', a')\\big) - Q_A(s, a)\\big]$$

    (The agent flips a fair coin each step to decide which table is A; ties in the argmax go to
    the first action.)
    """
    bootstrap = 0.0 if terminated else q_b[s_next, int(np.argmax(q_a[s_next]))]
    return float(q_a[s, a] + alpha * (r + gamma * bootstrap - q_a[s, a]))


# ---- exploration ---------------------------------------------------------------------------------


def epsilon_greedy(q_values: np.ndarray, epsilon: float, rng: np.random.Generator) -> int:
    """With probability ε a uniformly random action, otherwise a greedy one (ties at random).

    $$\\pi(a \\mid s) = \\frac{\\varepsilon}{|\\mathcal A|} + (1 - \\varepsilon)\\,
    \\frac{[a \\in \\arg\\max Q(s, \\cdot)]}{|\\arg\\max Q(s, \\cdot)|}$$

    ``q_values`` [A] of one state. Breaking ties at random matters when Q starts at 0: ``argmax``
    would always pick action 0 and never try the others.
    """
    if rng.random() < epsilon:
        return int(rng.integers(len(q_values)))
    best = np.flatnonzero(q_values == q_values.max())
    return int(best[0] if len(best) == 1 else best[rng.integers(len(best))])


def exponential_epsilon(step, start: float = 1.0, end: float = 0.05, decay: float = 0.999):
    """ε shrinks by the factor ``decay`` each step and is floored at ``end``.

    $$\\varepsilon_t = \\max(\\varepsilon_{\\min},\\ \\varepsilon_0\\,\\lambda^t)$$
    """
    return np.maximum(end, start * decay ** np.asarray(step, dtype=float))


# ---- tabular agents ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TabularConfig(Hyperparameters):
    """The hyperparameters of the tabular agents (Q-learning, SARSA, Double Q-learning)."""

    learning_rate: float = 0.5
    """the step size α the update rule moves Q(s, a) by"""
    gamma: float = 1.0
    """discount γ"""
    epsilon: float | Callable[[int], float] = 0.1
    """ε of the ε-greedy behaviour: a constant, or a schedule step -> ε (a
    core.linear_schedule partial, say)"""


def _epsilon_at(epsilon: float | Callable[[int], float], step: int) -> float:
    return float(epsilon(step)) if callable(epsilon) else float(epsilon)


def _mask_illegal(q_tables: list[np.ndarray], s: int, info: dict) -> None:
    """Set Q(s, a) = -inf for the actions an env marks illegal in ``info["action_mask"]``.

    Then the greedy choice and the max of the target ignore them without any special case.
    (MaximizationBias-v0 and Taxi-v4 report masks; a terminal state's all-zero mask is skipped.)
    """
    mask = info.get("action_mask")
    if mask is not None and mask.any() and not mask.all():
        for q in q_tables:
            q[s, mask == 0] = -np.inf


def _explore(policy_fn, q_row: np.ndarray, epsilon: float, rng: np.random.Generator) -> int:
    """``policy_fn`` over the legal actions (those whose Q is not -inf) of one state."""
    legal = np.flatnonzero(q_row > -np.inf)
    if len(legal) == len(q_row):
        return policy_fn(q_row, epsilon, rng)
    return int(legal[policy_fn(q_row[legal], epsilon, rng)])


class _TabularEnv:
    """A tabular agent's env (``Discrete`` states and actions) and its zero tables Q [S, A].

    It records each finished episode's return from Gymnasium's ``RecordEpisodeStatistics``, as
    the rollout collector does, and masks the actions the env reports illegal in every table.
    A TD agent updates between every two steps, so it steps one env itself, not a vector env.
    """

    def __init__(self, env_id: EnvId, who: str, n_tables: int, total_steps: int,
                 progress: bool | None):
        self.env = recorded_env(env_id)
        require_spaces(who, self.env.observation_space, self.env.action_space,
                       observation=(gym.spaces.Discrete,), action=(gym.spaces.Discrete,))
        shape = (self.env.observation_space.n, self.env.action_space.n)
        self.tables = [np.zeros(shape) for _ in range(n_tables)]
        self.history: list[tuple[int, float]] = []
        self._bar = Progress(total_steps, progress, who)

    def reset(self, seed: int | None = None) -> int:
        s, info = self.env.reset(seed=seed)
        _mask_illegal(self.tables, s, info)
        return s

    def step(self, step: int, a: int) -> tuple[int, float, bool, bool]:
        """Env step number ``step`` (from 0) with action ``a``: ``(s', r, terminated, ended)``."""
        s_next, r, terminated, truncated, info = self.env.step(a)
        _mask_illegal(self.tables, s_next, info)
        if terminated or truncated:
            self.history.append((step + 1, float(info["episode"]["r"])))
            self._bar.update(0, self.history[-1][1])
        self._bar.update(1)
        return s_next, float(r), terminated, terminated or truncated

    def close(self) -> None:
        self._bar.close()
        self.env.close()


def _greedy_act(q: np.ndarray) -> Callable[[Any], int]:
    return lambda obs: int(np.argmax(q[int(obs)]))


def train_q_learning(env_id: EnvId, total_steps: int, seed: int = 0, *,
                     update_fn=q_learning_update, policy_fn=epsilon_greedy,
                     progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """Tabular Q-learning with ε-greedy behaviour on a discrete env; hyperparameters:
    :class:`TabularConfig`.

    Every step: an action by ``policy_fn(Q[s], ε, rng)``, then ``Q[s, a] = update_fn(Q, s, a,
    r, s', terminated, α, γ)``. ``result.model`` is the table Q [S, A]; ``result.act`` is greedy
    in it.
    """
    config = configure(TabularConfig, hyperparameters)
    rng = seed_everything(seed)
    env = _TabularEnv(env_id, "train_q_learning", 1, total_steps, progress)
    (q,) = env.tables
    s = env.reset(seed)
    for step in range(total_steps):
        a = _explore(policy_fn, q[s], _epsilon_at(config.epsilon, step), rng)
        s_next, r, terminated, ended = env.step(step, a)
        q[s, a] = update_fn(q, s, a, r, s_next, terminated, config.learning_rate, config.gamma)
        s = env.reset() if ended else s_next
    env.close()
    return TrainResult(_greedy_act(q), env.history, q, config=config)


def train_sarsa(env_id: EnvId, total_steps: int, seed: int = 0, *,
                update_fn=sarsa_update, policy_fn=epsilon_greedy,
                progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """Tabular SARSA: on-policy, it bootstraps from the next action the ε-greedy policy takes;
    hyperparameters: :class:`TabularConfig`."""
    config = configure(TabularConfig, hyperparameters)
    rng = seed_everything(seed)
    env = _TabularEnv(env_id, "train_sarsa", 1, total_steps, progress)
    (q,) = env.tables
    s = env.reset(seed)
    a = _explore(policy_fn, q[s], _epsilon_at(config.epsilon, 0), rng)
    for step in range(total_steps):
        s_next, r, terminated, ended = env.step(step, a)
        # The next action is chosen before the update: it is part of the target.
        a_next = _explore(policy_fn, q[s_next], _epsilon_at(config.epsilon, step + 1), rng)
        q[s, a] = update_fn(q, s, a, r, s_next, a_next, terminated, config.learning_rate,
                            config.gamma)
        s, a = s_next, a_next
        if ended:
            s = env.reset()
            a = _explore(policy_fn, q[s], _epsilon_at(config.epsilon, step + 1), rng)
    env.close()
    return TrainResult(_greedy_act(q), env.history, q, config=config)


def train_double_q_learning(env_id: EnvId, total_steps: int, seed: int = 0, *,
                            update_fn=double_q_learning_update, policy_fn=epsilon_greedy,
                            progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """Tabular Double Q-learning (van Hasselt 2010): two tables, a coin flip picks which learns;
    hyperparameters: :class:`TabularConfig`.

    Behaviour is ε-greedy in Q_1 + Q_2. ``result.model`` is the pair ``(Q_1, Q_2)``.
    """
    config = configure(TabularConfig, hyperparameters)
    rng = seed_everything(seed)
    env = _TabularEnv(env_id, "train_double_q_learning", 2, total_steps, progress)
    q1, q2 = env.tables
    s = env.reset(seed)
    for step in range(total_steps):
        a = _explore(policy_fn, q1[s] + q2[s], _epsilon_at(config.epsilon, step), rng)
        s_next, r, terminated, ended = env.step(step, a)
        learner, evaluator = (q1, q2) if rng.random() < 0.5 else (q2, q1)
        learner[s, a] = update_fn(learner, evaluator, s, a, r, s_next, terminated,
                                  config.learning_rate, config.gamma)
        s = env.reset() if ended else s_next
    env.close()
    return TrainResult(_greedy_act(q1 + q2), env.history, (q1, q2), config=config)


def greedy_path(env_id: EnvId, act: Callable[[Any], int], max_steps: int = 100,
                seed: int = 0) -> list[int]:
    """The states one episode visits under ``act`` (start state included), at most ``max_steps``."""
    env = make_env(env_id)
    s, _ = env.reset(seed=seed)
    path = [int(s)]
    for _ in range(max_steps):
        s, _, terminated, truncated, _ = env.step(act(s))
        path.append(int(s))
        if terminated or truncated:
            break
    env.close()
    return path


# ---- Sutton & Barto, Figure 6.5, vectorised over runs --------------------------------------------


def _epsilon_greedy_rows(q: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """``epsilon_greedy`` applied to every row of ``q`` [runs, A] at once -> actions [runs]."""
    runs, n = q.shape
    # Uniform among the maxima: the largest of uniform noise restricted to the tied entries.
    greedy = np.argmax(rng.random(q.shape) * (q == q.max(axis=1, keepdims=True)), axis=1)
    return np.where(rng.random(runs) < epsilon, rng.integers(n, size=runs), greedy)


def maximization_bias_experiment(runs: int = 10_000, episodes: int = 300, *, double: bool = False,
                                 n_b_actions: int = 10, alpha: float = 0.1, epsilon: float = 0.1,
                                 gamma: float = 1.0, reward_mean: float = -0.1,
                                 reward_std: float = 1.0, seed: int = 0) -> np.ndarray:
    """Fraction of runs that go *left* from A in each episode: Sutton & Barto's Figure 6.5.

    ``runs`` independent (Double) Q-learning agents on ``MaximizationBias-v0``'s MDP, updated in
    lock step with NumPy (the MDP is simulated here, vectorised over runs; the tests check it
    against the Gymnasium env). Returns an array [episodes]. Optimal ε-greedy behaviour goes left
    with probability ε/2 (exploration only).
    """
    rng = np.random.default_rng(seed)
    n_tables = 2 if double else 1
    q_a = np.zeros((n_tables, runs, 2))  # Q(A, ·): [left, right]
    q_b = np.zeros((n_tables, runs, n_b_actions))
    rows = np.arange(runs)
    left_fraction = np.empty(episodes)
    for episode in range(episodes):
        a = _epsilon_greedy_rows(q_a.sum(axis=0), epsilon, rng)
        left = a == 0
        left_fraction[episode] = left.mean()
        # Update Q(A, a). Double Q: a coin picks the learning table, the other one evaluates.
        learn = rng.integers(n_tables, size=runs)
        evaluate = (learn + 1) % n_tables  # == learn for plain Q-learning
        best_b = np.argmax(q_b[learn, rows], axis=1)
        target = np.where(left, gamma * q_b[evaluate, rows, best_b], 0.0)
        q_a[learn, rows, a] += alpha * (target - q_a[learn, rows, a])
        # Runs that went left act in B and terminate with a noisy reward.
        b = _epsilon_greedy_rows(q_b.sum(axis=0), epsilon, rng)
        reward = rng.normal(reward_mean, reward_std, size=runs)
        learn = rng.integers(n_tables, size=runs)
        i = rows[left]
        q_b[learn[i], i, b[i]] += alpha * (reward[i] - q_b[learn[i], i, b[i]])
    return left_fraction


# ---- linear function approximation: the deadly triad (Sutton & Barto, Example 11.1) --------------

BAIRD_STATES = 7
"""Baird's counterexample: six upper states and one lower state (the last), two actions."""

BAIRD_INITIAL_WEIGHTS = np.array([1.0, 1, 1, 1, 1, 1, 10, 1])
"""Sutton & Barto's starting point: every true value is 0, and the weights need not move far."""


def baird_features() -> np.ndarray:
    """The ``[7, 8]`` feature matrix: upper state i has value ``2 w_i + w_7``, the lower state
    ``w_6 + 2 w_7``. Eight independent-looking weights for seven states: the true values (all
    0) are representable, so nothing here is an approximation error."""
    x = np.zeros((BAIRD_STATES, 8))
    x[np.arange(6), np.arange(6)] = 2.0
    x[:6, 7] = 1.0
    x[6, 6], x[6, 7] = 1.0, 2.0
    return x


def baird_behaviour(rng: np.random.Generator) -> tuple[str, int]:
    """One action of the behaviour policy, from any state: *dashed* (probability 6/7) jumps to
    one of the upper states at random, *solid* (1/7) goes to the lower state. Rewards are 0."""
    if rng.random() < 6 / 7:
        return "dashed", int(rng.integers(6))
    return "solid", 6


def linear_td_update(w: np.ndarray, x: np.ndarray, x_next: np.ndarray, reward: float,
                     rho: float, gamma: float, alpha: float) -> np.ndarray:
    r"""Off-policy semi-gradient TD(0) with linear values $v(s) = w^\top x(s)$:

    $$w \leftarrow w + \alpha\,\rho\,\delta\,x, \qquad \delta = r + \gamma\,w^\top x' - w^\top x$$

    ``rho`` $= \pi(a|s)/b(a|s)$ reweights the behaviour policy's action to the target policy's;
    ``rho = 1`` is on-policy TD. Semi-gradient: the target $r + \gamma w^\top x'$ is treated as a
    constant, which is what lets the three ingredients together diverge.
    """
    delta = reward + gamma * w @ x_next - w @ x
    return w + alpha * rho * delta * x


def tdc_update(w: np.ndarray, h: np.ndarray, x: np.ndarray, x_next: np.ndarray, reward: float,
               rho: float, gamma: float, alpha: float,
               beta: float) -> tuple[np.ndarray, np.ndarray]:
    r"""TD with gradient correction (TDC, Sutton et al. 2009), a gradient-TD method: true
    stochastic gradient descent on the projected Bellman error, with a second weight vector
    $h$ that tracks $\mathbb E[\rho\,\delta\,x]$ expressed in the features:

    $$w \leftarrow w + \alpha\,\rho\,\big(\delta\,x - \gamma\,x'\,(x^\top h)\big), \qquad
      h \leftarrow h + \beta\,\big(\rho\,\delta - x^\top h\big)\,x$$

    The correction term removes the part of the semi-gradient step that pushes along the
    bootstrapped next state; ``beta`` should be larger than ``alpha`` ($h$ must keep up).
    """
    delta = reward + gamma * w @ x_next - w @ x
    w_new = w + alpha * rho * (delta * x - gamma * x_next * (x @ h))
    h_new = h + beta * (rho * delta - x @ h) * x
    return w_new, h_new


def baird_experiment(method: str, steps: int, seed: int, *, alpha: float = 0.01,
                     beta: float = 0.05, gamma: float = 0.99) -> np.ndarray:
    """Weights ``[steps + 1, 8]`` of one run on Baird's counterexample, from
    :data:`BAIRD_INITIAL_WEIGHTS`, states drawn by the behaviour policy.

    ``method``: ``"off-policy TD"`` evaluates the target policy (always *solid*) from the
    behaviour policy's data with importance ratios (7 for solid, 0 for dashed); ``"on-policy
    TD"`` evaluates the behaviour policy itself (ratio 1, the same data and features);
    ``"TDC"`` is off-policy like the first, with :func:`tdc_update`.
    """
    if method not in ("off-policy TD", "on-policy TD", "TDC"):
        raise ValueError(f"method must be 'off-policy TD', 'on-policy TD' or 'TDC', got {method!r}")
    rng = np.random.default_rng(seed)
    features = baird_features()
    w, h = BAIRD_INITIAL_WEIGHTS.copy(), np.zeros(8)
    state = int(rng.integers(BAIRD_STATES))
    history = [w.copy()]
    for _ in range(steps):
        action, next_state = baird_behaviour(rng)
        rho = 1.0 if method == "on-policy TD" else (7.0 if action == "solid" else 0.0)
        x, x_next = features[state], features[next_state]
        if method == "TDC":
            w, h = tdc_update(w, h, x, x_next, 0.0, rho, gamma, alpha, beta)
        else:
            w = linear_td_update(w, x, x_next, 0.0, rho, gamma, alpha)
        history.append(w.copy())
        state = next_state
    return np.array(history)


# ---- DQN targets and target networks -------------------------------------------------------------


def _check_target_inputs(rewards, terminated, **next_q) -> None:
    if rewards.ndim != 1 or terminated.shape != rewards.shape:
        raise ValueError(f"rewards and terminated must both have shape [B], got "
                         f"{tuple(rewards.shape)} and {tuple(terminated.shape)}")
    for name, values in next_q.items():
        if values.ndim != 2 or values.shape[0] != rewards.shape[0]:
            raise ValueError(f"{name} must have shape [B, A] = [{rewards.shape[0]}, A], got "
                             f"{tuple(values.shape)}")


def dqn_target(rewards: torch.Tensor, next_q_target: torch.Tensor, terminated: torch.Tensor,
               gamma: float) -> torch.Tensor:
    """DQN's regression target, evaluated with the target network θ⁻.

    $$y = r + \\gamma\\,(1 - d)\\,\\max_{a'} Q_{\\theta^-}(s', a')$$

    ``rewards`` [B], ``next_q_target`` [B, A] = Q_θ⁻(s', ·), ``terminated`` [B] (1.0 = terminal)
    -> [B].
    """
    _check_target_inputs(rewards, terminated, next_q_target=next_q_target)
    return rewards + gamma * (1.0 - terminated) * next_q_target.max(dim=1).values


def double_dqn_target(rewards: torch.Tensor, next_q_target: torch.Tensor,
                      next_q_online: torch.Tensor, terminated: torch.Tensor,
                      gamma: float) -> torch.Tensor:
    """Double DQN's target: the online network θ selects a', the target network θ⁻ evaluates it.

    $$y = r + \\gamma\\,(1 - d)\\,Q_{\\theta^-}\\big(s', \\arg\\max_{a'} Q_\\theta(s', a')\\big)$$

    ``rewards`` [B], ``next_q_target`` [B, A] = Q_θ⁻(s', ·), ``next_q_online`` [B, A] = Q_θ(s', ·),
    ``terminated`` [B] -> [B].
    """
    _check_target_inputs(rewards, terminated, next_q_target=next_q_target,
                         next_q_online=next_q_online)
    if next_q_online.shape != next_q_target.shape:
        raise ValueError(f"next_q_online {tuple(next_q_online.shape)} and next_q_target "
                         f"{tuple(next_q_target.shape)} must have the same shape")
    best = next_q_online.argmax(dim=1, keepdim=True)
    return rewards + gamma * (1.0 - terminated) * next_q_target.gather(1, best).squeeze(1)


def _numpy_q_values(net: nn.Sequential) -> Callable[[np.ndarray], np.ndarray]:
    """Q-values of ONE observation from a ReLU ``mlp``, computed in NumPy.

    For a single small input a torch forward pass is almost all dispatch overhead (~50 µs here);
    the same three matrix-vector products in NumPy take ~9 µs, and acting happens every env step.
    The arrays are views of the live parameters, so every in-place optimizer step shows at once.
    """
    linears = [m for m in net if isinstance(m, nn.Linear)]
    if len(linears) + sum(isinstance(m, nn.ReLU) for m in net) != len(net):
        raise ValueError("expected an mlp of Linear and ReLU layers")
    layers = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in linears]

    def q_values(obs: np.ndarray) -> np.ndarray:
        h = np.asarray(obs, dtype=np.float32).ravel()
        for w, b in layers[:-1]:
            h = np.maximum(w @ h + b, 0.0)
        w, b = layers[-1]
        return w @ h + b

    return q_values


# ---- DQN -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DQNConfig(OffPolicyConfig):
    """DQN's hyperparameters: rl-zoo's CartPole-v1 settings (lr 2.3e-3, batch 64, buffer 100k, 128
    gradient steps every 256 env steps, the target copied once per round, ε to 0.04 over 16 %),
    except the network: one hidden layer of 256 ReLUs instead of two. It solves CartPole-v1 as
    reliably in our runs and costs half as much per gradient step (no 256×256 matrix product).
    The shared fields are :class:`rlcourse.off_policy.OffPolicyConfig`'s, with DQN's defaults."""

    hidden: tuple[int, ...] = (256,)
    """hidden layer widths of the Q-network (ReLU)"""
    learning_rate: float = 2.3e-3
    """Adam's learning rate"""
    batch_size: int = 64
    """transitions per minibatch, drawn uniformly from the replay buffer"""
    buffer_size: int = 100_000
    """capacity of the replay buffer"""
    tau: float = 1.0
    """how the target network is updated: 1 is a hard copy (DQN), less is Polyak averaging"""
    learning_starts: int = 1_000
    """env steps before the first training round"""
    train_freq: int = 256
    """env steps between two training rounds"""
    gradient_steps: int = 128
    """Adam steps per training round"""
    anneal_lr: bool = False
    """the learning rate falls linearly to 0 over training: the last updates only fine-tune"""
    double_dqn: bool = False
    """the target rule also gets the online network's Q-values at s' (Double DQN's selection):
    ``target_fn(rewards, Q_θ⁻(s'), Q_θ(s'), terminated, γ)``, as double_dqn_target takes them"""
    target_network: bool = True
    """targets from a target network θ⁻; False: from the online network itself"""
    target_update_interval: int = 128
    """gradient steps between two updates of the target network"""
    exploration_fraction: float = 0.16
    """share of the run over which ε falls linearly from epsilon_start to epsilon_end"""
    epsilon_start: float = 1.0
    """ε at the start"""
    epsilon_end: float = 0.04
    """ε after exploration_fraction of the run"""
    max_grad_norm: float = 10.0
    """gradients are clipped to this global norm"""


def train_dqn(env_id: EnvId, total_steps: int, seed: int = 0, *,
              target_fn: Callable[..., torch.Tensor] = dqn_target, buffer_cls=ReplayBuffer,
              progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """DQN (Mnih et al. 2015) with a replay buffer and a target network; hyperparameters:
    :class:`DQNConfig`.

    :func:`rlcourse.off_policy.train_loop` with ε-greedy steps in one env, which fill the buffer
    (``buffer_cls(capacity, obs_shape, seed=seed)``, :class:`rlcourse.replay.ReplayBuffer` by
    default; a learner's buffer whose ``sample`` returns a plain 5-tuple plugs in too). Every
    ``train_freq`` env steps (once more than ``learning_starts`` are stored) a round of
    ``gradient_steps`` Adam steps on the Huber loss between Q_θ(s, a) and the regression target
    ``target_fn(rewards, Q_θ⁻(s', ·), terminated, γ)``; with ``double_dqn`` the rule gets the
    online network's values too, ``target_fn(rewards, Q_θ⁻(s', ·), Q_θ(s', ·), terminated, γ)``
    (:func:`double_dqn_target`). Every ``target_update_interval`` gradient steps the target
    network follows the online one (:func:`rlcourse.off_policy.hard_update` for ``tau=1``,
    :func:`rlcourse.off_policy.soft_update` otherwise).

    ``result.info``: ``wall_time`` (s); ``losses`` and ``q_means`` as ``(env_steps, mean over the
    round)``; the replay ``buffer`` (its transitions in insertion order, for inspection).
    """
    config = configure(DQNConfig, hyperparameters)
    start_time = time.perf_counter()
    rng = seed_everything(seed)
    collector = RolloutCollector(env_id, 1, seed, who="train_dqn", actions=(gym.spaces.Discrete,),
                                 total_steps=total_steps, progress=progress)
    obs_shape = collector.observation_space.shape
    online = mlp([int(np.prod(obs_shape)), *config.hidden, int(collector.action_space.n)],
                 nn.ReLU)
    target = copy.deepcopy(online) if config.target_network else online
    # fused Adam: one kernel for all parameters, ~5x faster than the default for small nets.
    optimizer = torch.optim.Adam(online.parameters(), lr=config.learning_rate, fused=True)
    buffer = buffer_cls(config.buffer_size, obs_shape, seed=seed)
    q_values = _numpy_q_values(online)  # acting: one observation at a time, no autograd
    targets = _TargetRule(target_fn, target, online, config.gamma, config.double_dqn)

    # ε of every step, computed once: falling linearly over exploration_fraction of the run.
    epsilons = linear_schedule(np.arange(total_steps), config.epsilon_start, config.epsilon_end,
                               config.exploration_fraction * total_steps).tolist()

    def explore(obs: np.ndarray, steps: int) -> np.ndarray:
        return np.array([epsilon_greedy(q_values(obs[0]), epsilons[steps], rng)])

    losses, q_means, round_sums = [], [], [0.0, 0.0]

    def update(batch, k: int) -> tuple[()]:
        if config.anneal_lr:  # from the round's last env step
            optimizer.param_groups[0]["lr"] = linear_schedule(
                collector.steps - 1, config.learning_rate, 0.0, total_steps)
        loss, q = _gradient_step(batch, online, optimizer, targets, config.max_grad_norm)
        if config.target_network and k % config.target_update_interval == 0:
            (hard_update(target, online) if config.tau == 1.0
             else soft_update(target, online, config.tau))
        round_sums[0] += loss
        round_sums[1] += q
        if k % config.gradient_steps == 0:  # a round's last step: its means
            losses.append((collector.steps, round_sums[0] / config.gradient_steps))
            q_means.append((collector.steps, round_sums[1] / config.gradient_steps))
            round_sums[:] = [0.0, 0.0]
        return ()

    train_loop(collector, buffer, explore, update, config, total_steps)

    def act(observation) -> int:
        return int(np.argmax(q_values(observation)))

    info = {"wall_time": time.perf_counter() - start_time, "losses": losses, "q_means": q_means,
            "buffer": buffer}
    return TrainResult(act, collector.history, online, info, config)


class _TargetRule:
    """The regression target of a batch, by the learner's rule: ``target_fn`` gets the target
    network's Q-values at s', and with ``double_dqn`` the online network's too."""

    def __init__(self, target_fn: Callable[..., torch.Tensor], target: nn.Module,
                 online: nn.Module, gamma: float, double_dqn: bool):
        self.target_fn, self.target, self.online, self.gamma = target_fn, target, online, gamma
        self.double_dqn = double_dqn

    @torch.no_grad()  # a target is a constant of the regression
    def __call__(self, rewards: torch.Tensor, next_obs: torch.Tensor,
                 terminated: torch.Tensor) -> torch.Tensor:
        next_q_target = self.target(next_obs)
        if self.double_dqn:
            return self.target_fn(rewards, next_q_target, self.online(next_obs), terminated,
                                  self.gamma)
        return self.target_fn(rewards, next_q_target, terminated, self.gamma)


def _gradient_step(batch, online: nn.Module, optimizer: torch.optim.Optimizer,
                   targets: _TargetRule, max_grad_norm: float) -> tuple[float, float]:
    """One Adam step on the Huber loss between Q_θ(s, a) and the target; (loss, mean Q_θ(s, a))."""
    obs, actions, rewards, next_obs, terminated = batch  # a plain tuple from a learner's buffer
    y = targets(rewards, next_obs, terminated)
    q = online(obs).gather(1, actions[:, None]).squeeze(1)
    loss = F.smooth_l1_loss(q, y)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    clip_grad_norm_(online.parameters(), max_grad_norm)
    optimizer.step()
    return loss.item(), q.mean().item()
