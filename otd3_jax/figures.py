"""PNG figures in the style of the O-TD3 paper (Neamah & Mayorga), and per-policy GIFs.

- `training_curves`: the 2x2 grid of Figs. 6–9 (actor loss, critic loss, average reward per step,
  success and collision rate) against environment transitions, read from runs' `metrics.jsonl`;
  runs that trained several seeds get their mean line and a min–max band over seeds.
- `comparison_bars`: success rate and mean time to goal per scenario and policy (Figs. 10–11),
  with 95 % intervals and, optionally, the paper's Table 2 values beside ours.
- `crowd_distributions`: the per-attempt distributions (box plots) of the crowd-navigation metrics
  (discomfort, intrusion, minimum distance to pedestrians, stalled time, path irregularity) per
  scenario and policy, beside the tables' means.
- `trajectories` + `paths_and_profiles`: several policies driven through the same goals from the same
  first state (Figs. 13–15): the paths in the arena and the vx, vy, ω profiles over time.
- `policy_gifs`: the above plus one GIF per policy, for saved runs, scenario by scenario.

Every policy label keeps one colour in every figure (`label_colors`: O-TD3 blue, TD3 orange, DQN
green, other labels from a fixed palette in order). Figures are plain `matplotlib.figure.Figure`s on
an Agg canvas, as in `otd3_jax.env.viewer`: no pyplot, no window, no global state.

    goals, rollouts = trajectories(env, {"otd3": (params, policy_fn)}, env.scenario, jax.random.PRNGKey(0))
    paths_and_profiles(env, goals, rollouts, "paths.png", title="eval-2")
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import jax
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle
from matplotlib.ticker import EngFormatter

from otd3_jax import evaluate
from otd3_jax.env import viewer

if TYPE_CHECKING:
    from otd3_jax._quiet import State
    from otd3_jax.env.env import NavEnv

DPI = 120
SMOOTH = 5  # Training curves: trailing moving average over this many logged points.

_FAMILY_COLORS = {"otd3": "#1f77b4", "td3": "#ff7f0e", "dqn": "#2ca02c"}
# Red comes last: collisions are drawn in red.
_OTHER_COLORS = ("#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#d62728")
_C = viewer._C  # noqa: SLF001  (the viewer's object colours, so GIFs and figures agree)
# Goals and pedestrians in neutral colours here: the viewer's green and orange are policy colours.
_GOAL, _GOAL_EDGE, _PED = "#edc948", "#5a4a00", "#9a9a9a"


# ---------------------------------------------------------------------------------- common
def _norm(label: str) -> str:
    """A label without case and punctuation: "O-TD3" and "otd3" name the same algorithm."""
    return re.sub(r"[^a-z0-9]", "", label.lower())


def _family(label: str) -> str | None:
    n = _norm(label)
    return next((f for f in ("otd3", "td3", "dqn") if n.startswith(f)), None)  # otd3 before td3.


def label_colors(labels: Sequence[str]) -> dict[str, str]:
    """A fixed colour per label: the first label of each algorithm family (a name starting with
    otd3 / O-TD3, td3 or dqn, case and punctuation ignored) gets that family's colour (blue,
    orange, green); every other label the next colour of a fixed palette, in order."""
    out: dict[str, str] = {}
    for label in labels:
        fam = _family(label)
        if fam and _FAMILY_COLORS[fam] not in out.values():
            out[label] = _FAMILY_COLORS[fam]
    others = itertools.cycle(_OTHER_COLORS)
    for label in labels:
        if label not in out:
            out[label] = next(others)
    return out


def _figure(size: tuple[float, float]) -> Figure:
    """A figure with constrained layout (tight, legends outside the axes included) on its own Agg canvas."""
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _scenario_name(name: str) -> str:
    return os.path.splitext(os.path.basename(name))[0]


# ---------------------------------------------------------------------------------- training curves
def _read_metrics(run_dir: str) -> list[dict[str, Any]]:
    """The rows of `<run_dir>/metrics.jsonl` (or of that file itself) sorted by env_steps.

    Raises:
      ValueError: the file is missing, empty or not JSON lines (a truncated last line is ignored).
    """
    path = run_dir if run_dir.endswith(".jsonl") else os.path.join(run_dir, "metrics.jsonl")
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such metrics file (expected metrics.jsonl in the run directory)")
    with open(path) as f:
        lines = [ln for ln in f.read().splitlines() if ln.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # A run that is still writing.
                break
            raise ValueError(f"{path}: line {i + 1} is not a JSON object") from None
    rows = [r for r in rows if isinstance(r, dict) and "env_steps" in r]
    if not rows:
        raise ValueError(f"{path}: empty (no row with env_steps)")
    # The last row per env_steps wins: a resumed run redoes the chunks after its last checkpoint.
    by_step = {int(r["env_steps"]): r for r in rows}
    return [by_step[k] for k in sorted(by_step)]


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def _series(rows: list[dict[str, Any]], key: str, drop_zero: bool = False
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(x (T,), mean (T,), per-seed values (T, S) or None) of one key, rows without it (or where
    it is exactly 0, with `drop_zero`) dropped."""
    x = np.array([_num(r["env_steps"]) for r in rows])
    y = np.array([_num(r.get(key)) for r in rows])
    per = [r.get("per_seed", {}).get(key) if isinstance(r.get("per_seed"), dict) else None for r in rows]
    sizes = {len(p) for p in per if isinstance(p, list)}
    seeds = None
    if len(sizes) == 1 and (s := sizes.pop()) > 1:
        seeds = np.array([[_num(v) for v in p] if isinstance(p, list) else [math.nan] * s for p in per])
    ok = np.isfinite(y) & ((y != 0) if drop_zero else True)
    return x[ok], y[ok], None if seeds is None else seeds[ok]


