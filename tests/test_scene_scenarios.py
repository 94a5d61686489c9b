"""Scenes as data (D10), scenario presets (docs/method.md §3), YAML scenarios, sampling, and eager input validation."""

from __future__ import annotations

import dataclasses
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import CompileCounter, box_rects, inside_any_rect, np_static_clearance
from otd3_jax.env import PRESETS, make, make_scene, pedestrians, sample_pose, scenarios
from otd3_jax.env.scene import (arena_walls, box_segments, inside_bounds, ped_clearance, pick_best,
                                static_clearance)
from otd3_jax.env.types import EnvParams, Pedestrians

N = 256  # Copies for the sampling tests (one compile each, shared through module fixtures).


# ------------------------------------------------------------------ scene geometry
def test_static_clearance_analytic_and_masked():
    sc = make_scene(circles=[(2.0, 2.0, 0.5), (9.0, 9.0, 5.0)], segments=arena_walls(4.0, 4.0), max_circles=3,
                    max_segments=6)
    sc = sc.replace(circle_mask=sc.circle_mask.at[1].set(False))  # A huge disc, masked out: must be ignored.
    pts = jnp.array([[1.0, 1.0], [2.0, 3.0], [2.0, 2.2], [0.1, 2.0], [3.5, 3.9]])
    d = np.asarray(static_clearance(sc, pts))
    np.testing.assert_allclose(d, [np.hypot(1, 1) - 0.5, 0.5, -0.3, 0.1, 0.1], atol=1e-5)
    ref = np_static_clearance(pts, sc.segments, sc.segment_mask, sc.circles, sc.circle_mask)
    np.testing.assert_allclose(d, ref, atol=1e-5)
    assert sc.segments.shape == (6, 4) and int(sc.segment_mask.sum()) == 4
    assert sc.circles.shape == (3, 3) and int(sc.circle_mask.sum()) == 1


def test_static_clearance_arena_walls_fast_path():
    """Scene.arena_walls: the four gaps to the bounds equal the point-segment distances inside the arena."""
    walls = arena_walls(8.0, 6.0) + [(2.0, 1.0, 2.0, 5.0)]
    sc = make_scene(circles=[(6.0, 1.5, 0.4)], segments=walls, boxes=[(4.0, 4.0, 1.0, 0.5)],
                    bounds=(0.0, 0.0, 8.0, 6.0))
    pts = jnp.asarray(np.random.default_rng(0).uniform([0.0, 0.0], [8.0, 6.0], (500, 2)), jnp.float32)
    for masked in (None, 2):
        s = sc if masked is None else sc.replace(segment_mask=sc.segment_mask.at[masked].set(False))
        np.testing.assert_allclose(np.asarray(static_clearance(s.replace(arena_walls=True), pts)),
                                   np.asarray(static_clearance(s, pts)), atol=1e-5)
    assert float(static_clearance(sc.replace(arena_walls=True), jnp.array([8.5, 3.0]))) < 0.0  # Outside.


def test_single_point_query_equals_the_unrolled_one_bit_for_bit():
    """A one-point query takes the objects along a vector (scene._min_over_objects): the same distances as the
    many-point (unrolled) form, bit for bit, masked objects included; under vmap (per-copy scenes, as procgen
    has them) and under grad (the social force differentiates it)."""
    from otd3_jax.env.scene import _static_clearance_xy

    walls = arena_walls(8.0, 6.0) + [(2.0, 1.0, 2.0, 5.0), (5.0, 5.0, 7.0, 4.0)]
    sc = make_scene(circles=[(6.0, 1.5, 0.4), (1.0, 1.0, 0.3)], segments=walls, boxes=[(4.0, 4.0, 1.0, 0.5)],
                    bounds=(0.0, 0.0, 8.0, 6.0), max_circles=3)
    sc = sc.replace(segment_mask=sc.segment_mask.at[5].set(False), circle_mask=sc.circle_mask.at[1].set(False))
    pts = jnp.asarray(np.random.default_rng(1).uniform([-0.5, -0.5], [8.5, 6.5], (300, 2)), jnp.float32)
    for s in (sc, sc.replace(arena_walls=True)):
        many = np.asarray(_static_clearance_xy(s, pts[:, 0], pts[:, 1]))
        one = np.asarray(jax.vmap(lambda p: _static_clearance_xy(s, p[0], p[1]))(pts))
        np.testing.assert_array_equal(one, many)
        batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(pts),) + x.shape), s)  # A scene per copy.
        one_each = jax.vmap(lambda c, p: _static_clearance_xy(c, p[0], p[1]))(batched, pts)
        np.testing.assert_array_equal(np.asarray(one_each), many)
    ref = np_static_clearance(pts, sc.segments, sc.segment_mask, sc.circles, sc.circle_mask, sc.boxes, sc.box_mask)
    np.testing.assert_allclose(np.asarray(_static_clearance_xy(sc, pts[:, 0], pts[:, 1])), ref, atol=1e-5)
    # Gradient at a point nearest the disc at (6, 1.5): the unit vector away from its centre.
    g = jax.grad(lambda p: _static_clearance_xy(sc, p[0], p[1]))(jnp.array([6.0, 2.3]))
    np.testing.assert_allclose(np.asarray(g), [0.0, 1.0], atol=1e-6)


