r"""Reinforcement learning for language models, small enough to train on a CPU in seconds.

A tiny causal transformer (:class:`TinyTransformer`) learns the task of
:mod:`rlcourse.envs.sort_digits` — sort five digits, reward 1 for the right answer — first by
imitation (supervised fine-tuning, :func:`train_sft`), then from the reward: GRPO
(:func:`train_grpo`, Shao et al., 2024), PPO with a value head and a KL penalty in the reward as
RLHF used it (:func:`train_rlhf`, Ouyang et al., 2022), and DPO on preference pairs
(:func:`train_dpo`, Rafailov et al., 2023).

The rules are small functions of tensors. Shapes: ``B`` answers, ``L`` answer tokens (padded),
``V`` output tokens. ``mask`` ``[B, L]`` is 1 for an answer's tokens (its end token included) and
0 for the padding after it. ``log_probs`` are $\log\pi_\theta(o_t\mid q, o_{<t})$ of the policy
being trained (with gradient), ``old_log_probs`` those of the policy that sampled the answers and
``ref_log_probs`` those of the frozen reference policy (the SFT model): both constants.

Every agent keeps the contract of :mod:`rlcourse.core`: ``env_id`` is ``"SortDigits-v0"`` or
``"SortDigitsLoophole-v0"`` (whose faulty checker has a loophole), and ``total_steps`` counts
episodes — one episode is one prompt and one answer, so the budget is the number of answers
sampled (for SFT, demonstrations seen; for DPO, answers sampled from the reference to build the
pairs). ``result.act(obs)`` is the greedy next token for an observation of the environment.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rlcourse.actor_critic import gae
from rlcourse.core import (
    EnvId,
    Hyperparameters,
    Progress,
    TrainResult,
    check_same_shape,
    clip_grad_norm_,
    configure,
    make_env,
    seed_everything,
    torch_threads,
)
from rlcourse.envs import sort_digits as task
from rlcourse.ppo import clipped_surrogate, probability_ratio, value_loss

OUTPUTS = task.PAD  # the model never emits the padding token: it predicts ids 0..PAD-1


# ---- the model -----------------------------------------------------------------------------------


class TinyTransformer(nn.Module):
    """A decoder-only transformer: token and position embeddings, ``n_layers`` pre-norm blocks of
    causal self-attention and an MLP, a final layer norm and a linear head to the next-token
    logits; with ``value_head``, also a linear head to a value per position (RLHF's PPO).

    ``forward(tokens [B, T])`` returns logits ``[B, T, OUTPUTS]`` (position ``t`` predicts token
    ``t + 1``), or ``(logits, values [B, T])`` with the value head.
    """

    def __init__(self, d_model: int = 64, n_layers: int = 2, n_heads: int = 4,
                 value_head: bool = False):
        super().__init__()
        self.sizes = {"d_model": d_model, "n_layers": n_layers, "n_heads": n_heads}
        self.token = nn.Embedding(len(task.VOCABULARY), d_model)
        self.position = nn.Embedding(task.CONTEXT, d_model)
        self.blocks = nn.ModuleList(
            nn.TransformerEncoderLayer(d_model, n_heads, 4 * d_model, dropout=0.0,
                                       activation="gelu", batch_first=True, norm_first=True)
            for _ in range(n_layers))
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, OUTPUTS)
        self.value = nn.Linear(d_model, 1) if value_head else None
        mask = torch.triu(torch.full((task.CONTEXT, task.CONTEXT), -math.inf), diagonal=1)
        self.register_buffer("causal", mask, persistent=False)
        self.calls = 0  # sequences run through the model, for the cost of each method

    def forward(self, tokens: torch.Tensor) -> Any:
        if tokens.ndim != 2 or tokens.shape[1] > task.CONTEXT:
            raise ValueError(f"expected tokens [B, T] with T <= {task.CONTEXT}, got "
                             f"{tuple(tokens.shape)}")
        self.calls += len(tokens)
        width = tokens.shape[1]
        h = self.token(tokens) + self.position(torch.arange(width))
        for block in self.blocks:
            h = block(h, src_mask=self.causal[:width, :width], is_causal=True)
        h = self.norm(h)
        if self.value is None:
            return self.head(h)
        return self.head(h), self.value(h).squeeze(-1)


def logits_of(model: nn.Module, tokens: torch.Tensor) -> torch.Tensor:
    """The model's next-token logits, whether or not it has a value head."""
    out = model(tokens)
    return out[0] if isinstance(out, tuple) else out


@torch.no_grad()
def generate(model: nn.Module, prompts: torch.Tensor, generator: torch.Generator | None = None,
             *, greedy: bool = False) -> torch.Tensor:
    """Answers ``[B, L]`` to ``prompts`` ``[B, PROMPT]``, one token at a time: sampled from the
    model's softmax (with ``generator``) or, with ``greedy``, its most likely token. An answer
    ends at its end token or after ``MAX_ANSWER`` tokens; shorter ones are padded. ``L`` is the
    longest answer's length."""
    sequence = prompts
    done = torch.zeros(len(prompts), dtype=torch.bool)
    for _ in range(task.MAX_ANSWER):
        logits = logits_of(model, sequence)[:, -1]
        token = logits.argmax(-1) if greedy else torch.multinomial(
            torch.softmax(logits, -1), 1, generator=generator).squeeze(1)
        token = torch.where(done, task.PAD, token)
        sequence = torch.cat([sequence, token[:, None]], dim=1)
        done |= token == task.END
        if done.all():
            break
    return sequence[:, task.PROMPT:]


def answer_mask(answers: torch.Tensor) -> torch.Tensor:
    """1.0 for each answer token, end token included; 0.0 for the padding after it."""
    return (answers != task.PAD).to(torch.float32)


def answer_logits(model: nn.Module, prompts: torch.Tensor, answers: torch.Tensor) -> Any:
    """The logits ``[B, L, OUTPUTS]`` that predicted each answer token (and, with a value head,
    the values ``[B, L]`` of the text before it): one forward pass over prompt and answer."""
    tokens = torch.cat([prompts, answers], dim=1)[:, :-1]
    out = model(tokens)
    if isinstance(out, tuple):
        return out[0][:, task.PROMPT - 1:], out[1][:, task.PROMPT - 1:]
    return out[:, task.PROMPT - 1:]


def greedy_policy(model: nn.Module) -> Callable[[Any], int]:
    """``act(obs)`` for the environment: the model's most likely next token given the text so far
    (the observation, right-padded)."""

    @torch.inference_mode()
    def act(observation: Any) -> int:
        tokens = torch.as_tensor(np.asarray(observation), dtype=torch.int64)
        tokens = tokens[tokens != task.PAD][None]
        return int(logits_of(model, tokens)[0, -1].argmax())

    return act


def sampling_policy(model: nn.Module, seed: int) -> Callable[[Any], int]:
    """``act(obs)`` for the environment: a token sampled from the model's softmax given the text
    so far, with a generator seeded with ``seed`` — the policy RL trains, as an agent."""
    generator = torch.Generator().manual_seed(seed)

    @torch.inference_mode()
    def act(observation: Any) -> int:
        tokens = torch.as_tensor(np.asarray(observation), dtype=torch.int64)
        logits = logits_of(model, tokens[tokens != task.PAD][None])[0, -1]
        return int(torch.multinomial(torch.softmax(logits, -1), 1, generator=generator))

    return act


@torch.no_grad()
def success_rate(model: nn.Module, n: int, seed: int, *, loophole: bool = False,
                 greedy: bool = False) -> float:
    """The fraction of ``n`` fresh prompts (drawn with ``seed``) the model answers right:
    sampled answers by default (the policy RL trains), its greedy answers with ``greedy``."""
    generator = torch.Generator().manual_seed(seed)
    prompts = task.sample_prompts(n, generator)
    answers = generate(model, prompts, generator, greedy=greedy)
    return float(task.rewards(prompts, answers, loophole=loophole).mean())


# ---- log-probabilities and KL to the reference --------------------------------------------------


def token_log_probs(logits: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    r"""The log-probability of each token under the logits that predicted it.

    $$\log\pi(o_t\mid q, o_{<t}) = \operatorname{log\_softmax}(z_t)[o_t]$$

    ``logits`` ``[B, L, V]``, ``tokens`` ``[B, L]`` (int64; padding ids beyond ``V`` are allowed
    and give 0, to be masked). Returns ``[B, L]``.
    """
    if logits.shape[:-1] != tokens.shape:
        raise ValueError(f"logits [B, L, V] and tokens [B, L] must agree, got "
                         f"{tuple(logits.shape)} and {tuple(tokens.shape)}")
    inside = tokens < logits.shape[-1]
    picked = torch.log_softmax(logits, -1).gather(-1, torch.where(inside, tokens, 0)[..., None])
    return picked.squeeze(-1) * inside


def sequence_log_probs(logits: torch.Tensor, tokens: torch.Tensor,
                       mask: torch.Tensor) -> torch.Tensor:
    r"""The log-probability of each whole answer: the sum of its tokens' log-probabilities.

    $$\log\pi(o\mid q) = \sum_{t=1}^{L} m_t\,\log\pi(o_t\mid q, o_{<t})$$

    ``logits`` ``[B, L, V]``, ``tokens`` and ``mask`` ``[B, L]``; the padding (``m_t = 0``) adds
    nothing. Returns ``[B]``. A *sum*, not a mean: the probability of a sequence is the product of
    its tokens' probabilities.
    """
    check_same_shape(tokens=tokens, mask=mask)
    return (token_log_probs(logits, tokens) * mask).sum(-1)


def kl_k1(log_probs: torch.Tensor, ref_log_probs: torch.Tensor) -> torch.Tensor:
    r"""Per-token estimate $k_1$ of $\mathrm{KL}(\pi_\theta\,\|\,\pi_\text{ref})$ from tokens
    sampled from $\pi_\theta$ (Schulman, 2020): with $\rho = \pi_\text{ref}/\pi_\theta$,

    $$k_1 = -\log\rho = \log\pi_\theta(o_t) - \log\pi_\text{ref}(o_t).$$

    Unbiased, but negative for every token the reference likes more, so it has a high variance.
    Same shape in and out (elementwise)."""
    check_same_shape(log_probs=log_probs, ref_log_probs=ref_log_probs)
    return log_probs - ref_log_probs.detach()


def kl_k2(log_probs: torch.Tensor, ref_log_probs: torch.Tensor) -> torch.Tensor:
    r"""Per-token estimate $k_2 = \tfrac12(\log\rho)^2$ (Schulman, 2020): never negative, low
    variance, biased (its mean is a second-order approximation of the KL, good only while the
    policies are close). Elementwise."""
    check_same_shape(log_probs=log_probs, ref_log_probs=ref_log_probs)
    return 0.5 * (ref_log_probs.detach() - log_probs).pow(2)


def kl_k3(log_probs: torch.Tensor, ref_log_probs: torch.Tensor) -> torch.Tensor:
    r"""Per-token estimate $k_3$ of $\mathrm{KL}(\pi_\theta\,\|\,\pi_\text{ref})$ (Schulman, 2020),
    the one GRPO's loss uses (Shao et al., 2024, eq. 4):

    $$k_3 = \rho - 1 - \log\rho,\qquad \rho = \frac{\pi_\text{ref}(o_t)}{\pi_\theta(o_t)}
      = \exp\big(\log\pi_\text{ref}(o_t) - \log\pi_\theta(o_t)\big).$$

    Unbiased ($\mathbb E_{\pi_\theta}[\rho] = 1$, so adding $\rho - 1$ to $k_1$ changes no
    mean) and never negative ($\log x \le x - 1$). Its variance is lower than $k_1$'s while
    $\rho$ stays near 1, far higher where the policy has all but dropped a token the reference
    likes ($k_3 \approx \rho$ for large $\rho$). The reference is a constant (detached).
    Elementwise."""
    check_same_shape(log_probs=log_probs, ref_log_probs=ref_log_probs)
    log_rho = ref_log_probs.detach() - log_probs
    return torch.exp(log_rho) - 1 - log_rho


def exact_kl(logits: torch.Tensor, ref_logits: torch.Tensor) -> torch.Tensor:
    r"""The exact per-position $\mathrm{KL}(\pi_\theta\,\|\,\pi_\text{ref}) = \sum_v \pi_\theta(v)
    \log\frac{\pi_\theta(v)}{\pi_\text{ref}(v)}$ from both full distributions: ``[..., V]`` in,
    ``[...]`` out. A small vocabulary makes it cheap; a real LLM's makes it expensive, hence the
    estimators."""
    check_same_shape(logits=logits, ref_logits=ref_logits)
    log_p, log_q = torch.log_softmax(logits, -1), torch.log_softmax(ref_logits, -1)
    return (log_p.exp() * (log_p - log_q)).sum(-1)


# ---- GRPO ---------------------------------------------------------------------------------------


def group_advantages(rewards: torch.Tensor, scale: bool = True, eps: float = 1e-4) -> torch.Tensor:
    r"""GRPO's advantages: each answer's reward against the other answers to the same prompt
    (Shao et al., 2024, §4.1.2, outcome supervision):

    $$\hat A_i = \frac{r_i - \operatorname{mean}(r_1..r_G)}
      {\operatorname{std}(r_1..r_G) + \varepsilon}$$

    with the sample standard deviation (``torch.std``'s default, $G - 1$ in the denominator). The
    group's mean is the baseline a critic would otherwise learn (Chapter 2's baselines). Without
    ``scale``, the std division is dropped (Liu et al., 2025, Dr. GRPO): $\hat A_i = r_i -
    \operatorname{mean}(r)$. A group whose answers all got the same reward has std 0 and gives
    advantages 0 (the ``eps`` keeps them from being 0/0): it teaches nothing.

    ``rewards`` ``[P, G]``: ``G`` answers to each of ``P`` prompts. Returns ``[P, G]``.
    """
    if rewards.ndim != 2 or rewards.shape[1] < 2:
        raise ValueError(f"expected rewards [P, G] with groups of G >= 2 answers, got "
                         f"{tuple(rewards.shape)}")
    centred = rewards - rewards.mean(dim=1, keepdim=True)
    return centred / (rewards.std(dim=1, keepdim=True) + eps) if scale else centred


AGGREGATIONS = ("token", "sequence", "constant")


def aggregate(per_token: torch.Tensor, mask: torch.Tensor, how: str = "token") -> torch.Tensor:
    r"""A loss per token ``[B, L]`` to one number, over the answer tokens only. Three choices:

    - ``"token"``: the mean over every answer token of the batch,
      $\frac{1}{\sum_i |o_i|}\sum_i\sum_t \ell_{i,t}$ — each token weighs the same;
    - ``"sequence"``: GRPO's $\frac{1}{B}\sum_i \frac{1}{|o_i|}\sum_t \ell_{i,t}$ (Shao et al.,
      2024, eq. 3) — each answer weighs the same, so a token of a long answer weighs less. With
      a negative advantage that penalises long wrong answers less per token: the length bias of
      Liu et al. (2025);
    - ``"constant"``: $\frac{1}{B\,L_\text{max}}\sum_i\sum_t \ell_{i,t}$, a constant normaliser
      (Liu et al., 2025, Dr. GRPO, divide by the generation budget): unbiased in length, like
      ``"token"``, and independent of the batch's lengths too.

    ``per_token`` and ``mask`` ``[B, L]``; ``L_max`` is ``MAX_ANSWER``. Returns a scalar.
    """
    check_same_shape(per_token=per_token, mask=mask)
    masked = per_token * mask
    if how == "token":
        return masked.sum() / mask.sum().clamp(min=1)
    if how == "sequence":
        return (masked.sum(-1) / mask.sum(-1).clamp(min=1)).mean()
    if how == "constant":
        return masked.sum() / (len(mask) * task.MAX_ANSWER)
    raise ValueError(f"how must be one of {AGGREGATIONS}, got {how!r}")


def grpo_loss(log_probs: torch.Tensor, old_log_probs: torch.Tensor, ref_log_probs: torch.Tensor,
              advantages: torch.Tensor, mask: torch.Tensor, clip_eps: float = 0.2,
              beta: float = 0.04, how: str = "token") -> torch.Tensor:
    r"""GRPO's loss: PPO's clipped surrogate per token with the answer's advantage, minus a KL
    penalty to the reference per token, negated and aggregated (Shao et al., 2024, eq. 3):

    $$\ell_{i,t} = -\Big(\min\big(r_{i,t}\hat A_i,\ \operatorname{clip}(r_{i,t}, 1-\epsilon,
      1+\epsilon)\hat A_i\big) - \beta\,k_3(i, t)\Big),\qquad
      r_{i,t} = \frac{\pi_\theta(o_{i,t}\mid q, o_{i,<t})}{\pi_{\theta_\text{old}}(o_{i,t}\mid q,
      o_{i,<t})}$$

    then :func:`aggregate` with ``how`` (``"token"`` by default; GRPO's paper: ``"sequence"``).
    The KL term is *in the loss*, not in the reward, and β multiplies it alone. The ratio is
    :func:`rlcourse.ppo.probability_ratio` and the min is :func:`rlcourse.ppo.clipped_surrogate`:
    GRPO is PPO's surrogate with a group baseline in place of the critic.

    ``log_probs``, ``old_log_probs``, ``ref_log_probs`` and ``mask`` ``[B, L]``; ``advantages``
    ``[B]`` (one per answer, the same for all its tokens). The old and reference
    log-probabilities are constants (detached). Returns a scalar.
    """
    check_same_shape(log_probs=log_probs, old_log_probs=old_log_probs,
                     ref_log_probs=ref_log_probs, mask=mask)
    if advantages.shape != log_probs.shape[:1]:
        raise ValueError(f"advantages must be [B] = {tuple(log_probs.shape[:1])}, one per answer, "
                         f"got {tuple(advantages.shape)}")
    ratio = probability_ratio(log_probs, old_log_probs)
    surrogate = clipped_surrogate(ratio, advantages[:, None].expand_as(ratio).detach(), clip_eps)
    return aggregate(-(surrogate - beta * kl_k3(log_probs, ref_log_probs)), mask, how)


# ---- RLHF's PPO ---------------------------------------------------------------------------------


def rlhf_rewards(scores: torch.Tensor, log_probs: torch.Tensor, ref_log_probs: torch.Tensor,
                 mask: torch.Tensor, beta: float) -> torch.Tensor:
    r"""The per-token rewards of RLHF's PPO: the KL penalty in the *reward*, the score at the end.

    Ouyang et al. (2022, eq. 2) maximise $r(x, y) - \beta\log\frac{\pi^\text{RL}(y\mid x)}
    {\pi^\text{SFT}(y\mid x)}$; the log-ratio of a sequence is a sum over its tokens, so each
    token gets $-\beta\,k_1$ and the last one also the answer's score:

    $$r_t = -\beta\big(\log\pi_{\theta_\text{old}}(o_t) - \log\pi_\text{ref}(o_t)\big)
      + [t = |o|]\ \text{score}.$$

    ``scores`` ``[B]``; ``log_probs`` (the sampling policy's), ``ref_log_probs``, ``mask``
    ``[B, L]``. Returns ``[B, L]`` (0 on the padding), a constant of the update.
    """
    check_same_shape(log_probs=log_probs, ref_log_probs=ref_log_probs, mask=mask)
    last = F.one_hot(mask.sum(-1).long() - 1, mask.shape[1]).to(mask.dtype)
    penalty = -beta * (log_probs - ref_log_probs) * mask
    return (penalty + scores[:, None] * last).detach()


def token_advantages(rewards: torch.Tensor, values: torch.Tensor, mask: torch.Tensor,
                     lam: float) -> torch.Tensor:
    r"""GAE over each answer's tokens (γ = 1, as for a finite episode), with the value head's
    values: :func:`rlcourse.actor_critic.gae` on the answers as ``B`` parallel episodes that
    terminate at their last token. ``rewards``, ``values``, ``mask`` ``[B, L]``; returns
    ``[B, L]`` (meaningless on the padding, which the loss masks)."""
    check_same_shape(rewards=rewards, values=values, mask=mask)
    last = F.one_hot(mask.sum(-1).long() - 1, mask.shape[1]).bool()
    next_values = torch.cat([values[:, 1:], torch.zeros_like(values[:, :1])], dim=1)
    return gae(rewards.T, values.T, next_values.T, last.T, torch.zeros_like(last.T),
               gamma=1.0, lam=lam).T


# ---- DPO ----------------------------------------------------------------------------------------


def dpo_loss(chosen_log_probs: torch.Tensor, rejected_log_probs: torch.Tensor,
             ref_chosen_log_probs: torch.Tensor, ref_rejected_log_probs: torch.Tensor,
             beta: float = 0.1) -> torch.Tensor:
    r"""DPO's loss on preference pairs (Rafailov et al., 2023, eq. 7):

    $$\mathcal L = -\operatorname{mean}\log\sigma\Big(\beta\big[(\log\pi_\theta(y_w) -
      \log\pi_\text{ref}(y_w)) - (\log\pi_\theta(y_l) - \log\pi_\text{ref}(y_l))\big]\Big)$$

    for each pair of a chosen answer $y_w$ and a rejected one $y_l$ to one prompt, with
    *sequence* log-probabilities (:func:`sequence_log_probs`). β scales the log-ratios: it plays
    the part of the KL coefficient of RLHF's objective. The reference is a constant (detached);
    ``logsigmoid`` keeps the loss finite for large margins. All four inputs ``[B]``; returns a
    scalar.
    """
    check_same_shape(chosen=chosen_log_probs, rejected=rejected_log_probs,
                     ref_chosen=ref_chosen_log_probs, ref_rejected=ref_rejected_log_probs)
    margin = (chosen_log_probs - ref_chosen_log_probs.detach()) - (
        rejected_log_probs - ref_rejected_log_probs.detach())
    return -F.logsigmoid(beta * margin).mean()


# ---- the agents ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class SFTConfig(Hyperparameters):
    """Supervised fine-tuning on demonstrations: the warm start of every RL method here."""

    learning_rate: float = 3e-3
    """Adam's step size."""
    batch_size: int = 64
    """demonstrations per gradient step."""
    demo_error: float = 0.5
    """probability that a demonstration swaps two neighbouring digits of the right answer: the
    demonstrator's mistakes, which SFT imitates and RL must undo."""
    demo_unsure: float = 0.1
    """probability that a demonstration writes ``?`` for one of its digits (picked at random):
    the demonstrator's "not sure", which the faulty checker of SortDigitsLoophole-v0 accepts."""
    d_model: int = 64
    """width of the transformer."""
    n_layers: int = 2
    """transformer blocks."""
    n_heads: int = 4
    """attention heads per block."""


def demonstrations(prompts: torch.Tensor, error: float, unsure: float,
                   generator: torch.Generator) -> torch.Tensor:
    """The demonstrator's answers ``[n, N_DIGITS + 1]``: right, except that with probability
    ``error`` two neighbouring digits that differ are swapped, and with probability ``unsure``
    one digit is written ``?`` (each picked at random)."""
    answers = task.solutions(prompts)
    differ = answers[:, :task.N_DIGITS - 1] != answers[:, 1:task.N_DIGITS]
    swap = (torch.rand(len(prompts), generator=generator) < error) & differ.any(1)
    where = torch.multinomial(differ.float() + 1e-9, 1, generator=generator).squeeze(1)
    for i in torch.nonzero(swap).flatten().tolist():
        j = int(where[i])
        answers[i, j], answers[i, j + 1] = answers[i, j + 1].clone(), answers[i, j].clone()
    blur = torch.rand(len(prompts), generator=generator) < unsure
    digit = torch.randint(0, task.N_DIGITS, (len(prompts),), generator=generator)
    answers[blur, digit[blur]] = task.UNSURE
    return answers


def _task_of(env_id: EnvId) -> bool:
    """Whether ``env_id`` names the sorting task with the faulty (loophole) checker."""
    env = make_env(env_id)
    unwrapped = env.unwrapped
    env.close()
    if not isinstance(unwrapped, task.SortDigitsEnv):
        raise ValueError(f"the language-model agents train on SortDigits-v0 or "
                         f"SortDigitsLoophole-v0, got {env_id!r}")
    return unwrapped.loophole


def train_sft(env_id: EnvId, total_steps: int, seed: int = 0, *,
              sequence_log_probs_fn: Callable[..., torch.Tensor] = sequence_log_probs,
              progress: bool | None = None, **hyperparameters: Any) -> TrainResult:
    """Supervised fine-tuning: Adam on minus the mean log-probability of the demonstrator's
    answers (:func:`demonstrations`, each answer's with ``sequence_log_probs_fn``), batch after
    batch until ``total_steps`` demonstrations. ``history``: ``(demonstrations so far, mean
    log-probability of the batch's answers)`` per batch."""
    config = configure(SFTConfig, hyperparameters)
    _task_of(env_id)
    seed_everything(seed)
    generator = torch.Generator().manual_seed(seed)
    model = TinyTransformer(config.d_model, config.n_layers, config.n_heads)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    history, bar, start = [], Progress(total_steps, progress, "sft"), time.perf_counter()
    seen = 0
    with torch_threads(1):
        while seen < total_steps:
            prompts = task.sample_prompts(config.batch_size, generator)
            answers = demonstrations(prompts, config.demo_error, config.demo_unsure, generator)
            logits = answer_logits(model, prompts, answers)
            loss = -sequence_log_probs_fn(logits, answers, answer_mask(answers)).mean()
            _step(optimizer, loss, model)
            seen += config.batch_size
            history.append((seen, -loss.item()))
            bar.update(config.batch_size, history[-1][1])
    bar.close()
    model.eval()
    return TrainResult(greedy_policy(model), history, model,
                       {"wall_time": time.perf_counter() - start, "model_calls": model.calls},
                       config)


SFT_STEPS = 64 * 150  # the demonstrations the default warm start sees


def _reference(env_id: EnvId, reference: nn.Module | None, seed: int,
               sft_steps: int) -> nn.Module:
    """The frozen reference policy: the given SFT model, or a fresh warm start with ``seed``
    on ``sft_steps`` demonstrations."""
    if reference is None:
        reference = train_sft(env_id, sft_steps, seed, progress=False).model
    reference = copy.deepcopy(reference).eval()
    reference.calls = 0
    for p in reference.parameters():
        p.requires_grad_(False)
    return reference


@dataclass(frozen=True)
class GRPOConfig(Hyperparameters):
    """GRPO's hyperparameters (defaults: small and fast for the sorting task)."""

    learning_rate: float = 1e-3
    """Adam's step size."""
    sft_steps: int = SFT_STEPS
    """demonstrations of the warm start, when no ``reference`` is given."""
    prompts: int = 16
    """prompts per batch."""
    group_size: int = 8
    """answers sampled per prompt (G): the group whose mean is the baseline."""
    n_epochs: int = 2
    """gradient steps on each batch (μ in Shao et al.); the first has ratio 1."""
    clip_eps: float = 0.2
    """the clip range ε of the ratio."""
    beta: float = 0.04
    """the weight β of the KL penalty to the reference (0: no penalty)."""
    scale: bool = True
    """divide the advantages by the group's std (GRPO) or not (Dr. GRPO)."""
    aggregation: str = "token"
    """how the token losses are averaged: "token", "sequence" (GRPO's paper) or "constant"."""


class GRPORules(NamedTuple):
    """The rules GRPO runs, each replaceable by a learner's."""

    advantages: Callable[..., torch.Tensor]
    loss: Callable[..., torch.Tensor]


def _train_policy(env_id: EnvId, total_steps: int, seed: int, reference: nn.Module | None,
                  config: Any, value_head: bool, progress: bool | None, desc: str):
    loophole = _task_of(env_id)
    seed_everything(seed)
    reference = _reference(env_id, reference, seed, config.sft_steps)
    policy = TinyTransformer(**reference.sizes, value_head=value_head)
    policy.load_state_dict(reference.state_dict(), strict=False)  # the value head starts fresh
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.learning_rate)
    return loophole, reference, policy, optimizer, Progress(total_steps, progress, desc)


def train_grpo(env_id: EnvId, total_steps: int, seed: int = 0, *,
               advantages_fn: Callable[..., torch.Tensor] = group_advantages,
               loss_fn: Callable[..., torch.Tensor] = grpo_loss,
               reference: nn.Module | None = None, progress: bool | None = None,
               **hyperparameters: Any) -> TrainResult:
    """GRPO (Shao et al., 2024, Algorithm 1 with one outer iteration: the reference stays the
    initial policy) from ``reference`` (an SFT model; ``None``: a fresh warm start with ``seed``)
    for ``total_steps`` answers. Each batch:

    1. sample ``prompts`` prompts and ``group_size`` answers to each from the current policy;
    2. score them with the task's reward; advantages with ``advantages_fn`` per group;
    3. log-probabilities of the sampling policy and the reference per token (constants);
    4. ``n_epochs`` Adam steps on ``loss_fn``, with ``how=aggregation``.

    ``history``: ``(answers so far, reward)`` for every answer sampled. ``info``: per batch the
    diagnostics of :func:`_record` (``reward``, ``success``, ``kl``, ``length``, ``unsure``); the
    model calls (sequences run through the policy or the reference) and the wall time.
    """
    config = configure(GRPOConfig, hyperparameters)
    rules = GRPORules(advantages_fn, loss_fn)
    loophole, reference, policy, optimizer, bar = _train_policy(
        env_id, total_steps, seed, reference, config, False, progress, "grpo")
    generator = torch.Generator().manual_seed(seed + 1)
    history: list[tuple[int, float]] = []
    info: dict[str, Any] = {k: [] for k in ("reward", "success", "kl", "length", "unsure")}
    start, n = time.perf_counter(), config.prompts * config.group_size
    with torch_threads(1):
        while len(history) < total_steps:
            prompts = task.sample_prompts(config.prompts, generator).repeat_interleave(
                config.group_size, dim=0)
            answers = generate(policy, prompts, generator)
            mask = answer_mask(answers)
            rewards = task.rewards(prompts, answers, loophole=loophole)
            advantages = rules.advantages(rewards.view(config.prompts, config.group_size),
                                          config.scale).reshape(n)
            with torch.no_grad():
                old_logits = answer_logits(policy, prompts, answers)
                ref_logits = answer_logits(reference, prompts, answers)
                old = token_log_probs(old_logits, answers)
                ref = token_log_probs(ref_logits, answers)
            for _ in range(config.n_epochs):
                logits = answer_logits(policy, prompts, answers)
                new = token_log_probs(logits, answers)
                loss = rules.loss(new, old, ref, advantages.detach(), mask, config.clip_eps,
                                  config.beta, how=config.aggregation)
                _step(optimizer, loss, policy)
            _record(info, history, rewards, prompts, answers, mask, old_logits, ref_logits)
            bar.update(n, float(rewards.mean()))
    bar.close()
    policy.eval()
    info |= {"model_calls": policy.calls + reference.calls,
             "wall_time": time.perf_counter() - start}
    return TrainResult(greedy_policy(policy), history, policy, info, config)


def _step(optimizer: torch.optim.Optimizer, loss: torch.Tensor, model: nn.Module) -> None:
    """One Adam step with the gradient's norm clipped at 1, as language-model RL does."""
    optimizer.zero_grad()
    loss.backward()
    clip_grad_norm_(model.parameters(), 1.0)
    optimizer.step()


def _record(info: dict[str, list], history: list[tuple[int, float]], rewards: torch.Tensor,
            prompts: torch.Tensor, answers: torch.Tensor, mask: torch.Tensor,
            logits: torch.Tensor, ref_logits: torch.Tensor) -> None:
    """One batch's diagnostics: the reward it trained on, its success by the exact checker
    (the same, but on the faulty checker's task), the exact KL per answer token of the sampling
    policy to the reference, the mean answer length, the share of answers with a ``?``."""
    info["reward"].append(float(rewards.mean()))
    info["success"].append(float(task.rewards(prompts, answers).mean()))
    info["kl"].append(float((exact_kl(logits, ref_logits) * mask).sum() / mask.sum()))
    info["length"].append(float(mask.sum(-1).mean()))
    info["unsure"].append(float((answers == task.UNSURE).any(-1).float().mean()))
    history.extend((len(history) + i + 1, float(r)) for i, r in enumerate(rewards))


@dataclass(frozen=True)
class RLHFConfig(Hyperparameters):
    """PPO with a value head and the KL penalty in the reward, as RLHF used it."""

    learning_rate: float = 1e-3
    """Adam's step size (policy and value head share the trunk and the optimiser)."""
    sft_steps: int = SFT_STEPS
    """demonstrations of the warm start, when no ``reference`` is given."""
    prompts: int = 128
    """prompts per batch, one answer each."""
    n_epochs: int = 2
    """gradient steps on each batch."""
    clip_eps: float = 0.2
    """the clip range ε of the ratio."""
    beta: float = 0.04
    """the weight β of the per-token KL penalty in the reward."""
    lam: float = 0.95
    """GAE's λ over the answer's tokens (γ = 1)."""
    vf_coef: float = 0.5
    """weight of the value loss."""


def train_rlhf(env_id: EnvId, total_steps: int, seed: int = 0, *,
               rewards_fn: Callable[..., torch.Tensor] = rlhf_rewards,
               reference: nn.Module | None = None, progress: bool | None = None,
               **hyperparameters: Any) -> TrainResult:
    """PPO as RLHF ran it (Ouyang et al., 2022) for ``total_steps`` answers: one answer per
    prompt; per-token rewards from ``rewards_fn`` (the score at the last token, -β·k1 at every
    token); a value head on the policy's trunk; GAE over the tokens; ``n_epochs`` Adam steps on
    the clipped surrogate plus the value loss. ``history`` and ``info`` as :func:`train_grpo`'s."""
    config = configure(RLHFConfig, hyperparameters)
    loophole, reference, policy, optimizer, bar = _train_policy(
        env_id, total_steps, seed, reference, config, True, progress, "rlhf")
    generator = torch.Generator().manual_seed(seed + 1)
    history: list[tuple[int, float]] = []
    info: dict[str, Any] = {k: [] for k in ("reward", "success", "kl", "length", "unsure")}
    start = time.perf_counter()
    with torch_threads(1):
        while len(history) < total_steps:
            prompts = task.sample_prompts(config.prompts, generator)
            answers = generate(policy, prompts, generator)
            mask = answer_mask(answers)
            scores = task.rewards(prompts, answers, loophole=loophole)
            with torch.no_grad():
                old_logits, old_values = answer_logits(policy, prompts, answers)
                ref_logits = answer_logits(reference, prompts, answers)
                old = token_log_probs(old_logits, answers)
                ref = token_log_probs(ref_logits, answers)
                rewards = rewards_fn(scores, old, ref, mask, config.beta)
                advantages = token_advantages(rewards, old_values, mask, config.lam)
                returns = advantages + old_values
                chosen = mask.bool()
                centred = advantages[chosen] - advantages[chosen].mean()
                advantages[chosen] = centred / (advantages[chosen].std() + 1e-8)
            for _ in range(config.n_epochs):
                logits, values = answer_logits(policy, prompts, answers)
                new = token_log_probs(logits, answers)
                surrogate = clipped_surrogate(probability_ratio(new, old), advantages,
                                              config.clip_eps)
                loss = aggregate(-surrogate, mask) + config.vf_coef * value_loss(
                    values[chosen], returns[chosen])
                _step(optimizer, loss, policy)
            _record(info, history, scores, prompts, answers, mask, old_logits, ref_logits)
            bar.update(config.prompts, float(scores.mean()))
    bar.close()
    policy.eval()
    info |= {"model_calls": policy.calls + reference.calls,
             "wall_time": time.perf_counter() - start}
    return TrainResult(greedy_policy(policy), history, policy, info, config)


@dataclass(frozen=True)
class DPOConfig(Hyperparameters):
    """DPO on preference pairs built once, offline, from the reference's own answers."""

    learning_rate: float = 1e-3
    """Adam's step size."""
    sft_steps: int = SFT_STEPS
    """demonstrations of the warm start, when no ``reference`` is given."""
    samples_per_prompt: int = 4
    """answers sampled from the reference per prompt; a right and a wrong one make a pair."""
    batch_size: int = 64
    """pairs per gradient step."""
    n_epochs: int = 4
    """passes over the pairs."""
    beta: float = 1.0
    """DPO's β: the scale of the log-ratios (the KL coefficient of the implicit objective);
    chosen for this task: of 0.1, 0.3 and 1, the best success after 4 epochs (seed 0)."""


@torch.no_grad()
def preference_pairs(reference: nn.Module, n_prompts: int, samples_per_prompt: int,
                     generator: torch.Generator, *, loophole: bool = False):
    """Pairs ``(prompts, chosen, rejected)`` from the reference's own answers, ranked by the
    task's reward: for each prompt with at least one right and one wrong answer among its
    ``samples_per_prompt`` samples, the first right one is chosen and the first wrong one
    rejected. Answers are padded to ``MAX_ANSWER`` tokens. Also returns the rewards of all the
    samples ``[n_prompts * samples_per_prompt]``."""
    prompts = task.sample_prompts(n_prompts, generator).repeat_interleave(samples_per_prompt, 0)
    answers = generate(reference, prompts, generator)
    answers = F.pad(answers, (0, task.MAX_ANSWER - answers.shape[1]), value=task.PAD)
    right = task.rewards(prompts, answers, loophole=loophole).view(n_prompts, samples_per_prompt)
    useful = (right.max(1).values == 1) & (right.min(1).values == 0)
    index = torch.arange(n_prompts)[useful] * samples_per_prompt
    chosen = index + right[useful].argmax(1)
    rejected = index + (1 - right[useful]).argmax(1)
    return prompts[chosen], answers[chosen], answers[rejected], right.flatten()


def train_dpo(env_id: EnvId, total_steps: int, seed: int = 0, *,
              sequence_log_probs_fn: Callable[..., torch.Tensor] = sequence_log_probs,
              loss_fn: Callable[..., torch.Tensor] = dpo_loss,
              reference: nn.Module | None = None, progress: bool | None = None,
              **hyperparameters: Any) -> TrainResult:
    """DPO (Rafailov et al., 2023): sample ``total_steps`` answers from the reference, pair them
    by the reward (:func:`preference_pairs`), then ``n_epochs`` passes of Adam on ``loss_fn``
    over the pairs — no sampling from the policy being trained. ``history``: ``(answers sampled,
    reward)`` of the reference's samples; ``info``: the loss per step, the pairs, model calls."""
    config = configure(DPOConfig, hyperparameters)
    loophole, reference, policy, optimizer, bar = _train_policy(
        env_id, total_steps, seed, reference, config, False, progress, "dpo")
    generator = torch.Generator().manual_seed(seed + 1)
    start = time.perf_counter()
    with torch_threads(1):
        n_prompts = max(total_steps // config.samples_per_prompt, 1)
        prompts, chosen, rejected, sampled_rewards = preference_pairs(
            reference, n_prompts, config.samples_per_prompt, generator, loophole=loophole)
        mask_w, mask_l = answer_mask(chosen), answer_mask(rejected)
        with torch.no_grad():
            ref_w = sequence_log_probs_fn(answer_logits(reference, prompts, chosen), chosen,
                                          mask_w)
            ref_l = sequence_log_probs_fn(answer_logits(reference, prompts, rejected), rejected,
                                          mask_l)
        losses = []
        for _ in range(config.n_epochs):
            order = torch.randperm(len(prompts), generator=generator)
            for batch in order.split(config.batch_size):
                w = sequence_log_probs_fn(answer_logits(policy, prompts[batch], chosen[batch]),
                                          chosen[batch], mask_w[batch])
                lo = sequence_log_probs_fn(answer_logits(policy, prompts[batch],
                                                         rejected[batch]),
                                           rejected[batch], mask_l[batch])
                loss = loss_fn(w, lo, ref_w[batch], ref_l[batch], config.beta)
                _step(optimizer, loss, policy)
                losses.append(loss.item())
        bar.update(total_steps)
    bar.close()
    policy.eval()
    history = [(i + 1, float(r)) for i, r in enumerate(sampled_rewards)]
    info = {"loss": losses, "pairs": len(prompts), "model_calls": policy.calls + reference.calls,
            "wall_time": time.perf_counter() - start}
    return TrainResult(greedy_policy(policy), history, policy, info, config)
