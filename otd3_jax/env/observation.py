"""The observation (paper eq. 19 + the goal, docs/method.md D8), its documented layout, and goal relabelling.

Layout of the flat float32 vector (L = obs_bins, or num_beams when obs_bins = 0):

| slice          | content                                              | scale            |
|----------------|------------------------------------------------------|------------------|
| [0:2]          | position x, y (world)                                | / POS_SCALE      |
| [2:4]          | executed velocity vx, vy (world)                     | / v_max          |
| [4]            | executed angular velocity omega                      | / omega_max      |
| [5:7]          | cos(heading), sin(heading)                           | -                |
| [7:10]         | wheel speeds theta_dot_1..3                          | / wheel limit    |
| [10]           | collision flag                                       | 0 / 1            |
| [11:11+L]      | lidar, min-pooled into L sectors                     | / max_range      |
| [11+L:11+M]    | the H = lidar_history previous scans, newest first   | / max_range      |
| [11+M:11+K]    | path hint (path_hint only): cos, sin of the waypoint | -                |
|                | bearing in the robot frame, path length left         | / POS_SCALE      |
| [11+K:11+N']   | the pending action (observe_pending only): the one   | action units     |
|                | commanded at the last step, executed at this one     |                  |
| [11+N':11+N]   | the scan filter's escapes (observe_escape only,      | 0..1             |
|                | `safety.escape_features`)                            |                  |
| [11+N:13+N]    | goal x, y (world)                                    | / POS_SCALE      |
| [13+N]         | goal distance                                        | / POS_SCALE      |
| [14+N:16+N]    | cos e, sin e: goal bearing in the robot frame        | -                |

with M = (1 + H) * L (H = 0 by default: the paper's eq. 19, nothing in between), K = M + 3 with
the path hint (`planner`), else K = M, N' = K + action_size with observe_pending (else N' = K), and
N = N' + `safety.escape_size` with observe_escape (else N = N').

The goal block is last; `relabel` replaces it for a substitute goal and `relabel_reward` recomputes
the reward from the observation alone (everything D4 needs is in it).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from otd3_jax.env import kinematics, lidar, safety
from otd3_jax.env.reward import goal_bearing, reward
from otd3_jax.env.types import EnvParams, RewardCoefs

POS_SCALE = 10.0
GOAL_SIZE = 5
GUIDE_SIZE = 3


@dataclasses.dataclass(frozen=True)
class ObsLayout:
    """Index slices of the observation vector (see the module docstring)."""

    lidar_size: int
    history: int = 0
    guided: bool = False
    pending_size: int = 0  # action_size with observe_pending, else 0.
    escape_size: int = 0  # safety.escape_size with observe_escape, else 0.

    @classmethod
    def of(cls, params: EnvParams) -> "ObsLayout":
        return cls(params.lidar_obs_size, params.lidar_history, params.path_hint,
                   params.action_size if params.observe_pending else 0,
                   safety.escape_size(params) if params.observe_escape else 0)

    position = slice(0, 2)
    velocity = slice(2, 4)
    omega = 4
    heading = slice(5, 7)
    wheels = slice(7, 10)
    collision = 10

    @property
    def lidar(self) -> slice:
        return slice(11, 11 + self.lidar_size)

    @property
    def lidar_history(self) -> slice:
        return slice(11 + self.lidar_size, 11 + (1 + self.history) * self.lidar_size)

    @property
    def guide(self) -> slice:
        start = self.lidar_history.stop
        return slice(start, start + (GUIDE_SIZE if self.guided else 0))

    @property
    def pending(self) -> slice:
        start = self.guide.stop
        return slice(start, start + self.pending_size)

    @property
    def escape(self) -> slice:
        start = self.pending.stop
        return slice(start, start + self.escape_size)

    @property
    def goal_block(self) -> slice:
        start = self.escape.stop
        return slice(start, start + GOAL_SIZE)

    @property
    def size(self) -> int:
        return self.goal_block.stop

    @property
    def egocentric_size(self) -> int:
        """Width of `egocentric(obs, layout)`: the observation less its 6 world-frame entries."""
        return self.size - 6


def goal_features(pose: jax.Array, goal: jax.Array) -> jax.Array:
    """The goal block (..., 5) for pose (..., 3) and goal (..., 2)."""
    e = goal_bearing(pose, goal)
    d = jnp.linalg.norm(goal - pose[..., :2], axis=-1)
    return jnp.concatenate(
        [goal / POS_SCALE, (d / POS_SCALE)[..., None], jnp.cos(e)[..., None], jnp.sin(e)[..., None]], -1
    )


def guide_features(pose: jax.Array, aim: jax.Array, length: jax.Array) -> jax.Array:
    """The path-hint block (3,): cos, sin of the bearing of `aim` (2,) from pose (3,), path length / POS_SCALE."""
    e = goal_bearing(pose, aim)
    return jnp.stack([jnp.cos(e), jnp.sin(e), length / POS_SCALE])


def hint_action(obs: jax.Array, layout: ObsLayout) -> jax.Array:
    """The hint follower's omni action (..., 3) from observations (..., D): a full-speed translation
    towards the path hint's waypoint, no rotation. Needs a layout with the guide block."""
    g = layout.guide.start
    c, s = obs[..., g], obs[..., g + 1]  # cos, sin of the waypoint's bearing in the robot frame.
    return jnp.stack([c, s, jnp.zeros_like(c)], -1)


def pooled(ranges: jax.Array, params: EnvParams) -> jax.Array:
    """The observation's lidar sectors (..., L) in metres from a raw scan (..., num_beams)."""
    return lidar.pool_sectors(ranges, params.obs_bins) if params.obs_bins else ranges