def _smooth(y: np.ndarray, w: int) -> np.ndarray:
    """NaN-aware trailing moving average over w points along axis 0 (partial windows at the start)."""
    if w <= 1 or len(y) == 0:
        return y
    ok = np.isfinite(y)
    cs = np.concatenate([np.zeros_like(y[:1]), np.cumsum(np.where(ok, y, 0.0), 0)])
    cn = np.concatenate([np.zeros(ok[:1].shape), np.cumsum(ok, 0)])
    hi = np.arange(1, len(y) + 1)
    lo = np.maximum(hi - w, 0)
    n = cn[hi] - cn[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (cs[hi] - cs[lo]) / np.maximum(n, 1), np.nan)


def _curve(ax: Axes, x: np.ndarray, y: np.ndarray, seeds: np.ndarray | None, color: str, scale: float = 1.0,
           **line: Any) -> np.ndarray:
    """Smoothed mean line and min–max band over seeds; returns the plotted values."""
    ys = _smooth(y, SMOOTH) * scale
    ax.plot(x, ys, color=color, lw=1.6, **line)
    out = [ys]
    if seeds is not None:
        ss = _smooth(seeds, SMOOTH) * scale
        with warnings.catch_warnings():  # All-NaN rows (no seed logged that key) stay NaN.
            warnings.simplefilter("ignore", RuntimeWarning)
            lo, hi = np.nanmin(ss, 1), np.nanmax(ss, 1)
        ax.fill_between(x, lo, hi, color=color, alpha=0.18, lw=0)
        out += [lo, hi]
    return np.concatenate(out)


