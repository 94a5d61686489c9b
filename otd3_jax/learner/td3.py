"""The TD3 family (the otd3 and td3 presets): deterministic actor, twin critics, delayed actor and
target updates (Fujimoto et al. 2018), with this trainer's options on top: an action prior, n-step
targets (in the batch, `train.make_sample`), a demonstrator term and a smoothness term in the actor
loss (`losses.make_td3_losses`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from otd3_jax.learner import losses, networks
from otd3_jax.learner.config import TrainConfig
from otd3_jax.learner.types import Agent, Sampler


def demo_weight(env_steps: jax.Array, cfg: TrainConfig) -> jax.Array:
    """() the demonstrator's weight in the actor loss after env_steps transitions: learner.demo_weight,
    decaying linearly to 0 over the first learner.demo_decay of total_steps (0: constant)."""
    lc = cfg.learner
    if lc.demo_decay == 0.0:
        return jnp.float32(lc.demo_weight)
    left = 1.0 - env_steps.astype(jnp.float32) / (lc.demo_decay * cfg.total_steps)
    return lc.demo_weight * jnp.clip(left, 0.0, 1.0)


class Pieces(NamedTuple):
    """What a TD3 agent is built from (`make_agent`; `experiments.bench_train` times each alone)."""

    actor: networks.Actor
    critic: networks.TwinCritic
    critic_loss: Callable  # (critic, target actor, target critic params, batch, key) -> (loss, aux)
    actor_loss: Callable  # (actor params, critic params, batch, demo_weight) -> (loss, aux)
    a_tx: optax.GradientTransformation
    c_tx: optax.GradientTransformation
    demo: Callable | None  # The demonstrator, obs (..., D) -> (..., A), or None.
    collect: bool  # demo_label=collect: the buffer stores [action | demo(obs) (| keep flag)].
    keep: bool  # demo_skip_unsafe or escape_weight != 1: the stored keep flag (or weight) column.
    weighted: bool = False  # escape_weight != 1: that column is the label's weight, not a flag.


def make_pieces(cfg: TrainConfig, env) -> Pieces:
    """The networks, losses and optimizers of TD3 for `cfg` on `env`."""
    lc = cfg.learner
    act_dim, hidden = env.action_size, tuple(lc.hidden)
    view = networks.view_for(lc.egocentric, env)
    prior = None if lc.action_prior == "none" else networks.hint_follower(
        env, f"learner.action_prior={lc.action_prior!r}")
    mix = lc.prior_mix if lc.action_prior == "hint-mix" else 0.0
    actor, critic = networks.Actor(hidden, act_dim, view, prior, mix), networks.TwinCritic(hidden, view)
    demo = networks.demonstrator(lc.demo, env, lc.demo_from_pending)
    # demo_label=collect: the buffer stores [action | demo(obs)] (2 A) and each batch is split back;
    # with demo_skip_unsafe a last column says whether the filter keeps the label (set by the loop).
    collect = demo is not None and lc.demo_label == "collect"
    weighted = collect and lc.escape_weight != 1.0
    keep = collect and (lc.demo_skip_unsafe or weighted)
    critic_loss, actor_loss = losses.make_td3_losses(actor, critic, lc.discount, lc.policy_noise, lc.noise_clip,
                                                     demo, lc.smooth_weight, lc.demo_filter, lc.demo_rows)
    a_tx = optax.chain(optax.clip_by_global_norm(lc.max_grad_norm), optax.adam(lc.actor_lr))
    c_tx = optax.chain(optax.clip_by_global_norm(lc.max_grad_norm), optax.adam(lc.critic_lr))
    return Pieces(actor, critic, critic_loss, actor_loss, a_tx, c_tx, demo, collect, keep, weighted)


def split_stored(batch: dict, act_dim: int, collect: bool, keep: bool, weighted: bool = False) -> dict:
    """A sampled batch with its stored [action | demo | keep] columns split back (demo_label=collect):
    the keep column as a flag (`demo_keep`), or with `weighted` as the label's weight (`demo_scale`)."""
    if not collect:
        return batch
    stored = batch["action"]
    batch = dict(batch, action=stored[:, :act_dim], demo=stored[:, act_dim:2 * act_dim])
    if weighted:
        batch["demo_scale"] = stored[:, 2 * act_dim]
    elif keep:
        batch["demo_keep"] = stored[:, 2 * act_dim] > 0.5
    return batch


