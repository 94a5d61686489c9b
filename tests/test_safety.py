"""The scan-only safety filter (`otd3_jax.env.safety`, docs/method.md D6, D13) and realistic sensors (D14).

The scan filter's arguments are the scan history, the twist and the odometry: the tests show that
the pedestrians' true state cannot change a decision, that a pedestrian walking at the robot is seen
in the scans and evaded before contact, that a wall ahead is stopped for, and that the env's batched
step stays `vmap(step)` bit for bit with the scan filter and realistic sensors on.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import trees_bitwise_equal
from otd3_jax.env import kinematics, lidar, make, safety, sensors
from otd3_jax.env.scene import make_scene
from otd3_jax.env.types import EnvParams

SCAN = dict(safety_filter=True, safety_source="scan", safety_fallback="evade", safety_horizon=4)
ARENA = [(0, 0, 8, 0), (8, 0, 8, 8), (8, 8, 0, 8), (0, 8, 0, 0)]


def wheels_of(body, p):
    """Wheel speeds (3,) of an executable body twist (3,)."""
    return kinematics.inverse_kinematics(body, p)


def bare_scene(p: EnvParams, circles=()):
    """The 8 m x 8 m arena's walls (and discs), in p's padded shapes."""
    sc = make_scene(circles=circles, segments=ARENA, bounds=(0, 0, 8, 8), max_segments=p.max_segments,
                    max_circles=p.max_circles)
    return sc.replace(arena_walls=True, boxes=jnp.zeros((p.max_boxes, 4)), box_mask=jnp.zeros((p.max_boxes,), bool))


@pytest.fixture(scope="module")
def scan_env():
    return make("train-crowded", **SCAN)


@pytest.fixture(scope="module")
def scan_step(scan_env):
    return jax.jit(jax.vmap(scan_env.step))


@pytest.fixture(scope="module")
def scan_start(scan_env):
    return jax.jit(jax.vmap(scan_env.reset))(jax.random.split(jax.random.PRNGKey(0), 8))


def rescanned(env, es):
    """es (one copy) with its scan taken again in its own scene, and the previous scan the same."""
    p = env.params
    r = lidar.scan(es.scene, es.pose[:2], es.pose[2], p.num_beams, p.max_range, es.peds, p.ped_radius)
    return es.replace(lidar=r, scan_prev=r, pose_prev=es.pose)


# ------------------------------------------------------------------ structure: nothing but the sensors
def test_scan_filter_takes_only_scans_twist_and_odometry():
    args = list(inspect.signature(safety.scan_clearance).parameters)
    # lead: a twist the robot commanded itself (the pending action, `escape_features`).
    assert args == ["ranges", "prev_ranges", "pose", "prev_pose", "bodies", "params", "lead"]
    assert list(inspect.signature(safety.scan_filter).parameters) == [
        "ranges", "prev_ranges", "pose", "prev_pose", "body", "wheels", "params"]


@pytest.mark.parametrize("motion", ["rate", "segments"])
def test_moving_pedestrians_without_changing_the_scans_changes_no_decision(scan_start, motion):
    """The scan filter's decisions on 8 states x 6 twists are bitwise the same when every pedestrian is
    moved (or removed) and the scans are kept; the oracle's change (so the check can fail)."""
    env_scan = make("train-crowded", **SCAN, scan_motion=motion)
    env_oracle = make("train-crowded", **{**SCAN, "safety_source": "oracle"})
    filt = {n: jax.jit(jax.vmap(lambda es, b, e=e: e._filter(es, b, wheels_of(b, e.params)), in_axes=(None, 0)))
            for n, e in (("scan", env_scan), ("oracle", env_oracle))}
    rng = np.random.default_rng(0)
    bodies = jnp.asarray(rng.uniform(-1, 1, (6, 3)) * [0.3, 0.3, 1.0], jnp.float32)
    oracle_changed = 0
    for i in range(8):
        es = jax.tree.map(lambda x: x[i], scan_start.pipeline_state)
        # Pedestrians right next to the robot: the oracle sees them, the scans taken before do not.
        near = es.pose[:2] + jnp.asarray(rng.uniform(-0.6, 0.6, es.peds.pos.shape), jnp.float32)
        moved = es.replace(peds=es.peds.replace(pos=near, vel=jnp.asarray(rng.uniform(-1, 1, near.shape), jnp.float32),
                                                mask=jnp.ones_like(es.peds.mask)))
        gone = es.replace(peds=es.peds.replace(mask=jnp.zeros_like(es.peds.mask)))
        ref = filt["scan"](es, bodies)
        assert trees_bitwise_equal(ref, filt["scan"](moved, bodies))
        assert trees_bitwise_equal(ref, filt["scan"](gone, bodies))
        oracle_changed += not trees_bitwise_equal(filt["oracle"](es, bodies), filt["oracle"](moved, bodies))
    assert oracle_changed >= 4


# ------------------------------------------------------------------ behaviour, on the filter itself
@functools.lru_cache(maxsize=None)
def _ped_slots():
    """eval-2's pedestrian slots, from one reset: the scans below place the first of them by hand."""
    return make("eval-2").reset(jax.random.PRNGKey(0)).pipeline_state.peds


def _ped_scanner(p, scene, pose):
    """A jitted x -> the ideal scan (num_beams,) from `pose` (3,) in `scene` with one pedestrian standing
    at (x, 4.0): one program for every x (scanned eagerly, op by op, each scan took seconds)."""
    peds = _ped_slots()

    @jax.jit
    def scan(x):
        at = peds.replace(pos=jnp.zeros_like(peds.pos).at[0].set(jnp.stack([x, jnp.float32(4.0)])),
                          mask=jnp.arange(peds.mask.shape[0]) < 1)
        return lidar.scan(scene, pose[:2], pose[2], p.num_beams, p.max_range, at, p.ped_radius)

    return lambda x: scan(jnp.float32(x))


