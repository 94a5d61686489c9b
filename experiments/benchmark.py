"""The held-out benchmark: one policy on a whole split (docs/method.md D11), one table.

    python -m experiments.benchmark run_dir=pretrained/otd3 split=dev
    python -m experiments.benchmark run_dir=pretrained/otd3-path-ahead split=test
    python -m experiments.benchmark run_dir=pretrained/otd3-path-ahead split=test policy=hint
    python -m experiments.benchmark run_dir=pretrained/otd3-path-ahead split=dev policy=dwa
    python -m experiments.benchmark run_dir=pretrained/otd3-plus split=test filter=off    # the network alone

Keys: run_dir (a run directory or a policy folder), split (dev | test, see `otd3_jax.splits`),
policy (trained, or hint: the planner alone, driving at the path hint's waypoint under the run's env
options; or dwa: the dynamic-window local planner `otd3_jax.dwa`, under the same options, heading for
the hint's waypoint when the run has the hint, docs/baselines.md), filter (on: the run's env options,
its safety filter included; off: env.safety_filter=false, the policy's own actions executed
unfiltered), sensors and safety_source (default: the run's; ideal | realistic, oracle | scan: the
same policy under other sensors or another filter), targets and copies (per fixed
scenario and evaluation seed: 100 and 16), list_targets
(targets per layout of a layout list and evaluation seed: 25), out_dir (default
eval/<policy folder>/benchmark-<split>[-hint|-dwa][-filter-off]).

dev: evaluation seed 0 on eval-1/2/3 and the 32 procgen-dev layouts — for choosing.
test: three held-out evaluation seeds on eval-1/2/3 and the 64 procgen-test layouts — for reporting.
Writes <out_dir>/table.md, table.csv (a row per scenario: every metric pooled over the scenario's
attempts, with a 95 % interval counting training seeds and episodes, docs/benchmark.md; the safety
filter's override_rate and unsafe_kept_rate among them), summary.json (the rows, what the stack
uses at run time, the counts), attempts.npz (every attempt's record: `python -m experiments.compare`
pairs two benchmarks with it) and distributions.png (per-attempt crowd metrics, box plots per
scenario, `figures.crowd_distributions`), and prints the table.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass

from experiments import check_run_dir, main_of


@dataclass
class BenchmarkConfig:
    run_dir: str = ""
    split: str = "dev"
    policy: str = "trained"  # trained | hint | dwa
    filter: bool = True  # on / true: the run's env options; off / false: env.safety_filter=false (unfiltered)
    sensors: str = ""  # '': the run's; ideal | realistic (env.sensors, D14)
    safety_source: str = ""  # '': the run's; oracle | scan (env.safety_source: what the filter reads)
    targets: int = 100
    copies: int = 16
    list_targets: int = 25
    out_dir: str = ""


def parse(argv: list[str]) -> BenchmarkConfig:
    """BenchmarkConfig from `key=value` arguments; ValueError names a bad key or value."""
    from otd3_jax.learner.config import merge_overrides
    from otd3_jax.splits import SPLITS

    cfg = merge_overrides(BenchmarkConfig, argv, what="argument")
    check_run_dir(cfg.run_dir)
    if cfg.split not in SPLITS:
        raise ValueError(f"split={cfg.split!r} is invalid: must be one of {sorted(SPLITS)}")
    if cfg.policy not in ("trained", "hint", "dwa"):
        raise ValueError(f"policy={cfg.policy!r} is invalid: must be 'trained', 'hint' or 'dwa'")
    from otd3_jax.env.types import SAFETY_SOURCES, SENSOR_MODELS

    for k, allowed in (("sensors", SENSOR_MODELS), ("safety_source", SAFETY_SOURCES)):
        if getattr(cfg, k) not in ("", *allowed):
            raise ValueError(f"{k}={getattr(cfg, k)!r} is invalid: must be '' (the run's) or one of {allowed}")
    for k in ("targets", "copies", "list_targets"):
        if getattr(cfg, k) < 1:
            raise ValueError(f"{k}={getattr(cfg, k)} is invalid: must be >= 1")
    return cfg


def default_out_dir(cfg: BenchmarkConfig) -> str:
    """eval/<policy folder>/benchmark-<split>[-hint|-dwa][-filter-off][-<sensors>][-<safety_source>]: never
    inside the policy folder (pretrained/ stays clean)."""
    name = os.path.basename(os.path.normpath(cfg.run_dir))
    return os.path.join("eval", name, f"benchmark-{cfg.split}" + ("" if cfg.policy == "trained" else f"-{cfg.policy}")
                        + ("" if cfg.filter else "-filter-off") + "".join(f"-{v}" for v in changed_options(cfg).values()))


def changed_options(cfg: BenchmarkConfig) -> dict[str, str]:
    """{"sensors": ..., "safety_source": ...}: the ones given, which replace the run's env options."""
    return {k: getattr(cfg, k) for k in ("sensors", "safety_source") if getattr(cfg, k)}


