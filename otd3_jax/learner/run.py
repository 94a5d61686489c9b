"""The thin Python driver around jitted chunks: run directory, logs, progress, eval, checkpoints.

A run directory holds `config.yaml` (the resolved config), `metrics.jsonl` (one JSON object per
chunk), TensorBoard events under `tb/`, orbax checkpoints under `checkpoints/<chunk>/` with a
`checkpoints/latest.json` marker written last (a crash mid-save never leaves a half checkpoint
marked as good), and the final policy under `policy/`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.learner import config as C
from otd3_jax.learner import train as T


class NonFiniteError(FloatingPointError):
    """Training produced a NaN/Inf; the last good checkpoint is kept."""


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


def save_checkpoint(run_dir: str, chunk_idx: int, ts: T.TrainState, with_buffer: bool) -> str:
    """Save the whole state (buffer optional) and then mark it as the latest good checkpoint."""
    root = os.path.join(os.path.abspath(run_dir), "checkpoints")
    path = os.path.join(root, f"{chunk_idx:06d}")
    if os.path.exists(path):
        shutil.rmtree(path)
    ck = _checkpointer()
    ck.save(os.path.join(path, "state"), _flat(ts.replace(buffer=None)))
    if with_buffer:
        ck.save(os.path.join(path, "buffer"), _flat(ts.buffer))
    ck.wait_until_finished()
    tmp = os.path.join(root, "latest.json.tmp")
    with open(tmp, "w") as f:
        json.dump({"chunk": chunk_idx, "path": path, "buffer": with_buffer}, f)
    os.replace(tmp, os.path.join(root, "latest.json"))  # Atomic: the marker only names complete saves.
    return path


def latest_checkpoint(run_dir: str) -> dict | None:
    """The `latest.json` marker of a run, or None."""
    p = os.path.join(run_dir, "checkpoints", "latest.json")
    if not os.path.exists(p):
        return None
    with open(p) as f:
        return json.load(f)


def restore_checkpoint(run_dir: str, template: T.TrainState) -> tuple[T.TrainState, int]:
    """Restore the latest checkpoint into the structure of `template`; returns (state, chunk)."""
    mark = latest_checkpoint(run_dir)
    if mark is None:
        raise ValueError(f"resume={run_dir!r}: no checkpoint found (expected {run_dir}/checkpoints/latest.json)")
    ck = _checkpointer()
    abstract = lambda t: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), _flat(t))  # noqa: E731
    no_buf = template.replace(buffer=None)
    state = _unflat(ck.restore(os.path.join(mark["path"], "state"), abstract(no_buf)), no_buf)
    buf = template.buffer
    if mark["buffer"]:
        buf = _unflat(ck.restore(os.path.join(mark["path"], "buffer"), abstract(template.buffer)), template.buffer)
    return state.replace(buffer=buf), int(mark["chunk"])


def save_policy(run_dir: str, params: dict, cfg: C.TrainConfig) -> str:
    """The final policy parameters (actor or Q-network) and the config beside them.

    With `cfg.num_seeds` > 1, `params` holds every seed stacked on a leading axis."""
    path = os.path.abspath(os.path.join(run_dir, "policy"))
    if os.path.exists(path):
        shutil.rmtree(path)
    ck = _checkpointer()
    key = "q" if cfg.algo == "dqn" else "actor"
    ck.save(os.path.join(path, "params"), {key: params[key]})
    ck.wait_until_finished()
    with open(os.path.join(path, "config.yaml"), "w") as f:
        f.write(C.to_yaml(cfg))
    return path


def _policy_dir(path: str) -> str:
    """The folder holding config.yaml and params/ (`path` or `path`/policy); ValueError if none."""
    if os.path.isdir(os.path.join(path, "policy")):
        path = os.path.join(path, "policy")
    if not os.path.exists(os.path.join(path, "config.yaml")) or not os.path.isdir(os.path.join(path, "params")):
        raise ValueError(f"{path!r} holds no policy (expected config.yaml and params/ there or under policy/)")
    return path


def policy_config(path: str) -> C.TrainConfig:
    """The TrainConfig a saved policy was trained with, read without loading (or compiling) anything."""
    return C.from_yaml(os.path.join(_policy_dir(path), "config.yaml"))


def load_policy(path: str):
    """(params, config, policy_fn) from a `policy/` folder (or a run directory holding one).

    `policy_fn(params, obs (..., D)) -> action (..., A)` is deterministic. When the run trained
    `config.num_seeds` > 1 seeds, every leaf of `params` has a leading seed axis (take seed i with
    `jax.tree.map(lambda x: x[i], params)`).
    Raises:
      ValueError: no policy there.
    """
    path = _policy_dir(path)
    cfg = C.from_yaml(os.path.join(path, "config.yaml"))
    tr = T.make_trainer(cfg)
    ck = _checkpointer()
    keys = jax.random.split(jax.random.PRNGKey(0), cfg.num_seeds)
    init = jax.vmap(tr.init) if cfg.num_seeds > 1 else (lambda k: tr.init(k[0]))
    template = jax.eval_shape(init, keys).params
    key = "q" if cfg.algo == "dqn" else "actor"
    params = ck.restore(os.path.join(os.path.abspath(path), "params"), {key: template[key]})
    return params, cfg, tr.policy


def _finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating))


def default_run_dir(cfg: C.TrainConfig) -> str:
    scen = "+".join(os.path.splitext(os.path.basename(n))[0] for n in C.scenario_names(cfg.scenario))
    return os.path.join("runs", f"{cfg.algo}-{scen}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")


def enable_compilation_cache() -> None:
    """Reuse compiled programs across runs (JAX's persistent cache; OTD3_JAX_CACHE='' disables)."""
    path = os.environ.get("OTD3_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "otd3_jax", "xla"))
    if path and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def run(cfg: C.TrainConfig, log=print) -> dict[str, Any]:
    """Train according to `cfg`; returns the final evaluation (mean over seeds) and the run dir."""
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    enable_compilation_cache()
    start_chunk = 0
    if cfg.resume:
        saved = C.from_yaml(os.path.join(cfg.resume, "config.yaml"))
        # Continue the saved run; only the length of training may change on resume.
        cfg = C.validate(T.replace_config(saved, total_steps=max(cfg.total_steps, saved.total_steps),
                                          run_dir=cfg.resume, resume=cfg.resume, progress=cfg.progress))
    run_dir = cfg.run_dir or default_run_dir(cfg)
    cfg.run_dir = run_dir
    os.makedirs(run_dir, exist_ok=True)
    resolved = C.to_yaml(cfg)
    log(f"run_dir: {run_dir}\n--- resolved config ---\n{resolved}-----------------------")
    with open(os.path.join(run_dir, "config.yaml"), "w") as f:
        f.write(resolved)

    S = cfg.num_seeds
    mesh = T.data_mesh(cfg.num_envs) if S == 1 else None  # Seeds are vmapped on one device.
    tr = T.make_trainer(cfg, mesh)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), S)
    if S > 1:
        init, chunk, evaluate = jax.vmap(tr.init), jax.vmap(tr.chunk), jax.vmap(tr.evaluate)
    else:
        keys = keys[0]
        init, chunk, evaluate = tr.init, tr.chunk, tr.evaluate
    if mesh is not None:
        shard = tr.state_sharding(jax.eval_shape(init, keys))
        log(f"data parallel over {mesh.devices.size} devices: {cfg.num_envs // mesh.devices.size} copies each")
        init = jax.jit(init, out_shardings=shard)
        chunk = jax.jit(chunk, in_shardings=(shard,), out_shardings=(shard, None), donate_argnums=0)
    else:
        init = jax.jit(init)
        chunk = jax.jit(chunk, donate_argnums=0)
    evaluate = jax.jit(evaluate)

    ts = init(keys)
    if cfg.resume:
        ts, start_chunk = restore_checkpoint(cfg.resume, ts)
        start_chunk += 1
        log(f"resumed from chunk {start_chunk - 1} of {cfg.resume}")
    n_chunks = T.num_chunks(cfg)
    writer = SummaryWriter(os.path.join(run_dir, "tb"))
    metrics_path = os.path.join(run_dir, "metrics.jsonl")
    mean = lambda m: {k: float(np.mean(v)) for k, v in m.items()}  # noqa: E731  (over seeds)
    ev_key = jax.random.PRNGKey(cfg.seed + 10_000)
    bar = tqdm(total=n_chunks * cfg.chunk_steps * cfg.num_envs, initial=start_chunk * cfg.chunk_steps * cfg.num_envs,
               unit="step", unit_scale=True, disable=not cfg.progress, dynamic_ncols=True, desc=cfg.algo)
    last_eval: dict = {}
    t_start = time.perf_counter()
    compile_s = None
    for i in range(start_chunk, n_chunks):
        t0 = time.perf_counter()
        ts, m = chunk(ts)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        if compile_s is None:
            compile_s = dt
        if S == 1:
            row = T.summarize({k: np.sum(v) for k, v in m.items()})
        else:  # Mean over seeds, and every seed's value under "per_seed" (for bands in figures).
            seeds = [T.summarize({k: np.sum(v[s]) for k, v in m.items()}) for s in range(S)]
            row = {k: float(np.mean([r[k] for r in seeds])) for k in seeds[0]}
            per_seed = {k: [float(r[k]) for r in seeds] for k in seeds[0]}
        if not (math.isfinite(row["training/critic_loss"]) and math.isfinite(row["training/actor_loss"])
                and _finite(ts.params)):
            bar.close()
            mark = latest_checkpoint(run_dir)
            msg = (f"non-finite loss or parameters in chunk {i} (critic_loss={row['training/critic_loss']}, "
                   f"actor_loss={row['training/actor_loss']}); stopped. Last good checkpoint: "
                   f"{mark['path'] if mark else 'none'}")
            log(msg)
            raise NonFiniteError(msg)
        steps = (i + 1) * cfg.chunk_steps * cfg.num_envs
        row.update({"chunk": i, "env_steps": steps, "stage": int(np.max(jax.device_get(ts.stage))),
                    "perf/env_steps_per_s": cfg.chunk_steps * cfg.num_envs * S / dt,
                    "perf/updates_per_s": cfg.chunk_steps * cfg.learner.updates_per_step * S / dt,
                    "time_s": time.perf_counter() - t_start})
        last_chunk = i == n_chunks - 1
        if (cfg.eval_every and (i + 1) % cfg.eval_every == 0) or last_chunk:
            ev = jax.device_get(evaluate(ts.params, jax.random.split(ev_key, S) if S > 1 else ev_key))
            last_eval = mean(ev)
            row.update({f"eval/{k}": v for k, v in last_eval.items()})
            if S > 1:
                per_seed.update({f"eval/{k}": [float(x) for x in np.ravel(v)] for k, v in ev.items()})
        if S > 1:
            row["per_seed"] = per_seed
        with open(metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        for k, v in row.items():
            if isinstance(v, float):
                writer.add_scalar(k, v, steps)
        bar.update(cfg.chunk_steps * cfg.num_envs)
        bar.set_postfix(sps=f"{row['perf/env_steps_per_s']:.0f}", success=f"{row['training/success_rate']:.2f}",
                        eval=f"{last_eval.get('success_rate', float('nan')):.2f}", stage=row["stage"])
        if (cfg.checkpoint_every and (i + 1) % cfg.checkpoint_every == 0) or last_chunk:
            save_checkpoint(run_dir, i, ts, cfg.checkpoint_buffer)
    bar.close()
    writer.close()
    policy_dir = save_policy(run_dir, ts.params, cfg)
    log(f"compile+first chunk: {compile_s:.1f}s, total wall time {time.perf_counter() - t_start:.1f}s")
    log(f"final evaluation on {C.eval_scenario_of(cfg)} (deterministic policy, {cfg.eval_envs} copies x "
        f"{cfg.eval_steps} steps): success_rate={last_eval.get('success_rate', float('nan')):.3f} "
        f"collision_rate={last_eval.get('collision_rate', float('nan')):.3f} "
        f"timeout_rate={last_eval.get('timeout_rate', float('nan')):.3f} goals={last_eval.get('goals', 0):.0f}")
    log(f"policy saved to {policy_dir}")
    return {"eval": last_eval, "run_dir": run_dir, "state": ts}