def make_agent(cfg: TrainConfig, env) -> Agent:
    """TD3 for `cfg` on `env` (brax `Env`; the prior and the demonstrator need ours with the path hint)."""
    lc = cfg.learner
    obs_dim, act_dim = env.observation_size, env.action_size
    actor, critic, critic_loss, actor_loss, a_tx, c_tx, demo, collect, keep, weighted = make_pieces(cfg, env)

    def init(key):
        dummy_o, dummy_a = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
        ka, kc = jax.random.split(key)
        p = {"actor": actor.init(ka, dummy_o), "critic": critic.init(kc, dummy_o, dummy_a)}
        return p, p, {"actor": a_tx.init(p["actor"]), "critic": c_tx.init(p["critic"])}

    def policy(params, obs):
        """Deterministic action (..., A) in [-1, 1]."""
        return actor.apply(params["actor"], obs)

    def act(params, obs, key, env_steps):
        """Uniform actions during the warm-up (`learning_starts`), then mu(s) + N(0, expl_noise^2), clipped;
        stored with the demonstrator's label of obs beside them when demo_label=collect."""
        k_r, k_n = jax.random.split(key)
        warm = env_steps < cfg.learning_starts
        mu = actor.apply(params["actor"], obs)
        noisy = jnp.clip(mu + lc.expl_noise * jax.random.normal(k_n, mu.shape), -1.0, 1.0)
        a = jnp.where(warm, jax.random.uniform(k_r, mu.shape, minval=-1.0, maxval=1.0), noisy)
        if not collect:
            return a, a
        return a, jnp.concatenate([a, demo(obs)] + ([jnp.ones_like(a[..., :1])] if keep else []), axis=-1)

    def update(ts, sample: Sampler, key, i=None):
        """A critic update; the actor and the targets every `policy_delay` critic updates.

        `i` (the update's place in its step, `Agent.update`) decides when updates_per_step is a multiple
        of policy_delay: each step then begins at a multiple, so (i + 1) % policy_delay == 0 is the
        counter's own test, and stays one branch when seeds are vmapped (the counter's would run the
        actor update at every critic update and discard half of them)."""
        k_b, k_n = jax.random.split(key)
        batch = split_stored(sample(k_b), act_dim, collect, keep, weighted)
        (c_loss, aux), g = jax.value_and_grad(critic_loss, has_aux=True)(
            ts.params["critic"], ts.target["actor"], ts.target["critic"], batch, k_n)
        upd, c_opt = c_tx.update(g, ts.opt["critic"], ts.params["critic"])
        critic_p = optax.apply_updates(ts.params["critic"], upd)
        updates = ts.updates + 1

        def delayed(_):
            (a_loss, _), ga = jax.value_and_grad(actor_loss, has_aux=True)(ts.params["actor"], critic_p, batch,
                                                                          demo_weight(ts.env_steps, cfg))
            upd_a, a_opt = a_tx.update(ga, ts.opt["actor"], ts.params["actor"])
            actor_p = optax.apply_updates(ts.params["actor"], upd_a)
            target = {"actor": losses.polyak(ts.target["actor"], actor_p, lc.tau),
                      "critic": losses.polyak(ts.target["critic"], critic_p, lc.tau)}
            return actor_p, a_opt, target, a_loss, jnp.float32(1.0)

        def skip(_):
            return ts.params["actor"], ts.opt["actor"], ts.target, jnp.float32(0.0), jnp.float32(0.0)

        static = i is not None and lc.updates_per_step % lc.policy_delay == 0
        due = (i + 1) % lc.policy_delay == 0 if static else updates % lc.policy_delay == 0
        actor_p, a_opt, target, a_loss, did = jax.lax.cond(due, delayed, skip, None)
        ts = ts.replace(params={"actor": actor_p, "critic": critic_p}, target=target,
                        opt={"actor": a_opt, "critic": c_opt}, updates=updates)
        m = dict(critic_loss=c_loss, actor_loss=a_loss * did, q=aux["q"], actor_count=did,
                 relabelled=jnp.mean(batch["relabelled"].astype(jnp.float32)))
        return ts, m

    return Agent(init=init, act=act, update=update, policy=policy, store_dim=(2 * act_dim + int(keep)) if collect else act_dim)
