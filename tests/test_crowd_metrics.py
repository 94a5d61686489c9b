"""Crowd-navigation metrics of the evaluation protocol (docs/metrics.md) on scripted cases of known value."""

import copy
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax import env as E
from otd3_jax.env.types import Pedestrians
from otd3_jax.evaluate import Attempts, attempt_values, make_protocol, ped_gap, summarize, unit_metrics

PARKED = E.ScenarioSpec("parked", arena=(8.0, 8.0), num_peds=1, ped_speed=(0.0, 0.0), ped_heading_noise=0.0)


def stand(params, obs):
    return jnp.zeros((*obs.shape[:-1], 3), jnp.float32)


def parked_env(base_env, gap):
    """A copy of `base_env` (a PARKED env) whose reset puts the robot at (3, 4) and its one pedestrian,
    at speed 0, `gap` m edge to edge to its right (+x); the standing robot then times out every episode
    beside it. `gap` may be traced, so that one program serves every gap."""
    env = copy.copy(base_env)
    p, base = env.params, base_env.reset_with

    def reset_with(key, scenario, coefs=None):
        st = base(key, scenario, coefs)
        es = st.pipeline_state
        pose = jnp.array([3.0, 4.0, 0.0], jnp.float32)
        ped = pose[:2] + jnp.stack([p.robot_radius + p.ped_radius + gap, 0.0]).astype(jnp.float32)
        zero = jnp.zeros_like(es.peds.pref_speed)
        peds = es.peds.replace(pos=es.peds.pos.at[0].set(ped), waypoint=es.peds.waypoint.at[0].set(ped),
                               vel=jnp.zeros_like(es.peds.vel), pref_speed=zero, timer=zero + 1e3)
        es = es.replace(pose=pose, peds=peds, start=pose[:2])
        obs = env._observe(es)  # noqa: SLF001  (the observation of the moved robot: the protocol measures from it)
        return st.replace(pipeline_state=es, obs=obs, info={**st.info, "last_obs": obs})

    env.reset_with = reset_with  # The protocol resets through the instance.
    return env


GAPS = (0.15, 3.0)  # Inside the discomfort distance, and well outside it.


@pytest.fixture(scope="module")
def base_env():
    return E.make(PARKED, share_with=(), num_beams=36, obs_bins=12, episode_time=2.0)


@pytest.fixture(scope="module")
def parked_attempts(base_env):
    """Attempts with fields (len(GAPS), copies, targets): every gap in one compiled program."""
    def run(gap):
        env = parked_env(base_env, gap)
        return make_protocol(env, stand, targets=3, copies=2)(None, jax.random.PRNGKey(0), env.scenario)

    return jax.device_get(jax.jit(jax.vmap(run))(jnp.asarray(GAPS, jnp.float32)))


@pytest.mark.parametrize("gap, inside", [(GAPS[0], True), (GAPS[1], False)])
def test_parked_pedestrian_beside_a_standing_robot(gap, inside, base_env, parked_attempts):
    a = jax.tree.map(lambda x: x[GAPS.index(gap)], parked_attempts)
    assert np.all(a.outcome == 3)  # Time-outs: it never moves.
    np.testing.assert_allclose(a.min_ped_gap, gap, atol=1e-5)
    s = summarize(a, base_env.params.dt)
    want = 1.0 if inside else 0.0
    assert s["discomfort_rate"][0] == want and s["intrusion_rate"][0] == want
    assert s["min_ped_dist_m"][0] == pytest.approx(gap, abs=1e-5)
    assert s["stalled_rate"][0] == 1.0
    assert s["stalled_s"][0] == pytest.approx(base_env.params.episode_time)
    assert np.all(a.turning == 0.0) and not s["path_irregularity"][0] > 0.0  # No course, no turning (0 or NaN).


def test_ped_gap_is_edge_to_edge_and_ignores_masked_pedestrians():
    p = E.EnvParams()
    pos = jnp.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.3]])
    peds = Pedestrians(pos=pos, vel=pos * 0, waypoint=pos, pref_speed=jnp.zeros(3), timer=jnp.zeros(3),
                       mask=jnp.array([True, True, False]))
    assert float(ped_gap(jnp.zeros(2), peds, p)) == pytest.approx(1.0 - p.robot_radius - p.ped_radius)
    assert float(ped_gap(jnp.zeros(2), peds.replace(mask=jnp.zeros(3, bool)), p)) == math.inf


def test_unit_metrics_of_hand_made_attempts():
    """One unit, two finished attempts and one unfinished: every crowd metric by hand."""
    i = lambda *v: np.array([v], np.int32)  # noqa: E731
    f = lambda *v: np.array([v], np.float32)  # noqa: E731
    a = Attempts(outcome=i(0, 2, -1), actions=i(10, 30, 5), path_length=f(2.0, 6.0, 1.0), distance=f(2, 5, 1),
                 abs_dv=f(0, 0, 0), abs_dw=f(0, 0, 0), wheel_travel=f(0, 0, 0), discomfort=i(1, 3, 5),
                 intrusions=i(2, 10, 5), min_ped_gap=f(0.4, 0.0, 0.0), stalled=i(0, 8, 5), turning=f(1.0, 3.0, 9.0))
    m = {k: float(v[0]) for k, v in unit_metrics(a, dt=0.25).items()}
    assert m["discomfort_rate"] == pytest.approx(4 / 40) and m["intrusion_rate"] == pytest.approx(12 / 40)
    assert m["min_ped_dist_m"] == pytest.approx(0.2) and m["stalled_rate"] == pytest.approx(8 / 40)
    assert m["stalled_s"] == pytest.approx(8 * 0.25 / 2) and m["path_irregularity"] == pytest.approx(4.0 / 8.0)
    v = attempt_values(a)
    np.testing.assert_allclose(v["discomfort_rate"], [0.1, 0.1])
    np.testing.assert_allclose(v["path_irregularity"], [0.5, 0.5])
    # A record from before the crowd measurements: the columns are NaN, nothing raises.
    old = unit_metrics(Attempts(*a[:7]), dt=0.25)
    assert math.isnan(old["discomfort_rate"][0]) and old["success_rate"][0] == 0.5