def test_scan_filter_evades_a_pedestrian_seen_walking_in_two_scans():
    """A pedestrian 1 m (rim) off is let be while it stands, and evaded, away from it, once two scans show it
    walking at the robot at 0.6 m/s and 0.5 m off (it would reach the margin within the 4-action horizon)."""
    p = make("eval-2", **SCAN).params
    scene = bare_scene(p)
    pose = jnp.array([4.0, 4.0, 0.3])

    scan_with_ped = _ped_scanner(p, scene, pose)
    f = jax.jit(lambda r, rp, b: safety.scan_filter(r, rp, pose, pose, b, wheels_of(b, p), p))
    zero = jnp.zeros(3)
    b, _, over, _ = f(scan_with_ped(5.45), scan_with_ped(5.45), zero)
    assert not bool(over) and np.allclose(b, 0.0)  # Standing still 1.2 m away: nothing moves.
    b, _, over, _ = f(scan_with_ped(5.45), scan_with_ped(5.6), zero)
    assert not bool(over)  # Walking at it, but 1.2 m off: clear for 1 s.
    b, _, over, _ = f(scan_with_ped(4.75), scan_with_ped(4.75), zero)
    assert not bool(over)  # 0.5 m off, standing.
    b, _, over, _ = f(scan_with_ped(4.75), scan_with_ped(4.9), zero)
    assert bool(over)
    world = np.asarray(kinematics.body_to_world(b, pose[2]))
    assert world[0] < -0.3  # Away from it (it comes from +x).


@pytest.mark.parametrize("fallback", ["stop", "evade"])
def test_scan_filter_stops_for_a_wall_ahead(fallback):
    """Driving at 0.5 m/s straight at a wall: passed while the pose after dt keeps robot_radius +
    safety_margin (0.25 m) from the returns, replaced once it would not ("stop": by zero), to 1 mm."""
    p = make("eval-2", safety_filter=True, safety_source="scan", safety_fallback=fallback).params
    scene = bare_scene(p)
    body = jnp.array([0.5, 0.0, 0.0])

    @jax.jit  # One program for the 49 poses (scanned eagerly, op by op, they took ~40 s).
    def f(q):
        r = lidar.scan(scene, q[:2], q[2], p.num_beams, p.max_range)
        return safety.scan_filter(r, r, q, q, body, wheels_of(body, p), p)

    for x in np.linspace(0.3, 1.5, 49):
        q = jnp.array([x, 3.0, np.pi])  # Heading -x, at the wall x = 0.
        b, w, over, _ = f(q)
        after = x - 0.5 * p.dt
        if after >= 0.25 + 1e-3:
            assert not bool(over) and np.allclose(b, body), x
        elif after < 0.25 - 1e-3:
            assert bool(over), x
            if fallback == "stop":
                assert np.allclose(b, 0.0) and np.allclose(w, 0.0)
            else:  # Evade: never towards the wall.
                assert np.asarray(kinematics.body_to_world(b, q[2]))[0] >= -1e-6, (x, b)


def test_spurious_short_return_is_unconfirmed_for_one_scan():
    """A single short return in front of a standing robot, absent from the previous scan, is ignored;
    seen in both scans (a real object), it stops the robot."""
    p = make("eval-2", safety_filter=True, safety_source="scan").params
    q = jnp.array([4.0, 4.0, 0.0])
    r = lidar.scan(bare_scene(p), q[:2], q[2], p.num_beams, p.max_range)
    spur = r.at[0].set(0.3)  # Straight ahead, 0.3 m: the pose after dt (0.125 m on) would be 0.175 m from it.
    body = jnp.array([0.5, 0.0, 0.0])
    f = jax.jit(lambda r_, rp: safety.scan_filter(r_, rp, q, q, body, wheels_of(body, p), p)[2])
    assert not bool(f(spur, r)) and bool(f(spur, spur)) and not bool(f(r, r))


def test_spurious_returns_and_a_dropped_beam_are_no_motion():
    """A static scene read twice: one or two spurious short returns within the gate in a sector of the
    current scan, or the sector's nearest beam dropped from the previous scan, give no closing rate
    (a sector's nearest return alone read them as closing at up to 2.4 m/s); the same sector moved
    0.15 m nearer in all its beams (a walker) does."""
    p = make("eval-2", sensors="realistic", **SCAN).params
    q = jnp.array([4.0, 4.0, 0.0])
    r = lidar.scan(bare_scene(p, circles=[(5.15, 4.0, 0.25)]), q[:2], q[2], p.num_beams, p.max_range)
    motion = jax.jit(lambda now, before: safety.scan_motion(now, before, q, q, p)[0])
    assert float(jnp.min(motion(r, r))) == 0.0
    assert float(r[2]) < 1.0 and float(r[20]) == p.max_range  # Beam 2 sees the disc; beam 20 sees nothing.
    one = r.at[2].add(-0.3)
    assert float(jnp.min(motion(one, r))) == 0.0
    assert float(jnp.min(motion(one.at[4].add(-0.2), r))) == 0.0
    assert float(jnp.min(motion(r.at[20].set(2.0), r))) == 0.0  # A spurious return where nothing was.
    nearest = int(jnp.argmin(r[:9]))
    assert float(jnp.min(motion(r, r.at[nearest].set(p.max_range)))) == 0.0
    walker = r.at[:9].add(-0.15)  # Sector 0 (beams 0-8) 0.15 m nearer in one scan (0.25 s): 0.6 m/s.
    np.testing.assert_allclose(np.asarray(motion(walker, r))[:9], -0.6, atol=1e-4)


def realistic_readings(r: jax.Array, p: EnvParams, n: int, offset: int) -> jax.Array:
    """n independent realistic readings (n, num_beams) of the true scan r (nominal levels, seeds offset.. offset + n)."""
    levels = jnp.asarray(sensors.NOMINAL)
    return jax.vmap(lambda s: sensors.corrupt_scan(r, s, levels, p.max_range))(jnp.arange(n, dtype=jnp.uint32) + offset)


def test_realistic_noise_alone_on_a_static_scene_triggers_no_override():
    """A standing robot 0.9 m from a disc, 200 pairs of realistic readings of the same static scene:
    neither standing still nor creeping sideways at 0.3 m/s is ever overridden (before the deadband
    and the three-nearest rate, 22 and 19 of the 200 were, measured 2026-12-18)."""
    p = make("eval-2", sensors="realistic", **SCAN).params
    q = jnp.array([4.0, 4.0, 0.0])
    r = lidar.scan(bare_scene(p, circles=[(5.15, 4.0, 0.25)]), q[:2], q[2], p.num_beams, p.max_range)
    now, prev = realistic_readings(r, p, 200, 0), realistic_readings(r, p, 200, 100_000)
    for body in (jnp.zeros(3), jnp.array([0.0, 0.3, 0.0])):
        over = jax.jit(jax.vmap(lambda a, b: safety.scan_filter(a, b, q, q, body, wheels_of(body, p), p)[2]))(now, prev)
        assert int(over.sum()) == 0, body


