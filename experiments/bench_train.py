"""Training throughput, chunk compile time and replay-buffer cost against capacity.

1. Training: for each `--num-envs` N, the `--algo` preset with otherwise default settings, learning
   already started (`learning_starts=0`, curriculum off; with a small N, extra warm-up chunks until
   the buffer holds one batch), `chunk_steps=K`. The chunk is jitted with the whole `TrainState`
   donated (`donate_argnums=0`). The first call (compile + one chunk) is timed, then one more chunk;
   their difference is printed as the compile time. Then `--repeats` chunks are timed with
   `jax.block_until_ready` and the best is reported as env transitions/s (N * K per chunk) and
   gradient updates/s (K * updates_per_step per chunk, each on a batch of `learner.batch_size`).
2. Buffer: `buffer.init(E, columns, obs_dim, act_dim, start_pos)` at 10k, 100k (diagnostic) and 1M
   capacity, marked full so that sampling spans every column. One jitted call runs `--buffer-iters`
   iterations of {one `insert` (one column for all E copies, ~1% of them ending an episode) then
   `sample_indices` + `gather` of `--batch` rows} under `lax.scan`, with the buffer donated. The best
   of `--buffer-repeats` calls (after a warm-up call) gives microseconds per insert+sample; within
   each repeat the capacities are timed in turn, so load from other processes hits them alike. The
   ratio 1M/10k is the issue's figure (target: within 1.5x). Insert alone, sample alone, and
   insert+sample as one jitted call per iteration (adds Python dispatch) are printed as diagnostics.
   Donation is checked: the input buffer must be deleted after every call (no copy per call).

    python -m experiments.bench_train --num-envs 1024 4096 --algo otd3 --chunk-steps 20 --repeats 3

3. Processes (`--processes 1 2`): the training measurement of 1. over D = max(--processes) devices laid
   out as P processes x D / P devices for each P given (1 process x 2 forced CPU devices, 2 processes
   x 1 device over gloo): every layout a fresh set of subprocesses on 127.0.0.1 (JAX's distributed
   runtime, `otd3_jax.learner.distributed`), the chunk jitted as `run` jits it (global 'data' mesh,
   state donated). On one machine the difference is what the cross-process collectives cost.
   The last lines then are `env_steps_per_s_<N>_p<P>=` and `updates_per_s_<N>_p<P>=`.

4. Phases (`--phases --preset otd3-plus`): where a run's time goes, for `--phase-seeds` seeds (1 and 3)
   as `experiments.train` builds it (`run._jitted`: seeds vmapped). Trace, lower and XLA-compile time of
   the training chunk and of the evaluation, each alone (JAX's persistent cache off), then both
   compiled side by side as `run` does (`run.compile_side_by_side`); env steps/s and updates/s of
   the compiled chunk (learning on, best of `--repeats`). For one seed, the share of a chunk's step
   spent in each part, read from its parts timed alone at the chunk's shapes (each a jitted
   `lax.scan` of `--chunk-steps` iterations, its input fed from the carry so XLA cannot hoist it):
   the env step (with the filter and the path hint), the env step without the filter (the filter's
   share is the difference) and without the path hint, the demonstrator's labels of the copies'
   observations, the buffer's insert + one batch's sample, and `updates_per_step` gradient updates.
   The parts' sum beside the chunk's step says what fusing them in one program saves or costs. For
   the TD3 family, one update by part the same way (`iters` 20): the critic's loss and gradient (of
   it the TD3 target), the actor's, clipping + Adam, one batch's sample, and the whole update (the
   gradient updates above, per update).

Timings are wall-clock on whatever JAX backend is default (CPU here). The last lines are
`key=value`: `env_steps_per_s_<N>=`, `updates_per_s_<N>=` for each N, `chunk_compile_s=` (the largest
over N), `buffer_us_10k=`, `buffer_us_1m=`, `buffer_ratio=`.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.learner import buffer

CAPACITIES = {"10k": 10_000, "100k": 100_000, "1m": 1_000_000}  # 100k: diagnostic only.


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """(result, seconds) of `fn()` with every output array ready."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0


