"""Evaluate a trained policy with the protocol of docs/method.md §4 and write its tables.

    python -m experiments.evaluate run_dir=pretrained/otd3 scenario=all
    python -m experiments.evaluate run_dir=runs/<run> scenario=eval-2 targets=100 copies=16 seed=0 out_dir=eval/mine
    python -m experiments.evaluate run_dir=runs/<run> scenario=my_scene.yaml

Keys: run_dir (a run directory or a policy folder, e.g. `pretrained/otd3`), scenario (eval-1 | eval-2 |
eval-3 | all | any preset | procgen-dev | a YAML path; procgen-test and the test split's evaluation
seeds are refused: reported numbers come from `python -m experiments.benchmark split=test`), targets (consecutive targets per copy, 100), copies (16),
seed (evaluation seed, 0), out_dir (default eval/<policy folder name>: never inside the policy folder,
so committed pretrained/ folders stay clean), gif (true: also a GIF per scenario),
policy (trained, or hint: instead of the trained policy, drive at the path hint's waypoint under the
run's env options, which need env.path_hint; the planner alone, without learning; or dwa: the
dynamic-window local planner of `otd3_jax.dwa`, heading for the hint's waypoint when the run has it),
and env.<option>=<value> to evaluate under other env options than the policy trained with (e.g.
env.safety_fallback=evade, env.lidar_noise_std=0.02; the observation layout must stay the same, so
num_beams, obs_bins, lidar_history, action_mode, path_hint, path_grid, observe_pending, observe_escape and
escape_after_pending are refused).
Writes <out_dir>/<scenario>/table.md and table.csv and prints each table. The policy runs with the
env options it was trained with (safety filter included) unless env.* says otherwise; each table
states the share of actions the filter replaced (override_rate), and every metric is pooled over the
attempts with a 95 % interval that counts the training seeds and the copies (docs/benchmark.md).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from dataclasses import dataclass

from experiments import check_run_dir, command_args, split_env_args

EVAL_SCENARIOS = ("eval-1", "eval-2", "eval-3")
POLICIES = ("trained", "hint", "dwa")


@dataclass
class EvalConfig:
    run_dir: str = ""
    scenario: str = "all"
    targets: int = 100
    copies: int = 16
    seed: int = 0
    out_dir: str = ""
    gif: bool = False
    policy: str = "trained"  # trained | hint (`otd3_jax.evaluate.hint_follower`) | dwa (`otd3_jax.dwa`).
    env: tuple[str, ...] = ()  # env.<option>=<value> pairs, applied to the policy's training config.


def parse(argv: list[str]) -> EvalConfig:
    """EvalConfig from `key=value` overrides; ValueError names a bad key or value."""
    from otd3_jax.learner.config import merge_overrides

    env, own = split_env_args(argv)
    cfg = dataclasses.replace(merge_overrides(EvalConfig, own, what="argument"), env=env)
    check_run_dir(cfg.run_dir)
    if cfg.targets < 1:
        raise ValueError(f"targets={cfg.targets} is invalid: must be >= 1")
    if cfg.copies < 1:
        raise ValueError(f"copies={cfg.copies} is invalid: must be >= 1")
    from otd3_jax.splits import refuse_test

    # The test split runs through experiments.benchmark only (docs/method.md D11).
    refuse_test(scenarios=[("scenario", cfg.scenario)], seeds=[("seed", cfg.seed)])
    if cfg.policy not in POLICIES:
        raise ValueError(f"policy={cfg.policy!r} is invalid: must be one of {POLICIES}")
    if cfg.gif and cfg.policy != "trained":
        raise ValueError(f"gif=true renders the trained policy; drop it with policy={cfg.policy}")
    if cfg.gif and cfg.env:
        raise ValueError(f"gif=true renders with the trained env options; drop it or the env options {list(cfg.env)}")
    return cfg


def scenarios_of(name: str) -> list[str]:
    """The scenario names `scenario=` selects (validated: unknown names and bad YAML raise)."""
    from otd3_jax.env.scenarios import get_spec

    names = list(EVAL_SCENARIOS) if name == "all" else [name]
    for n in names:
        get_spec(n)
    return names


def evaluate_policy(path: str, scenarios: list[str], targets: int = 100, copies: int = 16, seed: int = 0,
                    log=print, env_overrides: tuple[str, ...] = (), scripted: bool | str = False,
                    seeds: tuple[int, ...] | None = None, list_targets: int = 25, progress: bool = True) -> dict:
    """Run the protocol for the policy at `path` on each scenario (dev split and other scenarios only).

    The test split's scenarios and evaluation seeds are refused (`splits.refuse_test`), before anything
    loads or compiles: reported numbers come from `evaluate_split` (`experiments.benchmark split=test`).
    See `_evaluate` for the arguments and what it returns.
    """
    from otd3_jax.splits import refuse_test

    seeds = (seed,) if seeds is None else tuple(seeds)
    refuse_test(scenarios=[("scenario", n) for n in scenarios], seeds=[("seed", s) for s in seeds])
    return _evaluate(path, scenarios, targets, copies, seeds, log, env_overrides, scripted, list_targets, progress)


def evaluate_split(path: str, split: str, targets: int = 100, copies: int = 16, log=print,
                   env_overrides: tuple[str, ...] = (), scripted: bool | str = False, list_targets: int = 25,
                   progress: bool = True) -> dict:
    """The policy at `path` on a whole split of `otd3_jax.splits.SPLITS` (its scenarios and evaluation
    seeds): the one way into the test split (`experiments.benchmark`). Returns as `_evaluate`."""
    from otd3_jax.splits import SPLITS

    sp = SPLITS[split]
    return _evaluate(path, list(sp.scenarios), targets, copies, sp.seeds, log, env_overrides, scripted, list_targets,
                     progress)


def evaluation_overrides(trained_cfg, env_overrides: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The env options an evaluation changes from the policy's training config: `env_overrides`, after
    env.sensor_randomize=false when it trained with randomised sensor levels (a training-time domain
    randomisation: policies are evaluated at the sensors' nominal levels) and env.filter_off_share=0
    when it trained with the filter off on some copies (evaluated: on all, or off by override). A later
    override still wins."""
    base = (("env.sensor_randomize=false",) if trained_cfg.env.sensor_randomize else ()) + (
        ("env.filter_off_share=0",) if trained_cfg.env.filter_off_share else ())
    return base + tuple(env_overrides)


