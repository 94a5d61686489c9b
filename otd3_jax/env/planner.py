"""The path hint (optional, `EnvParams.path_hint`): a geodesic distance field over the static map, and
the waypoint it gives the policy.

Why: a reactive policy that only knows the straight-line bearing of its goal stalls behind a wall
(eval-1's failures were time-outs behind the walls between rooms). With the hint it is also shown,
and rewarded along (D4's bearing, progress and speed terms), the direction of a free path.

- `distance_field(scene, goal, params)`: (G, G) path costs (m) to the goal from the centre of each
  cell of a G x G grid over the arena (G = `path_grid`), through cells whose centre has at least
  robot_radius + PATH_MARGIN clearance to static geometry (8-neighbour wavefront; pedestrians are
  ignored: they move). Occupied or unreachable cells hold FAR. Computed once per goal. A move out of
  a cell costs its length times `cell_cost` of that cell: 1 everywhere with path_clearance = 0 (the
  field is then the path length), up to 1 + PATH_CLEARANCE_COST next to geometry otherwise.
- `waypoint(field, scene, position, goal, params)`: the point to head for and the path cost left.
  It is the goal itself when the straight line to it is free, else the farthest of the next
  `path_lookahead` cells of the steepest-descent path from the robot's cell that the robot sees
  along a free straight line (so the bearing is not quantised to the grid's 8 directions).

- `check_grid(arena, params)`: eager refusal of a grid too coarse for its arena (cell diagonal
  >= 2 (robot_radius + PATH_MARGIN)), where the wavefront could step across a wall between two free
  cells. Call it wherever a scenario's arena meets the env's params, before compiling.

"Free straight line": points sampled along it at most 2 * robot_radius apart all have clearance
>= need, so no wall crosses it (a wall crossing the line passes within robot_radius of a sample).
need = robot_radius + PATH_MARGIN; with path_clearance > PATH_MARGIN, need = the smaller of the
clearances of the line's two ends, clipped to [robot_radius + PATH_MARGIN, robot_radius +
path_clearance]: a line may not pass nearer geometry than where the robot is and where it heads.
Why path_clearance: a route that grazes a doorway post is one the safety filter refuses to drive
(docs/experiments.md has the planner-only runs with and without it).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.env.scene import FAR, pick_best, static_clearance_xy
from otd3_jax.env.types import EnvParams, Scene

PATH_MARGIN = 0.05  # Clearance beyond the robot radius a path cell (and a free line) needs.
PATH_CLEARANCE_COST = 2.0  # Extra cost per metre out of a cell at the needed clearance (path_clearance > 0).
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))  # (di_y, di_x).


def min_grid(arena: tuple[float, float], params: EnvParams) -> int:
    """The smallest path_grid whose wavefront cannot cross geometry over an arena (width, height) m."""
    return math.floor(math.hypot(*arena) / (2.0 * _clearance_band(params)[0])) + 1


def check_grid(arena: tuple[float, float], params: EnvParams, name: str = "") -> None:
    """Refuse a path grid too coarse for an arena (eager: call where the scenario's arena is known).

    Why: a free cell's centre has clearance >= need = robot_radius + PATH_MARGIN, and the wavefront
    steps between neighbouring centres without looking between them. Geometry on a step of length s
    lies within s / 2 of one of its ends, so no wall, box or disc can lie across a step shorter than
    2 need; at or beyond it one can (a wall on a cell boundary at 0.5 m cells, i.e. 16 m at G = 32, or
    a 45-degree wall across diagonal steps from 0.354 m cells, 11.3 m at G = 32). So the longest step,
    the cell diagonal, must be < 2 need (0.5 m by default): an 8 m arena needs G >= 23.
    Raises:
      ValueError: with path_hint on and a diagonal step >= 2 need, naming the arena, path_grid, the
        cell size and the smallest path_grid that works.
    """
    if not params.path_hint:
        return
    w, h = float(arena[0]), float(arena[1])
    G = params.path_grid
    hx, hy = w / G, h / G
    need = _clearance_band(params)[0]
    if math.hypot(hx, hy) < 2.0 * need:
        return
    g_min = min_grid((w, h), params)
    fix = (f"use path_grid >= {g_min} (or a smaller arena)" if g_min <= 256 else
           f"no path_grid up to 256 works (it would take path_grid >= {g_min}): use a smaller arena")
    raise ValueError(
        f"{f'scenario {name!r}: ' if name else ''}path_grid={G} over a {w:g} x {h:g} m arena gives "
        f"{hx:.3f} x {hy:.3f} m cells, whose diagonal step {math.hypot(hx, hy):.3f} m is not below "
        f"2 x (robot_radius + PATH_MARGIN) = {2.0 * need:g} m, so the path hint's wavefront could cross a "
        f"wall between two free cells; {fix}")


def _cell_size(bounds: jax.Array, grid: int) -> tuple[jax.Array, jax.Array]:
    """Cell sizes hx, hy of a grid x grid grid over `bounds`."""
    return (bounds[2] - bounds[0]) / grid, (bounds[3] - bounds[1]) / grid


def _cell_of(point: jax.Array, bounds: jax.Array, grid: int) -> tuple[jax.Array, jax.Array]:
    """Column and row (ix, iy) () int32 of the cell holding `point` (2,), clipped to the grid."""
    hx, hy = _cell_size(bounds, grid)
    ix = jnp.clip(jnp.floor((point[0] - bounds[0]) / hx).astype(jnp.int32), 0, grid - 1)
    iy = jnp.clip(jnp.floor((point[1] - bounds[1]) / hy).astype(jnp.int32), 0, grid - 1)
    return ix, iy


def _cells(bounds: jax.Array, grid: int) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Cell centres X, Y (G, G) (row = y index) and cell sizes hx, hy of a grid over `bounds`."""
    hx, hy = _cell_size(bounds, grid)
    centres = jnp.arange(grid, dtype=jnp.float32) + 0.5
    X, Y = jnp.meshgrid(bounds[0] + centres * hx, bounds[1] + centres * hy, indexing="xy")
    return X, Y, hx, hy


def _steps(hx: jax.Array, hy: jax.Array) -> list[jax.Array]:
    """Length of the move to each of the 8 neighbours, in `_NEIGHBOURS` order."""
    return [jnp.sqrt((dx * hx) ** 2 + (dy * hy) ** 2) for dy, dx in _NEIGHBOURS]


def _clearance_band(params: EnvParams) -> tuple[float, float]:
    """(need, want): the centre clearance a path cell needs, and the one the route prefers (>= need)."""
    need = params.robot_radius + PATH_MARGIN
    return need, max(need, params.robot_radius + params.path_clearance)


def cell_cost(clear: jax.Array, params: EnvParams) -> jax.Array:
    """Cost per metre of a move out of a cell whose centre has clearance `clear` (any shape, m).

    1 at or beyond the wanted clearance, rising linearly to 1 + PATH_CLEARANCE_COST at the needed one;
    all ones when path_clearance <= PATH_MARGIN (the shortest path).
    """
    need, want = _clearance_band(params)
    if want <= need:
        return jnp.ones_like(clear)
    return 1.0 + PATH_CLEARANCE_COST * jnp.clip((want - clear) / (want - need), 0.0, 1.0)


def _line_need(params: EnvParams, clear_start: jax.Array, clear_end: jax.Array) -> jax.Array:
    """The clearance a free line must keep (module docstring), broadcast over its ends."""
    need, want = _clearance_band(params)
    return jnp.clip(jnp.minimum(clear_start, clear_end), need, want)


def distance_field(scene: Scene, goal: jax.Array, params: EnvParams) -> jax.Array:
    """Path cost (m) from each cell centre to `goal` (2,) through free cells. (G, G), FAR where none.

    Seeds: free cells within goal_clearance of the goal (no geometry lies that close to a goal, so
    their straight distance is their path length) and the cell holding the goal; then an
    8-neighbour wavefront (Bellman-Ford sweeps until nothing changes).
    """
    G = params.path_grid
    X, Y, hx, hy = _cells(scene.bounds, G)
    clear = static_clearance_xy(scene, X, Y)
    free = clear >= _clearance_band(params)[0]  # Free cells: their centre has the needed clearance.
    cost = cell_cost(clear, params)
    d_goal = jnp.sqrt((X - goal[0]) ** 2 + (Y - goal[1]) ** 2)
    gx, gy = _cell_of(goal, scene.bounds, G)
    seed = free & ((d_goal <= params.goal_clearance) | jnp.zeros((G, G), bool).at[gy, gx].set(True))
    steps = _steps(hx, hy)

    def relax(D):
        P = jnp.pad(D, 1, constant_values=FAR)
        best = D
        for (dy, dx), w in zip(_NEIGHBOURS, steps):
            best = jnp.minimum(best, P[1 + dy: 1 + dy + G, 1 + dx: 1 + dx + G] + w * cost)
        return jnp.where(free, best, FAR)

    def body(c):
        D, _, i = c
        new = relax(relax(D))  # Two sweeps per trip: fewer loop-condition checks.
        return new, jnp.any(new < D), i + 1

    D0 = jnp.where(seed, d_goal, FAR)
    return jax.lax.while_loop(lambda c: c[1] & (c[2] < G * G), body, (D0, jnp.ones((), bool), 0))[0]


def _line_free(scene: Scene, start: jax.Array, ends_x: jax.Array, ends_y: jax.Array, samples: int,
               need: jax.Array) -> jax.Array:
    """For lines start (2,) -> ends (T,): do `samples` points along each (excluding start) all have
    clearance >= need (() or (T,))? (T,) bool."""
    f = jnp.asarray((np.arange(samples) + 1.0) / samples, jnp.float32)[:, None]  # (S, 1)
    px = start[0] + f * (ends_x[None] - start[0])
    py = start[1] + f * (ends_y[None] - start[1])
    return jnp.all(static_clearance_xy(scene, px, py, fence=False) >= need, axis=0)


def waypoint(field: jax.Array, scene: Scene, position: jax.Array, goal: jax.Array, params: EnvParams
             ) -> tuple[jax.Array, jax.Array]:
    """(aim (2,), path cost left ()) for a robot at `position` (2,) heading for `goal` (2,).

    aim = the goal when the straight line to it is free (then the length is the straight one), else
    the farthest free-line-visible cell centre c among the next `path_lookahead` cells of the
    descent path (length |position - c| + field[c]). Where no path exists, the goal.
    """
    G, K = params.path_grid, params.path_lookahead
    b = scene.bounds
    hx, hy = _cell_size(b, G)
    steps = _steps(hx, hy)
    flat = field.reshape(-1)
    ix, iy = _cell_of(position, b, G)

    def descend(c, _):  # DESCENT: to the neighbour through which the path from here is shortest, if lower.
        ix, iy, here = c
        best, bd, bx, by = jnp.float32(jnp.inf), here, ix, iy
        for (dy, dx), w in zip(_NEIGHBOURS, steps):
            ny, nx = iy + dy, ix + dx
            inside = (nx >= 0) & (nx < G) & (ny >= 0) & (ny < G)
            dn = jnp.where(inside, flat[jnp.clip(ny, 0, G - 1) * G + jnp.clip(nx, 0, G - 1)], FAR)
            take = dn + w < best
            best, bd = jnp.where(take, dn + w, best), jnp.where(take, dn, bd)
            bx, by = jnp.where(take, nx, bx), jnp.where(take, ny, by)
        down = bd < here  # At the goal's cells (a local minimum) the chain stays put.
        c = jnp.where(down, bx, ix), jnp.where(down, by, iy), jnp.where(down, bd, here)
        return c, (b[0] + (c[0] + 0.5) * hx, b[1] + (c[1] + 0.5) * hy, c[2])

    # A scan, not an unrolled loop: unrolled, XLA's CPU fusion re-evaluates each step's index
    # arithmetic inside every consumer, 8^K times (measured: a jitted reset never finished).
    _, (cx, cy, cd) = jax.lax.scan(descend, (ix, iy, flat[iy * G + ix]), None, length=K)
    cx, cy, cd = cx[::-1], cy[::-1], cd[::-1]  # Farthest first.
    if params.path_clearance > PATH_MARGIN:  # Lines keep their ends' clearance (module docstring).
        ends = static_clearance_xy(scene, jnp.concatenate([position[:1], goal[:1], cx]),
                                   jnp.concatenate([position[1:], goal[1:], cy]), fence=False)
        need_goal, need_c = _line_need(params, ends[0], ends[1]), _line_need(params, ends[0], ends[2:])
    else:
        need_goal = need_c = jnp.float32(_clearance_band(params)[0])
    # VISIBILITY: sample spacing <= 2 robot radii (module docstring) for goals up to 1.5 goal_max_dist
    # away, and for the chain (<= K cell diagonals long, 2K samples) with cells up to 0.57 m (more than
    # `check_grid` allows: its cells stay below 0.354 m).
    goal_free = _line_free(scene, position, goal[None, 0], goal[None, 1],
                           max(2, math.ceil(1.5 * params.goal_max_dist / (2 * params.robot_radius))), need_goal)[0]
    seen = _line_free(scene, position, cx, cy, 2 * K, need_c)
    seen = seen.at[-1].set(True)  # The nearest cell is the fallback.
    ax, ay, ad = pick_best(seen, cx, cy, cd)
    aim_c = jnp.stack([ax, ay])
    len_c = jnp.linalg.norm(aim_c - position) + ad
    direct = goal_free | (ad >= 0.5 * FAR)
    aim = jnp.where(direct, goal, aim_c)
    length = jnp.where(direct, jnp.linalg.norm(goal - position), len_c)
    return aim, length