def training_curves(runs: dict[str, str], path: str) -> str:
    """Training curves of several runs in one 2x2 PNG (the paper's Figs. 6–9).

    Panels: actor loss, critic loss (log scale when it spans over two decades), average reward
    per step, and success (solid) and collision (dashed) rate in % of ended episodes, plus the
    periodic deterministic evaluation's success rate (dotted, markers) when logged; all against
    environment transitions per seed. Lines are trailing moving averages over `SMOOTH` logged
    points; a multi-seed run (rows with "per_seed") is drawn as its mean over seeds with a shaded
    min–max band of the (equally smoothed) seeds. Losses of exactly 0 mean no update happened
    (before learning starts; DQN's actor loss) and are not drawn, so DQN is absent from the
    actor-loss panel.

    Args:
      runs: {label: run directory holding metrics.jsonl (or the .jsonl path itself)}.
      path: output PNG path (parent folders are created).
    Returns:
      path.
    Raises:
      ValueError: no runs; a missing, empty or malformed metrics.jsonl (named).
    """
    if not runs:
        raise ValueError("training_curves: no runs given")
    data = {label: _read_metrics(d) for label, d in runs.items()}
    colors = label_colors(list(runs))
    fig = _figure((12.0, 8.0))
    axes = fig.subplots(2, 2, sharex=True)
    (ax_a, ax_c), (ax_r, ax_s) = axes
    n_seeds = {}
    critic_vals = [np.zeros(0)]
    for label, rows in data.items():
        c = colors[label]
        x, y, seeds = _series(rows, "training/actor_loss", drop_zero=True)
        if len(y):
            _curve(ax_a, x, y, seeds, c)
        x, y, seeds = _series(rows, "training/critic_loss", drop_zero=True)
        if len(y):
            critic_vals.append(_curve(ax_c, x, y, seeds, c))
        x, y, seeds = _series(rows, "training/avg_reward")
        if len(y):
            _curve(ax_r, x, y, seeds, c)
        for key, ls, mk in (("training/success_rate", "-", None), ("training/collision_rate", "--", None),
                            ("eval/success_rate", ":", "o")):
            x, y, seeds = _series(rows, key)
            if len(y):
                _curve(ax_s, x, y, seeds, c, scale=100.0, ls=ls, marker=mk, ms=3)
        n_seeds[label] = max((len(r["per_seed"].get("training/critic_loss", []))
                              for r in rows if isinstance(r.get("per_seed"), dict)), default=1)

    vals = np.concatenate(critic_vals)
    vals = vals[np.isfinite(vals)]
    if len(vals) and vals.min() > 0 and vals.max() / vals.min() > 100.0:
        ax_c.set_yscale("log")
        ax_c.set_ylabel("critic loss (log scale)")
    else:
        ax_c.set_ylabel("critic loss")
    ax_a.set_ylabel("actor loss (−Q of the policy's action)")
    ax_r.set_ylabel("average reward per step")
    ax_s.set_ylabel("rate (% of ended episodes)")
    ax_s.set_ylim(-2.0, 102.0)
    for ax, title in ((ax_a, "Actor loss"), (ax_c, "Critic loss"), (ax_r, "Average reward per step"),
                      (ax_s, "Success and collision rate")):
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    for ax in (ax_r, ax_s):
        ax.set_xlabel("environment transitions (per seed)")
    if not ax_a.lines:
        ax_a.text(0.5, 0.5, "no actor loss logged (DQN only)", ha="center", va="center", transform=ax_a.transAxes,
                  color="grey")
    handles = [Line2D([], [], color=colors[k], lw=2,
                      label=k + (f" (mean of {n_seeds[k]} seeds, band min–max)" if n_seeds[k] > 1 else ""))
               for k in runs]
    ax_c.legend(handles=handles, fontsize=8, loc="best")
    styles = [Line2D([], [], color="black", ls="-", label="success (training)"),
              Line2D([], [], color="black", ls="--", label="collision (training)")]
    if any(ln.get_marker() == "o" for ln in ax_s.lines):
        styles.append(Line2D([], [], color="black", ls=":", marker="o", ms=3, label="success (evaluation)"))
    ax_s.legend(handles=styles, fontsize=8, loc="best")
    fig.suptitle(f"Training curves (trailing moving average over {SMOOTH} logged points)", fontsize=12)
    return _save(fig, path)