# Env options that change what the network observes or commands: an evaluation may not change them.
OBSERVATION_KEYS = frozenset({"num_beams", "obs_bins", "lidar_history", "action_mode", "path_hint", "path_grid",
                              "observe_pending", "observe_escape", "escape_after_pending"})


def evaluation_config(trained_cfg, env_overrides: tuple[str, ...] = (), scripted: bool = False):
    """The TrainConfig a trained policy is evaluated under: its own, with `evaluation_overrides` applied.

    Raises ValueError, before anything loads or compiles, for a bad option or value, or (unless a
    scripted policy runs in the network's place) an option of OBSERVATION_KEYS changed."""
    from otd3_jax.learner.config import env_kwargs, merge_overrides, validate

    env_overrides = evaluation_overrides(trained_cfg, env_overrides)
    if not env_overrides:
        return trained_cfg
    cfg = validate(merge_overrides(trained_cfg, list(env_overrides), what="env option"))
    before = env_kwargs(trained_cfg)
    refused = {k for k, v in env_kwargs(cfg).items() if before[k] != v} & OBSERVATION_KEYS
    if not scripted and refused:
        raise ValueError(f"{sorted(refused)}: these change the observation or action the policy was trained on")
    return cfg


def _evaluate(path: str, scenarios: list[str], targets: int, copies: int, seeds: tuple[int, ...], log,
              env_overrides: tuple[str, ...], scripted: bool | str, list_targets: int, progress: bool) -> dict:
    """Run the protocol for the policy at `path` on each scenario.

    `env_overrides`: `env.<option>=<value>` pairs changing the env options the policy trained with.
    `scripted`: run a scripted policy under those env options instead of the trained policy (one unit):
    True or "hint" for `hint_follower`, "dwa" for the DWA baseline (`otd3_jax.dwa`).
    `seeds`: evaluation seeds; their copies are pooled. A layout list
    (`procgen-dev`, `procgen-test`) runs one copy per layout for `list_targets` targets each.
    The fixed scenarios share one env; each layout list gets its own (its capacities are larger,
    and padding changes the draws: an env shared with a list would give eval-1/2/3 other samples).

    Returns {scenario: Attempts} with fields (copies, targets), or (seeds, copies, targets) for a
    multi-seed run, plus "_config" (the run's TrainConfig), "_env" (the env of the fixed scenarios,
    else of the last list) and "_clusters" ({scenario: (copies,) layout ids} for the layout lists,
    whose pooled copies repeat each layout once per evaluation seed; None for the fixed scenarios,
    whose copies are independent episodes).
    """
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    import otd3_jax.env
    from otd3_jax.env.scenarios import LAYOUT_LISTS
    from otd3_jax.evaluate import Attempts, check_scripted, make_protocol, scripted_policy
    from otd3_jax.learner.config import env_kwargs
    from otd3_jax.learner.run import enable_compilation_cache, load_policy, policy_config

    enable_compilation_cache()
    scripted = "hint" if scripted is True else (scripted or "")
    cfg = evaluation_config(policy_config(path), env_overrides, scripted=bool(scripted))
    if scripted:  # Before make: building the env already runs (and compiles) array code.
        check_scripted(scripted, cfg.env.path_hint, cfg.env.action_mode)
    fixed = [n for n in scenarios if n not in LAYOUT_LISTS]
    groups = ([fixed] if fixed else []) + [[n] for n in scenarios if n in LAYOUT_LISTS]
    # Bad options fail here.
    envs = [otd3_jax.env.make(group[0], share_with=tuple(group), **env_kwargs(cfg)) for group in groups]
    params, _, trained = (None, None, None) if scripted else load_policy(path)
    out: dict = {"_config": cfg, "_env": envs[0], "_clusters": {}}
    bar = tqdm(total=len(scenarios), desc="evaluating", unit="scenario", disable=not progress, dynamic_ncols=True)
    say = bar.write if log is print else log  # Lines above the bar, not through it.
    for group, env in zip(groups, envs):
        policy = scripted_policy(env, scripted) if scripted else trained  # The network does not depend on the env.
        for name in group:
            listed = name in LAYOUT_LISTS
            n_copies = len(env.scenario_layouts(name)) if listed else copies
            n_targets = list_targets if listed else targets
            data = env.scenario_batch(name, n_copies) if listed else env.scenario_data(name)
            # Every evaluation seed in one call (a step of few copies costs about as much as of many).
            protocol = jax.vmap(make_protocol(env, policy, targets=n_targets, copies=n_copies), in_axes=(None, 0, None))
            if cfg.num_seeds > 1 and not scripted:  # Same evaluation keys for every seed: common random numbers.
                protocol = jax.vmap(protocol, in_axes=(0, None, None))
            bar.set_postfix_str(f"{name} (compiling, then {n_copies} copies x {n_targets} targets)")
            t0 = time.perf_counter()
            keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
            runs = jax.device_get(jax.jit(protocol)(params, keys, data))  # (..., eval seeds, copies, targets)
            out[name] = Attempts(*(x.reshape(*x.shape[:-3], -1, x.shape[-1]) for x in runs))  # Pool the copies.
            # Pooled copy i is copy i % n_copies of evaluation seed i // n_copies.
            out["_clusters"][name] = np.arange(len(seeds) * n_copies) % n_copies if listed else None
            say(f"{name}: {n_copies} copies x {n_targets} targets x {len(seeds)} evaluation seed(s) "
                f"in {time.perf_counter() - t0:.1f}s")
            bar.update(1)
    bar.close()
    return out


