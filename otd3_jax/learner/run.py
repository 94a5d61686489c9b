"""The thin Python driver around jitted chunks: run directory, logs, progress, eval, checkpoints.

A run directory holds `config.yaml` (the resolved config), `metrics.jsonl` (one JSON object per
chunk), TensorBoard events under `tb/`, orbax checkpoints under `checkpoints/<chunk>/` with a
`checkpoints/latest.json` marker written last (a crash mid-save never leaves a half checkpoint
marked as good; it names the checkpoint relative to the run directory, so a run can be moved or
copied), the final policy under `policy/` (with an `env.json` when it trained on a user's brax Env,
`run(cfg, env=...)`), and `resumes.jsonl` (one JSON object per resume). `run(cfg, progress_fn=...)`
hands every evaluation's metrics.jsonl row to a callback, brax's way.

Resuming (`resume=<run dir>`) continues the run in its own directory from its latest checkpoint.
The run's saved `config.yaml` is the base: only the keys in `RESUME_OVERRIDES` may differ from it
(they are applied, written to `config.yaml` and recorded in `resumes.jsonl`); any other difference
is a ValueError raised before anything is compiled or written. Chunks after the checkpoint are
trained again, and their rows, left in `metrics.jsonl` by the interrupted run, are dropped first.
With the replay buffer in the checkpoint (`checkpoint_buffer=true`) the resumed run is bitwise the
uninterrupted one; without it the buffer restarts empty, and a warning says the resume is not exact.
A run whose checkpoint already covers `total_steps` is left as it is ("nothing left to train").
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import os
import shutil
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.learner import config
from otd3_jax.learner import distributed as dist
from otd3_jax.learner import train

# The keys a resume may change. They set how long the run goes on, how often it is evaluated and
# checkpointed, and what it prints, not what a training step does or the shapes of the TrainState:
# eval_envs, eval_targets and eval_steps change only the evaluation program, checkpoint_buffer only
# what later checkpoints hold, total_steps the number of chunks (and, with a curriculum whose first
# stage is a share of total_steps, where that stage ends for a run still in it). Every other key would
# train a different run from the restored state, or could not restore it at all: num_envs, algo, seed,
# learning rates, scenario, eval_scenario (it pads the training env's geometry), chunk_steps,
# buffer_size, ...
RESUME_OVERRIDES = ("total_steps", "eval_every", "eval_envs", "eval_targets", "eval_steps",
                    "checkpoint_every", "checkpoint_buffer", "keep_checkpoints", "progress")
_PLACE_KEYS = ("run_dir", "resume")  # Where a run lives, not what it trains.
# How a run's processes find each other (a new port on every launch), not what it trains: a resume
# may give them anew. The process count itself must stay (checked against the checkpoint in `run`).
_LAUNCH_KEYS = tuple(f"distributed.{f.name}" for f in dataclasses.fields(config.DistributedConfig))


class NonFiniteError(FloatingPointError):
    """Training produced a NaN/Inf; the last good checkpoint is kept."""


def run_keys(seed: int, num_seeds: int) -> tuple[jax.Array, jax.Array]:
    """(training keys, evaluation keys) of a run: (num_seeds, 2) each, or (2,) for one seed.

    Seed i's key k is the i-th of a split of the seed's key (with jax's default partitionable
    threefry, seed 0 of several is the one-seed run). It trains with `train_key(k)` and is evaluated
    with `eval_key(k)`, as in `make_train`: fold_in streams under distinct tags (train.KEY_TAGS), so
    an evaluation never replays any seed's training (keys taken by index from two splits can
    coincide: split(k, 1)[0] == split(k, 16)[0]).
    """
    seeds = jax.random.split(jax.random.PRNGKey(seed), num_seeds)
    training, evaluation = jax.vmap(train.train_key)(seeds), jax.vmap(train.eval_key)(seeds)
    return (training[0], evaluation[0]) if num_seeds == 1 else (training, evaluation)


def _checkpointer():
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer()


def _flat(tree) -> dict:
    """Non-empty leaves by path (orbax refuses zero-size arrays, e.g. a scene with no boxes)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(k): v for k, v in leaves if v.size}