# ---------------------------------------------------------------------------------- comparison bars
def success_vs_time(runs: dict[str, str], path: str, key: str = "eval/success_rate", title: str = "") -> str:
    """Evaluation success (%) against training wall time per seed (min) for runs {label: run_dir}: the
    in-training monitor's values, mean line and min-max band over seeds, unsmoothed (one point per
    evaluation). A run of S seeds in one program is charged its wall time / S per seed."""
    from otd3_jax.learner.config import from_yaml

    fig = _figure((6.4, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    colors = label_colors(list(runs))
    for label, run_dir in runs.items():
        rows = [r for r in _read_metrics(run_dir) if isinstance(r.get(key), (int, float))]
        if not rows:
            raise ValueError(f"{run_dir}: no {key!r} in its metrics (was it evaluated during training?)")
        seeds_run = from_yaml(os.path.join(run_dir, "config.yaml")).num_seeds
        t = np.array([_num(r["time_s"]) for r in rows]) / 60.0 / seeds_run
        _, y, seeds = _series(rows, key)
        ax.plot(t, 100 * y, color=colors[label], lw=1.6, marker="o", ms=3, label=f"{label} ({seeds_run} seed(s))")
        if seeds is not None:
            ax.fill_between(t, 100 * np.nanmin(seeds, 1), 100 * np.nanmax(seeds, 1), color=colors[label], alpha=0.18, lw=0)
    ax.set_xlabel("training wall time per seed (min)")
    ax.set_ylabel("success % (" + key.split("/")[-1].replace("_rate", "") + ")")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)


def _slot_of(label: str, labels: list[str]) -> str:
    """The results label a paper label belongs to: the same label, else the same name up to case and punctuation."""
    if label in labels:
        return label
    return next((lab for lab in labels if _norm(lab) == _norm(label)), label)


def comparison_bars(
    results: dict[str, dict[str, dict[str, tuple[float, float]]]],
    path: str,
    paper: dict[str, dict[str, tuple[float, float]]] | None = None,
) -> str:
    """Success rate and mean time to goal per scenario and policy, two bar panels (Figs. 10–11).

    Args:
      results: results[scenario][label] = `evaluate.summarize(...)` output, {metric: (mean,
        95 % half-width)}; success_rate is a fraction (drawn in %), time_to_goal_s in seconds.
        A NaN mean draws no bar (marked "n/a"), a NaN half-width no error bar.
      path: output PNG path.
      paper: optional paper[scenario][label] = (success fraction, time to goal s), drawn as hollow
        hatched bars right of ours (legend "paper (Table 2)"). A paper label joins the results
        label of the same name up to case and punctuation ("O-TD3" ~ "otd3").
    Returns:
      path.
    Raises:
      ValueError: no results.
    """
    if not results:
        raise ValueError("comparison_bars: no results given")
    paper = paper or {}
    scenarios = list(results) + [s for s in paper if s not in results]
    labels = list(dict.fromkeys(lab for s in results.values() for lab in s))
    ref: dict[str, dict[str, tuple[float, float]]] = {}
    for sc, rows in paper.items():
        for lab, v in rows.items():
            slot = _slot_of(lab, labels)
            if slot not in labels:
                labels.append(slot)
            ref.setdefault(sc, {})[slot] = v
    colors = label_colors(labels)
    bars = len(scenarios) * max(len(labels), 1) * (2 if ref else 1)
    fig = _figure((min(18.0, max(10.0, 3.0 + 0.35 * bars)), 4.8))
    ax_s, ax_t = fig.subplots(1, 2)
    slot = 0.8 / max(len(labels), 1)
    width = slot * (0.45 if ref else 0.9)
    for ax, metric, scale, idx in ((ax_s, "success_rate", 100.0, 0), (ax_t, "time_to_goal_s", 1.0, 1)):
        for i, sc in enumerate(scenarios):
            for j, lab in enumerate(labels):
                x = i - 0.4 + slot * (j + 0.5)
                xo = x - slot * 0.225 if ref else x
                m, h = results.get(sc, {}).get(lab, {}).get(metric, (math.nan, math.nan))
                if sc in results and lab in results[sc]:
                    if math.isfinite(m):
                        ax.bar(xo, m * scale, width, color=colors[lab], edgecolor="black", lw=0.5, zorder=2)
                        if math.isfinite(h):
                            ax.errorbar(xo, m * scale, yerr=h * scale, fmt="none", ecolor="black", elinewidth=1,
                                        capsize=3, zorder=3)
                    if not (math.isfinite(m) and m != 0):  # A zero-height or missing bar looks like an empty slot.
                        ax.text(xo, 0.0, "0" if m == 0 else "n/a", ha="center", va="bottom", fontsize=8, color="grey")
                pv = ref.get(sc, {}).get(lab)
                if pv is not None and math.isfinite(pv[idx]):
                    ax.bar(x + slot * 0.225, pv[idx] * scale, width, facecolor="none", edgecolor=colors[lab],
                           hatch="///", lw=1.2, zorder=2)
        ax.set_xticks(range(len(scenarios)), [_scenario_name(s) for s in scenarios])
        ax.set_xlim(-0.55, len(scenarios) - 0.45)
        ax.set_xlabel("scenario")
        ax.grid(axis="y", alpha=0.3, zorder=0)
    ax_s.set_ylabel("success rate (%)")
    ax_s.set_ylim(0.0, max(105.0, ax_s.get_ylim()[1]))
    ax_s.set_title("Success rate")
    ax_t.set_ylabel("mean time to goal (s)")
    ax_t.set_ylim(bottom=0.0)
    ax_t.set_title("Time to goal (successful attempts)")
    handles = [Patch(facecolor=colors[lab], edgecolor="black", lw=0.5, label=lab) for lab in labels]
    handles.append(Line2D([], [], color="black", marker="_", ms=8, lw=1, label="95 % interval"))
    if ref:
        handles.append(Patch(facecolor="none", edgecolor="black", hatch="///", label="paper (Table 2)"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 6), fontsize=9, frameon=False)
    return _save(fig, path)


# ---------------------------------------------------------------------------------- distributions
def crowd_distributions(results: Mapping[str, Mapping[str, evaluate.Attempts]], path: str, title: str = "") -> str:
    """Per-attempt distributions of the crowd metrics, one panel per `evaluate.ATTEMPT_VALUES` entry.

    In each panel a box per scenario and policy: the quartiles, whiskers at the 5th and 95th
    percentiles (no outlier points), the median as a line and the mean (what the tables report,
    pooled per attempt here) as a white diamond. Scenarios along x, policies in their colours.
    A policy with no value for a metric (e.g. min. distance where no attempt met a pedestrian) is
    marked "n/a".

    Args:
      results: results[scenario][label] = `Attempts` of the protocol (any leading axes: pooled).
      path: output PNG path.
      title: figure title.
    Returns:
      path.
    Raises:
      ValueError: no results.
    """
    if not results:
        raise ValueError("crowd_distributions: no results given")
    scenarios = list(results)
    labels = list(dict.fromkeys(lab for s in results.values() for lab in s))
    colors = label_colors(labels)
    values = {sc: {lab: evaluate.attempt_values(a) for lab, a in rows.items()} for sc, rows in results.items()}
    n = len(evaluate.ATTEMPT_VALUES)
    fig = _figure((min(20.0, 3.2 * n + 0.5 * len(scenarios) * len(labels)), 4.2))
    axes = fig.subplots(1, n)
    slot = 0.8 / max(len(labels), 1)
    for ax, (key, name, scale) in zip(axes, evaluate.ATTEMPT_VALUES):
        for i, sc in enumerate(scenarios):
            for j, lab in enumerate(labels):
                x = i - 0.4 + slot * (j + 0.5)
                v = values[sc].get(lab, {}).get(key, np.zeros(0))
                v = v[np.isfinite(v)] * scale
                if lab not in values[sc]:
                    continue
                if not len(v):
                    ax.text(x, 0.0, "n/a", ha="center", va="bottom", fontsize=7, color="grey")
                    continue
                ax.boxplot([v], positions=[x], widths=slot * 0.8, whis=(5, 95), showfliers=False,
                           showmeans=True, patch_artist=True, manage_ticks=False,
                           boxprops=dict(facecolor=colors[lab], edgecolor="black", lw=0.6, alpha=0.85),
                           medianprops=dict(color="black", lw=1.0), whiskerprops=dict(lw=0.8),
                           capprops=dict(lw=0.8),
                           meanprops=dict(marker="D", markerfacecolor="white", markeredgecolor="black", ms=4))
        ax.set_xticks(range(len(scenarios)), [_scenario_name(s) for s in scenarios], rotation=30 if len(scenarios) > 3
                      else 0, fontsize=8)
        ax.set_xlim(-0.55, len(scenarios) - 0.45)
        ax.set_ylim(bottom=0.0)
        ax.set_title(name, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    handles = [Patch(facecolor=colors[lab], edgecolor="black", lw=0.5, label=lab) for lab in labels]
    handles.append(Line2D([], [], marker="D", mfc="white", mec="black", ls="none", label="mean"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 6), fontsize=9, frameon=False)
    fig.suptitle((title + ": " if title else "") + "per-attempt distributions (box: quartiles, whiskers: 5–95 %)",
                 fontsize=11)
    return _save(fig, path)


# ---------------------------------------------------------------------------------- trajectories
@functools.lru_cache(maxsize=32)
def _goal_fn(env: NavEnv, n_goals: int) -> Callable:
    return jax.jit(lambda key, scenario: evaluate.goal_sequence(env, key, scenario, n_goals))


@functools.lru_cache(maxsize=32)
def _follow_fn(env: NavEnv, policy_fn: Callable, steps: int) -> Callable:
    return jax.jit(lambda params, first, goals: evaluate.follow_goals(env, policy_fn, params, first, goals, steps))


def trajectories(
    env: NavEnv,
    policies: Mapping[str, tuple[Any, Callable]],
    scenario: Any,
    key: jax.Array,
    n_goals: int = 5,
    steps: int = 240,
) -> tuple[np.ndarray, dict[str, State]]:
    """Drive every policy through the same goals from the same first state (same pedestrian seed).

    The goals and first state come from one `evaluate.goal_sequence(env, key, scenario, n_goals)`;
    each policy then runs `evaluate.follow_goals` (jitted; compiled once per env, policy function
    and `steps`) for `steps` deterministic actions.

    Args:
      env: the env every policy's observation fits.
      policies: {label: (params, policy_fn)}, single-seed params, `policy_fn(params, obs (B, D))
        -> action (B, A)`.
      scenario: `ScenarioData` fitting env's capacities (e.g. `env.scenario`).
      key: PRNG key of the scene, first pose, goals and pedestrians.
      n_goals: goals in the sequence (followed in order, wrapping around).
      steps: actions per policy.
    Returns:
      (goals (n_goals, 2) numpy, {label: host (numpy) single-copy brax State stacked over
      steps + 1 states, the first included}), as `paths_and_profiles` takes them.
    Raises:
      ValueError: no policies, n_goals or steps < 1.
    """
    if not policies:
        raise ValueError("trajectories: no policies given")
    if n_goals < 1 or steps < 1:
        raise ValueError(f"n_goals={n_goals} and steps={steps} must both be >= 1")
    goals, first = _goal_fn(env, n_goals)(key, scenario)
    out = {label: jax.device_get(_follow_fn(env, fn, steps)(params, first, goals))
           for label, (params, fn) in policies.items()}
    return np.asarray(jax.device_get(goals)), out


def _path_xy(pos: np.ndarray, hit: np.ndarray, collided: np.ndarray, jump: float) -> np.ndarray:
    """Positions (T, 2) as a polyline broken by NaN rows at respawns; a collision's path ends at the
    point of impact `hit[t]` (the state itself already holds the respawned pose)."""
    pts: list[np.ndarray] = []
    nan = np.full(2, np.nan)
    for t in range(len(pos)):
        if t and collided[t]:
            pts += [hit[t], nan]
        pts.append(pos[t])
    p = np.asarray(pts)
    with np.errstate(invalid="ignore"):
        gaps = np.nonzero(np.linalg.norm(np.diff(p, axis=0), axis=-1) > jump)[0]
    return np.insert(p, gaps + 1, nan, axis=0)


def _draw_scene(ax: Axes, fr: viewer.Frame, ped_radius: float) -> None:
    """Arena bounds, static segments and discs and the first pedestrians, as `viewer.render_frame` draws them."""
    xmin, ymin, xmax, ymax = (float(v) for v in fr.bounds)
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, ls="--", lw=0.8, ec="#bbbbbb",
                           zorder=0))
    if len(fr.segments):
        ax.add_collection(LineCollection(fr.segments.reshape(-1, 2, 2), colors=_C["wall"], lw=2.5, zorder=3,
                                         capstyle="round"))
    if len(fr.circles):
        ax.add_collection(PatchCollection([Circle(c[:2], c[2]) for c in fr.circles], fc=_C["disc"], ec=_C["wall"],
                                          lw=1.0, zorder=3))
    if len(fr.ped_pos):
        ax.add_collection(PatchCollection([Circle(p, ped_radius) for p in fr.ped_pos], fc="none", ec=_PED,
                                          lw=1.2, ls="--", zorder=3))
    ax.set_xlim(xmin - 0.3, xmax + 0.3)
    ax.set_ylim(ymin - 0.3, ymax + 0.3)
    ax.set_aspect("equal")


