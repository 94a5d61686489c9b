"""The training loop as pure functions: `make_trainer(config)` and `make_train(config) -> train(key)`.

One `TrainState` pytree holds everything (params, targets, optimizer states, replay buffer, env
states, key, counters): one scan carry, one checkpoint, one thing to shard. A *chunk* is
`chunk_steps` vectorised env steps under `lax.scan`; each step acts in all copies, writes one buffer
column and runs `updates_per_step` gradient updates. The Python driver (`otd3_jax.learner.run`) calls
jitted chunks and does logging, evaluation and checkpoints in between; `train(key)` runs every chunk
inside one jittable, vmappable function (many seeds in one program).

This module is the loop every algorithm shares (collection, buffer, curriculum, evaluation); each
algorithm's networks, exploration and update live in its own module behind `types.Agent`
(`td3.py` for otd3 and td3, `dqn.py`), picked by `AGENTS[cfg.algo]`.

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
from flax import struct

import otd3_jax.env
from otd3_jax import evaluate as protocol
from otd3_jax.env import kinematics
from otd3_jax.learner import buffer, dqn, td3
from otd3_jax.learner.config import TrainConfig, deployed, env_kwargs, eval_scenario_of, scenario_names, validate
from otd3_jax.learner.dqn import epsilon  # noqa: F401  (public here too: train.epsilon)
from otd3_jax.learner.losses import n_step_batch
from otd3_jax.learner.relabel import GoalFns, relabel_batch
from otd3_jax.learner.types import Agent

# The agent module of each algorithm: `make_agent(cfg, env) -> Agent`.
AGENTS: dict[str, Callable[[TrainConfig, Any], Agent]] = {
    "otd3": td3.make_agent, "td3": td3.make_agent, "dqn": dqn.make_agent}


@struct.dataclass
class TrainState:
    params: dict  # {"actor", "critic"} (TD3) or {"q"} (DQN)
    target: dict  # Target copies of `params`.
    opt: dict  # Optimizer states, same keys.
    buffer: buffer.Buffer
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
    update: Callable  # (TrainState, key) -> (TrainState, metrics): one gradient update of the agent
    stages: tuple  # ScenarioData per curriculum stage
    mesh: Any  # jax.sharding.Mesh over the 'data' axis, or None on one device
    state_sharding: Callable  # TrainState -> pytree of NamedSharding (None without a mesh)


def data_mesh(num_envs: int, devices=None):
    """A 1-D 'data' mesh over the global devices, every process's (None for one device); num_envs must divide.

    `jax.devices()` lists process 0's devices first, then process 1's, ...: process p's devices hold
    a contiguous block of the env copies (global copy index = p x copies per process + local index).
    On one process it is `jax.local_devices()`, the mesh this trainer always had.
    """
    devices = jax.devices() if devices is None else devices
    if len(devices) <= 1:
        return None
    if num_envs % len(devices):
        raise ValueError(f"num_envs={num_envs} must be divisible by the global device count ({len(devices)})")
    return jax.sharding.Mesh(devices, ("data",))


def _state_sharding(mesh, ts: "TrainState"):
    """Env copies and the buffer's copy axis sharded over 'data'; everything else replicated."""
    from jax.sharding import NamedSharding, PartitionSpec as P

    rep = NamedSharding(mesh, P())
    shard = NamedSharding(mesh, P("data"))
    by_ndim = lambda t: jax.tree.map(lambda x: shard if x.ndim >= 1 else rep, t)  # noqa: E731
    buffer_sharding = jax.tree.map(lambda s: NamedSharding(mesh, s), buffer.buffer_spec(ts.buffer),
                                   is_leaf=lambda x: isinstance(x, P))  # Copy axis: axis 1 of the packed fields.
    return ts.replace(
        params=jax.tree.map(lambda _: rep, ts.params), target=jax.tree.map(lambda _: rep, ts.target),
        opt=jax.tree.map(lambda _: rep, ts.opt), buffer=buffer_sharding, env_state=by_ndim(ts.env_state),
        key=rep, env_steps=rep, updates=rep, episodes=rep, stage=rep)