def main(argv: list[str] | None = None) -> int:
    argv = command_args(argv, __doc__)
    if argv is None:
        return 0
    try:
        cfg = parse(argv)
        names = scenarios_of(cfg.scenario)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from otd3_jax.evaluate import summarize, write_tables

    try:
        res = evaluate_policy(cfg.run_dir, names, cfg.targets, cfg.copies, cfg.seed, env_overrides=cfg.env,
                              scripted="" if cfg.policy == "trained" else cfg.policy)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    tcfg, env = res["_config"], res["_env"]
    out_dir = cfg.out_dir or os.path.join("eval", os.path.basename(os.path.normpath(cfg.run_dir)))
    if cfg.policy == "hint":
        label = "hint follower"
    elif cfg.policy == "dwa":
        label = "DWA"
    else:
        label = f"{tcfg.algo}" + (f" ({tcfg.num_seeds} seeds)" if tcfg.num_seeds > 1 else "")
    label += "".join(f", {o}" for o in cfg.env)
    for name in names:
        rows = {label: summarize(res[name], env.params.dt, res["_clusters"][name])}
        scen = os.path.splitext(os.path.basename(name))[0]
        md = write_tables(rows, os.path.join(out_dir, scen), title=f"{scen}: {cfg.copies} copies x {cfg.targets} "
                          f"targets, seed {cfg.seed}, mean ± 95% interval")
        print(md)
    if cfg.gif:
        from otd3_jax.figures import policy_gifs

        for path in policy_gifs({label: cfg.run_dir}, names, out_dir, seed=cfg.seed):
            print(f"wrote {path}")
    print(f"tables written under {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
