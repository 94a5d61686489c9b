"""Procedural indoor layouts: rooms with doorways, corridors, dead ends, discs, boxes and pedestrians.

Why: a reactive policy trained on three fixed layouts stalls in a fourth it never saw. `procgen`
draws a new layout at every respawn (training); `procgen-dev` (32 layouts) and `procgen-test`
(64 layouts, a disjoint seed range) are fixed lists for choosing and for reporting (docs/method.md D11).

One generator serves all three, `generate(seed, bounds, caps)`, a pure jittable function of a uint32
seed. Training calls it under jit at every respawn with a fresh seed; the fixed lists call it eagerly
with their own seeds and become ordinary fixed `ScenarioSpec`s. Training seeds are odd, list seeds
even (`list_seed`), so no training draw can reproduce a listed layout.

A layout, in an arena of any size (made for 8 m x 8 m):
- a main wall across the arena (probability MAIN_WALL_P), vertical or horizontal, 1.3 m or more from
  the arena's walls (a narrow side is a corridor), with one doorway DOOR_WIDTH wide;
- in each of the two sides, a wall across that side (probability SUB_WALL_P) with its own doorway,
  kept PASSAGE away from the main wall's doorway: up to four rooms, some with a single door (dead ends);
- a stub wall from an arena wall into the room (probability STUB_P), 1-2.5 m long: a dead-end alcove;
- 0-4 discs and 0-3 boxes, each PASSAGE clear of every wall and of each other;
- 0-10 pedestrians, random_walk or (share SOCIAL_SHARE) social_force, preferred speeds drawn in ranges.

Solvable by construction: every wall that splits a region has a doorway at least 0.9 m wide, and
every other object (stub, disc, box) stands PASSAGE (more than the robot's diameter) away from all
other geometry, so no object can close a passage. `solvable` checks it with the planner's field
(`otd3_jax.env.planner`), eagerly for every listed layout and in the tests for training draws.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.env import fastrand
from otd3_jax.env.scene import FAR, _min_over_objects, arena_walls, point_segment_distance
from otd3_jax.env.types import PED_MODELS

# Capacities of a layout: interior wall segments (2 per wall with a door, 1 stub), discs, boxes, pedestrians.
MAX_INTERIOR = 7
MAX_DISCS = 4
MAX_BOXES = 3
MAX_PEDS = 10
MAIN_WALL_P = 0.85
SUB_WALL_P = 0.6
STUB_P = 0.6
ROOM_MIN = 1.3  # m between parallel walls: narrower sides are corridors, never narrower than this.
DOOR_WIDTH = (0.9, 1.5)
DOOR_POST = 0.3  # m of wall at least beside a doorway.
PASSAGE = 0.6  # m kept between objects, and objects and walls: the robot's 0.4 m diameter and a margin.
STUB_LENGTH = (1.0, 2.5)
STUB_CLEAR = 1.0  # m a stub keeps from all other walls.
DISC_RADIUS = (0.2, 0.4)
BOX_SIDE = (0.3, 1.0)
PED_SPEED_MIN = (0.2, 0.4)  # Range of a layout's lowest preferred speed (m/s) ...
PED_SPEED_SPAN = (0.1, 0.3)  # ... and of its spread: speeds are drawn in [min, min + span].
SOCIAL_SHARE = 0.25
# `procgen-fast` training draws (issue 28: what people do): the lowest preferred speed in [0.2, 0.5] m/s
# and a spread in [0.2, 0.5], so speeds reach 1.0 m/s, and half the layouts walk by social force.
# The listed layouts (`procgen-dev`, `procgen-test`) never use these.
FAST_SPEED_MIN = (0.2, 0.5)
FAST_SPEED_SPAN = (0.2, 0.5)
FAST_SOCIAL_SHARE = 0.5
TRIES = 8  # Candidate centres per disc or box.
LIST_SEEDS = {"procgen-dev": (1000, 32), "procgen-test": (5000, 64)}  # name: (first index, count).


def list_seed(index: int) -> int:
    """The (even) generator seed of listed layout `index`; training seeds are odd (`training_seed`)."""
    return (2 * index) & 0xFFFFFFFF


def training_seed(seed: jax.Array) -> jax.Array:
    """An odd uint32 seed: disjoint from every `list_seed`."""
    return fastrand.as_seed(seed) | jnp.uint32(1)


def _wall_with_door(vertical, at, lo, hi, door_c, door_w) -> jax.Array:
    """(2, 4) the two segments of a wall at x = at (vertical) or y = at from lo to hi, door at door_c."""
    a, b = door_c - door_w / 2, door_c + door_w / 2
    v = jnp.stack([jnp.stack([at, lo, at, a]), jnp.stack([at, b, at, hi])])
    h = jnp.stack([jnp.stack([lo, at, a, at]), jnp.stack([b, at, hi, at])])
    return jnp.where(vertical, v, h)


def _clearance(px, py, segs, mask) -> jax.Array:
    """Distance from points (...) to the masked segments (n, 4)."""
    return _min_over_objects(jnp.full(jnp.shape(px), FAR, jnp.float32), point_segment_distance, segs, mask, px, py)


def generate(seed: jax.Array, bounds: jax.Array, fast: jax.Array | bool = False) -> dict:
    """One layout from a uint32 seed (pure, jittable).

    Args:
      seed: () uint32 (or a JAX key); bounds: (4,) xmin, ymin, xmax, ymax of the arena.
      fast: () bool (data) or a Python bool: pedestrians drawn as `procgen-fast`'s (FAST_*), from the
        same random numbers; the geometry is the same either way.
    Returns:
      dict of arrays: interior (MAX_INTERIOR, 4) wall segments and interior_mask (MAX_INTERIOR,);
      discs (MAX_DISCS, 3) x, y, r and disc_mask; boxes (MAX_BOXES, 4) cx, cy, w, h and box_mask;
      num_peds () int32; ped_speed (2,); ped_model () int32 index into PED_MODELS.
    """
    u = fastrand.uniform(seed, (32,))
    lo, hi = bounds[:2], bounds[2:]
    # MAIN WALL: vertical (x = s) or horizontal (y = s); "along" is the axis the wall runs along.
    vertical = u[0] < 0.5
    ax = jnp.where(vertical, 0, 1)  # Axis the wall's position is measured on.
    al = 1 - ax
    a_lo, a_hi, s_lo, s_hi = lo[ax], hi[ax], lo[al], hi[al]
    main_on = u[1] < MAIN_WALL_P
    s = a_lo + ROOM_MIN + u[2] * (a_hi - a_lo - 2 * ROOM_MIN)
    w_main = DOOR_WIDTH[0] + u[3] * (DOOR_WIDTH[1] - DOOR_WIDTH[0])
    c_main = s_lo + w_main / 2 + DOOR_POST + u[4] * (s_hi - s_lo - w_main - 2 * DOOR_POST)
    main = _wall_with_door(vertical, s, s_lo, s_hi, c_main, w_main)
    segs, masks, doors = [main], [jnp.stack([main_on, main_on])], [(s, c_main, vertical, main_on)]
    # SIDE WALLS: across each side of the main wall, perpendicular to it, with their own doorway.
    for i, (r_lo, r_hi) in enumerate(((a_lo, s), (s, a_hi))):
        k = 5 + 4 * i
        t = s_lo + ROOM_MIN + u[k] * (s_hi - s_lo - 2 * ROOM_MIN)
        w = DOOR_WIDTH[0] + u[k + 1] * (DOOR_WIDTH[1] - DOOR_WIDTH[0])
        width = r_hi - r_lo
        c = r_lo + w / 2 + DOOR_POST + u[k + 2] * (width - w - 2 * DOOR_POST)
        on = main_on & (u[k + 3] < SUB_WALL_P) & (width >= w + 2 * DOOR_POST + 0.2)
        on = on & (jnp.abs(t - c_main) >= w_main / 2 + PASSAGE)  # Never across the main doorway.
        segs.append(_wall_with_door(~vertical, t, r_lo, r_hi, c, w))
        masks.append(jnp.stack([on, on]))
        doors.append((t, c, ~vertical, on))
    walls, wall_mask = jnp.concatenate(segs), jnp.concatenate(masks)  # (6, 4), (6,)
    arena = jnp.stack([jnp.stack([lo[0], lo[1], hi[0], lo[1]]), jnp.stack([hi[0], lo[1], hi[0], hi[1]]),
                       jnp.stack([hi[0], hi[1], lo[0], hi[1]]), jnp.stack([lo[0], hi[1], lo[0], lo[1]])])
    # STUB (a dead-end alcove): from arena wall `side` inwards, STUB_CLEAR from all other walls.
    side = jnp.floor(u[13] * 4).astype(jnp.int32)
    length = STUB_LENGTH[0] + u[14] * (STUB_LENGTH[1] - STUB_LENGTH[0])
    bx = lo[0] + STUB_CLEAR + u[15] * (hi[0] - lo[0] - 2 * STUB_CLEAR)
    by = lo[1] + STUB_CLEAR + u[15] * (hi[1] - lo[1] - 2 * STUB_CLEAR)
    base = jnp.select([side == 0, side == 1, side == 2], [jnp.stack([bx, lo[1]]), jnp.stack([hi[0], by]),
                                                          jnp.stack([bx, hi[1]])], jnp.stack([lo[0], by]))
    inward = jnp.select([side == 0, side == 1, side == 2], [jnp.array([0.0, 1.0]), jnp.array([-1.0, 0.0]),
                                                            jnp.array([0.0, -1.0])], jnp.array([1.0, 0.0]))
    tip = base + length * inward
    stub = jnp.concatenate([base, tip])
    frac = jnp.linspace(0.02, 1.0, 16)  # Points along the stub (its host wall is left out below).
    pts = base[None] + (frac * length)[:, None] * inward[None]
    others = jnp.concatenate([walls, arena])
    other_mask = jnp.concatenate([wall_mask, jnp.arange(4) != side])
    stub_on = (u[16] < STUB_P) & (jnp.min(_clearance(pts[:, 0], pts[:, 1], others, other_mask)) >= STUB_CLEAR)
    walls = jnp.concatenate([walls, stub[None]])
    wall_mask = jnp.concatenate([wall_mask, stub_on[None]])
    all_walls, all_mask = jnp.concatenate([arena, walls]), jnp.concatenate([jnp.ones(4, bool), wall_mask])
    # DISCS AND BOXES: each PASSAGE clear of every wall and of the objects placed before it.
    n_discs = jnp.floor(u[17] * (MAX_DISCS + 1)).astype(jnp.int32)
    n_boxes = jnp.floor(u[18] * (MAX_BOXES + 1)).astype(jnp.int32)
    n_obj = MAX_DISCS + MAX_BOXES
    v = fastrand.uniform(fastrand.split(seed, 1)[0], (4, n_obj, TRIES))
    size = fastrand.uniform(fastrand.split(seed, 2)[1], (2, n_obj))
    radius = DISC_RADIUS[0] + size[0, :MAX_DISCS] * (DISC_RADIUS[1] - DISC_RADIUS[0])
    sides = BOX_SIDE[0] + size[:, MAX_DISCS:].T * (BOX_SIDE[1] - BOX_SIDE[0])  # (MAX_BOXES, 2)
    bound_r = jnp.concatenate([radius, 0.5 * jnp.linalg.norm(sides, axis=-1)])
    wanted = jnp.concatenate([jnp.arange(MAX_DISCS) < n_discs, jnp.arange(MAX_BOXES) < n_boxes])
    placed, ok_all = [], []
    for i in range(n_obj):  # Unrolled: a handful of objects, each against those before it.
        cx = lo[0] + v[0, i] * (hi[0] - lo[0])
        cy = lo[1] + v[1, i] * (hi[1] - lo[1])
        ok = _clearance(cx, cy, all_walls, all_mask) >= bound_r[i] + PASSAGE
        for j, (px, py) in enumerate(placed):
            gap = jnp.sqrt((cx - px) ** 2 + (cy - py) ** 2) - bound_r[j] - bound_r[i]
            ok = ok & ((gap >= PASSAGE) | ~ok_all[j])
        first = jnp.argmax(ok)
        placed.append((cx[first], cy[first]))
        ok_all.append(wanted[i] & ok[first])
    xy = jnp.array([[x, y] for x, y in placed])
    found = jnp.stack(ok_all)
    discs = jnp.concatenate([xy[:MAX_DISCS], radius[:, None]], -1)
    boxes = jnp.concatenate([xy[MAX_DISCS:], sides], -1)
    # PEDESTRIANS
    speed_min = PED_SPEED_MIN[0] + u[19] * (PED_SPEED_MIN[1] - PED_SPEED_MIN[0])
    span = PED_SPEED_SPAN[0] + u[20] * (PED_SPEED_SPAN[1] - PED_SPEED_SPAN[0])
    share = SOCIAL_SHARE
    if fast is not False:  # A Python False (the listed layouts) compiles exactly the draws it always did.
        speed_min = jnp.where(fast, FAST_SPEED_MIN[0] + u[19] * (FAST_SPEED_MIN[1] - FAST_SPEED_MIN[0]), speed_min)
        span = jnp.where(fast, FAST_SPEED_SPAN[0] + u[20] * (FAST_SPEED_SPAN[1] - FAST_SPEED_SPAN[0]), span)
        share = jnp.where(fast, FAST_SOCIAL_SHARE, SOCIAL_SHARE)
    return dict(
        interior=walls, interior_mask=wall_mask,
        discs=discs, disc_mask=found[:MAX_DISCS], boxes=boxes, box_mask=found[MAX_DISCS:],
        num_peds=jnp.floor(u[21] * (MAX_PEDS + 1)).astype(jnp.int32),
        ped_speed=jnp.stack([speed_min, speed_min + span]),
        ped_model=jnp.where(u[22] < share, PED_MODELS.index("social_force"),
                            PED_MODELS.index("random_walk")).astype(jnp.int32),
    )


_generate_jit = jax.jit(generate)


def layout_arrays(seed: int, arena: tuple[float, float] = (8.0, 8.0)) -> dict:
    """`generate` for a Python int seed, as NumPy arrays (eager; the fixed lists and figures)."""
    bounds = jnp.asarray([0.0, 0.0, *arena], jnp.float32)
    return jax.tree.map(np.asarray, _generate_jit(jnp.uint32(seed), bounds))


def layout_spec(name: str, seed: int, arena: tuple[float, float] = (8.0, 8.0)):
    """The layout of `seed` as a fixed `ScenarioSpec` called `name`."""
    from otd3_jax.env.scenarios import ScenarioSpec  # Local: scenarios imports this module.

    g = layout_arrays(seed, arena)
    rows = lambda a, m: tuple(tuple(float(x) for x in r) for r, k in zip(a, m) if k)  # noqa: E731
    return ScenarioSpec(name, arena=arena, segments=rows(g["interior"], g["interior_mask"]),
                        discs=rows(g["discs"], g["disc_mask"]), boxes=rows(g["boxes"], g["box_mask"]),
                        num_peds=int(g["num_peds"]), ped_model=PED_MODELS[int(g["ped_model"])],
                        ped_speed=(float(g["ped_speed"][0]), float(g["ped_speed"][1])))


@functools.lru_cache(maxsize=None)
def listed_specs(name: str) -> tuple:
    """The fixed layouts of a list preset (`procgen-dev`, `procgen-test`), each checked `solvable`.

    Raises:
      ValueError: an unknown list name, or a layout that is not solvable (a generator bug).
    """
    if name not in LIST_SEEDS:
        raise ValueError(f"unknown layout list {name!r}: expected one of {sorted(LIST_SEEDS)}")
    first, count = LIST_SEEDS[name]
    seeds = [list_seed(first + i) for i in range(count)]
    for i, seed in enumerate(seeds):
        if not solvable(layout_scene(layout_arrays(seed))):
            raise ValueError(f"layout {name}/{i} is not solvable: the generator broke its own rule")
    return tuple(layout_spec(f"{name}/{i}", seed) for i, seed in enumerate(seeds))


def layout_scene(g: dict, arena: tuple[float, float] = (8.0, 8.0)):
    """The `Scene` of a `generate` result, in its fixed shapes (one compiled check for every layout)."""
    from otd3_jax.env.scenarios import _box_edges  # Local: scenarios imports this module.
    from otd3_jax.env.types import Scene

    w, h = arena
    segs = jnp.concatenate([jnp.asarray(arena_walls(w, h), jnp.float32), g["interior"],
                            _box_edges(jnp.asarray(g["boxes"]))])
    mask = jnp.concatenate([jnp.ones(4, bool), g["interior_mask"], jnp.repeat(g["box_mask"], 4)])
    return Scene(segments=segs, segment_mask=mask, circles=jnp.asarray(g["discs"]), circle_mask=jnp.asarray(g["disc_mask"]),
                 bounds=jnp.asarray([0.0, 0.0, w, h], jnp.float32), boxes=jnp.asarray(g["boxes"]),
                 box_mask=jnp.asarray(g["box_mask"]), arena_walls=True)


def solvable(scene, goal_clearance: float = 0.4, robot_radius: float = 0.2) -> bool:
    """Is every place a goal may be drawn (clearance >= goal_clearance) reachable from every other
    through the planner's field (`planner.distance_field`, 0.25 m cells or finer)? Eager."""
    from otd3_jax.env.types import EnvParams

    grid = max(32, int(math.ceil(float(max(scene.bounds[2] - scene.bounds[0], scene.bounds[3] - scene.bounds[1])) / 0.25)))
    field, goals = _goal_field(scene, EnvParams(path_grid=grid, goal_clearance=goal_clearance, robot_radius=robot_radius))
    goals = np.asarray(goals)
    return bool(goals.any() and np.all(np.asarray(field)[goals] < 1e5))


@functools.partial(jax.jit, static_argnums=1)
def _goal_field(scene, params):
    """(planner field from the cell of most clearance, cells where goals may lie), each (G, G)."""
    from otd3_jax.env import planner  # Local: planner is only needed for this check.
    from otd3_jax.env.scene import static_clearance_xy

    X, Y, _, _ = planner._cells(scene.bounds, params.path_grid)
    clear = static_clearance_xy(scene, X, Y)
    i = jnp.argmax(clear)
    field = planner.distance_field(scene, jnp.stack([X.ravel()[i], Y.ravel()[i]]), params)
    return field, clear >= params.goal_clearance
