"""Three-wheel omnidirectional kinematics, docs/method.md §1 (paper eqs. 16–17) and D1.

Wheels sit at alpha_i = 60°, 180°, 300° around the body centre; the robot's +x axis points between
wheels 1 and 3. Inverse kinematics: theta_dot_i = (-sin(a_i) vx + cos(a_i) vy + L omega) / r (body
frame, divided by the gear ratio f); forward kinematics is its exact inverse, the paper's matrix F.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.env.types import EnvParams

WHEEL_ANGLES = np.deg2rad(np.array([60.0, 180.0, 300.0]))


def forward_matrix(r: float, L: float, f: float = 1.0) -> np.ndarray:
    """The paper's F (eq. 17): body twist (vx, vy, omega) = F @ wheel speeds. Shape (3, 3)."""
    s3 = np.sqrt(3.0)
    return f * np.array(
        [
            [-r / s3, 0.0, r / s3],
            [r / 3.0, -2.0 * r / 3.0, r / 3.0],
            [r / (3.0 * L), r / (3.0 * L), r / (3.0 * L)],
        ]
    )


def inverse_matrix(r: float, L: float, f: float = 1.0) -> np.ndarray:
    """Wheel speeds = J @ body twist, J_i = (-sin a_i, cos a_i, L) / (r f). Shape (3, 3)."""
    a = WHEEL_ANGLES
    return np.stack([-np.sin(a), np.cos(a), np.full(3, L)], axis=1) / (r * f)


def rotation(theta: jax.Array) -> jax.Array:
    """Planar rotation R(theta) acting on (x, y, omega). Shape (..., 3, 3)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
    )


def wheel_limit(params: EnvParams) -> float:
    """Per-wheel speed limit (rad/s): the fastest wheel when driving at (v_max, 0, 0), (0, v_max, 0) or omega_max.

    Chosen so that each pure command of the action box is feasible; mixed commands saturate.
    """
    J = inverse_matrix(params.wheel_radius, params.wheel_base, params.gear_ratio)
    pure = ([params.v_max, 0.0, 0.0], [0.0, params.v_max, 0.0], [0.0, 0.0, params.omega_max])
    return float(max(np.abs(J @ c).max() for c in pure))


def inverse_kinematics(body_twist: jax.Array, params: EnvParams) -> jax.Array:
    """Body twist (..., 3) -> wheel speeds (..., 3)."""
    J = jnp.asarray(inverse_matrix(params.wheel_radius, params.wheel_base, params.gear_ratio), jnp.float32)
    return body_twist @ J.T


def forward_kinematics(wheel_speeds: jax.Array, params: EnvParams) -> jax.Array:
    """Wheel speeds (..., 3) -> body twist (..., 3), eq. 17."""
    F = jnp.asarray(forward_matrix(params.wheel_radius, params.wheel_base, params.gear_ratio), jnp.float32)
    return wheel_speeds @ F.T


def saturate_wheels(wheel_speeds: jax.Array, limit: float) -> jax.Array:
    """Scale all three wheel speeds together so none exceeds `limit` (keeps direction). (..., 3)."""
    peak = jnp.max(jnp.abs(wheel_speeds), axis=-1, keepdims=True)
    return wheel_speeds * jnp.minimum(1.0, limit / jnp.maximum(peak, 1e-9))


def action_to_body_twist(action: jax.Array, params: EnvParams) -> jax.Array:
    """Commanded body twist (3,) from an action in [-1, 1]^{3 or 2} (D1); actions are clipped."""
    a = jnp.clip(action, -1.0, 1.0)
    if params.action_mode == "omni":
        return a * jnp.array([params.v_max, params.v_max, params.omega_max], jnp.float32)
    return jnp.stack([a[0] * params.v_max, jnp.zeros_like(a[0]), a[1] * params.omega_max])


def body_twist_to_action(body: jax.Array, params: EnvParams) -> jax.Array:
    """The action (action_size,) that commands body twist (3,): `action_to_body_twist`'s inverse for a
    twist within the limits (diff-drive: its vy is dropped)."""
    if params.action_mode == "omni":
        return body / jnp.array([params.v_max, params.v_max, params.omega_max], jnp.float32)
    return jnp.stack([body[0] / params.v_max, body[2] / params.omega_max])


def execute(action: jax.Array, params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """The body twist the robot really executes (D1): IK, wheel saturation, FK.

    Args:
      action: (action_size,) in [-1, 1].
    Returns:
      (body twist (3,) vx, vy, omega; wheel speeds (3,) rad/s).
    """
    wheels = saturate_wheels(inverse_kinematics(action_to_body_twist(action, params), params), wheel_limit(params))
    return forward_kinematics(wheels, params), wheels


def body_to_world(body_twist: jax.Array, heading: jax.Array) -> jax.Array:
    """Rotate a body twist (..., 3) into the world frame (eq. 16's R(theta))."""
    return (rotation(heading) @ body_twist[..., None])[..., 0]


def integrate(pose: jax.Array, body_twist: jax.Array, dt: jax.Array | float) -> jax.Array:
    """Exact pose after `dt` under a constant body twist (arc motion). pose (3,) -> (3,)."""
    vx, vy, w = body_twist[0], body_twist[1], body_twist[2]
    th = pose[2]
    dth = w * dt
    small = jnp.abs(dth) < 1e-6
    safe = jnp.where(small, 1.0, dth)
    # Body-frame displacement of a constant twist over dt (SE(2) exponential).
    sa = jnp.where(small, 1.0 - dth**2 / 6.0, jnp.sin(safe) / safe)
    ca = jnp.where(small, dth / 2.0, (1.0 - jnp.cos(safe)) / safe)
    dx_b = (vx * sa - vy * ca) * dt
    dy_b = (vx * ca + vy * sa) * dt
    c, s = jnp.cos(th), jnp.sin(th)
    return jnp.stack([pose[0] + c * dx_b - s * dy_b, pose[1] + s * dx_b + c * dy_b, wrap_angle(th + dth)])


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap to [-pi, pi)."""
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi
