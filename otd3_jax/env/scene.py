"""Scenes as data (docs/method.md D10): segments and discs as padded arrays with masks, and distance queries."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import jax.extend.core  # noqa: F401  (jax.extend.core.jaxpr_as_fun)
import numpy as np

from otd3_jax.env.types import Pedestrians, Scene

FAR = 1e6  # Distance reported for masked-out geometry.


def box_segments(cx: float, cy: float, w: float, h: float) -> list[tuple[float, float, float, float]]:
    """The four edges of an axis-aligned box, as segments."""
    x0, x1, y0, y1 = cx - w / 2, cx + w / 2, cy - h / 2, cy + h / 2
    return [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]


def arena_walls(width: float, height: float) -> list[tuple[float, float, float, float]]:
    """The four walls of a `width` x `height` arena with its lower-left corner at the origin."""
    return box_segments(width / 2, height / 2, width, height)


def make_scene(
    circles: Sequence[Sequence[float]] = (),
    segments: Sequence[Sequence[float]] = (),
    boxes: Sequence[Sequence[float]] = (),
    bounds: Sequence[float] | None = None,
    max_circles: int | None = None,
    max_segments: int | None = None,
) -> Scene:
    """Build static geometry from plain Python lists.

    Args:
      circles: [(x, y, r), ...] discs.
      segments: [(x0, y0, x1, y1), ...] walls.
      boxes: [(cx, cy, w, h), ...] axis-aligned boxes, stored as their four edges.
      bounds: (xmin, ymin, xmax, ymax); default: the bounding box of all geometry.
      max_circles, max_segments: padded capacities (default: exactly what is given, at least 1).
    Returns:
      A `Scene` with arrays (max_segments, 4), (max_circles, 3) and masks.
    Raises:
      ValueError: on a malformed entry, a non-positive radius or too little capacity.
    """
    circ = [tuple(float(v) for v in c) for c in circles]
    for i, c in enumerate(circ):
        if len(c) != 3:
            raise ValueError(f"circle {i} = {c!r}: expected (x, y, r)")
        if not c[2] > 0:
            raise ValueError(f"circle {i} has radius {c[2]!r}: radius must be > 0")
    segs = [tuple(float(v) for v in s) for s in segments]
    for i, s in enumerate(segs):
        if len(s) != 4:
            raise ValueError(f"segment {i} = {s!r}: expected (x0, y0, x1, y1)")
    for i, b in enumerate(boxes):
        if len(b) != 4 or not (b[2] > 0 and b[3] > 0):
            raise ValueError(f"box {i} = {tuple(b)!r}: expected (cx, cy, w, h) with w, h > 0")
        segs += box_segments(*[float(v) for v in b])
    if not all(np.isfinite(v) for item in circ + segs for v in item):
        raise ValueError("scene geometry must be finite")
    nc = max(1, len(circ)) if max_circles is None else max_circles
    ns = max(1, len(segs)) if max_segments is None else max_segments
    if len(circ) > nc:
        raise ValueError(f"{len(circ)} circles do not fit max_circles={nc}")
    if len(segs) > ns:
        raise ValueError(f"{len(segs)} segments do not fit max_segments={ns}")
    if bounds is None:
        pts = [(c[0] - c[2], c[1] - c[2]) for c in circ] + [(c[0] + c[2], c[1] + c[2]) for c in circ]
        pts += [(s[0], s[1]) for s in segs] + [(s[2], s[3]) for s in segs]
        arr = np.array(pts or [(0.0, 0.0), (1.0, 1.0)])
        bounds = (*arr.min(0), *arr.max(0))
    bounds = tuple(float(b) for b in bounds)
    if len(bounds) != 4 or not (bounds[2] > bounds[0] and bounds[3] > bounds[1]):
        raise ValueError(f"bounds={bounds!r}: expected (xmin, ymin, xmax, ymax) with xmax > xmin, ymax > ymin")
    c_arr = np.zeros((nc, 3), np.float32)
    c_arr[:, 2] = 1.0
    c_arr[: len(circ)] = np.array(circ, np.float32).reshape(-1, 3)
    s_arr = np.zeros((ns, 4), np.float32)
    s_arr[: len(segs)] = np.array(segs, np.float32).reshape(-1, 4)
    b_arr = np.array([[float(v) for v in b] for b in boxes], np.float32).reshape(-1, 4)
    return Scene(
        segments=jnp.asarray(s_arr),
        segment_mask=jnp.arange(ns) < len(segs),
        circles=jnp.asarray(c_arr),
        circle_mask=jnp.arange(nc) < len(circ),
        bounds=jnp.asarray(bounds, jnp.float32),
        boxes=jnp.asarray(b_arr),
        box_mask=jnp.ones((len(b_arr),), bool),
    )


def materialize(fn, probe: jax.Array):
    """fn() computed once into memory, behind a boundary XLA cannot fuse across.

    When a long fused expression (a min over objects of sqrt/div terms) has several consumers,
    XLA's CPU fusion duplicates the cheap part into each consumer and writes every expensive term
    to its own full-size array for them to share: measured 5-8x slower than computing it once.
    `optimization_barrier` does not stop this (it is expanded before fusion) and a length-1 scan is
    inlined, so `fn` runs as the body of a while loop whose single trip XLA cannot prove:
    `probe > inf` is false for every value, NaN included, but only at run time.
    """
    first = jnp.ravel(probe)[0] if jnp.size(probe) else jnp.float32(0.0)
    # fn is traced once, into a jaxpr that gives both the loop's initial shapes and its body
    # (eval_shape traced it a second time: 7 % of an env step's trace).
    closed, shapes = jax.make_jaxpr(fn, return_shape=True)()
    # The initial value depends on `first` (it is zeros all the same), so under vmap it is batched
    # like the body's result: the loop's batching rule then batches the body once, not twice (an env
    # step traced in 16 s instead of 30).
    never = first > jnp.inf
    init = jax.tree.map(lambda s: jnp.where(never, jnp.ones(s.shape, s.dtype), jnp.zeros(s.shape, s.dtype)), shapes)
    tree, run = jax.tree.structure(shapes), jax.extend.core.jaxpr_as_fun(closed)
    return jax.lax.while_loop(lambda c: c[0], lambda c: (jnp.zeros((), bool), jax.tree.unflatten(tree, run())),
                              (~never, init))[1]


# The static queries below put the objects along one vector axis (points (..., 1) against objects
# (n,)) with component arrays apart, then take the min over that axis: an env step calls them ~75
# times, and unrolling the objects in Python (each object a few elementwise ops on arrays shaped like
# the points) made them 55 % of its program; vectorised, the otd3-plus env step compiles ~35 % faster
# at about the same run time, bit for bit the same distances (docs/performance.md, 2026-12-18).
# Coordinates stay separate x and y arrays: a minor axis of 2 or 4 was measured ~40x slower on CPU.
# Pedestrians stay unrolled (few, and fused with the robot's motion).


def point_segment_distance(px: jax.Array, py: jax.Array, seg: jax.Array) -> jax.Array:
    """Distance from points (px, py) (any equal shapes) to one segment seg (4,), or to segments
    seg (4, n) broadcast against the points' last axis."""
    ax, ay, bx, by = seg[0], seg[1], seg[2], seg[3]
    ex, ey = bx - ax, by - ay
    inv = 1.0 / jnp.maximum(ex * ex + ey * ey, 1e-12)
    u = jnp.clip(((px - ax) * ex + (py - ay) * ey) * inv, 0.0, 1.0)
    dx, dy = px - (ax + u * ex), py - (ay + u * ey)
    return jnp.sqrt(dx * dx + dy * dy)


def static_clearance(scene: Scene, p: jax.Array) -> jax.Array:
    """Distance from points p (..., 2) to the nearest static surface (segments, disc rims). (...)

    Negative inside a disc or a box, and outside the arena when `scene.arena_walls`. Masked
    geometry counts as infinitely far.
    """
    return static_clearance_xy(scene, p[..., 0], p[..., 1])


def static_clearance_xy(scene: Scene, px: jax.Array, py: jax.Array, fence: bool = True) -> jax.Array:
    """`static_clearance` for coordinates given as two equal-shaped arrays (the fast layout).

    fence: compute it behind `materialize` (for several consumers); False for a single reduction.
    """
    return materialize(lambda: _static_clearance_xy(scene, px, py), px) if fence else _static_clearance_xy(scene, px, py)


def _circle_distance(px: jax.Array, py: jax.Array, c: jax.Array) -> jax.Array:
    """Signed distance to the rim of disc c (3,) = (cx, cy, r), or of discs c (3, n) (as above)."""
    return jnp.sqrt((px - c[0]) ** 2 + (py - c[1]) ** 2) - c[2]


def _box_interior(px: jax.Array, py: jax.Array, b: jax.Array) -> jax.Array:
    """Minus the depth inside box b (4,) = (cx, cy, w, h), or boxes b (4, n); FAR outside (its edges
    are segments)."""
    depth = jnp.minimum(0.5 * b[2] - jnp.abs(px - b[0]), 0.5 * b[3] - jnp.abs(py - b[1]))
    return jnp.where(depth > 0.0, -depth, FAR)


def _min_over_objects(best: jax.Array, fn, objects: jax.Array, mask: jax.Array, px: jax.Array,
                      py: jax.Array) -> jax.Array:
    """min(best, fn(px, py, object)) over the objects (n, k) where mask (n,) holds. (shape of px)

    One vector over the objects (the points get a trailing axis, `fn` broadcasts); the same
    distances, bit for bit, as one object at a time.
    """
    if objects.shape[0] == 0:
        return best
    d = jnp.where(mask, fn(px[..., None], py[..., None], objects.T), FAR)
    return jnp.minimum(best, jnp.min(d, axis=-1))