def paths_and_profiles(env: NavEnv, goals: np.ndarray, rollouts: dict[str, State], path: str,
                       title: str = "") -> str:
    """Paths in the arena (left) and velocity profiles (right) of rollouts through the same goals (Figs. 13–15).

    Left: the first state's arena (bounds, walls, discs; pedestrians at t = 0 as dashed circles),
    the goals numbered in order, each label's path in its colour (broken where the robot respawned:
    at a collision, or any jump over 4 · v_max · dt), a red x where it collided and a dot in its
    colour where it reached a goal. In a randomised scenario a respawn may draw a new layout, which
    is not shown. Right: world-frame vx, vy (m/s) and ω (rad/s) over time (s = step · dt), each
    value held over the control period that executed it.

    Args:
      env: the env the rollouts ran in (its params: dt, v_max, omega_max, radii).
      goals: (n, 2) goals in order, as `trajectories` returns them.
      rollouts: {label: single-copy State stacked over T + 1 steps} (from `trajectories`).
      path: output PNG path.
      title: figure title.
    Returns:
      path.
    Raises:
      ValueError: no rollouts, or a rollout that is not a stacked single-copy state.
    """
    if not rollouts:
        raise ValueError("paths_and_profiles: no rollouts given")
    p = env.params
    labels = list(rollouts)
    colors = label_colors(labels)
    goals = np.asarray(goals, float).reshape(-1, 2)
    fig = _figure((13.0, 6.5))
    gs = fig.add_gridspec(3, 2, width_ratios=(1.1, 1.0))
    ax = fig.add_subplot(gs[:, 0])
    prof = [fig.add_subplot(gs[0, 1])]
    prof += [fig.add_subplot(gs[i, 1], sharex=prof[0]) for i in (1, 2)]

    first = jax.tree.map(lambda x: np.asarray(x)[0], rollouts[labels[0]])
    _draw_scene(ax, viewer.to_frame(first), p.ped_radius)
    for i, g in enumerate(goals):
        ax.add_patch(Circle(g, p.goal_radius, fill=False, ls="--", ec=_GOAL_EDGE, lw=0.8, zorder=4))
        ax.plot(*g, marker="*", ms=16, color=_GOAL, mec=_GOAL_EDGE, ls="none", zorder=5)
        ax.annotate(str(i + 1), g, xytext=(7, 7), textcoords="offset points", fontsize=11, fontweight="bold",
                    color="black", zorder=9)
    start = np.asarray(first.pipeline_state.pose[:2])
    ax.plot(*start, marker="s", ms=9, mfc="white", mec="black", ls="none", zorder=8)

    jump = 4.0 * p.v_max * p.dt
    limits = (p.v_max, p.v_max, p.omega_max)
    for label in labels:
        st = rollouts[label]
        pose = np.asarray(st.pipeline_state.pose)
        if pose.ndim != 2 or pose.shape[-1] != 3:
            raise ValueError(f"rollout {label!r}: expected a stacked single-copy state (pose (T, 3)), got {pose.shape}")
        m = {k: np.asarray(v) > 0 for k, v in st.metrics.items()}
        collided = m["static_collisions"] | m["ped_collisions"]
        hit = np.asarray(env.achieved_goal(np.asarray(st.info["last_obs"])))  # Pose before any auto-reset.
        c = colors[label]
        xy = _path_xy(pose[:, :2], hit, collided, jump)
        ax.plot(xy[:, 0], xy[:, 1], color=c, lw=1.8, zorder=6)
        ax.scatter(hit[m["goals"], 0], hit[m["goals"], 1], s=40, color=c, edgecolors="black", lw=0.8, zorder=7)
        ax.scatter(hit[collided, 0], hit[collided, 1], s=70, marker="x", color=_C["crash"], lw=2.2, zorder=8)
        t = np.arange(len(pose)) * p.dt
        twist = np.asarray(st.pipeline_state.twist)
        for k, a in enumerate(prof):
            a.plot(t, twist[:, k], color=c, lw=1.4, drawstyle="steps-pre")

    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Paths")
    for a, name, lim in zip(prof, ("$v_x$ (m/s)", "$v_y$ (m/s)", "ω (rad/s)"), limits):
        a.axhline(0.0, color="#999999", lw=0.6)
        a.set_ylim(-1.1 * lim, 1.1 * lim)
        a.set_ylabel(name)
        a.grid(alpha=0.3)
    for a in prof[:2]:
        a.tick_params(labelbottom=False)
    prof[0].set_title("Velocity profiles (world frame)")
    prof[-1].set_xlabel("time (s)")
    handles = [Line2D([], [], color=colors[k], lw=2, label=k) for k in labels]
    handles += [Line2D([], [], marker="s", ms=8, mfc="white", mec="black", ls="none", label="start"),
                Line2D([], [], marker="*", ms=13, color=_GOAL, mec=_GOAL_EDGE, ls="none", label="goal (in order)"),
                Line2D([], [], marker="o", ms=7, mfc="#bbbbbb", mec="black", ls="none", label="goal reached"),
                Line2D([], [], marker="x", ms=8, mew=2, color=_C["crash"], ls="none", label="collision (respawn)")]
    if len(viewer.to_frame(first).ped_pos):
        handles.append(Line2D([], [], marker="o", ms=9, mfc="none", mec=_PED, ls="none",
                              label="pedestrian at t = 0"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 8), fontsize=9, frameon=False)
    if title:
        fig.suptitle(title, fontsize=12)
    return _save(fig, path)