def test_pedestrian_walking_at_the_robot_is_evaded_with_realistic_sensors():
    """As in the two-scan test above, through 20 realistic readings each: a pedestrian 0.5 m off
    walking at the robot at 0.6 m/s is acted on in every one, clear of its path in 19; standing there, never."""
    p = make("eval-2", sensors="realistic", **SCAN).params
    scene = bare_scene(p)
    pose = jnp.array([4.0, 4.0, 0.3])

    scan_with_ped = _ped_scanner(p, scene, pose)
    zero = jnp.zeros(3)
    f = jax.jit(jax.vmap(lambda r, rp: safety.scan_filter(r, rp, pose, pose, zero, zero, p)))
    near, before = realistic_readings(scan_with_ped(4.75), p, 20, 0), realistic_readings(scan_with_ped(4.9), p, 20, 500)
    _, _, over, _ = f(near, realistic_readings(scan_with_ped(4.75), p, 20, 500))
    assert int(over.sum()) == 0
    b, _, over, _ = f(near, before)
    assert bool(jnp.all(over))
    world = np.asarray(jax.vmap(lambda x: kinematics.body_to_world(x, pose[2]))(b))[:, :2]
    # Clear of where the walker (centre 4.75 m, -0.6 m/s in x) really goes over the 1 s horizon: back,
    # or aside (segment motion knows its velocity, so a step aside is safe; the range rate backed away).
    t = np.arange(1, p.safety_horizon + 1)[:, None, None] * p.dt
    gap = np.linalg.norm(np.asarray(pose[:2]) + world[None] * t - np.stack([4.75 - 0.6 * t[..., 0], 4.0 + 0 * t[..., 0]], -1), axis=-1)
    # 19 of the 20 readings (2026-12-18, scan_motion=both; 20 with the range rate alone): in one, the
    # noisy segment velocity predicts the walker into every candidate within the first action and the
    # filter stops instead (a known limit, docs/method.md D6).
    clear = np.all(gap - p.ped_radius - p.robot_radius > 0.0, axis=0)
    assert clear.sum() >= 19, (gap.min(axis=0), b)
    assert np.allclose(b[~clear], 0.0)


@pytest.mark.parametrize("motion", ["rate", "both"])
def test_scan_filter_under_jit_vmap(scan_env, scan_start, motion):
    p = dataclasses.replace(scan_env.params, scan_motion=motion)
    es = scan_start.pipeline_state
    bodies = jnp.asarray(np.random.default_rng(1).uniform(-0.5, 0.5, (8, 3)), jnp.float32)
    wheels = jax.vmap(lambda b: wheels_of(b, p))(bodies)
    fn = lambda r, rp, q, qp, b, w: safety.scan_filter(r, rp, q, qp, b, w, p)  # noqa: E731
    batched = jax.jit(jax.vmap(fn))(es.lidar, es.scan_prev, es.pose, es.pose_prev, bodies, wheels)
    for i in range(8):
        one = fn(es.lidar[i], es.scan_prev[i], es.pose[i], es.pose_prev[i], bodies[i], wheels[i])
        for x, y in zip(one, batched):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y[i]), atol=1e-6)


# ------------------------------------------------------------------ segment motion (scan_motion segments | both)
def scan_of_discs(p: EnvParams, pose: jax.Array, discs) -> jax.Array:
    """The ideal scan (num_beams,) from pose (3,) of the bare arena with discs [(x, y, radius), ...]."""
    return lidar.scan(bare_scene(p, circles=discs), pose[:2], pose[2], p.num_beams, p.max_range)


def test_pedestrian_crossing_in_front_is_predicted_and_avoided():
    """A walker crossing 0.6 m ahead of a robot driving at 0.5 m/s, at 0.8 m/s across its path (a bearing
    of 56 degrees, mostly tangential): it would touch the robot within the 1 s horizon. The range rate
    lets the twist pass; segment motion reads the walker's velocity to 0.1 m/s, overrides, and the twist
    it executes keeps clear of where the walker really goes, as does standing still."""
    pose = jnp.array([4.0, 4.0, 0.0])
    body = jnp.array([0.5, 0.0, 0.0])
    now, vel = np.array([4.6, 4.9]), np.array([0.0, -0.8])
    params = {m: make("eval-2", **SCAN, scan_motion=m).params for m in ("rate", "segments", "both")}
    p = params["rate"]
    r, rp = scan_of_discs(p, pose, [(*now, 0.25)]), scan_of_discs(p, pose, [(*(now - vel * p.dt), 0.25)])
    v, assoc = safety.segment_motion(r, rp, pose, pose, params["segments"])
    on = np.asarray(assoc)
    assert on.sum() >= 8  # The walker's returns, and nothing else (the walls are beyond the lidar's range).
    np.testing.assert_allclose(np.asarray(v)[on], np.broadcast_to(vel, (on.sum(), 2)), atol=0.1)
    t = np.arange(1, p.safety_horizon + 1) * p.dt

    def rim_gap(twist_world):  # Smallest distance over the horizon between the robot and the walker's rim.
        return min(np.hypot(*(pose[:2] + twist_world * k - (now + vel * k))) for k in t) - p.ped_radius - p.robot_radius

    assert rim_gap(np.array([0.5, 0.0])) < 0.0  # Driving on, it is hit.
    for m, q in params.items():
        b, _, over, _ = safety.scan_filter(r, rp, pose, pose, body, wheels_of(body, q), q)
        if m == "rate":
            assert not bool(over)  # Its closing rate along the beams is too small to see it coming.
            continue
        assert bool(over), m
        assert rim_gap(np.asarray(kinematics.body_to_world(b, pose[2]))[:2]) > 0.0, (m, b)
        _, _, still, _ = safety.scan_filter(r, r, pose, pose, body, wheels_of(body, q), q)
        assert not bool(still)  # Standing there, it is no danger to the twist: the override is the motion's.


