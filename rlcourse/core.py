"""What every agent shares: the contract, hyperparameters, envs, seeding, evaluation, progress.

**The agent contract.** Every agent of the course is one function

    train_<algo>(env_id, total_steps, seed=0, *, <rule>_fn=<reference rule>, ...,
                 progress=None, **hyperparameters) -> TrainResult

- ``env_id``: a registered Gymnasium id, or a function that makes the env (``EnvId``).
- ``total_steps``: the budget of env steps (summed over vectorised copies).
- ``seed``: seeds Python, NumPy, torch and the envs' resets; the same seed gives the same run.
- the learner's *rules* (``gae_fn``, ``target_fn``, ``loss_fn``, …): each a keyword argument whose
  default is the course's reference rule, called with the same arguments whatever the other
  options are. An exercise passes the learner's own function instead.
- ``hyperparameters``: keywords naming fields of the agent's frozen config dataclass
  (``PPOConfig``, ``DQNConfig``, …), one documented line per field; the names are shared across
  agents (``learning_rate``, ``hidden`` as a tuple of layer widths, ``anneal_lr``, ``gamma``, …).
  An unknown name is a TypeError that lists the valid ones.

It returns a :class:`TrainResult`: ``act(obs)`` is the greedy / deterministic action for one
unbatched observation, ``history`` is ``(env_steps, episode_return)`` for every finished training
episode in the order they finished, and ``config`` the hyperparameters the run used.

A learner's notebook may import this module (ARCHITECTURE.md lists the learner modules): of the
other rlcourse modules it imports only ``rlcourse.envs`` (which registers the course's
environments), so that it never hands out a reference solution.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import os
import random
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from rlcourse import envs as _envs  # noqa: F401  (registers the course's environments)

EnvId = str | Callable[[], gym.Env]


@dataclass
class TrainResult:
    """What every ``train_*`` function returns.

    ``act``: greedy / deterministic action for one unbatched observation.
    ``history``: ``(env_steps, episode_return)`` for every finished training episode, in order.
    ``model``: the trained network(s) or table, for the book to inspect.
    ``info``: anything else worth plotting (losses, diagnostics, wall time), keyed by name.
    ``config``: the frozen hyperparameters of the run (defaults included).
    """

    act: Callable[[Any], Any]
    history: list[tuple[int, float]]
    model: Any = None
    info: dict[str, Any] = field(default_factory=dict)
    config: Any = None


# ---- hyperparameters ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Hyperparameters:
    """Base of every agent's config: frozen, and checked when it is made."""

    def __post_init__(self) -> None:
        if hasattr(self, "hidden"):
            hidden = self.hidden
            if not (isinstance(hidden, tuple | list)
                    and all(isinstance(n, int) and n > 0 for n in hidden)):
                raise ValueError(f"hidden must be a tuple of layer widths such as (64, 64), got "
                                 f"{hidden!r}")
            object.__setattr__(self, "hidden", tuple(hidden))  # a list is stored as a tuple
        for name in ("gamma", "lam"):
            value = getattr(self, name, 0.0)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value}")


Config = TypeVar("Config", bound=Hyperparameters)


def configure(config_type: type[Config], hyperparameters: Mapping[str, Any]) -> Config:
    """``config_type(**hyperparameters)``; a TypeError names every unknown hyperparameter, with
    the closest valid names, and lists the valid ones."""
    names = [f.name for f in dataclasses.fields(config_type)]
    unknown = [k for k in hyperparameters if k not in names]
    if unknown:
        guesses = [f"{k!r} (did you mean {', '.join(map(repr, close))}?)" if (
            close := difflib.get_close_matches(k, names, n=2, cutoff=0.5)) else repr(k)
            for k in unknown]
        raise TypeError(f"unknown hyperparameter {', '.join(guesses)}; {config_type.__name__} "
                        f"has {', '.join(names)}")
    return config_type(**hyperparameters)


# ---- schedules ----------------------------------------------------------------------------------


def linear_schedule(step, start: float, end: float, duration: float):
    """A value that moves linearly from ``start`` to ``end`` over ``duration`` steps, then stays.

    $$x_t = (1 - f)\\,x_0 + f\\,x_\text{end},\\qquad f = \\min(1, t / T)$$

    The course's one schedule: ε of ε-greedy exploration, and every annealed learning rate or
    clip range (``end = 0``: the value falls to 0 at the end of training). ``step`` an int (a
    float is returned) or an array of steps (an array).
    """
    if duration <= 0:
        raise ValueError(f"duration must be positive, got {duration}")
    fraction = np.minimum(1.0, np.asarray(step) / duration)
    value = (1.0 - fraction) * start + fraction * end
    return float(value) if np.ndim(value) == 0 else value


# ---- environments -------------------------------------------------------------------------------


def make_env(env_id: EnvId) -> gym.Env:
    """The env ``env_id`` names: ``gym.make(env_id)``, or ``env_id()`` for a factory."""
    return gym.make(env_id) if isinstance(env_id, str) else env_id()


def require_spaces(who: str, observation_space: gym.Space, action_space: gym.Space, *,
                   observation: tuple[type[gym.Space], ...] = (gym.spaces.Box,),
                   action: tuple[type[gym.Space], ...]) -> None:
    """ValueError naming ``who`` and the spaces it got, unless both are of the kinds it needs."""
    if not (isinstance(observation_space, observation) and isinstance(action_space, action)):
        def kinds(types):
            return " or ".join(t.__name__ for t in types)

        def name(space):  # Box(4,), Discrete(2): the kind and the size, not every bound
            size = f"({space.n})" if isinstance(space, gym.spaces.Discrete) else space.shape
            return f"{type(space).__name__}{size}"

        raise ValueError(f"{who} needs a {kinds(action)} action space and a {kinds(observation)} "
                         f"observation space, got {name(action_space)} actions and "
                         f"{name(observation_space)} observations")


