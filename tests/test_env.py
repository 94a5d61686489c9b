"""The environment (docs/method.md D1-D10): episode semantics, invariants over long random rollouts, vectorisation,
determinism, relabelling, the safety filter and the social-force crowd.

Compiling `step` costs tens of seconds on a 2-core CPU, so every test here shares two compiled programs:
`jit(vmap(step))` of the default `train-crowded` env and of one variant (social force + safety filter +
3-step episodes), both over the same 256 copies. Hand-built states are data, so they reuse them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import np_ped_clearance, np_static_clearance, trees_bitwise_equal
from otd3_jax.env import METRIC_KEYS, kinematics, make, observation, reward, sample_goal, sample_pose
from otd3_jax.env.observation import POS_SCALE
from otd3_jax.env.types import RewardCoefs

N = 256  # Copies in every batched call (one compiled shape).
STEPS = 300  # Long random rollout.


# ------------------------------------------------------------------ shared programs and data
@pytest.fixture(scope="module")
def env():
    return make("train-crowded")


@pytest.fixture(scope="module")
def reset_fn(env):
    return jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="module")
def step_fn(env):
    return jax.jit(jax.vmap(env.step))


@pytest.fixture(scope="module")
def start(reset_fn):
    return reset_fn(jax.random.split(jax.random.PRNGKey(0), N))


@pytest.fixture(scope="module")
def env_b():
    return make("train-crowded", ped_model="social_force", safety_filter=True, max_episode_steps=3)


@pytest.fixture(scope="module")
def step_b(env_b):
    return jax.jit(jax.vmap(env_b.step))


def random_actions(rng, n, steps, size=3, hold=0.85):
    """Piecewise-constant random actions (n, size) per step: a copy keeps its action with prob `hold`."""
    a = rng.uniform(-1, 1, (n, size))
    a[: n // 2, 0] = np.abs(a[: n // 2, 0])  # Half the copies mostly drive forwards: more wall contact.
    out = []
    for _ in range(steps):
        new = rng.uniform(-1, 1, (n, size))
        new[: n // 2, 0] = np.abs(new[: n // 2, 0])
        a = np.where(rng.uniform(size=(n, 1)) < hold, a, new)
        out.append(a.astype(np.float32))
    return out


def snapshot(state):
    """Host copy of what the invariant checks need, for one batched state."""
    es = state.pipeline_state
    return jax.device_get(dict(
        pose=es.pose, goal=es.goal, d0=es.d0, t=es.t, start=es.start, collided=es.collided,
        peds_pos=es.peds.pos, peds_mask=es.peds.mask, segments=es.scene.segments, seg_mask=es.scene.segment_mask,
        circles=es.scene.circles, circle_mask=es.scene.circle_mask, boxes=es.scene.boxes, box_mask=es.scene.box_mask,
        lidar_min=jnp.min(es.lidar, -1),
        obs=state.obs, last_obs=state.info["last_obs"], reward=state.reward, done=state.done,
        truncation=state.info["truncation"], overridden=state.info["overridden"], info_d0=state.info["d0"],
        info_start=state.info["start"], **state.metrics))


def run_rollout(step, state, actions):
    snaps = [snapshot(state)]
    for a in actions:
        state = step(state, jnp.asarray(a))
        snaps.append(snapshot(state))
    return {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}, state


@pytest.fixture(scope="module")
def rollout(env, step_fn, start):
    """256 copies x 300 steps of piecewise-constant random actions: arrays (STEPS + 1, N, ...), [0] = reset.

    Each copy starts part-way into its first episode (t drawn in [0, T)), so that time-outs happen too.
    """
    t0 = jnp.asarray(np.random.default_rng(0).integers(0, env.params.episode_steps, N), jnp.int32)
    roll, _ = run_rollout(step_fn, hand_state(start, t=t0), random_actions(np.random.default_rng(0), N, STEPS))
    return roll


def hand_state(start, **pipeline):
    """`start` with pipeline_state fields replaced (each copy alike unless given per copy)."""
    return start.replace(pipeline_state=start.pipeline_state.replace(**pipeline))


def no_peds(start):
    es = start.pipeline_state
    return es.peds.replace(mask=jnp.zeros_like(es.peds.mask))


def walls_only(start):
    """Each copy's scene with only the four arena walls (discs and boxes, edges and interiors, masked out)."""
    sc = start.pipeline_state.scene
    seg_mask = jnp.zeros_like(sc.segment_mask).at[:, :4].set(True)
    return sc.replace(segment_mask=seg_mask, circle_mask=jnp.zeros_like(sc.circle_mask),
                      box_mask=jnp.zeros_like(sc.box_mask))


def decode_goal(obs, env):
    return obs[..., env.layout.goal_block][..., :2] * POS_SCALE


def decode_pos(obs):
    return obs[..., 0:2] * POS_SCALE


def zeros_action(env):
    return jnp.zeros((N, env.action_size))


# ------------------------------------------------------------------ episode semantics (D3), hand-built states
def test_arrival_gives_bonus_keeps_pose_and_draws_next_goal(env, step_fn, start):
    es = start.pipeline_state
    ang = es.pose[:, 2] + 1.0
    goal = es.pose[:, :2] + 0.1 * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    s0 = hand_state(start, goal=goal, peds=no_peds(start))
    s1 = step_fn(s0, zeros_action(env))
    np.testing.assert_array_equal(s1.reward, 2500.0)
    np.testing.assert_array_equal(s1.done, 1.0)
    np.testing.assert_array_equal(s1.info["truncation"], 0.0)
    np.testing.assert_array_equal(s1.metrics["goals"], 1.0)
    np.testing.assert_array_equal(s1.metrics["episodes"], 1.0)
    for k in ("static_collisions", "ped_collisions", "timeouts"):
        np.testing.assert_array_equal(s1.metrics[k], 0.0)
    es1 = s1.pipeline_state
    np.testing.assert_allclose(es1.pose[:, :2], es.pose[:, :2], atol=1e-6)  # Pose kept, no respawn.
    np.testing.assert_allclose(np.cos(es1.pose[:, 2] - es.pose[:, 2]), 1.0, atol=1e-6)
    assert trees_bitwise_equal(es1.scene, es.scene)
    # Next goal, drawn from where the robot is.
    dist = np.linalg.norm(np.asarray(es1.goal - es1.pose[:, :2]), axis=-1)
    assert np.all(dist >= env.params.goal_min_dist - 1e-4) and np.all(dist <= env.params.goal_max_dist + 1e-4)
    np.testing.assert_allclose(es1.d0, dist, rtol=1e-5)
    np.testing.assert_allclose(s1.info["d0"], dist, rtol=1e-5)
    np.testing.assert_allclose(s1.info["start"], es1.pose[:, :2], atol=1e-6)
    np.testing.assert_array_equal(es1.t, 0)
    # last_obs is the transition's true next observation (old goal); obs already has the new goal.
    np.testing.assert_allclose(decode_goal(s1.info["last_obs"], env), goal, atol=1e-5)
    np.testing.assert_allclose(decode_goal(s1.obs, env), es1.goal, atol=1e-5)
    np.testing.assert_allclose(decode_pos(s1.info["last_obs"]), decode_pos(s1.obs), atol=1e-6)
    lo = s1.info["last_obs"][:, env.layout.goal_block]
    assert np.all(lo[:, 2] * POS_SCALE < env.params.goal_radius)  # Goal distance in last_obs: arrived.