# ---------------------------------------------------------------------------------- GIFs of saved runs
def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_") or "policy"


def policy_gifs(runs: dict[str, str], scenarios: list[str], out_dir: str, seed: int = 0,
                steps: int = 200, progress: bool = True) -> list[str]:
    """A GIF per policy and one paths figure per scenario, every policy through the same goals.

    Each label's policy is loaded once (`load_policy`; seed 0 of a multi-seed run). One env,
    shared by all scenarios, is built from the first run's env options; a run trained with other
    env options (e.g. lidar_history or safety_filter, which change the observation or the executed
    action) gets its own env built the same way from its config. All use the same key
    `PRNGKey(seed)`, so scene, first pose, goals and pedestrian seed agree whenever the options do
    not change how they are sampled (a warning says when the goals differ; the first env's are drawn).

    Writes `<out_dir>/<scenario>/<label>.gif` (the label with characters other than letters, digits,
    ".", "_" and "-" replaced by "_") and `<out_dir>/<scenario>/paths.png`.

    Args:
      runs: {label: run directory or policy folder}.
      scenarios: preset names or YAML paths.
      out_dir: output folder.
      seed: key of the scenes, goals and pedestrians.
      steps: actions per rollout (GIFs have steps + 1 frames).
      progress: a progress bar over the rollouts, GIFs and figures.
    Returns:
      The written paths, scenario by scenario: each label's GIF, then paths.png.
    Raises:
      ValueError: no runs or scenarios; a run without a policy.
    """
    import otd3_jax.env
    from otd3_jax.learner.config import deployed, env_kwargs
    from otd3_jax.learner.run import load_policy

    if not runs or not scenarios:
        raise ValueError("policy_gifs: need at least one run and one scenario")
    policies: dict[str, tuple[Any, Callable]] = {}
    envs: list[tuple[dict[str, Any], NavEnv, list[str]]] = []  # (env options, env, labels using it)
    for label, run_dir in runs.items():
        params, cfg, fn = load_policy(run_dir)
        if cfg.num_seeds > 1:
            params = jax.tree.map(lambda x: x[0], params)
        policies[label] = (params, fn)
        kw = env_kwargs(deployed(cfg))
        group = next((g for g in envs if g[0] == kw), None)
        if group is None:
            group = (kw, otd3_jax.env.make(scenarios[0], share_with=tuple(scenarios), **kw), [])
            envs.append(group)
        group[2].append(label)
    env_of = {label: env for _, env, labels in envs for label in labels}
    slugs: dict[str, str] = {}
    for label in runs:
        s = _slug(label)
        slugs[label] = s if s not in slugs.values() else f"{s}_{len(slugs)}"

    from tqdm import tqdm

    key = jax.random.PRNGKey(seed)
    written: list[str] = []
    bar = tqdm(total=len(scenarios) * (len(envs) + len(runs) + 1), desc="GIFs", unit="file", disable=not progress,
               dynamic_ncols=True)
    for name in scenarios:
        scen = _scenario_name(name)
        folder = os.path.join(out_dir, scen)
        os.makedirs(folder, exist_ok=True)
        goals, rollouts = None, {}
        for _, env, labels in envs:
            data = env.scenario_data(name)
            bar.set_postfix_str(f"{scen}: rolling out {', '.join(labels)}")
            g, rs = trajectories(env, {lab: policies[lab] for lab in labels}, data, key, steps=steps)
            bar.update(1)
            if goals is None:
                goals = g
            elif g.shape != goals.shape or not np.allclose(g, goals, atol=1e-5):
                warnings.warn(f"{scen}: the runs' env options draw different goals; paths.png shows the first run's",
                              stacklevel=2)
            rollouts.update(rs)
        for label in runs:
            gif = os.path.join(folder, f"{slugs[label]}.gif")
            bar.set_postfix_str(f"{scen}: drawing {label}")
            viewer.save_gif(rollouts[label], env_of[label].params, gif)
            written.append(gif)
            bar.update(1)
        written.append(paths_and_profiles(envs[0][1], goals, {lab: rollouts[lab] for lab in runs},
                                          os.path.join(folder, "paths.png"),
                                          title=f"{scen}: {len(goals)} goals in order, {steps} steps, seed {seed}"))
        bar.update(1)
    bar.close()
    return written


