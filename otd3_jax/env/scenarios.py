"""Scenario presets (docs/method.md §3) and user scenarios from YAML, as scene generators made of data (D10).

A `ScenarioSpec` is plain Python (lists of geometry, pedestrian settings), validated eagerly so that
bad input fails before anything compiles. `to_data` turns it into a `ScenarioData` pytree padded to
the env's capacities; `sample_scene` draws one scene from it under jit (fixed layout, or disc and box
centres redrawn at every respawn when `randomize`).

Procedural layouts (`otd3_jax.env.procgen`): `procgen` draws a new layout at every respawn
(training); `procgen-dev` (32) and `procgen-test` (64) are fixed lists of generated layouts, for
choosing and for reporting only (docs/method.md D11). `get_specs` gives every layout of a name; a list spreads
over env copies (copy i in layout i mod count). They are not in `PRESETS` (the default set an env is
padded for), because their capacities (11 walls, 3 boxes, 10 pedestrians) make every step dearer.

YAML format (every key optional except `arena`):

    arena: [8.0, 8.0]                  # width, height (m); walls are added around it
    segments: [[x0, y0, x1, y1], ...]  # interior walls
    discs: [[x, y, r], ...]
    boxes: [[cx, cy, w, h], ...]       # axis-aligned
    randomize: false                   # redraw disc/box centres at every respawn
    pedestrians:
      count: 4
      model: random_walk               # or social_force
      speed: [0.2, 0.6]                # preferred speed range (m/s)
      waypoint_time: [4.0, 12.0]       # s before a new waypoint
      heading_noise: 0.3               # rad / sqrt(s)
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import jax
import jax.numpy as jnp

import numpy as np
import yaml

from otd3_jax.env import fastrand, planner, procgen
from otd3_jax.env.scene import arena_walls, box_segments, make_scene, pick_best
from otd3_jax.env.types import PED_MODELS, EnvParams, ScenarioData, Scene

PROCGEN = "procgen"
PROCGEN_FAST = "procgen-fast"  # `procgen` with faster pedestrians, more of them by social force (training).

Seq = tuple[tuple[float, ...], ...]


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    """A scenario in plain Python: the input of `to_data`."""

    name: str
    arena: tuple[float, float] = (8.0, 8.0)
    segments: Seq = ()
    discs: Seq = ()
    boxes: Seq = ()
    randomize: bool = False
    num_peds: int = 0
    ped_model: str = "random_walk"
    ped_speed: tuple[float, float] = (0.2, 0.6)
    ped_waypoint_time: tuple[float, float] = (4.0, 12.0)
    ped_heading_noise: float = 0.3
    procedural: bool = False  # A new procgen layout at every respawn; geometry and pedestrian fields unused.
    fast_peds: bool = False  # procedural: pedestrians up to 1.0 m/s, half by social force (`procgen-fast`).

    def __post_init__(self) -> None:
        w, h = self.arena
        if not (w > 0 and h > 0):
            raise ValueError(f"scenario {self.name!r}: arena={self.arena!r} must have width, height > 0")
        for i, d in enumerate(self.discs):
            if len(d) != 3:
                raise ValueError(f"scenario {self.name!r}: disc {i}={d!r}: expected [x, y, r]")
            if not d[2] > 0:
                raise ValueError(f"scenario {self.name!r}: disc {i} has radius {d[2]!r}: radius must be > 0")
        for i, b in enumerate(self.boxes):
            if len(b) != 4 or not (b[2] > 0 and b[3] > 0):
                raise ValueError(f"scenario {self.name!r}: box {i}={b!r}: expected [cx, cy, w, h] with w, h > 0")
        for i, s in enumerate(self.segments):
            if len(s) != 4:
                raise ValueError(f"scenario {self.name!r}: segment {i}={s!r}: expected [x0, y0, x1, y1]")
        if self.num_peds < 0:
            raise ValueError(f"scenario {self.name!r}: pedestrian count {self.num_peds} must be >= 0")
        if self.ped_model not in PED_MODELS:
            raise ValueError(f"scenario {self.name!r}: pedestrian model {self.ped_model!r}: must be one of {PED_MODELS}")
        lo, hi = self.ped_speed
        if not 0 <= lo <= hi:
            raise ValueError(f"scenario {self.name!r}: pedestrian speed {self.ped_speed!r}: need 0 <= min <= max")
        lo, hi = self.ped_waypoint_time
        if not 0 < lo <= hi:
            raise ValueError(f"scenario {self.name!r}: waypoint_time {self.ped_waypoint_time!r}: need 0 < min <= max")
        if self.ped_heading_noise < 0:
            raise ValueError(f"scenario {self.name!r}: heading_noise {self.ped_heading_noise} must be >= 0")

    @property
    def ped_models(self) -> tuple[str, ...]:
        """The pedestrian models this scenario may use."""
        return PED_MODELS if self.procedural else (self.ped_model,)

    @property
    def walls(self) -> list[tuple[float, float, float, float]]:
        """Arena walls + interior walls: the segments that never move."""
        return arena_walls(*self.arena) + [tuple(s) for s in self.segments]

    @property
    def all_segments(self) -> list[tuple[float, float, float, float]]:
        """Walls + box edges (box edges last, so they can move)."""
        segs = self.walls
        for b in self.boxes:
            segs += box_segments(*b)
        return segs

    def scene(self) -> Scene:
        """The fixed layout as a Scene, exactly sized."""
        return make_scene(circles=self.discs, segments=self.walls, boxes=self.boxes, bounds=(0.0, 0.0, *self.arena))


# A fixed layout per preset, in an 8 m x 8 m arena.
_CROWDED_DISCS = ((2.0, 2.0, 0.35), (6.0, 2.2, 0.3), (2.2, 6.0, 0.3), (5.8, 5.6, 0.35))
_CROWDED_BOXES = ((4.0, 4.0, 0.8, 0.8), (4.0, 1.3, 1.2, 0.4))
PRESETS: dict[str, ScenarioSpec] = {
    "train-static": ScenarioSpec(
        "train-static",
        discs=((2.0, 2.0, 0.35), (6.0, 6.0, 0.35), (2.0, 6.0, 0.3)),
        boxes=((5.5, 2.5, 1.0, 0.6), (4.0, 4.5, 0.6, 1.0), (2.5, 4.0, 0.8, 0.4)),
        randomize=True,
    ),
    "train-dynamic2": ScenarioSpec("train-dynamic2", num_peds=2, randomize=True),
    "train-crowded": ScenarioSpec(
        "train-crowded", discs=_CROWDED_DISCS, boxes=_CROWDED_BOXES, num_peds=6, randomize=True
    ),
    # Structured layouts for training (not eval-1's): a wall across the arena and one up from it,
    # with 1.2 m doorways, joining three rooms; randomised, it also appears mirrored or rotated.
    "train-rooms": ScenarioSpec(
        "train-rooms",
        segments=((0.0, 3.0, 5.0, 3.0), (6.2, 3.0, 8.0, 3.0), (3.4, 3.0, 3.4, 5.6), (3.4, 6.8, 3.4, 8.0)),
        discs=((1.5, 1.5, 0.3), (6.5, 5.5, 0.3)),
        num_peds=3,
        randomize=True,
    ),
    "eval-1": ScenarioSpec(
        "eval-1",
        # Two interior walls with doorways make three rooms joined by 1.2 m gaps.
        segments=((2.7, 0.0, 2.7, 3.0), (2.7, 4.2, 2.7, 8.0), (5.3, 0.0, 5.3, 4.8), (5.3, 6.0, 5.3, 8.0)),
        discs=((1.3, 2.0, 0.3), (4.0, 6.5, 0.3), (4.0, 1.5, 0.3), (6.7, 4.0, 0.3)),
        num_peds=2,
    ),
    "eval-2": ScenarioSpec("eval-2", discs=((2.7, 4.0, 0.35), (5.3, 4.0, 0.35)), num_peds=4),
    "eval-3": ScenarioSpec("eval-3", discs=_CROWDED_DISCS, boxes=_CROWDED_BOXES, num_peds=6),
}

_YAML_KEYS = {"name", "arena", "segments", "discs", "boxes", "randomize", "pedestrians"}
_PED_KEYS = {"count", "model", "speed", "waypoint_time", "heading_noise"}


def _tuples(x: Any, what: str, path: str) -> Seq:
    if x is None:
        return ()
    if not isinstance(x, list) or not all(isinstance(r, list) and all(isinstance(v, (int, float)) for v in r) for r in x):
        raise ValueError(f"{path}: '{what}' must be a list of number lists, got {x!r}")
    return tuple(tuple(float(v) for v in r) for r in x)


def load_yaml(path: str) -> ScenarioSpec:
    """Read a user scenario from YAML (format in the module docstring); ValueError if malformed."""
    try:
        with open(path) as f:
            raw = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise ValueError(f"scenario file {path}: not valid YAML: {e}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"scenario file {path}: expected a mapping at top level, got {type(raw).__name__}")
    unknown = set(raw) - _YAML_KEYS
    if unknown:
        raise ValueError(f"scenario file {path}: unknown keys {sorted(unknown)}; allowed: {sorted(_YAML_KEYS)}")
    arena = raw.get("arena")
    if not (isinstance(arena, list) and len(arena) == 2 and all(isinstance(v, (int, float)) for v in arena)):
        raise ValueError(f"scenario file {path}: 'arena' must be [width, height], got {arena!r}")
    peds = raw.get("pedestrians") or {}
    if not isinstance(peds, dict) or set(peds) - _PED_KEYS:
        raise ValueError(f"scenario file {path}: 'pedestrians' must be a mapping with keys in {sorted(_PED_KEYS)}, got {peds!r}")
    count = peds.get("count", 0)
    if not isinstance(count, int):
        raise ValueError(f"scenario file {path}: pedestrians.count={count!r} must be an integer")
    def pair(k, default):
        v = peds.get(k, default)
        if not (isinstance(v, list | tuple) and len(v) == 2 and all(isinstance(x, int | float) for x in v)):
            raise ValueError(f"scenario file {path}: pedestrians.{k}={v!r} must be [min, max], two numbers")
        return float(v[0]), float(v[1])

    noise = peds.get("heading_noise", 0.3)
    if not isinstance(noise, int | float):
        raise ValueError(f"scenario file {path}: pedestrians.heading_noise={noise!r} must be a number")
    return ScenarioSpec(
        name=str(raw.get("name", os.path.basename(path))),
        arena=(float(arena[0]), float(arena[1])),
        segments=_tuples(raw.get("segments"), "segments", path),
        discs=_tuples(raw.get("discs"), "discs", path),
        boxes=_tuples(raw.get("boxes"), "boxes", path),
        randomize=bool(raw.get("randomize", False)),
        num_peds=count,
        ped_model=str(peds.get("model", "random_walk")),
        ped_speed=pair("speed", (0.2, 0.6)),
        ped_waypoint_time=pair("waypoint_time", (4.0, 12.0)),
        ped_heading_noise=float(noise),
    )


PROCGEN_SPEC = ScenarioSpec(PROCGEN, num_peds=procgen.MAX_PEDS, procedural=True)
PROCGEN_FAST_SPEC = ScenarioSpec(PROCGEN_FAST, num_peds=procgen.MAX_PEDS, procedural=True, fast_peds=True)
LAYOUT_LISTS = tuple(procgen.LIST_SEEDS)  # procgen-dev, procgen-test
SCENARIO_NAMES = (*PRESETS, PROCGEN, PROCGEN_FAST, *LAYOUT_LISTS)  # Every name `get_specs` knows.


def get_specs(name_or_path: str) -> tuple[ScenarioSpec, ...]:
    """Every layout of a scenario name: one for a preset, `procgen` or a YAML path; the list for
    `procgen-dev` / `procgen-test`."""
    if name_or_path in LAYOUT_LISTS:
        return procgen.listed_specs(name_or_path)
    return (get_spec(name_or_path),)


def get_spec(name_or_path: str) -> ScenarioSpec:
    """A preset by name (`procgen` included; a layout list gives its first layout), or a YAML file by path."""
    if name_or_path in PRESETS:
        return PRESETS[name_or_path]
    if name_or_path == PROCGEN:
        return PROCGEN_SPEC
    if name_or_path == PROCGEN_FAST:
        return PROCGEN_FAST_SPEC
    if name_or_path in LAYOUT_LISTS:
        return procgen.listed_specs(name_or_path)[0]
    if name_or_path.endswith((".yaml", ".yml")):
        if not os.path.isfile(name_or_path):
            raise ValueError(f"scenario file {name_or_path!r} does not exist")
        return load_yaml(name_or_path)
    raise ValueError(f"unknown scenario {name_or_path!r}: expected one of {list(SCENARIO_NAMES)} or a .yaml path")


def capacities(specs: list[ScenarioSpec]) -> dict[str, int]:
    """Padded sizes that fit every given scenario (so they share one compiled program)."""
    proc = any(s.procedural for s in specs)
    max_walls = max(4 + (procgen.MAX_INTERIOR if s.procedural else len(s.segments)) for s in specs)
    max_boxes = max(procgen.MAX_BOXES if s.procedural else len(s.boxes) for s in specs)
    return dict(
        max_segments=max_walls + 4 * max_boxes,
        max_circles=max(procgen.MAX_DISCS if s.procedural else max(1, len(s.discs)) for s in specs),
        max_boxes=max_boxes,
        max_peds=max(s.num_peds for s in specs),
        randomize_layouts=any(s.randomize for s in specs),
        procgen_layouts=proc,
    )


def check_feasible(spec: ScenarioSpec, params: EnvParams) -> None:
    """Eager checks that goals, spawns and pedestrians can be placed; ValueError otherwise."""
    if spec.num_peds > params.max_peds:
        raise ValueError(f"scenario {spec.name!r}: {spec.num_peds} pedestrians exceed max_peds={params.max_peds}")
    if spec.procedural:
        return  # Feasible by construction (`procgen`); its capacities are checked by `to_data`.
    scene = spec.scene()
    w, h = spec.arena
    xs, ys = np.meshgrid(np.linspace(0, w, 41), np.linspace(0, h, 41))
    pts = np.stack([xs.ravel(), ys.ravel()], -1)
    from otd3_jax.env.scene import static_clearance  # Local: eager numpy-sized check.

    clear = np.asarray(static_clearance(scene, jnp.asarray(pts, jnp.float32)))
    free_goal = pts[clear >= max(params.goal_clearance, params.robot_radius)]
    if len(free_goal) < 2:
        raise ValueError(f"scenario {spec.name!r}: no free space for goals with clearance {params.goal_clearance} m")
    dists = np.linalg.norm(free_goal[:, None] - free_goal[None], axis=-1)
    if not np.any((dists >= params.goal_min_dist) & (dists <= params.goal_max_dist)):
        raise ValueError(
            f"scenario {spec.name!r}: goals cannot be placed {params.goal_min_dist}-{params.goal_max_dist} m apart in free space"
        )
    free_area = (clear >= params.ped_radius).mean() * w * h
    ped_area = spec.num_peds * math.pi * (params.ped_radius + 0.1) ** 2
    if ped_area > 0.3 * free_area:
        raise ValueError(
            f"scenario {spec.name!r}: {spec.num_peds} pedestrians do not fit ({ped_area:.2f} m^2 of discs in "
            f"{free_area:.2f} m^2 free; at most 30% may be covered)"
        )


def to_data(spec: ScenarioSpec, params: EnvParams) -> ScenarioData:
    """Pad a spec to the env's capacities.

    Raises:
      ValueError: the spec does not fit the env's capacities, or walks by a model the env does not compile.
    """
    if params.ped_model not in (spec.ped_model, "mixed") or (spec.procedural and params.ped_model != "mixed"):
        raise ValueError(f"scenario {spec.name!r}: pedestrian model(s) {list(spec.ped_models)} are not compiled in "
                         f"this env (ped_model={params.ped_model!r}); build it with share_with including this scenario")
    if spec.procedural and not (params.procgen_layouts and params.max_circles >= procgen.MAX_DISCS
                                and params.max_boxes >= procgen.MAX_BOXES and params.max_peds >= procgen.MAX_PEDS
                                and params.max_segments - 4 * params.max_boxes >= 4 + procgen.MAX_INTERIOR):
        raise ValueError(f"scenario {spec.name!r} is procedural: build the env with share_with including "
                         f"{PROCGEN!r} (procgen_layouts=True and its capacities)")
    if params.path_hint:  # Eager: a grid too coarse for this arena lets the planner's wavefront cross walls.
        planner.check_grid(spec.arena, params, spec.name)
    walls = spec.walls
    max_boxes = params.max_boxes
    n_fixed = params.max_segments - 4 * max_boxes
    if len(spec.boxes) > max_boxes:
        raise ValueError(f"scenario {spec.name!r}: {len(spec.boxes)} boxes exceed max_boxes={max_boxes}")
    if len(walls) > n_fixed:
        raise ValueError(f"scenario {spec.name!r}: {len(walls)} walls do not fit max_segments={params.max_segments}")
    if len(spec.discs) > params.max_circles:
        raise ValueError(f"scenario {spec.name!r}: {len(spec.discs)} discs exceed max_circles={params.max_circles}")
    w = np.zeros((n_fixed, 4), np.float32)
    w[: len(walls)] = np.array(walls, np.float32).reshape(-1, 4)
    d = np.zeros((params.max_circles, 3), np.float32)
    d[:, 2] = 1.0
    d[: len(spec.discs)] = np.array(spec.discs, np.float32).reshape(-1, 3)
    b = np.zeros((max_boxes, 4), np.float32)
    b[:, 2:] = 1.0
    if spec.boxes:
        b[: len(spec.boxes)] = np.array(spec.boxes, np.float32).reshape(-1, 4)
    return ScenarioData(
        walls=jnp.asarray(w),
        wall_mask=jnp.arange(n_fixed) < len(walls),
        discs=jnp.asarray(d),
        disc_mask=jnp.arange(params.max_circles) < len(spec.discs),
        boxes=jnp.asarray(b),
        box_mask=jnp.arange(max_boxes) < len(spec.boxes),
        bounds=jnp.asarray([0.0, 0.0, *spec.arena], jnp.float32),
        randomize=jnp.asarray(spec.randomize),
        num_peds=jnp.asarray(spec.num_peds, jnp.int32),
        ped_speed=jnp.asarray(spec.ped_speed, jnp.float32),
        ped_waypoint_time=jnp.asarray(spec.ped_waypoint_time, jnp.float32),
        ped_heading_noise=jnp.asarray(spec.ped_heading_noise, jnp.float32),
        ped_model=jnp.asarray(PED_MODELS.index(spec.ped_model), jnp.int32),
        procedural=jnp.asarray(spec.procedural),
        fast_peds=jnp.asarray(spec.fast_peds),
    )


def _box_edges(boxes: jax.Array) -> jax.Array:
    """(n, 4) boxes cx, cy, w, h -> (4n, 4) segments, in `box_segments` order."""
    cx, cy, hw, hh = boxes[:, 0], boxes[:, 1], boxes[:, 2] / 2, boxes[:, 3] / 2
    x0, x1, y0, y1 = cx - hw, cx + hw, cy - hh, cy + hh
    segs = jnp.stack(
        [jnp.stack([x0, y0, x1, y0], -1), jnp.stack([x1, y0, x1, y1], -1),
         jnp.stack([x1, y1, x0, y1], -1), jnp.stack([x0, y1, x0, y0], -1)], 1)
    return segs.reshape(-1, 4)


def _randomize_centres(key, data: ScenarioData, tries: int = 16) -> tuple[jax.Array, jax.Array]:
    """Redraw disc and box centres uniformly, each away from the ones already placed."""
    lo, hi = data.bounds[:2], data.bounds[2:]
    discs, boxes = data.discs, data.boxes
    n_d, n_b = discs.shape[0], boxes.shape[0]
    # Bounding radius of every object, discs first, then boxes.
    rad = jnp.concatenate([discs[:, 2], 0.5 * jnp.linalg.norm(boxes[:, 2:], axis=-1)])
    valid = jnp.concatenate([data.disc_mask, data.box_mask])
    margin = rad + 0.5  # Leave a robot-sized passage between objects and to the walls.
    u = fastrand.uniform(key, (2, n_d + n_b, tries))
    cand_x = lo[0] + margin[:, None] + u[0] * (hi[0] - lo[0] - 2 * margin[:, None])
    cand_y = lo[1] + margin[:, None] + u[1] * (hi[1] - lo[1] - 2 * margin[:, None])

    placed = []
    for i in range(n_d + n_b):  # Unrolled: a handful of objects, each against those before it.
        cx, cy = cand_x[i], cand_y[i]  # (tries,)
        ok = jnp.ones(cx.shape, bool)
        for j, (px, py) in enumerate(placed):
            gap = jnp.sqrt((cx - px) ** 2 + (cy - py) ** 2) - rad[j] - rad[i]
            ok = ok & ((gap > 0.5) | ~valid[j])
        placed.append(pick_best(ok, cx, cy))  # First candidate clear of all (the first one if none is).
    xy = jnp.array(placed) if placed else jnp.zeros((0, 2))
    return discs.at[:, :2].set(xy[:n_d]), boxes.at[:, :2].set(xy[n_d:])


def _symmetry(key, walls: jax.Array, bounds: jax.Array) -> jax.Array:
    """Interior walls (rows 4:) under a random symmetry of the arena: mirror x, mirror y and, for a
    square arena, a swap of the axes (8 variants). Rows 0:4, the arena's own walls, are kept."""
    u = fastrand.uniform(key, (3,))
    lo, hi = bounds[:2], bounds[2:]
    xy = walls[4:].reshape(-1, 2, 2)  # (segments, endpoints, xy)
    square = jnp.abs((hi[0] - lo[0]) - (hi[1] - lo[1])) < 1e-6
    rel = xy - lo
    rel = jnp.where((u[2] < 0.5) & square, rel[..., ::-1], rel)
    flip = jnp.stack([u[0] < 0.5, u[1] < 0.5])
    xy = jnp.where(flip, hi - rel, lo + rel)
    return jnp.concatenate([walls[:4], xy.reshape(-1, 4)])