@pytest.mark.parametrize("sensors_,occluded", [("ideal", False), ("realistic", False), ("realistic", True)])
def test_static_walls_and_a_post_are_not_read_as_moving(sensors_, occluded):
    """A robot driving and turning past the arena's corner and a 0.2 m post, 20 pairs of scans taken
    0.125 m and 0.1 rad apart (realistic: each reading noisy, with dropped and spurious beams): no return
    gets a velocity, although the walls' returns slide along them and the post is a small segment (and,
    with env.scan_occluded_segments, the wall pieces the post cuts out may move)."""
    p = dataclasses.replace(make("eval-2", **SCAN, sensors=sensors_, scan_motion="segments").params,
                            scan_centroid_deadband=occluded, scan_occluded_segments=occluded)
    rng = np.random.default_rng(0)

    @jax.jit  # One program for the 20 pairs (run eagerly, op by op, they took ~40 s).
    def pair(q0, q1, i):
        r0, r1 = scan_of_discs(p, q0, [(2.4, 2.2, 0.1)]), scan_of_discs(p, q1, [(2.4, 2.2, 0.1)])
        if sensors_ == "realistic":
            r0, r1 = realistic_readings(r0, p, 1, 2 * i)[0], realistic_readings(r1, p, 1, 2 * i + 1)[0]
        v, _ = safety.segment_motion(r1, r0, q1, q0, p)
        return jnp.any(v != 0.0), jnp.sum(safety.segments(r1, q1, p)[3])

    moved, candidates = 0, 0
    for i in range(20):
        q0 = jnp.asarray([rng.uniform(0.8, 1.6), rng.uniform(0.8, 1.6), rng.uniform(-np.pi, np.pi)], jnp.float32)
        q1 = q0 + jnp.asarray([0.125 * np.cos(q0[2]), 0.125 * np.sin(q0[2]), 0.1], jnp.float32)
        m, c = pair(q0, q1, jnp.uint32(i))
        moved += int(m)
        candidates += int(c)
    assert moved == 0
    assert candidates >= 20  # The post is a candidate (it could have moved), so the check can fail.


def test_spurious_returns_create_no_moving_segment():
    """A standing robot 0.9 m from a standing walker, 200 pairs of realistic readings (spurious short
    returns, dropped beams, noise): no return gets a velocity and nothing is overridden; the same
    readings with the walker 0.15 m nearer in the current scan (0.6 m/s) do move it."""
    p = make("eval-2", sensors="realistic", **SCAN, scan_motion="segments").params
    q = jnp.array([4.0, 4.0, 0.0])
    r = scan_of_discs(p, q, [(5.15, 4.0, 0.25)])
    now, prev = realistic_readings(r, p, 200, 0), realistic_readings(r, p, 200, 100_000)
    vel = jax.jit(jax.vmap(lambda a, b: safety.segment_motion(a, b, q, q, p)[0]))
    assert int(jnp.sum(jnp.any(vel(now, prev) != 0.0, axis=(1, 2)))) == 0
    zero = jnp.zeros(3)
    over = jax.jit(jax.vmap(lambda a, b: safety.scan_filter(a, b, q, q, zero, zero, p)[2]))(now, prev)
    assert int(over.sum()) == 0
    nearer = realistic_readings(scan_of_discs(p, q, [(5.0, 4.0, 0.25)]), p, 200, 0)
    vx = jnp.min(vel(nearer, prev)[..., 0], axis=1)
    assert float(jnp.mean((vx < -0.3) & (vx > -0.9))) >= 0.9


@pytest.mark.parametrize("centroid", [False, True])
def test_a_slow_walker_is_seen_moving_with_the_centroid_deadband(centroid):
    """A walker 2 m ahead crossing at 0.3 m/s, 200 pairs of realistic readings: one reading's deadband
    (env.scan_centroid_deadband=false) reads it as standing nearly always; the deadband of its returns'
    mean sees it moving at 0.15-0.45 m/s in nine pairs of ten. Standing at 1 m, it never moves."""
    p = dataclasses.replace(make("eval-2", sensors="realistic", **SCAN, scan_motion="segments").params,
                            scan_centroid_deadband=centroid)
    q = jnp.array([4.0, 4.0, 0.0])
    vel = jax.jit(jax.vmap(lambda a, b: safety.segment_motion(a, b, q, q, p)[0]))
    prev = realistic_readings(scan_of_discs(p, q, [(6.0, 4.0, 0.25)]), p, 200, 100_000)
    now = realistic_readings(scan_of_discs(p, q, [(6.0, 4.0 + 0.3 * p.dt, 0.25)]), p, 200, 0)
    vy = np.asarray(vel(now, prev))[..., 1].max(axis=1)
    seen = float(np.mean((vy > 0.15) & (vy < 0.45)))
    assert seen >= 0.85 if centroid else seen <= 0.05
    near = scan_of_discs(p, q, [(5.0, 4.0, 0.25)])
    standing = vel(realistic_readings(near, p, 200, 0), realistic_readings(near, p, 200, 100_000))
    assert int(jnp.sum(jnp.any(standing != 0.0, axis=(1, 2)))) <= (0 if centroid else 5)


@pytest.mark.parametrize("occluded", [False, True])
def test_a_walker_partly_hidden_by_another_is_seen_moving_with_occluded_segments(occluded):
    """A walker 2 m ahead, a third of it hidden behind a standing one 1 m ahead, walking at the robot at
    0.5 m/s, 200 pairs of realistic readings (with env.scan_centroid_deadband): foreground segments only
    (the default) read it as standing, not associated; with env.scan_occluded_segments its returns move
    at -0.25 to -0.8 m/s along x in nine pairs of ten. Both standing, it never moves."""
    p = dataclasses.replace(make("eval-2", sensors="realistic", **SCAN, scan_motion="segments").params,
                            scan_centroid_deadband=True, scan_occluded_segments=occluded)
    q = jnp.array([4.0, 4.0, 0.0])
    front, behind, nearer = (5.0, 4.15, 0.25), (6.0, 3.75, 0.25), (6.0 - 0.5 * p.dt, 3.75, 0.25)
    prev, now = scan_of_discs(p, q, [front, behind]), scan_of_discs(p, q, [front, nearer])
    ang = q[2] + jnp.asarray(lidar.beam_angles(p.num_beams), jnp.float32)
    on_b = np.asarray((q[0] + now * jnp.cos(ang) - nearer[0]) ** 2 + (q[1] + now * jnp.sin(ang) - nearer[1]) ** 2
                      <= 0.3 ** 2)
    assert 6 <= on_b.sum() <= 12  # Its visible part: a third of it is behind the front walker.
    motion = jax.jit(jax.vmap(lambda a, b: safety.segment_motion(a, b, q, q, p)))
    vel, assoc = motion(realistic_readings(now, p, 200, 0), realistic_readings(prev, p, 200, 100_000))
    vx = np.asarray(vel)[:, on_b, 0].min(axis=1)
    seen, tracked = float(np.mean((vx < -0.25) & (vx > -0.8))), float(np.asarray(assoc)[:, on_b].any(axis=1).mean())
    if occluded:
        assert seen >= 0.9 and tracked >= 0.9
    else:  # A dropped beam at the hidden end now and then makes it look like a foreground segment.
        assert seen <= 0.05 and tracked <= 0.1
    standing, _ = motion(realistic_readings(prev, p, 200, 0), realistic_readings(prev, p, 200, 100_000))
    assert int(jnp.sum(jnp.any(standing != 0.0, axis=(1, 2)))) == 0


