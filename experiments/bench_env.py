"""Environment throughput: N copies stepped with random actions under one jitted `lax.scan`.

Scene (the issue's benchmark): a 10 m x 10 m walled arena, P random-walk pedestrians (r 0.25 m),
S static discs (r 0.4 m, placed once from the seed), lidar range 3.5 m with B beams, auto-reset on a
collision or after 100 actions. Compile time is excluded from the rate and printed separately.

    python -m experiments.bench_env --num-envs 4096 --beams 360 --pedestrians 6 --static 4
    python -m experiments.bench_env --num-envs 256 --safety-horizon 1 4   # the evasive filter's cost, k = 1 vs 4

The last line is `env_steps_per_s=<float>`.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def bench_spec(pedestrians: int, static: int, seed: int = 0):
    """The benchmark scenario as a ScenarioSpec (static discs kept 1 m apart, off the walls)."""
    from otd3_jax.env.scenarios import ScenarioSpec

    rng = np.random.default_rng(seed)
    discs: list[tuple[float, float, float]] = []
    while len(discs) < static:
        x, y = rng.uniform(1.2, 8.8, 2)
        if all(np.hypot(x - d[0], y - d[1]) > 1.8 for d in discs):
            discs.append((float(x), float(y), 0.4))
    return ScenarioSpec("bench", arena=(10.0, 10.0), discs=tuple(discs), num_peds=pedestrians)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, default=4096)
    ap.add_argument("--beams", type=int, default=360)
    ap.add_argument("--pedestrians", type=int, default=6)
    ap.add_argument("--static", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100, help="env steps per copy in the timed run")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs; the best is reported")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--safety-horizon", type=int, nargs="+", default=[0],
                    help="0: no safety filter; k >= 1: the evasive filter looking k actions ahead (several: "
                         "each in turn, in one process, with the ratio to the first)")
    args = ap.parse_args()
    for name in ("num_envs", "beams", "steps", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 1")
    if args.pedestrians < 0 or args.static < 0:
        ap.error("--pedestrians and --static must be >= 0")
    bad = [k for k in args.safety_horizon if not 0 <= k <= 16]
    if bad:
        ap.error(f"--safety-horizon {bad}: each must be in [0, 16] (0 = no filter)")

    import jax

    spec = bench_spec(args.pedestrians, args.static, args.seed)
    rates = [measure(spec, args, k) for k in args.safety_horizon]
    print(f"devices={jax.devices()} cores={os.cpu_count()} num_envs={args.num_envs} beams={args.beams} "
          f"pedestrians={args.pedestrians} static={args.static}")
    for k, rate in zip(args.safety_horizon[1:], rates[1:]):
        print(f"safety_horizon={k}: step time {rates[0] / rate:.2f} x that of safety_horizon={args.safety_horizon[0]}")
    print(f"env_steps_per_s={rates[0]:.1f}")


def measure(spec, args, horizon: int) -> float:
    """Best env steps/s over `args.repeats` timed rollouts, filter per `horizon` (0 = off)."""
    import jax

    import otd3_jax.env

    filt = dict(safety_filter=True, safety_fallback="evade", safety_horizon=horizon) if horizon else {}
    env = otd3_jax.env.make(spec, share_with=(), num_beams=args.beams, obs_bins=0, max_episode_steps=100, **filt)
    n = args.num_envs

    def rollout(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (n, env.action_size), minval=-1.0, maxval=1.0)
            s = env.step_batch(s, a)
            return s, s.metrics["episodes"].sum()
        state, eps = jax.lax.scan(body, state, jax.random.split(key, args.steps))
        return state, eps.sum()

    rollout = jax.jit(rollout, donate_argnums=0)
    reset = jax.jit(jax.vmap(env.reset))
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    state = reset(jax.random.split(key, n))
    state, eps = rollout(state, jax.random.fold_in(key, 1))
    jax.block_until_ready(state)
    label = f"safety_horizon={horizon}: " if horizon else ""
    print(f"{label}compile_and_first_run_s={time.perf_counter() - t0:.2f}")
    best = 0.0
    for r in range(args.repeats):
        t0 = time.perf_counter()
        state, eps = rollout(state, jax.random.fold_in(key, 2 + r))
        jax.block_until_ready(state)
        dt = time.perf_counter() - t0
        best = max(best, n * args.steps / dt)
        print(f"{label}run {r}: {n * args.steps / dt:,.0f} env steps/s ({int(eps)} episode ends)")
    return best


if __name__ == "__main__":
    main()
