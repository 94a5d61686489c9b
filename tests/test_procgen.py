"""Procedural layouts (otd3_jax.env.procgen), the layout lists, and the dev / test split (docs/method.md D11)."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np

import pytest

from otd3_jax import env as E
from otd3_jax.env import pedestrians, procgen, scenarios
from otd3_jax.env.scene import point_segment_distance
from otd3_jax.env.types import PED_MODELS
from otd3_jax.splits import SPLITS, TEST_SEEDS, check_not_test


@pytest.fixture(scope="module")
def training_draws():
    """64 layouts as training draws them (odd seeds), as NumPy arrays."""
    seeds = jax.vmap(procgen.training_seed)(jnp.arange(64, dtype=jnp.uint32) * jnp.uint32(2654435761))
    g = jax.jit(jax.vmap(procgen.generate, in_axes=(0, None)))(seeds, jnp.asarray([0.0, 0.0, 8.0, 8.0]))
    return [jax.tree.map(lambda x, i=i: np.asarray(x[i]), g) for i in range(64)]


def test_training_draws_are_solvable_and_varied(training_draws):
    """Every training draw passes the planner check; the draws differ in rooms, objects and crowds."""
    for g in training_draws:
        assert procgen.solvable(procgen.layout_scene(g))
    walls = [int(g["interior_mask"].sum()) for g in training_draws]
    peds = [int(g["num_peds"]) for g in training_draws]
    assert len(set(walls)) >= 3 and min(peds) == 0 and max(peds) >= 9
    assert 0 < sum(int(g["ped_model"]) for g in training_draws) < 64  # Both models drawn.
    assert all(procgen.MAX_PEDS >= p >= 0 for p in peds)


def test_layout_rules(training_draws):
    """Doorways 0.9-1.5 m; every disc and box PASSAGE clear of the walls and of each other."""
    for g in training_draws:
        segs = g["interior"][g["interior_mask"]]
        walls = np.concatenate([np.array([[0, 0, 8, 0], [8, 0, 8, 8], [8, 8, 0, 8], [0, 8, 0, 0]], np.float32), segs])
        # Door gaps: consecutive collinear segments of one wall (rows 0-5 come in pairs).
        for k in range(3):
            if g["interior_mask"][2 * k]:
                a, b = g["interior"][2 * k], g["interior"][2 * k + 1]
                gap = np.hypot(b[0] - a[2], b[1] - a[3])
                assert procgen.DOOR_WIDTH[0] - 1e-4 <= gap <= procgen.DOOR_WIDTH[1] + 1e-4
        objs = [(d[0], d[1], d[2]) for d, m in zip(g["discs"], g["disc_mask"]) if m]
        objs += [(b[0], b[1], 0.5 * np.hypot(b[2], b[3])) for b, m in zip(g["boxes"], g["box_mask"]) if m]
        for i, (x, y, r) in enumerate(objs):
            clear = min(float(point_segment_distance(jnp.float32(x), jnp.float32(y), jnp.asarray(w))) for w in walls)
            assert clear >= r + procgen.PASSAGE - 1e-4
            for x2, y2, r2 in objs[:i]:
                assert np.hypot(x - x2, y - y2) - r - r2 >= procgen.PASSAGE - 1e-4


def test_blocked_layout_is_not_solvable():
    """The check can fail: a wall closing the arena in two is caught."""
    spec = scenarios.ScenarioSpec("closed", segments=((4.0, 0.0, 4.0, 8.0),))
    assert not procgen.solvable(spec.scene())
    assert procgen.solvable(scenarios.ScenarioSpec("door", segments=((4.0, 0.0, 4.0, 3.5), (4.0, 4.5, 4.0, 8.0))).scene())


def test_procgen_fast_widens_only_the_pedestrians(training_draws):
    """`procgen-fast` draws the same geometry and pedestrian counts from a seed, with preferred speeds
    up to 1.0 m/s (above procgen's 0.7 in some layouts) and about half the layouts by social force;
    `procgen` and its listed layouts draw as before."""
    seeds = jax.vmap(procgen.training_seed)(jnp.arange(400, dtype=jnp.uint32) * jnp.uint32(2654435761))
    bounds = jnp.asarray([0.0, 0.0, 8.0, 8.0])
    gen = jax.jit(jax.vmap(procgen.generate, in_axes=(0, None, None)))
    fast, slow = jax.device_get(gen(seeds, bounds, True)), jax.device_get(gen(seeds, bounds, False))
    plain = jax.device_get(jax.jit(jax.vmap(procgen.generate, in_axes=(0, None)))(seeds, bounds))
    for k in plain:  # The data flag at False is the generator as it was, bit for bit.
        np.testing.assert_array_equal(slow[k], plain[k])
    for k in ("interior", "interior_mask", "discs", "disc_mask", "boxes", "box_mask", "num_peds"):
        np.testing.assert_array_equal(fast[k], plain[k])
    top = fast["ped_speed"][:, 1]
    assert top.max() <= 1.0 + 1e-6 and top.max() > 0.95 and np.mean(top > 0.7) > 0.3
    assert plain["ped_speed"][:, 1].max() <= 0.7 + 1e-6 and fast["ped_speed"][:, 0].min() >= 0.2 - 1e-6
    social = lambda g: np.mean(g["ped_model"] == PED_MODELS.index("social_force"))  # noqa: E731
    assert 0.42 < social(fast) < 0.58 and 0.18 < social(plain) < 0.32
    spec = scenarios.get_spec("procgen-fast")
    assert spec.procedural and spec.fast_peds and not scenarios.get_spec("procgen").fast_peds
    assert all(not s.fast_peds for s in scenarios.get_specs("procgen-dev"))


def test_lists_fixed_disjoint_and_solvable():
    """procgen-dev (32) and procgen-test (64): fixed, solvable (checked when built), from disjoint even seeds."""
    dev, test = scenarios.get_specs("procgen-dev"), scenarios.get_specs("procgen-test")
    assert len(dev) == 32 and len(test) == 64
    f_dev, n_dev = procgen.LIST_SEEDS["procgen-dev"]
    f_test, n_test = procgen.LIST_SEEDS["procgen-test"]
    seeds_dev = {procgen.list_seed(f_dev + i) for i in range(n_dev)}
    seeds_test = {procgen.list_seed(f_test + i) for i in range(n_test)}
    assert not seeds_dev & seeds_test and all(s % 2 == 0 for s in seeds_dev | seeds_test)
    assert int(procgen.training_seed(jnp.uint32(1234))) % 2 == 1  # Training seeds are odd.
    assert procgen.layout_spec("a", procgen.list_seed(f_test)) == procgen.layout_spec("a", procgen.list_seed(f_test))
    geo = {(s.segments, s.discs, s.boxes) for s in dev + test}
    assert len(geo) == 96  # No layout repeats, within or across the lists.


def test_no_training_path_selects_the_test_split():
    """Training, its monitor, the curriculum and experiments.evaluate refuse procgen-test and the test seeds."""
    from experiments import evaluate as ev
    from otd3_jax.learner.config import parse_overrides

    for o in (["scenario=procgen-test"], ["eval_scenario=procgen-test"], ["scenario=train-crowded+procgen-test"],
              ["curriculum.first=procgen-test"]):
        with pytest.raises(ValueError, match="held out"):
            parse_overrides(o)
    parse_overrides(["scenario=procgen", "eval_scenario=procgen-dev"])
    with pytest.raises(ValueError, match="held out"):
        ev.parse(["run_dir=pretrained/otd3", "scenario=procgen-test"])
    with pytest.raises(ValueError, match="test-split evaluation seed"):
        ev.parse(["run_dir=pretrained/otd3", f"seed={TEST_SEEDS[0]}"])
    with pytest.raises(ValueError, match="held out"):
        check_not_test("procgen-test", "scenario")
    assert set(SPLITS["dev"].seeds).isdisjoint(TEST_SEEDS) and "procgen-test" in SPLITS["test"].scenarios


HELD_OUT = r"held out for reported numbers \(docs/method.md D11\)"  # experiments.evaluate's words (refuse_test).


def test_failures_refuses_the_test_split(capsys):
    from experiments import failures

    for arg in ("scenario=procgen-test", f"seed={TEST_SEEDS[1]}"):
        assert failures.main(["run_dir=pretrained/otd3", arg]) == 2
        assert re.search(HELD_OUT, capsys.readouterr().err)


def test_reproduce_refuses_a_test_evaluation_seed_before_training(monkeypatch, capsys):
    from experiments import reproduce

    monkeypatch.setattr(reproduce, "train_all", lambda *a, **k: pytest.fail("trained"), raising=False)
    with pytest.raises(ValueError, match=HELD_OUT):
        reproduce.parse(["quick=true", "eval_seed=1009"])
    assert reproduce.main(["quick=true", "eval_seed=1009"]) == 2
    assert re.search(HELD_OUT, capsys.readouterr().err)


def test_evaluate_policy_refuses_the_test_split_before_it_compiles(monkeypatch):
    import experiments.evaluate as ev

    monkeypatch.setattr(ev, "_evaluate", lambda *a, **k: pytest.fail("evaluated"))
    with pytest.raises(ValueError, match=HELD_OUT):
        ev.evaluate_policy("pretrained/otd3", ["eval-3"], seeds=TEST_SEEDS)
    with pytest.raises(ValueError, match=HELD_OUT):
        ev.evaluate_policy("pretrained/otd3", ["procgen-test"])
    with pytest.raises(ValueError, match=HELD_OUT):
        ev.evaluate_policy("pretrained/otd3", ["eval-1"], seed=TEST_SEEDS[2])


def test_run_refuses_an_env_of_a_test_layout_before_it_compiles(monkeypatch):
    from otd3_jax.learner import run as R
    from otd3_jax.learner.config import parse_overrides

    monkeypatch.setattr(R, "_jitted", lambda *a, **k: pytest.fail("compiled"))
    cfg = parse_overrides(["total_steps=64", "num_envs=2", "progress=false"])
    test_env = E.make("procgen-test", share_with=("procgen-test",), num_beams=36, obs_bins=0)
    assert test_env.spec.name.startswith("procgen-test")
    with pytest.raises(ValueError, match=HELD_OUT):
        R.run(cfg, eval_env=test_env, log=lambda *_: None)
    with pytest.raises(ValueError, match=HELD_OUT):
        R.run(cfg, env=test_env, log=lambda *_: None)


@pytest.mark.slow  # Default-suite budget (issue 17): a procgen env step; -m slow runs it.
def test_procgen_env_draws_new_layouts_at_respawn():
    """`procgen`: each copy's reset draws its own layout; a respawn draws another; pedestrians as drawn."""
    env = E.make("procgen", share_with=("procgen",), num_beams=36, obs_bins=0)
    assert env.params.procgen_layouts and env.params.ped_model == "mixed"
    reset = jax.jit(jax.vmap(env.reset))
    st = reset(jax.random.split(jax.random.PRNGKey(0), 16))
    es = st.pipeline_state
    segs = np.asarray(es.scene.segments * es.scene.segment_mask[..., None])
    assert len({s.tobytes() for s in segs}) >= 14
    n = np.asarray(es.scenario.num_peds)
    assert np.array_equal(np.asarray(es.peds.mask).sum(-1), n) and n.max() <= procgen.MAX_PEDS
    assert bool(jnp.all(es.scenario.procedural))
    # Drive into walls at full speed: collisions respawn into new layouts.
    step = jax.jit(env.step_batch)
    before = segs
    changed = np.zeros(16, bool)
    for _ in range(80):
        st = step(st, jnp.tile(jnp.array([[1.0, 0.0, 0.0]]), (16, 1)))
        hit = np.asarray(st.metrics["static_collisions"] + st.metrics["ped_collisions"]) > 0
        now = np.asarray(st.pipeline_state.scene.segments * st.pipeline_state.scene.segment_mask[..., None])
        changed |= hit & np.any(now != before, axis=(1, 2))
        before = now
    assert changed.sum() >= 4


@pytest.mark.slow  # Default-suite budget (issue 17): a layout-list env; -m slow runs it.
def test_layout_list_spreads_over_copies():
    """scenario_batch: copy i in layout i mod count, each with its own pedestrians and model."""
    env = E.make("procgen-dev", share_with=("procgen-dev",), num_beams=36, obs_bins=0)
    specs = scenarios.get_specs("procgen-dev")
    b = env.scenario_batch("procgen-dev", 40)
    assert b.walls.shape[0] == 40
    for i in (0, 5, 31, 33):
        s = specs[i % 32]
        assert int(b.num_peds[i]) == s.num_peds
        assert int(b.ped_model[i]) == PED_MODELS.index(s.ped_model)
    st = jax.jit(jax.vmap(env.reset_with))(jax.random.split(jax.random.PRNGKey(1), 40), b)
    np.testing.assert_array_equal(np.asarray(st.pipeline_state.peds.mask).sum(-1), np.asarray(b.num_peds))


@pytest.mark.slow  # Default-suite budget (issue 17): an env of its own; -m slow runs it.
def test_mixed_pedestrian_models(tmp_path):
    """A social_force YAML evaluated beside a random_walk preset walks by social force (was: randomly)."""
    path = tmp_path / "sf.yaml"
    path.write_text("arena: [8.0, 8.0]\npedestrians:\n  count: 3\n  model: social_force\n")
    env = E.make("eval-2", share_with=("eval-2", str(path)))
    assert env.params.ped_model == "mixed"
    assert int(env.scenario_data(str(path)).ped_model) == 1 and int(env.scenario_data("eval-2").ped_model) == 0
    alone = E.make("eval-2", share_with=("eval-2",))
    with pytest.raises(ValueError, match="not compiled"):
        alone.scenario_data(str(path))
    st = env.reset_with(jax.random.PRNGKey(0), env.scenario_data(str(path)))
    peds, scene = st.pipeline_state.peds, st.pipeline_state.scene
    v = pedestrians.preferred_velocity(peds, jax.random.PRNGKey(1), st.pipeline_state.scenario, 0.25)
    args = (peds, v, scene, jnp.array([4.0, 4.0]), 0.2, 0.25, 0.05)
    for which, model in ((1, "social_force"), (0, "random_walk")):
        got, _ = pedestrians.move(*args, "mixed", jnp.int32(which))
        want, _ = pedestrians.move(*args, model)
        np.testing.assert_allclose(np.asarray(got.pos), np.asarray(want.pos), atol=1e-6)


def test_yaml_speed_error_names_file_and_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("arena: [8.0, 8.0]\npedestrians:\n  count: 2\n  speed: [fast, 0.5]\n")
    with pytest.raises(ValueError, match=r"bad\.yaml: pedestrians\.speed=\['fast', 0\.5\]"):
        scenarios.load_yaml(str(path))


def test_make_refuses_a_path_grid_too_coarse_for_the_arena():
    """env.make checks the planner's grid against every scenario's arena before compiling (16 m at 32 cells)."""
    with pytest.raises(ValueError, match="path_grid"):
        E.make("eval-2", share_with=("eval-2",), arena=[16.0, 16.0], path_hint=True, path_grid=32)
    E.make("eval-2", share_with=("eval-2",), arena=[16.0, 16.0], path_hint=True, path_grid=64)