def _procedural(key: jax.Array, data: ScenarioData) -> ScenarioData:
    """data with a `procgen` layout drawn from key in place of its geometry and pedestrian settings."""
    g = procgen.generate(procgen.training_seed(fastrand.split(key, 3)[2]), data.bounds, data.fast_peds)
    n_walls, n_discs, n_boxes = data.walls.shape[0], data.discs.shape[0], data.boxes.shape[0]
    pad = lambda a, n, fill: jnp.concatenate([a, jnp.broadcast_to(jnp.asarray(fill, a.dtype), (n - a.shape[0], *a.shape[1:]))])  # noqa: E731
    walls = pad(jnp.concatenate([data.walls[:4], g["interior"]]), n_walls, 0.0)
    wall_mask = pad(jnp.concatenate([data.wall_mask[:4], g["interior_mask"]]), n_walls, False)
    return data.replace(
        walls=walls, wall_mask=wall_mask, discs=pad(g["discs"], n_discs, 1.0), disc_mask=pad(g["disc_mask"], n_discs, False),
        boxes=pad(g["boxes"], n_boxes, 1.0), box_mask=pad(g["box_mask"], n_boxes, False), num_peds=g["num_peds"],
        ped_speed=g["ped_speed"], ped_model=g["ped_model"])


def draw_layout(key: jax.Array, data: ScenarioData, randomize_layouts: bool = True,
                procgen_layouts: bool = False) -> tuple[Scene, ScenarioData]:
    """(scene, the episode's scenario data) for a respawn: `sample_scene`'s scene; a procedural
    scenario first draws a new layout (and its pedestrian count, speeds and model) into the data.

    `procgen_layouts` (static) compiles the generator at all; without it `data.procedural` is ignored.
    """
    if procgen_layouts:
        data = jax.tree.map(lambda a, b: jnp.where(data.procedural, a, b), _procedural(key, data), data)
    return sample_scene(key, data, randomize_layouts), data


def sample_scene(key: jax.Array, data: ScenarioData, randomize_layouts: bool = True) -> Scene:
    """One scene of the scenario: the fixed layout, or, when `data.randomize`, disc and box centres
    redrawn and interior walls mirrored / rotated by a random symmetry of the arena.

    `randomize_layouts` (static) compiles the randomisation path at all; without it, `data.randomize`
    is ignored and the fixed layout is returned.
    """
    discs, boxes, walls = data.discs, data.boxes, data.walls
    if randomize_layouts:
        r_discs, r_boxes = _randomize_centres(key, data)
        discs = jnp.where(data.randomize, r_discs, discs)
        boxes = jnp.where(data.randomize, r_boxes, boxes)
        if walls.shape[0] > 4:
            walls = jnp.where(data.randomize, _symmetry(fastrand.split(key, 1)[0], walls, data.bounds), walls)
    segments = jnp.concatenate([walls, _box_edges(boxes)])
    seg_mask = jnp.concatenate([data.wall_mask, jnp.repeat(data.box_mask, 4)])
    return Scene(segments=segments, segment_mask=seg_mask, circles=discs, circle_mask=data.disc_mask,
                 bounds=data.bounds, boxes=boxes, box_mask=data.box_mask, arena_walls=True)