def _unflat(flat: dict, template):
    """Inverse of `_flat`: zero-size leaves come from `template`."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    return jax.tree_util.tree_unflatten(treedef, [flat.get(jax.tree_util.keystr(k), v) for k, v in paths])


def _write_marker(run_dir: str, chunk_idx: int, with_buffer: bool, policy: bool) -> None:
    """Atomically point `latest.json` at checkpoint `chunk_idx` (path relative to the run dir).

    `policy`: `policy/` holds this checkpoint's parameters (saved at a run's last chunk). `processes`:
    how many processes saved it (a resume must have as many). Process 0 alone writes it."""
    if not dist.is_primary():
        return
    root = os.path.join(run_dir, "checkpoints")
    tmp = os.path.join(root, "latest.json.tmp")
    mark = {"chunk": chunk_idx, "path": os.path.join("checkpoints", f"{chunk_idx:06d}"), "buffer": with_buffer,
            "policy": policy}
    if jax.process_count() > 1:  # One-process markers stay as they were (old markers hold no count either).
        mark["processes"] = jax.process_count()
    with open(tmp, "w") as f:
        json.dump(mark, f)
    os.replace(tmp, os.path.join(root, "latest.json"))  # Atomic: the marker only names complete saves.


def save_checkpoint(run_dir: str, chunk_idx: int, ts: train.TrainState, with_buffer: bool, policy: bool = False,
                    keep: int = 0) -> str:
    """Save the whole state (buffer optional), mark it as the latest good checkpoint, then delete all
    but the `keep` newest checkpoints up to this one (0: keep all).

    With several processes every one calls this: orbax writes each array's shards from the process
    that holds them (the buffer's copies from their owners, replicated arrays once) and synchronises
    them; process 0 alone clears an old checkpoint of this chunk, writes the marker and prunes."""
    path = os.path.join(os.path.abspath(run_dir), "checkpoints", f"{chunk_idx:06d}")
    _clear(path)
    ck = _checkpointer()
    ck.save(os.path.join(path, "state"), _flat(ts.replace(buffer=None)))
    if with_buffer:
        ck.save(os.path.join(path, "buffer"), _flat(ts.buffer))
    ck.wait_until_finished()
    _write_marker(run_dir, chunk_idx, with_buffer, policy)
    if keep and dist.is_primary():
        _prune_checkpoints(run_dir, chunk_idx, keep)
    return path


def _clear(path: str) -> None:
    """Process 0 deletes `path` if it exists (orbax refuses to save over it); the others wait for it, so
    that none sees the old folder and refuses alone."""
    if dist.is_primary() and os.path.exists(path):
        shutil.rmtree(path)
    dist.barrier(f"clear {path}")


def _prune_checkpoints(run_dir: str, chunk_idx: int, keep: int) -> None:
    """Delete checkpoints older than the `keep` newest at or before `chunk_idx` (the marked one is
    the newest; a later one, left by a run that was stopped and resumed earlier, is overwritten anyway)."""
    root = os.path.join(run_dir, "checkpoints")
    done = sorted(int(n) for n in os.listdir(root) if n.isdigit() and int(n) <= chunk_idx)
    for n in done[:-keep]:
        shutil.rmtree(os.path.join(root, f"{n:06d}"), ignore_errors=True)


def latest_checkpoint(run_dir: str) -> dict | None:
    """The `latest.json` marker of a run with "path" made absolute, or None.

    An absolute path (markers written before paths were relative) is used only if it lies inside
    `run_dir`; otherwise the run was moved or copied, and its own checkpoint of that chunk is used."""
    p = os.path.join(run_dir, "checkpoints", "latest.json")
    if not os.path.exists(p):
        return None
    with open(p) as f:
        mark = json.load(f)
    root = os.path.abspath(run_dir)
    path = mark["path"]
    if os.path.isabs(path) and os.path.commonpath([os.path.realpath(path), os.path.realpath(root)]) != \
            os.path.realpath(root):
        path = os.path.join("checkpoints", f"{int(mark['chunk']):06d}")
    return {**mark, "path": os.path.join(root, path)}


def restore_checkpoint(run_dir: str, template: train.TrainState) -> tuple[train.TrainState, int]:
    """Restore the latest checkpoint into the structure of `template`; returns (state, chunk)."""
    mark = latest_checkpoint(run_dir)
    if mark is None:
        raise ValueError(f"resume={run_dir!r}: no checkpoint found (expected {run_dir}/checkpoints/latest.json)")
    ck = _checkpointer()
    # With the template's shardings every process reads only the shards it holds (a multi-process
    # template's arrays are not whole on any one process).
    abstract = lambda t: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding),  # noqa: E731
                                      _flat(t))
    no_buf = template.replace(buffer=None)
    state = _unflat(ck.restore(os.path.join(mark["path"], "state"), abstract(no_buf)), no_buf)
    buf = template.buffer
    if mark["buffer"]:
        buf = _unflat(ck.restore(os.path.join(mark["path"], "buffer"), abstract(template.buffer)), template.buffer)
    # Onto the template's devices and shardings, which the compiled chunk was built for.
    placed = jax.device_put(state.replace(buffer=buf), jax.tree.map(lambda x: x.sharding, template))
    return placed, int(mark["chunk"])


# RESUMING

@dataclasses.dataclass(frozen=True)
class Resume:
    """A checked resume, before anything is written: where, from which checkpoint, with what config."""

    run_dir: str
    saved: config.TrainConfig  # The run's config.yaml.
    config: config.TrainConfig  # `saved` with the allowed overrides applied: what the resumed run trains.
    changed: dict[str, tuple[Any, Any]]  # Allowed key -> (saved value, new value), for those that differ.
    mark: dict  # Its latest.json, path resolved.


def config_changes(old: config.TrainConfig, new: config.TrainConfig) -> dict[str, tuple[Any, Any]]:
    """The keys (dotted) whose values differ, with (old, new); where a run lives (run_dir, resume) and how
    its processes meet (distributed.*) aside."""
    a, b = config.flat_config(old), config.flat_config(new)
    return {k: (a.get(k), b.get(k)) for k in sorted(a.keys() | b.keys())
            if k not in _PLACE_KEYS + _LAUNCH_KEYS and (k in a, a.get(k)) != (k in b, b.get(k))}


def _checked_marker(run_dir: str) -> dict:
    """The latest.json of a run directory that can be resumed; ValueError naming what is missing."""
    if not os.path.isdir(run_dir):
        raise ValueError(f"resume={run_dir!r}: no such directory")
    if not os.path.isfile(os.path.join(run_dir, "config.yaml")):
        raise ValueError(f"resume={run_dir!r} is not a run directory: it holds no config.yaml")
    mark = latest_checkpoint(run_dir)
    if mark is None:
        policy = " It holds a policy (config.yaml and params/), not a training run." \
            if os.path.isdir(os.path.join(run_dir, "params")) else ""
        raise ValueError(f"resume={run_dir!r}: no training checkpoint to resume from (expected "
                         f"{os.path.join(run_dir, 'checkpoints', 'latest.json')}).{policy}")
    if not os.path.isdir(os.path.join(mark["path"], "state")):
        raise ValueError(f"resume={run_dir!r}: latest.json names checkpoint {mark['path']!r}, which is missing")
    return mark


def plan_resume(cfg: config.TrainConfig) -> Resume:
    """Check that `cfg` may resume the run `cfg.resume` and say how; reads files, writes none.

    Raises:
      ValueError: not a resumable run directory, a run_dir other than the resumed one, or keys
        outside `RESUME_OVERRIDES` that differ from the run's saved config (all of them named).
    """
    run_dir = cfg.resume
    mark = _checked_marker(run_dir)
    saved = config.from_yaml(os.path.join(run_dir, "config.yaml"))
    if cfg.run_dir and cfg.run_dir != saved.run_dir and os.path.realpath(cfg.run_dir) != os.path.realpath(run_dir):
        raise ValueError(f"run_dir={cfg.run_dir!r} with resume={run_dir!r}: a run resumes in its own directory "
                         f"(copy it to branch off)")
    changed = config_changes(saved, cfg)
    refused = {k: v for k, v in changed.items() if k not in RESUME_OVERRIDES}
    if refused:
        listed = ", ".join(f"{k} ({old!r} -> {new!r})" for k, (old, new) in refused.items())
        raise ValueError(f"resume={run_dir!r} cannot change {listed}: the run would no longer be the one saved "
                         f"(allowed on resume: {', '.join(RESUME_OVERRIDES)})")
    resumed = train.replace_config(saved, **{k: new for k, (_, new) in changed.items()})
    # How this launch's processes meet comes from this command line, never from the saved file.
    return Resume(run_dir, saved, dataclasses.replace(resumed, distributed=cfg.distributed), changed, mark)


def check_processes(plan: Resume) -> None:
    """ValueError unless this run has as many processes as saved the checkpoint it resumes: the buffer's
    shards and each process's env copies belong to that layout. Needs JAX's runtime started."""
    saved, now = int(plan.mark.get("processes", 1)), jax.process_count()
    if saved != now:
        raise ValueError(f"resume={plan.run_dir!r}: its checkpoint {plan.mark['chunk']} was saved by {saved} "
                         f"process{'es' * (saved != 1)}, and this run has {now}; resume it with {saved} (python -m "
                         f"experiments.launch processes={saved} -- resume=...)" if saved > 1 else
                         f"resume={plan.run_dir!r}: its checkpoint {plan.mark['chunk']} was saved by 1 process, and "
                         f"this run has {now}; resume it with one (python -m experiments.train resume=...)")


def _as_saved(cfg: config.TrainConfig) -> str:
    """`cfg` as config.yaml holds it: the distributed keys at their defaults, since they say how one launch
    met (its port, this process's index), not what the run trains; the checkpoints' marker keeps the
    process count, and a resume is told how to meet again."""
    return config.to_yaml(dataclasses.replace(cfg, distributed=config.DistributedConfig()))


def resume_config(run_dir: str, overrides: Sequence[str] = ()) -> config.TrainConfig:
    """The config that resumes `run_dir`: its saved config.yaml, `overrides` (key=value) on top.

    Raises:
      ValueError: as `plan_resume`, or a malformed or badly typed override.
    """
    _checked_marker(run_dir)
    saved = config.from_yaml(os.path.join(run_dir, "config.yaml"))
    cfg = dataclasses.replace(config.validate(config.merge_overrides(saved, list(overrides))), resume=run_dir)
    plan_resume(cfg)
    return cfg


def _policy_current(plan: Resume) -> bool:
    """Whether `policy/` holds the parameters of the latest checkpoint (markers before the flag:
    whether there is a policy at all)."""
    return plan.mark.get("policy", os.path.isdir(os.path.join(plan.run_dir, "policy", "params")))


def _metric_rows(path: str) -> list[str]:
    """The lines of metrics.jsonl that parse (a kill mid-write leaves a cut-off last line)."""
    if not os.path.exists(path):
        return []
    good = []
    with open(path) as f:
        for line in f:
            try:
                json.loads(line)
            except json.JSONDecodeError:
                continue
            good.append(line if line.endswith("\n") else line + "\n")
    return good


def _drop_rows_after(path: str, chunk_idx: int) -> int:
    """Remove the rows of chunks after `chunk_idx` (to be trained again) from metrics.jsonl; returns how many."""
    if not os.path.exists(path):
        return 0
    with open(path) as f:
        before = f.read()
    keep = [line for line in _metric_rows(path) if json.loads(line).get("chunk", -1) <= chunk_idx]
    if "".join(keep) == before:
        return 0
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(keep)
    os.replace(tmp, path)
    return len(before.splitlines()) - len(keep)


def _last_eval(path: str) -> dict:
    """The last evaluation logged in metrics.jsonl (keys without the eval/ prefix), or {}."""
    for line in reversed(_metric_rows(path)):
        row = json.loads(line)
        if any(k.startswith("eval/") for k in row):
            return {k[len("eval/"):]: v for k, v in row.items() if k.startswith("eval/")}
    return {}


def _reopen(plan: Resume, log) -> str:
    """Write what a resume changes: config.yaml (only if an override changed it), metrics.jsonl
    without the chunks to be trained again, and a record in resumes.jsonl; returns the run dir."""
    cfg, chunk_idx = plan.config, int(plan.mark["chunk"])
    log(f"resuming {plan.run_dir} from chunk {chunk_idx}\n--- resolved config ---\n{config.to_yaml(cfg)}"
        f"-----------------------")
    if train.length_note(cfg):
        log(train.length_note(cfg))
    if not dist.is_primary():  # Process 0 writes the run directory.
        return plan.run_dir
    if plan.changed:
        log("changed on resume: " + ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in plan.changed.items()))
        with open(os.path.join(plan.run_dir, "config.yaml"), "w") as f:
            f.write(_as_saved(cfg))
    dropped = _drop_rows_after(os.path.join(plan.run_dir, "metrics.jsonl"), chunk_idx)
    if dropped:
        log(f"dropped {dropped} metrics.jsonl rows after chunk {chunk_idx} (they are trained again)")
    warnings = []
    if not plan.mark["buffer"]:
        warnings.append(f"warning: checkpoint {chunk_idx} holds no replay buffer (saved with checkpoint_buffer="
                        f"false): the buffer restarts empty, so this resume is not exact (training differs from "
                        f"an uninterrupted run)")
    for w in warnings:
        log(w)
    record = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "from_chunk": chunk_idx, "total_steps": cfg.total_steps,
              "changed": {k: list(v) for k, v in plan.changed.items()}, "buffer_restored": bool(plan.mark["buffer"]),
              "metrics_rows_dropped": dropped, "warnings": warnings}
    with open(os.path.join(plan.run_dir, "resumes.jsonl"), "a") as f:
        f.write(json.dumps(record) + "\n")
    return plan.run_dir


def _start(cfg: config.TrainConfig, log) -> str:
    """Create a new run's directory and write its config.yaml (process 0); returns the directory."""
    run_dir = cfg.run_dir
    log(f"run_dir: {run_dir}\n--- resolved config ---\n{config.to_yaml(cfg)}-----------------------")
    if train.length_note(cfg):
        log(train.length_note(cfg))
    if dist.is_primary():
        os.makedirs(run_dir, exist_ok=True)
        with open(os.path.join(run_dir, "config.yaml"), "w") as f:
            f.write(_as_saved(cfg))
    dist.barrier("run directory")  # The others save into it (orbax) only once it exists.
    return run_dir


def save_policy(run_dir: str, params: dict, cfg: config.TrainConfig, env=None) -> str:
    """The final policy parameters (actor or Q-network) and the config beside them.

    With `cfg.num_seeds` > 1, `params` holds every seed stacked on a leading axis. `env`: the
    user's brax Env the run trained on (None: ours, built from the config); for one, `env.json`
    records its class and sizes, and `load_policy` then needs the env passed again."""
    path = os.path.abspath(os.path.join(run_dir, "policy"))
    _clear(path)
    ck = _checkpointer()
    key = "q" if cfg.algo == "dqn" else "actor"
    ck.save(os.path.join(path, "params"), {key: params[key]})  # Every process calls it (orbax syncs them).
    ck.wait_until_finished()
    if not dist.is_primary():
        return path
    with open(os.path.join(path, "config.yaml"), "w") as f:
        f.write(_as_saved(cfg))
    if env is not None:
        with open(os.path.join(path, ENV_FILE), "w") as f:
            json.dump(_env_record(env), f)
    return path


ENV_FILE = "env.json"  # In policy/: the user-provided env a policy was trained on (absent for ours).


def _env_record(env) -> dict:
    """What `env.json` says about a user-provided env: its class and its observation / action sizes."""
    cls = type(env)
    return {"class": f"{cls.__module__}.{cls.__qualname__}", "observation_size": int(env.observation_size),
            "action_size": int(env.action_size)}


def _policy_dir(path: str) -> str:
    """The folder holding config.yaml and params/ (`path` or `path`/policy); ValueError if none."""
    if os.path.isdir(os.path.join(path, "policy")):
        path = os.path.join(path, "policy")
    if not os.path.exists(os.path.join(path, "config.yaml")) or not os.path.isdir(os.path.join(path, "params")):
        raise ValueError(f"{path!r} holds no policy (expected config.yaml and params/ there or under policy/)")
    return path


def policy_config(path: str) -> config.TrainConfig:
    """The TrainConfig a saved policy was trained with, read without loading (or compiling) anything."""
    return config.from_yaml(os.path.join(_policy_dir(path), "config.yaml"))


def load_policy(path: str, env=None):
    """(params, config, policy_fn) from a `policy/` folder (or a run directory holding one).

    `policy_fn(params, obs (..., D)) -> action (..., A)` is deterministic. When the run trained
    `config.num_seeds` > 1 seeds, every leaf of `params` has a leading seed axis (take seed i with
    `jax.tree.map(lambda x: x[i], params)`). `env`: for a run trained on a user's brax Env (`run(cfg,
    env=...)`), that env again (its sizes shape the networks); None for ours, rebuilt from the config.
    Raises:
      ValueError: no policy there; a policy of a user's env loaded without `env`, or with an env whose
        observation / action sizes differ from those it was trained with.
    """
    path = _policy_dir(path)
    cfg = config.from_yaml(os.path.join(path, "config.yaml"))
    record_path = os.path.join(path, ENV_FILE)
    if os.path.exists(record_path):
        with open(record_path) as f:
            record = json.load(f)
        if env is None:
            raise ValueError(f"{path!r} was trained on a user-provided env ({record['class']}, observation_size "
                             f"{record['observation_size']}, action_size {record['action_size']}): pass it as "
                             f"load_policy(path, env=...)")
        got = _env_record(env)
        if (got["observation_size"], got["action_size"]) != (record["observation_size"], record["action_size"]):
            raise ValueError(f"{path!r} was trained on an env with observation_size {record['observation_size']} and "
                             f"action_size {record['action_size']}; env= has {got['observation_size']} and "
                             f"{got['action_size']}")
    tr = train.make_trainer(cfg) if env is None else train.make_trainer(cfg, env=env, eval_env=env)
    ck = _checkpointer()
    keys = jax.random.split(jax.random.PRNGKey(0), cfg.num_seeds)
    init = jax.vmap(tr.init) if cfg.num_seeds > 1 else (lambda k: tr.init(k[0]))
    template = jax.eval_shape(init, keys).params
    key = "q" if cfg.algo == "dqn" else "actor"
    params = ck.restore(os.path.join(os.path.abspath(path), "params"), {key: template[key]})
    return params, cfg, tr.policy


def _finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating))


