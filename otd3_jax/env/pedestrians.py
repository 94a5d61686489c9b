"""Pedestrians (docs/method.md D9): discs that walk randomly (default) or by Helbing's social force.

`random_walk`: each pedestrian walks towards its own random waypoint at its own preferred speed with
a small heading noise, and draws a new waypoint on arrival, when its timer runs out, or when the next
move would enter static geometry or leave the arena (it then stays put for that substep). It does not
react to the robot or to other pedestrians, as in the paper.

`social_force`: Helbing & Molnár (1995) — relaxation towards the preferred velocity plus exponential
repulsion from other pedestrians, static geometry and the robot; the same waypoints and the same
never-through-geometry rule.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from otd3_jax.env import fastrand

from otd3_jax.env.scene import _static_clearance_xy, materialize, pick_best, static_clearance_xy
from otd3_jax.env.types import PED_MODELS, Pedestrians, Scene, ScenarioData

WAYPOINT_REACHED = 0.3  # m
# Social-force constants (Helbing & Molnár 1995, as used by common crowd simulators).
SF_TAU = 0.5  # s, relaxation time.
SF_A_PED, SF_B_PED = 2.0, 0.3  # m/s^2, m.
SF_A_OBS, SF_B_OBS = 3.0, 0.2
SF_A_ROBOT, SF_B_ROBOT = 3.0, 0.3


def sample_free_points(key, scene: Scene, n: int, clearance: float, tries: int) -> tuple[jax.Array, jax.Array]:
    """Up to n points (n, 2) uniformly in the arena with `clearance` to static geometry.

    Rejection sampling with a fixed number of tries per point (static shapes); returns (points,
    ok (n,) bool) where ok is False for a point that found no free spot (it then gets the first try).
    The candidates form one flat (n * tries,) vector per copy: an (n, tries) array ran slower, and
    unrolling them as scalars ran no faster and compiled slower (docs/performance.md).
    """
    lo, hi = scene.bounds[:2] + clearance, scene.bounds[2:] - clearance
    u = fastrand.uniform(key, (2, n * tries))
    x = lo[0] + u[0] * (hi[0] - lo[0])
    y = lo[1] + u[1] * (hi[1] - lo[1])
    free = (static_clearance_xy(scene, x, y) >= clearance).astype(jnp.float32).reshape(n, tries)
    px, py = pick_best(free, x.reshape(n, tries), y.reshape(n, tries))
    return jnp.stack([px, py], -1), jnp.max(free, axis=-1) > 0.0


def init(key: jax.Array, scene: Scene, scenario: ScenarioData, max_peds: int, ped_radius: float,
         tries: int = 8) -> Pedestrians:
    """Place `scenario.num_peds` pedestrians (max_peds rows, the rest masked) in free space."""
    k_pos, k_wp, k_speed, k_timer = fastrand.split(key, 4)
    pos, _ = sample_free_points(k_pos, scene, max_peds, ped_radius + 0.05, tries)
    wp, _ = sample_free_points(k_wp, scene, max_peds, ped_radius + 0.05, tries)
    speed = fastrand.uniform(k_speed, (max_peds,), minval=scenario.ped_speed[0], maxval=scenario.ped_speed[1])
    timer = fastrand.uniform(k_timer, (max_peds,), minval=scenario.ped_waypoint_time[0],
                               maxval=scenario.ped_waypoint_time[1])
    return Pedestrians(pos=pos, vel=jnp.zeros_like(pos), waypoint=wp, pref_speed=speed, timer=timer,
                       mask=jnp.arange(max_peds) < scenario.num_peds)


def preferred_velocity(peds: Pedestrians, key: jax.Array, scenario: ScenarioData, dt: float) -> jax.Array:
    """Velocity (P, 2) towards each waypoint at the preferred speed, heading noise drawn once per dt.

    The noise turns the heading by atan(delta), delta ~ N(0, noise^2 dt) (Irwin-Hall: a sum of four
    uniforms), i.e. by ~delta for the small angles used. Written without per-pedestrian
    transcendentals and one pedestrian at a time: on (copies, P) arrays with P ~ 6 XLA's CPU loops
    run scalar, and arctan2/cos/sin/log there were measured at ~6 ms per step for 4096 copies.
    """
    u = fastrand.uniform(key, (4, peds.pos.shape[0]))
    sigma = scenario.ped_heading_noise * jnp.sqrt(dt) * jnp.sqrt(3.0)
    vel = []
    for j in range(peds.pos.shape[0]):
        dx, dy = peds.waypoint[j, 0] - peds.pos[j, 0], peds.waypoint[j, 1] - peds.pos[j, 1]
        at = (dx * dx + dy * dy) < 1e-12  # On the waypoint: head +x, like arctan2(0, 0) = 0.
        dx, dy = jnp.where(at, 1.0, dx), jnp.where(at, 0.0, dy)
        delta = sigma * (u[0, j] + u[1, j] + u[2, j] + u[3, j] - 2.0)
        rx, ry = dx - delta * dy, dy + delta * dx  # (d + delta * perp(d)): a turn by atan(delta).
        scale = peds.pref_speed[j] / jnp.maximum(jnp.sqrt(rx * rx + ry * ry), 1e-6)
        vel.append(jnp.stack([rx * scale, ry * scale]))
    return jnp.stack(vel) if vel else jnp.zeros((0, 2), jnp.float32)


def _static_repulsion(scene: Scene, p: jax.Array, ped_radius: float) -> jax.Array:
    """Social force (2,) from static geometry on one pedestrian at p (2,): minus the potential's gradient."""
    def potential(q):
        d = _static_clearance_xy(scene, q[0], q[1]) - ped_radius  # Not materialized: its while loop has no VJP.
        return SF_A_OBS * SF_B_OBS * jnp.exp(-jnp.maximum(d, -0.5) / SF_B_OBS)
    return -jax.grad(potential)(p)


