"""Regression tests for learner bugs: each test failed before its fix (see the commit that added it)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax.learner import train as T
from otd3_jax.learner.config import parse_overrides
from otd3_jax.learner.networks import Actor


def test_fresh_actor_is_centred_and_last_layer_is_symmetric():
    """The last layer's init is symmetric around 0, so an untrained actor is unbiased (was U[0, 3e-3):
    every actor started at about +0.15 per axis)."""
    actor = Actor((256, 256), 3)
    obs = jax.random.normal(jax.random.PRNGKey(0), (512, 20))
    params = jax.vmap(lambda k: actor.init(k, obs[:1]))(jax.random.split(jax.random.PRNGKey(1), 16))
    mean = np.asarray(jax.vmap(lambda p: actor.apply(p, obs).mean(0))(params))  # (seeds, 3)
    assert np.all(np.abs(mean.mean(0)) < 0.02), mean.mean(0)
    last = np.asarray(params["params"]["MLP_0"]["Dense_2"]["kernel"])
    assert (last > 0).any() and (last < 0).any()
    assert np.abs(last).max() <= 3e-3 and np.abs(last).max() > 2.5e-3


def test_dqn_epsilon_decays_from_learning_starts():
    """epsilon is 1 during the uniform warm-up, then decays linearly over eps_decay_steps counted from
    learning_starts (it used to count from step 0, so part of the decay was spent in the warm-up)."""
    cfg = parse_overrides(["algo=dqn", "learning_starts=1000", "learner.eps_decay_steps=4000",
                           "learner.eps_start=1.0", "learner.eps_end=0.1"])
    eps = lambda n: float(T.epsilon(jnp.int32(n), cfg))  # noqa: E731
    assert eps(0) == 1.0 and eps(999) == 1.0
    assert eps(1000) == pytest.approx(1.0)
    assert eps(3000) == pytest.approx(0.55)
    assert eps(5000) == pytest.approx(0.1)
    assert eps(50_000) == pytest.approx(0.1)
    cfg = parse_overrides(["algo=dqn", "learning_starts=1000", "learner.eps_decay_steps=4000",
                           "learner.eps_start=0.5", "learner.eps_end=0.1"])
    assert eps(999) == 1.0 and eps(1000) == pytest.approx(0.5) and eps(3000) == pytest.approx(0.3)
