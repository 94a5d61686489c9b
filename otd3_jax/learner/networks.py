"""Flax networks: deterministic actor, twin critics (TD3) and a Q-network over discrete twists (DQN)."""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax import dwa
from otd3_jax.env import observation


LAST_INIT_SCALE = 3e-3  # Output layer weights ~ U(-3e-3, 3e-3) (DDPG's final-layer init), biases 0.


def symmetric_uniform(scale: float) -> Callable:
    """A kernel initializer drawing from U(-scale, scale).

    Why not `nn.initializers.uniform(scale)`: that draws from [0, scale); with ReLU features (all >= 0)
    every output then starts positive (measured: an untrained actor's mean action was +0.15 per axis).
    """

    def init(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, minval=-scale, maxval=scale)

    return init


class MLP(nn.Module):
    """ReLU MLP with LayerNorm after each hidden layer (stabilises TD3 at the paper's lr 3e-3; not in
    Fujimoto et al.'s TD3, used here by every preset) and a small symmetric output layer."""

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden:
            x = nn.relu(nn.LayerNorm()(nn.Dense(h)(x)))
        return nn.Dense(self.out, kernel_init=symmetric_uniform(LAST_INIT_SCALE))(x)


View = Callable[[jax.Array], jax.Array] | None  # What a network sees of obs (..., D); None: all of it.


def _seen(view: View, obs: jax.Array) -> jax.Array:
    return obs if view is None else view(obs)


def view_for(egocentric: bool, env) -> View:
    """What the networks see for `learner.egocentric`: the robot-frame part of our env's observation
    (`observation.egocentric`), or all of it (None)."""
    if not egocentric:
        return None
    if not hasattr(env, "layout"):
        raise ValueError("learner.egocentric=true needs our env (its observation layout)")
    return functools.partial(observation.egocentric, layout=env.layout)


def hint_follower(env, option: str) -> Callable[[jax.Array], jax.Array]:
    """The hint follower's action, obs (..., D) -> (..., A) (`observation.hint_action`), for the config
    option `option` (e.g. "learner.demo='hint'", named in the error) that needs it."""
    if not getattr(getattr(env, "layout", None), "guided", False):
        raise ValueError(f"{option} needs our env with env.path_hint=true")
    return functools.partial(observation.hint_action, layout=env.layout)


def demonstrator(name: str, env, from_pending: bool = False) -> Callable[[jax.Array], jax.Array] | None:
    """The actor loss's demonstrator for `learner.demo=name`, obs (..., D) -> (..., A), or None for "none":
    "hint" the hint follower, "dwa" the DWA local planner (`otd3_jax.dwa`: it steers by the lidar,
    towards the hint's waypoint when the observation has one, else the goal; with `from_pending` from
    where the observed pending action takes the robot, `learner.demo_from_pending`)."""
    if name == "none":
        return None
    if name == "hint":
        return hint_follower(env, f"learner.demo={name!r}")
    if not hasattr(env, "layout"):
        raise ValueError(f"learner.demo={name!r} needs our env (its observation layout)")
    return functools.partial(dwa.make_dwa(env, dwa.DWAParams(from_pending=from_pending)), None)


# tanh(2) = 0.96: an actor with a logit prior starts at 96 % of the prior's action along each axis.
PRIOR_GAIN = 2.0


class Actor(nn.Module):
    """mu(obs) in [-1, 1]^act_dim. obs (..., D) -> (..., A).

    Without a prior, tanh(MLP(obs)) (TD3's actor). With `prior(obs (..., D)) -> (..., A)` in
    [-1, 1]: tanh(MLP(obs) + PRIOR_GAIN * prior(obs)) when `mix` is 0 (the MLP's last layer starts
    near zero, so the actor starts as the prior and may learn to leave it), else
    (1 - mix) * prior(obs) + mix * tanh(MLP(obs)) (the learned part's authority bounded by `mix`).
    """

    hidden: Sequence[int]
    act_dim: int
    view: View = None
    prior: Callable[[jax.Array], jax.Array] | None = None
    mix: float = 0.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        logits = MLP(self.hidden, self.act_dim)(_seen(self.view, obs))
        if self.prior is None:
            return jnp.tanh(logits)
        if self.mix:
            return (1.0 - self.mix) * self.prior(obs) + self.mix * jnp.tanh(logits)
        return jnp.tanh(logits + PRIOR_GAIN * self.prior(obs))


class TwinCritic(nn.Module):
    """Two independent Q(obs, action). (..., D), (..., A) -> (q1 (...), q2 (...))."""

    hidden: Sequence[int]
    view: View = None

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = jnp.concatenate([_seen(self.view, obs), action], -1)
        q1 = MLP(self.hidden, 1, name="q1")(x)[..., 0]
        q2 = MLP(self.hidden, 1, name="q2")(x)[..., 0]
        return q1, q2


class QNetwork(nn.Module):
    """Q(obs, .) over a discrete action table. (..., D) -> (..., num_actions)."""

    hidden: Sequence[int]
    num_actions: int
    view: View = None

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, self.num_actions)(_seen(self.view, obs))


def twist_table(act_dim: int, levels: int) -> np.ndarray:
    """DQN's discrete actions: every combination of `levels` evenly spaced values in [-1, 1].

    Returns (levels**act_dim, act_dim) float32; for omni and 3 levels, the 27 twists in {-1,0,1}^3.
    """
    vals = np.linspace(-1.0, 1.0, levels)
    return np.array(list(itertools.product(vals, repeat=act_dim)), np.float32)
