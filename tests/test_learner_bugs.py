"""Regression tests for learner bugs: each test failed before its fix (see the commit that added it)."""

import jax
import jax.numpy as jnp
import numpy as np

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
