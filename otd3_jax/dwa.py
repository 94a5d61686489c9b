"""A classical local planner baseline: the dynamic window approach (DWA; Fox, Burgard & Thrun 1997), in JAX.

DWA searches the twists the robot can reach within one control period, simulates each for a short
horizon, drops those whose predicted poses come too near an obstacle, and executes the best of the
rest by a weighted sum of heading (towards the target), clearance and speed. Here:

- The window. Our robot has no acceleration limit (`kinematics.execute` gives the commanded twist at
  once, wheels saturated together), so the window of one control period is the whole action box. The
  candidates are a fixed grid over it, `DIRECTIONS` body-frame headings x `SPEEDS` x `OMEGAS`, plus a
  translation straight at the target at each speed and the zero twist; each is passed through
  `kinematics.execute`, so a saturated mixed command is simulated as the wheels would give it.
- The target: the path hint's waypoint when the observation has the guide block (`path_hint`), else
  the goal (its bearing from the goal block).
- The obstacles: the observation's lidar only, min-pooled sectors in metres, each sector's range put
  at three angles across the sector (its first, middle and last beam), in the robot frame at the time
  of the action; beams at max_range hit nothing. Obstacles are taken as static over the horizon (a
  single scan cannot tell a pedestrian's velocity).
- Rejection: a candidate whose predicted positions after 1..horizon control periods (exact arcs,
  `kinematics.integrate`) come nearer a lidar point than robot_radius + margin is not admissible.
  When none is, the candidate with the most clearance is executed (an escape), not a stop.
- Score of an admissible candidate: heading * (1 + cos b) / 2 (b: angle between the predicted
  displacement and the target's bearing, 0 for the zero twist) + clearance * min(clearance -
  robot_radius, clearance_cap) / clearance_cap + speed * |v| / v_max.

It acts from what a policy sees (the observation; params unused), as `policy(params, obs)`, so the
evaluation protocol runs it like a trained policy, under the env's options and safety filter.

    policy = make_dwa(env)                        # DWAParams() weights, chosen on training scenarios
    attempts = make_protocol(env, policy, targets=25, copies=16)(None, key, env.scenario)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.env import kinematics
from otd3_jax.env.observation import ObsLayout

DIRECTIONS = 16  # Body-frame translation headings of the candidate grid.
SPEEDS = (0.5, 1.0)  # Translation speeds, fractions of v_max.
OMEGAS = (-0.5, 0.0, 0.5)  # Rotation rates, fractions of omega_max (an omni robot needs none; DWA may use them).


@dataclasses.dataclass(frozen=True)
class DWAParams:
    """Weights and horizon of the DWA score (static: they change the compiled program)."""

    horizon: int = 4  # Control periods simulated per candidate (1 s at dt = 0.25).
    margin: float = 0.1  # m beyond robot_radius a predicted position must keep from every lidar point.
    heading: float = 1.0  # Weight of (1 + cos(angle to the target)) / 2.
    clearance: float = 0.4  # Weight of the clipped clearance.
    speed: float = 0.3  # Weight of |v| / v_max.
    clearance_cap: float = 1.0  # m: clearance beyond this earns no more.
    # Plan from where the pending action (the observation's block, env.observe_pending) takes the robot in
    # one control period: under realistic sensors' latency the chosen action starts executing there.
    from_pending: bool = False

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.margin < 0 or self.clearance_cap <= 0:
            raise ValueError(f"DWAParams: horizon={self.horizon} must be >= 1, margin={self.margin} >= 0 and "
                             f"clearance_cap={self.clearance_cap} > 0")


def check_dwa(action_mode: str) -> None:
    """ValueError unless the action mode is omni (the candidate grid is a grid of omni actions)."""
    if action_mode != "omni":
        raise ValueError(f"the DWA baseline needs action_mode='omni' (got {action_mode!r})")


def grid_actions() -> np.ndarray:
    """The fixed candidate actions (C, 3) in [-1, 1]: DIRECTIONS x SPEEDS x OMEGAS, then pure rotations and zero."""
    a = 2.0 * np.pi * np.arange(DIRECTIONS) / DIRECTIONS
    out = [[s * np.cos(t), s * np.sin(t), w] for t in a for s in SPEEDS for w in OMEGAS]
    out += [[0.0, 0.0, w] for w in OMEGAS if w != 0.0] + [[0.0, 0.0, 0.0]]
    return np.asarray(out, np.float32)


def lidar_points(obs: jax.Array, layout: ObsLayout, num_beams: int, max_range: float) -> tuple[jax.Array, jax.Array]:
    """Robot-frame obstacle points (3 L, 2) of one observation's lidar sectors (L) and their mask (3 L,).

    Sector k min-pools beams k n / L .. (k + 1) n / L - 1 (beam i at 2 pi i / n, `lidar.beam_angles`):
    its range is placed at the first, middle and last of those angles.
    """
    bins = layout.lidar_size
    ranges = obs[layout.lidar] * max_range  # (L,)
    per = num_beams // bins
    first = 2.0 * np.pi * np.arange(bins) * per / num_beams
    span = 2.0 * np.pi * (per - 1) / num_beams
    ang = np.concatenate([first, first + span / 2.0, first + span]).astype(np.float32)  # (3 L,)
    r = jnp.tile(ranges, 3)
    pts = jnp.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    return pts, r < max_range * (1.0 - 1e-4)


def target_bearing(obs: jax.Array, layout: ObsLayout) -> jax.Array:
    """Unit vector (2,) in the robot frame towards the path hint's waypoint, else towards the goal."""
    g = layout.guide.start if layout.guided else layout.goal_block.start + 3
    return jnp.stack([obs[g], obs[g + 1]])


