"""The DWA baseline (`otd3_jax.dwa`): it reaches goals, keeps off what its lidar sees, and runs in the protocol."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax import env as E
from otd3_jax.dwa import DWAParams, grid_actions, lidar_points, make_dwa
from otd3_jax.env import kinematics
from otd3_jax.evaluate import make_protocol, summarize

EMPTY = E.ScenarioSpec("empty", arena=(8.0, 8.0))  # Walls only.
# eval-2 with DWA: 4 copies x 8 targets, evaluation seed 3 (neither dev nor test). Measured 1.0 success
# (the straight-line goal seeker of test_evaluate: 0.69 on the same targets); the threshold leaves room
# for a few pedestrian collisions without letting a planner that ignores its lidar pass.
EVAL2_COPIES, EVAL2_TARGETS, EVAL2_SEED, EVAL2_MIN_SUCCESS = 4, 8, 3, 0.85


def _obs(env, sector_ranges: np.ndarray, goal_bearing: float) -> jnp.ndarray:
    """A hand-made observation: the lidar sectors (m), the goal 2 m away at `goal_bearing` (robot frame)."""
    lay, p = env.layout, env.params
    obs = np.zeros(lay.size, np.float32)
    obs[5] = 1.0  # cos(heading)
    obs[lay.lidar] = sector_ranges / p.max_range
    g = lay.goal_block.start
    obs[g + 2] = 0.2
    obs[g + 3], obs[g + 4] = np.cos(goal_bearing), np.sin(goal_bearing)
    return jnp.asarray(obs)


def test_open_space_drives_straight_at_the_goal_at_full_speed():
    env = E.make(EMPTY, share_with=(), num_beams=72, obs_bins=24)
    far = np.full(24, env.params.max_range)
    for bearing in (0.0, 1.0, -2.5):
        a = np.asarray(make_dwa(env)(None, _obs(env, far, bearing)[None]))[0]
        np.testing.assert_allclose(a, [np.cos(bearing), np.sin(bearing), 0.0], atol=1e-6)


def test_an_obstacle_in_the_way_is_not_driven_into():
    """A lidar hit 0.45 m dead ahead, the goal behind it: the chosen twist keeps robot_radius + margin off it."""
    env = E.make(EMPTY, share_with=(), num_beams=72, obs_bins=24)
    p, dwa = env.params, DWAParams()
    ranges = np.full(24, p.max_range)
    ranges[0] = 0.45  # Sector 0 spans beams 0..2, i.e. 0 to 10 degrees.
    a = make_dwa(env, dwa)(None, _obs(env, ranges, 0.0)[None])[0]
    assert float(a[0]) < 0.99  # Not straight ahead at full speed.
    body, _ = kinematics.execute(a, p)
    pts, valid = lidar_points(_obs(env, ranges, 0.0), env.layout, p.num_beams, p.max_range)
    pose = jnp.zeros(3)
    for _ in range(dwa.horizon):
        pose = kinematics.integrate(pose, body, p.dt)
        d = np.linalg.norm(np.asarray(pts)[np.asarray(valid)] - np.asarray(pose[:2]), axis=-1)
        assert d.min() >= p.robot_radius + dwa.margin - 1e-5


def test_from_pending_plans_from_where_the_pending_action_takes_the_robot():
    """DWAParams(from_pending=True) (learner.demo_from_pending): with nothing pending the label is plain
    DWA's; with a pending full-speed turn the robot will face theta = omega_max dt further left, so the
    straight-at-the-goal translation is the goal's bearing less theta in that frame. Refused without the
    observed pending block."""
    env = E.make(EMPTY, share_with=(), num_beams=72, obs_bins=24, sensors="realistic", observe_pending=True)
    p, far = env.params, np.full(24, env.params.max_range)
    plain, ahead = make_dwa(env), make_dwa(env, DWAParams(from_pending=True))
    obs = _obs(env, far, 0.0)
    np.testing.assert_array_equal(np.asarray(ahead(None, obs[None])), np.asarray(plain(None, obs[None])))
    turn = jnp.array([0.0, 0.0, 1.0], jnp.float32)
    theta = float(kinematics.execute(turn, p)[0][2]) * p.dt
    assert theta > 0.1
    a = np.asarray(ahead(None, obs.at[env.layout.pending].set(turn)[None]))[0]
    np.testing.assert_allclose(a, [np.cos(theta), -np.sin(theta), 0.0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(plain(None, obs.at[env.layout.pending].set(turn)[None]))[0],
                               [1.0, 0.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="observe_pending"):
        make_dwa(E.make(EMPTY, share_with=(), num_beams=72, obs_bins=24), DWAParams(from_pending=True))


@pytest.mark.slow  # Default-suite budget (issue 17): a batched env of its own; -m slow runs it.
def test_batched_jitted_actions_are_in_the_action_box():
    env = E.make("eval-2", share_with=(), num_beams=36, obs_bins=12)
    st = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 5))
    a = jax.jit(make_dwa(env))(None, st.obs)
    assert a.shape == (5, 3) and bool(jnp.all(jnp.abs(a) <= 1.0 + 1e-6))
    assert grid_actions().shape[1] == 3
    with pytest.raises(ValueError, match="action_mode='omni'"):
        make_dwa(E.make(EMPTY, share_with=(), num_beams=36, obs_bins=12, action_mode="unicycle"))


def test_reaches_every_goal_in_an_empty_arena():
    env = E.make(EMPTY, share_with=(), num_beams=72, obs_bins=24)
    a = jax.device_get(make_protocol(env, make_dwa(env), targets=8, copies=4)(None, jax.random.PRNGKey(0),
                                                                              env.scenario))
    assert np.all(a.outcome == 0), a.outcome


@pytest.mark.slow  # Default-suite budget (issue 17): an env of its own; -m slow runs it.
def test_reaches_goals_on_eval_2():
    """Full lidar (360 beams, 40 sectors), no safety filter, no path hint: DWA alone among 4 pedestrians."""
    env = E.make("eval-2", share_with=("eval-2",))
    a = jax.device_get(make_protocol(env, make_dwa(env), targets=EVAL2_TARGETS, copies=EVAL2_COPIES)(
        None, jax.random.PRNGKey(EVAL2_SEED), env.scenario_data("eval-2")))
    s = summarize(a, env.params.dt)
    assert s["success_rate"][0] >= EVAL2_MIN_SUCCESS, s
    assert s["static_collision_rate"][0] == 0.0 and s["timeout_rate"][0] == 0.0


if os.environ.get("DWA_MEASURE"):  # DWA_MEASURE=1 pytest tests/test_dwa.py -s: the straight-line comparison.
    def test_measure_straight_line_on_eval_2():
        from test_evaluate import to_goal

        env = E.make("eval-2", share_with=("eval-2",))
        a = make_protocol(env, to_goal(env), targets=EVAL2_TARGETS, copies=EVAL2_COPIES)(
            None, jax.random.PRNGKey(EVAL2_SEED), env.scenario_data("eval-2"))
        print("straight line on eval-2:", summarize(jax.device_get(a), env.params.dt)["success_rate"])
