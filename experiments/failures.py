"""Where a policy fails: pedestrian collisions by who closed in, and eval-1 outcomes by room.

    python -m experiments.failures run_dir=pretrained/otd3 scenario=eval-3
    python -m experiments.failures run_dir=pretrained/otd3 scenario=eval-1 copies=64 steps=1500

Rolls the deterministic policy (seed 0 of a multi-seed run) in `copies` copies for `steps` actions.
For every pedestrian collision it compares the robot's executed velocity towards the nearest
pedestrian with that pedestrian's velocity towards the robot (closing speeds > 0.05 m/s count), and
prints how many were robot-driven, pedestrian-driven or both. For eval-1 it also counts goals,
collisions and time-outs by (start room, goal room), rooms split at its walls x = 2.7 and x = 5.3.
Every time-out is also checked for a stall: a robot that moved less than `stall_extent` m (the
diagonal of the box around its positions) over its last `stall_window` actions stood still; the
lidar clearance (nearest range minus the robot radius) at the time-out is printed for stalls.
`policy_seed` picks the trained seed of a multi-seed run. `env.<option>=<value>` arguments change the
env options the policy trained with, as for `python -m experiments.evaluate` (the same checks), e.g. the
network alone under realistic sensors:

    python -m experiments.failures run_dir=pretrained/otd3-field-escape scenario=eval-3 env.safety_filter=false
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from experiments import command_args, split_env_args

ROOM_WALLS = (2.7, 5.3)  # eval-1's interior walls (otd3_jax.env.scenarios.PRESETS["eval-1"]).


@dataclass
class FailConfig:
    run_dir: str = "pretrained/otd3"
    scenario: str = "eval-3"
    copies: int = 64
    steps: int = 1000
    seed: int = 0
    policy_seed: int = 0
    stall_window: int = 120
    stall_extent: float = 0.3


def extent(track: np.ndarray) -> float:
    """Diagonal (m) of the axis-aligned box around positions `track` (T, 2)."""
    return float(np.linalg.norm(track.max(0) - track.min(0)))


def main(argv: list[str] | None = None) -> int:
    argv = command_args(argv, __doc__)
    if argv is None:
        return 0
    from otd3_jax.learner.config import merge_overrides

    env_args, own = split_env_args(argv)
    try:
        cfg = merge_overrides(FailConfig, own, what="argument")
        from otd3_jax.splits import refuse_test

        refuse_test(scenarios=[("scenario", cfg.scenario)], seeds=[("seed", cfg.seed)])  # D11, before anything loads.
        if cfg.copies < 1 or cfg.steps < 1 or cfg.stall_window < 1:
            raise ValueError(f"copies={cfg.copies}, steps={cfg.steps} and stall_window={cfg.stall_window} "
                             "must all be >= 1")
        from experiments.evaluate import evaluation_config
        from otd3_jax.learner.run import load_policy, policy_config

        tcfg = evaluation_config(policy_config(cfg.run_dir), env_args)  # Before the policy loads.
        if not 0 <= cfg.policy_seed < tcfg.num_seeds:
            raise ValueError(f"policy_seed={cfg.policy_seed} is invalid: must be in [0, {tcfg.num_seeds - 1}]")
        params, _, policy = load_policy(cfg.run_dir)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import jax
    import jax.numpy as jnp

    import otd3_jax.env
    from otd3_jax.learner.config import env_kwargs

    if tcfg.num_seeds > 1:
        params = jax.tree.map(lambda x: x[cfg.policy_seed], params)
    env = otd3_jax.env.make(cfg.scenario, **env_kwargs(tcfg))
    vmax = env.params.v_max

    @jax.jit
    def step(st):
        nst = env.step_batch(st, policy(params, st.obs))
        es = st.pipeline_state
        return nst, dict(pos=es.pose[:, :2], peds=es.peds.pos, pv=es.peds.vel, mask=es.peds.mask,
                         rv=nst.info["last_obs"][:, env.layout.velocity] * vmax, start=st.info["start"],
                         goal=es.goal, ped=nst.metrics["ped_collisions"], static=nst.metrics["static_collisions"],
                         timeout=nst.metrics["timeouts"], goals=nst.metrics["goals"],
                         clearance=jnp.min(es.lidar, axis=-1) - env.params.robot_radius)

    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.copies))
    who = dict(robot=0, pedestrian=0, both=0)
    rooms: dict[tuple[int, int], dict[str, int]] = {}
    track: list[np.ndarray] = []  # The last stall_window positions, (copies, 2) each.
    timeouts, stalls = 0, []
    for _ in range(cfg.steps):
        st, m = step(st)
        m = jax.device_get(m)
        track = (track + [m["pos"]])[-cfg.stall_window:]
        ended = np.nonzero(m["timeout"] > 0)[0]
        window = np.stack(track) if len(ended) else None
        for i in ended:
            timeouts += 1
            if extent(window[:, i]) < cfg.stall_extent:
                stalls.append(float(m["clearance"][i]))
        for i in np.nonzero(m["ped"] > 0)[0]:
            d = m["peds"][i] - m["pos"][i]
            dist = np.where(m["mask"][i], np.linalg.norm(d, axis=-1), np.inf)
            j = int(np.argmin(dist))
            u = d[j] / dist[j]
            robot, ped = float(m["rv"][i] @ u), float(-(m["pv"][i][j] @ u))
            who["both" if robot > 0.05 and ped > 0.05 else "robot" if robot > ped else "pedestrian"] += 1
        for key in ("goals", "ped", "static", "timeout"):
            for i in np.nonzero(m[key] > 0)[0]:
                r = (int(np.digitize(m["start"][i][0], ROOM_WALLS)), int(np.digitize(m["goal"][i][0], ROOM_WALLS)))
                rooms.setdefault(r, dict(goals=0, ped=0, static=0, timeout=0))[key] += 1
    n = sum(who.values())
    print(f"{cfg.scenario}: {cfg.copies} copies x {cfg.steps} actions; pedestrian collisions {n}: "
          + ", ".join(f"{k}-driven {v} ({100 * v / max(n, 1):.0f}%)" for k, v in who.items()))
    print(f"time-outs {timeouts}: stalled (moved < {cfg.stall_extent} m in the last {cfg.stall_window} actions) "
          f"{len(stalls)} ({100 * len(stalls) / max(timeouts, 1):.0f}%)"
          + (f", their lidar clearance m: median {np.median(stalls):.2f}, 10-90 % "
             f"{np.percentile(stalls, 10):.2f}-{np.percentile(stalls, 90):.2f}" if stalls else ""))
    if cfg.scenario == "eval-1":
        print("start room -> goal room: goals / collisions / time-outs, success %")
        for r in sorted(rooms):
            c = rooms[r]
            ended = sum(c.values())
            print(f"  {r[0]} -> {r[1]}: {c['goals']} / {c['ped'] + c['static']} / {c['timeout']}, "
                  f"{100 * c['goals'] / max(ended, 1):.0f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
