"""The learners' math on tiny inputs against hand-computed values (no training)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax.learner import buffer as B
from otd3_jax.learner import losses as L
from otd3_jax.learner.networks import twist_table


def test_td3_target_takes_min_of_twins_and_clips_smoothing_noise():
    # Target actor outputs 0.9; the noise (std 100) is clipped to +-0.5 and the action to [-1, 1],
    # so the action fed to the target critics is 0.4 or 1.0. Critics: q1 = 10*a, q2 = 10*a + 1.
    reward = jnp.array([1.0, 2.0])
    terminal = jnp.array([False, True])
    next_obs = jnp.zeros((2, 3))
    actor = lambda o: jnp.full((o.shape[0], 1), 0.9)  # noqa: E731
    critic = lambda o, a: (10.0 * a[:, 0], 10.0 * a[:, 0] + 1.0)  # noqa: E731
    y = L.td3_target(reward, terminal, next_obs, jax.random.PRNGKey(0), actor, critic, 0.5, 100.0, 0.5)
    # min(q1, q2) = q1 = 10 * a with a in {0.4, 1.0}; terminal rows do not bootstrap.
    a0 = (float(y[0]) - 1.0) / (0.5 * 10.0)
    assert a0 == pytest.approx(0.4, abs=1e-5) or a0 == pytest.approx(1.0, abs=1e-5)
    assert float(y[1]) == pytest.approx(2.0)


def test_td3_target_without_noise_is_exact():
    y = L.td3_target(jnp.array([0.5]), jnp.array([False]), jnp.zeros((1, 2)), jax.random.PRNGKey(1),
                     lambda o: jnp.full((1, 2), 0.2), lambda o, a: (jnp.array([3.0]), jnp.array([2.0])),
                     0.9, 0.0, 0.5)
    assert float(y[0]) == pytest.approx(0.5 + 0.9 * 2.0)


def test_truncation_bootstraps_termination_does_not():
    common = dict(next_obs=jnp.zeros((2, 1)), key=jax.random.PRNGKey(0),
                  target_actor=lambda o: jnp.zeros((2, 1)),
                  target_critic=lambda o, a: (jnp.full((2,), 4.0), jnp.full((2,), 5.0)),
                  discount=0.5, policy_noise=0.0, noise_clip=0.5)
    # Row 0: a time-out (stored as not terminal) -> bootstraps; row 1: a collision -> does not.
    y = L.td3_target(jnp.array([1.0, 1.0]), jnp.array([False, True]), **common)
    np.testing.assert_allclose(np.asarray(y), [1.0 + 0.5 * 4.0, 1.0])


def test_double_dqn_target_uses_online_argmax_and_target_values():
    q_online = lambda o: jnp.array([[1.0, 5.0, 2.0]])  # noqa: E731  argmax = 1
    q_target = lambda o: jnp.array([[10.0, 3.0, 20.0]])  # noqa: E731  max would be 20; double-Q gives 3
    y = L.double_dqn_target(jnp.array([1.0]), jnp.array([False]), jnp.zeros((1, 1)), q_online, q_target, 0.9)
    assert float(y[0]) == pytest.approx(1.0 + 0.9 * 3.0)
    y_term = L.double_dqn_target(jnp.array([1.0]), jnp.array([True]), jnp.zeros((1, 1)), q_online, q_target, 0.9)
    assert float(y_term[0]) == pytest.approx(1.0)


def test_polyak_moves_the_target_towards_online():
    target = {"w": jnp.array([0.0, 10.0])}
    online = {"w": jnp.array([1.0, 0.0])}
    new = L.polyak(target, online, 0.1)
    np.testing.assert_allclose(np.asarray(new["w"]), [0.1, 9.0], rtol=1e-6)
    # The online parameters are untouched (the *target* moves).
    np.testing.assert_allclose(np.asarray(online["w"]), [1.0, 0.0])


def test_twist_table_covers_the_action_box():
    t = twist_table(3, 3)
    assert t.shape == (27, 3)
    assert {tuple(r) for r in t} == {(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)}


def _insert(buf, step, n, done=None, succeeded=None):
    obs = jnp.full((n, 2), float(step))
    done = jnp.zeros(n, bool) if done is None else done
    succeeded = jnp.zeros(n, bool) if succeeded is None else succeeded
    return B.insert(buf, obs, jnp.full((n, 1), float(step)), jnp.full((n,), float(step)), obs + 0.5,
                    jnp.zeros(n, bool), done, succeeded, obs[:, :2] + 100.0, obs[:, :2] + 200.0)


def test_buffer_wraps_around_and_keeps_the_newest_columns():
    n, C = 3, 4
    buf = B.init(n, C, 2, 1, jnp.zeros((n, 2)))
    ins = jax.jit(_insert, static_argnums=(1, 2))
    for step in range(6):  # 6 columns into 4: columns 0, 1 now hold steps 4, 5.
        buf = ins(buf, step, n)
    assert int(buf.col) == 6 and int(B.size(buf)) == n * C
    v = B.view(buf)
    np.testing.assert_array_equal(np.asarray(v["reward"][0]), [4.0, 5.0, 2.0, 3.0])
    np.testing.assert_array_equal(np.asarray(v["next_obs"][1, :, 0]), [4.5, 5.5, 2.5, 3.5])
    rows, cols = B.sample_indices(buf, jax.random.PRNGKey(0), 1000)
    assert int(cols.max()) <= C - 1 and int(rows.max()) <= n - 1
    got = B.gather(buf, rows, cols)
    np.testing.assert_array_equal(np.asarray(got["reward"]), np.asarray(v["reward"][rows, cols]))
    for k in ("obs", "action", "reward", "next_obs", "terminal", "overridden"):  # Same fields as the view.
        assert got[k].dtype == v[k].dtype and got[k].shape == (1000, *v[k].shape[2:]), k
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(v[k][rows, cols]))
    assert got["terminal"].dtype == bool and got["obs"].shape == (1000, 2) and got["action"].shape == (1000, 1)
    np.testing.assert_array_equal(np.asarray(B.next_obs_at(buf, rows, cols)), np.asarray(got["next_obs"]))


def test_buffer_samples_only_written_columns_before_full():
    buf = B.init(2, 8, 2, 1, jnp.zeros((2, 2)))
    for step in range(3):
        buf = _insert(buf, step, 2)
    _, cols = B.sample_indices(buf, jax.random.PRNGKey(1), 500)
    assert set(np.unique(np.asarray(cols))) == {0, 1, 2}


def test_buffer_episode_table_records_end_and_next_start():
    n = 2
    buf = B.init(n, 8, 2, 1, jnp.array([[1.0, 1.0], [2.0, 2.0]]))
    buf = _insert(buf, 0, n)
    buf = _insert(buf, 1, n, done=jnp.array([True, False]), succeeded=jnp.array([False, False]))
    # Copy 0 closed episode 0 (failed, final = obs + 100, ended at column 1) and opened episode 1.
    assert int(buf.cur_ep[0]) == 1 and int(buf.cur_ep[1]) == 0
    t = B.episode_table(buf)
    assert int(t["status"][0, 0]) == B.FAILED and int(t["end"][0, 0]) == 1
    np.testing.assert_allclose(np.asarray(t["final"][0, 0]), [101.0, 101.0])
    np.testing.assert_allclose(np.asarray(t["start"][0, 0]), [1.0, 1.0])
    np.testing.assert_allclose(np.asarray(t["start"][0, 1]), [201.0, 201.0])
    assert int(t["status"][0, 1]) == B.RUNNING and int(t["id"][0, 1]) == 1
    assert int(t["status"][1, 0]) == B.RUNNING
    np.testing.assert_array_equal(np.asarray(B.view(buf)["episode"][0, :3]), [0, 0, -1])
    info = B.episode_info(buf, jnp.array([0, 0, 1]), jnp.array([0, 1, 0]))  # Point reads agree with the table.
    np.testing.assert_array_equal(np.asarray(info["id"]), [0, 1, 0])
    np.testing.assert_array_equal(np.asarray(info["status"]), [B.FAILED, B.RUNNING, B.RUNNING])
    np.testing.assert_array_equal(np.asarray(B.episode_at(buf, jnp.array([0, 0, 1]), jnp.array([1, 2, 1]))), [0, -1, 0])