def test_ped_clearance_and_bounds():
    peds = Pedestrians(pos=jnp.array([[1.0, 1.0], [3.0, 1.0], [0.0, 0.0]]), vel=jnp.zeros((3, 2)),
                       waypoint=jnp.zeros((3, 2)), pref_speed=jnp.zeros(3), timer=jnp.zeros(3),
                       mask=jnp.array([True, True, False]))
    d = ped_clearance(peds, jnp.array([[2.0, 1.0], [0.1, 0.0]]), 0.25)
    np.testing.assert_allclose(d, [0.75, np.hypot(0.9, 1.0) - 0.25], atol=1e-5)
    sc = make_scene(segments=arena_walls(4.0, 2.0), bounds=(0.0, 0.0, 4.0, 2.0))
    inside = inside_bounds(sc, jnp.array([[0.1, 1.0], [0.3, 1.0], [3.8, 1.0], [2.0, 1.85]]), 0.2)
    np.testing.assert_array_equal(inside, [False, True, True, False])


def test_make_scene_boxes_padding_and_bounds():
    sc = make_scene(circles=[(1.0, 1.0, 0.2)], boxes=[(2.0, 3.0, 1.0, 0.5)], max_circles=4, max_segments=8)
    np.testing.assert_allclose(sc.segments[:4], np.array(box_segments(2.0, 3.0, 1.0, 0.5)))
    np.testing.assert_array_equal(sc.segment_mask, [True] * 4 + [False] * 4)
    np.testing.assert_array_equal(sc.circle_mask, [True, False, False, False])
    np.testing.assert_allclose(sc.bounds, [0.8, 0.8, 2.5, 3.25])  # Bounding box of all geometry.


@pytest.mark.parametrize("kwargs,match", [
    (dict(circles=[(1.0, 1.0, -0.5)]), r"radius -0\.5"),
    (dict(circles=[(1.0, 1.0, 0.0)]), r"radius 0\.0"),
    (dict(circles=[(1.0, 1.0)]), r"circle 0"),
    (dict(segments=[(0.0, 0.0, 1.0)]), r"segment 0"),
    (dict(boxes=[(1.0, 1.0, -1.0, 1.0)]), r"box 0"),
    (dict(circles=[(1.0, 1.0, 0.1)] * 3, max_circles=2), r"3 circles do not fit max_circles=2"),
    (dict(segments=[(0.0, 0.0, 1.0, 1.0)], bounds=(0.0, 0.0, -1.0, 1.0)), r"bounds="),
    (dict(circles=[(np.nan, 1.0, 0.1)]), r"finite"),
])
def test_make_scene_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_scene(**kwargs)