def bench_training(algo: str, num_envs: int, chunk_steps: int, repeats: int, seed: int,
                   extra: list[str]) -> dict[str, float]:
    """Chunk compile time and best-of-`repeats` training throughput for one N (`extra`: more overrides)."""
    from otd3_jax.learner.config import parse_overrides
    from otd3_jax.learner.train import make_trainer

    cfg = parse_overrides([f"algo={algo}", f"num_envs={num_envs}", "learning_starts=0",
                           f"chunk_steps={chunk_steps}", "curriculum.enabled=false", *extra])
    tr = make_trainer(cfg)
    ts, init_s = _timed(lambda: jax.jit(tr.init)(jax.random.PRNGKey(seed)))
    chunk = jax.jit(tr.chunk, donate_argnums=0)

    (ts, _), first_s = _timed(lambda: chunk(ts))  # Compile + one chunk.
    fills = 0
    while int(buffer.size(ts.buffer)) < cfg.learner.batch_size and fills < 1000:  # Small N: fill one batch first.
        ts, _ = jax.block_until_ready(chunk(ts))
        fills += 1
    old = ts.buffer.data
    (ts, _), second_s = _timed(lambda: chunk(ts))
    donated = old.is_deleted()
    best = float("inf")
    u0, e0 = int(ts.updates), int(ts.env_steps)
    for r in range(repeats):
        (ts, _), dt = _timed(lambda: chunk(ts))
        best = min(best, dt)
        print(f"  N={num_envs} chunk {r}: {dt:.3f} s  ({num_envs * chunk_steps / dt:,.0f} env steps/s, "
              f"{chunk_steps * cfg.learner.updates_per_step / dt:,.1f} updates/s)")
    upd_per_chunk = (int(ts.updates) - u0) / repeats
    steps_per_chunk = (int(ts.env_steps) - e0) / repeats
    expected = chunk_steps * cfg.learner.updates_per_step
    if upd_per_chunk != expected:  # Learning must be on for every step of a timed chunk.
        print(f"  WARNING: {upd_per_chunk} updates per chunk, expected {expected}")
    compile_s = first_s - second_s
    print(f"  N={num_envs}: init (compile + run) {init_s:.2f} s, first chunk {first_s:.2f} s, "
          f"next chunk {second_s:.3f} s "
          f"-> chunk compile {compile_s:.2f} s; state donated={donated}; obs_dim={tr.env.observation_size} "
          f"act_dim={tr.env.action_size} batch={cfg.learner.batch_size} updates_per_step="
          f"{cfg.learner.updates_per_step} buffer_columns={ts.buffer.columns} fill_chunks={fills}")
    return dict(env_steps_per_s=steps_per_chunk / best, updates_per_s=upd_per_chunk / best,
                chunk_compile_s=compile_s, obs_dim=tr.env.observation_size)


def _chunk_rates(chunk: Callable, ts: Any, repeats: int) -> tuple[Any, float, float, float]:
    """(state, best chunk seconds, env steps/s, updates/s) over `repeats` timed calls of a compiled chunk;
    counters summed over seeds when they are vmapped."""
    count = lambda x: int(np.sum(np.asarray(x)))  # noqa: E731
    best, u0, e0 = float("inf"), count(ts.updates), count(ts.env_steps)
    for _ in range(repeats):
        (ts, _), dt = _timed(lambda: chunk(ts))
        best = min(best, dt)
    return (ts, best, (count(ts.env_steps) - e0) / repeats / best, (count(ts.updates) - u0) / repeats / best)


def _phase_config(preset: str, num_seeds: int, chunk_steps: int, extra: list[str]):
    """The TrainConfig `--phases` measures: the preset, learning from the first step."""
    from otd3_jax.learner.config import parse_overrides

    return parse_overrides([f"preset={preset}", f"num_seeds={num_seeds}", "learning_starts=0",
                            f"chunk_steps={chunk_steps}", *extra])


def _best_of(fn: Callable[[], Any], repeats: int) -> float:
    """Best wall time of `repeats` calls of fn() (after one warm-up call)."""
    jax.block_until_ready(fn())
    return min(_timed(fn)[1] for _ in range(repeats))


def _looped(body: Callable, x: Any, iters: int) -> Callable[[], Any]:
    """A jitted call running body(x') `iters` times, x' = x + 0 * (a carry the last result feeds), so XLA
    cannot hoist the work out of the loop; returns a thunk for timing."""
    leaves = [a for a in jax.tree.leaves(x) if jnp.issubdtype(a.dtype, jnp.floating)]
    if not leaves:
        raise ValueError("the part to time needs a float input to thread the carry through")

    def run(x):
        def step(c, _):
            xc = jax.tree.map(lambda a: a + (0.0 * c).astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, x)
            out = body(xc)
            return sum(jnp.sum(o.astype(jnp.float32)) * 0.0 for o in jax.tree.leaves(out)
                       if jnp.issubdtype(o.dtype, jnp.number)) + c, None
        return jax.lax.scan(step, jnp.float32(0.0), None, length=iters)[0]

    f = jax.jit(run)
    return lambda: f(x)