def build_env(cfg: TrainConfig, scenario: str):
    """The env for a scenario, padded to fit every scenario the run uses (training, curriculum,
    evaluation), so that switching between them never recompiles."""
    used = {*scenario_names(cfg.scenario), eval_scenario_of(cfg)}
    if cfg.curriculum.enabled:
        used.add(cfg.curriculum.first)
    return otd3_jax.env.make(scenario_names(scenario)[0], share_with=tuple(sorted(used)), **env_kwargs(cfg))


def make_trainer(cfg: TrainConfig, mesh=None, env=None, eval_env=None) -> Trainer:
    """Build the pure pieces of training for a validated config (nothing is compiled here).

    The agent of `cfg.algo` (`AGENTS`) brings its networks, exploration and update; the loop here
    collects, stores, runs the curriculum and evaluates. With a `mesh` (see `data_mesh`), env copies
    and the buffer are sharded over its 'data' axis: each device samples its share of every batch from
    its own buffer shard (`shard_map`), and the loss's batch mean makes XLA all-reduce the gradients;
    parameters stay replicated. `env` / `eval_env` may be any brax `Env` (default: ours, built from
    the config's scenarios); the curriculum and hindsight relabelling need ours.
    """
    cfg = validate(cfg)
    for name in ("demo_shield", "demo_skip_unsafe", "imitate_escapes"):
        if getattr(cfg.learner, name) and not cfg.env.safety_filter:
            raise ValueError(f"learner.{name}=True needs env.safety_filter=true to train (the labels pass "
                             "through the env's filter; got env.safety_filter=False)")
    if cfg.learner.imitate_escapes and cfg.env.safety_fallback != "evade":
        raise ValueError("learner.imitate_escapes=True needs env.safety_fallback='evade' to train (the stop "
                         f"fallback has no escapes; got env.safety_fallback={cfg.env.safety_fallback!r})")
    ndev = 1 if mesh is None else mesh.devices.size
    if cfg.num_envs % ndev or cfg.learner.batch_size % ndev:
        raise ValueError(f"num_envs={cfg.num_envs} and learner.batch_size={cfg.learner.batch_size} must be "
                         f"divisible by the number of devices ({ndev})")
    env = build_env(cfg, cfg.scenario) if env is None else env
    own_eval = eval_env is None and hasattr(env, "scenario")
    eval_env = (build_env(deployed(cfg), eval_scenario_of(cfg)) if own_eval
                else (eval_env or env))
    fns = goal_fns(cfg, env)
    stages = curriculum_stages(cfg, env)
    agent = AGENTS[cfg.algo](cfg, env)
    sample = make_sample(cfg, fns, mesh)

    def update(ts: TrainState, key, i=None) -> tuple[TrainState, dict]:
        """One gradient update of the agent on batches from ts.buffer; `i` its place among the
        step's `updates_per_step` (`Agent.update`)."""
        return agent.update(ts, functools.partial(sample, ts.buffer), key, i)

    init, chunk = make_chunk(cfg, env, agent, stages, fns, make_learn(cfg, update))
    evaluate = make_evaluate(cfg, eval_env, own_eval, agent.policy)

    def state_sharding(ts):
        return None if mesh is None else _state_sharding(mesh, ts)

    return Trainer(cfg, env, eval_env, init, chunk, evaluate, agent.policy, update, stages, mesh, state_sharding)


def goal_fns(cfg: TrainConfig, env) -> GoalFns | None:
    """The env's goal functions for hindsight relabelling (None without HER)."""
    if cfg.her.strategy == "none":
        return None
    if not all(hasattr(env, f) for f in ("achieved_goal", "relabel", "relabel_transition")):
        raise ValueError(f"her.strategy={cfg.her.strategy!r} needs an env with goal functions")
    return GoalFns(env.achieved_goal, env.relabel, env.relabel_transition)


def curriculum_stages(cfg: TrainConfig, env) -> tuple:
    """ScenarioData (num_envs, ...) per curriculum stage with our env (None for another brax env).

    A mixture assigns copy i to scenario i mod k; a layout list (procgen-dev) spreads its layouts over
    the copies too.
    """
    if hasattr(env, "reset_with"):
        stages = (env.scenario_batch([cfg.curriculum.first], cfg.num_envs),) if cfg.curriculum.enabled else ()
        return stages + (env.scenario_batch(scenario_names(cfg.scenario), cfg.num_envs),)
    if len(scenario_names(cfg.scenario)) > 1:
        raise ValueError(f"scenario={cfg.scenario!r}: a mixture needs our env")
    return (None,)