def test_wall_collision_penalises_and_respawns(env, step_fn, start):
    ys = jnp.linspace(1.0, 7.0, N)
    pose = jnp.stack([jnp.full(N, 0.3), ys, jnp.full(N, np.pi)], -1)  # Facing the x = 0 wall, 0.1 m clear.
    s0 = hand_state(start, pose=pose, scene=walls_only(start), peds=no_peds(start))
    s1 = step_fn(s0, jnp.tile(jnp.array([1.0, 0.0, 0.0]), (N, 1)))
    np.testing.assert_array_equal(s1.reward, -2500.0)
    np.testing.assert_array_equal(s1.done, 1.0)
    np.testing.assert_array_equal(s1.info["truncation"], 0.0)
    np.testing.assert_array_equal(s1.metrics["static_collisions"], 1.0)
    np.testing.assert_array_equal(s1.metrics["ped_collisions"], 0.0)
    np.testing.assert_array_equal(s1.metrics["goals"], 0.0)
    # The transition ends where the robot touched the wall, flagged.
    lo = np.asarray(s1.info["last_obs"])
    assert np.all(lo[:, env.layout.collision] == 1.0)
    assert np.all(decode_pos(lo)[:, 0] < env.params.robot_radius + 1e-5)
    assert np.all(decode_pos(lo)[:, 0] > 0.3 - env.params.dt * env.params.v_max - 1e-5)
    # Respawn: a new free pose, a freshly drawn (randomised) scene, new pedestrians, new episode.
    es1 = s1.pipeline_state
    assert np.all(np.asarray(s1.obs)[:, env.layout.collision] == 0.0)
    assert not np.any(es1.collided)
    np.testing.assert_array_equal(es1.t, 0)
    assert np.all(np.asarray(es1.pose[:, 0]) >= 0.5 - 1e-5)
    np.testing.assert_array_equal(es1.scene.circle_mask.sum(-1), 4)
    np.testing.assert_array_equal(es1.peds.mask.sum(-1), 6)
    assert len(np.unique(np.asarray(es1.pose).round(4), axis=0)) == N
    np.testing.assert_allclose(decode_pos(s1.obs), es1.pose[:, :2], atol=1e-5)
    np.testing.assert_allclose(s1.info["d0"], np.linalg.norm(np.asarray(es1.goal - es1.pose[:, :2]), axis=-1), rtol=1e-5)


def test_pedestrian_collision_and_precedence_over_arrival(env, step_fn, start):
    es = start.pipeline_state
    pose = jnp.tile(jnp.array([4.0, 6.8, 0.0]), (N, 1))
    peds = es.peds.replace(pos=es.peds.pos.at[:, 0].set(jnp.array([4.4, 6.8])),
                           mask=jnp.zeros_like(es.peds.mask).at[:, 0].set(True))
    goal = jnp.where(jnp.arange(N)[:, None] % 2 == 0, pose[:, :2] + 0.05, es.goal)  # Even copies: also at goal.
    s0 = hand_state(start, pose=pose, scene=walls_only(start), peds=peds, goal=goal)
    s1 = step_fn(s0, zeros_action(env))
    np.testing.assert_array_equal(s1.reward, -2500.0)
    np.testing.assert_array_equal(s1.metrics["ped_collisions"], 1.0)
    np.testing.assert_array_equal(s1.metrics["static_collisions"], 0.0)
    np.testing.assert_array_equal(s1.metrics["goals"], 0.0)
    np.testing.assert_array_equal(s1.done, 1.0)


def test_time_limit_truncates_and_keeps_pose(env, step_fn, start):
    T = env.params.episode_steps
    assert T == round(60.0 / 0.25)
    s0 = hand_state(start, t=jnp.full((N,), T - 2, jnp.int32), peds=no_peds(start))
    s1 = step_fn(s0, zeros_action(env))
    np.testing.assert_array_equal(s1.done, 0.0)
    np.testing.assert_array_equal(s1.info["truncation"], 0.0)
    np.testing.assert_array_equal(s1.pipeline_state.t, T - 1)
    s2 = step_fn(s1, zeros_action(env))
    np.testing.assert_array_equal(s2.done, 1.0)
    np.testing.assert_array_equal(s2.info["truncation"], 1.0)
    np.testing.assert_array_equal(s2.metrics["timeouts"], 1.0)
    assert np.all((s2.reward > -50.0) & (s2.reward <= 1.0))  # Dense reward, not terminal.
    np.testing.assert_allclose(s2.pipeline_state.pose[:, :2], s0.pipeline_state.pose[:, :2], atol=1e-6)
    np.testing.assert_array_equal(s2.pipeline_state.t, 0)
    assert np.all(np.linalg.norm(np.asarray(s2.pipeline_state.goal - s0.pipeline_state.goal), axis=-1) > 0)
    np.testing.assert_allclose(decode_goal(s2.info["last_obs"], env), s0.pipeline_state.goal, atol=1e-5)


@pytest.mark.slow  # Default-suite budget (issue 17): the variant env's program; -m slow runs it.
def test_max_episode_steps_3(env_b, step_b, start):
    """States from the default env's reset fit this variant: same shapes, and reset does not depend on it."""
    assert env_b.params.episode_steps == 3
    s = hand_state(start, peds=no_peds(start))
    pose0, goal0 = s.pipeline_state.pose, s.pipeline_state.goal
    for k in (1, 2, 3, 4):
        s = step_b(s, zeros_action(env_b))
        ended = k == 3
        np.testing.assert_array_equal(s.done, float(ended))
        np.testing.assert_array_equal(s.info["truncation"], float(ended))
        np.testing.assert_array_equal(s.metrics["timeouts"], float(ended))
        np.testing.assert_array_equal(s.pipeline_state.t, k % 3)
        np.testing.assert_allclose(s.pipeline_state.pose[:, :2], pose0[:, :2], atol=1e-6)
        if k < 3:
            np.testing.assert_array_equal(s.pipeline_state.goal, goal0)
        if ended:
            np.testing.assert_allclose(decode_goal(s.info["last_obs"], env_b), goal0, atol=1e-5)
            assert np.all(np.any(np.asarray(s.pipeline_state.goal) != np.asarray(goal0), axis=-1))


def test_scenario_data_swaps_without_recompiling(step_fn, start):
    """D10: a state carrying another scenario's data runs in the same program and respawns into it."""
    eval1 = make("eval-1")
    scen = jax.tree.map(lambda x: jnp.broadcast_to(x, (N, *x.shape)), eval1.scenario)
    pose = jnp.tile(jnp.array([0.3, 1.0, np.pi]), (N, 1))
    s0 = hand_state(start, scenario=scen, pose=pose, scene=walls_only(start), peds=no_peds(start))
    step_fn(start, jnp.zeros((N, 3)))  # Compiled for the preset's own data first (order-independent).
    before = step_fn._cache_size()
    s1 = step_fn(s0, jnp.tile(jnp.array([1.0, 0.0, 0.0]), (N, 1)))
    assert step_fn._cache_size() == before
    np.testing.assert_array_equal(s1.metrics["static_collisions"], 1.0)
    sc = s1.pipeline_state.scene
    ref = eval1.spec.scene()
    for i in (0, N - 1):
        np.testing.assert_allclose(np.sort(np.asarray(sc.segments[i][sc.segment_mask[i]]), 0),
                                   np.sort(np.asarray(ref.segments), 0), atol=1e-6)
        np.testing.assert_allclose(sc.circles[i][sc.circle_mask[i]], ref.circles, atol=1e-6)
    np.testing.assert_array_equal(s1.pipeline_state.peds.mask.sum(-1), 2)