def _part_shares(cfg, repeats: int) -> tuple[dict[str, float], dict[str, float]]:
    """Milliseconds per vectorised step of each part of one seed's chunk, timed alone (see 4.), and, for
    the TD3 family, per gradient update of each part of one update ({} otherwise)."""
    from otd3_jax.learner import networks, train
    from otd3_jax.learner.train import make_trainer, replace_config

    tr = make_trainer(cfg)
    env, n, k_steps = tr.env, cfg.num_envs, cfg.chunk_steps
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    obs = ts.env_state.obs
    action = jax.random.uniform(jax.random.PRNGKey(1), (n, env.action_size), minval=-1.0, maxval=1.0)
    ms = lambda thunk, iters: _best_of(thunk, repeats) / iters * 1e3  # noqa: E731
    out = {}
    out["env step"] = ms(_looped(lambda a: env.step_batch(ts.env_state, a), action, k_steps), k_steps)
    for name, key in (("without the filter", "env.safety_filter"), ("without the path hint", "env.path_hint")):
        if getattr(cfg.env, key.split(".")[1]):
            other = make_trainer(replace_config(cfg, **{key: False}))
            st = jax.jit(other.init)(jax.random.PRNGKey(0)).env_state
            out[f"env step {name}"] = ms(_looped(lambda a, e=other.env, s=st: e.step_batch(s, a), action, k_steps),
                                         k_steps)
    demo = networks.demonstrator(cfg.learner.demo, env)
    if demo is not None:
        out["demonstrator labels"] = ms(_looped(demo, obs, k_steps), k_steps)
    _, stored = jax.jit(lambda p, o, k: train.AGENTS[cfg.algo](cfg, env).act(p, o, k, jnp.int32(2**30)))(
        ts.params, obs, jax.random.PRNGKey(2))
    ts = ts.replace(buffer=ts.buffer.replace(col=jnp.int32(ts.buffer.columns)))  # Full: samples span it all.
    sample = train.make_sample(cfg, train.goal_fns(cfg, env))
    zeros_b, zeros_p = jnp.zeros((n,), bool), jnp.zeros((n, 2))

    def buffer_part(o):
        buf = buffer.insert(ts.buffer, o, stored, jnp.zeros((n,)), o, zeros_b, zeros_b, zeros_b, zeros_p, zeros_p,
                            zeros_b, zeros_b)
        return sample(buf, jax.random.PRNGKey(3))

    out["buffer insert + sample"] = ms(_looped(buffer_part, obs, k_steps), k_steps)
    ups = cfg.learner.updates_per_step
    upd = jax.jit(lambda t, k: jax.lax.scan(tr.update, t, jax.random.split(k, ups * k_steps))[0].params)
    out[f"{ups} gradient updates"] = _best_of(lambda: upd(ts, jax.random.PRNGKey(4)), repeats) / k_steps * 1e3
    if cfg.algo not in ("otd3", "td3"):
        return out, {}
    return out, {**_update_parts(cfg, tr, ts, sample, repeats), "the whole update": out[f"{ups} gradient updates"] / ups}


def _update_parts(cfg, tr, ts, sample, repeats: int, iters: int = 20) -> dict[str, float]:
    """Milliseconds per gradient update of each part of one TD3-family update, timed alone (see 4.), for
    `_part_shares`' trainer `tr`, its state `ts` (buffer full) and its batch sampler."""
    import optax

    from otd3_jax.learner import losses, td3

    env, lc = tr.env, cfg.learner
    pc = td3.make_pieces(cfg, env)
    batch = td3.split_stored(jax.jit(sample)(ts.buffer, jax.random.PRNGKey(3)), env.action_size, pc.collect, pc.keep, pc.weighted)
    p, tgt, key = ts.params, ts.target, jax.random.PRNGKey(5)
    ms = lambda body, x: _best_of(_looped(body, x, iters), repeats) / iters * 1e3  # noqa: E731
    c_grad = lambda x: jax.value_and_grad(pc.critic_loss, has_aux=True)(x[0], tgt["actor"], tgt["critic"], x[1], key)
    target = lambda x: losses.td3_target(  # noqa: E731
        x["reward"], x["terminal"], x["next_obs"], key, lambda o: pc.actor.apply(tgt["actor"], o),
        lambda o, a: pc.critic.apply(tgt["critic"], o, a), x.get("discount", lc.discount), lc.policy_noise, lc.noise_clip)
    a_grad = lambda x: jax.value_and_grad(pc.actor_loss, has_aux=True)(x[0], p["critic"], x[1], lc.demo_weight)
    g = jax.tree.map(jnp.ones_like, p["critic"])
    c_opt = lambda x: optax.apply_updates(x[0], pc.c_tx.update(x[1], ts.opt["critic"], x[0])[0])  # noqa: E731
    return {"critic loss + gradient": ms(c_grad, (p["critic"], batch)),
            "of it: the TD3 target": ms(target, batch),
            "actor loss + gradient": ms(a_grad, (p["actor"], batch)),
            "clip + Adam (critic)": ms(c_opt, (p["critic"], g)),
            "one batch sampled": ms(lambda o: sample(ts.buffer, jax.random.PRNGKey(3)), batch["obs"])}