# ---- tensors -----------------------------------------------------------------------------------


def check_same_shape(**tensors: torch.Tensor) -> None:
    """ValueError naming every tensor's shape unless they all share one.

    The rules check their inputs with it: broadcasting ``[B, 1]`` against ``[B]`` would
    silently give a ``[B, B]`` result, a wrong loss that still trains a little.
    """
    shapes = {name: tuple(x.shape) for name, x in tensors.items()}
    if len(set(shapes.values())) > 1:
        raise ValueError(f"expected tensors of one shape, got {shapes} "
                         "(broadcasting [B, 1] against [B] would silently give a [B, B] result)")


def clip_grad_norm_(parameters, max_norm: float) -> torch.Tensor:
    """Scale the parameters' gradients, in place, so that their global L2 norm is at most
    ``max_norm``; return the norm before scaling.

    The operations of ``torch.nn.utils.clip_grad_norm_`` in its order (the same gradients, bit
    for bit: ``tests/test_core.py``) for what the course's agents hold: CPU tensors of one
    dtype. Torch's version checks and groups the tensors by device and dtype at every call,
    which costs as much as the arithmetic for small networks (here, best of 5: 61 µs a call
    against 36 for PPO's 12 tensors, 36 against 20 for DQN's 4), and DQN, A2C and PPO clip at
    every Adam step.
    """
    grads = [p.grad for p in parameters if p.grad is not None]
    total_norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total_norm + 1e-6), max=1.0))
    return total_norm


# ---- seeding, threads, progress -----------------------------------------------------------------


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, NumPy and torch; return a NumPy generator derived from ``seed``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


@contextlib.contextmanager
def torch_threads(n: int = 1) -> Iterator[None]:
    """Run the block with ``n`` torch threads, then restore the previous setting.

    Small MLPs on a 2-core machine are faster on one thread: the work per op is too small to
    amortise thread synchronisation, and a second thread fights the environment for the core.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def show_progress(progress: bool | None) -> bool:
    """Whether a training run shows a progress bar.

    ``None`` means: show it unless ``RLCOURSE_PROGRESS=0`` is set. The Makefile, the tests and
    nbgrader's config set it, so builds, tests and grading stay quiet.
    """
    if progress is not None:
        return progress
    return os.environ.get("RLCOURSE_PROGRESS", "1") != "0"


class Progress:
    """A tqdm bar over env steps that shows the latest episode return; a no-op when disabled.

    It writes to stdout: nbgrader scores a test cell with any stderr output as failed.
    """

    def __init__(self, total_steps: int, enabled: bool | None, desc: str = "train"):
        self.bar = None
        if show_progress(enabled):
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total_steps, desc=desc, file=sys.stdout, leave=False)

    def update(self, steps: int, last_return: float | None = None) -> None:
        if self.bar is not None:
            self.bar.update(steps)
            if last_return is not None:
                self.bar.set_postfix(ret=f"{last_return:.1f}", refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ---- networks and acting ------------------------------------------------------------------------


def mlp(sizes: list[int], activation: type[nn.Module] = nn.Tanh) -> nn.Sequential:
    """Fully connected network with ``activation`` between layers and none after the last."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


def greedy(logits_of: nn.Module) -> Callable[[Any], int]:
    """``act(obs)``: the action with the largest output of ``logits_of`` (logits or Q-values)."""

    @torch.inference_mode()  # evaluation calls this every step: no autograd bookkeeping at all
    def act(observation: Any) -> int:
        return int(logits_of(torch.as_tensor(observation, dtype=torch.float32)).argmax())

    return act


def evaluate(env_id: EnvId, act: Callable[[Any], Any], episodes: int = 20,
             seed: int = 10_000) -> np.ndarray:
    """Returns of ``episodes`` episodes run with ``act``; episode ``i`` resets with ``seed + i``."""
    env = make_env(env_id)
    returns = np.empty(episodes)
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns[i] = total
    env.close()
    return returns


def rollout_frames(
    env_id: str,
    act: Callable[[Any], Any],
    *,
    seed: int,
    max_steps: int | None = None,
    every: int = 1,
    **make_kwargs: Any,
) -> tuple[list[np.ndarray], float]:
    """One episode of ``act`` in ``env_id``, rendered: ``(frames, episode_return)``.

    The environment is made with ``render_mode="rgb_array"`` (and ``make_kwargs``) and reset
    with ``seed``. ``frames`` holds the first state, every ``every``-th step after it and the
    last one, as ``[H, W, 3]`` uint8 arrays; the episode stops after ``max_steps`` steps, if
    given, even if it has not ended. Feed the frames to :func:`rlcourse.plots.animation`.
    """
    # Gymnasium draws its classic environments with pygame, whose SDL probes for a display at
    # start and prints an error to stderr where there is none (a server, a headless build); an
    # rgb_array frame needs no display at all.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = gym.make(env_id, render_mode="rgb_array", **make_kwargs)
    obs, _ = env.reset(seed=seed)
    frames, total, steps, done = [env.render()], 0.0, 0, False
    while not done and (max_steps is None or steps < max_steps):
        obs, reward, terminated, truncated, _ = env.step(act(obs))
        total += float(reward)
        steps += 1
        done = terminated or truncated
        if steps % every == 0 or done or steps == max_steps:
            frames.append(env.render())
    env.close()
    return frames, total
