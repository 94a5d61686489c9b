"""The path hint (`otd3_jax.env.planner`): the distance field against a NumPy Dijkstra written here, the
waypoint's analytic cases, and the env with `path_hint=True` (observation, reward, step_batch, errors).
"""

from __future__ import annotations

import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import np_static_clearance
from otd3_jax.env import make, planner, reward
from otd3_jax.env.scene import FAR
from otd3_jax.learner.config import parse_overrides


@pytest.fixture(scope="module")
def env1():
    return make("eval-1", path_hint=True, safety_filter=True)


@pytest.fixture(scope="module")
def scene1(env1):
    return jax.jit(env1.reset)(jax.random.PRNGKey(0)).pipeline_state.scene  # eval-1 is a fixed layout.


def np_cost(clear: np.ndarray, params) -> np.ndarray:
    """`planner.cell_cost` written out: 1 + 2 (want - clear) / (want - need), clipped to [1, 3]."""
    need = params.robot_radius + planner.PATH_MARGIN
    want = params.robot_radius + params.path_clearance
    if want <= need:
        return np.ones_like(clear)
    return 1.0 + planner.PATH_CLEARANCE_COST * np.clip((want - clear) / (want - need), 0.0, 1.0)


def np_field(scene, goal, params) -> np.ndarray:
    """8-neighbour Dijkstra in float64 over the same free cells, seeded like `distance_field`; a move
    into a cell costs its length times that cell's `np_cost`."""
    G = params.path_grid
    b = np.asarray(scene.bounds, np.float64)
    h = (b[2:] - b[:2]) / G
    c = np.arange(G) + 0.5
    X, Y = np.meshgrid(b[0] + c * h[0], b[1] + c * h[1], indexing="xy")
    pts = np.stack([X, Y], -1).reshape(-1, 2)
    clear = np_static_clearance(pts, scene.segments, scene.segment_mask, scene.circles, scene.circle_mask,
                                scene.boxes, scene.box_mask).reshape(G, G)
    free = clear >= params.robot_radius + planner.PATH_MARGIN
    cost = np_cost(clear, params)
    d_goal = np.hypot(X - goal[0], Y - goal[1])
    gi = np.clip(np.floor((np.asarray(goal) - b[:2]) / h).astype(int), 0, G - 1)
    seed = free & (d_goal <= params.goal_clearance)
    seed[gi[1], gi[0]] |= free[gi[1], gi[0]]
    D = np.where(seed, d_goal, np.inf)
    heap = [(D[i, j], i, j) for i, j in zip(*np.nonzero(seed))]
    heapq.heapify(heap)
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > D[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ni, nj = i + di, j + dj
                if (di or dj) and 0 <= ni < G and 0 <= nj < G and free[ni, nj]:
                    nd = d + np.hypot(di * h[1], dj * h[0]) * cost[ni, nj]
                    if nd < D[ni, nj]:
                        D[ni, nj] = nd
                        heapq.heappush(heap, (nd, ni, nj))
    return D


@pytest.fixture(scope="module")
def env_mid():
    return make("eval-1", path_hint=True, safety_filter=True, path_clearance=0.4)


@pytest.mark.parametrize("goal,clearance", [((1.0, 1.0), 0.0), ((7.2, 6.9), 0.0), ((4.0, 4.0), 0.0),
                                            ((1.0, 1.0), 0.4), ((7.2, 6.9), 0.4)])
def test_distance_field_equals_dijkstra(env1, env_mid, scene1, goal, clearance):
    params = env_mid.params if clearance else env1.params
    got = np.asarray(jax.jit(planner.distance_field, static_argnums=2)(scene1, jnp.asarray(goal), params))
    ref = np_field(scene1, goal, params)
    reach = np.isfinite(ref)
    assert reach.sum() > 500  # eval-1's three rooms are joined: most cells are reachable.
    np.testing.assert_allclose(got[reach], ref[reach], rtol=1e-5, atol=1e-4)
    assert np.all(got[~reach] >= 0.5 * FAR)


@pytest.mark.slow  # Default-suite budget (issue 17): a large field; -m slow runs it.
def test_distance_field_open_arena_is_near_euclidean():
    env = make("eval-2", path_hint=True)
    scene = env.reset(jax.random.PRNGKey(0)).pipeline_state.scene
    scene = scene.replace(circle_mask=jnp.zeros_like(scene.circle_mask))  # No discs: walls only.
    goal = np.array([2.0, 3.0])
    D = np.asarray(planner.distance_field(scene, jnp.asarray(goal), env.params))
    G = env.params.path_grid
    c = (np.arange(G) + 0.5) * 8.0 / G
    X, Y = np.meshgrid(c, c, indexing="xy")
    e = np.hypot(X - goal[0], Y - goal[1])
    ok = D < 0.5 * FAR
    assert ok.sum() == (G - 2) ** 2  # Only the ring of cells within 0.25 m of the walls is occupied.
    # An 8-neighbour path is at most 1/cos(22.5 deg) = 1.0824 times the straight line.
    assert np.all(D[ok] >= e[ok] - 1e-4) and np.all(D[ok] <= 1.0824 * e[ok] + 1e-4)


def test_cell_cost_analytic(env_mid):
    p = env_mid.params  # need = 0.25 m, want = 0.6 m of centre clearance.
    clear = jnp.asarray([0.25, 0.425, 0.6, 2.0])
    np.testing.assert_allclose(planner.cell_cost(clear, p), [3.0, 2.0, 1.0, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(planner.cell_cost(clear, make("eval-1", path_hint=True).params), 1.0)
    # Up to PATH_MARGIN the route is the shortest path.
    np.testing.assert_array_equal(planner.cell_cost(clear, make("eval-1", path_clearance=0.05).params), 1.0)


def _descent(field: np.ndarray, start: tuple[int, int], h: float = 0.25) -> list[tuple[int, int]]:
    """Cells (row, col) of the steepest descent from `start` to the field's minimum (NumPy)."""
    path, (i, j) = [start], start
    while True:
        nb = [(field[i + a, j + b] + h * np.hypot(a, b), (i + a, j + b)) for a in (-1, 0, 1) for b in (-1, 0, 1)
              if (a or b) and 0 <= i + a < field.shape[0] and 0 <= j + b < field.shape[1]]
        best, cell = min(nb)
        if field[cell] >= field[i, j]:
            return path
        path.append(cell)
        i, j = cell


def test_route_through_the_middle_of_a_doorway(env1, env_mid, scene1):
    """eval-1's doorway at x = 2.7, y in [3.0, 4.2]: the shortest route from the middle room to (1, 1)
    crosses at the cell next to the doorway's lower post; with path_clearance = 0.4, mid-doorway."""
    goal = jnp.asarray([1.0, 1.0])
    crossing = {}
    for name, env in (("short", env1), ("mid", env_mid)):
        field = np.asarray(planner.distance_field(scene1, goal, env.params))
        path = _descent(field, (int(4.4 / 0.25), int(4.2 / 0.25)))  # From (4.2, 4.4) in the middle room.
        assert field[path[-1]] < field[path[0]] and len(path) > 8
        rows = [i for i, j in path if j == 10]  # The column x in [2.5, 2.75] holds the wall's line.
        crossing[name] = 0.25 * (np.mean(rows) + 0.5)
    assert crossing["short"] == pytest.approx(3.375)  # Centre clearance 0.375 m: 0.175 m beyond the radius.
    assert crossing["mid"] == pytest.approx(3.625)  # 0.575 m from both posts.


def test_free_line_keeps_its_ends_clearance(env1, env_mid, scene1):
    """From (4.0, 4.4) the straight line to (1.0, 3.0) passes the doorway's upper post (2.7, 4.2) at ~0.37 m:
    free for the shortest-path hint (>= 0.25 m), not with path_clearance = 0.4, whose aim is then a cell
    of the route, seen along a line at least as clear as its ends."""
    pos, goal = jnp.asarray([4.0, 4.4]), jnp.asarray([1.0, 3.0])
    line = np.asarray(pos)[None] + np.linspace(0, 1, 200)[:, None] * (np.asarray(goal - pos))[None]
    clear = np_static_clearance(line, scene1.segments, scene1.segment_mask, scene1.circles, scene1.circle_mask)
    assert 0.25 < clear.min() < 0.4
    aim, length = planner.waypoint(planner.distance_field(scene1, goal, env1.params), scene1, pos, goal, env1.params)
    np.testing.assert_allclose(aim, goal)
    field = planner.distance_field(scene1, goal, env_mid.params)
    aim, length = planner.waypoint(field, scene1, pos, goal, env_mid.params)
    aim = np.asarray(aim)
    assert not np.allclose(aim, goal) and aim[0] > 2.7  # A route cell on this side of the wall.
    seg = np.asarray(pos)[None] + np.linspace(0, 1, 200)[:, None] * (aim - np.asarray(pos))[None]
    c = np_static_clearance(seg, scene1.segments, scene1.segment_mask, scene1.circles, scene1.circle_mask)
    ends = np_static_clearance(np.stack([np.asarray(pos), aim]), scene1.segments, scene1.segment_mask,
                               scene1.circles, scene1.circle_mask)
    assert c.min() >= min(ends.min(), 0.6) - 0.02  # Sampled check: a little slack between samples.
    assert float(length) > np.linalg.norm(np.asarray(goal - pos))


def test_waypoint_open_line_is_the_goal(env1, scene1):
    goal, pos = jnp.asarray([1.2, 6.5]), jnp.asarray([1.5, 4.0])  # The left room, nothing in between.
    field = planner.distance_field(scene1, goal, env1.params)
    aim, length = planner.waypoint(field, scene1, pos, goal, env1.params)
    np.testing.assert_allclose(aim, goal)
    np.testing.assert_allclose(length, np.linalg.norm(goal - pos), rtol=1e-6)


def test_waypoint_behind_a_wall_heads_for_the_doorway(env1, scene1):
    """eval-1: a wall at x = 2.7 with a doorway at y in [3.0, 4.2]; goal on the left, robot on the right."""
    goal, pos = jnp.asarray([1.0, 1.0]), jnp.asarray([4.2, 2.6])
    field = planner.distance_field(scene1, goal, env1.params)
    aim, length = planner.waypoint(field, scene1, pos, goal, env1.params)
    aim, length = np.asarray(aim), float(length)
    # Up-left towards the doorway, not straight at the goal (down-left, through the wall).
    assert aim[1] > 2.9 and aim[0] < 4.2
    # The robot sees the waypoint along a free line (independent check with the NumPy clearance).
    line = np.asarray(pos)[None] + np.linspace(0, 1, 50)[:, None] * (aim - np.asarray(pos))[None]
    clear = np_static_clearance(line, scene1.segments, scene1.segment_mask, scene1.circles, scene1.circle_mask)
    assert clear.min() >= env1.params.robot_radius
    # Path length: |robot - waypoint| + the reference field at the waypoint's cell, and at least the
    # polygon round the wall's end inflated by the robot radius (the pass above y = 3.25).
    ref = np_field(scene1, np.asarray(goal), env1.params)
    ij = np.floor(aim / 0.25).astype(int)
    np.testing.assert_allclose(length, np.linalg.norm(aim - np.asarray(pos)) + ref[ij[1], ij[0]], rtol=1e-4)
    corner = np.array([2.7, 3.25])
    assert length > np.linalg.norm(corner - np.asarray(pos)) + np.linalg.norm(np.asarray(goal) - corner)
    assert length > np.linalg.norm(np.asarray(goal) - np.asarray(pos)) + 1.0  # Clearly longer than straight.


def test_waypoint_descends_the_field(env1, scene1):
    """From random free positions, the path length left never exceeds the cell's field value + a cell."""
    goal = jnp.asarray([7.0, 7.0])
    field = planner.distance_field(scene1, goal, env1.params)
    pts = np.random.default_rng(0).uniform(0.4, 7.6, (400, 2)).astype(np.float32)
    clear = np_static_clearance(pts, scene1.segments, scene1.segment_mask, scene1.circles, scene1.circle_mask)
    pts = pts[clear > 0.3]
    aim, length = jax.vmap(lambda p: planner.waypoint(field, scene1, p, goal, env1.params))(jnp.asarray(pts))
    ij = np.floor(pts / 0.25).astype(int)
    cell = np.asarray(field)[ij[:, 1], ij[:, 0]]
    fin = cell < 0.5 * FAR
    assert fin.mean() > 0.9
    assert np.all(np.asarray(length)[fin] <= cell[fin] + 0.36)  # |p - cell centre| <= half a diagonal.
    assert np.all(np.asarray(length) >= np.linalg.norm(np.asarray(goal) - pts, axis=-1) - 1e-4)


def test_env_observation_and_reward_with_path_hint(env1):
    lay = env1.layout
    assert env1.observation_size == make("eval-1").observation_size + 3
    assert lay.guide.stop == lay.goal_block.start and lay.guide.stop - lay.guide.start == 3
    st = jax.jit(env1.reset)(jax.random.PRNGKey(1))
    es = st.pipeline_state
    aim, length = planner.waypoint(es.path_field, es.scene, es.pose[:2], es.goal, env1.params)
    np.testing.assert_allclose(es.d0, length, rtol=1e-6)  # d0: the path length at the start.
    np.testing.assert_allclose(st.info["d0"], np.linalg.norm(es.goal - es.pose[:2]), rtol=1e-6)  # Straight.
    e = reward.goal_bearing(es.pose, aim)
    np.testing.assert_allclose(st.obs[lay.guide], [np.cos(e), np.sin(e), length / 10.0], rtol=1e-5, atol=1e-6)
    # The step's reward is D4 taken along the hint: bearing / speed towards the aim, progress in path length.
    a = jnp.asarray([0.5, 0.2, 0.1])
    nst = jax.jit(env1.step)(st, a)
    ns = nst.pipeline_state
    aim2, len2 = planner.waypoint(es.path_field, es.scene, ns.pose[:2], es.goal, env1.params)
    r = reward.shaping_reward(ns.pose, ns.twist, jnp.min(ns.lidar), aim2, es.d0, es.coefs, env1.params.robot_radius,
                              env1.params.v_max, len2)
    if not nst.done:
        np.testing.assert_allclose(nst.reward, r, rtol=1e-5)


@pytest.mark.slow  # Default-suite budget (issue 17): its own path-hint env, two programs; -m slow runs it.
def test_step_batch_with_path_hint_equals_vmapped_step(env1):
    n = 64
    env = make("eval-1", path_hint=True, safety_filter=True, max_episode_steps=4)
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(2), n))
    step, batch = jax.jit(jax.vmap(env.step)), jax.jit(lambda s, a: env.step_batch(s, a, chunk=8))
    rng, ends = np.random.default_rng(0), 0
    for _ in range(10):
        a = jnp.asarray(rng.uniform(-1, 1, (n, 3)), jnp.float32)
        ref, got = step(st, a), batch(st, a)
        for x, y in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-6)
        ends += int(ref.done.sum())
        st = ref
    assert ends >= n  # Every copy ended at least two episodes (4-step episodes): new fields were computed.
    assert np.all(np.isfinite(np.asarray(st.obs)))