# ------------------------------------------------------------------ invariants over the long random rollout
def test_rollout_exercises_every_episode_end(rollout):
    total = {k: rollout[k][1:].sum() for k in METRIC_KEYS}
    assert total["static_collisions"] >= 20 and total["goals"] >= 5 and total["timeouts"] >= 5, total
    assert total["ped_collisions"] >= 1, total


def static_clear(r, pts, k=slice(None)):
    """NumPy clearance of points pts (K, N, Q, 2) to each copy's scene of rollout steps k (negative inside). (K, N, Q)"""
    return np_static_clearance(pts, r["segments"][k], r["seg_mask"][k], r["circles"][k], r["circle_mask"][k],
                               r["boxes"][k], r["box_mask"][k])


def test_no_robot_inside_geometry_without_collision_flag(env, rollout):
    p, r = env.params, rollout
    hit = (r["static_collisions"] + r["ped_collisions"])[1:]
    assert np.all(hit <= 1)  # Static and pedestrian collisions are exclusive.
    hit = hit > 0
    assert (~hit).sum() > 0.8 * STEPS * N
    # No collision flag: the state's pose is the pose at the end of the step (no respawn), and it is free.
    pos = r["pose"][1:, :, None, :2]
    c_static = static_clear(r, pos, slice(1, None))[..., 0]
    c_ped = np_ped_clearance(pos, r["peds_pos"][1:], r["peds_mask"][1:], p.ped_radius)[..., 0]
    clear = np.minimum(c_static, c_ped)
    inside = np.all((pos[..., 0, :] >= p.robot_radius - 1e-4) & (pos[..., 0, :] <= 8.0 - p.robot_radius + 1e-4), -1)
    bad = ~hit & ((clear < p.robot_radius - 1e-4) | ~inside)
    assert not bad.any(), [(k + 1, i, clear[k, i]) for k, i in zip(*np.nonzero(bad))][:5]
    assert np.any(~hit & (clear < p.robot_radius + 0.05))  # Robots did come close without touching.
    # Conversely, a reported static collision really touches the (pre-respawn) scene: the previous state's.
    pre = decode_pos(r["last_obs"][1:])[:, :, None]
    c_pre = static_clear(r, pre, slice(0, -1))[..., 0]
    out = np.any((pre[..., 0, :] < p.robot_radius) | (pre[..., 0, :] > 8.0 - p.robot_radius), -1)
    st = r["static_collisions"][1:] > 0
    assert st.sum() >= 20
    assert np.all((c_pre[st] < p.robot_radius + 1e-4) | out[st])
    assert np.all(c_pre[st] > 0.0)  # Stopped at the touching substep, not pushed through the surface.


def test_lidar_agrees_with_clearance(env, rollout):
    p, r = env.params, rollout
    pos = r["pose"][:, :, None, :2]
    c = np.minimum(static_clear(r, pos)[..., 0],
                   np_ped_clearance(pos, r["peds_pos"], r["peds_mask"], p.ped_radius)[..., 0])
    c = np.minimum(c, p.max_range)
    m = r["lidar_min"]
    assert np.all(m >= c - 1e-4), np.min(m - c)  # No beam sees past the nearest surface...
    assert np.all(m <= c + 0.02), np.max(m - c)  # ...and one beam (1 degree apart) sees it.


def test_pedestrians_stay_in_bounds_and_out_of_static_geometry(env, rollout):
    p, r = env.params, rollout
    m = r["peds_mask"]
    assert np.all(m.sum(-1) == 6)
    q = r["peds_pos"]
    inb = np.all((q >= p.ped_radius - 1e-5) & (q <= 8.0 - p.ped_radius + 1e-5), -1)
    assert np.all(inb | ~m)
    c = static_clear(r, q)
    assert np.all((c >= p.ped_radius - 1e-4) | ~m), c[m].min()
    moved = np.linalg.norm(q[1:] - q[:-1], axis=-1)
    respawned = np.broadcast_to(((r["static_collisions"][1:] + r["ped_collisions"][1:]) > 0)[..., None], moved.shape)
    walked = moved[~respawned & m[1:]]
    assert np.all(walked <= float(env.scenario.ped_speed[1]) * p.dt + 1e-4)  # At most the top preferred speed.
    assert np.mean(walked > 0.01) > 0.5  # They really walk.


def test_done_reward_and_flags_are_consistent(env, rollout):
    r = rollout
    ends = r["goals"] + r["static_collisions"] + r["ped_collisions"] + r["timeouts"]
    np.testing.assert_array_equal(ends, r["done"])
    np.testing.assert_array_equal(r["episodes"], r["done"])
    np.testing.assert_array_equal(r["truncation"], r["timeouts"])
    np.testing.assert_array_equal(r["overridden"], 0.0)  # Safety filter off in this env.
    np.testing.assert_array_equal(r["reward"] == 2500.0, r["goals"] > 0)
    np.testing.assert_array_equal(r["reward"] == -2500.0, (r["static_collisions"] + r["ped_collisions"]) > 0)
    dense = r["done"][1:] == 0
    assert np.all((r["reward"][1:][dense] > -50.0) & (r["reward"][1:][dense] <= 1.0))
    # The step counter: +1 per step, 0 after an episode end; time-outs exactly at the limit.
    T = env.params.episode_steps
    t = r["t"]
    np.testing.assert_array_equal(t[1:], np.where(r["done"][1:] > 0, 0, t[:-1] + 1))
    np.testing.assert_array_equal(r["timeouts"][1:] > 0, (t[:-1] + 1 >= T) & (ends[1:] - r["timeouts"][1:] == 0))


def test_last_obs_and_auto_reset_semantics(env, rollout):
    r, lay = rollout, env.layout
    done = r["done"] > 0
    np.testing.assert_array_equal(r["last_obs"][~done], r["obs"][~done])
    kept = (r["goals"] + r["timeouts"]) > 0
    coll = (r["static_collisions"] + r["ped_collisions"]) > 0
    # Arrival / time-out: same position before and after the reset, new goal.
    np.testing.assert_allclose(decode_pos(r["last_obs"][kept]), decode_pos(r["obs"][kept]), atol=1e-6)
    np.testing.assert_allclose(decode_pos(r["obs"][kept]), r["pose"][kept][:, :2], atol=1e-5)
    prev_goal = np.concatenate([r["goal"][:1], r["goal"][:-1]])
    np.testing.assert_allclose(decode_goal(r["last_obs"][1:][done[1:]], env), prev_goal[1:][done[1:]], atol=1e-5)
    np.testing.assert_allclose(decode_goal(r["obs"], env), r["goal"], atol=1e-5)
    assert np.all(np.any(r["goal"][1:][done[1:]] != prev_goal[1:][done[1:]], axis=-1))
    np.testing.assert_array_equal(r["goal"][1:][~done[1:]], prev_goal[1:][~done[1:]])
    # Collision: the flag is in last_obs, not in the reset observation; the pose changes.
    assert np.all(r["last_obs"][coll][:, lay.collision] == 1.0)
    assert np.all(r["obs"][:, :, lay.collision] == 0.0)
    assert np.all(np.linalg.norm(decode_pos(r["last_obs"][coll]) - r["pose"][coll][:, :2], axis=-1) > 1e-3)
    # d0 and start describe the episode the state is in.
    np.testing.assert_allclose(r["info_d0"], r["d0"])
    np.testing.assert_allclose(r["info_start"], r["start"])
    np.testing.assert_allclose(r["d0"][1:][done[1:]],
                               np.linalg.norm(r["goal"][1:][done[1:]] - r["pose"][1:][done[1:]][:, :2], axis=-1),
                               rtol=1e-5)
    np.testing.assert_array_equal(r["d0"][1:][~done[1:]], r["d0"][:-1][~done[1:]])


