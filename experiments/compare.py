"""A paired comparison of two benchmarks of the same split: is a ahead of b, and by how much?

    python -m experiments.compare a=eval/otd3-plus/benchmark-test b=eval/otd3-plus/benchmark-test-dwa
    python -m experiments.compare a=<dir> b=<dir> metrics=[success_rate,ped_collision_rate] out_dir=eval/mine

Keys: a, b (directories written by `python -m experiments.benchmark`: their summary.json and
attempts.npz), metrics (the table keys to compare, default [success_rate]), out_dir (default
eval/compare/<a's folder>--<b's folder>, folders named after the policy and the benchmark).

Both benchmarks must be of the same split with the same counts: then their copies are the same
episodes (the same evaluation seeds, copy keys and layouts), and each difference a − b is paired on
them (`otd3_jax.evaluate.paired_difference`, docs/benchmark.md): its 95 % interval counts each side's
training seeds and the episodes, and the two-sided p-value tests a − b = 0. Writes <out_dir>/compare.md
and compare.csv (a row per scenario and metric) and prints the table. Where the two ran under
different env options (other than the safety filter's), their copies share keys but not
necessarily scenes; compare.md says so (the pairing stays valid, it cancels less).
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from dataclasses import dataclass

from experiments import main_of

FILTER_KEYS = ("safety_filter", "safety_fallback", "safety_horizon", "safety_margin", "safety_source")
MATCH_KEYS = ("split", "seeds", "targets", "copies", "list_targets")  # What makes the episodes the same.


@dataclass
class CompareConfig:
    a: str = ""
    b: str = ""
    metrics: tuple[str, ...] = ("success_rate",)
    out_dir: str = ""


def load_benchmark(path: str) -> tuple[dict, dict, dict]:
    """(summary.json, {scenario: Attempts}, {scenario: clusters}) of a benchmark directory; ValueError if absent."""
    from otd3_jax.evaluate import load_attempts

    files = [os.path.join(path, f) for f in ("summary.json", "attempts.npz")]
    missing = [f for f in files if not os.path.isfile(f)]
    if missing:
        raise ValueError(f"{path!r} is not a benchmark directory with per-attempt records: {missing} missing "
                         f"(written by `python -m experiments.benchmark` since 2026-12-18)")
    with open(files[0]) as f:
        summary = json.load(f)
    return (summary, *load_attempts(files[1]))


def parse(argv: list[str]) -> CompareConfig:
    """CompareConfig from `key=value` arguments; ValueError names a bad key or value."""
    from otd3_jax.evaluate import METRICS
    from otd3_jax.learner.config import merge_overrides

    cfg = merge_overrides(CompareConfig, argv, what="argument")
    for k in ("a", "b"):
        if not getattr(cfg, k):
            raise ValueError(f"{k}= is required (a directory written by `python -m experiments.benchmark`)")
    keys = [k for k, _, _ in METRICS]
    bad = [m for m in cfg.metrics if m not in keys]
    if bad or not cfg.metrics:
        raise ValueError(f"metrics={list(cfg.metrics)} is invalid: each must be one of {keys}")
    return cfg


def _label(summary: dict) -> str:
    from experiments.benchmark import row_label

    return row_label(summary["run_dir"], summary["policy"], summary["filter"] != "off", summary.get("changed"))


def compare(cfg: CompareConfig, log=print) -> list[dict]:
    """Compare and write the tables; returns one dict per (scenario, metric) row."""
    from otd3_jax.evaluate import paired_difference

    (sa, ra, ca), (sb, rb, cb) = load_benchmark(cfg.a), load_benchmark(cfg.b)
    diff = {k: (sa.get(k), sb.get(k)) for k in MATCH_KEYS if sa.get(k) != sb.get(k)}
    if diff:
        raise ValueError(f"the benchmarks are not of the same episodes, so they cannot be paired: {diff} (a, b)")
    scenarios = [n for n in ra if n in rb]
    env_a, env_b = sa["env"], sb["env"]
    if env_a["dt"] != env_b["dt"]:  # time_to_goal_s counts actions x dt.
        raise ValueError(f"the benchmarks ran with different control periods dt ({env_a['dt']} vs {env_b['dt']})")
    dt = env_a["dt"]
    other = sorted(k for k in set(env_a) | set(env_b) if k not in FILTER_KEYS and env_a.get(k) != env_b.get(k))
    # The same trained networks under two stacks (filter on / off, other env options): pair their seeds too.
    same_seeds = (sa["policy"] == sb["policy"] == "trained" and sa["training_seeds"] == sb["training_seeds"] > 1
                  and os.path.realpath(sa["run_dir"]) == os.path.realpath(sb["run_dir"]))
    rows = []
    for name in scenarios:
        for metric in cfg.metrics:
            d = paired_difference(ra[name], rb[name], dt, metric, ca[name], same_seeds=same_seeds)
            rows.append(dict(scenario=name, metric=metric, a=d.a, b=d.b, diff=d.diff, lo=d.diff - d.half,
                             hi=d.diff + d.half, p=d.p, df=d.df))
    la, lb = _label(sa), _label(sb)
    out_dir = cfg.out_dir or os.path.join("eval", "compare", f"{_folder(cfg.a)}--{_folder(cfg.b)}")
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "compare.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "metric", "a", "b", "diff", "ci95_lo", "ci95_hi", "p", "df"])
        for r in rows:
            w.writerow([r["scenario"], r["metric"]] + [f"{r[k]:.6g}" for k in ("a", "b", "diff", "lo", "hi", "p", "df")])
    md = markdown(rows, la, lb, sa, other, same_seeds)
    with open(os.path.join(out_dir, "compare.md"), "w") as f:
        f.write(md)
    log(md)
    log(f"written under {out_dir}")
    return rows


def _folder(path: str) -> str:
    """<policy folder>-<benchmark folder> of eval/<policy>/<benchmark>."""
    p = os.path.normpath(os.path.abspath(path))
    return f"{os.path.basename(os.path.dirname(p))}-{os.path.basename(p)}"


def _pct(x: float, sign: bool = False) -> str:
    return "–" if not math.isfinite(x) else f"{100 * x:+.2f}" if sign else f"{100 * x:.2f}"


def markdown(rows: list[dict], la: str, lb: str, summary: dict, other_env: list[str], same_seeds: bool) -> str:
    """compare.md: a row per scenario and metric, in points (percent of attempts or actions, ×100 otherwise)."""
    pairing = ("the shared episodes, and the same trained networks paired seed by seed" if same_seeds else
               "the shared episodes (each side's training seeds independent)")
    lines = [f"### {la} (a) vs {lb} (b), {summary['split']} split, evaluation seeds {summary['seeds']}", "",
             f"Paired on {pairing} (docs/benchmark.md); values ×100 (points for the rates); "
             "a 95 % interval that excludes 0 is a difference these episodes and training seeds can tell apart.", ""]
    if other_env:
        lines += [f"Note: the two ran under different env options ({', '.join(other_env)}): their copies share keys, "
                  "not necessarily scenes; the pairing is valid but cancels less.", ""]
    lines += ["| scenario | metric | a | b | a − b | 95 % interval | p | verdict |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        verdict = ("–" if not math.isfinite(r["lo"]) else "a ahead" if r["lo"] > 0 else "b ahead" if r["hi"] < 0
                   else "not told apart")
        if r["metric"] != "success_rate" and verdict in ("a ahead", "b ahead"):  # Higher is not better for all.
            verdict = verdict.replace("ahead", "higher")
        p = "–" if not math.isfinite(r["p"]) else f"{r['p']:.2g}" if r["p"] >= 1e-4 else "< 1e-4"
        lines.append(f"| {r['scenario']} | {r['metric']} | {_pct(r['a'])} | {_pct(r['b'])} | {_pct(r['diff'], True)} | "
                     f"[{_pct(r['lo'], True)}, {_pct(r['hi'], True)}] | {p} | {verdict} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    def body(args: list[str]) -> int:
        compare(parse(args))
        return 0

    return main_of(body, argv, __doc__)


if __name__ == "__main__":
    sys.exit(main())
