"""brax's own training wrappers and trainers (PPO, SAC) on our env (docs/brax.md)."""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

from otd3_jax import brax_compat
from otd3_jax import env as E

SMALL = dict(num_beams=36, obs_bins=12)


@pytest.fixture(scope="module")
def env():
    return E.make("train-crowded", share_with=("train-crowded",), **SMALL)  # Padded for itself only: compiles faster.


def test_install_adds_device_put_replicated_only_where_missing():
    brax_compat.install()
    assert brax_compat.install() == []  # Idempotent: present now, left alone.
    x = {"a": np.arange(3.0), "b": np.float32(2.0)}
    devices = jax.local_devices()
    out = jax.device_put_replicated(x, devices)
    assert out["a"].shape == (len(devices), 3) and out["b"].shape == (len(devices),)
    np.testing.assert_array_equal(np.asarray(out["a"])[0], x["a"])
    with pytest.raises(ValueError, match="empty"):
        brax_compat.device_put_replicated(x, [])


@pytest.mark.slow  # Default-suite budget (issue 17): three env-step compiles, ~3 min cold on 2 cores.
def test_step_keeps_the_keys_brax_wrappers_add(env):
    """brax's EvalWrapper(wrap(...)) stack: its keys survive our step; ours keep their values."""
    from brax.envs.wrappers import training as W

    n, length = 4, 3
    wrapped = W.EvalWrapper(W.wrap(env, episode_length=length))
    reset, step = jax.jit(wrapped.reset), jax.jit(wrapped.step)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    st = reset(keys)
    actions = jax.numpy.zeros((n, env.action_size))
    for _ in range(length + 1):  # One step past the episode length: brax's reset path runs too.
        st = step(st, actions)
    for k in ("steps", "truncation", "episode_done", "episode_metrics", "first_obs", "first_pipeline_state",
              "eval_metrics", "last_obs", "overridden", "d0", "start"):
        assert k in st.info, k
    assert "reward" in st.metrics and set(E.METRIC_KEYS) <= set(st.metrics)
    assert set(st.info["episode_metrics"]) == {"sum_reward", "length", *E.METRIC_KEYS}
    np.testing.assert_array_equal(np.asarray(st.info["steps"]), 1.0)  # Reset at `length`, one step since.
    assert np.isfinite(np.asarray(st.info["eval_metrics"].episode_metrics["reward"])).all()

    # Our own keys and values are those of the bare env, with or without a wrapper's extra keys.
    bare = jax.jit(jax.vmap(env.reset))(keys)  # Jitted: eager vmapped steps take minutes on a CPU.
    extra = bare.replace(info={**bare.info, "steps": np.zeros(n, np.float32)},
                         metrics={**bare.metrics, "reward": bare.reward})
    step = jax.jit(jax.vmap(env.step))
    plain, more, fast = step(bare, actions), step(extra, actions), jax.jit(env.step_batch)(extra, actions)
    assert set(plain.info) == set(bare.info) and set(plain.metrics) == set(E.METRIC_KEYS)
    for out in (more, fast):
        assert set(out.info) == set(plain.info) | {"steps"} and set(out.metrics) == set(plain.metrics) | {"reward"}
        ours = (out.obs, out.reward, out.done, {k: out.info[k] for k in plain.info},
                {k: out.metrics[k] for k in plain.metrics})
        for a, b in zip(jax.tree.leaves((plain.obs, plain.reward, plain.done, plain.info, plain.metrics)),
                        jax.tree.leaves(ours)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        # The wrappers' keys are left as they were (EpisodeWrapper, not the env, advances them).
        np.testing.assert_array_equal(np.asarray(out.info["steps"]), 0.0)
        np.testing.assert_array_equal(np.asarray(out.metrics["reward"]), np.asarray(bare.reward))


def _finite_rewards(rows: list) -> list[float]:
    return [float(m["eval/episode_reward"]) for _, m in rows]


@pytest.mark.slow
def test_brax_ppo_trains_on_our_env(env):
    """brax's PPO, a couple of thousand steps, tiny networks: a finite evaluation reward (~2-5 min on 2 busy cores)."""
    brax_compat.install()
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    rows = []
    nets = functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16, 16),
                             value_hidden_layer_sizes=(16, 16))
    _, params, metrics = ppo.train(environment=env, num_timesteps=2048, episode_length=50, num_envs=8, batch_size=8,
                                   num_minibatches=4, unroll_length=8, num_updates_per_batch=1, num_evals=2,
                                   num_eval_envs=4, network_factory=nets, seed=0,
                                   progress_fn=lambda step, m: rows.append((step, m)))
    assert [s for s, _ in rows] == [0, 2048]
    assert np.isfinite(_finite_rewards(rows)).all(), rows
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))


@pytest.mark.slow
def test_brax_sac_trains_on_our_env(env):
    """brax's SAC, a couple of thousand steps, tiny networks: a finite evaluation reward."""
    brax_compat.install()
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    rows = []
    nets = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(16, 16))
    _, params, metrics = sac.train(environment=env, num_timesteps=2048, episode_length=50, num_envs=8,
                                   num_eval_envs=4, batch_size=32, min_replay_size=256, max_replay_size=4096,
                                   grad_updates_per_step=1, num_evals=2, network_factory=nets, seed=0,
                                   progress_fn=lambda step, m: rows.append((step, m)))
    assert len(rows) == 2 and rows[-1][0] >= 2048
    assert np.isfinite(_finite_rewards(rows)).all(), rows
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(params))