@pytest.mark.slow  # Default-suite budget (issue 17): eager env calls; -m slow runs it.
def test_with_goal_restarts_the_episode(env1):
    st = env1.reset(jax.random.PRNGKey(3))
    goal = jnp.asarray([7.0, 1.0])
    new = env1.with_goal(st, goal)
    es = new.pipeline_state
    np.testing.assert_allclose(es.goal, goal)
    ref = planner.distance_field(es.scene, goal, env1.params)
    np.testing.assert_allclose(es.path_field, ref)
    np.testing.assert_allclose(new.obs, env1._observe(es))


def test_path_hint_rules_out_her():
    with pytest.raises(ValueError, match="her.strategy"):
        parse_overrides(["algo=otd3", "env.path_hint=true"])  # The preset relabels with HER final.
    cfg = parse_overrides(["algo=otd3", "env.path_hint=true", "her.strategy=none"])
    assert cfg.env.path_hint
    env = make("eval-1", path_hint=True)
    with pytest.raises(ValueError, match="path_hint"):
        env.relabel(jnp.zeros(env.observation_size), jnp.zeros(2))


@pytest.mark.parametrize("kw", [dict(path_grid=2), dict(path_lookahead=0), dict(path_clearance=-0.1),
                                dict(path_clearance=2.5)])
