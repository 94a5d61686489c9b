"""The training loop as pure functions: `make_trainer(config)` and `make_train(config) -> train(key)`.

One `TrainState` pytree holds everything (params, targets, optimizer states, replay buffer, env
states, key, counters): one scan carry, one checkpoint, one thing to shard. A *chunk* is
`chunk_steps` vectorised env steps under `lax.scan`; each step acts in all copies, writes one buffer
column and runs `updates_per_step` gradient updates. The Python driver (`otd3_jax.learner.run`) calls
jitted chunks and does logging, evaluation and checkpoints in between; `train(key)` runs every chunk
inside one jittable, vmappable function (many seeds in one program).

The learner needs only brax's `Env` interface (`reset`, `step`, `observation_size`, `action_size`,
`info["truncation"]`); `info["last_obs"]` is used as the true next observation when present, and
hindsight relabelling additionally needs the env's goal functions (`achieved_goal`, `relabel`,
`relabel_transition`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from otd3_jax import env as E
from otd3_jax.env import observation
from otd3_jax.learner import buffer as B
from otd3_jax.learner import losses as L
from otd3_jax.learner.config import TrainConfig, env_kwargs, eval_scenario_of, scenario_names, validate
from otd3_jax.learner.networks import Actor, QNetwork, TwinCritic, twist_table
from otd3_jax.learner.relabel import GoalFns, relabel_batch


@struct.dataclass
class TrainState:
    params: dict  # {"actor", "critic"} (TD3) or {"q"} (DQN)
    target: dict  # Target copies of `params`.
    opt: dict  # Optimizer states, same keys.
    buffer: B.Buffer
    env_state: Any  # brax State batched over num_envs copies.
    key: jax.Array
    env_steps: jax.Array  # () int32 transitions collected (all copies).
    updates: jax.Array  # () int32 critic / Q updates done.
    episodes: jax.Array  # () int32 episodes ended (all copies), for legacy curricula (first_episodes).
    stage: jax.Array  # () int32 curriculum stage.


class Trainer(NamedTuple):
    config: TrainConfig
    env: Any
    eval_env: Any
    init: Callable  # key -> TrainState
    chunk: Callable  # TrainState -> (TrainState, metrics dict of sums)
    evaluate: Callable  # (params, key) -> metrics dict
    policy: Callable  # (params, obs) -> action, deterministic
    update: Callable  # (TrainState, key) -> (TrainState, metrics): one gradient update
    stages: tuple  # ScenarioData per curriculum stage
    mesh: Any  # jax.sharding.Mesh over the 'data' axis, or None on one device
    state_sharding: Callable  # TrainState -> pytree of NamedSharding (None without a mesh)


def data_mesh(num_envs: int, devices=None):
    """A 1-D 'data' mesh over all local devices (None for one device); num_envs must divide."""
    devices = jax.local_devices() if devices is None else devices
    if len(devices) <= 1:
        return None
    if num_envs % len(devices):
        raise ValueError(f"num_envs={num_envs} must be divisible by the number of devices ({len(devices)})")
    return jax.sharding.Mesh(devices, ("data",))


def _state_sharding(mesh, ts: "TrainState"):
    """Env copies and the buffer's copy axis sharded over 'data'; everything else replicated."""
    from jax.sharding import NamedSharding, PartitionSpec as P

    rep = NamedSharding(mesh, P())
    shard = NamedSharding(mesh, P("data"))
    by_ndim = lambda t: jax.tree.map(lambda x: shard if x.ndim >= 1 else rep, t)  # noqa: E731
    buffer = jax.tree.map(lambda s: NamedSharding(mesh, s), B.buffer_spec(ts.buffer),
                          is_leaf=lambda x: isinstance(x, P))  # Copy axis: axis 1 of the packed fields.
    return ts.replace(
        params=jax.tree.map(lambda _: rep, ts.params), target=jax.tree.map(lambda _: rep, ts.target),
        opt=jax.tree.map(lambda _: rep, ts.opt), buffer=buffer, env_state=by_ndim(ts.env_state),
        key=rep, env_steps=rep, updates=rep, episodes=rep, stage=rep)


