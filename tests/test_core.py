"""Tests of rlcourse.core: gradient clipping, rollout_frames and plots.animation."""

from __future__ import annotations

import base64
import io
import os
import re
import subprocess
import sys

import numpy as np
import torch
from PIL import Image

import rlcourse.envs.arm_reach  # noqa: F401  (ArmReach-v0)
from rlcourse import core, plots


def test_rollout_frames_renders_one_episode_every_few_steps():
    # Always pushing left, CartPole falls after a few steps (about 10): the episode terminates.
    frames, episode_return = core.rollout_frames("CartPole-v1", lambda obs: 0, seed=0, every=3)
    steps = int(episode_return)  # +1 per step
    assert 5 < steps < 30
    # The first state, every third step, and the last one.
    assert len(frames) == 1 + steps // 3 + (steps % 3 != 0)
    assert all(f.shape == (400, 600, 3) and f.dtype == np.uint8 for f in frames)
    assert not np.array_equal(frames[0], frames[-1])  # the pole moved


def test_rollout_frames_stops_after_max_steps_and_passes_make_options():
    frames, episode_return = core.rollout_frames("ArmReach-v0", lambda obs: np.ones(2, np.float32),
                                                 seed=3, max_steps=7, every=2, frame_size=64)
    assert [f.shape for f in frames] == [(64, 64, 3)] * 5  # steps 0, 2, 4, 6 and 7
    assert episode_return < 0  # ArmReach's reward is minus the distance to the target


def test_rendering_prints_nothing_where_there_is_no_display():
    # Without a display, pygame's SDL would print "XDG_RUNTIME_DIR is invalid or not set" to
    # stderr, which the book would show under the animation.
    env = {k: v for k, v in os.environ.items()
           if k not in ("SDL_VIDEODRIVER", "DISPLAY", "WAYLAND_DISPLAY", "XDG_RUNTIME_DIR")}
    done = subprocess.run(
        [sys.executable, "-c", "from rlcourse import core\n"
         "core.rollout_frames('CartPole-v1', lambda obs: 0, seed=0, max_steps=2)\n"
         "core.rollout_frames('CliffWalking-v1', lambda obs: 0, seed=0, max_steps=2)"],
        capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "" and done.stderr == ""


def test_animation_is_a_small_scaled_gif_in_an_img():
    frames = [np.full((40, 80, 3), 255, dtype=np.uint8) for _ in range(6)]
    for k, frame in enumerate(frames):  # a dark square that moves right
        frame[10:30, 10 * k:10 * k + 20] = (200, 30, 30)
    shown = plots.animation(frames, fps=10, width=40, alt='the "agent" <acting>')
    match = re.fullmatch(r'<img alt="([^"]*)" src="data:image/gif;base64,([^"]+)">', shown.data)
    assert match, shown.data[:100]
    assert match[1] == "the &quot;agent&quot; &lt;acting&gt;"
    with Image.open(io.BytesIO(base64.b64decode(match[2]))) as gif:
        assert gif.size == (40, 20) and gif.n_frames == 6 and gif.info["loop"] == 0
        assert gif.info["duration"] == 100


def test_clip_grad_norm_scales_the_gradients_as_torch_does_bit_for_bit():
    """The agents' clipping gives torch's gradients exactly (so it changes no trajectory), when
    it clips and when the norm is under the limit, with a parameter that has no gradient."""
    torch.manual_seed(0)
    shapes = [(64, 4), (64,), (64, 64), (64,), (2, 64), (2,)]
    for max_norm in (0.5, 1e6):
        grads = [torch.randn(s) for s in shapes]
        ours, theirs = ([torch.nn.Parameter(torch.zeros(s)) for s in shapes] for _ in range(2))
        for params in (ours, theirs):
            for p, g in zip(params[:-1], grads[:-1], strict=True):  # the last one: no gradient
                p.grad = g.clone()
        norm = core.clip_grad_norm_(ours, max_norm)
        assert torch.equal(norm, torch.nn.utils.clip_grad_norm_(theirs, max_norm))
        assert (norm > max_norm) == (max_norm == 0.5)
        for p, q in zip(ours[:-1], theirs[:-1], strict=True):
            assert torch.equal(p.grad, q.grad)
        assert ours[-1].grad is None