def default_run_dir(cfg: config.TrainConfig, when: float | None = None) -> str:
    """runs/<algo>-<scenario>-s<seed>-<local time of `when` (default: now)>."""
    scen = "+".join(os.path.splitext(os.path.basename(n))[0] for n in config.scenario_names(cfg.scenario))
    return os.path.join("runs", f"{cfg.algo}-{scen}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S', time.localtime(when))}")


def enable_compilation_cache() -> None:
    """Reuse compiled programs across runs (JAX's persistent cache; OTD3_JAX_CACHE='' disables)."""
    path = os.environ.get("OTD3_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "otd3_jax", "xla"))
    if path and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def compile_side_by_side(lowered: Sequence[Any]) -> list[Any]:
    """XLA-compile lowered programs (`jax.jit(f).lower(...)`) in threads, one each; the compiled ones in order.

    XLA's CPU compiler works on one program on one core and releases the GIL, so the training chunk and
    the evaluation compile side by side in about the time of the larger one (docs/performance.md).
    The programs and their results are the same as compiled one after the other.
    """
    if len(lowered) < 2:
        return [lo.compile() for lo in lowered]
    with concurrent.futures.ThreadPoolExecutor(len(lowered)) as pool:
        return list(pool.map(lambda lo: lo.compile(), lowered))


def _jitted(cfg: config.TrainConfig, train_keys: jax.Array, log, env=None, eval_env=None):
    """Jitted (init, chunk, evaluate) over the run's seeds: vmapped for several seeds, else sharded
    over the global devices' 'data' mesh (every process's) when there are several. Builds; compiles
    nothing."""
    mesh = train.data_mesh(cfg.num_envs) if cfg.num_seeds == 1 else None  # Seeds are vmapped on one device.
    tr = train.make_trainer(cfg, mesh, env=env, eval_env=eval_env)
    if cfg.num_seeds > 1:
        init, chunk, evaluate = jax.vmap(tr.init), jax.vmap(tr.chunk), jax.vmap(tr.evaluate)
    else:
        init, chunk, evaluate = tr.init, tr.chunk, tr.evaluate
    if mesh is None:
        return jax.jit(init), jax.jit(chunk, donate_argnums=0), jax.jit(evaluate)
    shard = tr.state_sharding(jax.eval_shape(init, train_keys))
    log(f"data parallel over {dist.layout()}: {cfg.num_envs // mesh.devices.size} copies each")
    return (jax.jit(init, out_shardings=shard),
            jax.jit(chunk, in_shardings=(shard,), out_shardings=(shard, None), donate_argnums=0), jax.jit(evaluate))


def _chunk_row(m: dict, num_seeds: int) -> tuple[dict, dict | None]:
    """A chunk's summed metrics as one row (the mean over seeds) and, for several seeds, every
    seed's value by key (for bands in figures)."""
    if num_seeds == 1:
        return train.summarize({k: np.sum(v) for k, v in m.items()}), None
    seeds = [train.summarize({k: np.sum(v[s]) for k, v in m.items()}) for s in range(num_seeds)]
    row = {k: float(np.mean([r[k] for r in seeds])) for k in seeds[0]}
    return row, {k: [float(r[k]) for r in seeds] for k in seeds[0]}


def _stop_if_not_finite(row: dict, ts: train.TrainState, chunk_idx: int, run_dir: str, log) -> None:
    """Raise NonFiniteError (naming the last good checkpoint) on a NaN/Inf loss or parameter."""
    if math.isfinite(row["training/critic_loss"]) and math.isfinite(row["training/actor_loss"]) and _finite(ts.params):
        return
    mark = latest_checkpoint(run_dir)
    msg = (f"non-finite loss or parameters in chunk {chunk_idx} (critic_loss={row['training/critic_loss']}, "
           f"actor_loss={row['training/actor_loss']}); stopped. Last good checkpoint: "
           f"{mark['path'] if mark else 'none'}")
    log(msg)
    raise NonFiniteError(msg)


def _log_row(row: dict, metrics_path: str, writer) -> None:
    """One chunk's row: a line of metrics.jsonl and its scalars in TensorBoard."""
    with open(metrics_path, "a") as f:
        f.write(json.dumps(row) + "\n")
    for k, v in row.items():
        if isinstance(v, float):
            writer.add_scalar(k, v, row["env_steps"])


class _NoWriter:
    """The TensorBoard writer of a process other than 0: process 0 alone writes tb/."""

    def add_scalar(self, *args) -> None:
        pass

    def close(self) -> None:
        pass


def _train(cfg: config.TrainConfig, run_dir: str, ts: train.TrainState, chunks: range, chunk, evaluate, log,
           progress_fn=None, env=None):
    """Train `chunks`, logging every one and evaluating and checkpointing on cadence (and at the
    run's last chunk, which also saves the policy). `progress_fn(env_steps, row)` after each
    evaluation, with a copy of that chunk's metrics.jsonl row. `env`: a user's env (see
    `save_policy`). Returns (state, last evaluation).

    With several processes every one runs this loop (the chunks, evaluations and checkpoints are
    collective programs); process 0 alone shows the bar, writes metrics.jsonl and TensorBoard and
    calls `progress_fn`."""
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    S, per_chunk, n_chunks = cfg.num_seeds, cfg.chunk_steps * cfg.num_envs, train.num_chunks(cfg)
    primary = dist.is_primary()
    metrics_path = os.path.join(run_dir, "metrics.jsonl")
    writer = SummaryWriter(os.path.join(run_dir, "tb")) if primary else _NoWriter()
    bar = tqdm(total=n_chunks * per_chunk, initial=chunks.start * per_chunk, unit="step", unit_scale=True,
               disable=not (cfg.progress and primary), dynamic_ncols=True, desc=cfg.algo)
    last_eval: dict = {}
    t_start = time.perf_counter()
    try:
        for i in chunks:
            t0 = time.perf_counter()
            ts, m = chunk(ts)
            m = jax.device_get(m)
            dt = time.perf_counter() - t0
            row, per_seed = _chunk_row(m, S)
            _stop_if_not_finite(row, ts, i, run_dir, log)
            row.update({"chunk": i, "env_steps": (i + 1) * per_chunk, "stage": int(np.max(jax.device_get(ts.stage))),
                        "perf/env_steps_per_s": per_chunk * S / dt,
                        "perf/updates_per_s": cfg.chunk_steps * cfg.learner.updates_per_step * S / dt,
                        "time_s": time.perf_counter() - t_start})
            last_chunk = i == n_chunks - 1
            if (cfg.eval_every and (i + 1) % cfg.eval_every == 0) or last_chunk:
                ev = jax.device_get(evaluate(ts.params))
                last_eval = {k: float(np.mean(v)) for k, v in ev.items()}  # Mean over seeds.
                row.update({f"eval/{k}": v for k, v in last_eval.items()})
                if S > 1:
                    per_seed.update({f"eval/{k}": [float(x) for x in np.ravel(v)] for k, v in ev.items()})
            if S > 1:
                row["per_seed"] = per_seed
            if primary:
                _log_row(row, metrics_path, writer)
            if primary and progress_fn is not None and any(k.startswith("eval/") for k in row):
                progress_fn(row["env_steps"], json.loads(json.dumps(row)))  # The row as metrics.jsonl holds it.
            bar.update(per_chunk)
            bar.set_postfix(sps=f"{row['perf/env_steps_per_s']:.0f}", success=f"{row['training/success_rate']:.2f}",
                            eval=f"{last_eval.get('success_rate', float('nan')):.2f}",
                            overrides=f"{last_eval.get('override_rate', float('nan')):.3f}", stage=row["stage"])
            if last_chunk:  # The policy first: a checkpoint marked `policy` vouches for it (_policy_current).
                save_policy(run_dir, ts.params, cfg, env)
                save_checkpoint(run_dir, i, ts, cfg.checkpoint_buffer, policy=True, keep=cfg.keep_checkpoints)
            elif cfg.checkpoint_every and (i + 1) % cfg.checkpoint_every == 0:
                save_checkpoint(run_dir, i, ts, cfg.checkpoint_buffer, keep=cfg.keep_checkpoints)
    finally:
        bar.close()
        writer.close()
    return ts, last_eval


def run(cfg: config.TrainConfig, log=print, progress_fn=None, env=None, eval_env=None) -> dict[str, Any]:
    """Train according to `cfg`, or continue the run `cfg.resume` (see the module docstring).

    Args:
      cfg: a validated config (`config.parse_overrides`).
      log: where lines of text go.
      progress_fn: brax's hook, `progress_fn(env_steps: int, metrics: dict)`, called after every
        evaluation with that chunk's metrics.jsonl row (`training/...`, `eval/...`, `env_steps`, ...),
        e.g. to plot a run in a notebook.
      env, eval_env: any brax `Env` to train and evaluate on instead of ours (as in
        `train.make_trainer`; eval_env defaults to env). The policy is saved with an `env.json`;
        `load_policy(path, env=...)` restores it. A resume needs the same env passed again.

    Returns:
      {"eval": the final evaluation (mean over seeds), "run_dir", "state": the final TrainState, or
      None when a resumed run had nothing left to train}.
    With `cfg.distributed` set, this process is one of several (docs/distributed.md): JAX's
    distributed runtime starts here, before any JAX computation; every process calls `run` with the
    same config but its own `distributed.process_id`, steps its own share of the env copies, and
    returns the same "eval"; its "state" holds global arrays of which it has its own shards.

    Raises:
      ValueError: a config or resume that cannot run, before anything is compiled or written.
      NonFiniteError: a NaN/Inf loss or parameter; the last good checkpoint is kept.
    """
    from otd3_jax.env.scenarios import ScenarioSpec
    from otd3_jax.splits import refuse_test

    # D11: an env of a test layout is refused as a config naming it is (config.validate), before compiling.
    refuse_test(scenarios=[(what, e.spec.name) for what, e in (("env", env), ("eval_env", eval_env))
                           if isinstance(getattr(e, "spec", None), ScenarioSpec)])
    dist.initialize(cfg.distributed)  # Before anything touches JAX (it fixes the devices).
    plan = plan_resume(cfg) if cfg.resume else None
    if plan is not None:
        check_processes(plan)
    start_chunk = 0 if plan is None else int(plan.mark["chunk"]) + 1
    cfg = cfg if plan is None else plan.config
    n_chunks = train.num_chunks(cfg)
    if plan is not None and start_chunk >= n_chunks and _policy_current(plan):
        log(f"nothing left to train: {plan.run_dir} has trained {start_chunk} chunks "
            f"({start_chunk * cfg.chunk_steps * cfg.num_envs} transitions) and total_steps={cfg.total_steps} "
            f"asks for {n_chunks}; nothing written")
        return {"eval": _last_eval(os.path.join(plan.run_dir, "metrics.jsonl")), "run_dir": plan.run_dir,
                "state": None}

    enable_compilation_cache()
    dist.check_layout(cfg)
    train_keys, eval_keys = run_keys(cfg.seed, cfg.num_seeds)
    init, chunk, evaluate = _jitted(cfg, train_keys, log, env, eval_env)
    if plan is None:
        # Process 0's clock names a default run directory: every process must write into the same one.
        cfg = dataclasses.replace(cfg, run_dir=cfg.run_dir or default_run_dir(cfg, dist.broadcast_int(int(time.time()))))
    run_dir = _start(cfg, log) if plan is None else _reopen(plan, log)
    t_start = time.perf_counter()
    ts = init(train_keys)
    if plan is not None:
        ts, _ = restore_checkpoint(run_dir, ts)
    if start_chunk < n_chunks:
        # Compiled ahead, so that the progress bar's rate and ETA count training only.
        log("compiling the training chunk and the evaluation (minutes on a CPU; a rerun of the same "
            "config reads JAX's cache) ...")
        t0 = time.perf_counter()
        # Lowered from the fresh state's shapes, not from `ts`: a restored state's arrays are committed to
        # their device, lower with sharding annotations, and would miss the cache a fresh run filled.
        fresh = jax.eval_shape(init, train_keys)
        chunk, evaluate = compile_side_by_side([chunk.lower(fresh), evaluate.lower(fresh.params, eval_keys)])
        compile_s = time.perf_counter() - t0
        log(f"compiled in {compile_s:.1f}s")
        ts, last_eval = _train(cfg, run_dir, ts, range(start_chunk, n_chunks), chunk,
                               lambda params: evaluate(params, eval_keys), log, progress_fn, env)
    else:  # Trained to the end, but stopped before the policy was saved.
        save_policy(run_dir, ts.params, cfg, env)
        _write_marker(run_dir, start_chunk - 1, bool(plan.mark["buffer"]), policy=True)
        last_eval, compile_s = _last_eval(os.path.join(run_dir, "metrics.jsonl")), None
    timing = f"compile: {compile_s:.1f}s, " if compile_s is not None else ""
    log(f"{timing}total wall time {time.perf_counter() - t_start:.1f}s")
    log(f"final evaluation on {config.eval_scenario_of(cfg)} (deterministic policy, {cfg.eval_envs} copies x "
        f"{cfg.eval_targets} targets): success_rate={last_eval.get('success_rate', float('nan')):.3f} "
        f"collision_rate={last_eval.get('collision_rate', float('nan')):.3f} "
        f"timeout_rate={last_eval.get('timeout_rate', float('nan')):.3f} goals={last_eval.get('goals', 0):.0f} "
        f"override_rate={last_eval.get('override_rate', float('nan')):.3f} (share of actions the safety filter replaced)")
    log(f"policy saved to {os.path.abspath(os.path.join(run_dir, 'policy'))}")
    return {"eval": last_eval, "run_dir": run_dir, "state": ts}