def test_respawn_draws_a_new_scene(rollout):
    r = rollout
    ks, iis = np.nonzero((r["static_collisions"][1:] + r["ped_collisions"][1:]) > 0)
    assert len(ks) >= 20
    changed = [not np.array_equal(r["circles"][k + 1, i], r["circles"][k, i]) for k, i in zip(ks, iis)]
    assert all(changed)
    # Without a collision, the scene stays.
    quiet = (r["static_collisions"][1:] + r["ped_collisions"][1:]) == 0
    np.testing.assert_array_equal(r["circles"][1:][quiet], r["circles"][:-1][quiet])


def test_observations_finite_and_in_range(env, rollout):
    """Default-run version of the slow 1024 x 500 test: 256 copies x 300 steps."""
    obs = np.concatenate([rollout["obs"], rollout["last_obs"]])
    assert obs.shape[-1] == env.observation_size == 11 + 40 + 5
    assert np.all(np.isfinite(obs))
    lay = env.layout
    assert np.all(np.abs(obs[..., lay.wheels]) <= 1.0 + 1e-5)
    assert np.all((obs[..., lay.lidar] >= 0.0) & (obs[..., lay.lidar] <= 1.0))
    assert np.all(np.abs(obs[..., lay.velocity]) <= 1.5) and np.all(np.abs(obs[..., lay.omega]) <= 1.0 + 1e-5)
    np.testing.assert_allclose(np.hypot(obs[..., 5], obs[..., 6]), 1.0, atol=1e-5)


@pytest.mark.slow
def test_observations_finite_1024x500(env):
    n, steps = 1024, 500
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    s = reset(jax.random.split(jax.random.PRNGKey(7), n))
    ok = bool(jnp.all(jnp.isfinite(s.obs)))
    for a in random_actions(np.random.default_rng(7), n, steps):
        s = step(s, jnp.asarray(a))
        ok &= bool(jnp.all(jnp.isfinite(s.obs)) & jnp.all(jnp.isfinite(s.info["last_obs"]))
                   & jnp.all(jnp.isfinite(s.reward)))
    assert ok


def test_relabel_reward_reproduces_env_reward(env, rollout):
    """Recompute each step's reward from last_obs, the previous state's goal and d0 (info['d0'] of step k-1)."""
    r = rollout
    last_obs = r["last_obs"][1:].reshape(-1, env.observation_size)
    goal = r["goal"][:-1].reshape(-1, 2)
    d0 = r["info_d0"][:-1].reshape(-1)
    rel, arrived = jax.jit(jax.vmap(env.relabel_reward))(last_obs, goal, d0)
    rel, arrived = np.asarray(rel), np.asarray(arrived)
    np.testing.assert_allclose(rel, r["reward"][1:].reshape(-1), atol=2e-3, rtol=1e-4)
    np.testing.assert_array_equal(arrived, r["goals"][1:].reshape(-1) > 0)
    # With the wrong d0 (the next state's, after a reset) the progress term would differ.
    wrong = np.asarray(jax.jit(jax.vmap(env.relabel_reward))(last_obs, goal, r["info_d0"][1:].reshape(-1))[0])
    done = r["done"][1:].reshape(-1) > 0
    dense_done = done & (np.abs(r["reward"][1:].reshape(-1)) < 2500)
    assert dense_done.sum() > 0 and np.any(np.abs(wrong[dense_done] - rel[dense_done]) > 1e-3)


# ------------------------------------------------------------------ vectorisation and determinism
def test_copies_draw_different_scenes_and_poses(start):
    es = jax.device_get(start.pipeline_state)
    assert len(np.unique(es.scene.circles[:, :, :2].reshape(N, -1).round(5), axis=0)) == N
    assert len(np.unique(es.scene.segments.reshape(N, -1).round(5), axis=0)) == N  # Boxes move too.
    assert len(np.unique(es.pose.round(5), axis=0)) == N
    assert len(np.unique(es.goal.round(5), axis=0)) == N
    assert len(np.unique(es.peds.pos.reshape(N, -1).round(5), axis=0)) == N
    assert len({tuple(k) for k in es.key.reshape(N, -1)}) == N


def test_same_key_same_rollout_bitwise(env, reset_fn, step_fn):
    keys = jax.random.split(jax.random.PRNGKey(42), N)
    acts = random_actions(np.random.default_rng(42), N, 12)

    def go(k):
        s = reset_fn(k)
        out = [s]
        for a in acts:
            s = step_fn(s, jnp.asarray(a))
            out.append(s)
        return out

    a, b = go(keys), go(keys)
    assert all(trees_bitwise_equal(x, y) for x, y in zip(a, b))
    c = go(jax.random.split(jax.random.PRNGKey(43), N))
    assert not np.array_equal(np.asarray(a[-1].obs), np.asarray(c[-1].obs))


def test_copies_are_independent_under_vmap(env, step_fn, start):
    """Permuting the copies permutes the results: no copy leaks into another."""
    perm = np.random.default_rng(1).permutation(N)
    a = jnp.asarray(random_actions(np.random.default_rng(1), N, 1)[0])
    s1 = step_fn(start, a)
    permute = lambda tree: jax.tree.map(lambda x: np.asarray(x)[perm], tree)  # noqa: E731 (host-side gather)
    s2 = step_fn(permute(start), a[perm])
    assert trees_bitwise_equal(permute(s1), s2)


@pytest.mark.slow  # Default-suite budget (issue 17): a second env program (golden covers step_batch).
def test_step_batch_equals_vmapped_step(env, step_fn, start):
    """The compacted auto-reset gives what vmap(step) gives, step by step, with several passes per step."""
    step_batch = jax.jit(lambda s, a: env.step_batch(s, a, chunk=3))
    t0 = jnp.asarray(np.random.default_rng(3).integers(0, env.params.episode_steps, N), jnp.int32)
    s, ends, most = hand_state(start, t=t0), 0, 0
    for a in random_actions(np.random.default_rng(3), N, 40):
        ref, got = step_fn(s, jnp.asarray(a)), step_batch(s, jnp.asarray(a))
        for x, y in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-6)
        ends += int(ref.done.sum())
        most = max(most, int(ref.done.sum()))
        s = ref
    assert ends > 30 and most > 3  # Resets happened, some steps needed more than one pass of 3 rows.