def reset_envs(env, key: jax.Array, num_envs: int, scenario) -> Any:
    """num_envs fresh copies (brax State batched), in `scenario`'s layouts with our env."""
    if not hasattr(env, "reset_with"):
        return jax.vmap(env.reset)(jax.random.split(key, num_envs))
    return jax.vmap(env.reset_with)(jax.random.split(key, num_envs), scenario)


def make_sample(cfg: TrainConfig, fns: GoalFns | None, mesh=None) -> Callable[[buffer.Buffer, jax.Array], dict]:
    """sample(buf, key) -> a learner batch (batch_size, ...): rewards scaled, HER relabelled or n-step
    summed, safety overrides learned as collisions. With a mesh each device draws its share from its
    own buffer shard."""
    lc = cfg.learner
    her = cfg.her.strategy if cfg.her.strategy != "none" else None

    def sample_local(buf, key, batch_size):
        k_i, k_h = jax.random.split(key)
        rows, cols = buffer.sample_indices(buf, k_i, batch_size)
        if lc.n_step > 1:  # No relabelling (validate): scale, learn overrides as collisions, then sum.
            steps = buffer.gather_steps(buf, rows, cols, lc.n_step)
            steps = override_transitions(dict(steps, reward=steps["reward"] * lc.reward_scale),
                                         lc.override_reward, lc.reward_scale)
            return dict(n_step_batch(steps, lc.discount), relabelled=jnp.zeros((batch_size,), bool))
        batch = buffer.gather(buf, rows, cols)
        batch = relabel_batch(buf, rows, cols, batch, k_h, her or "none", cfg.her.k, fns, lc.reward_scale,
                              cfg.her.ratio)
        return override_transitions(batch, lc.override_reward, lc.reward_scale)

    if mesh is None:
        def sample(buf, key):
            return sample_local(buf, key, lc.batch_size)
    else:
        from jax.sharding import PartitionSpec as P

        ndev = mesh.devices.size

        def sample(buf, key):
            specs = buffer.buffer_spec(buf)

            def local(b, k):  # One device: its buffer shard, its share of the batch.
                return sample_local(b, jax.random.fold_in(k, jax.lax.axis_index("data")), lc.batch_size // ndev)

            return jax.shard_map(local, mesh=mesh, in_specs=(specs, P()), out_specs=P("data"))(buf, key)
    return sample


def make_learn(cfg: TrainConfig, update: Callable) -> Callable[[TrainState, jax.Array], tuple[TrainState, dict]]:
    """learn(ts, key): `updates_per_step` updates once learning has started (enough transitions), else
    none; metrics summed over them, with loss_count the number done."""
    lc = cfg.learner

    def learn(ts: TrainState, key) -> tuple[TrainState, dict]:
        # The places 0..n-1 ride as a constant scan input: unbatched when seeds are vmapped (`Agent.update`).
        xs = (jax.random.split(key, lc.updates_per_step), jnp.arange(lc.updates_per_step))
        ts, m = jax.lax.scan(lambda t, x: update(t, *x), ts, xs)
        m = jax.tree.map(jnp.sum, m)
        m["loss_count"] = jnp.float32(lc.updates_per_step)
        return ts, m

    def no_learn(ts: TrainState, key):
        z = jnp.float32(0.0)
        return ts, dict(critic_loss=z, actor_loss=z, q=z, actor_count=z, relabelled=z, loss_count=z)

    def learn_when_ready(ts: TrainState, key) -> tuple[TrainState, dict]:
        ready = (ts.env_steps >= cfg.learning_starts) & (buffer.size(ts.buffer) >= lc.batch_size)
        if lc.updates_per_step > 0:
            return jax.lax.cond(ready, learn, no_learn, ts, key)
        return no_learn(ts, key)  # Collection only: the updates are not even traced.

    return learn_when_ready


def switch_due(cfg: TrainConfig, ts: TrainState, episodes: jax.Array) -> jax.Array:
    """() bool: the curriculum leaves its first stage after this step (`episodes`: ended so far)."""
    if cfg.curriculum.first_episodes is not None:  # Legacy configs: an episode count over all copies.
        return (ts.stage == 0) & (episodes >= cfg.curriculum.first_episodes)
    return (ts.stage == 0) & (ts.env_steps + cfg.num_envs >= first_stage_steps(cfg))


def step_collided(nxt) -> jax.Array:
    """(N,) bool: the copy's episode ended in a collision (static or pedestrian) at this step."""
    return (nxt.metrics["static_collisions"] + nxt.metrics["ped_collisions"]) > 0.5


def her_fields(env, fns: GoalFns | None, obs: jax.Array, nxt, next_obs: jax.Array, reset_obs: jax.Array):
    """(final (N, 2), start (N, 2), succeeded (N,), collided (N,)) of a step for the buffer's episode
    records: the final position before the collision when the episode ended in one (D7); zeros
    without HER."""
    if fns is None:
        n = obs.shape[0]
        zeros, false = jnp.zeros((n, 2)), jnp.zeros((n,), bool)
        return zeros, zeros, false, false
    collided = step_collided(nxt)
    final = jnp.where(collided[:, None], env.achieved_goal(obs), env.achieved_goal(next_obs))
    succeeded = nxt.metrics["goals"] > 0.5
    start = env.achieved_goal(reset_obs)
    return final, start, succeeded, collided


def escape_labels(env, stored: jax.Array, nxt, keep: bool, es=None, walker_range: float = 0.0,
                  teacher: tuple[jax.Array, jax.Array] | None = None, weight: float = 1.0) -> jax.Array:
    """`stored` (n, store_dim) [action | label (| keep)] with the label of each copy whose step the filter
    overrode with a moving twist (an escape, not the stop) and that did not collide replaced by the
    action of the twist executed, and kept (`learner.imitate_escapes`). The executed twist is read back
    from the wheel speeds the step applied (`EnvState.wheel_speeds`; a collision respawns them, so
    those rows keep their label). With `walker_range` > 0 only the copies whose state before the step,
    `es` (batched EnvState), has a pedestrian's centre within walker_range of the robot's
    (`learner.escape_walker_range`: escapes from walkers, not from geometry alone). A `teacher`, (escape
    actions (n, action_size), is-escape (n,)) from `NavEnv.filter_escape` with another filter
    (`learner.escape_source=oracle`), gives the escapes instead of the step's filter; a row that collided
    keeps its teacher's label (it is known before the step). With `keep` the escape rows' keep column is
    set to `weight` (1: kept; `learner.escape_weight`: the column is the label's weight)."""
    a = env.action_size
    if teacher is None:
        wheels = nxt.pipeline_state.wheel_speeds  # (n, 3)
        executed = kinematics.body_twist_to_action(kinematics.forward_kinematics(wheels, env.params), env.params)
        escape = (nxt.info["overridden"] > 0.5) & ~step_collided(nxt) & (jnp.max(jnp.abs(wheels), -1) > 1e-6)
    else:
        executed, escape = teacher
    if walker_range > 0:  # A centre distance below walker_range: the rims' gap below it less the two radii.
        p = env.params
        escape = escape & (protocol.ped_gap(es.pose[:, :2], es.peds, p) < walker_range - p.robot_radius - p.ped_radius)
    stored = stored.at[:, a:2 * a].set(jnp.where(escape[:, None], executed, stored[:, a:2 * a]))
    if keep:
        stored = stored.at[:, 2 * a].set(jnp.where(escape, weight, stored[:, 2 * a]))
    return stored


def step_metrics(nxt, first_stage: jax.Array) -> dict:
    """One vectorised step's sums over the copies (`summarize` turns a chunk's sums into rates)."""
    n = nxt.reward.shape[0]
    m = {k: jnp.sum(nxt.metrics.get(k, jnp.zeros(n))) for k in
         ("goals", "static_collisions", "ped_collisions", "timeouts", "episodes", "overrides")}
    m["episodes"] = jnp.sum(nxt.done)
    m["reward"] = jnp.mean(nxt.reward)
    m["steps"] = jnp.float32(1.0)
    m["transitions"] = jnp.float32(n)
    # Transitions collected in the curriculum's second stage (the switch step's belong to the first).
    m["second_stage_transitions"] = jnp.where(first_stage, 0.0, jnp.float32(n))
    return m


def make_chunk(cfg: TrainConfig, env, agent: Agent, stages: tuple, fns: GoalFns | None, learn: Callable):
    """(init(key) -> TrainState, chunk(ts) -> (ts, metrics summed over chunk_steps env steps))."""
    n = cfg.num_envs
    columns = buffer.columns_for(cfg.buffer_size, n)

    def init(key) -> TrainState:
        k_p, k_e, key = jax.random.split(key, 3)
        params, target, opt = agent.init(k_p)
        env_state = reset_envs(env, k_e, n, stages[0])
        goal = env.achieved_goal(env_state.obs) if fns is not None else jnp.zeros((n, 2))
        buf = buffer.init(n, columns, env.observation_size, agent.store_dim, goal)
        z = jnp.zeros((), jnp.int32)
        return TrainState(params=params, target=target, opt=opt, buffer=buf, env_state=env_state, key=key,
                          env_steps=z, updates=z, episodes=z, stage=z)

    def env_step(ts: TrainState, _) -> tuple[TrainState, dict]:
        # COLLECT
        key, k_act, k_learn = jax.random.split(ts.key, 3)
        action, stored = agent.act(ts.params, ts.env_state.obs, k_act, ts.env_steps)
        if cfg.learner.demo_shield or cfg.learner.demo_skip_unsafe:  # Stored [action | demo (| keep)].
            a = env.action_size
            source = "oracle" if cfg.learner.demo_filter_source == "oracle" else None
            shield, over = jax.vmap(functools.partial(env.shielded_action, source=source))(
                ts.env_state.pipeline_state, stored[:, a:2 * a])
            if cfg.learner.demo_shield:  # The label as the filter would pass it.
                stored = stored.at[:, a:2 * a].set(shield)
            else:  # The label kept only where the filter would keep it.
                stored = stored.at[:, 2 * a].set(1.0 - over.astype(stored.dtype))
        nxt = otd3_jax.env.step_batch(env)(ts.env_state, action)
        if cfg.learner.imitate_escapes:
            teacher = None
            if cfg.learner.escape_source == "oracle":  # Decided on the state before the step, as the step's filter.
                teacher = jax.vmap(functools.partial(env.filter_escape, source="oracle"))(
                    ts.env_state.pipeline_state, action)
            keep = agent.store_dim > 2 * env.action_size  # The agent stores a keep (or weight) column.
            stored = escape_labels(env, stored, nxt, keep, ts.env_state.pipeline_state,
                                   cfg.learner.escape_walker_range, teacher, cfg.learner.escape_weight)
        next_obs = nxt.info.get("last_obs", nxt.obs)
        trunc = nxt.info.get("truncation", jnp.zeros_like(nxt.done))
        done = nxt.done > 0.5
        terminal = done & (trunc < 0.5)
        episodes = ts.episodes + jnp.sum(done).astype(jnp.int32)
        # CURRICULUM: after the step that completes the first stage, every copy restarts in the second
        # stage's scene. Its open episodes end there like a time-out (stored as done, not terminal: the
        # learner bootstraps from the true next_obs; HER may relabel them with a position reached in
        # the first scene, D7), so no buffer episode mixes two scenes (its goal, d0 and final position).
        nxt_state, stage, done_in_buffer = nxt, ts.stage, done
        if len(stages) > 1:
            key, k_switch = jax.random.split(key)
            go = switch_due(cfg, ts, episodes)
            nxt_state = jax.lax.cond(go, lambda s: reset_envs(env, k_switch, n, stages[1]), lambda s: s, nxt)
            done_in_buffer = done | go
            stage = jnp.where(go, jnp.ones_like(stage), stage)
        # STORE
        final, start, succeeded, collided = her_fields(env, fns, ts.env_state.obs, nxt, next_obs, nxt_state.obs)
        overridden = nxt.info.get("overridden", jnp.zeros_like(nxt.done)) > 0.5
        buf = buffer.insert(ts.buffer, ts.env_state.obs, stored, nxt.reward, next_obs, terminal, done_in_buffer,
                            succeeded, final, start, overridden, collided)
        first_stage = ts.stage == 0
        ts = ts.replace(buffer=buf, env_state=nxt_state, key=key, env_steps=ts.env_steps + n, episodes=episodes,
                        stage=stage)
        # LEARN
        ts, lm = learn(ts, k_learn)
        return ts, {**step_metrics(nxt, first_stage), **lm}

    def chunk(ts: TrainState) -> tuple[TrainState, dict]:
        ts, m = jax.lax.scan(env_step, ts, None, length=cfg.chunk_steps)
        return ts, {k: jnp.sum(v) for k, v in m.items()}

    return init, chunk


def make_evaluate(cfg: TrainConfig, eval_env, own_eval: bool, policy: Callable) -> Callable[[Any, jax.Array], dict]:
    """evaluate(params, key) -> {name: ()}: the deterministic policy on the eval scenario.

    With our env it is the evaluation protocol itself (`otd3_jax.evaluate.protocol_rollout`):
    `eval_envs` copies, `eval_targets` consecutive targets each (copy i in layout i mod count with our
    scenarios), so the training curve's success rate is the tables' (`attempt_rates`), with the safety
    filter's override_rate and unsafe_kept_rate (shares of the actions) beside it. Any other
    brax `Env` has no goals to count: `eval_steps` steps of `eval_envs` copies, its reward and
    whatever of our metric keys it reports, per ended episode.
    """
    if isinstance(eval_env, otd3_jax.env.NavEnv):
        scenario = (eval_env.scenario_batch(scenario_names(eval_scenario_of(cfg)), cfg.eval_envs) if own_eval
                    else eval_env.scenario)
        rollout = protocol.protocol_rollout(eval_env, policy, targets=cfg.eval_targets, copies=cfg.eval_envs,
                                            max_steps=cfg.eval_steps or None)

        def evaluate(params, key) -> dict:
            attempts, reward, steps = rollout(params, key, scenario)
            rates = protocol.attempt_rates(attempts)
            return dict(success_rate=rates["success_rate"],
                        collision_rate=rates["static_collision_rate"] + rates["ped_collision_rate"],
                        timeout_rate=rates["timeout_rate"], goals=jnp.sum(attempts.outcome == 0).astype(jnp.float32),
                        episodes=jnp.asarray(attempts.outcome.size, jnp.float32),
                        avg_reward=reward / (steps * cfg.eval_envs),
                        # The filter's share of the executed actions (docs/method.md D12), beside the rates.
                        override_rate=rates["override_rate"], unsafe_kept_rate=rates["unsafe_kept_rate"])

        return evaluate
    if not cfg.eval_steps:
        raise ValueError("eval_steps=0 (until every attempt ends) needs our env; give a brax Env of your own "
                         "eval_steps >= 1")
    metric_keys = ("goals", "static_collisions", "ped_collisions", "timeouts")

    def body(params, st, _):
        st = otd3_jax.env.step_batch(eval_env)(st, policy(params, st.obs))
        m = {k: jnp.sum(st.metrics.get(k, jnp.zeros_like(st.reward))) for k in metric_keys}
        return st, {**m, "episodes": jnp.sum(st.done), "reward": jnp.mean(st.reward)}

    def evaluate_foreign(params, key) -> dict:
        st = jax.vmap(eval_env.reset)(jax.random.split(key, cfg.eval_envs))
        _, m = jax.lax.scan(functools.partial(body, params), st, None, length=cfg.eval_steps)
        m = {k: jnp.sum(v) for k, v in m.items()}
        ended = jnp.maximum(m["episodes"], 1.0)
        return dict(success_rate=m["goals"] / ended,
                    collision_rate=(m["static_collisions"] + m["ped_collisions"]) / ended,
                    timeout_rate=m["timeouts"] / ended, goals=m["goals"], episodes=m["episodes"],
                    avg_reward=m["reward"] / cfg.eval_steps)

    return evaluate_foreign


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
    """dataclasses.replace for nested keys written as 'learner.batch_size' (the configs are frozen)."""

    def put(obj, parts: list[str], v):
        if len(parts) == 1:
            return dataclasses.replace(obj, **{parts[0]: v})
        return dataclasses.replace(obj, **{parts[0]: put(getattr(obj, parts[0]), parts[1:], v)})

    for k, v in kw.items():
        cfg = put(cfg, k.split("."), v)
    return validate(cfg)
