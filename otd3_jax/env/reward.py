"""The reward, docs/method.md D4 (the paper's eq. 22 terms, in the form of the closest public TD3 navigation code).

    r = -|e| - omega^2 + (2 d0 / (d0 + d) - 1) - 20 [clearance < 0.22] - 4.84 (1 - v_g / v_max)^2 - 1

with +2500 on arrival and -2500 on collision (terminal). It is a pure function of the robot's pose
and executed velocity, the lidar minimum, the goal and d0, so that it can be recomputed for a
substitute goal (hindsight relabelling).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from otd3_jax.env.kinematics import wrap_angle
from otd3_jax.env.types import RewardCoefs


def goal_bearing(pose: jax.Array, goal: jax.Array) -> jax.Array:
    """Bearing e in [-pi, pi) of the goal in the robot frame. pose (..., 3), goal (..., 2) -> (...)."""
    d = goal - pose[..., :2]
    return wrap_angle(jnp.arctan2(d[..., 1], d[..., 0]) - pose[..., 2])


def shaping_reward(pose, twist, lidar_min, goal, d0, coefs: RewardCoefs, robot_radius: float, v_max: float,
                   dist=None):
    """Eq. 22's dense terms (D4), without the terminal bonus.

    Args:
      pose: (..., 3) x, y, heading after the action.
      twist: (..., 3) executed world-frame vx, vy, omega.
      lidar_min: (...) nearest lidar range.
      goal: (..., 2) the point headed for (bearing e, speed v_g); d0: (...) its distance when the episode began.
      dist: (...) the distance d of the progress term; default |goal - position|. With the path hint,
        `goal` is the waypoint and `dist` the path length left (d0 then the path length at the start).
    Returns:
      (...) reward.
    """
    to_goal = goal - pose[..., :2]
    line = jnp.linalg.norm(to_goal, axis=-1)
    d = line if dist is None else dist
    e = goal_bearing(pose, goal)
    v_g = jnp.sum(twist[..., :2] * to_goal, -1) / jnp.maximum(line, 1e-6)
    clearance = lidar_min - robot_radius
    return (
        -coefs.bearing * jnp.abs(e)
        - coefs.omega * twist[..., 2] ** 2
        + coefs.progress * (2.0 * d0 / jnp.maximum(d0 + d, 1e-6) - 1.0)
        - coefs.near_obstacle * (clearance < coefs.near_threshold)
        - coefs.speed * (1.0 - v_g / v_max) ** 2
        - coefs.step
    )


def reward(pose, twist, lidar_min, goal, d0, collided, coefs: RewardCoefs, robot_radius: float, v_max: float,
           goal_radius: float, aim=None, dist=None) -> tuple[jax.Array, jax.Array]:
    """The full reward (D4) and the arrival flag.

    Collision takes precedence over arrival (a step that touches geometry is a failure).
    `aim` (..., 2) and `dist` (...): the path hint's waypoint and path length left, used by the dense
    terms instead of the goal and its distance (see `shaping_reward`); arrival is always at `goal`.
    Returns:
      (reward (...), arrived (...) bool).
    """
    arrived = (jnp.linalg.norm(goal - pose[..., :2], axis=-1) < goal_radius) & ~collided
    dense = shaping_reward(pose, twist, lidar_min, goal if aim is None else aim, d0, coefs, robot_radius, v_max,
                           dist)
    r = jnp.where(collided, coefs.collision_penalty, jnp.where(arrived, coefs.goal_bonus, dense))
    return r, arrived