def test_a_standing_robots_previous_scan_pools_into_the_current_scans_sectors():
    """Robot standing (the same pose for both scans) at 50 headings: the previous scan moved into the current
    frame pools each return into its own beam's sector, as the current scan's consecutive beams do, so its
    sectors' nearest returns are the current ones exactly (before the half-beam span, every 9th beam lay on a
    boundary and float32 put some of them in the sector before)."""
    p = make("eval-2", sensors="realistic", **SCAN).params
    s_count, k = safety.sectors(p), safety.rate_order(p)
    discs = [(5.0, 4.2, 0.25), (3.1, 3.0, 0.25)]
    r = realistic_readings(scan_of_discs(p, jnp.array([4.0, 4.0, 0.0]), discs), p, 1, 0)[0]
    own = safety.nearest(r.reshape(s_count, -1), jnp.ones((s_count, p.num_beams // s_count), bool), p.max_range, k)
    def pool(h):  # The same pose for both scans.
        return safety.previous_in_frame(r, jnp.array([4.0, 4.0, h]), jnp.array([4.0, 4.0, h]), p)

    pooled = jax.jit(jax.vmap(pool))(jnp.linspace(-np.pi, np.pi, 50))
    np.testing.assert_allclose(np.asarray(pooled), np.broadcast_to(np.asarray(own), pooled.shape), atol=1e-5)


def test_segments_wrap_around_the_ring_and_keep_fixed_shapes():
    """A walker straight ahead is hit by the last and the first beams: one segment, not two, its centre
    found; the arrays have MAX_SEGMENTS rows whatever the scan."""
    p = make("eval-2", **SCAN, scan_motion="segments").params
    q = jnp.array([4.0, 4.0, 0.0])
    seg, cx, cy, cand = safety.segments(scan_of_discs(p, q, [(5.0, 4.0, 0.25)]), q, p)[:4]
    hits = np.asarray(seg) < safety.MAX_SEGMENTS
    assert hits[0] and hits[-1] and len(set(np.asarray(seg)[hits])) == 1
    assert cx.shape == cy.shape == cand.shape == (safety.MAX_SEGMENTS,) and int(cand.sum()) == 1
    # The centre from the visible arc pushed SEG_DEPTH back: within 0.1 m (the arc seen from 0.75 m is
    # less than a half circle, so its centroid lies nearer the rim than 2R/pi).
    np.testing.assert_allclose([float(cx[seg[0]]), float(cy[seg[0]])], [5.0, 4.0], atol=0.1)


# ------------------------------------------------------------------ behaviour, in the env
def test_pedestrian_walking_at_the_robot_is_evaded_before_contact(scan_env, scan_step, scan_start):
    """A pedestrian 1.5 m off walking straight through a standing robot (random walk, no heading noise:
    it ignores the robot) is seen in the scans and evaded: the filter acts, no copy is hit.

    Copies 0-3: head on from +x at 0.6, 0.5, 0.4 and 0.6 m/s; copies 4-7: from +y at the same speeds. (At
    0.8 m/s and faster, head on, it is hit: with a 1 s horizon the filter acts when the walker is 0.9 m
    (rim) off, and the robot, at 0.5 m/s, cannot step 0.45 m aside in time; docs/method.md D6.)"""
    n = 8
    es = scan_start.pipeline_state
    speed = jnp.array([0.6, 0.5, 0.4, 0.6] * 2)
    dirs = jnp.array([[1.0, 0.0]] * 4 + [[0.0, 1.0]] * 4)
    robot = jnp.array([4.0, 4.0])
    start = robot + 1.75 * dirs  # Centre 1.75 m off: rim 1.3 m from the robot's rim.
    pos = jnp.zeros_like(es.peds.pos).at[:, 0].set(start)
    peds = es.peds.replace(pos=pos, vel=jnp.zeros_like(pos), waypoint=pos.at[:, 0].set(robot - 3.0 * dirs),
                           pref_speed=jnp.zeros_like(es.peds.pref_speed).at[:, 0].set(speed),
                           timer=jnp.full_like(es.peds.timer, 100.0), mask=jnp.zeros_like(es.peds.mask).at[:, 0].set(True))
    scene = jax.vmap(lambda _: bare_scene(scan_env.params))(jnp.arange(n))
    es = es.replace(pose=jnp.tile(jnp.array([4.0, 4.0, 0.0]), (n, 1)), scene=scene, peds=peds,
                    goal=jnp.tile(jnp.array([7.0, 7.5]), (n, 1)),
                    scenario=es.scenario.replace(ped_heading_noise=jnp.zeros(n)))
    es = jax.vmap(lambda e: rescanned(scan_env, e))(es)
    st = scan_start.replace(pipeline_state=es)
    overrides = np.zeros(n)
    for _ in range(16):  # 4 s: every pedestrian would have walked through the robot's position.
        st = scan_step(st, jnp.zeros((n, 3)))
        assert not np.any(np.asarray(st.metrics["ped_collisions"])), st.metrics["ped_collisions"]
        overrides += np.asarray(st.metrics["overrides"])
    assert np.all(overrides >= 1)
    # Standing, each would have been hit: in 4 s the slowest walks 1.6 m of the 1.75 m to the robot's centre,
    # passing it 0.15 m off (contact below 0.45 m). The robots moved out of the way (aside, or back along it).
    assert float(speed.min()) * 4.0 > 1.75 - 0.45
    moved = np.linalg.norm(np.asarray(st.pipeline_state.pose[:, :2] - robot), axis=-1)
    assert np.all(moved > 0.3), moved


def test_scan_filter_in_the_env_keeps_clear_of_walls(scan_env, scan_step, scan_start):
    """8 copies driving straight at the arena wall for 3 s: evaded (slid along or stopped), never hit."""
    n = 8
    es = scan_start.pipeline_state
    ys = jnp.linspace(1.5, 6.5, n)
    es = es.replace(pose=jnp.stack([jnp.full(n, 1.0), ys, jnp.full(n, np.pi)], -1),
                    scene=jax.vmap(lambda _: bare_scene(scan_env.params))(jnp.arange(n)),
                    peds=es.peds.replace(mask=jnp.zeros_like(es.peds.mask)))
    es = jax.vmap(lambda e: rescanned(scan_env, e))(es)
    st = scan_start.replace(pipeline_state=es)
    over = 0.0
    for _ in range(12):
        st = scan_step(st, jnp.tile(jnp.array([1.0, 0.0, 0.0]), (n, 1)))
        assert not np.any(np.asarray(st.metrics["static_collisions"]))
        assert np.all(np.asarray(st.pipeline_state.pose[:, 0]) >= 0.25 - 1e-3)
        over += float(np.sum(st.metrics["overrides"]))
    assert over >= n


def test_bad_safety_source_and_sensors_fail_before_compiling():
    with pytest.raises(ValueError, match=r"safety_source='lidar': must be one of \('oracle', 'scan'\)"):
        make("eval-2", safety_source="lidar")
    with pytest.raises(ValueError, match=r"sensors='noisy': must be one of \('ideal', 'realistic'\)"):
        make("eval-2", sensors="noisy")
    with pytest.raises(ValueError, match=r"sensor_randomize=True needs sensors='realistic'"):
        make("eval-2", sensor_randomize=True)


# ------------------------------------------------------------------ realistic sensors (D14)
def test_corrupt_scan_statistics():
    """Over 200,000 beams at 2 m: 2 % dropped (read max range), 1 % spurious (shorter than 2 m by more
    than the noise), the rest with sigma = 0.01 + 1 % x 2 m = 0.03 m; no-return beams stay at max range
    unless spurious."""
    n = 200_000
    true = jnp.full((n,), 2.0, jnp.float32)
    out = np.asarray(sensors.corrupt_scan(true, jnp.uint32(7), jnp.asarray(sensors.NOMINAL), 3.5))
    se = lambda q: 4 * np.sqrt(q * (1 - q) / n)  # noqa: E731  (4 standard errors)
    dropped = out == 3.5
    assert abs(dropped.mean() - 0.02) < se(0.02)
    spurious = out < 2.0 - 6 * 0.03
    assert abs(spurious.mean() - 0.01 * 0.98) < se(0.01) + 1e-4  # (a spurious beam may be dropped, too)
    rest = out[~dropped & ~spurious]
    assert abs(rest.mean() - 2.0) < 1e-3 and abs(rest.std() - 0.03) < 0.03 * 0.02
    far = np.asarray(sensors.corrupt_scan(jnp.full((n,), 3.5), jnp.uint32(8), jnp.asarray(sensors.NOMINAL), 3.5))
    assert abs((far < 3.5).mean() - 0.01 * 0.98) < se(0.01)
    assert np.all((out >= 0) & (out <= 3.5))


def test_randomised_levels_and_odometry_noise():
    lv = np.asarray(jax.vmap(lambda s: sensors.levels(s, True))(jnp.arange(20_000, dtype=jnp.uint32)))
    nominal = sensors.NOMINAL
    assert np.all((lv >= 0) & (lv <= 2 * nominal + 1e-9))
    np.testing.assert_allclose(lv.mean(0), nominal, rtol=0.03)
    np.testing.assert_array_equal(np.asarray(sensors.levels(jnp.uint32(0), False)), nominal)
    tw = np.asarray(jax.vmap(lambda s: sensors.noisy_twist(jnp.zeros(3), s, jnp.asarray(nominal)))(
        jnp.arange(20_000, dtype=jnp.uint32)))
    np.testing.assert_allclose(tw.std(0), [0.02, 0.02, 0.05], rtol=0.05)


@pytest.fixture(scope="module")
def real_env():
    """Scan filter and realistic, randomised sensors, 6-action episodes; 72 beams keep its two programs small."""
    return make("train-crowded", num_beams=72, obs_bins=24, sensors="realistic", sensor_randomize=True,
                max_episode_steps=6, **SCAN)


@pytest.fixture(scope="module")
def real_step(real_env):
    return jax.jit(jax.vmap(real_env.step))


def test_latency_executes_the_previous_action(real_env, real_step):
    """Realistic sensors: the first step after a reset executes the pending zero action (the robot does
    not move), the second the first action; each copy draws its own noise levels."""
    n = 8
    st = jax.jit(jax.vmap(real_env.reset))(jax.random.split(jax.random.PRNGKey(3), n))
    es = st.pipeline_state
    np.testing.assert_array_equal(np.asarray(es.pending), 0.0)
    assert len({tuple(np.asarray(x).round(6)) for x in es.sensor_noise}) == n
    es = es.replace(peds=es.peds.replace(mask=jnp.zeros_like(es.peds.mask)))  # Nothing for the filter to see.
    es = es.replace(pose=es.pose.at[:, :2].set(4.0).at[:, 2].set(0.0),
                    scene=jax.vmap(lambda _: bare_scene(real_env.params))(jnp.arange(n)))
    es = jax.vmap(lambda e: rescanned(real_env, e))(es)
    st = st.replace(pipeline_state=es)
    step = real_step
    act = jnp.tile(jnp.array([0.6, 0.0, 0.0]), (n, 1))
    s1 = step(st, act)
    np.testing.assert_array_equal(np.asarray(s1.pipeline_state.pose), np.asarray(es.pose))
    np.testing.assert_array_equal(np.asarray(s1.pipeline_state.pending), np.asarray(act))
    s2 = step(s1, jnp.zeros((n, 3)))
    moved = np.asarray(s2.pipeline_state.pose[:, 0] - s1.pipeline_state.pose[:, 0])
    np.testing.assert_allclose(moved, 0.6 * 0.5 * 0.25, atol=1e-5)


def test_step_batch_equals_vmapped_step_with_scan_filter_and_realistic_sensors(real_env, real_step):
    """Bit for bit over 30 steps of random actions, episode ends (respawns with new noise levels) included."""
    n, e = 8, real_env
    st = jax.jit(jax.vmap(e.reset))(jax.random.split(jax.random.PRNGKey(4), n))
    ref_step, got_step = real_step, jax.jit(lambda s, a: e.step_batch(s, a, chunk=3))
    rng, ends = np.random.default_rng(4), 0
    for _ in range(30):
        a = jnp.asarray(rng.uniform(-1, 1, (n, 3)), jnp.float32)
        ref, got = ref_step(st, a), got_step(st, a)
        assert trees_bitwise_equal(ref, got)
        ends += int(np.sum(ref.done))
        st = ref
    assert ends >= n


def test_filter_off_share_runs_its_copies_without_the_filter():
    """env.filter_off_share: each reset draws the flag with that probability (1,000 copies: within 4
    standard errors); facing a wall 0.3 m ahead at full speed, exactly the copies drawn off keep their
    asked twist (no override) and the rest are overridden. Share 0 keeps no flag; bad values fail early."""
    share, n = 0.3, 1000
    env = make("eval-2", num_beams=72, obs_bins=24, filter_off_share=share, **SCAN)
    p = env.params
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), n))
    off = np.asarray(st.pipeline_state.filter_off[:, 0])
    assert abs(off.mean() - share) < 4 * np.sqrt(share * (1 - share) / n)
    k = 64
    es = jax.tree.map(lambda x: x[:k], st.pipeline_state)
    es = es.replace(peds=es.peds.replace(mask=jnp.zeros_like(es.peds.mask)),
                    scene=jax.vmap(lambda _: bare_scene(p))(jnp.arange(k)),
                    pose=jnp.tile(jnp.array([0.55, 4.0, np.pi], jnp.float32), (k, 1)))  # Facing the wall.
    es = jax.vmap(lambda e: rescanned(env, e))(es)
    nxt = jax.jit(jax.vmap(env.step))(jax.tree.map(lambda x: x[:k], st).replace(pipeline_state=es),
                                      jnp.tile(jnp.array([1.0, 0.0, 0.0]), (k, 1)))
    np.testing.assert_array_equal(np.asarray(nxt.info["overridden"]) > 0, ~off[:k])
    assert 0 < off[:k].sum() < k
    assert make("eval-2", num_beams=72, obs_bins=24, **SCAN).reset(jax.random.PRNGKey(0)).pipeline_state.filter_off.shape == (0,)
    with pytest.raises(ValueError, match=r"filter_off_share=1.0 is invalid: must be in \[0, 1\)"):
        make("eval-2", filter_off_share=1.0, **SCAN)
    with pytest.raises(ValueError, match=r"filter_off_share=0.5 needs safety_filter=True"):
        make("eval-2", filter_off_share=0.5)


