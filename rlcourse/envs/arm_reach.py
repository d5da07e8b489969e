"""ArmReach-v0: a planar two-link robot arm, simulated with pymunk, reaching a random target.

The arm lies flat on a table (no gravity). Its shoulder is pinned to the world at the origin and
its elbow joins the two links; each joint is a pymunk pivot with a motor. An action
``a ∈ [-1, 1]²`` sets the motors' target joint speeds ``a · max_speed``; the motors can only
apply a bounded torque, so the links accelerate and brake over a few steps instead of jumping.

Observation (10 floats)::

    cos q1, sin q1, cos q2, sin q2,   # shoulder angle q1, elbow angle q2 (relative to link 1)
    q1', q2',                         # joint speeds (rad/s)
    target x, target y,
    fingertip x - target x, fingertip y - target y

Reward per step: ``-‖fingertip − target‖ − ctrl_cost · ‖a‖²``. Every episode lasts ``horizon``
steps and then ends by *truncation* (``terminated`` is always False: reaching the target is
not a terminal state, the arm must stay there).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces


class ArmReachEnv(gym.Env):
    """Two-link arm (link lengths ``l1``, ``l2``); targets uniform over the reachable annulus."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, render_mode: str | None = None, *, horizon: int = 50, dt: float = 0.05,
                 substeps: int = 4, max_speed: float = 4.0, max_torque: float = 40.0,
                 ctrl_cost: float = 0.05, l1: float = 1.0, l2: float = 0.8,
                 frame_size: int = 256):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        if horizon < 1 or substeps < 1 or dt <= 0:
            raise ValueError(f"need horizon >= 1, substeps >= 1, dt > 0; got {horizon=}, "
                             f"{substeps=}, {dt=}")
        self.render_mode = render_mode
        self.horizon, self.dt, self.substeps = horizon, dt, substeps
        self.max_speed, self.max_torque, self.ctrl_cost = max_speed, max_torque, ctrl_cost
        self.l1, self.l2 = l1, l2
        self.frame_size = frame_size
        self.metadata = {**self.metadata, "render_fps": round(1 / dt)}
        # Targets at least this far from the shoulder and from the edge of the reach.
        self.r_min, self.r_max = abs(l1 - l2) + 0.1, l1 + l2 - 0.1
        # Joint speeds overshoot max_speed a little (the two motors push on each other); the
        # observation clips them at 3 max_speed, a bound the arm never reaches in practice.
        self.speed_bound = 3.0 * max_speed
        reach = self.r_max + l1 + l2  # bounds the fingertip-to-target vector
        bound = np.array([1, 1, 1, 1, self.speed_bound, self.speed_bound, self.r_max, self.r_max,
                          reach, reach], dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Box(-bound, bound, dtype=np.float32)
        self._pixels = None  # pixel-centre coordinates, made on the first render
        self._space = None

    # -- simulation ---------------------------------------------------------------------------

    def _build(self, q1: float, q2: float) -> None:
        """A fresh pymunk space with the arm at joint angles (q1, q2), at rest.

        Rebuilt on every reset rather than moved back: the solver keeps warm-start impulses in
        the constraints, and a fresh space makes an episode depend on its seed alone.
        """
        l1, l2 = self.l1, self.l2
        space = pymunk.Space()
        space.iterations = 10
        # Uniform rods of unit mass per unit length; moment about the centre m l² / 12.
        link1 = pymunk.Body(l1, l1 * l1**2 / 12)
        link2 = pymunk.Body(l2, l2 * l2**2 / 12)
        elbow = (l1 * math.cos(q1), l1 * math.sin(q1))
        link1.angle, link1.position = q1, (elbow[0] / 2, elbow[1] / 2)
        link2.angle = q1 + q2
        link2.position = (elbow[0] + l2 / 2 * math.cos(q1 + q2),
                          elbow[1] + l2 / 2 * math.sin(q1 + q2))
        shoulder = pymunk.PivotJoint(space.static_body, link1, (0, 0), (-l1 / 2, 0))
        elbow_joint = pymunk.PivotJoint(link1, link2, (l1 / 2, 0), (-l2 / 2, 0))
        for joint in (shoulder, elbow_joint):
            # Stiffer than pymunk's default (which leaves 10% of a joint's error per 1/60 s):
            # under full motor torque the links stay within about 1 cm of each other.
            joint.error_bias = 0.5**60
        self._motors = (pymunk.SimpleMotor(space.static_body, link1, 0.0),
                        pymunk.SimpleMotor(link1, link2, 0.0))
        for motor in self._motors:
            motor.max_force = self.max_torque  # for a motor, max_force is the torque limit
        space.add(link1, link2, shoulder, elbow_joint, *self._motors)
        self._space, self._links = space, (link1, link2)

    def _observe(self) -> tuple[np.ndarray, float]:
        link1, link2 = self._links
        a1, a2 = link1.angle, link2.angle
        v = self.speed_bound
        w1 = min(max(link1.angular_velocity, -v), v)
        w12 = min(max(link2.angular_velocity - link1.angular_velocity, -v), v)
        # The fingertip is the far end of link 2: its centre plus half its length along it.
        cx, cy = link2.position
        dx = cx + 0.5 * self.l2 * math.cos(a2) - self._target[0]
        dy = cy + 0.5 * self.l2 * math.sin(a2) - self._target[1]
        q2 = a2 - a1
        obs = np.array([math.cos(a1), math.sin(a1), math.cos(q2), math.sin(q2), w1, w12,
                        self._target[0], self._target[1], dx, dy], dtype=np.float32)
        return obs, math.hypot(dx, dy)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        q1, q2 = self.np_random.uniform(-math.pi, math.pi, size=2)
        # Uniform over the annulus's area: the radius's square is uniform.
        r = math.sqrt(self.np_random.uniform(self.r_min**2, self.r_max**2))
        phi = self.np_random.uniform(-math.pi, math.pi)
        self._target = (r * math.cos(phi), r * math.sin(phi))
        self._build(float(q1), float(q2))
        self._t = 0
        obs, distance = self._observe()
        return obs, {"distance": distance}

    def step(self, action):
        if self._space is None:
            raise RuntimeError("call reset() before step()")
        a0 = min(max(float(action[0]), -1.0), 1.0)
        a1 = min(max(float(action[1]), -1.0), 1.0)
        # pymunk's SimpleMotor drives (angular velocity of body a) - (of body b) to `rate`, so a
        # positive action (counter-clockwise) is a negative rate.
        self._motors[0].rate = -a0 * self.max_speed
        self._motors[1].rate = -a1 * self.max_speed
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            self._space.step(h)
        self._t += 1
        obs, distance = self._observe()
        reward = -distance - self.ctrl_cost * (a0 * a0 + a1 * a1)
        return obs, reward, False, self._t >= self.horizon, {"distance": distance}

    # -- rendering ----------------------------------------------------------------------------

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._space is None:
            raise RuntimeError("call reset() before render()")
        n, extent = self.frame_size, self.l1 + self.l2 + 0.2
        if self._pixels is None:
            centres = (np.arange(n) + 0.5) / n * 2 * extent - extent
            self._pixels = (centres[None, :], -centres[:, None])  # x grows right, y grows up
        x, y = self._pixels
        px = 2 * extent / n  # world size of one pixel
        link1, link2 = self._links
        shoulder = np.zeros(2)
        elbow = np.array(link1.local_to_world((self.l1 / 2, 0)))
        tip = np.array(link2.local_to_world((self.l2 / 2, 0)))
        target = np.array(self._target)

        frame = np.full((n, n, 3), 245, dtype=np.uint8)
        ring = np.hypot(x, y)
        frame[(np.abs(ring - (self.l1 + self.l2)) < px) | (np.abs(ring - self.r_min) < px)] = 210

        def paint(mask, colour):
            frame[mask] = colour

        def segment(p, q, width):
            d = q - p
            t = np.clip(((x - p[0]) * d[0] + (y - p[1]) * d[1]) / max(d @ d, 1e-12), 0, 1)
            return np.hypot(x - p[0] - t * d[0], y - p[1] - t * d[1]) < width

        def disc(c, radius):
            return np.hypot(x - c[0], y - c[1]) < radius

        paint(disc(target, 0.09), (220, 50, 47))
        paint(segment(shoulder, elbow, 0.07), (38, 84, 160))
        paint(segment(elbow, tip, 0.06), (70, 130, 200))
        paint(disc(shoulder, 0.1), (40, 40, 40))
        paint(disc(elbow, 0.08), (40, 40, 40))
        paint(disc(tip, 0.05), (250, 190, 40))
        return frame

    def close(self):
        self._space = None
