"""The interface every agent module gives the shared training loop (brax's `training/types.py`)."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax

Params = dict  # Online parameters by network name: {"actor", "critic"} (TD3) or {"q"} (DQN).
Sampler = Callable[[jax.Array], dict]  # key -> a replay batch (B, ...) (`train.make_sample`).


class Agent(NamedTuple):
    """One algorithm's pure pieces, built by its module's `make_agent(cfg, env)` (`td3`, `dqn`).

    The loop in `train.py` owns collection, the buffer, the curriculum and evaluation; an agent owns its
    networks, optimizers, exploration and gradient update. Its update draws its own batches through
    `sample` so that each algorithm keeps its own split of the update key.
    """

    init: Callable[[jax.Array], tuple[Params, Params, dict]]  # key -> (params, target, optimizer states)
    # (params, obs (N, D), key, env_steps ()) -> (env actions (N, A), stored actions (N, store_dim)).
    act: Callable[[Params, jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    # (TrainState, sample, key, i) -> (TrainState with new params, target, opt and updates, metrics): one
    # gradient update; metrics critic_loss, actor_loss, q, actor_count, relabelled (all ()). i: () int32,
    # the update's place among a step's updates_per_step, or None (alone). It is the same in every seed, so
    # a schedule read from it stays a branch under vmap, where one read from ts.updates (batched) would
    # turn lax.cond into a select that computes both sides.
    update: Callable[[Any, Sampler, jax.Array, Any], tuple[Any, dict]]
    policy: Callable[[Params, jax.Array], jax.Array]  # (params, obs (..., D)) -> deterministic action (..., A)
    store_dim: int  # Width of the action the buffer stores: A (TD3; 2 A with the demonstrator's label) or 1 (DQN).