def test_shielded_action_is_the_filters_twist_as_an_action(scan_env, scan_start):
    """`NavEnv.shielded_action` (learner.demo_shield's labels): an action the filter keeps comes back
    unchanged; one driving into a wall 0.3 m ahead comes back as the twist the filter executes instead,
    and that action, filtered again, is kept."""
    p = scan_env.params
    es = jax.tree.map(lambda x: x[0], scan_start.pipeline_state)
    es = es.replace(scene=bare_scene(p), peds=es.peds.replace(mask=jnp.zeros_like(es.peds.mask)))
    near = rescanned(scan_env, es.replace(pose=jnp.array([0.55, 4.0, np.pi], jnp.float32)))  # Facing the wall.
    free = rescanned(scan_env, es.replace(pose=jnp.array([4.0, 4.0, 0.0], jnp.float32)))
    ahead = jnp.array([1.0, 0.0, 0.0], jnp.float32)
    shield = jax.jit(scan_env.shielded_action)
    kept, over = shield(free, ahead)
    np.testing.assert_array_equal(kept, ahead)
    assert not bool(over)
    safe, over = shield(near, ahead)
    assert bool(over) and not np.allclose(safe, ahead) and np.all(np.abs(np.asarray(safe)) <= 1.0 + 1e-6)
    body, wheels = kinematics.execute(safe, p)
    assert not bool(scan_env.safety_filter(near, body, wheels)[2])  # Not overridden again.
    again, over = shield(near, safe)
    np.testing.assert_allclose(again, safe, atol=1e-6)
    assert not bool(over)
    np.testing.assert_allclose(kinematics.body_twist_to_action(kinematics.execute(ahead * 0.5, p)[0], p),
                               ahead * 0.5, atol=1e-6)