def phase_compile(preset: str, seeds: list[int], chunk_steps: int, extra: list[str]) -> dict[str, dict]:
    """Compile times of `preset`'s chunk and evaluation per seed count, in this process (JAX's caches off).

    Uses only what `experiments.train` uses (`run._jitted`, `run.run_keys`), so that it measures an older
    commit's code as well (`--against`). 'run' is what `run` does: the two compiled side by side where the
    code has `run.compile_side_by_side`, else one after the other.
    """
    from otd3_jax.learner import run as R

    jax.config.update("jax_enable_compilation_cache", False)
    out = {}
    for ns in seeds:
        cfg = _phase_config(preset, ns, chunk_steps, extra)
        keys, eval_keys = R.run_keys(cfg.seed, ns)
        t0 = time.perf_counter()
        init, chunk, evaluate = R._jitted(cfg, keys, log=lambda s: None)
        shapes = jax.eval_shape(init, keys)
        r = dict(build=time.perf_counter() - t0)
        for name, fn, args in (("chunk", chunk, (shapes,)), ("eval", evaluate, (shapes.params, eval_keys))):
            t0 = time.perf_counter()
            traced = fn.trace(*args)
            t1 = time.perf_counter()
            lowered = traced.lower()
            t2 = time.perf_counter()
            lowered.compile()
            r.update({f"{name}_trace": t1 - t0, f"{name}_lower": t2 - t1, f"{name}_compile": time.perf_counter() - t2})
        r["serial"] = r["chunk_compile"] + r["eval_compile"]
        side = getattr(R, "compile_side_by_side", None)
        if side is not None:
            jax.clear_caches()  # Compile anew, not from the executables just built.
            lowered = [chunk.lower(shapes), evaluate.lower(shapes.params, eval_keys)]
            t0 = time.perf_counter()
            side(lowered)
            r["side_by_side"] = time.perf_counter() - t0
        r["run"] = r.get("side_by_side", r["serial"])
        out[str(ns)] = r
    return out


def _phase_compile_in(tree: str, args: argparse.Namespace) -> dict[str, dict]:
    """`phase_compile` in a fresh process importing otd3_jax from `tree` (a checkout of any commit)."""
    import json
    import subprocess
    import sys

    cmd = [sys.executable, os.path.abspath(__file__), "--phase-worker", "--preset", args.preset, "--chunk-steps",
           str(args.chunk_steps), "--phase-seeds", *map(str, args.phase_seeds), "--set", *args.set]
    env = dict(os.environ, PYTHONPATH=os.path.abspath(tree), OTD3_JAX_CACHE="")
    res = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = [x for x in res.stdout.splitlines() if x.startswith("PHASE ")]
    if res.returncode or not lines:
        raise RuntimeError(f"the compile worker on {tree} exited with {res.returncode}:\n{res.stdout[-3000:]}")
    return json.loads(lines[-1][len("PHASE "):])