def observe(pose, twist, wheels, collided, ranges, goal, params: EnvParams, history=None, guide=None,
            pending=None, escape=None) -> jax.Array:
    """Build the observation (layout above) from one copy's quantities.

    Args:
      pose: (3,); twist: (3,) world frame; wheels: (3,); collided: () bool;
      ranges: (num_beams,) raw lidar; goal: (2,);
      history: (lidar_history, L) previous pooled scans in metres (needed when lidar_history > 0).
      guide: (3,) `guide_features` (needed with path_hint).
      pending: (action_size,) the action executed at the next step (needed with observe_pending).
      escape: (escape_size,) `safety.escape_features` (needed with observe_escape).
    Returns:
      (ObsLayout.size,) float32.
    """
    beams = pooled(ranges, params)
    if params.lidar_history:
        beams = jnp.concatenate([beams, history.reshape(-1)])
    return jnp.concatenate([
        pose[:2] / POS_SCALE,
        twist[:2] / params.v_max,
        twist[2:3] / params.omega_max,
        jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])]),
        wheels / kinematics.wheel_limit(params),
        collided.astype(jnp.float32)[None],
        beams / params.max_range,
        *([guide] if params.path_hint else []),
        *([jnp.clip(pending, -1.0, 1.0)] if params.observe_pending else []),
        *([escape] if params.observe_escape else []),
        goal_features(pose, goal),
    ]).astype(jnp.float32)


def egocentric(obs: jax.Array, layout: ObsLayout) -> jax.Array:
    """The robot-frame part of observations (..., D): (..., layout.egocentric_size).

    Not in the paper (its eq. 19 observes the world position and heading): a network that sees only
    this cannot tell where in the arena it is, so what it learns in one layout carries over to the
    next. Kept, in order: the velocity rotated into the robot frame (2), omega, wheel speeds, the
    collision flag, the lidar (and history), the path hint, the pending action, the escapes, goal
    distance, cos e, sin e. Dropped: position, heading, goal x, y.
    """
    h, v, g = layout.heading.start, layout.velocity.start, layout.goal_block.start
    c, s = obs[..., h:h + 1], obs[..., h + 1:h + 2]
    vx, vy = obs[..., v:v + 1], obs[..., v + 1:v + 2]
    body = [c * vx + s * vy, c * vy - s * vx]  # R(-heading) @ (vx, vy).
    om = layout.omega
    return jnp.concatenate([*body, obs[..., om:om + 1], obs[..., layout.wheels.start:g], obs[..., g + 2:]], -1)


def achieved_goal(obs: jax.Array) -> jax.Array:
    """The position the robot reached, (..., 2) in metres: what a relabelled goal is made of."""
    return obs[..., 0:2] * POS_SCALE


def _pose(obs: jax.Array) -> jax.Array:
    """The robot pose (..., 3) encoded in observations (..., D)."""
    heading = jnp.arctan2(obs[..., 6], obs[..., 5])
    return jnp.concatenate([achieved_goal(obs), heading[..., None]], -1)


def decode(obs: jax.Array, params: EnvParams) -> dict[str, jax.Array]:
    """The physical quantities in observations (..., D), in SI units: position (..., 2) m,
    velocity (..., 2) m/s (world), omega (...) rad/s, heading (...) rad, wheels (..., 3) rad/s,
    collided (...) bool."""
    lay = ObsLayout.of(params)
    return dict(position=achieved_goal(obs), velocity=obs[..., lay.velocity] * params.v_max,
                omega=obs[..., lay.omega] * params.omega_max, heading=_pose(obs)[..., 2],
                wheels=obs[..., lay.wheels] * kinematics.wheel_limit(params),
                collided=obs[..., lay.collision] > 0.5)


def _no_path_hint(params: EnvParams) -> None:
    if params.path_hint:  # The hint depends on the goal through a field the observation does not hold.
        raise ValueError("goal relabelling (HER) is not possible with path_hint=True: use her.strategy=none")


def relabel(obs: jax.Array, goal: jax.Array, params: EnvParams) -> jax.Array:
    """The observation (..., D) with its goal block recomputed for `goal` (..., 2)."""
    _no_path_hint(params)
    lay = ObsLayout.of(params)
    return jnp.concatenate([obs[..., : lay.goal_block.start], goal_features(_pose(obs), goal)], -1)


def relabel_reward(next_obs: jax.Array, goal: jax.Array, d0: jax.Array, params: EnvParams,
                   coefs: RewardCoefs | None = None) -> tuple[jax.Array, jax.Array]:
    """D4's reward and arrival flag of a transition ending in `next_obs`, for a substitute goal.

    Args:
      next_obs: (..., D) observation after the action (pre-reset).
      goal: (..., 2) substitute goal; d0: (...) its distance from the episode's start.
    Returns:
      (reward (...), arrived (...) bool), identical to what the env computes for that goal.
    """
    _no_path_hint(params)
    coefs = RewardCoefs() if coefs is None else coefs
    lay = ObsLayout.of(params)
    pose = _pose(next_obs)
    twist = jnp.concatenate([next_obs[..., 2:4] * params.v_max, next_obs[..., 4:5] * params.omega_max], -1)
    lidar_min = jnp.min(next_obs[..., lay.lidar], axis=-1) * params.max_range
    collided = next_obs[..., lay.collision] > 0.5
    return reward(pose, twist, lidar_min, goal, d0, collided, coefs, params.robot_radius, params.v_max,
                  params.goal_radius)