def test_oracle_shield_reads_the_pedestrians_the_scan_does_not_hold(scan_env, scan_start):
    """learner.demo_filter_source=oracle: a pedestrian put 0.4 m ahead without rescanning is invisible to
    the env's scan filter (the label is kept) and seen by the oracle source (the label is replaced);
    with no pedestrian both keep it."""
    p = scan_env.params
    es = jax.tree.map(lambda x: x[0], scan_start.pipeline_state)
    es = es.replace(scene=bare_scene(p), peds=es.peds.replace(mask=jnp.zeros_like(es.peds.mask)))
    es = rescanned(scan_env, es.replace(pose=jnp.array([4.0, 4.0, 0.0], jnp.float32)))
    ahead = jnp.array([1.0, 0.0, 0.0], jnp.float32)
    walker = es.replace(peds=es.peds.replace(pos=es.peds.pos.at[0].set([4.4, 4.0]), vel=jnp.zeros_like(es.peds.vel),
                                             mask=jnp.arange(es.peds.mask.shape[0]) < 1))
    scan = jax.jit(scan_env.shielded_action)
    oracle = jax.jit(functools.partial(scan_env.shielded_action, source="oracle"))
    for state in (es, walker):
        kept, over = scan(state, ahead)
        np.testing.assert_array_equal(kept, ahead)
        assert not bool(over)
    assert not bool(oracle(es, ahead)[1])
    label, over = oracle(walker, ahead)
    assert bool(over) and not np.allclose(label, ahead)


def test_filter_escape_is_the_oracles_escape_of_the_pending_action(real_env):
    """learner.escape_source=oracle (`NavEnv.filter_escape`): with realistic sensors the twist judged is the
    pending action the step executes, not the one just chosen; a pending drive at a standing pedestrian 0.8 m ahead
    that the scans do not hold is an escape for the oracle (a moving twist, its action executable), not for
    the scan filter; with the drive chosen now and nothing pending, neither escapes."""
    p = real_env.params
    es = jax.tree.map(lambda x: x[0], jax.jit(jax.vmap(real_env.reset))(jax.random.split(jax.random.PRNGKey(5), 2))
                      .pipeline_state)
    es = es.replace(scene=bare_scene(p), peds=es.peds.replace(mask=jnp.zeros_like(es.peds.mask)))
    es = rescanned(real_env, es.replace(pose=jnp.array([4.0, 4.0, 0.0], jnp.float32)))
    walker = es.replace(peds=es.peds.replace(pos=es.peds.pos.at[0].set([4.8, 4.0]), vel=jnp.zeros_like(es.peds.vel),
                                             mask=jnp.arange(es.peds.mask.shape[0]) < 1))
    ahead = jnp.array([1.0, 0.0, 0.0], jnp.float32)
    oracle = jax.jit(functools.partial(real_env.filter_escape, source="oracle"))
    scan = jax.jit(real_env.filter_escape)
    assert not bool(oracle(walker, ahead)[1])  # Pending is zero: the step executes the stop, nothing to escape.
    label, escape = oracle(walker.replace(pending=ahead), jnp.zeros(3))
    assert bool(escape) and not np.allclose(label, ahead) and np.all(np.abs(np.asarray(label)) <= 1.0 + 1e-6)
    assert np.abs(np.asarray(kinematics.execute(label, p)[1])).max() > 1e-3  # A moving twist, not the stop.
    assert not bool(scan(walker.replace(pending=ahead), jnp.zeros(3))[1])
    assert not bool(oracle(es.replace(pending=ahead), jnp.zeros(3))[1])