def env_overrides(cfg: BenchmarkConfig) -> tuple[str, ...]:
    """The env options the benchmark changes from the run's: the filter off, other sensors or filter source."""
    return (() if cfg.filter else ("env.safety_filter=false",)) + tuple(
        f"env.{k}={v}" for k, v in changed_options(cfg).items())


LABELS = {"trained": "", "hint": " (planner alone)", "dwa": " (DWA)"}


def row_label(run_dir: str, policy: str, filter_on: bool, changed: dict | None = None) -> str:
    """A benchmark's name in titles and comparisons: the policy folder, the scripted policy, the filter,
    and the env options it changed from the run's (`changed`: {"sensors": ..., "safety_source": ...})."""
    return (os.path.basename(os.path.normpath(run_dir)) + LABELS[policy] + ("" if filter_on else ", filter off")
            + "".join(f", {k}={v}" for k, v in (changed or {}).items() if v))


def run(cfg: BenchmarkConfig, log=print) -> dict:
    """Evaluate and write the tables; returns {scenario: {metric: (mean, half-width)}}."""
    from experiments.evaluate import evaluate_split
    from otd3_jax.evaluate import runtime_inputs, save_attempts, summarize, write_tables
    from otd3_jax.learner.config import env_kwargs
    from otd3_jax.splits import SPLITS

    split = SPLITS[cfg.split]
    res = evaluate_split(cfg.run_dir, cfg.split, cfg.targets, cfg.copies, log=log,
                         env_overrides=env_overrides(cfg),
                         scripted="" if cfg.policy == "trained" else cfg.policy, list_targets=cfg.list_targets)
    tcfg, dt, clusters = res["_config"], res["_env"].params.dt, res["_clusters"]
    rows = {name: summarize(res[name], dt, clusters[name]) for name in split.scenarios}
    changed = changed_options(cfg)
    name = row_label(cfg.run_dir, cfg.policy, cfg.filter, changed)
    seeds = tcfg.num_seeds if cfg.policy == "trained" else 1
    units = (f"{seeds} training seeds x episodes" if seeds > 1 else
             "episodes (one training seed)" if cfg.policy == "trained" else "episodes (a script: no training seed)")
    uses = runtime_inputs(tcfg.env, cfg.policy)
    sensors = tcfg.env.sensors
    title = (f"{name}, {cfg.split} split: evaluation seeds {list(split.seeds)}; eval-1/2/3 {cfg.copies} copies x "
             f"{cfg.targets} targets, layout lists one copy per layout x {cfg.list_targets} targets, per seed; "
             f"pooled over attempts, 95% interval over {units} (docs/benchmark.md); uses at run time: {uses}; "
             f"sensors: {sensors}")
    out_dir = cfg.out_dir or default_out_dir(cfg)
    md = write_tables(rows, out_dir, title=title).replace("| policy |", "| scenario |", 1)
    with open(os.path.join(out_dir, "table.md"), "w") as f:
        f.write(md)
    save_attempts(os.path.join(out_dir, "attempts.npz"), {n: res[n] for n in split.scenarios}, clusters)
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump({"run_dir": cfg.run_dir, "split": cfg.split, "policy": cfg.policy,
                   "filter": "on" if cfg.filter else "off", "changed": changed,
                   "seeds": list(split.seeds), "training_seeds": seeds, "targets": cfg.targets,
                   "copies": cfg.copies, "list_targets": cfg.list_targets, "uses_at_run_time": uses, "sensors": sensors,
                   "env": {k: v for k, v in sorted(env_kwargs(tcfg).items()) if isinstance(v, (bool, int, float, str))},
                   "rows": {k: {m: list(v) for m, v in r.items()} for k, r in rows.items()}}, f, indent=1)
    from otd3_jax.figures import crowd_distributions

    crowd_distributions({sc: {name: res[sc]} for sc in split.scenarios}, os.path.join(out_dir, "distributions.png"),
                        title=title.split(":")[0])
    log(md)
    log(f"tables written under {out_dir}")
    return rows


def main(argv: list[str] | None = None) -> int:
    def body(args: list[str]) -> int:
        run(parse(args))
        return 0

    return main_of(body, argv, __doc__)


if __name__ == "__main__":
    sys.exit(main())
