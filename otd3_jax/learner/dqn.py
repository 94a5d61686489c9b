"""Double DQN over a table of discrete twists (`networks.twist_table`), epsilon-greedy exploration,
Polyak or periodic hard target updates (`losses.make_dqn_loss`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from otd3_jax.learner import losses, networks
from otd3_jax.learner.config import TrainConfig
from otd3_jax.learner.types import Agent, Sampler


def epsilon(env_steps: jax.Array, cfg: TrainConfig) -> jax.Array:
    """DQN's exploration rate () after `env_steps` transitions (all copies).

    1 during the uniform-random warm-up (`learning_starts`), then linear from eps_start to eps_end over
    `eps_decay_steps` transitions counted from `learning_starts`, then eps_end.
    """
    lc = cfg.learner
    frac = jnp.clip((env_steps - cfg.learning_starts) / lc.eps_decay_steps, 0.0, 1.0)
    return jnp.where(env_steps < cfg.learning_starts, 1.0, lc.eps_start + frac * (lc.eps_end - lc.eps_start))


def make_agent(cfg: TrainConfig, env) -> Agent:
    """Double DQN for `cfg` on `env` (brax `Env`); the buffer stores the twist's index (store_dim 1)."""
    lc = cfg.learner
    obs_dim = env.observation_size
    table = jnp.asarray(networks.twist_table(env.action_size, lc.dqn_levels))  # (num_actions, A)
    qnet = networks.QNetwork(tuple(lc.hidden), table.shape[0], networks.view_for(lc.egocentric, env))
    dqn_loss = losses.make_dqn_loss(qnet, lc.discount)
    q_tx = optax.chain(optax.clip_by_global_norm(lc.max_grad_norm), optax.adam(lc.dqn_lr))

    def init(key):
        p = {"q": qnet.init(key, jnp.zeros((1, obs_dim)))}
        return p, p, {"q": q_tx.init(p["q"])}

    def policy(params, obs):
        """Deterministic action (..., A): the twist of highest Q."""
        return table[jnp.argmax(qnet.apply(params["q"], obs), axis=-1)]

    def act(params, obs, key, env_steps):
        """Epsilon-greedy twists (`epsilon`); stored as their index (N, 1) float32."""
        k_r, k_n = jax.random.split(key)
        n = obs.shape[0]
        eps = epsilon(env_steps, cfg)
        greedy = jnp.argmax(qnet.apply(params["q"], obs), axis=-1)
        rand = jax.random.randint(k_r, (n,), 0, table.shape[0])
        idx = jnp.where(jax.random.uniform(k_n, (n,)) < eps, rand, greedy)
        return table[idx], idx[:, None].astype(jnp.float32)

    def update(ts, sample: Sampler, key, i=None):
        """A Q update; the target follows by Polyak averaging, or copies every `target_update_every`
        (`i`, the update's place in its step, unused: the copy is a cheap select)."""
        batch = sample(key)
        (loss, aux), g = jax.value_and_grad(dqn_loss, has_aux=True)(ts.params["q"], ts.target["q"], batch)
        upd, q_opt = q_tx.update(g, ts.opt["q"], ts.params["q"])
        q_p = optax.apply_updates(ts.params["q"], upd)
        updates = ts.updates + 1
        if lc.target_update_every:
            tgt = jax.tree.map(lambda t, o: jnp.where(updates % lc.target_update_every == 0, o, t), ts.target["q"], q_p)
        else:
            tgt = losses.polyak(ts.target["q"], q_p, lc.tau)
        ts = ts.replace(params={"q": q_p}, target={"q": tgt}, opt={"q": q_opt}, updates=updates)
        m = dict(critic_loss=loss, actor_loss=jnp.float32(0.0), q=aux["q"], actor_count=jnp.float32(0.0),
                 relabelled=jnp.mean(batch["relabelled"].astype(jnp.float32)))
        return ts, m

    return Agent(init=init, act=act, update=update, policy=policy, store_dim=1)