# The two queries below are jitted so that a step traces each once per shape: an env step calls
# them dozens of times (each pedestrian at each substep, every candidate), and re-tracing the
# unrolled loop at every call was most of its trace time (train-crowded, vmap over 256 copies:
# traced in 2.4 s instead of 11.7; XLA inlines the calls, so the program and its results are the
# same bit for bit).
@jax.jit
def _static_clearance_xy(scene: Scene, px: jax.Array, py: jax.Array) -> jax.Array:
    best = jnp.full(px.shape, FAR, jnp.float32)
    first = 0
    if scene.arena_walls:  # Four subtractions instead of four point-segment distances (exact inside).
        b, m = scene.bounds, scene.segment_mask
        for j, gap in enumerate((py - b[1], b[2] - px, b[3] - py, px - b[0])):  # bottom, right, top, left.
            best = jnp.minimum(best, jnp.where(m[j], gap, FAR))
        first = 4
    best = _min_over_objects(best, point_segment_distance, scene.segments[first:], scene.segment_mask[first:], px, py)
    best = _min_over_objects(best, _circle_distance, scene.circles, scene.circle_mask, px, py)
    return _min_over_objects(best, _box_interior, scene.boxes, scene.box_mask, px, py)


def ped_clearance(peds: Pedestrians, p: jax.Array, ped_radius: float) -> jax.Array:
    """Distance from points p (..., 2) to the nearest pedestrian's rim. (...)"""
    return ped_clearance_xy(peds, p[..., 0], p[..., 1], ped_radius)


def ped_clearance_xy(peds: Pedestrians, px: jax.Array, py: jax.Array, ped_radius: float) -> jax.Array:
    """`ped_clearance` for coordinates given as two equal-shaped arrays."""
    return materialize(lambda: _ped_clearance_xy(peds, px, py, ped_radius), px)


@functools.partial(jax.jit, static_argnames="ped_radius")
def _ped_clearance_xy(peds: Pedestrians, px: jax.Array, py: jax.Array, ped_radius: float) -> jax.Array:
    best = jnp.full(px.shape, FAR, jnp.float32)
    for j in range(peds.pos.shape[0]):
        d = jnp.sqrt((px - peds.pos[j, 0]) ** 2 + (py - peds.pos[j, 1]) ** 2) - ped_radius
        best = jnp.minimum(best, jnp.where(peds.mask[j], d, FAR))
    return best


def ped_clearance_ahead(peds: Pedestrians, px: jax.Array, py: jax.Array, ped_radius: float,
                        dt: float | None) -> jax.Array:
    """Pedestrian clearance of points px, py (H, ...) at H successive times, computed once (fenced).

    Row k is measured from every pedestrian where it will be after (k + 1) * dt at its current
    velocity; row 0 also from where it is now. dt None: row 0 only from where they are now (H = 1).
    """
    def fn():
        now = _ped_clearance_xy(peds, px[:1], py[:1], ped_radius)  # (1, ...)
        if dt is None:
            return now
        ahead = (jnp.arange(1, px.shape[0] + 1, dtype=jnp.float32) * dt).reshape((-1,) + (1,) * (px.ndim - 1))
        best = jnp.full(px.shape, FAR, jnp.float32)
        for j in range(peds.pos.shape[0]):
            d = jnp.sqrt((px - (peds.pos[j, 0] + peds.vel[j, 0] * ahead)) ** 2
                         + (py - (peds.pos[j, 1] + peds.vel[j, 1] * ahead)) ** 2) - ped_radius
            best = jnp.minimum(best, jnp.where(peds.mask[j], d, FAR))
        return best.at[0].min(now[0])
    return materialize(fn, px)


@jax.jit  # Traced once per shape, not at each of a step's ~30 calls (see _static_clearance_xy).
def pick_best(score: jax.Array, *values: jax.Array) -> tuple[jax.Array, ...]:
    """For score (..., T) and values each (..., T): values[..., argmax(score)] (first maximum wins).

    Written as an unrolled first-hit scan over T instead of argmax + index: under vmap, argmax is a
    variadic reduce and indexing a gather, both scalar loops on XLA's CPU backend (measured ~4x the
    cost of the rejection test they serve); this form is elementwise and vectorises. Candidates are
    kept as separate x and y arrays for the same reason: a minor axis of 2 was measured up to 5x
    slower, depending erratically on T.
    """
    score = score.astype(jnp.float32)
    top = score[..., 0]
    for t in range(1, score.shape[-1]):  # Elementwise max chain: fuses, unlike a reduce.
        top = jnp.maximum(top, score[..., t])
    found = jnp.zeros(top.shape, bool)
    outs = [jnp.zeros(top.shape, v.dtype) for v in values]
    for t in range(score.shape[-1]):
        take = (score[..., t] >= top) & ~found
        found = found | take
        outs = [jnp.where(take, v[..., t], o) for v, o in zip(values, outs)]
    return tuple(outs)


def inside_bounds(scene: Scene, p: jax.Array, margin: jax.Array | float = 0.0) -> jax.Array:
    """Whether points p (..., 2) lie inside the arena bounds shrunk by `margin`. (...)"""
    b = scene.bounds
    x, y = p[..., 0], p[..., 1]
    return (x >= b[0] + margin) & (x <= b[2] - margin) & (y >= b[1] + margin) & (y <= b[3] - margin)
