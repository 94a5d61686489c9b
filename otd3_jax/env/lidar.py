"""The 360° lidar: exact ray–segment and ray–circle intersection (docs/method.md D8).

Beam i points at `heading + 2*pi*i/num_beams`, counter-clockwise, with no duplicated endpoint.

Why it is written this way (this function is most of the environment's cost): geometry is moved
into the robot frame once per scan (a handful of scalars per object), so every beam direction is a
compile-time constant (cos a_i, sin a_i) and no trigonometry runs per beam. Objects are visited by a
Python loop that is unrolled at trace time: each object contributes a few multiply-adds and one
`minimum` to a running (num_beams,) array, and XLA fuses the whole chain into a single elementwise
loop over (copies, beams) — no (copies, beams, objects) intermediate is ever written to memory.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from otd3_jax.env import fastrand
import numpy as np

from otd3_jax.env.scene import FAR, materialize
from otd3_jax.env.types import Pedestrians, Scene


def beam_angles(num_beams: int) -> np.ndarray:
    """Beam angles in the robot frame, 2*pi*i/num_beams. Shape (num_beams,)."""
    return 2.0 * np.pi * np.arange(num_beams) / num_beams


def _ray_circles(ranges, cos_a, sin_a, to_robot, centers, radii, mask):
    """Fold ray-circle hits of world circles (n, 2), radii (n,) into ranges (B,)."""
    for j in range(centers.shape[0]):
        cx, cy = to_robot(centers[j, 0], centers[j, 1])
        r = radii[j]
        k = cx * cx + cy * cy - r * r  # > 0 when the sensor is outside the circle.
        b = cx * cos_a + cy * sin_a  # Projection of the centre on the beam.
        disc = b * b - k
        t = b - jnp.sqrt(jnp.maximum(disc, 0.0))
        hit = (disc >= 0.0) & (b > 0.0)
        t = jnp.where(k <= 0.0, 0.0, jnp.where(hit, t, jnp.inf))  # Inside a disc: range 0.
        ranges = jnp.minimum(ranges, jnp.where(mask[j], t, jnp.inf))
    return ranges


def _ray_segments(ranges, cos_a, sin_a, to_robot, segs, mask):
    """Fold ray-segment hits of world segments (n, 4) into ranges (B,)."""
    for j in range(segs.shape[0]):
        qx, qy = to_robot(segs[j, 0], segs[j, 1])
        bx, by = to_robot(segs[j, 2], segs[j, 3])
        ex, ey = bx - qx, by - qy
        tn = qx * ey - qy * ex
        # Solve t*d = q + u*e for the ray d = (cos a, sin a): t = tn/denom, u = un/denom. The hit
        # test is division-free (0 <= u <= 1, t >= 0 with signs folded in) so that the single
        # division has one use; a shared reciprocal makes XLA materialise a (copies, beams) array
        # per segment (measured 5x slower).
        denom = cos_a * ey - sin_a * ex
        un = qx * sin_a - qy * cos_a
        sgn = jnp.where(denom < 0.0, -1.0, 1.0)
        ad, su, st = denom * sgn, un * sgn, tn * sgn
        hit = (ad > 0.0) & (su >= 0.0) & (su <= ad) & (st >= 0.0)
        t = tn / jnp.where(hit, denom, 1.0)
        ranges = jnp.minimum(ranges, jnp.where(hit & mask[j], t, jnp.inf))
    return ranges


def _ray_arena(ranges, dx, dy, px, py, bounds, mask):
    """Fold in the arena walls (segments 0-3 = edges of `bounds`) for world beam directions dx, dy (B,).

    From inside the box a ray leaves it through the nearer of the two walls it heads for, so two
    divisions replace four ray-segment tests (measured 1.2 -> 0.35 ms at 4096 copies x 360 beams).
    A masked wall is pushed to FAR; a ray parallel to a wall pair gets inf from it.
    """
    gx = jnp.where(dx > 0.0, jnp.where(mask[1], bounds[2] - px, FAR), jnp.where(mask[3], bounds[0] - px, -FAR))
    gy = jnp.where(dy > 0.0, jnp.where(mask[2], bounds[3] - py, FAR), jnp.where(mask[0], bounds[1] - py, -FAR))
    tx, ty = gx / dx, gy / dy
    # Hit points must lie on the wall (only matters when a wall is masked and a ray leaves the box).
    yx, xy = py + tx * dy, px + ty * dx
    on_x = (tx >= 0.0) & (yx >= bounds[1]) & (yx <= bounds[3])
    on_y = (ty >= 0.0) & (xy >= bounds[0]) & (xy <= bounds[2])
    return jnp.minimum(ranges, jnp.minimum(jnp.where(on_x, tx, jnp.inf), jnp.where(on_y, ty, jnp.inf)))


def scan(
    scene: Scene,
    position: jax.Array,
    heading: jax.Array,
    num_beams: int,
    max_range: float,
    peds: Pedestrians | None = None,
    ped_radius: float = 0.25,
    noise_std: float = 0.0,
    key: jax.Array | None = None,
    fence: bool = True,
) -> jax.Array:
    """Distances from `position` to the first hit along each beam.

    Args:
      scene: static geometry (segments and discs).
      position: (2,) sensor position.
      heading: () sensor heading (rad); beam i is at heading + 2*pi*i/num_beams.
      num_beams: number of beams (static).
      max_range: range reported where nothing is hit (static).
      peds: optional pedestrians, seen as discs of `ped_radius`.
      noise_std: std of additive Gaussian noise on hits (needs `key`); results stay in [0, max_range].
      key: PRNG key for the noise.
      fence: compute the scan behind `scene.materialize` (see below); False when the caller
        fences a whole batch of scans at once (`NavEnv.step_batch`).
    Returns:
      (num_beams,) float32 distances in [0, max_range].
    """
    if num_beams < 1:
        raise ValueError(f"num_beams={num_beams}: must be >= 1")
    if not max_range > 0:
        raise ValueError(f"max_range={max_range}: must be > 0")
    seg, seg_mask, circles, circle_mask = scene.segments, scene.segment_mask, scene.circles, scene.circle_mask
    ang = beam_angles(num_beams)
    cos_a = jnp.asarray(np.cos(ang), jnp.float32)
    sin_a = jnp.asarray(np.sin(ang), jnp.float32)
    c, s = jnp.cos(heading), jnp.sin(heading)

    px, py = position[0], position[1]

    def to_robot(x, y):  # One world point -> robot frame (scalars).
        dx, dy = x - px, y - py
        return c * dx + s * dy, c * dy - s * dx

    def beams():
        ranges = jnp.full((num_beams,), jnp.inf, jnp.float32)
        if scene.arena_walls:
            ranges = _ray_arena(ranges, c * cos_a - s * sin_a, s * cos_a + c * sin_a, px, py, scene.bounds, seg_mask)
            ranges = _ray_segments(ranges, cos_a, sin_a, to_robot, seg[4:], seg_mask[4:])
        else:
            ranges = _ray_segments(ranges, cos_a, sin_a, to_robot, seg, seg_mask)
        ranges = _ray_circles(ranges, cos_a, sin_a, to_robot, circles[:, :2], circles[:, 2], circle_mask)
        if peds is not None and peds.pos.shape[0] > 0:
            radii = jnp.full((peds.pos.shape[0],), ped_radius, jnp.float32)
            ranges = _ray_circles(ranges, cos_a, sin_a, to_robot, peds.pos, radii, peds.mask)
        return jnp.minimum(ranges, max_range)

    # Computed once behind a fusion boundary: the scan has several consumers (min, pooling, state),
    # see `scene.materialize` (measured 8x slower without it).
    ranges = materialize(beams, heading) if fence else beams()
    if noise_std > 0.0 and key is not None:
        noisy = ranges + noise_std * fastrand.normal(key, ranges.shape)
        ranges = jnp.where(ranges < max_range, jnp.clip(noisy, 0.0, max_range), ranges)
    return ranges


def pool_sectors(ranges: jax.Array, bins: int) -> jax.Array:
    """Min-pool (..., num_beams) ranges into (..., bins) sectors; bins must divide num_beams."""
    n = ranges.shape[-1]
    if bins <= 0 or n % bins:
        raise ValueError(f"bins={bins} must be a positive divisor of num_beams={n}")
    return jnp.min(ranges.reshape(*ranges.shape[:-1], bins, n // bins), axis=-1)
