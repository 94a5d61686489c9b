"""The figures: training curves, comparison bars, paths and velocity profiles, written as readable PNGs."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from otd3_jax import env as E
from otd3_jax import figures

EMPTY = E.ScenarioSpec("empty", arena=(8.0, 8.0))  # Walls only.


def _to_goal(env):
    """Drive straight at the goal (body frame), no rotation."""
    g = env.layout.goal_block.start

    def policy(params, obs):
        c, s = obs[..., g + 3], obs[..., g + 4]  # cos e, sin e: goal bearing in the robot frame.
        return jnp.stack([c, s, jnp.zeros_like(c)], -1)

    return policy


def _png(path) -> np.ndarray:
    with Image.open(path) as im:
        assert im.format == "PNG"
        rgb = np.asarray(im.convert("RGB"))
    assert rgb.std() > 0  # Not blank.
    return rgb


def _write_run(folder, rows) -> str:
    folder.mkdir()
    with open(folder / "metrics.jsonl", "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    return str(folder)


def _rows(n: int, seeds: int, dqn: bool = False) -> list[dict]:
    rng = np.random.default_rng(seeds)
    out = []
    for i in range(n):
        per = {"training/actor_loss": list(np.zeros(seeds) if dqn else 1.0 / (i + 1) + rng.random(seeds)),
               "training/critic_loss": list(10.0 / (i + 1) + rng.random(seeds)),
               "training/avg_reward": list(-5.0 + i + rng.random(seeds)),
               "training/success_rate": list(np.clip(i / n + 0.1 * rng.random(seeds), 0, 1)),
               "training/collision_rate": list(np.clip(1 - i / n - 0.1 * rng.random(seeds), 0, 1))}
        row = {k: float(np.mean(v)) for k, v in per.items()}
        row["env_steps"] = (i + 1) * 1000
        if i % 3 == 2:
            row["eval/success_rate"] = i / n
            per["eval/success_rate"] = [i / n] * seeds
        if dqn:
            del row["training/actor_loss"]
        if seeds > 1:
            row["per_seed"] = per
        out.append(row)
    return out


def test_training_curves_with_seed_bands_and_a_dqn_run(tmp_path):
    runs = {"otd3": _write_run(tmp_path / "a", _rows(12, seeds=3)),
            "td3": _write_run(tmp_path / "b", _rows(12, seeds=1)),
            "dqn": _write_run(tmp_path / "c", _rows(8, seeds=1, dqn=True))}
    # What the panels draw: the mean and every seed of a multi-seed run; nothing for DQN's actor loss.
    x, y, seeds = figures._series(figures._read_metrics(runs["otd3"]), "training/critic_loss")
    assert x.shape == y.shape == (12,) and seeds.shape == (12, 3)
    assert np.allclose(seeds.mean(1), y)
    dqn_rows = figures._read_metrics(runs["dqn"])
    dqn_rows[0]["training/actor_loss"] = 0.0  # Logged as 0 rather than left out: still no update.
    assert len(figures._series(dqn_rows, "training/actor_loss", drop_zero=True)[1]) == 0
    out = figures.training_curves(runs, str(tmp_path / "figs" / "curves.png"))
    img = _png(out)
    assert img.shape == (8 * figures.DPI, 12 * figures.DPI, 3)
    # The fixed colours appear: O-TD3 blue, TD3 orange, DQN green.
    for hex_ in ("#1f77b4", "#ff7f0e", "#2ca02c"):
        rgb = np.array([int(hex_[i:i + 2], 16) for i in (1, 3, 5)])
        assert np.any(np.all(np.abs(img.astype(int) - rgb) <= 2, axis=-1)), hex_


def test_training_curves_missing_or_empty_metrics_raise(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "metrics.jsonl").write_text("\n")
    with pytest.raises(ValueError, match="empty"):
        figures.training_curves({"x": str(tmp_path / "empty")}, str(tmp_path / "x.png"))
    with pytest.raises(ValueError, match="nowhere"):
        figures.training_curves({"x": str(tmp_path / "nowhere")}, str(tmp_path / "x.png"))


def test_label_colors_are_fixed_per_algorithm_and_distinct():
    c = figures.label_colors(["mine", "dqn", "O-TD3", "td3 (5 seeds)", "otd3 lr=1e-3"])
    assert c["O-TD3"] == "#1f77b4" and c["td3 (5 seeds)"] == "#ff7f0e" and c["dqn"] == "#2ca02c"
    assert len(set(c.values())) == 5


def test_comparison_bars_with_nans_and_paper_values(tmp_path):
    nan = math.nan
    full = {"success_rate": (0.9, 0.05), "time_to_goal_s": (12.0, 1.5)}
    results = {"eval-1": {"otd3": full, "dqn": {"success_rate": (0.0, nan), "time_to_goal_s": (nan, nan)}},
               "eval-2": {"otd3": {"success_rate": (0.7, nan), "time_to_goal_s": (15.0, nan)}, "dqn": full}}
    paper = {"eval-1": {"O-TD3": (0.95, 10.0), "DQN": (0.6, 20.0)}, "eval-3": {"O-TD3": (0.8, 14.0)}}
    for name, p in (("plain.png", None), ("paper.png", paper)):
        out = figures.comparison_bars(results, str(tmp_path / name), paper=p)
        img = _png(out)
        assert img.shape[0] == round(4.8 * figures.DPI) and img.shape[1] >= 10 * figures.DPI


@pytest.fixture(scope="module")
def rollout():
    env = E.make(EMPTY, share_with=(), num_beams=36, obs_bins=12)
    goals, rolls = figures.trajectories(env, {"otd3": (None, _to_goal(env))}, env.scenario, jax.random.PRNGKey(3),
                                        n_goals=3, steps=48)
    return env, goals, rolls


def test_trajectories_share_goals_and_reach_them(rollout):
    env, goals, rolls = rollout
    assert goals.shape == (3, 2) and isinstance(goals, np.ndarray)
    st = rolls["otd3"]
    assert isinstance(st.pipeline_state.pose, np.ndarray) and st.pipeline_state.pose.shape == (49, 3)
    reached = np.nonzero(st.metrics["goals"] > 0)[0]
    assert len(reached) >= 1
    # The first goal reached is the first of the list (the arrival is checked on the stepped pose).
    pos = np.asarray(env.achieved_goal(st.info["last_obs"][reached[0]]))
    assert np.linalg.norm(pos - goals[0]) < env.params.goal_radius


def test_paths_and_profiles_png(rollout, tmp_path):
    env, goals, rolls = rollout
    # A second label with the same rollout, a respawn jump spliced in: the path must break, not crash.
    other = jax.tree.map(np.copy, rolls["otd3"])
    other.pipeline_state.pose[30:, :2] += 3.0
    out = figures.paths_and_profiles(env, goals, {"otd3": rolls["otd3"], "td3": other},
                                     str(tmp_path / "sub" / "paths.png"), title="empty arena")
    img = _png(out)
    assert img.shape == (round(6.5 * figures.DPI), 13 * figures.DPI, 3)


def test_paths_break_at_collisions_and_jumps():
    pos = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 5.0], [5.1, 5.0], [9.0, 0.0]])  # Respawn at 2, jump at 4.
    hit = pos.copy()
    hit[2] = [0.2, 0.0]  # The impact, next to where the robot was; the state holds the respawned pose.
    collided = np.array([False, False, True, False, False])
    xy = figures._path_xy(pos, hit, collided, jump=1.0)
    assert np.allclose(xy[:2], pos[:2]) and np.allclose(xy[2], hit[2])  # The path runs up to the impact.
    breaks = np.nonzero(np.isnan(xy[:, 0]))[0]
    assert breaks.tolist() == [3, 6] and len(xy) == 8


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_policy_gifs_on_a_saved_tiny_policy(tmp_path):
    """A saved 2-seed policy (zero weights: no training needed) through the whole GIF path."""
    from otd3_jax.learner import train as T
    from otd3_jax.learner.config import parse_overrides
    from otd3_jax.learner.run import save_policy

    cfg = parse_overrides(["algo=td3", "num_seeds=2", "scenario=eval-2", "env.num_beams=36", "env.obs_bins=12",
                           "learner.hidden=[8,8]", "num_envs=4", "buffer_size=64", "progress=false"])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    shapes = jax.eval_shape(jax.vmap(T.make_trainer(cfg).init), keys).params
    save_policy(str(tmp_path / "run"), jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes), cfg)
    out = figures.policy_gifs({"td3 (2 seeds)": str(tmp_path / "run")}, ["eval-2"], str(tmp_path / "gifs"), steps=4)
    folder = tmp_path / "gifs" / "eval-2"
    assert out == [str(folder / "td3_2_seeds.gif"), str(folder / "paths.png")]
    with Image.open(out[0]) as im:
        assert im.n_frames == 5
    _png(out[1])


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_crowd_distributions_box_plots_per_scenario_and_policy(tmp_path):
    """Box plots of per-attempt crowd metrics from protocol records; a metric with no value reads "n/a"."""
    from otd3_jax.evaluate import make_protocol

    env = E.make("eval-2", share_with=(), num_beams=36, obs_bins=12)
    empty = E.make(EMPTY, share_with=(), num_beams=36, obs_bins=12)
    run = lambda e: jax.device_get(make_protocol(e, _to_goal(e), targets=3, copies=2)(  # noqa: E731
        None, jax.random.PRNGKey(0), e.scenario))
    crowd, walls = run(env), run(empty)
    results = {"eval-2": {"otd3": crowd, "td3": crowd}, "empty": {"otd3": walls}}
    out = figures.crowd_distributions(results, str(tmp_path / "d" / "dist.png"), title="test")
    assert _png(out).shape[1] > 600
    with pytest.raises(ValueError, match="no results"):
        figures.crowd_distributions({}, str(tmp_path / "x.png"))
