"""Success on a dev scenario against training wall time, for presets trained one after another.

    python -m experiments.curve                                   # otd3-plus and otd3, 1 seed each
    python -m experiments.curve presets=[otd3-plus,otd3] seeds=1 out_dir=reports/curve
    python -m experiments.curve plot_only=true out_dir=reports/curve   # re-plot finished runs

Keys: presets (names of `NAMED_PRESETS` or algorithms), seeds (num_seeds per run), scenario (the
in-training monitor's scenario, a dev one: procgen-dev), eval_every (chunks between evaluations),
overrides (extra key=value pairs for every run), out_dir, plot_only. Every run trains on this machine
in this process, so their wall times compare. Writes <out_dir>/<preset>/ (runs) and
<out_dir>/success_vs_time.png.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field

from experiments import main_of


@dataclass
class CurveConfig:
    presets: list[str] = field(default_factory=lambda: ["otd3-plus", "otd3"])
    seeds: int = 1
    scenario: str = "procgen-dev"
    eval_every: int = 10
    overrides: list[str] = field(default_factory=list)
    out_dir: str = "reports/curve"
    plot_only: bool = False


def run_args(cfg: CurveConfig, name: str) -> list[str]:
    """The training overrides of one preset's run."""
    from otd3_jax.learner.config import ALGOS, NAMED_PRESETS

    if name not in NAMED_PRESETS and name not in ALGOS:
        raise ValueError(f"presets: {name!r} is neither a named preset {tuple(NAMED_PRESETS)} nor an algo {ALGOS}")
    head = [f"preset={name}"] if name in NAMED_PRESETS else [f"algo={name}"]
    return [*head, f"eval_scenario={cfg.scenario}", f"eval_every={cfg.eval_every}", f"num_seeds={cfg.seeds}",
            f"run_dir={os.path.join(cfg.out_dir, name)}", *cfg.overrides]


def main(argv: list[str] | None = None) -> int:
    def body(args: list[str]) -> int:
        from otd3_jax.figures import success_vs_time
        from otd3_jax.learner.config import merge_overrides, parse_overrides

        cfg = merge_overrides(CurveConfig, args, what="argument")
        configs = {name: parse_overrides(run_args(cfg, name)) for name in cfg.presets}  # All checked first.
        if not cfg.plot_only:
            from otd3_jax.learner.run import run

            for name, tcfg in configs.items():
                print(f"== training {name} ({cfg.seeds} seed(s)) ==", flush=True)
                run(tcfg)
        out = success_vs_time({n: c.run_dir for n, c in configs.items()}, os.path.join(cfg.out_dir, "success_vs_time.png"),
                              title=f"{cfg.scenario}: in-training evaluation ({cfg.eval_every} chunks apart)")
        print(f"figure written to {out}")
        return 0

    return main_of(body, argv, __doc__)


if __name__ == "__main__":
    sys.exit(main())
