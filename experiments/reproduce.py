"""Reproduce the paper's comparison (Table 2, Figs. 6–15): train O-TD3, TD3 and DQN and the O-TD3
ablations, evaluate them all with the protocol of docs/method.md §4 and write a report folder.

    python -m experiments.reproduce                     # full: 3 seeds per config, ablations (hours on 2 cores)
    python -m experiments.reproduce quick=true          # a first look in minutes (1 seed, short runs, no ablations)
    python -m experiments.reproduce seeds=5 out_dir=reports/five ablations=false
    python -m experiments.reproduce only=[otd3,td3]     # a subset of the configurations

Keys: quick, seeds, total_steps and num_envs (per seed; default from the mode), ablations, only (names
from CONFIGS), targets / copies / eval_seed (evaluation), out_dir (default reports/<time>), gifs.

Every configuration trains all its seeds vmapped in one compiled program (`num_seeds`), on the same
budget, the paper's curriculum (`train-static`, then the training mixture) and the same observation;
the presets differ only where docs/method.md §5 says they do. A configuration whose `policy/` already exists
under <out_dir>/runs/ is not retrained (rerun the command to finish an interrupted report).

The report folder: `report.md` (our table beside the paper's Table 2, the ablations, wall times,
machine), `<scenario>/table.md|csv` per evaluation scenario, `figures/*.png` (training curves,
success and time per algorithm, paths and velocity profiles) and `figures/<scenario>/<label>.gif`
(`O-TD3.gif`, `TD3.gif`, `DQN.gif`).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field

from experiments import command_args

# Settings every configuration shares (on top of its preset): the paper's curriculum
# (train-static, then train-crowded) and the paper's observation (eq. 19). One reward coefficient
# differs from D4: the near-obstacle penalty starts at 0.4 m clearance instead of 0.22 m, so that
# every policy learns to keep pedestrians (which walk into a robot) further off; the
# `otd3-paper-reward` ablation measures it. Probes that did not help at this budget (single seeds):
# `env.lidar_history=1` and the `train-crowded+train-rooms` mixture (README, "What we tried").
COMMON = [
    "curriculum.enabled=true",
    "scenario=train-crowded",
    "env.reward.near_threshold=0.4",
    "eval_scenario=eval-3",
    "eval_every=8",
    "checkpoint_every=8",
    "checkpoint_buffer=false",
]
MAIN = {
    "otd3": ["algo=otd3"],
    "td3": ["algo=td3"],
    "dqn": ["algo=dqn"],
}
_EVADE = ["algo=otd3", "env.safety_fallback=evade"]
_PATH = [*_EVADE, "env.path_hint=true", "her.strategy=none", "scenario=train-crowded+train-rooms"]
_MIX = [*_PATH, "env.path_clearance=0.4", "learner.action_prior=hint-mix"]
ABLATIONS = {
    "otd3-no-her": ["algo=otd3", "her.strategy=none"],
    "otd3-no-filter": ["algo=otd3", "env.safety_filter=false"],
    "otd3-td3-hparams": ["algo=otd3", "learner.batch_size=256", "learner.actor_lr=3e-4", "learner.critic_lr=3e-4",
                         "learner.tau=0.005"],
    "otd3-her-future": ["algo=otd3", "her.strategy=future", "her.k=4"],
    "otd3-paper-reward": ["algo=otd3", "env.reward.near_threshold=0.22"],
    # Not the paper's filter (D6 holds the pose): steps away from pedestrians instead.
    "otd3-evade": _EVADE,
    # Not in the paper: the path hint (`otd3_jax.env.planner`) on top of the evasive filter; HER
    # cannot relabel it, and rooms join the crowded layout in the second stage so that the hint
    # is seen to differ from the goal's bearing.
    "otd3-path": _PATH,
    # Not in the paper: the same, with networks that see only the robot-frame part of the
    # observation (no world position, heading or goal x, y), so nothing ties a skill to a place.
    "otd3-path-ego": [*_PATH, "learner.egocentric=true"],
    # otd3-path with D4's near-obstacle threshold (0.22 m) instead of the reproduction's 0.4 m: the
    # hint leads through 1.0-1.2 m gaps, where 0.4 m penalises every step of the way.
    "otd3-path-near22": [*_PATH, "env.reward.near_threshold=0.22"],
    # otd3-path with a route that keeps 0.4 m clearance where it can (the near-obstacle band): through
    # the middle of gaps, not grazing their corners, where the shortest-path hint made policies stall.
    "otd3-path-mid": [*_PATH, "env.path_clearance=0.4"],
    # The same with D4's own near-obstacle threshold (0.22 m): a route 0.3-0.4 m clear of the 1.0-1.2 m
    # gaps' sides then passes them unpenalised.
    "otd3-path-mid22": [*_PATH, "env.path_clearance=0.4", "env.reward.near_threshold=0.22"],
    # otd3-path-mid with an actor that starts as the hint follower and learns a correction to it
    # (`learner.action_prior=hint`): the planner alone out-reached every learned policy on eval-1.
    "otd3-path-prior": [*_PATH, "env.path_clearance=0.4", "learner.action_prior=hint"],
    # otd3-path-prior with five discs instead of two in the rooms half, drawn anywhere: passages of
    # about a metre between a disc and a wall, where the prior-trained policies stall on eval-1.
    "otd3-path-clutter": [*_PATH, "env.path_clearance=0.4", "learner.action_prior=hint",
                          "scenario=train-crowded+experiments/scenarios/train-rooms-cluttered.yaml"],
    # otd3-path-mid acting (1 - 0.35) * hint follower + 0.35 * tanh(MLP) (`learner.action_prior=hint-mix`):
    # the learned part bends and slows the planner's step but cannot stop it.
    "otd3-path-mix": _MIX,
    # otd3-path-mix with the evasive filter looking 4 actions (1 s) ahead at pedestrians, not one: at
    # 0.6 m/s a pedestrian closes 0.15 m per action, too fast to sidestep once it is one action away.
    "otd3-path-ahead": [*_MIX, "env.safety_horizon=4"],
}
CONFIGS = {**MAIN, **ABLATIONS}
LABELS = {"otd3": "O-TD3", "td3": "TD3", "dqn": "DQN"}
EVAL = ("eval-1", "eval-2", "eval-3")
# The paper's Table 2: (success fraction, mean time to goal in s).
PAPER = {
    "eval-1": {"O-TD3": (0.69, 8.6), "TD3": (0.66, 16.46), "DQN": (0.64, 10.15)},
    "eval-2": {"O-TD3": (0.92, 11.303), "TD3": (0.83, 17.4), "DQN": (0.81, 14.12)},
    "eval-3": {"O-TD3": (0.81, 24.82), "TD3": (0.64, 43.8), "DQN": (0.72, 22.975)},
}
# Per-seed budgets. Full: sized so that one seed stays under 15 min of wall time on the 2-core CPU
# when 3 seeds share the program (README); quick: a first look.
FULL = dict(total_steps=1_600_000, num_envs=256, targets=100, copies=16, seeds=3)
QUICK = dict(total_steps=200_000, num_envs=128, targets=20, copies=8, seeds=1)


@dataclass
class ReproConfig:
    quick: bool = False
    seeds: int = 0  # 0: the mode's default.
    total_steps: int = 0
    num_envs: int = 0
    ablations: bool | None = None  # None: on in full mode, off in quick mode.
    ablation_seeds: int = 0  # Seeds per ablation (0: as many as `seeds`).
    only: list[str] = field(default_factory=list)
    targets: int = 0
    copies: int = 0
    eval_seed: int = 0
    out_dir: str = ""
    gifs: bool = True


def parse(argv: list[str]) -> ReproConfig:
    """ReproConfig from key=value overrides, defaults resolved from the mode; ValueError if bad."""
    from otd3_jax.learner.config import merge_overrides

    from otd3_jax.splits import refuse_test

    cfg = merge_overrides(ReproConfig, argv, what="argument")
    refuse_test(seeds=[("eval_seed", cfg.eval_seed)])  # D11: before anything trains.
    mode = QUICK if cfg.quick else FULL
    for k in ("seeds", "total_steps", "num_envs", "targets", "copies"):
        v = getattr(cfg, k)
        if v < 0:
            raise ValueError(f"{k}={v} is invalid: must be >= 1 (or 0 for the mode's default {mode[k]})")
        setattr(cfg, k, v or mode[k])
    if cfg.ablation_seeds < 0:
        raise ValueError(f"ablation_seeds={cfg.ablation_seeds} is invalid: must be >= 1 (or 0 for seeds={cfg.seeds})")
    cfg.ablation_seeds = cfg.ablation_seeds or cfg.seeds
    if cfg.ablations is None:
        cfg.ablations = not cfg.quick
    unknown = [n for n in cfg.only if n not in CONFIGS]
    if unknown:
        raise ValueError(f"only={unknown}: unknown configuration(s); choose from {sorted(CONFIGS)}")
    cfg.out_dir = cfg.out_dir or os.path.join("reports", time.strftime("%Y%m%d-%H%M%S"))
    return cfg


def selected(cfg: ReproConfig) -> dict[str, list[str]]:
    """The configurations to run, by name -> overrides."""
    names = cfg.only or [*MAIN, *(ABLATIONS if cfg.ablations else [])]
    return {n: CONFIGS[n] for n in names}


def seeds_of(cfg: ReproConfig, name: str) -> int:
    return cfg.ablation_seeds if name in ABLATIONS else cfg.seeds


def train_overrides(cfg: ReproConfig, name: str, extra: list[str]) -> list[str]:
    """All overrides of one configuration (later ones win)."""
    return [*COMMON, *extra, f"num_seeds={seeds_of(cfg, name)}", f"total_steps={cfg.total_steps}",
            f"num_envs={cfg.num_envs}",
            f"run_dir={os.path.join(cfg.out_dir, 'runs', name)}", "seed=0"]


def machine() -> str:
    """One line naming the machine (CPU model, cores, jax version and backend)."""
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{cpu}, {os.cpu_count()} cores visible, jax {jax.__version__} on "
            f"{jax.default_backend()} ({jax.devices()[0].device_kind})")


def train_all(cfg: ReproConfig, configs: dict[str, list[str]], log=print) -> dict[str, dict]:
    """Train each configuration (skipped when its policy exists); returns {name: {"run_dir", "wall_s"}}."""
    from otd3_jax.learner.config import parse_overrides
    from otd3_jax.learner.run import run

    out = {}
    for name, extra in configs.items():
        tcfg = parse_overrides(train_overrides(cfg, name, extra))  # Every config checked before any training.
        out[name] = {"cfg": tcfg, "run_dir": tcfg.run_dir}
    for name, info in out.items():
        rd = info["run_dir"]
        wall_file = os.path.join(rd, "wall.json")
        if os.path.isdir(os.path.join(rd, "policy")) and os.path.exists(wall_file):
            with open(wall_file) as f:
                info.update(json.load(f))
            log(f"[{name}] trained already ({info['wall_s']:.0f} s), skipping")
            continue
        seeds = seeds_of(cfg, name)
        log(f"[{name}] training {seeds} seed(s) x {cfg.total_steps} transitions")
        t0 = time.perf_counter()
        run(info["cfg"], log=lambda s: None)
        wall = time.perf_counter() - t0
        info["wall_s"] = wall
        with open(wall_file, "w") as f:
            json.dump({"wall_s": wall, "seeds": seeds, "total_steps": cfg.total_steps}, f)
        info["seeds"] = seeds
        log(f"[{name}] done in {wall:.0f} s ({wall / seeds:.0f} s per seed)")
    return out


def _label(name: str) -> str:
    return LABELS.get(name, name)


def report(cfg: ReproConfig, trained: dict[str, dict], results: dict, machine_line: str, total_s: float) -> str:
    """report.md: the comparison with Table 2, ablations, wall times, machine."""
    from otd3_jax.evaluate import table_markdown

    pct = lambda s, k: f"{100 * s[k][0]:.1f} ± {100 * s[k][1]:.1f}" if s[k][1] == s[k][1] else f"{100 * s[k][0]:.1f}"  # noqa: E731
    sec = lambda s, k: f"{s[k][0]:.2f}" if s[k][0] == s[k][0] else "–"  # noqa: E731
    lines = [f"# Reproduction report ({'quick' if cfg.quick else 'full'})", "",
             f"Machine: {machine_line}.", f"Total wall time: {total_s / 60:.1f} min.",
             f"Each configuration: {cfg.seeds} seed(s) x {cfg.total_steps:,} transitions ({cfg.num_envs} copies), "
             f"evaluated on {cfg.copies} copies x {cfg.targets} consecutive targets per scenario (seed {cfg.eval_seed}); "
             "intervals are 95 % Student-t over " + ("seeds." if cfg.seeds > 1 else "copies."), "",
             "## Success and time to goal beside the paper's Table 2", "",
             "| scenario | algorithm | ours: success % | paper: success % | ours: time s | paper: time s |",
             "|---|---|---|---|---|---|"]
    for scen in EVAL:
        for name in MAIN:
            if name not in results.get(scen, {}):
                continue
            s = results[scen][name]
            ps, pt = PAPER[scen][_label(name)]
            lines.append(f"| {scen} | {_label(name)} | {pct(s, 'success_rate')} | {100 * ps:.0f} | "
                         f"{sec(s, 'time_to_goal_s')} | {pt} |")
    abl = [n for n in trained if n in ABLATIONS]
    if abl:
        lines += ["", f"## Ablations of O-TD3 (success %; {cfg.ablation_seeds} seed(s) each)", "", "| configuration | " + " | ".join(EVAL) + " |",
                  "|---" * (len(EVAL) + 1) + "|"]
        for name in ["otd3", *abl]:
            if all(name in results.get(s, {}) for s in EVAL):
                lines.append(f"| {name} | " + " | ".join(pct(results[s][name], "success_rate") for s in EVAL) + " |")
    lines += ["", "## Training wall time", "", "| configuration | seeds | wall time (all seeds) | per seed |",
              "|---|---|---|---|"]
    for name, info in trained.items():
        s = info.get("seeds", seeds_of(cfg, name))
        lines.append(f"| {name} | {s} | {info['wall_s'] / 60:.1f} min | {info['wall_s'] / 60 / s:.1f} min |")
    lines += ["", "## Full tables", ""]
    for scen in EVAL:
        if scen in results:
            lines.append(table_markdown({_label(n): s for n, s in results[scen].items()}, title=scen))
    lines += ["## Figures", ""]
    figs = [("training curves", "training_curves.png"), ("success and time", "comparison.png"),
            ("ablation training curves", "training_curves_ablations.png")]
    figs += [(f"{scen} paths and velocities", f"{scen}/paths.png") for scen in EVAL]
    for title, rel in figs:  # Only those written (a subset run with `only=` makes fewer).
        if os.path.exists(os.path.join(cfg.out_dir, "figures", rel)):
            lines += [f"![{title}](figures/{rel})", ""]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = command_args(argv, __doc__)
    if argv is None:
        return 0
    try:
        cfg = parse(argv)
        configs = selected(cfg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from experiments.evaluate import evaluate_policy
    from otd3_jax import figures
    from otd3_jax.evaluate import summarize, write_tables

    t0 = time.perf_counter()
    os.makedirs(cfg.out_dir, exist_ok=True)
    mline = machine()
    print(f"reproduce -> {cfg.out_dir}\nmachine: {mline}\nconfigurations: {', '.join(configs)}")
    try:
        trained = train_all(cfg, configs)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    # EVALUATE every configuration on every evaluation scenario (same keys for all: common random numbers).
    results: dict[str, dict] = {s: {} for s in EVAL}
    for name, info in trained.items():
        res = evaluate_policy(info["run_dir"], list(EVAL), cfg.targets, cfg.copies, cfg.eval_seed,
                              log=lambda s, n=name: print(f"[{n}] {s}"))
        for scen in EVAL:
            results[scen][name] = summarize(res[scen], res["_env"].params.dt)
    for scen in EVAL:
        md = write_tables({_label(n): s for n, s in results[scen].items()}, os.path.join(cfg.out_dir, scen),
                          title=f"{scen}: {cfg.copies} copies x {cfg.targets} targets, mean ± 95% interval")
        print(md)
    with open(os.path.join(cfg.out_dir, "results.json"), "w") as f:
        json.dump({s: {n: {k: list(v) for k, v in r.items()} for n, r in rs.items()} for s, rs in results.items()},
                  f, indent=1)

    # FIGURES
    fig_dir = os.path.join(cfg.out_dir, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    # The three algorithms; with `only=` ablations alone, whatever was trained.
    shown = [n for n in MAIN if n in trained] or list(trained)
    main_runs = {_label(n): trained[n]["run_dir"] for n in shown}
    if main_runs:
        figures.training_curves(main_runs, os.path.join(fig_dir, "training_curves.png"))
    abl_runs = {n: trained[n]["run_dir"] for n in trained if n in ABLATIONS or n == "otd3"}
    if len(abl_runs) > 1:
        figures.training_curves(abl_runs, os.path.join(fig_dir, "training_curves_ablations.png"))
    figures.comparison_bars({s: {_label(n): results[s][n] for n in shown} for s in EVAL},
                            os.path.join(fig_dir, "comparison.png"), paper=PAPER)
    if cfg.gifs and main_runs:
        for p in figures.policy_gifs(main_runs, list(EVAL), fig_dir, seed=cfg.eval_seed):
            print(f"wrote {p}")

    total = time.perf_counter() - t0
    md = report(cfg, trained, results, mline, total)
    with open(os.path.join(cfg.out_dir, "report.md"), "w") as f:
        f.write(md)
    print(md)
    print(f"report written to {os.path.join(cfg.out_dir, 'report.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