def test_bad_path_options(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        make("eval-1", path_hint=True, **kw)


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_hint_following_policy_reaches_the_goals_of_eval_1(env_mid):
    """A policy that only drives at the hint's bearing (full speed, no rotation; no pedestrians) reaches
    eval-1's goals with path_clearance = 0.4: the route and its free lines keep the robot clear of the
    geometry the safety filter guards. (Measured, 16 x 100 targets under the evasive filter:
    `python -m experiments.evaluate run_dir=pretrained/<otd3-path-mid|otd3-path>
    scenario=experiments/scenarios/eval-1-empty.yaml policy=hint` gives 99.9 % with the 0.4 m route,
    66.2 % with the shortest one: the rest time out where the filter refuses a step that grazes a post.)"""
    from otd3_jax.evaluate import hint_follower, make_protocol, summarize

    follow = hint_follower(env_mid)
    scenario = env_mid.scenario.replace(num_peds=jnp.zeros_like(env_mid.scenario.num_peds))
    a = make_protocol(env_mid, follow, targets=12, copies=4)(None, jax.random.PRNGKey(0), scenario)
    s = summarize(jax.device_get(a), env_mid.params.dt)
    assert s["success_rate"][0] >= 0.95, s
    assert s["static_collision_rate"][0] == 0.0
    with pytest.raises(ValueError, match="path_hint"):
        hint_follower(make("eval-1"))


def test_grid_too_coarse_for_its_arena_is_refused():
    """Two free cell centres (clearance >= need = robot_radius + PATH_MARGIN = 0.25 m) one wavefront
    step apart can have a wall between them once the step reaches 2 need = 0.5 m: a 16 m arena at
    path_grid=32 (0.5 m cells) crosses a closed wall, and 12 m (0.375 m cells, 0.53 m diagonal steps)
    crosses a closed 45-degree one. `planner.check_grid` refuses any grid whose diagonal step is
    >= 2 need, naming the sizes and the smallest grid that works, at which neither wall is crossed."""
    import dataclasses

    from otd3_jax.env.scene import arena_walls, make_scene
    from otd3_jax.env.types import EnvParams

    params = EnvParams(path_hint=True, path_grid=32)
    field = jax.jit(planner.distance_field, static_argnums=2)
    cases = [(16.0, (8.0, 0.0, 8.0, 16.0), lambda x, y: x > 8.0),  # A wall across the middle.
             (12.0, (0.0, 12.0, 12.0, 0.0), lambda x, y: x + y > 12.0)]  # The anti-diagonal.
    for size, wall, beyond in cases:
        scene = make_scene(segments=arena_walls(size, size) + [wall], bounds=(0.0, 0.0, size, size), max_segments=8)
        goal = jnp.asarray([2.0, 2.0])  # On the near side of the wall.
        c = (np.arange(32) + 0.5) * size / 32
        X, Y = np.meshgrid(c, c, indexing="xy")
        D = np.asarray(field(scene, goal, params))
        assert (D[beyond(X, Y)] < 0.5 * FAR).any(), size  # The field leaks through the closed wall.
        with pytest.raises(ValueError, match=rf"path_grid=32.*{size:g} x {size:g} m.*path_grid >= \d+") as e:
            planner.check_grid((size, size), params)
        g_min = int(str(e.value).split("path_grid >= ")[1].split()[0].rstrip(",;.)"))
        assert g_min == math.floor(math.hypot(size, size) / 0.5) + 1
        ok = dataclasses.replace(params, path_grid=g_min)
        planner.check_grid((size, size), ok)
        with pytest.raises(ValueError):
            planner.check_grid((size, size), dataclasses.replace(params, path_grid=g_min - 1))
        c = (np.arange(g_min) + 0.5) * size / g_min
        X, Y = np.meshgrid(c, c, indexing="xy")
        D = np.asarray(field(scene, goal, ok))
        assert (D[beyond(X, Y)] >= 0.5 * FAR).all() and (D[~beyond(X, Y)] < 0.5 * FAR).any(), size
    planner.check_grid((8.0, 8.0), params)  # Every preset: 8 m at 32 cells.
    planner.check_grid((100.0, 100.0), dataclasses.replace(params, path_hint=False))  # No hint, no grid.