def test_observed_pending_action_layout_and_refusal():
    """env.observe_pending: the action executed at the next step sits before the goal block (clipped to
    [-1, 1]), the rest of the observation unchanged; refused with ideal sensors, where nothing is pending."""
    from otd3_jax.env import observation as O

    base = EnvParams(sensors="realistic", path_hint=True, lidar_history=2)
    p = dataclasses.replace(base, observe_pending=True)
    lay0, lay = O.ObsLayout.of(base), O.ObsLayout.of(p)
    assert lay.size == lay0.size + 3 and lay.pending == slice(lay0.goal_block.start, lay0.goal_block.start + 3)
    args = (jnp.array([1.0, 2.0, 0.3]), jnp.array([0.1, 0.0, 0.2]), jnp.zeros(3), jnp.zeros((), bool),
            jnp.full(p.num_beams, 2.0), jnp.array([5.0, 5.0]))
    hist, guide = jnp.ones((2, 40)), jnp.array([1.0, 0.0, 0.3])
    o0 = O.observe(*args, base, hist, guide)
    o = O.observe(*args, p, hist, guide, jnp.array([0.5, -2.0, 0.1]))
    np.testing.assert_array_equal(o[lay.pending], np.float32([0.5, -1.0, 0.1]))
    np.testing.assert_array_equal(np.delete(np.asarray(o), np.arange(lay.pending.start, lay.pending.stop)), o0)
    with pytest.raises(ValueError, match="observe_pending=True needs sensors='realistic'"):
        EnvParams(observe_pending=True)


def test_single_beam_outliers_are_bridged_before_the_scan_filter_reads_them():
    """`safety.bridged` (realistic sensors, env.scan_despike): a spurious short return or a dropped beam
    between two agreeing neighbours reads their mean; a three-beam object and a scan's edges stay. A
    spurious return 0.3 m ahead of a standing robot makes the filter stop a forward twist only
    without the bridging."""
    p = EnvParams(sensors="realistic", **SCAN)
    r = np.full(p.num_beams, 2.0, np.float32)
    r[10], r[20] = 0.3, p.max_range  # Spurious short return; dropped beam.
    r[30:33] = 1.0  # A thin object: three beams.
    out, hit, over = (np.asarray(x) for x in safety.bridged(jnp.asarray(r), p))
    np.testing.assert_allclose(out[[10, 20]], 2.0)
    np.testing.assert_array_equal(out[30:33], 1.0)
    assert over.sum() == 2 and not hit[20]
    ahead = np.full(p.num_beams, 2.0, np.float32)
    ahead[0] = 0.3  # Beam 0 points along the robot's +x axis.
    pose = jnp.array([4.0, 4.0, 0.0])
    body = jnp.array([0.5, 0.0, 0.0])
    for despike, stopped in [(True, False), (False, True)]:
        q = dataclasses.replace(p, scan_despike=despike)
        scan = jnp.asarray(ahead)
        _, _, overridden, _ = safety.scan_filter(scan, scan, pose, pose, body, wheels_of(body, q), q)
        assert bool(overridden) == stopped, despike


def test_observed_escapes_say_which_way_is_open():
    """env.observe_escape: `escape_features` is the scan filter's view of zero and its 8 escape
    translations (share of the horizon clear, room beyond the margin), a function of the scans and
    odometry alone. Facing a wall 0.35 m ahead: standing and backing away stay clear the whole horizon
    with room, driving at the wall does not; the features sit before the goal block."""
    from otd3_jax.env import observation as O

    p = make("eval-2", safety_filter=True, safety_source="scan", safety_fallback="evade", observe_escape=True).params
    assert p.scan_history and safety.escape_size(p) == 18
    q = jnp.array([0.35, 3.0, np.pi])  # Heading -x, the wall x = 0 0.35 m ahead.
    r = lidar.scan(bare_scene(p), q[:2], q[2], p.num_beams, p.max_range)
    f = np.asarray(jax.jit(lambda r, q: safety.escape_features(r, r, q, q, p))(r, q))
    share, room = f[:9], f[9:]
    assert f.shape == (18,) and np.all((f >= 0) & (f <= 1))
    assert share[0] == 1.0 and room[0] > 0  # Zero: clear, 0.1 m of room beyond the 0.25 m margin.
    assert share[1] < 1.0 and share[5] == 1.0  # Ahead (at the wall) not clear the whole horizon; behind is.
    assert room[5] > room[1]
    lay = O.ObsLayout.of(p)
    assert lay.escape.stop - lay.escape.start == 18 and lay.goal_block.start == lay.escape.stop


def test_escapes_after_the_pending_action_start_where_it_takes_the_robot():
    """env.escape_after_pending: the escapes start after the pending twist (one dt), the returns
    predicted to then. With a zero pending twist among standing returns nothing changes (the same
    features bit for bit); with a pending twist at a wall 0.35 m ahead, standing still afterwards is no
    longer clear (the robot is then 0.225 m from it, inside the 0.25 m margin), and the room left
    everywhere shrinks (the NumPy runtime's agreement: tests/test_export.py). Refused, naming both fields,
    without observe_escape or without realistic sensors."""
    p = make("eval-2", safety_filter=True, safety_source="scan", safety_fallback="evade", observe_escape=True).params
    q = jnp.array([0.35, 3.0, np.pi])  # Heading -x, the wall x = 0 0.35 m ahead.
    r = lidar.scan(bare_scene(p), q[:2], q[2], p.num_beams, p.max_range)
    feats = jax.jit(lambda r, q, lead: safety.escape_features(r, r, q, q, p, lead))
    now = np.asarray(jax.jit(lambda r, q: safety.escape_features(r, r, q, q, p))(r, q))
    np.testing.assert_array_equal(np.asarray(feats(r, q, jnp.zeros(3))), now)
    at_wall = jnp.array([0.5, 0.0, 0.0])  # Body frame: straight ahead, at the wall.
    after = np.asarray(feats(r, q, at_wall))
    assert now[0] == 1.0 and after[0] == 0.0  # Zero: clear now, inside the margin after the pending step.
    assert np.all(after[9:] <= now[9:]) and after[9 + 5] < now[9 + 5]  # Less room, behind too.
    with pytest.raises(ValueError, match="got observe_escape=False, sensors='realistic'"):
        EnvParams(sensors="realistic", escape_after_pending=True)
    with pytest.raises(ValueError, match="got observe_escape=True, sensors='ideal'"):
        EnvParams(safety_fallback="evade", observe_escape=True, escape_after_pending=True)