def make_dwa(env, dwa: DWAParams | None = None) -> Callable:
    """The DWA baseline for `env` (omni actions): `policy(params, obs (..., D)) -> action (..., 3)`; params unused.

    Raises ValueError for another action mode.
    """
    p = env.params
    check_dwa(p.action_mode)
    dwa = DWAParams() if dwa is None else dwa
    layout = env.layout
    grid = jnp.asarray(grid_actions())
    need = p.robot_radius + dwa.margin
    if dwa.from_pending and not layout.pending_size:
        raise ValueError("DWAParams(from_pending=True) reads the pending action from the observation: it needs "
                         "env.observe_pending=true (got an observation without the pending block)")

    def one(obs: jax.Array) -> jax.Array:
        # CANDIDATES: the grid, a translation straight at the target at every speed, executed as the wheels would.
        aim = target_bearing(obs, layout)
        start = None
        if dwa.from_pending:  # The pose the pending action reaches, in the frame of the observation.
            start = kinematics.integrate(jnp.zeros(3), kinematics.execute(obs[layout.pending], p)[0], p.dt)
        # The straight-at-target candidates in the body frame they start in.
        aim_body = aim
        if start is not None:
            c, s = jnp.cos(start[2]), jnp.sin(start[2])
            aim_body = jnp.stack([c * aim[0] + s * aim[1], -s * aim[0] + c * aim[1]])
        at_target = jnp.asarray(SPEEDS, jnp.float32)[:, None] * jnp.concatenate([aim_body, jnp.zeros(1)])[None]
        actions = jnp.concatenate([grid, at_target])  # (C, 3)
        body, _ = kinematics.execute(actions, p)

        # SIMULATE: exact arcs from the current pose (the robot frame's origin), or from where the pending
        # action takes it, over the horizon.
        twist = body.T  # (3, C)
        pose = jnp.zeros_like(twist) if start is None else jnp.broadcast_to(start[:, None], twist.shape)
        xs, ys = [], []
        for _ in range(dwa.horizon):
            pose = kinematics.integrate(pose, twist, p.dt)
            xs.append(pose[0])
            ys.append(pose[1])
        px, py = jnp.stack(xs), jnp.stack(ys)  # (H, C)

        # CLEARANCE from the lidar points, over the whole predicted path.
        pts, valid = lidar_points(obs, layout, p.num_beams, p.max_range)
        d = jnp.hypot(px[..., None] - pts[:, 0], py[..., None] - pts[:, 1])  # (H, C, P)
        clear = jnp.min(jnp.where(valid, d, jnp.inf), axis=(0, 2))  # (C,) inf when nothing is seen.

        # SCORE: heading to the target, clearance, speed; inadmissible candidates only as an escape.
        disp = jnp.stack([px[-1], py[-1]], -1)
        if start is not None:  # The displacement of the candidate itself.
            disp = disp - start[:2]
        dist = jnp.linalg.norm(disp, axis=-1)
        cos_b = jnp.where(dist > 1e-6, disp @ aim / jnp.maximum(dist, 1e-6), -1.0)
        speed = jnp.linalg.norm(body[:, :2], axis=-1) / p.v_max
        capped = jnp.clip(clear - p.robot_radius, 0.0, dwa.clearance_cap) / dwa.clearance_cap
        score = dwa.heading * (1.0 + cos_b) / 2.0 + dwa.clearance * capped + dwa.speed * speed
        ok = clear >= need
        best = jnp.argmax(jnp.where(jnp.any(ok), jnp.where(ok, score, -jnp.inf), clear))
        return actions[best]

    def policy(params, obs: jax.Array) -> jax.Array:
        flat = obs.reshape(-1, obs.shape[-1])
        return jax.vmap(one)(flat).reshape(*obs.shape[:-1], 3)

    return policy