def build_env(cfg: TrainConfig, scenario: str):
    """The env for a scenario, padded to fit every scenario the run uses (training, curriculum,
    evaluation), so that switching between them never recompiles."""
    used = {*scenario_names(cfg.scenario), eval_scenario_of(cfg)}
    if cfg.curriculum.enabled:
        used.add(cfg.curriculum.first)
    return E.make(scenario_names(scenario)[0], share_with=tuple(sorted(used)), **env_kwargs(cfg))


def make_trainer(cfg: TrainConfig, mesh=None, env=None, eval_env=None) -> Trainer:
    """Build the pure pieces of training for a validated config (nothing is compiled here).

    With a `mesh` (see `data_mesh`), env copies and the buffer are sharded over its 'data' axis:
    each device samples its share of every batch from its own buffer shard (`shard_map`), and the
    loss's batch mean makes XLA all-reduce the gradients; parameters stay replicated.
    `env` / `eval_env` may be any brax `Env` (default: ours, built from the config's scenarios);
    the curriculum and hindsight relabelling need ours.
    """
    cfg = validate(cfg)
    ndev = 1 if mesh is None else mesh.devices.size
    if cfg.num_envs % ndev or cfg.learner.batch_size % ndev:
        raise ValueError(f"num_envs={cfg.num_envs} and learner.batch_size={cfg.learner.batch_size} must be "
                         f"divisible by the number of devices ({ndev})")
    env = build_env(cfg, cfg.scenario) if env is None else env
    own_eval = eval_env is None and hasattr(env, "scenario")
    eval_env = (build_env(cfg, eval_scenario_of(cfg)) if own_eval
                else (eval_env or env))
    ours = hasattr(env, "reset_with")
    N, D, A = cfg.num_envs, env.observation_size, env.action_size
    lc = cfg.learner
    is_dqn = cfg.algo == "dqn"
    her = cfg.her.strategy if cfg.her.strategy != "none" else None
    if her and not all(hasattr(env, f) for f in ("achieved_goal", "relabel", "relabel_transition")):
        raise ValueError(f"her.strategy={cfg.her.strategy!r} needs an env with goal functions")
    fns = GoalFns(env.achieved_goal, env.relabel, env.relabel_transition) if her else None
    columns = B.columns_for(cfg.buffer_size, N)
    if ours:  # Scenario data per copy (N, ...): a mixture assigns copy i to scenario i mod k.
        # A layout list (procgen-dev) spreads its layouts over the copies too.
        stages = (env.scenario_batch([cfg.curriculum.first], N),) if cfg.curriculum.enabled else ()
        stages += (env.scenario_batch(scenario_names(cfg.scenario), N),)
    else:
        if len(scenario_names(cfg.scenario)) > 1:
            raise ValueError(f"scenario={cfg.scenario!r}: a mixture needs our env")
        stages = (None,)

    # NETWORKS AND OPTIMIZERS
    hidden = tuple(lc.hidden)
    if lc.egocentric and not hasattr(env, "layout"):
        raise ValueError("learner.egocentric=true needs our env (its observation layout)")
    view = functools.partial(observation.egocentric, layout=env.layout) if lc.egocentric else None
    prior = None
    if lc.action_prior != "none":
        if not getattr(getattr(env, "layout", None), "guided", False):
            raise ValueError(f"learner.action_prior={lc.action_prior!r} needs our env with env.path_hint=true")
        prior = functools.partial(observation.hint_action, layout=env.layout)
    mix = lc.prior_mix if lc.action_prior == "hint-mix" else 0.0
    if is_dqn:
        table = jnp.asarray(twist_table(A, lc.dqn_levels))
        qnet = QNetwork(hidden, table.shape[0], view)
        dqn_loss = L.make_dqn_loss(qnet, lc.discount)
        q_tx = optax.chain(optax.clip_by_global_norm(lc.max_grad_norm), optax.adam(lc.dqn_lr))
        store_dim = 1
    else:
        actor, critic = Actor(hidden, A, view, prior, mix), TwinCritic(hidden, view)
        demo = None
        if lc.demo != "none":
            if not getattr(getattr(env, "layout", None), "guided", False):
                raise ValueError(f"learner.demo={lc.demo!r} needs our env with env.path_hint=true")
            demo = functools.partial(observation.hint_action, layout=env.layout)
        critic_loss, actor_loss = L.make_td3_losses(actor, critic, lc.discount, lc.policy_noise, lc.noise_clip, demo,
                                                    lc.smooth_weight, lc.demo_filter)
        a_tx = optax.chain(optax.clip_by_global_norm(lc.max_grad_norm), optax.adam(lc.actor_lr))
        c_tx = optax.chain(optax.clip_by_global_norm(lc.max_grad_norm), optax.adam(lc.critic_lr))
        store_dim = A

    def policy(params, obs):
        """Deterministic action (..., A) in [-1, 1]."""
        if is_dqn:
            return table[jnp.argmax(qnet.apply(params["q"], obs), axis=-1)]
        return actor.apply(params["actor"], obs)

    def init_params(key):
        dummy_o, dummy_a = jnp.zeros((1, D)), jnp.zeros((1, A))
        if is_dqn:
            p = {"q": qnet.init(key, dummy_o)}
            return p, p, {"q": q_tx.init(p["q"])}
        ka, kc = jax.random.split(key)
        p = {"actor": actor.init(ka, dummy_o), "critic": critic.init(kc, dummy_o, dummy_a)}
        return p, p, {"actor": a_tx.init(p["actor"]), "critic": c_tx.init(p["critic"])}

    def reset_envs(key, scenario):
        if not ours:
            return jax.vmap(env.reset)(jax.random.split(key, N))
        return jax.vmap(env.reset_with)(jax.random.split(key, N), scenario)

    def init(key) -> TrainState:
        k_p, k_e, key = jax.random.split(key, 3)
        params, target, opt = init_params(k_p)
        env_state = reset_envs(k_e, stages[0])
        buf = B.init(N, columns, D, store_dim, env.achieved_goal(env_state.obs) if her else jnp.zeros((N, 2)))
        z = jnp.zeros((), jnp.int32)
        return TrainState(params=params, target=target, opt=opt, buffer=buf, env_state=env_state, key=key,
                          env_steps=z, updates=z, episodes=z, stage=z)

    # UPDATES
    def sample_local(buf, key, batch_size):
        k_i, k_h = jax.random.split(key)
        rows, cols = B.sample_indices(buf, k_i, batch_size)
        if lc.n_step > 1:  # No relabelling (validate): scale, learn overrides as collisions, then sum.
            steps = B.gather_steps(buf, rows, cols, lc.n_step)
            steps = override_transitions(dict(steps, reward=steps["reward"] * lc.reward_scale),
                                         lc.override_reward, lc.reward_scale)
            return dict(L.n_step_batch(steps, lc.discount), relabelled=jnp.zeros((batch_size,), bool))
        batch = B.gather(buf, rows, cols)
        batch = relabel_batch(buf, rows, cols, batch, k_h, her or "none", cfg.her.k, fns, lc.reward_scale,
                              cfg.her.ratio)
        return override_transitions(batch, lc.override_reward, lc.reward_scale)

    if mesh is None:
        def sample(buf, key):
            return sample_local(buf, key, lc.batch_size)
    else:
        from jax.sharding import PartitionSpec as P

        def sample(buf, key):
            specs = B.buffer_spec(buf)

            def local(b, k):  # One device: its buffer shard, its share of the batch.
                return sample_local(b, jax.random.fold_in(k, jax.lax.axis_index("data")), lc.batch_size // ndev)

            return jax.shard_map(local, mesh=mesh, in_specs=(specs, P()), out_specs=P("data"))(buf, key)

    def demo_weight(env_steps):
        """() the demonstrator's weight in the actor loss after env_steps transitions."""
        if lc.demo_decay == 0.0:
            return jnp.float32(lc.demo_weight)
        left = 1.0 - env_steps.astype(jnp.float32) / (lc.demo_decay * cfg.total_steps)
        return lc.demo_weight * jnp.clip(left, 0.0, 1.0)

    def td3_update(ts: TrainState, key) -> tuple[TrainState, dict]:
        k_b, k_n = jax.random.split(key)
        batch = sample(ts.buffer, k_b)
        (c_loss, aux), g = jax.value_and_grad(critic_loss, has_aux=True)(
            ts.params["critic"], ts.target["actor"], ts.target["critic"], batch, k_n)
        upd, c_opt = c_tx.update(g, ts.opt["critic"], ts.params["critic"])
        critic_p = optax.apply_updates(ts.params["critic"], upd)
        updates = ts.updates + 1

        def delayed(_):  # Actor and target updates every policy_delay critic updates.
            (a_loss, _), ga = jax.value_and_grad(actor_loss, has_aux=True)(ts.params["actor"], critic_p, batch,
                                                                          demo_weight(ts.env_steps))
            upd_a, a_opt = a_tx.update(ga, ts.opt["actor"], ts.params["actor"])
            actor_p = optax.apply_updates(ts.params["actor"], upd_a)
            target = {"actor": L.polyak(ts.target["actor"], actor_p, lc.tau),
                      "critic": L.polyak(ts.target["critic"], critic_p, lc.tau)}
            return actor_p, a_opt, target, a_loss, jnp.float32(1.0)

        def skip(_):
            return ts.params["actor"], ts.opt["actor"], ts.target, jnp.float32(0.0), jnp.float32(0.0)

        actor_p, a_opt, target, a_loss, did = jax.lax.cond(updates % lc.policy_delay == 0, delayed, skip, None)
        ts = ts.replace(params={"actor": actor_p, "critic": critic_p}, target=target,
                        opt={"actor": a_opt, "critic": c_opt}, updates=updates)
        m = dict(critic_loss=c_loss, actor_loss=a_loss * did, q=aux["q"], actor_count=did,
                 relabelled=jnp.mean(batch["relabelled"].astype(jnp.float32)))
        return ts, m

    def dqn_update(ts: TrainState, key) -> tuple[TrainState, dict]:
        batch = sample(ts.buffer, key)
        (loss, aux), g = jax.value_and_grad(dqn_loss, has_aux=True)(ts.params["q"], ts.target["q"], batch)
        upd, q_opt = q_tx.update(g, ts.opt["q"], ts.params["q"])
        q_p = optax.apply_updates(ts.params["q"], upd)
        updates = ts.updates + 1
        if lc.target_update_every:
            tgt = jax.tree.map(lambda t, o: jnp.where(updates % lc.target_update_every == 0, o, t), ts.target["q"], q_p)
        else:
            tgt = L.polyak(ts.target["q"], q_p, lc.tau)
        ts = ts.replace(params={"q": q_p}, target={"q": tgt}, opt={"q": q_opt}, updates=updates)
        m = dict(critic_loss=loss, actor_loss=jnp.float32(0.0), q=aux["q"], actor_count=jnp.float32(0.0),
                 relabelled=jnp.mean(batch["relabelled"].astype(jnp.float32)))
        return ts, m

    update = dqn_update if is_dqn else td3_update

    def learn(ts: TrainState, key) -> tuple[TrainState, dict]:
        ts, m = jax.lax.scan(update, ts, jax.random.split(key, lc.updates_per_step))
        m = jax.tree.map(jnp.sum, m)
        m["loss_count"] = jnp.float32(lc.updates_per_step)
        return ts, m

    def no_learn(ts: TrainState, key):
        z = jnp.float32(0.0)
        return ts, dict(critic_loss=z, actor_loss=z, q=z, actor_count=z, relabelled=z, loss_count=z)

    # ACTING
    def act(ts: TrainState, key) -> tuple[jax.Array, jax.Array]:
        """(env actions (N, A), stored actions (N, store_dim))."""
        obs = ts.env_state.obs
        k_r, k_n = jax.random.split(key)
        warm = ts.env_steps < cfg.learning_starts
        if is_dqn:
            eps = epsilon(ts.env_steps, cfg)
            greedy = jnp.argmax(qnet.apply(ts.params["q"], obs), axis=-1)
            rand = jax.random.randint(k_r, (N,), 0, table.shape[0])
            idx = jnp.where(jax.random.uniform(k_n, (N,)) < eps, rand, greedy)
            return table[idx], idx[:, None].astype(jnp.float32)
        mu = actor.apply(ts.params["actor"], obs)
        noisy = jnp.clip(mu + lc.expl_noise * jax.random.normal(k_n, mu.shape), -1.0, 1.0)
        a = jnp.where(warm, jax.random.uniform(k_r, mu.shape, minval=-1.0, maxval=1.0), noisy)
        return a, a

    def switch_due(ts: TrainState, episodes: jax.Array) -> jax.Array:
        """() bool: the curriculum leaves its first stage after this step (`episodes`: ended so far)."""
        if cfg.curriculum.first_episodes is not None:  # Legacy configs: an episode count over all copies.
            return (ts.stage == 0) & (episodes >= cfg.curriculum.first_episodes)
        return (ts.stage == 0) & (ts.env_steps + N >= first_stage_steps(cfg))

    def env_step(ts: TrainState, _) -> tuple[TrainState, dict]:
        # COLLECT
        key, k_act, k_learn = jax.random.split(ts.key, 3)
        action, stored = act(ts, k_act)
        nxt = E.step_batch(env)(ts.env_state, action)
        next_obs = nxt.info.get("last_obs", nxt.obs)
        trunc = nxt.info.get("truncation", jnp.zeros_like(nxt.done))
        done = nxt.done > 0.5
        terminal = done & (trunc < 0.5)
        episodes = ts.episodes + jnp.sum(done).astype(jnp.int32)
        # CURRICULUM: after the step that completes the first stage, every copy restarts in the second
        # stage's scene. Its open episodes end there like a time-out (stored as done, not terminal: the
        # learner bootstraps from the true next_obs; HER may relabel them with a position reached in
        # the first scene, D7), so no buffer episode mixes two scenes (its goal, d0 and final position).
        nxt_state, stage = nxt, ts.stage
        if len(stages) > 1:
            key, k_switch = jax.random.split(key)
            go = switch_due(ts, episodes)
            nxt_state = jax.lax.cond(go, lambda s: reset_envs(k_switch, stages[1]), lambda s: s, nxt)
            done_in_buffer = done | go
            stage = jnp.where(go, jnp.ones_like(stage), stage)
        else:
            done_in_buffer = done
        # STORE (final position for HER: before the collision when the episode ended in one, D7)
        if her:
            collided = (nxt.metrics["static_collisions"] + nxt.metrics["ped_collisions"]) > 0.5
            final = jnp.where(collided[:, None], env.achieved_goal(ts.env_state.obs), env.achieved_goal(next_obs))
            succeeded = nxt.metrics["goals"] > 0.5
            start = env.achieved_goal(nxt_state.obs)
        else:
            final = start = jnp.zeros((N, 2))
            succeeded = collided = jnp.zeros((N,), bool)
        overridden = nxt.info.get("overridden", jnp.zeros_like(nxt.done)) > 0.5
        buf = B.insert(ts.buffer, ts.env_state.obs, stored, nxt.reward, next_obs, terminal, done_in_buffer, succeeded,
                       final, start, overridden, collided)
        first_stage = ts.stage == 0
        ts = ts.replace(buffer=buf, env_state=nxt_state, key=key, env_steps=ts.env_steps + N, episodes=episodes,
                        stage=stage)
        # LEARN
        ready = (ts.env_steps >= cfg.learning_starts) & (B.size(buf) >= lc.batch_size)
        if lc.updates_per_step > 0:
            ts, lm = jax.lax.cond(ready, learn, no_learn, ts, k_learn)
        else:  # Collection only: the updates are not even traced.
            ts, lm = no_learn(ts, k_learn)
        m = {k: jnp.sum(nxt.metrics.get(k, jnp.zeros(N))) for k in
             ("goals", "static_collisions", "ped_collisions", "timeouts", "episodes", "overrides")}
        m["episodes"] = jnp.sum(nxt.done)
        m["reward"] = jnp.mean(nxt.reward)
        m["steps"] = jnp.float32(1.0)
        m["transitions"] = jnp.float32(N)
        # Transitions collected in the curriculum's second stage (the switch step's belong to the first).
        m["second_stage_transitions"] = jnp.where(first_stage, 0.0, jnp.float32(N))
        return ts, {**m, **lm}

    def chunk(ts: TrainState) -> tuple[TrainState, dict]:
        ts, m = jax.lax.scan(env_step, ts, None, length=cfg.chunk_steps)
        return ts, {k: jnp.sum(v) for k, v in m.items()}

    eval_layouts = eval_env.scenario_batch(scenario_names(eval_scenario_of(cfg)), cfg.eval_envs) if own_eval else None

    def evaluate(params, key) -> dict:
        """Deterministic policy, `eval_envs` copies, `eval_steps` steps on the eval scenario."""
        keys = jax.random.split(key, cfg.eval_envs)
        if eval_layouts is None:
            st = jax.vmap(eval_env.reset)(keys)
        else:  # Our env: copy i in layout i mod count of the eval scenario (one for a preset).
            st = jax.vmap(eval_env.reset_with)(keys, eval_layouts)

        def body(st, _):
            st = E.step_batch(eval_env)(st, policy(params, st.obs))
            keys = ("goals", "static_collisions", "ped_collisions", "timeouts")
            m = {k: jnp.sum(st.metrics.get(k, jnp.zeros_like(st.reward))) for k in keys}
            return st, {**m, "episodes": jnp.sum(st.done), "reward": jnp.mean(st.reward)}

        _, m = jax.lax.scan(body, st, None, length=cfg.eval_steps)
        m = {k: jnp.sum(v) for k, v in m.items()}
        ended = jnp.maximum(m["episodes"], 1.0)
        return dict(success_rate=m["goals"] / ended,
                    collision_rate=(m["static_collisions"] + m["ped_collisions"]) / ended,
                    timeout_rate=m["timeouts"] / ended, goals=m["goals"], episodes=m["episodes"],
                    avg_reward=m["reward"] / cfg.eval_steps)

    def state_sharding(ts):
        return None if mesh is None else _state_sharding(mesh, ts)

    return Trainer(cfg, env, eval_env, init, chunk, evaluate, policy, update, stages, mesh, state_sharding)


def epsilon(env_steps: jax.Array, cfg: TrainConfig) -> jax.Array:
    """DQN's exploration rate () after `env_steps` transitions (all copies).

    1 during the uniform-random warm-up (`learning_starts`), then linear from eps_start to eps_end over
    `eps_decay_steps` transitions counted from `learning_starts`, then eps_end.
    """
    lc = cfg.learner
    frac = jnp.clip((env_steps - cfg.learning_starts) / lc.eps_decay_steps, 0.0, 1.0)
    return jnp.where(env_steps < cfg.learning_starts, 1.0, lc.eps_start + frac * (lc.eps_end - lc.eps_start))


# Named random streams drawn from one key with `jax.random.fold_in(key, tag)`. Why not positions in a
# split: with jax_threefry_partitionable (the default since jax 0.5) split(k, 1)[0] == split(k, 16)[0]
# and fold_in(k, i) == split(k, n)[i], so keys taken by index from different splits of one key
# coincide. Tags at 2^31 and above lie beyond any index a split can reach in practice (2^31 keys).
KEY_TAGS = {"train": 2**31 + 1, "eval": 2**31 + 2}


def train_key(key: jax.Array) -> jax.Array:
    """The training stream of `key` (initialisation, collection, updates)."""
    return jax.random.fold_in(key, KEY_TAGS["train"])


def eval_key(key: jax.Array) -> jax.Array:
    """The evaluation stream of `key`: never equal to `train_key(key)` nor to a split of `key`."""
    return jax.random.fold_in(key, KEY_TAGS["eval"])


def first_stage_steps(cfg: TrainConfig) -> int:
    """Env transitions (all copies) of the curriculum's first stage: ceil(first_fraction x total_steps).

    The switch comes after the vectorised step that reaches it, so the stage holds that many
    transitions rounded up to a multiple of num_envs. On resume with a larger total_steps (run.py
    allows that) a run still in its first stage stretches it to the new total's share.
    """
    return math.ceil(cfg.curriculum.first_fraction * cfg.total_steps)


def chunk_plan(cfg: TrainConfig) -> tuple[int, int]:
    """(chunks, transitions) a run of `cfg` really trains: total_steps rounded up to whole chunks.

    A chunk is num_envs x chunk_steps transitions, compiled once, so the run's length is a whole
    number of chunks: total_steps is rounded *up* (never fewer transitions than asked for), at least
    one chunk. Not an error: the defaults (600,000 over 256 x 50 = 12,800) and saved runs (2.8 M,
    3 M) do not divide. `length_note` says it in words for the run's log.
    """
    per_chunk = cfg.num_envs * cfg.chunk_steps
    chunks = max(1, -(-cfg.total_steps // per_chunk))
    return chunks, chunks * per_chunk


def override_transitions(batch: dict, override_reward: float | None, reward_scale: float) -> dict:
    """A batch whose safety-filtered transitions (`overridden` (B,) bool) are learned as the collision
    they prevented: reward `override_reward` (scaled like the others) and terminal. None: unchanged."""
    if override_reward is None:
        return batch
    ov = batch["overridden"]
    return dict(batch, reward=jnp.where(ov, override_reward * reward_scale, batch["reward"]),
                terminal=batch["terminal"] | ov)


def num_chunks(cfg: TrainConfig) -> int:
    """Chunks a run trains (`chunk_plan`)."""
    return chunk_plan(cfg)[0]


def length_note(cfg: TrainConfig) -> str:
    """'' when total_steps is a whole number of chunks, else a line naming the rounding, for the log."""
    chunks, steps = chunk_plan(cfg)
    if steps == cfg.total_steps:
        return ""
    per_chunk = cfg.num_envs * cfg.chunk_steps
    lower = f"{steps - per_chunk:,} or " if chunks > 1 else ""
    return (f"total_steps={cfg.total_steps:,} is not a multiple of num_envs x chunk_steps = {cfg.num_envs} x "
            f"{cfg.chunk_steps} = {per_chunk:,}: training runs {chunks} chunks = {steps:,} transitions "
            f"(exact values nearby: {lower}{steps:,})")


def make_train(cfg: TrainConfig, env=None, eval_env=None) -> Callable[[jax.Array], tuple[TrainState, dict, dict]]:
    """`train(key) -> (final TrainState, per-chunk metrics (num_chunks,), final eval metrics)`.

    Pure and jittable; `jax.vmap(train)(keys)` trains several seeds in one compiled program. Training
    uses `train_key(key)`, the final evaluation `eval_key(key)`. `env` / `eval_env`: any brax `Env`
    (default: ours, from the config's scenarios), as in `make_trainer`.
    """
    tr = make_trainer(cfg, env=env, eval_env=eval_env)
    n = num_chunks(cfg)

    def train(key):
        ts = tr.init(train_key(key))
        ts, metrics = jax.lax.scan(lambda ts, _: tr.chunk(ts), ts, None, length=n)
        return ts, metrics, tr.evaluate(ts.params, eval_key(key))

    return train


def summarize(m: dict) -> dict:
    """Per-chunk sums -> readable metrics (rates over ended episodes, mean losses)."""
    get = lambda k: float(m[k])  # noqa: E731
    ended = max(get("episodes"), 1.0)
    lc, ac = max(get("loss_count"), 1.0), max(get("actor_count"), 1.0)
    lives = max(get("static_collisions") + get("ped_collisions"), 1.0)
    return {
        "training/avg_reward": get("reward") / max(get("steps"), 1.0),
        "training/success_rate": get("goals") / ended,
        "training/collision_rate": (get("static_collisions") + get("ped_collisions")) / ended,
        "training/static_collision_rate": get("static_collisions") / ended,
        "training/ped_collision_rate": get("ped_collisions") / ended,
        "training/timeout_rate": get("timeouts") / ended,
        "training/goals_per_life": get("goals") / lives,
        "training/episodes": get("episodes"),
        "training/override_rate": get("overrides") / max(get("transitions"), 1.0),
        "training/critic_loss": get("critic_loss") / lc,
        "training/actor_loss": get("actor_loss") / ac,
        "training/q": get("q") / lc,
        "training/relabelled_frac": get("relabelled") / lc,
    }


def replace_config(cfg: TrainConfig, **kw) -> TrainConfig:
    """dataclasses.replace for nested keys written as 'learner.batch_size'."""
    cfg = dataclasses.replace(cfg)
    for k, v in kw.items():
        parts = k.split(".")
        obj = cfg
        for p in parts[:-1]:
            sub = dataclasses.replace(getattr(obj, p))
            setattr(obj, p, sub)
            obj = sub
        setattr(obj, parts[-1], v)
    return validate(cfg)