def bench_phases(args: argparse.Namespace) -> list[str]:
    """Section 4: compile times (this tree and `--against`, interleaved), run times and the parts' shares."""
    from otd3_jax.learner import run as R

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    trees = {"this": here, **({"against": args.against} if args.against else {})}
    times: dict[str, list[dict]] = {t: [] for t in trees}
    for _ in range(args.phase_repeats):  # Interleaved, so a burst of load hits both trees alike.
        for name, tree in trees.items():
            times[name].append(_phase_compile_in(tree, args))
    results = []
    for ns in map(str, args.phase_seeds):
        for name, tree in trees.items():
            best = {k: min(r[ns][k] for r in times[name]) for k in times[name][0][ns]}
            side = f", side by side {best['side_by_side']:.1f} s" if "side_by_side" in best else ""
            print(f"  {ns} seed(s), {name} ({tree}): build {best['build']:.1f} s; chunk: trace {best['chunk_trace']:.1f} s, "
                  f"lower {best['chunk_lower']:.1f} s, compile {best['chunk_compile']:.1f} s; evaluation: trace "
                  f"{best['eval_trace']:.1f} s, lower {best['eval_lower']:.1f} s, compile {best['eval_compile']:.1f} s; "
                  f"chunk + evaluation one after the other {best['serial']:.1f} s{side}", flush=True)
            results.append(f"compile_s_{ns}_{name}={best['run']:.1f}")
        if args.against:
            ratio = min(r[ns]["run"] for r in times["this"]) / min(r[ns]["run"] for r in times["against"])
            print(f"  {ns} seed(s): chunk + evaluation compile as run does it, this / against = {ratio:.2f}")
            results.append(f"compile_ratio_{ns}={ratio:.3f}")
    if args.skip_train:
        return results
    for ns in args.phase_seeds:  # Run times, this tree only.
        cfg = _phase_config(args.preset, ns, args.chunk_steps, args.set)
        keys, eval_keys = R.run_keys(cfg.seed, ns)
        init, chunk, evaluate = R._jitted(cfg, keys, log=lambda s: None)
        ts = init(keys)
        ts, _ = jax.block_until_ready(chunk(ts))  # Compile, and fill the buffer past one batch.
        ts, best, steps, ups = _chunk_rates(chunk, ts, args.repeats)
        jax.block_until_ready(evaluate(ts.params, eval_keys))
        _, eval_s = _timed(lambda: evaluate(ts.params, eval_keys))
        step_ms = best / args.chunk_steps * 1e3
        print(f"  {ns} seed(s): {steps:,.0f} env steps/s and {ups:,.1f} updates/s over all seeds "
              f"({step_ms:.1f} ms per vectorised step); one evaluation {eval_s:.1f} s", flush=True)
        results += [f"env_steps_per_s_{ns}={steps:.0f}", f"updates_per_s_{ns}={ups:.1f}"]
        if ns == 1:
            parts, update_parts = _part_shares(cfg, args.repeats)
            for name, v in parts.items():
                print(f"    {name:34s} {v:7.2f} ms per step ({100 * v / step_ms:5.1f} % of the chunk's step)")
            total = sum(v for k, v in parts.items() if "without" not in k)
            print(f"    sum of the parts (env step, demonstrator, buffer, updates) {total:.2f} ms against {step_ms:.2f} ms "
                  f"for the chunk's step")
            if update_parts:
                print(f"    one gradient update, by part (the actor's every {cfg.learner.policy_delay}th):")
                for name, v in update_parts.items():
                    print(f"      {name:32s} {v:7.2f} ms")
    return results

def bench_layout(algo: str, num_envs: int, chunk_steps: int, repeats: int, seed: int, extra: list[str],
                 distributed: list[str]) -> dict[str, float] | None:
    """In one of the processes of a layout: best-of-`repeats` chunk throughput, the chunk jitted as
    `run` jits it over the global mesh. Returns the numbers on process 0, None on the others."""
    from otd3_jax.learner import distributed as dist
    from otd3_jax.learner import run as R
    from otd3_jax.learner.config import parse_overrides

    cfg = parse_overrides([f"algo={algo}", f"num_envs={num_envs}", "learning_starts=0", f"chunk_steps={chunk_steps}",
                           "curriculum.enabled=false", *extra, *distributed])
    dist.initialize(cfg.distributed)
    dist.check_layout(cfg)
    keys, _ = R.run_keys(cfg.seed, 1)
    init, chunk, _ = R._jitted(cfg, keys, log=lambda s: None)
    ts = init(keys)
    (ts, _), first_s = _timed(lambda: chunk(ts))  # Compile + one chunk.
    while int(buffer.size(ts.buffer)) < cfg.learner.batch_size:  # Small N: fill one batch first.
        ts, _ = jax.block_until_ready(chunk(ts))
    ts, _, steps, ups = _chunk_rates(chunk, ts, repeats)
    out = dict(env_steps_per_s=steps, updates_per_s=ups, first_chunk_s=first_s)
    return out if dist.is_primary() else None