__all__ = ["label_colors", "training_curves", "comparison_bars", "crowd_distributions", "trajectories", "paths_and_profiles",
           "policy_gifs"]


# ---------------------------------------------------------------------------------- layouts
def layout_sheet(specs: Sequence, path: str, cols: int = 4) -> str:
    """A contact sheet of fixed layouts (`ScenarioSpec`s): walls, discs, boxes, and the pedestrian
    count, model and speed range in each title. Returns the path written."""
    from matplotlib.patches import Circle, Rectangle

    rows = -(-len(specs) // cols)
    fig = _figure((2.6 * cols, 2.8 * rows))
    for i, s in enumerate(specs):
        ax = fig.add_subplot(rows, cols, i + 1)
        for x0, y0, x1, y1 in s.walls:
            ax.plot([x0, x1], [y0, y1], color="0.15", lw=2.0, solid_capstyle="butt")
        for x, y, r in s.discs:
            ax.add_patch(Circle((x, y), r, color="0.45"))
        for cx, cy, w, h in s.boxes:
            ax.add_patch(Rectangle((cx - w / 2, cy - h / 2), w, h, color="0.45"))
        model = "social force" if s.ped_model == "social_force" else "random walk"
        ax.set_title(f"{s.name}\n{s.num_peds} ped., {model}, {s.ped_speed[0]:.2f}-{s.ped_speed[1]:.2f} m/s",
                     fontsize=7)
        ax.set_xlim(-0.1, s.arena[0] + 0.1)
        ax.set_ylim(-0.1, s.arena[1] + 0.1)
        ax.set_aspect("equal")
        ax.set_axis_off()
    return _save(fig, path)
