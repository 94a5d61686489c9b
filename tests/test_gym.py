"""The gymnasium front-ends: gymnasium's own env checker, and the vector env = `step_batch` step for step."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from otd3_jax import env as E  # noqa: E402
from otd3_jax.gym import NavGymEnv, NavVectorEnv  # noqa: E402

from conftest import CompileCounter, trees_bitwise_equal  # noqa: E402

# Tiny: 36 beams in 12 sectors; 8-step episodes so that time-outs (truncations) happen in a short rollout.
OPTIONS = dict(num_beams=36, obs_bins=12, episode_time=2.0)
# What the checker says about this env that is by design: unbounded entries (positions, velocities,
# goal distance) and no registered spec (the env is built directly, not by gymnasium.make).
EXPECTED = ("minimum value is -infinity", "maximum value is infinity", "not having a spec")


def test_single_env_passes_gymnasium_check_env():
    env = NavGymEnv("eval-2", render_mode="rgb_array", **OPTIONS)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    other = [str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED)]
    assert not other, other
    obs, _ = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


@pytest.mark.slow  # Default-suite budget (issue 17): an env program of its own; -m slow runs it.
def test_single_env_episode_ends_and_jits_once():
    env = NavGymEnv("eval-2", **OPTIONS)
    env.reset(seed=0)
    env.step(np.zeros(3, np.float32))  # Compiles.
    ends = []
    with CompileCounter() as c:
        for seed in range(2):
            env.reset(seed=seed)
            for _ in range(10):
                obs, r, term, trunc, info = env.step(np.zeros(3, np.float32))  # Standing still: a time-out.
                assert env.observation_space.contains(obs) and isinstance(r, float)
                if term or trunc:
                    ends.append((term, trunc))
                    break
    assert c.count == 0
    assert ends == [(False, True), (False, True)]  # 8 steps of 0.25 s: truncated, not terminated.


@pytest.mark.slow  # Default-suite budget (issue 17): two env programs; -m slow runs it.
def test_vector_env_equals_step_batch():
    n, steps, seed = 6, 20, 11
    nav = E.make("eval-3", **OPTIONS)
    envs = NavVectorEnv(n, env=nav)
    acts = np.random.default_rng(0).uniform(-1, 1, (steps, n, nav.action_size)).astype(np.float32)

    reset, step = jax.jit(jax.vmap(nav.reset)), jax.jit(nav.step_batch)
    ref = reset(jax.random.split(jax.random.PRNGKey(seed), n))
    obs, _ = envs.reset(seed=seed)
    np.testing.assert_array_equal(obs, np.asarray(ref.obs))
    seen = {"terminated": 0, "truncated": 0}
    with CompileCounter() as c:
        for t in range(steps):
            if t == 1:
                c.count = 0  # The first step compiled the env's program; none after it.
            ref = step(ref, jnp.asarray(acts[t]))
            obs, rew, term, trunc, info = envs.step(acts[t])
            r = jax.device_get(ref)  # NumPy from here: indexing jax arrays would compile small programs.
            done, tr = r.done > 0, r.info["truncation"] > 0
            np.testing.assert_array_equal(obs, r.obs)
            np.testing.assert_array_equal(rew, r.reward)
            np.testing.assert_array_equal(term, done & ~tr)
            np.testing.assert_array_equal(trunc, tr)
            assert not np.any(term & trunc)
            np.testing.assert_array_equal(info["_final_obs"], done)
            for i in range(n):
                if done[i]:
                    np.testing.assert_array_equal(info["final_obs"][i], r.info["last_obs"][i])
                else:
                    assert info["final_obs"][i] is None
            seen["terminated"] += int(term.sum())
            seen["truncated"] += int(trunc.sum())
    assert trees_bitwise_equal(envs._state, ref)
    assert seen["terminated"] > 0 and seen["truncated"] > 0, seen  # Both kinds of episode end were compared.
    assert c.count == 0
