"""How often the scan-only filter agrees with the oracle: its false alarms and its misses (docs/method.md D6).

    python -m experiments.filter_agreement run_dir=pretrained/otd3-field scenario=eval-3 sensors=realistic

The policy (each training seed in turn) drives `copies` copies for `steps` steps under the scan
filter (`env.safety_source=scan`, the given sensors at their nominal levels); at every step the twist
it asked for is also checked by the oracle (`NavEnv.is_safe`: the true pedestrian state, the same
margin and horizon). Printed, over all seeds, copies and steps: the override rate; the share of the
scan filter's overrides the oracle would not have made (false alarms); the share of steps whose asked
twist the oracle calls unsafe (what a perfect filter would have to replace); and the share of those
the scan filter let through (misses); the goals reached; and each pedestrian collision under one
cause (`collision_causes`: the asked twist let through, a replacement the filter judged safe and the
oracle not, no candidate judged safe while the oracle had one, none oracle-safe either, or none
unsafe); and the steps where the scan filter judged none of its candidates safe (empty evasion
sets), how often the oracle had one there (false traps), and, for those, two re-decisions of the same
steps (`false_trap_counterfactuals`): the scan filter fed noise-free scans of the same states (what
the sensor noise costs), and with segment motion alone (`env.scan_motion=segments`, no range rate),
beside how often the fallback's pick was oracle-safe anyway. Keys: run_dir, scenario (eval-1 |
eval-2 | eval-3; the test split's evaluation seeds are refused), seed (evaluation seed, 0), sensors
(ideal | realistic), copies (16), steps (600); `env.<option>=<value>` pairs change the policy's env
options for both filters (e.g. env.scan_centroid_deadband=true), checked before compiling. A
diagnostic of the dev split: episodes auto-reset, nothing is pooled by attempt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from experiments import check_run_dir, main_of, split_env_args


@dataclass
class AgreementConfig:
    run_dir: str = ""
    scenario: str = "eval-3"
    seed: int = 0
    sensors: str = "realistic"
    copies: int = 16
    steps: int = 600
    env_overrides: tuple[str, ...] = ()  # `env.<option>=<value>` pairs, from the arguments that start with env.


def parse(argv: list[str]) -> AgreementConfig:
    """AgreementConfig from `key=value` arguments; ValueError names a bad key or value (before compiling)."""
    import dataclasses

    from otd3_jax.env.types import SENSOR_MODELS
    from otd3_jax.learner.config import merge_overrides, validate
    from otd3_jax.learner.run import policy_config
    from otd3_jax.splits import refuse_test

    env_args, own = split_env_args(argv)
    cfg = merge_overrides(AgreementConfig, own, what="argument")
    check_run_dir(cfg.run_dir)
    if env_args:
        validate(merge_overrides(policy_config(cfg.run_dir), list(env_args), what="env option"))
        cfg = dataclasses.replace(cfg, env_overrides=env_args)
    if cfg.scenario not in ("eval-1", "eval-2", "eval-3"):
        raise ValueError(f"scenario={cfg.scenario!r} is invalid: must be one of ('eval-1', 'eval-2', 'eval-3')")
    if cfg.sensors not in SENSOR_MODELS:
        raise ValueError(f"sensors={cfg.sensors!r} is invalid: must be one of {SENSOR_MODELS}")
    for k in ("copies", "steps"):
        if getattr(cfg, k) < 1:
            raise ValueError(f"{k}={getattr(cfg, k)} is invalid: must be >= 1")
    refuse_test(seeds=[("seed", cfg.seed)])
    return cfg


# Pedestrian collisions by the first executed twist the oracle calls unsafe in the WINDOW steps up to
# and including the colliding one (the horizon of the default evade filter): `collision_causes`.
WINDOW = 4
CAUSES = ("missed", "wrong_pick", "false_trap", "trapped", "oracle_safe")


def collision_causes(ped: np.ndarray, exec_safe: np.ndarray, overridden: np.ndarray, judged_safe: np.ndarray,
                     any_safe: np.ndarray) -> dict[str, int]:
    """Each pedestrian collision (ped (T, C) bool: at the step's end) counted under one cause, read at
    the first step of its window (WINDOW steps up to it, same copy) whose executed twist the oracle calls
    unsafe (exec_safe (T, C)): `missed` the asked twist was executed (not overridden); `wrong_pick` the
    filter replaced it by one it judged safe (judged_safe) and the oracle did not; `false_trap` it judged no
    candidate safe while the oracle had one (any_safe); `trapped` no candidate was oracle-safe either;
    `oracle_safe` every executed twist of the window was oracle-safe."""
    out = dict.fromkeys(CAUSES, 0)
    for t, c in zip(*np.nonzero(ped)):
        lo = max(0, t - WINDOW + 1)
        bad = np.nonzero(~exec_safe[lo:t + 1, c])[0]
        if not len(bad):
            out["oracle_safe"] += 1
            continue
        i = lo + bad[0]
        out["missed" if not overridden[i, c] else "wrong_pick" if judged_safe[i, c]
            else "false_trap" if any_safe[i, c] else "trapped"] += 1
    return out


def false_trap_counterfactuals(empty: np.ndarray, any_safe: np.ndarray, exec_safe: np.ndarray,
                               ideal_any: np.ndarray, segments_any: np.ndarray) -> dict[str, int]:
    """Counts of the steps (each array (T, C) bool) where the scan filter judged no candidate safe
    (empty): `empty_sets`; of them, where some candidate was oracle-safe (any_safe): `false_traps`;
    and of those, where the same step's candidates re-judged from noise-free scans (ideal_any) or with
    segment motion alone (segments_any) hold a safe one, and where the executed pick was oracle-safe
    (exec_safe): `false_traps_ideal_scans`, `false_traps_segments_only`, `false_traps_pick_safe`."""
    trap = empty & any_safe
    return dict(empty_sets=int(empty.sum()), false_traps=int(trap.sum()),
                false_traps_ideal_scans=int((trap & ideal_any).sum()),
                false_traps_segments_only=int((trap & segments_any).sum()),
                false_traps_pick_safe=int((trap & exec_safe).sum()))


def agreement(cfg: AgreementConfig) -> dict[str, int]:
    """Counts over seeds x copies x steps: steps, overrides, overrides the oracle would not make,
    oracle-unsafe asked twists, those the scan filter let through, goals, the pedestrian collisions by
    cause (`collision_causes`, keys collision_<cause>) and the empty evasion sets
    (`false_trap_counterfactuals`)."""
    import jax
    import jax.numpy as jnp

    import otd3_jax.env as E
    from experiments.evaluate import evaluation_overrides
    from otd3_jax.env import lidar, safety
    from otd3_jax.learner.config import env_kwargs, merge_overrides, validate
    from otd3_jax.learner.run import load_policy

    params, tcfg, policy = load_policy(cfg.run_dir)
    tcfg = validate(merge_overrides(tcfg, list(evaluation_overrides(tcfg, (
        "env.safety_filter=true", "env.safety_source=scan", f"env.sensors={cfg.sensors}", *cfg.env_overrides))),
                                    what="env option"))
    kw = env_kwargs(tcfg)
    env, oracle = E.make(cfg.scenario, **kw), E.make(cfg.scenario, **dict(kw, safety_source="oracle"))
    pe = env.params
    pe_segments = E.make(cfg.scenario, **dict(kw, scan_motion="segments")).params
    seeds = jax.tree.leaves(params)[0].shape[0] if tcfg.num_seeds > 1 else 1

    def scan_safe(e, bodies, ranges, prev, prm):  # (C,) does the scan filter call each of bodies (C, 3) safe?
        free, steps, _ = safety.scan_clearance(ranges, prev, e.pose, e.pose_prev, bodies, prm)
        return safety.safe_twists(free, steps, prm)

    def judged_safe(e, b):  # Does the scan filter call twist b (3,) safe? (free and clear for the horizon)
        return scan_safe(e, b[None], e.lidar, e.scan_prev, pe)[0]

    def candidates(b, w):  # (C, 3) the filter's candidate body twists for twist b (3,), wheels w (3,).
        return jnp.stack([c for c, _ in safety.candidate_twists(b, w, pe)])

    def any_oracle_safe(e, b, w):  # Is any candidate oracle-safe? (all in one query, as the filter asks)
        free, steps, _ = oracle._predicted_clearance(e, candidates(b, w))
        return jnp.any(safety.safe_twists(free, steps, pe))

    def any_scan_safe(e, b, w, ranges, prev, prm):  # Does the scan filter judge any candidate safe?
        return jnp.any(scan_safe(e, candidates(b, w), ranges, prev, prm))

    def true_scan(e):  # The noise-free scan of e's state (the counterfactual: this diagnostic reads the truth).
        return lidar.scan(e.scene, e.pose[:2], e.pose[2], pe.num_beams, pe.max_range, e.peds, pe.ped_radius)

    @jax.jit
    def rollout(p, key):
        def body(carry, _):
            st, true_prev = carry
            action = policy(p, st.obs)
            es = st.pipeline_state
            twist, wheels = jax.vmap(env.executed_twist)(es, action)  # The twist this step executes (latency).
            safe = jax.vmap(oracle.is_safe)(es, twist)
            executed = jax.vmap(env.safety_filter)(es, twist, wheels)[0]
            exec_safe = jax.vmap(oracle.is_safe)(es, executed)
            any_safe = jax.vmap(any_oracle_safe)(es, twist, wheels)
            # Whether the source judged the executed twist safe (env.safety_source=oracle: the oracle itself).
            judged = jax.vmap(judged_safe)(es, executed) if pe.safety_source == "scan" else exec_safe
            true_now = jax.vmap(true_scan)(es)
            scan_any = lambda r, q, prm: jax.vmap(  # noqa: E731
                lambda *a: any_scan_safe(*a, prm))(es, twist, wheels, r, q)
            sets = (~scan_any(es.lidar, es.scan_prev, pe), scan_any(true_now, true_prev, pe),
                    scan_any(es.lidar, es.scan_prev, pe_segments))
            nxt = env.step_batch(st, action)
            # A respawn's scan history restarts standing (NavEnv._sense): so does the true one.
            respawned = (nxt.metrics["ped_collisions"] + nxt.metrics["static_collisions"]) > 0.5
            true_next = jnp.where(respawned[:, None], jax.vmap(true_scan)(nxt.pipeline_state), true_now)
            return (nxt, true_next), (nxt.metrics["overrides"] > 0.5, safe, exec_safe, any_safe, judged,
                                      nxt.metrics["ped_collisions"] > 0.5, nxt.metrics["goals"] > 0.5, *sets)

        st = jax.vmap(env.reset)(jax.random.split(key, cfg.copies))
        true0 = jax.vmap(true_scan)(st.pipeline_state)
        return jax.lax.scan(body, (st, true0), None, length=cfg.steps)[1]

    out: dict[str, int] = {}
    for s in range(seeds):
        p = jax.tree.map(lambda x: x[s], params) if tcfg.num_seeds > 1 else params
        runs = rollout(p, jax.random.PRNGKey(cfg.seed))
        ov, safe, exec_safe, any_safe, judged, ped, goals, empty, ideal_any, segments_any = (
            np.asarray(x) for x in runs)
        causes = collision_causes(ped, exec_safe, ov, judged, any_safe)
        for k, v in dict(steps=ov.size, overrides=ov.sum(), false_alarms=(ov & safe).sum(),
                         oracle_unsafe=(~safe).sum(), misses=(~ov & ~safe).sum(), goals=goals.sum(),
                         **{f"collision_{k}": n for k, n in causes.items()},
                         **false_trap_counterfactuals(empty, any_safe, exec_safe, ideal_any, segments_any)).items():
            out[k] = out.get(k, 0) + int(v)
    return out


def main(argv: list[str] | None = None) -> int:
    def body(args: list[str]) -> int:
        cfg = parse(args)
        c = agreement(cfg)
        share = lambda a, b: a / max(b, 1)  # noqa: E731
        extra = "".join(f", {o}" for o in cfg.env_overrides)
        print(f"{cfg.run_dir} on {cfg.scenario} (seed {cfg.seed}), scan filter, {cfg.sensors} sensors{extra}: {c}")
        print(f"override rate {share(c['overrides'], c['steps']):.3f}; false alarms (the oracle would keep the "
              f"twist) {share(c['false_alarms'], c['overrides']):.3f} of the overrides; asked twists the oracle "
              f"calls unsafe {share(c['oracle_unsafe'], c['steps']):.3f} of the steps, of them let through "
              f"(misses) {share(c['misses'], c['oracle_unsafe']):.3f}")
        print(f"{c['goals']} goals; pedestrian collisions by the first oracle-unsafe executed twist of the "
              f"{WINDOW} steps up to each: " + ", ".join(f"{k} {c['collision_' + k]}" for k in CAUSES))
        traps = c["false_traps"]
        print(f"no candidate judged safe at {share(c['empty_sets'], c['steps']):.4f} of the steps, of them the oracle "
              f"had a safe one at {share(traps, c['empty_sets']):.3f} (false traps); of the {traps} false traps, "
              f"a candidate is judged safe from noise-free scans of the same states at "
              f"{share(c['false_traps_ideal_scans'], traps):.3f}, with segment motion alone (no range rate) at "
              f"{share(c['false_traps_segments_only'], traps):.3f}; the fallback's pick was oracle-safe at "
              f"{share(c['false_traps_pick_safe'], traps):.3f}")
        return 0

    return main_of(body, argv, __doc__)


if __name__ == "__main__":
    raise SystemExit(main())