def run_layout(processes: int, devices: int, args: argparse.Namespace, num_envs: int) -> dict[str, float]:
    """`bench_layout` in `processes` fresh subprocesses of `devices` CPU devices each; process 0's numbers."""
    import json
    import subprocess
    import sys

    from experiments import launch

    port = launch.free_port()
    worker = [sys.executable, "-m", "experiments.bench_train", "--layout-worker", "--algo", args.algo,
              "--num-envs", str(num_envs), "--chunk-steps", str(args.chunk_steps), "--repeats", str(args.repeats),
              "--seed", str(args.seed), "--set", *args.set]
    meet = lambda i: [f"distributed.coordinator=127.0.0.1:{port}", f"distributed.num_processes={processes}",  # noqa: E731
                      f"distributed.process_id={i}"] if processes > 1 else []
    procs = [subprocess.Popen([*worker, *meet(i)], env=launch.process_env(i, devices, gpu=False),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(processes)]
    outs = [p.communicate()[0] for p in procs]
    for i, (p, out) in enumerate(zip(procs, outs)):
        if p.returncode:
            raise RuntimeError(f"layout {processes} x {devices}: process {i} exited with {p.returncode}:\n{out[-3000:]}")
    line = [x for x in outs[0].splitlines() if x.startswith("LAYOUT ")][-1]
    return json.loads(line[len("LAYOUT "):])


def _buffer_inputs(num_envs: int, obs_dim: int, act_dim: int, key: jax.Array) -> dict[str, jax.Array]:
    """One transition per copy (fixed arrays; which copies end an episode varies per step)."""
    k = jax.random.split(key, 5)
    return dict(obs=jax.random.normal(k[0], (num_envs, obs_dim)), action=jax.random.uniform(k[1], (num_envs, act_dim)),
                reward=jax.random.normal(k[2], (num_envs,)), next_obs=jax.random.normal(k[3], (num_envs, obs_dim)),
                pos=jax.random.uniform(k[4], (num_envs, 2)))


def _insert(buf: buffer.Buffer, x: dict[str, jax.Array]) -> buffer.Buffer:
    """One insert: one column for every copy, about 1% of the copies ending an episode."""
    done = (jnp.arange(buf.num_envs) + buf.col) % 97 == 0
    return buffer.insert(buf, x["obs"], x["action"], x["reward"], x["next_obs"], done, done, done & (buf.col % 2 == 0),
                    x["pos"], x["pos"])


def _sample(buf: buffer.Buffer, key: jax.Array, batch: int) -> jax.Array:
    """One `sample_indices` + `gather`; every gathered field feeds the checksum, so none is dead code."""
    rows, cols = buffer.sample_indices(buf, key, batch)
    return sum(jnp.sum(v.astype(jnp.float32)) for v in buffer.gather(buf, rows, cols).values())


def _kernels(batch: int) -> dict[str, Callable]:
    """(buffer, inputs, key) -> (buffer, checksum) for each timed operation."""
    def both(buf, x, key):
        buf = _insert(buf, x)
        return buf, _sample(buf, key, batch)  # Sample after the write, as the trainer does.

    return {"insert+sample": both, "insert": lambda buf, x, key: (_insert(buf, x), jnp.float32(0.0)),
            "sample": lambda buf, x, key: (buf, _sample(buf, key, batch))}


def _scanned(kernel: Callable, iters: int) -> Callable:
    """A jitted call running `kernel` `iters` times under `lax.scan`, the buffer donated."""
    def run(buf, x, key):
        def body(carry, k):
            buf, acc = carry
            buf, s = kernel(buf, x, k)
            return (buf, acc + s), None
        (buf, acc), _ = jax.lax.scan(body, (buf, jnp.float32(0.0)), jax.random.split(key, iters))
        return buf, acc

    return jax.jit(run, donate_argnums=0)


def bench_buffers(capacities: dict[str, int], num_envs: int, obs_dim: int, act_dim: int, batch: int, iters: int,
                  repeats: int, seed: int) -> dict[str, dict[str, float]]:
    """Microseconds per operation for each capacity, on full buffers (sampling spans every column).

    Each kernel runs `iters` times under `lax.scan` in one jitted call with the buffer donated
    (`_scanned`); `per_call` is insert+sample as one jitted call per iteration (adds Python dispatch).
    After a warm-up (compile) call, the capacities are timed in turn within each repeat, so a burst of
    load from other processes hits all of them alike; the best of `repeats` is reported.
    """
    key = jax.random.PRNGKey(seed)
    x = _buffer_inputs(num_envs, obs_dim, act_dim, key)
    kernels = _kernels(batch)
    runners = {name: _scanned(k, iters) for name, k in kernels.items()}
    single = jax.jit(kernels["insert+sample"], donate_argnums=0)
    bufs: dict[str, buffer.Buffer] = {}
    for cap_name, capacity in capacities.items():
        columns = buffer.columns_for(capacity, num_envs)
        buf = jax.jit(lambda p, c=columns: buffer.init(num_envs, c, obs_dim, act_dim, p))(x["pos"])
        # Steady state: the buffer has wrapped, so sampling draws from the whole capacity.
        buf = buf.replace(col=jnp.int32(columns))
        for run in runners.values():  # Compile (and touch every page) before timing.
            buf, _ = jax.block_until_ready(run(buf, x, key))
        bufs[cap_name], _ = jax.block_until_ready(single(buf, x, key))

    best = {c: {k: float("inf") for k in (*kernels, "per_call")} for c in capacities}
    donated = {c: True for c in capacities}
    for r in range(repeats):
        k_r = jax.random.fold_in(key, 1 + r)
        for c in capacities:
            for name, run in runners.items():
                old = bufs[c].data
                (bufs[c], _), dt = _timed(lambda: run(bufs[c], x, k_r))
                donated[c] &= old.is_deleted()  # Donation applied: no copy of the buffer per call.
                best[c][name] = min(best[c][name], dt / iters * 1e6)
            buf = bufs[c]
            t0 = time.perf_counter()
            for i in range(iters):
                buf, s = single(buf, x, jax.random.fold_in(k_r, i))
            jax.block_until_ready((buf, s))
            bufs[c] = buf
            best[c]["per_call"] = min(best[c]["per_call"], (time.perf_counter() - t0) / iters * 1e6)
    for c, capacity in capacities.items():
        b = bufs[c]
        nbytes = sum(a.nbytes for a in jax.tree.leaves(b))
        print(f"  capacity {capacity:>9,} ({num_envs} copies x {b.columns} columns, {nbytes / 2**20:6,.0f} MiB): "
              + ", ".join(f"{k} {v:7,.1f}" for k, v in best[c].items()) + f" us; donated={donated[c]}")
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096], help="env copies to train with")
    ap.add_argument("--algo", default="otd3", choices=("otd3", "td3", "dqn"), help="preset")
    ap.add_argument("--chunk-steps", type=int, default=20, help="vectorised env steps per timed chunk")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of each measurement; the best is reported")
    ap.add_argument("--buffer-envs", type=int, default=1024, help="copies in the buffer benchmark")
    ap.add_argument("--obs-dim", type=int, default=56, help="observation size in the buffer benchmark")
    ap.add_argument("--act-dim", type=int, default=3, help="stored action size in the buffer benchmark")
    ap.add_argument("--batch", type=int, default=1024, help="rows sampled per insert in the buffer benchmark")
    ap.add_argument("--buffer-iters", type=int, default=200, help="insert+sample iterations per timed call")
    ap.add_argument("--buffer-repeats", type=int, default=7,
                    help="timed calls per buffer measurement (cheap; more repeats tame a noisy machine)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="more training overrides, e.g. learner.updates_per_step=0 (env-only baseline)")
    ap.add_argument("--skip-train", action="store_true", help="only the buffer benchmark")
    ap.add_argument("--skip-buffer", action="store_true", help="only the training benchmark")
    ap.add_argument("--processes", type=int, nargs="+", default=[],
                    help="process counts to compare over max(P) devices, e.g. 1 2 (replaces 1. and 2.)")
    ap.add_argument("--phases", action="store_true", help="where a preset's time goes (section 4; replaces 1. and 2.)")
    ap.add_argument("--preset", default="otd3-plus", help="--phases: the named preset to measure")
    ap.add_argument("--phase-seeds", type=int, nargs="+", default=[1, 3], help="--phases: seed counts")
    ap.add_argument("--phase-repeats", type=int, default=1, help="--phases: compile measurements per tree (best kept)")
    ap.add_argument("--against", default="", metavar="DIR",
                    help="--phases: a checkout of another commit whose compile times to measure interleaved")
    ap.add_argument("--phase-worker", action="store_true", help=argparse.SUPPRESS)  # One tree's compile times.
    ap.add_argument("--layout-worker", action="store_true", help=argparse.SUPPRESS)  # One process of --processes.
    args, rest = ap.parse_known_args()
    if args.phase_worker:
        import json

        print("PHASE " + json.dumps(phase_compile(args.preset, args.phase_seeds, args.chunk_steps, args.set)), flush=True)
        return
    if args.layout_worker:  # Distributed keys come after --set's overrides.
        import json

        out = bench_layout(args.algo, args.num_envs[0], args.chunk_steps, args.repeats, args.seed,
                           [a for a in args.set if not a.startswith("distributed.")],
                           [a for a in args.set + rest if a.startswith("distributed.")])
        if out is not None:
            print("LAYOUT " + json.dumps(out), flush=True)
        return
    if rest:
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    for name in ("chunk_steps", "repeats", "buffer_repeats", "buffer_envs", "obs_dim", "act_dim", "batch",
                 "buffer_iters"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 1")
    if any(n < 1 for n in args.num_envs):
        ap.error(f"--num-envs {args.num_envs}: every value must be >= 1")

    t_start = time.perf_counter()
    if args.phases:
        if any(n < 1 for n in args.phase_seeds):
            ap.error(f"--phase-seeds {args.phase_seeds}: every value must be >= 1")
        from otd3_jax.learner.config import NAMED_PRESETS

        if args.preset not in NAMED_PRESETS:
            ap.error(f"--preset {args.preset!r}: must be one of {tuple(NAMED_PRESETS)}")
        print(f"PHASES preset={args.preset} seeds={args.phase_seeds} chunk_steps={args.chunk_steps} "
              f"repeats={args.repeats} cores={os.cpu_count()} jax={jax.__version__}")
        results = bench_phases(args)
        print(f"total_s={time.perf_counter() - t_start:.1f}")
        print("\n".join(results))
        return
    if args.processes:
        if any(p < 1 for p in args.processes) or any(max(args.processes) % p for p in args.processes):
            ap.error(f"--processes {args.processes}: each must be >= 1 and divide the largest")
        total = max(args.processes)
        print(f"PROCESSES {args.processes} over {total} CPU devices, cores={os.cpu_count()} jax={jax.__version__} "
              f"algo={args.algo} chunk_steps={args.chunk_steps} repeats={args.repeats}")
        results = []
        for n in args.num_envs:
            for p in args.processes:
                r = run_layout(p, total // p, args, n)
                print(f"  N={n}: {p} process(es) x {total // p} device(s): {r['env_steps_per_s']:,.0f} env steps/s, "
                      f"{r['updates_per_s']:,.1f} updates/s (first chunk, with compile: {r['first_chunk_s']:.1f} s)")
                results += [f"env_steps_per_s_{n}_p{p}={r['env_steps_per_s']:.1f}",
                            f"updates_per_s_{n}_p{p}={r['updates_per_s']:.2f}"]
        print(f"total_s={time.perf_counter() - t_start:.1f}")
        print("\n".join(results))
        return
    print(f"devices={jax.devices()} cores={os.cpu_count()} jax={jax.__version__}")
    results: list[str] = []
    if not args.skip_train:
        print(f"TRAINING algo={args.algo} chunk_steps={args.chunk_steps} repeats={args.repeats}")
        compile_s = []
        for n in args.num_envs:
            r = bench_training(args.algo, n, args.chunk_steps, args.repeats, args.seed, args.set)
            results += [f"env_steps_per_s_{n}={r['env_steps_per_s']:.1f}",
                        f"updates_per_s_{n}={r['updates_per_s']:.2f}"]
            compile_s.append(r["chunk_compile_s"])
            if r["obs_dim"] != args.obs_dim and not args.skip_buffer:
                print(f"  note: the env's obs_dim is {r['obs_dim']}; the buffer benchmark uses {args.obs_dim}")
        results.append(f"chunk_compile_s={max(compile_s):.2f}")
    if not args.skip_buffer:
        print(f"BUFFER copies={args.buffer_envs} obs_dim={args.obs_dim} act_dim={args.act_dim} batch={args.batch} "
              f"iters={args.buffer_iters} repeats={args.buffer_repeats}")
        r = bench_buffers(CAPACITIES, args.buffer_envs, args.obs_dim, args.act_dim, args.batch, args.buffer_iters,
                          args.buffer_repeats, args.seed)
        for a, b in (("1m", "10k"), ("1m", "100k")):
            print(f"  ratio {a}/{b}: " + ", ".join(f"{k} {r[a][k] / r[b][k]:.2f}" for k in r[a]))
        main_us = {name: r[name]["insert+sample"] for name in ("10k", "1m")}
        results += [f"buffer_us_10k={main_us['10k']:.1f}", f"buffer_us_1m={main_us['1m']:.1f}",
                    f"buffer_ratio={main_us['1m'] / main_us['10k']:.2f}"]
    print(f"total_s={time.perf_counter() - t_start:.1f}")
    print("\n".join(results))


if __name__ == "__main__":
    main()