# ------------------------------------------------------------------ safety filter and social force (env B)
@pytest.fixture(scope="module")
def rollout_b(env_b, step_b, start):
    """Env B from the same start: half the copies drive straight ahead, half drive randomly, 120 steps."""
    acts = random_actions(np.random.default_rng(5), N, 120)
    for a in acts:
        a[: N // 2] = [1.0, 0.0, 0.0]
    roll, _ = run_rollout(step_b, start, acts)
    return roll


@pytest.mark.slow  # Default-suite budget (issue 17): the variant env's program; -m slow runs it.
def test_safety_filter_prevents_static_collisions(env_b, rollout_b):
    r = rollout_b
    assert r["static_collisions"].sum() == 0
    np.testing.assert_array_equal(r["overridden"], r["overrides"])
    straight = r["overrides"][1:, : N // 2].sum(0)
    assert np.mean(straight > 0) > 0.9  # Nearly every straight driver was stopped in front of something.
    # An overridden step executes zero velocity (the wheels stop too).
    lay = env_b.layout
    ov = r["overridden"] > 0
    lo = r["last_obs"][ov]
    np.testing.assert_array_equal(lo[:, lay.velocity], 0.0)
    np.testing.assert_array_equal(lo[:, lay.wheels], 0.0)
    # A straight driver that is not stopped runs at full speed (the filter does not slow it down).
    free = ~ov[1:, : N // 2] & (r["done"][1:, : N // 2] == 0)
    speed = np.linalg.norm(r["last_obs"][1:, : N // 2][free][:, lay.velocity], axis=-1)
    assert free.sum() > 1000
    np.testing.assert_allclose(speed, 1.0, atol=1e-4)


@pytest.mark.slow  # Default-suite budget (issue 17): the variant env's program; -m slow runs it.
def test_safety_filter_straight_at_a_wall(env_b, step_b, start):
    ys = jnp.linspace(1.0, 7.0, N)
    s = hand_state(start, pose=jnp.stack([jnp.full(N, 1.2), ys, jnp.full(N, np.pi)], -1),
                   scene=walls_only(start), peds=no_peds(start))
    fwd = jnp.tile(jnp.array([1.0, 0.0, 0.0]), (N, 1))
    overrides = []
    for _ in range(14):  # 1.75 m of commanded travel towards a wall 1 m away.
        s = step_b(s, fwd)
        assert not np.any(s.metrics["static_collisions"])
        overrides.append(np.asarray(s.metrics["overrides"]))
    x = np.asarray(s.pipeline_state.pose[:, 0])
    p = env_b.params
    # Stopped where one more step would come closer than robot_radius + safety_margin to the wall.
    need = p.robot_radius + p.safety_margin
    assert np.all(x >= need - 1e-4) and np.all(x <= need + p.v_max * p.dt + 1e-4)
    assert np.all(overrides[-1] == 1.0) and np.all(overrides[0] == 0.0)


@functools.cache
def _compiled_filter(**kw):
    e = make("train-crowded", safety_filter=True, **kw)
    return jax.jit(lambda es, body: e.safety_filter(es, body, kinematics.execute(body / jnp.array([0.5, 0.5, 2.0]),
                                                                                  e.params)[1]))


def _filter(es, body, **kw):
    """(executed body twist, overridden) of a train-crowded env's safety filter for a body twist (3,)."""
    b, _, over = _compiled_filter(**kw)(es, body)
    return np.asarray(b), bool(over)


def test_evade_fallback_steps_away_from_an_oncoming_pedestrian(start):
    """`safety_fallback=evade`: a pedestrian about to walk into a robot standing still makes it move away;
    "stop" (D6) sees the pedestrian's current disc as clear and lets it be walked into; a safe action
    passes unchanged; boxed in, the robot stops."""
    es0 = jax.tree.map(lambda x: x[0], start.pipeline_state)
    sc = jax.tree.map(lambda x: x[0], walls_only(start))
    peds = es0.peds.replace(pos=jnp.zeros_like(es0.peds.pos).at[0].set([4.6, 4.0]),
                            vel=jnp.zeros_like(es0.peds.vel).at[0].set([-0.6, 0.0]),
                            mask=jnp.zeros_like(es0.peds.mask).at[0].set(True))
    es = es0.replace(pose=jnp.array([4.0, 4.0, 0.3]), scene=sc, peds=peds)
    zero = jnp.zeros(3)

    def run(fallback, state, body):
        return _compiled_filter(safety_fallback=fallback)(state, body)

    b, w, over = run("stop", es, zero)
    assert not bool(over) and np.allclose(b, 0.0)  # The current disc is 0.35 m off: "safe".
    b, w, over = run("evade", es, zero)
    assert bool(over)
    world = np.asarray(kinematics.body_to_world(b, es.pose[2]))
    assert world[0] < -0.3 and np.abs(w).max() > 0  # Moves away from the pedestrian (it comes from +x).
    pred = np.asarray(kinematics.integrate(es.pose, b, 0.25)[:2])
    assert np.hypot(*(pred - np.array([4.6 - 0.15, 4.0]))) - 0.25 >= 0.25  # Clear of its predicted disc.
    # A safe action away from it is executed as it is.
    away = jnp.array([-0.5 * np.cos(0.3), 0.5 * np.sin(0.3), 0.0])  # World (-0.5, 0) in the body frame.
    b, _, over = run("evade", es, away)
    assert not bool(over) and np.allclose(b, away, atol=1e-5)
    # Boxed in by a ring of six pedestrians: no candidate is safe, so zero twist.
    ring = 4.0 + 0.48 * np.stack([np.cos(np.arange(6) * np.pi / 3), np.sin(np.arange(6) * np.pi / 3)], -1)
    boxed = es.replace(peds=peds.replace(pos=jnp.asarray(ring, jnp.float32), vel=jnp.zeros_like(peds.vel),
                                         mask=jnp.ones_like(peds.mask)))
    b, w, over = run("evade", boxed, jnp.array([0.5, 0.0, 0.0]))
    assert bool(over) and np.allclose(b, 0.0) and np.allclose(w, 0.0)


def one_ped_state(start, pos, vel, pose=(4.0, 4.0, 0.3)):
    """Copy 0 of `start` in the bare arena with one pedestrian at pos (2,) walking at vel (2,)."""
    es0 = jax.tree.map(lambda x: x[0], start.pipeline_state)
    peds = es0.peds.replace(pos=jnp.zeros_like(es0.peds.pos).at[0].set(jnp.asarray(pos)),
                            vel=jnp.zeros_like(es0.peds.vel).at[0].set(jnp.asarray(vel)),
                            mask=jnp.zeros_like(es0.peds.mask).at[0].set(True))
    return es0.replace(pose=jnp.asarray(pose, jnp.float32), scene=jax.tree.map(lambda x: x[0], walls_only(start)),
                       peds=peds)


def test_safety_horizon_acts_before_a_pedestrian_is_one_action_away(start):
    """A pedestrian 0.65 m off (rim) walking at the standing robot at 0.6 m/s comes within the margin
    (0.25 m) after 3 actions: horizons 1 and 2 let the robot stand, 3 and 4 move it away, on a twist
    that stays clear of the pedestrian's constant-velocity path for all 4 actions. 'stop' refuses a horizon."""
    es = one_ped_state(start, (4.9, 4.0), (-0.6, 0.0))
    zero = jnp.zeros(3)
    for h in (1, 2):
        b, over = _filter(es, zero, safety_fallback="evade", safety_horizon=h)
        assert not over and np.allclose(b, 0.0), h
    for h in (3, 4):
        b, over = _filter(es, zero, safety_fallback="evade", safety_horizon=h)
        assert over and np.abs(b[:2]).max() > 0.3, (h, b)
        pose = np.asarray(es.pose)
        for k in range(1, 5):
            pose = np.asarray(kinematics.integrate(jnp.asarray(pose), jnp.asarray(b), 0.25))
            rim = np.hypot(*(pose[:2] - np.array([4.9 - 0.15 * k, 4.0]))) - 0.25
            assert rim >= 0.25, (h, k, rim)
    with pytest.raises(ValueError, match=r"safety_horizon=0 is invalid: must be in \[1, 16\]"):
        make("train-crowded", safety_fallback="evade", safety_horizon=0)
    with pytest.raises(ValueError, match=r"safety_horizon=2 needs safety_fallback='evade'"):
        make("train-crowded", safety_fallback="stop", safety_horizon=2)


def np_evade(es, body, horizon, need=0.25, dt=0.25):
    """Reference 'evade' filter in numpy for a bare-arena state (robot poses from `kinematics.integrate`,
    tested on its own): (executed body twist, overridden, ambiguous, which rule decided)."""
    pos, vel, mask = (np.asarray(x, np.float64) for x in (es.peds.pos, es.peds.vel, es.peds.mask))
    lo, hi = np.asarray(es.scene.bounds[:2]) + need, np.asarray(es.scene.bounds[2:]) - need

    def score(b):  # (free, steps clear, clearance); near-ties with `need` are flagged as ambiguous.
        pose, steps, clear, run, amb = np.asarray(es.pose, np.float64), 0, np.inf, True, False
        for k in range(1, horizon + 1):
            pose = np.asarray(kinematics.integrate(jnp.asarray(pose, jnp.float32), jnp.asarray(b), dt), np.float64)
            if k == 1:
                free = bool(np.all(pose[:2] >= lo) & np.all(pose[:2] <= hi))
                clear = np_ped_clearance(pose[None, :2], pos, mask, 0.25)[0]
            clear = min(clear, np_ped_clearance(pose[None, :2], pos + vel * k * dt, mask, 0.25)[0])
            amb |= abs(clear - need) < 1e-4
            run &= clear >= need
            steps += run
        return free, steps, clear, amb

    free, steps, _, amb = score(body)
    if free and steps == horizon:
        return np.asarray(body), False, amb, "clear"
    angles = 2 * np.pi * np.arange(8) / 8
    cands = [np.asarray(body), np.zeros(3)] + [0.5 * np.array([np.cos(a), np.sin(a), 0.0]) for a in angles]
    best, best_key, case = (np.zeros(3), True), (0, -np.inf), "none qualifies"  # Stop, overridden.
    for i, b in enumerate(cands):
        f, s, c, a = score(b)
        amb |= a
        if f and s >= 1 and (s, c) > best_key:
            best, best_key, case = (b, i != 0), (s, c), ("own twist best" if i == 0 else "candidate")
    return best[0], best[1], amb, case


def test_evade_filter_matches_a_numpy_reference(start):
    """On random pedestrians around the robot and random policy twists, the filter executes what a
    numpy reference of the rule executes (horizon 1 and 4): the twist itself when it is clear for the
    whole horizon, else the candidate clear for most actions, then farthest; zero when none is."""
    rng, params = np.random.default_rng(3), make("train-crowded").params
    # A hand-found state where the policy's twist is not clear for 4 actions, but clearer than every
    # candidate: kept, and not flagged as overridden (random states rarely hit this rule).
    es = one_ped_state(start, (4.566, 4.017), (-0.599, 0.037), pose=(4.0, 4.0, 0.0))
    own = np.array([-0.4449, -0.2281, 0.0], np.float32)
    b, over = _filter(es, jnp.asarray(own), safety_fallback="evade", safety_horizon=4)
    assert np_evade(es, own, 4)[2:] == (False, "own twist best") and not over and np.allclose(b, own)
    checked, cases = 0, {(4, "own twist best")}
    for h in (1, 4):
        for _ in range(40):
            es0 = one_ped_state(start, (0.0, 0.0), (0.0, 0.0), pose=(*rng.uniform(0.5, 7.5, 2), rng.uniform(-3, 3)))
            n = int(rng.integers(1, 7))
            pos = np.asarray(es0.pose[:2]) + rng.uniform(-1.2, 1.2, (6, 2))
            es = es0.replace(peds=es0.peds.replace(pos=jnp.asarray(pos, jnp.float32),
                                                   vel=jnp.asarray(rng.uniform(-0.6, 0.6, (6, 2)), jnp.float32),
                                                   mask=jnp.arange(6) < n))
            body = jnp.asarray(kinematics.execute(jnp.asarray(rng.uniform(-1, 1, 3), jnp.float32), params)[0])
            b, over = _filter(es, body, safety_fallback="evade", safety_horizon=h)
            ref_b, ref_over, ambiguous, case = np_evade(es, np.asarray(body), h)
            if ambiguous:
                continue
            checked, cases = checked + 1, cases | {(h, case)}
            assert over == ref_over and np.allclose(b, ref_b, atol=1e-5), (h, b, ref_b, over, ref_over)
    assert checked >= 70
    # Every rule was exercised: executed as it is, replaced, and (horizon 4) kept as the best there is.
    assert {(1, "clear"), (1, "candidate"), (4, "clear"), (4, "candidate"), (4, "own twist best")} <= cases, cases


@pytest.mark.slow  # Default-suite budget (issue 17): the variant env's program; -m slow runs it.
def test_social_force_keeps_pedestrians_in_bounds(env_b, rollout_b):
    r, p = rollout_b, env_b.params
    assert p.ped_model == "social_force"
    assert np.all(np.isfinite(r["peds_pos"])) and np.all(np.isfinite(r["obs"]))
    m, q = r["peds_mask"], r["peds_pos"]
    assert np.all(m.sum(-1) == 6)
    assert np.all(np.all((q >= p.ped_radius - 1e-5) & (q <= 8.0 - p.ped_radius + 1e-5), -1) | ~m)
    c = static_clear(r, q)
    assert np.all((c >= p.ped_radius - 1e-4) | ~m), c[m].min()
    moved = np.linalg.norm(q[1:] - q[:-1], axis=-1)
    assert np.mean(moved > 0.01) > 0.5


@pytest.mark.slow  # Default-suite budget (issue 17): the variant env's program; -m slow runs it.
def test_social_force_differs_from_random_walk(env, env_b, step_fn, step_b, start):
    """Two pedestrians 0.4 m apart repel under social force; under random walk they ignore each other."""
    es = start.pipeline_state
    pos = es.peds.pos.at[:, 0].set(jnp.array([2.0, 7.0])).at[:, 1].set(jnp.array([2.4, 7.0]))
    # Both walk +x side by side at 0.3 m/s (waypoint reached: heading 0), without heading noise.
    peds = es.peds.replace(pos=pos, mask=jnp.zeros_like(es.peds.mask).at[:, :2].set(True),
                           waypoint=pos, vel=jnp.zeros_like(es.peds.vel), pref_speed=jnp.full_like(es.peds.pref_speed, 0.3))
    scen = es.scenario.replace(ped_heading_noise=jnp.zeros_like(es.scenario.ped_heading_noise))
    s0 = hand_state(start, peds=peds, scenario=scen, pose=jnp.tile(jnp.array([6.0, 2.0, 0.0]), (N, 1)),
                    scene=walls_only(start))
    gap = lambda s: np.linalg.norm(np.asarray(s.pipeline_state.peds.pos[:, 0] - s.pipeline_state.peds.pos[:, 1]), axis=-1)  # noqa: E731
    rw = step_fn(s0, zeros_action(env))
    sf = step_b(s0, zeros_action(env_b))
    np.testing.assert_allclose(gap(rw), 0.4, atol=1e-5)
    np.testing.assert_allclose(rw.pipeline_state.peds.pos[:, 0, 0], 2.0 + 0.3 * env.params.dt, atol=1e-5)
    assert np.all(gap(sf) > 0.45)


def test_social_force_repels_from_walls_and_robot():
    """Static and robot repulsion of the social-force model (a pedestrian with no wish to move is pushed)."""
    from otd3_jax.env import pedestrians
    from otd3_jax.env.scene import arena_walls, make_scene
    from otd3_jax.env.types import Pedestrians

    sc = make_scene(segments=arena_walls(8.0, 8.0), bounds=(0.0, 0.0, 8.0, 8.0))
    pos = jnp.array([[0.4, 4.0], [4.0, 4.0]])  # Near the x = 0 wall; next to the robot at (4.5, 4).
    peds = Pedestrians(pos=pos, vel=jnp.zeros((2, 2)), waypoint=pos, pref_speed=jnp.full(2, 0.5),
                       timer=jnp.full(2, 5.0), mask=jnp.ones(2, bool))

    @jax.jit
    def push():
        move = lambda m: pedestrians.move(peds, jnp.zeros((2, 2)), sc, jnp.array([4.5, 4.0]), 0.2, 0.25, 0.05, m)[0].pos  # noqa: E731
        return move("social_force"), move("random_walk")

    sf, rw = push()
    np.testing.assert_allclose(rw, pos)  # Random walk with zero preferred velocity stands still.
    assert float(sf[0, 0]) > 0.4 + 1e-4 and abs(float(sf[0, 1]) - 4.0) < 1e-5  # Away from the wall.
    assert float(sf[1, 0]) < 4.0 - 1e-4 and abs(float(sf[1, 1]) - 4.0) < 1e-5  # Away from the robot.


# ------------------------------------------------------------------ reward and observation (pure parts)
def test_reward_analytic_terms():
    c = RewardCoefs()
    pose = jnp.array([0.0, 0.0, 0.0])
    goal = jnp.array([2.0, 0.0])
    kw = dict(coefs=c, robot_radius=0.2, v_max=0.5, goal_radius=0.3)
    no = jnp.array(False)
    # Facing the goal at full speed, at the episode start, far from obstacles: only the step cost.
    r, arr = reward.reward(pose, jnp.array([0.5, 0.0, 0.0]), 3.0, goal, 2.0, no, **kw)
    assert float(r) == pytest.approx(-1.0, abs=1e-5) and not bool(arr)
    # Goal behind, standing still, turning at 1 rad/s, half way there, near an obstacle.
    r, _ = reward.reward(jnp.array([1.0, 0.0, np.pi]), jnp.array([0.0, 0.0, 1.0]), 0.35, goal, 2.0, no, **kw)
    expected = -np.pi - 1.0 + (2 * 2.0 / 3.0 - 1.0) - 20.0 - 4.84 - 1.0
    assert float(r) == pytest.approx(expected, abs=1e-4)
    # Terminal cases; collision wins over arrival.
    r, arr = reward.reward(jnp.array([1.9, 0.0, 0.0]), jnp.zeros(3), 3.0, goal, 2.0, no, **kw)
    assert float(r) == 2500.0 and bool(arr)
    r, arr = reward.reward(jnp.array([1.9, 0.0, 0.0]), jnp.zeros(3), 3.0, goal, 2.0, jnp.array(True), **kw)
    assert float(r) == -2500.0 and not bool(arr)
    # Coefficients are data.
    r, _ = reward.reward(pose, jnp.array([0.5, 0.0, 0.0]), 3.0, goal, 2.0, no, **{**kw, "coefs": c.replace(step=jnp.float32(3.0))})
    assert float(r) == pytest.approx(-3.0, abs=1e-5)


def test_observation_layout_and_relabel(env, start):
    p, lay = env.params, env.layout
    es = jax.tree.map(lambda x: x[0], start.pipeline_state)
    obs = np.asarray(start.obs[0])
    assert obs.shape == (lay.size,) and lay.size == env.observation_size
    np.testing.assert_allclose(obs[lay.position] * POS_SCALE, es.pose[:2], atol=1e-5)
    np.testing.assert_allclose(obs[lay.heading], [np.cos(es.pose[2]), np.sin(es.pose[2])], atol=1e-6)
    np.testing.assert_allclose(obs[lay.lidar] * p.max_range, np.asarray(es.lidar).reshape(40, 9).min(-1), atol=1e-5)
    np.testing.assert_allclose(decode_goal(obs, env), es.goal, atol=1e-5)
    np.testing.assert_allclose(obs[lay.goal_block][2] * POS_SCALE, np.linalg.norm(es.goal - es.pose[:2]), rtol=1e-5)
    e = float(reward.goal_bearing(es.pose, es.goal))
    np.testing.assert_allclose(obs[lay.goal_block][3:], [np.cos(e), np.sin(e)], atol=1e-5)
    # Relabelling with the own goal is the identity; with another goal only the goal block changes.
    relabel = jax.jit(lambda o, g: observation.relabel(o, g, p))
    np.testing.assert_allclose(relabel(jnp.asarray(obs), es.goal), obs, atol=1e-5)
    other = relabel(jnp.asarray(obs), es.goal + 1.0)
    np.testing.assert_array_equal(np.asarray(other)[: lay.goal_block.start], obs[: lay.goal_block.start])
    np.testing.assert_allclose(decode_goal(np.asarray(other), env), es.goal + 1.0, atol=1e-5)
    np.testing.assert_allclose(observation.achieved_goal(jnp.asarray(obs)), es.pose[:2], atol=1e-5)


@pytest.mark.parametrize("path_hint", [False, True])
def test_egocentric_view_is_invariant_under_a_rigid_motion_of_the_world(path_hint):
    """Rotating and translating pose, goal and velocity together (the lidar and the hint are robot
    frame) changes the observation but not its egocentric view; the view's velocity is body frame."""
    p = make("train-static", num_beams=36, obs_bins=12, lidar_history=1, path_hint=path_hint).params
    lay = observation.ObsLayout.of(p)
    rng = np.random.default_rng(0)
    ranges = jnp.asarray(rng.uniform(0.3, 3.5, 36), jnp.float32)
    history = jnp.asarray(rng.uniform(0.3, 3.5, (1, 12)), jnp.float32)
    wheels = jnp.asarray([1.0, -2.0, 3.0])
    guide = jnp.asarray([0.6, 0.8, 0.31]) if path_hint else None
    pose, goal = jnp.asarray([1.0, 2.0, 0.3]), jnp.asarray([4.0, 1.0])
    twist = jnp.asarray([0.3, -0.2, 0.7])
    a, t = 1.1, jnp.asarray([2.5, -1.5])
    R = jnp.asarray([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]], jnp.float32)
    pose2 = jnp.concatenate([R @ pose[:2] + t, pose[2:] + a])
    twist2 = jnp.concatenate([R @ twist[:2], twist[2:]])
    obs = [observation.observe(q, w, wheels, jnp.asarray(False), ranges, g, p, history=history, guide=guide)
           for q, w, g in ((pose, twist, goal), (pose2, twist2, R @ goal + t))]
    views = [np.asarray(observation.egocentric(o, lay)) for o in obs]
    assert views[0].shape == (lay.egocentric_size,) == (lay.size - 6,)
    assert np.abs(np.asarray(obs[0]) - np.asarray(obs[1])).max() > 0.1
    np.testing.assert_allclose(views[0], views[1], atol=1e-5)
    c, s = np.cos(0.3), np.sin(0.3)
    np.testing.assert_allclose(views[0][:2] * p.v_max, [c * 0.3 - s * 0.2, -s * 0.3 - c * 0.2], atol=1e-6)
    np.testing.assert_allclose(views[0][2:], np.asarray(obs[0])[np.r_[4, 7:lay.goal_block.start,
                                                                     lay.goal_block.start + 2:lay.size]], atol=0)


def test_pure_functions_under_jit_vmap(env, start):
    p, c = env.params, env.coefs
    B = 16
    es = jax.tree.map(lambda x: x[:B], start.pipeline_state)
    goals = es.goal[::-1]
    d0 = jnp.linalg.norm(goals - es.pose[:, :2], axis=-1)

    def pure(e, g, d, a):  # One program for every pure function, each vmapped.
        obs = observation.observe(e.pose, e.twist, e.wheel_speeds, e.collided, e.lidar, e.goal, p)
        rel = observation.relabel(obs, g, p)
        rr = observation.relabel_reward(rel, g, d, p, c)
        direct = reward.reward(e.pose, e.twist, jnp.min(e.lidar), g, d, e.collided, c, p.robot_radius, p.v_max,
                               p.goal_radius)
        body, wheels = kinematics.execute(a, p)
        return obs, rel, rr, direct, kinematics.integrate(e.pose, body, p.dt), wheels

    acts = jnp.linspace(-1.0, 1.0, B * 3).reshape(B, 3)
    obs, rel, (rr, ra), (direct, da), poses, wheels = jax.jit(jax.vmap(pure))(es, goals, d0, acts)
    np.testing.assert_allclose(obs, start.obs[:B], atol=1e-6)
    np.testing.assert_allclose(decode_goal(np.asarray(rel), env), goals, atol=1e-5)
    np.testing.assert_allclose(rr, direct, atol=1e-4)
    np.testing.assert_array_equal(ra, da)
    assert poses.shape == (B, 3) and wheels.shape == (B, 3)
    assert np.all(np.abs(np.asarray(wheels)) <= kinematics.wheel_limit(p) * (1 + 1e-5))


def test_sample_goal_and_pose_under_jit_vmap(env, start):
    """The samplers on the reset's scenes and pedestrians (one program for both, vmapped over copies)."""
    p = env.params
    es = start.pipeline_state
    keys = jax.random.split(jax.random.PRNGKey(2), 2 * N).reshape(N, 2, 2)

    def draw(k, scene, peds):
        pose = sample_pose(k[0], scene, peds, p)
        return pose, sample_goal(k[1], scene, pose[:2], p)

    poses, goals = jax.device_get(jax.jit(jax.vmap(draw))(keys, es.scene, es.peds))
    sc, peds = jax.device_get((es.scene, es.peds))
    geom = (sc.segments, sc.segment_mask, sc.circles, sc.circle_mask, sc.boxes, sc.box_mask)
    assert poses.shape == (N, 3) and goals.shape == (N, 2)
    assert len(np.unique(poses.round(5), axis=0)) == N
    assert np.all(poses[:, 2] >= -np.pi) and np.all(poses[:, 2] < np.pi)
    pose_clear = np_static_clearance(poses[:, None, :2], *geom)[:, 0]
    ped_clear = np_ped_clearance(poses[:, None, :2], peds.pos, peds.mask, p.ped_radius)[:, 0]
    need = p.robot_radius + 0.3  # sample_pose's clearance to static geometry and pedestrians.
    assert np.mean(np.minimum(pose_clear, ped_clear) >= need - 1e-4) >= 0.99
    assert np.all(pose_clear >= p.robot_radius)  # Never spawned touching static geometry.
    assert np.all((poses[:, :2] >= need - 1e-4) & (poses[:, :2] <= 8.0 - need + 1e-4))
    dist = np.linalg.norm(goals - poses[:, :2], axis=-1)
    goal_clear = np_static_clearance(goals[:, None], *geom)[:, 0]
    ok = ((dist >= p.goal_min_dist - 1e-4) & (dist <= p.goal_max_dist + 1e-4)
          & (goal_clear >= p.goal_clearance - 1e-4)
          & np.all((goals >= p.goal_clearance - 1e-4) & (goals <= 8.0 - p.goal_clearance + 1e-4), -1))
    assert ok.mean() >= 0.97, ok.mean()
    assert np.all((goals >= 0.0) & (goals <= 8.0))


def test_reset_and_step_shapes(env, start, step_fn):
    assert start.obs.shape == (N, env.observation_size) and start.obs.dtype == jnp.float32
    assert start.reward.shape == (N,) and start.done.shape == (N,)
    assert set(start.metrics) == set(METRIC_KEYS)
    assert set(start.info) >= {"truncation", "last_obs", "overridden", "d0", "start"}
    s1 = step_fn(start, zeros_action(env))
    assert jax.tree.map(lambda x: (x.shape, x.dtype), s1) == jax.tree.map(lambda x: (x.shape, x.dtype), start)


@pytest.mark.slow  # Default-suite budget (issue 17): an env of its own; -m slow runs it.
def test_lidar_history_observes_the_previous_scans():
    """lidar_history=2: the observation carries the two previous pooled scans, newest first; a
    respawn starts a fresh history (its own scan repeated); the goal block stays last."""
    e = make("train-crowded", share_with=("train-crowded",), lidar_history=2, num_beams=36, obs_bins=12)
    lay = e.layout
    assert lay.lidar_history == slice(23, 47) and lay.goal_block == slice(47, 52) and e.observation_size == 52
    n = 64
    st = jax.jit(jax.vmap(e.reset))(jax.random.split(jax.random.PRNGKey(2), n))
    step = jax.jit(jax.vmap(e.step))
    o = np.asarray(st.obs)
    np.testing.assert_array_equal(o[:, 23:35], o[:, lay.lidar])  # Reset: history = the first scan.
    acts = random_actions(np.random.default_rng(1), n, 60)
    prev, prev_hist = o[:, lay.lidar], o[:, lay.lidar_history]
    respawns = 0
    for a in acts:
        st = step(st, jnp.asarray(a))
        o, lo = np.asarray(st.obs), np.asarray(st.info["last_obs"])
        col = (np.asarray(st.metrics["static_collisions"]) + np.asarray(st.metrics["ped_collisions"])) > 0
        ok = ~col
        np.testing.assert_array_equal(o[ok, 23:35], prev[ok])  # Newest history frame = last step's scan.
        np.testing.assert_array_equal(o[ok, 35:47], prev_hist[ok, :12])
        np.testing.assert_array_equal(lo[ok, lay.lidar_history], o[ok, lay.lidar_history])
        np.testing.assert_array_equal(o[col, 23:35], o[col, lay.lidar])
        np.testing.assert_array_equal(o[col, 35:47], o[col, lay.lidar])
        respawns += col.sum()
        prev, prev_hist = o[:, lay.lidar], o[:, lay.lidar_history]
    assert respawns > 0
    # The reward recomputed from the observation still uses the current scan only.
    r, _ = e.relabel_reward(jnp.asarray(lo), jnp.asarray(o[:, lay.goal_block][:, :2] * POS_SCALE),
                            st.info["d0"])
    assert np.all(np.isfinite(np.asarray(r)))
