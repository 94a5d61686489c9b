"""Pictures of every scenario preset: one PNG each, plus a short GIF of a scripted goal-seeker.

    python -m experiments.render_scenarios --out docs/scenarios
    python -m experiments.render_scenarios --out docs/scenarios --procgen 12

`--procgen N`: instead, a contact sheet of N procedural layouts as training draws them
(`<out>/procgen.png`; training draws, so that no one looks at the procgen-test layouts).

For each preset in `otd3_jax.env.scenarios.PRESETS`: reset one env copy with a fixed seed, take
`--steps` noisy goal-seeking actions (so pedestrians move and there is a short trail) and save
`<out>/<preset>.png`. Then roll out `--gif-frames` actions of the noise-free goal-seeker in
`--gif-scenario` and save `<out>/<gif-scenario>.gif`. All presets share one env (their padded
capacities agree), so `reset_with` and `step` compile once.
"""

from __future__ import annotations

import argparse
import os
import time


def goal_seeking_action(es, noise):
    """`omni` action (3,): the body-frame unit vector towards the goal, plus `noise` (3,), clipped; omega 0.

    The world-frame direction (goal - pos) rotated by -heading is the body-frame direction.
    """
    import jax.numpy as jnp

    d = es.goal - es.pose[:2]
    c, s = jnp.cos(es.pose[2]), jnp.sin(es.pose[2])
    body = jnp.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    body = body / jnp.maximum(jnp.linalg.norm(body), 1e-6)
    return jnp.clip(jnp.concatenate([body, jnp.zeros(1)]) + noise, -1.0, 1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/scenarios", help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=12, help="actions before each PNG")
    ap.add_argument("--noise", type=float, default=0.6, help="uniform action noise of the PNG rollouts")
    ap.add_argument("--gif-scenario", default="train-crowded")
    ap.add_argument("--gif-frames", type=int, default=60)
    ap.add_argument("--fps", type=int, default=8)
    ap.add_argument("--procgen", type=int, default=0, help="only a contact sheet of this many procgen layouts")
    args = ap.parse_args()
    if args.procgen:
        from otd3_jax.env import procgen
        from otd3_jax.figures import layout_sheet

        if args.procgen < 1:
            ap.error(f"--procgen {args.procgen}: must be >= 1")
        # Training draws: odd seeds (procgen.training_seed), never a listed layout's.
        specs = [procgen.layout_spec(f"procgen draw {i}", 2 * (args.seed * 1000 + i) + 1) for i in range(args.procgen)]
        print(f"wrote {layout_sheet(specs, os.path.join(args.out, 'procgen.png'))}")
        return
    if args.steps < 0 or args.gif_frames < 1:
        ap.error("--steps must be >= 0 and --gif-frames >= 1")

    import jax
    import numpy as np

    import otd3_jax.env
    from otd3_jax.env import viewer
    from otd3_jax.env.scenarios import PRESETS, to_data

    if args.gif_scenario not in PRESETS:
        ap.error(f"--gif-scenario {args.gif_scenario!r}: expected one of {sorted(PRESETS)}")
    os.makedirs(args.out, exist_ok=True)
    base = otd3_jax.env.make(args.gif_scenario)
    if base.params.action_mode != "omni":
        raise SystemExit("the scripted policy needs action_mode='omni'")
    reset = jax.jit(base.reset_with)
    step = jax.jit(base.step)
    act = jax.jit(goal_seeking_action)
    rng = np.random.default_rng(args.seed)

    def env_for(name):
        env = otd3_jax.env.make(name)  # Validates the preset; all presets share the base env's params.
        return env if env.params != base.params else base

    t_sim = t_png = 0.0
    for i, name in enumerate(PRESETS):
        env = env_for(name)
        t0 = time.perf_counter()
        if env is base:
            state = reset(jax.random.PRNGKey(args.seed + i), to_data(PRESETS[name], base.params))
            stepf = step
        else:  # Different static params (e.g. pedestrian model): its own compiled step.
            state, stepf = jax.jit(env.reset)(jax.random.PRNGKey(args.seed + i)), jax.jit(env.step)
        trail = [np.asarray(state.pipeline_state.pose[:2])]
        events = []
        for _ in range(args.steps):
            state = stepf(state, act(state.pipeline_state, rng.uniform(-args.noise, args.noise, 3)))
            trail.append(np.asarray(state.pipeline_state.pose[:2]))
            m = {k: float(v) for k, v in state.metrics.items()}
            if m["static_collisions"] or m["ped_collisions"]:
                events.append("collision")
                trail = trail[-1:]  # Respawned: the old trail does not lead here.
            elif m["goals"]:
                events.append("goal")
        jax.block_until_ready(state)
        t1 = time.perf_counter()
        path = os.path.join(args.out, f"{name}.png")
        viewer.save_png(state, env.params, path, trail=np.stack(trail),
                        title=f"{name}  (seed {args.seed + i}, {args.steps} actions"
                        + (f"; {', '.join(events)}" if events else "") + ")")
        t2 = time.perf_counter()
        t_sim, t_png = t_sim + t1 - t0, t_png + t2 - t1
        print(f"{path}: render {t2 - t1:.2f} s" + (f"  events: {', '.join(events)}" if events else ""))

    # GIF: noise-free goal-seeker, consecutive goals.
    t0 = time.perf_counter()
    state = reset(jax.random.PRNGKey(args.seed + 100), to_data(PRESETS[args.gif_scenario], base.params))
    states = [state]
    goals = crashes = 0
    for _ in range(args.gif_frames - 1):
        state = step(state, act(state.pipeline_state, np.zeros(3, np.float32)))
        states.append(state)
        goals += int(state.metrics["goals"])
        crashes += int(state.metrics["static_collisions"] + state.metrics["ped_collisions"])
    jax.block_until_ready(state)
    t1 = time.perf_counter()
    path = os.path.join(args.out, f"{args.gif_scenario}.gif")
    viewer.save_gif(states, base.params, path, fps=args.fps)
    t2 = time.perf_counter()
    print(f"{path}: {len(states)} frames, {goals} goals, {crashes} collisions, render {t2 - t1:.2f} s")
    print(f"simulation (incl. compile) {t_sim + t1 - t0:.1f} s, PNG rendering {t_png:.1f} s, GIF {t2 - t1:.1f} s")


if __name__ == "__main__":
    main()