def test_pick_best_first_maximum_wins():
    score = jnp.array([[0.0, 2.0, 2.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    vals = jnp.arange(8.0).reshape(2, 4)
    (out,) = pick_best(score, vals)
    np.testing.assert_array_equal(out, [1.0, 4.0])


# ------------------------------------------------------------------ presets
def test_presets_match_spec_table():
    assert set(PRESETS) == {"train-static", "train-dynamic2", "train-crowded", "train-rooms", "eval-1", "eval-2",
                            "eval-3"}
    table = {  # name: (discs, boxes, interior segments, pedestrians, randomised)
        "train-static": (None, None, 0, 0, True),
        "train-dynamic2": (0, 0, 0, 2, True),
        "train-crowded": (4, 2, 0, 6, True),
        "train-rooms": (2, 0, 4, 3, True),
        "eval-1": (4, 0, None, 2, False),
        "eval-2": (2, 0, 0, 4, False),
        "eval-3": (4, 2, 0, 6, False),
    }
    for name, (nd, nb, ns, npd, rnd) in table.items():
        s = PRESETS[name]
        assert s.arena == (8.0, 8.0)
        if nd is not None:
            assert len(s.discs) == nd, name
        if nb is not None:
            assert len(s.boxes) == nb, name
        if ns is not None:
            assert len(s.segments) == ns, name
        assert s.num_peds == npd and s.randomize == rnd, name
    assert len(PRESETS["train-static"].discs) + len(PRESETS["train-static"].boxes) == 6
    assert len(PRESETS["eval-1"].segments) >= 2
    assert PRESETS["eval-3"].discs == PRESETS["train-crowded"].discs
    assert PRESETS["eval-3"].boxes == PRESETS["train-crowded"].boxes


def test_all_presets_share_one_program_shape():
    """D10: switching scenario changes data, not the compiled program."""
    envs = {name: make(name) for name in PRESETS}
    params = {env.params for env in envs.values()}
    assert len(params) == 1
    shapes = {name: jax.tree.map(lambda x: (x.shape, x.dtype), env.scenario) for name, env in envs.items()}
    assert all(s == shapes["train-crowded"] for s in shapes.values())


@pytest.fixture(scope="module")
def crowded():
    return make("train-crowded")


@pytest.fixture(scope="module")
def sample_scenes():
    return jax.jit(jax.vmap(lambda k, d: scenarios.sample_scene(k, d), in_axes=(0, None)))


def test_sample_scene_randomised_copies_differ(crowded, sample_scenes):
    keys = jax.random.split(jax.random.PRNGKey(0), N)
    scenes = jax.device_get(sample_scenes(keys, crowded.scenario))
    assert scenes.circles.shape == (N, crowded.params.max_circles, 3)
    centres = scenes.circles[:, :4, :2].reshape(N, -1)
    assert len(np.unique(centres.round(5), axis=0)) == N  # Every copy has its own layout.
    # Radii and box sizes are the preset's; only centres move.
    np.testing.assert_allclose(scenes.circles[:, :4, 2], np.broadcast_to(np.array(crowded.spec.discs)[:, 2], (N, 4)))
    n_boxes = crowded.params.max_boxes
    for i in range(0, N, 17):
        rects = box_rects(scenes.segments[i], scenes.segment_mask[i], n_boxes)
        sizes = sorted((round(x1 - x0, 4), round(y1 - y0, 4)) for x0, y0, x1, y1 in rects)
        assert sizes == sorted((round(b[2], 4), round(b[3], 4)) for b in crowded.spec.boxes)
        # Centres keep a robot-sized gap to the arena walls.
        for x0, y0, x1, y1 in rects:
            assert x0 >= 0.5 - 1e-5 and y0 >= 0.5 - 1e-5 and x1 <= 7.5 + 1e-5 and y1 <= 7.5 + 1e-5
    c = scenes.circles[:, :4]
    assert np.all(c[..., 0] - c[..., 2] >= 0.5 - 1e-5) and np.all(c[..., 0] + c[..., 2] <= 7.5 + 1e-5)
    # The arena walls are always there.
    np.testing.assert_allclose(scenes.segments[:, :4], np.broadcast_to(np.array(arena_walls(8.0, 8.0)), (N, 4, 4)))


def test_randomised_rooms_are_symmetries_of_the_layout(crowded, sample_scenes):
    """train-rooms: interior walls appear under the 8 symmetries of the square arena, never elsewhere,
    and never as eval-1's layout; the arena walls stay."""
    spec = PRESETS["train-rooms"]
    data = scenarios.to_data(spec, crowded.params)
    scenes = jax.device_get(sample_scenes(jax.random.split(jax.random.PRNGKey(4), N), data))
    inner = np.asarray(spec.segments, np.float64).reshape(-1, 2, 2)

    def canon(xy):  # Order-free form of a set of segments.
        return tuple(sorted(tuple(sorted(map(tuple, np.round(np.asarray(s, np.float64), 4).tolist()))) for s in xy))

    variants = set()
    for swap in (False, True):
        for fx in (False, True):
            for fy in (False, True):
                v = (inner[..., ::-1] if swap else inner).copy()
                v[..., 0] = 8.0 - v[..., 0] if fx else v[..., 0]
                v[..., 1] = 8.0 - v[..., 1] if fy else v[..., 1]
                variants.add(canon(v))
    assert len(variants) == 8
    n_walls = 4 + len(spec.segments)
    seen = set()
    for i in range(N):
        np.testing.assert_allclose(scenes.segments[i, :4], np.array(arena_walls(8.0, 8.0)), atol=1e-6)
        got = canon(scenes.segments[i, 4:n_walls].reshape(-1, 2, 2))
        assert got in variants
        seen.add(got)
    assert len(seen) == 8  # 256 copies see every variant.
    eval1 = canon(np.asarray(PRESETS["eval-1"].segments).reshape(-1, 2, 2))
    assert eval1 not in variants


def test_sample_scene_fixed_layout_is_the_preset(crowded, sample_scenes):
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    fixed = dataclasses.replace(crowded.spec, randomize=False)
    data = scenarios.to_data(fixed, crowded.params)  # Same shapes: the same compiled function serves.
    before = sample_scenes._cache_size()
    scenes = jax.device_get(sample_scenes(jnp.concatenate([keys] * 64), data))
    assert sample_scenes._cache_size() == before
    ref = fixed.scene()
    for i in (0, 3, 255):
        segs = scenes.segments[i][scenes.segment_mask[i]]
        np.testing.assert_allclose(np.sort(segs, axis=0), np.sort(np.asarray(ref.segments), axis=0), atol=1e-6)
        np.testing.assert_allclose(scenes.circles[i][scenes.circle_mask[i]], ref.circles, atol=1e-6)


# Regression: static clearance once measured only the distance to box *edges*, so a point deep inside a
# big enough box counted as free (pedestrians were spawned inside the 0.8 m boxes of train-crowded).
def test_no_sampling_inside_boxes():
    spec = scenarios.ScenarioSpec("big-box", boxes=((4.0, 4.0, 3.0, 3.0),))
    p = EnvParams(max_segments=8, max_circles=1, max_boxes=1, max_peds=1)
    scene = spec.scene()
    no_peds = Pedestrians(pos=jnp.zeros((1, 2)), vel=jnp.zeros((1, 2)), waypoint=jnp.zeros((1, 2)),
                          pref_speed=jnp.zeros(1), timer=jnp.zeros(1), mask=jnp.zeros(1, bool))
    keys = jax.random.split(jax.random.PRNGKey(3), 512)
    pts, poses = jax.jit(jax.vmap(lambda k: (pedestrians.sample_free_points(k, scene, 4, p.ped_radius + 0.05, 8)[0],
                                             sample_pose(k, scene, no_peds, p))))(keys)
    rects = [(2.5, 2.5, 5.5, 5.5)]
    assert not inside_any_rect(np.asarray(pts).reshape(-1, 2), rects).any()
    assert not inside_any_rect(np.asarray(poses)[:, :2], rects).any()
    # Points inside a box have negative clearance (minus the depth), like points inside a disc.
    d = np.asarray(static_clearance(scene, jnp.array([[4.0, 4.0], [3.0, 4.0], [2.0, 4.0]])))
    np.testing.assert_allclose(d, [-1.5, -0.5, 0.5], atol=1e-5)


# ------------------------------------------------------------------ YAML scenarios and bad input
def write(tmp_path, text, name="scen.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return str(path)


def test_shipped_eval_1_empty_yaml_is_eval_1_without_pedestrians():
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "scenarios",
                        "eval-1-empty.yaml")
    got, ref = scenarios.load_yaml(path), PRESETS["eval-1"]
    assert got.num_peds == 0 and ref.num_peds == 2
    assert (got.arena, got.segments, got.discs, got.boxes, got.randomize) == (
        ref.arena, ref.segments, ref.discs, ref.boxes, ref.randomize)


def test_yaml_scenario_loads_and_builds(tmp_path):
    path = write(tmp_path, """
        name: my-room
        arena: [6, 5]
        segments: [[3.0, 0.0, 3.0, 2.0]]
        discs: [[1.5, 3.5, 0.3]]
        boxes: [[4.5, 3.5, 0.6, 0.4]]
        randomize: false
        pedestrians:
          count: 3
          model: social_force
          speed: [0.3, 0.5]
          waypoint_time: [2.0, 6.0]
          heading_noise: 0.1
    """)
    spec = scenarios.get_spec(path)
    assert spec.name == "my-room" and spec.arena == (6.0, 5.0)
    assert spec.segments == ((3.0, 0.0, 3.0, 2.0),) and spec.discs == ((1.5, 3.5, 0.3),)
    assert spec.boxes == ((4.5, 3.5, 0.6, 0.4),)
    assert spec.num_peds == 3 and spec.ped_model == "social_force" and spec.ped_speed == (0.3, 0.5)
    env = make(path)
    assert env.params.ped_model == "social_force"
    np.testing.assert_allclose(env.scenario.bounds, [0.0, 0.0, 6.0, 5.0])
    assert int(env.scenario.wall_mask.sum()) == 5 and int(env.scenario.num_peds) == 3


def test_overrides_reach_params_scenario_and_coefs():
    env = make("eval-2", num_peds=2, num_beams=72, obs_bins=8, reward_goal_bonus=100.0, ped_speed=[0.1, 0.2])
    assert env.params.num_beams == 72 and env.observation_size == 11 + 8 + 5
    assert int(env.scenario.num_peds) == 2 and env.spec.ped_speed == (0.1, 0.2)
    assert float(env.coefs.goal_bonus) == 100.0
    assert make("train-crowded", action_mode="unicycle").action_size == 2


@pytest.mark.parametrize("call,match", [
    (lambda: make("no-such-scenario"), r"unknown scenario 'no-such-scenario'"),
    (lambda: make("missing.yaml"), r"missing\.yaml"),
    (lambda: make("train-crowded", num_beams=0), r"num_beams=0"),
    (lambda: make("train-crowded", wheel_radius=-0.05), r"wheel_radius=-0\.05"),
    (lambda: make("train-crowded", bogus_option=1), r"bogus_option"),
    (lambda: make("train-crowded", reward_bogus=1.0), r"reward_bogus"),
    (lambda: make("train-crowded", num_beams=360, obs_bins=7), r"obs_bins=7"),
    (lambda: make("train-crowded", max_peds=1), r"max_peds=1"),
    (lambda: make("train-crowded", action_mode="tank"), r"'tank'"),
    (lambda: make("train-crowded", ped_model="flocking"), r"'flocking'"),
    (lambda: make("train-crowded", safety_fallback="dodge"), r"safety_fallback='dodge'.*\('stop', 'evade'\)"),
    (lambda: make("train-crowded", num_peds=-1), r"-1"),
    (lambda: make("train-crowded", arena=(8.0, -1.0)), r"arena=\(8\.0, -1\.0\)"),
    (lambda: scenarios.ScenarioSpec("neg", discs=((1.0, 1.0, -0.3),)), r"radius -0\.3"),
])
def test_bad_input_raises_before_compiling(call, match):
    with CompileCounter() as compiles, pytest.raises(ValueError, match=match):
        call()
    assert compiles.count == 0


@pytest.mark.parametrize("text,match", [
    ("arena: [8, 8\nsegments: [[1, 2]]\n", r"not valid YAML"),
    ("arena: [8, 8]\nwalls: []\n", r"unknown keys \['walls'\]"),
    ("arena: [8]\n", r"'arena' must be \[width, height\], got \[8\]"),
    ("arena: 8\n", r"'arena' must be \[width, height\], got 8"),
    ("discs: [[1, 1, 0.2]]\n", r"'arena' must be \[width, height\], got None"),
    ("arena: [8, 8]\ndiscs: [[1, 1, -0.2]]\n", r"radius -0\.2"),
    ("arena: [8, 8]\ndiscs: [[1, 1]]\n", r"disc 0"),
    ("arena: [8, 8]\ndiscs: 3\n", r"'discs' must be a list"),
    ("arena: [8, 8]\npedestrians: {count: 2, colour: red}\n", r"'pedestrians' must be a mapping"),
    ("arena: [8, 8]\npedestrians: {count: 2.5}\n", r"count=2\.5"),
    ("arena: [8, 8]\npedestrians: {count: 2, model: teleport}\n", r"'teleport'"),
    ("- 1\n- 2\n", r"mapping at top level"),
])
def test_malformed_yaml_raises_before_compiling(tmp_path, text, match):
    path = write(tmp_path, text)
    with CompileCounter() as compiles, pytest.raises(ValueError, match=match):
        make(path)
    assert compiles.count == 0


def test_too_many_pedestrians_for_the_arena(tmp_path):
    path = write(tmp_path, "arena: [2, 2]\npedestrians: {count: 500}\n")
    with pytest.raises(ValueError, match=r"500 pedestrians do not fit"):
        make(path)
    with pytest.raises(ValueError, match=r"60 pedestrians do not fit"):
        make("train-dynamic2", num_peds=60)


def test_goals_that_cannot_be_placed(tmp_path):
    path = write(tmp_path, "arena: [1, 1]\n")
    with pytest.raises(ValueError, match=r"goals cannot be placed 1\.0-5\.0 m apart"):
        make(path, goal_min_dist=1.0)
    path = write(tmp_path, "arena: [0.6, 0.6]\n", "tiny.yaml")
    with pytest.raises(ValueError, match=r"no free space for goals with clearance 0\.4"):
        make(path)
    # The same arena works once the goals are allowed close enough.
    assert make(write(tmp_path, "arena: [3, 3]\n", "ok.yaml")).spec.arena == (3.0, 3.0)