def move(peds: Pedestrians, v_pref: jax.Array, scene: Scene, robot_pos: jax.Array, robot_radius: float,
         ped_radius: float, dt: float, model: str, which: jax.Array | None = None) -> tuple[Pedestrians, jax.Array]:
    """Advance pedestrians by one physics substep `dt`.

    Args:
      peds: current pedestrians (max_peds rows).
      v_pref: (max_peds, 2) preferred velocities for this action step.
      robot_pos: (2,) robot position (only the social-force model reacts to it).
      model: the compiled model (`EnvParams.ped_model`); "mixed" computes both and keeps the one of
        `which` (() int32 index into PED_MODELS, the scenario's own model).
    Returns:
      (pedestrians after dt, blocked (max_peds,) bool: the move would have entered geometry or left
      the arena, so the pedestrian stayed put).
    """
    if model == "random_walk":
        vel = v_pref
    else:  # social_force, or both ("mixed")
        diff = peds.pos[:, None, :] - peds.pos[None, :, :]  # (P, P, 2) from j to i.
        dist = jnp.linalg.norm(diff + jnp.eye(peds.pos.shape[0])[..., None], axis=-1)
        pair = peds.mask[:, None] & peds.mask[None, :] & ~jnp.eye(peds.pos.shape[0], dtype=bool)
        mag = jnp.where(pair, SF_A_PED * jnp.exp((2 * ped_radius - dist) / SF_B_PED), 0.0)
        f_ped = jnp.sum((mag / dist)[..., None] * diff, axis=1)
        to_r = peds.pos - robot_pos
        dr = jnp.maximum(jnp.linalg.norm(to_r, axis=-1), 1e-6)
        f_rob = (SF_A_ROBOT * jnp.exp((ped_radius + robot_radius - dr) / SF_B_ROBOT) / dr)[:, None] * to_r
        f_obs = jax.vmap(lambda p: _static_repulsion(scene, p, ped_radius))(peds.pos)
        vel = peds.vel + dt * ((v_pref - peds.vel) / SF_TAU + f_ped + f_rob + f_obs)
        speed = jnp.linalg.norm(vel, axis=-1, keepdims=True)
        vmax = 1.3 * peds.pref_speed[:, None]
        vel = vel * jnp.minimum(1.0, vmax / jnp.maximum(speed, 1e-6))
        if model == "mixed":
            vel = jnp.where(which == PED_MODELS.index("random_walk"), v_pref, vel)
    new_pos = peds.pos + vel * dt

    def free_moves():  # All pedestrians in one query: (P,) points against the scene's objects.
        b, x, y = scene.bounds, new_pos[:, 0], new_pos[:, 1]
        inside = (x >= b[0] + ped_radius) & (x <= b[2] - ped_radius) & (y >= b[1] + ped_radius) & (
            y <= b[3] - ped_radius)
        return inside & (_static_clearance_xy(scene, x, y) >= ped_radius)

    ok = materialize(free_moves, new_pos)
    return peds.replace(
        pos=jnp.where(ok[:, None], new_pos, peds.pos),
        vel=jnp.where(ok[:, None], vel, 0.0),
        timer=peds.timer - dt,
    ), ~ok


def renew_waypoints(peds: Pedestrians, key: jax.Array, scene: Scene, scenario: ScenarioData, blocked: jax.Array,
                    ped_radius: float, tries: int = 2) -> Pedestrians:
    """New waypoint and timer for pedestrians that arrived, ran out of time or were blocked.

    Few tries per step, because this runs for every pedestrian of every copy at every step while
    renewals are rare: a pedestrian whose tries all land in geometry keeps its waypoint, and its
    reason to renew (arrived, timer out, blocked) still holds at the next step, which tries again.
    """
    gap = peds.waypoint - peds.pos
    arrived = gap[:, 0] ** 2 + gap[:, 1] ** 2 < WAYPOINT_REACHED**2
    k_pts, k_t = fastrand.split(key, 2)
    new_wp, found = sample_free_points(k_pts, scene, peds.pos.shape[0], ped_radius + 0.05, tries)
    renew = (arrived | (peds.timer <= 0.0) | blocked) & found
    new_timer = fastrand.uniform(k_t, peds.timer.shape, minval=scenario.ped_waypoint_time[0],
                                   maxval=scenario.ped_waypoint_time[1])
    return peds.replace(
        waypoint=jnp.where(renew[:, None], new_wp, peds.waypoint),
        timer=jnp.where(renew, new_timer, peds.timer),
    )
