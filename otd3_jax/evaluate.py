"""The evaluation protocol of docs/method.md §4: consecutive targets with a deterministic policy, and its tables.

One robot per env copy attempts `targets` consecutive goals; an attempt ends on arrival (success),
on a collision (a failure, split into static and pedestrian; the robot respawns and goes on with the
next target) or at the time limit (a time-out, also a failure). Every copy runs until it has
finished its `targets` attempts, all copies in one compiled `lax.while_loop`.

Per attempt the protocol records (`Attempts`, each (copies, targets)): the outcome, the actions
taken, the path length, the straight-line start-to-goal distance, Σ|Δv| and Σ|Δω| between
consecutive executed twists, and Σ|wheel speed|·dt; and the crowd-navigation measurements of
CrowdNav and the social-navigation literature (`crowd_step`, definitions in docs/metrics.md): actions
taken with a pedestrian within DISCOMFORT_DIST (discomfort) or PERSONAL_SPACE (intrusion) of the
robot, edge to edge; the attempt's smallest edge-to-edge distance; stalled actions (the robot moved
less than STALL_SPEED · dt); and Σ|Δcourse|, the turning of the direction of travel (path
irregularity = Σ|Δcourse| / path length). None of them changes an action or an outcome. It also
counts the actions the safety filter replaced and (with "evade") those whose unsafe twist it kept as
the best candidate: every table states the filter's share beside the outcomes. `summarize` turns the
record into the table's metrics, each pooled over the row's attempts with a 95 % interval that counts
both training-seed and episode sampling (docs/benchmark.md); `paired_difference` compares two records
of the same episodes; `attempt_values` gives the per-attempt values behind them (the figures'
distributions).

    protocol = make_protocol(env, policy, targets=100, copies=16)
    attempts = protocol(params, jax.random.PRNGKey(0), env.scenario)   # jitted; vmap it over seeds
    table = summarize(attempts, dt=env.params.dt)                      # {metric: (mean, half-width)}
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.env import observation

OUTCOMES = ("success", "static_collision", "ped_collision", "timeout")

# (key, column title, format) in table order. Rates are fractions of attempts; the time, actions,
# path and energy columns average over successful attempts only.
METRICS = (
    ("success_rate", "success %", "pct"),
    ("static_collision_rate", "static coll. %", "pct"),
    ("ped_collision_rate", "ped. coll. %", "pct"),
    ("timeout_rate", "time-out %", "pct"),
    # The safety filter: shares of the actions of finished attempts (the network's own action executed
    # on the rest; docs/method.md D12).
    ("override_rate", "override_rate %", "pct"),
    ("unsafe_kept_rate", "unsafe_kept_rate %", "pct"),
    ("time_to_goal_s", "time to goal s", "f2"),
    ("actions_per_goal", "actions / goal", "f1"),
    ("path_ratio", "path / straight", "f3"),
    ("smooth_dv", "|Δv| m/s per action", "f4"),
    ("smooth_dw", "|Δω| rad/s per action", "f4"),
    ("energy_per_m", "Σ|wheel|·dt rad/m", "f2"),
    # Crowd navigation (docs/metrics.md); rates are fractions of the actions of finished attempts.
    ("discomfort_rate", "discomfort %", "pct"),
    ("intrusion_rate", "intrusion %", "pct"),
    ("min_ped_dist_m", "min ped. dist. m", "f2"),
    ("stalled_rate", "stalled %", "pct"),
    ("stalled_s", "stalled s / attempt", "f1"),
    ("path_irregularity", "irregularity rad/m", "f2"),
)

# Edge-to-edge distances (m) between the robot's disc and a pedestrian's (robot_radius, ped_radius).
DISCOMFORT_DIST = 0.2  # CrowdNav's discomfort distance ("danger" frequency).
PERSONAL_SPACE = 0.5  # A personal-space intrusion.
STALL_SPEED = 0.05  # m/s: an action that moved the robot less than STALL_SPEED * dt is stalled (10 % of v_max).


class Attempts(NamedTuple):
    """What the protocol records per target attempt; every field (..., copies, targets)."""

    outcome: jax.Array  # int32 index into OUTCOMES; -1 if the step budget ran out first.
    actions: jax.Array  # int32 actions taken.
    path_length: jax.Array  # m travelled.
    distance: jax.Array  # m, straight line from the attempt's start to its goal (d0).
    abs_dv: jax.Array  # Σ |Δ(vx, vy)| over the attempt's actions, m/s.
    abs_dw: jax.Array  # Σ |Δω|, rad/s.
    wheel_travel: jax.Array  # Σ_i Σ_t |wheel speed_i| · dt, rad.
    # Crowd navigation (`crowd_step`); None in records made before them (their metrics are then NaN).
    discomfort: jax.Array | None = None  # int32 actions with a pedestrian within DISCOMFORT_DIST.
    intrusions: jax.Array | None = None  # int32 actions with a pedestrian within PERSONAL_SPACE.
    min_ped_gap: jax.Array | None = None  # m, smallest edge-to-edge distance (inf: no pedestrian).
    stalled: jax.Array | None = None  # int32 actions that moved less than STALL_SPEED * dt.
    turning: jax.Array | None = None  # Σ |Δcourse|, rad, between consecutive moving actions.
    # The safety filter's share (env metrics "overrides", "unsafe_kept"); None in records made before them.
    overrides: jax.Array | None = None  # int32 actions the filter replaced by another twist.
    unsafe_kept: jax.Array | None = None  # int32 actions whose unsafe twist the "evade" filter kept as the best.


def _outcome(metrics: dict) -> jax.Array:
    """Index into OUTCOMES of a step's episode end (meaningful where the episode ended)."""
    return jnp.select([metrics["goals"] > 0, metrics["static_collisions"] > 0, metrics["ped_collisions"] > 0],
                      [0, 1, 2], 3).astype(jnp.int32)


def _motion(prev_obs: jax.Array, next_obs: jax.Array, params) -> tuple[jax.Array, ...]:
    """(step length m, |Δv| m/s, |Δω| rad/s, Σ|wheel|·dt rad) of one transition; obs (..., D)."""
    a, b = observation.decode(prev_obs, params), observation.decode(next_obs, params)
    return (jnp.linalg.norm(b["position"] - a["position"], axis=-1),
            jnp.linalg.norm(b["velocity"] - a["velocity"], axis=-1),
            jnp.abs(b["omega"] - a["omega"]),
            jnp.sum(jnp.abs(b["wheels"]), axis=-1) * params.dt)


def ped_gap(position: jax.Array, peds, params) -> jax.Array:
    """Edge-to-edge distance (m) from robot discs at `position` (..., 2) to the nearest pedestrian
    disc of `peds` (fields (..., P, ...)): |centre gap| - robot_radius - ped_radius; inf without any. (...)"""
    d = jnp.linalg.norm(peds.pos - position[..., None, :], axis=-1) - params.robot_radius - params.ped_radius
    return jnp.min(jnp.where(peds.mask, d, jnp.inf), axis=-1, initial=jnp.inf)


def crowd_step(before, after, prev_dir: jax.Array, params) -> tuple[jax.Array, ...]:
    """The crowd measurements of one batch of transitions `before` -> `after` (brax States, (copies, ...)).

    The gap is measured after the action (the pose and pedestrians at the end of the control period,
    before any auto-reset). Where the step collided the post-step state is a respawn: a pedestrian
    collision then counts as gap 0 (contact), a static one keeps the gap of the state it acted in.
    The course is the direction of the step's displacement; a turn is counted between two consecutive
    actions of an attempt that both moved at least STALL_SPEED * dt (`prev_dir` (copies, 2): the last
    such unit displacement of the attempt, zeros for none).

    Returns:
      (gap m, stalled bool, turn rad, this step's unit displacement or zeros), each (copies,) or (copies, 2).
    """
    pre = ped_gap(before.pipeline_state.pose[..., :2], before.pipeline_state.peds, params)
    post = ped_gap(after.pipeline_state.pose[..., :2], after.pipeline_state.peds, params)
    m = after.metrics
    gap = jnp.where(m["ped_collisions"] > 0, 0.0, jnp.where(m["static_collisions"] > 0, pre, post))
    step = observation.achieved_goal(after.info["last_obs"]) - observation.achieved_goal(before.obs)
    length = jnp.linalg.norm(step, axis=-1)
    moved = length >= STALL_SPEED * params.dt
    unit = jnp.where(moved[..., None], step / jnp.maximum(length, 1e-9)[..., None], 0.0)
    cross = prev_dir[..., 0] * unit[..., 1] - prev_dir[..., 1] * unit[..., 0]
    dot = jnp.sum(prev_dir * unit, axis=-1)
    has_prev = jnp.any(prev_dir != 0.0, axis=-1)
    turn = jnp.where(moved & has_prev, jnp.abs(jnp.arctan2(cross, dot)), 0.0)
    return jnp.maximum(gap, 0.0), ~moved, turn, jnp.where(moved[..., None], unit, prev_dir)


def make_protocol(env, policy: Callable, targets: int = 100, copies: int = 16,
                  max_steps: int | None = None) -> Callable:
    """The jitted protocol `(params, key, scenario) -> Attempts` for one of our envs.

    See `protocol_rollout` for the arguments; this keeps only its Attempts.
    """
    rollout = protocol_rollout(env, policy, targets, copies, max_steps)
    return jax.jit(lambda params, key, scenario: rollout(params, key, scenario)[0])


def protocol_rollout(env, policy: Callable, targets: int = 100, copies: int = 16,
                     max_steps: int | None = None) -> Callable:
    """The protocol as a traceable `(params, key, scenario) -> (Attempts, reward sum, steps)`.

    The reward sum () is over every copy's steps, `steps` () the loop's steps (the in-training
    evaluation reports the mean reward per copy-step beside the rates).

    Args:
      env: an `otd3_jax.env.NavEnv`; `scenario` is a `ScenarioData` that fits its capacities, shared
        by every copy, or per copy (leading axis `copies`, `env.scenario_batch`).
      policy: `policy(params, obs (copies, D)) -> action (copies, A)`, deterministic.
      targets: consecutive targets per copy; copies: env copies (independent robots).
      max_steps: step budget (default: enough for every attempt to time out, so every attempt ends).
    Raises:
      ValueError: targets or copies < 1, max_steps < 1.
    """
    if targets < 1 or copies < 1:
        raise ValueError(f"targets={targets} and copies={copies} must both be >= 1")
    budget = targets * env.params.episode_steps if max_steps is None else max_steps
    if budget < 1:
        raise ValueError(f"max_steps={max_steps} must be >= 1")
    p = env.params
    zf = jnp.zeros((copies, targets), jnp.float32)
    zi = jnp.zeros((copies, targets), jnp.int32)

    def record(rec: Attempts, idx, ended, values: tuple) -> Attempts:
        """Write `values` (copies,) into slot idx of each copy whose attempt ended."""
        hot = (jnp.arange(targets)[None, :] == idx[:, None]) & ended[:, None]  # (copies, targets)
        return Attempts(*(jnp.where(hot, v[:, None].astype(r.dtype), r) for r, v in zip(rec, values)))

    def protocol(params, key: jax.Array, scenario) -> tuple[Attempts, jax.Array, jax.Array]:
        keys = jax.random.split(key, copies)
        if scenario.num_peds.ndim:  # Per-copy data (copies, ...), e.g. env.scenario_batch of a layout list.
            st = jax.vmap(env.reset_with)(keys, scenario)
        else:
            st = jax.vmap(lambda k: env.reset_with(k, scenario))(keys)
        # actions, path, |dv|, |dw|, wheel travel, discomfort, intrusions, stalled, turning, min gap,
        # overrides, unsafe kept.
        acc = jnp.zeros((copies, 12), jnp.float32).at[:, 9].set(jnp.inf)
        rec = Attempts(zi - 1, zi, zf, zf, zf, zf, zf, zi, zi, zf + jnp.inf, zi, zf, zi, zi)
        prev_dir = jnp.zeros((copies, 2), jnp.float32)
        carry = (st, acc, prev_dir, rec, jnp.zeros(copies, jnp.int32), jnp.zeros((), jnp.int32),
                 jnp.zeros((), jnp.float32))

        def cond(c):
            return jnp.any(c[4] < targets) & (c[5] < budget)

        def body(c):
            st, acc, prev_dir, rec, idx, n, reward = c
            nst = env.step_batch(st, policy(params, st.obs))
            step_len, dv, dw, wheel = _motion(st.obs, nst.info["last_obs"], p)
            # MEASURE (after the step; nothing here feeds back into the rollout)
            gap, stalled, turn, prev_dir = crowd_step(st, nst, prev_dir, p)
            fl = lambda x: x.astype(jnp.float32)  # noqa: E731
            acc = acc + jnp.stack([jnp.ones_like(dv), step_len, dv, dw, wheel, fl(gap < DISCOMFORT_DIST),
                                   fl(gap < PERSONAL_SPACE), fl(stalled), turn, jnp.zeros_like(dv),
                                   nst.metrics["overrides"], nst.metrics["unsafe_kept"]], -1)
            acc = acc.at[:, 9].min(gap)
            ended = (nst.done > 0) & (idx < targets)
            rec = record(rec, idx, ended, (_outcome(nst.metrics), acc[:, 0], acc[:, 1], st.info["d0"],
                                           acc[:, 2], acc[:, 3], acc[:, 4], acc[:, 5], acc[:, 6], acc[:, 9],
                                           acc[:, 7], acc[:, 8], acc[:, 10], acc[:, 11]))
            done = (nst.done > 0)[:, None]
            acc = jnp.where(done, jnp.zeros_like(acc).at[:, 9].set(jnp.inf), acc)
            prev_dir = jnp.where(done, 0.0, prev_dir)
            return nst, acc, prev_dir, rec, idx + ended, n + 1, reward + jnp.sum(nst.reward)

        out = jax.lax.while_loop(cond, body, carry)
        return out[3], out[6], out[5]

    return protocol


def attempt_rates(attempts: Attempts) -> dict[str, jax.Array]:
    """Outcome rates () over all attempts, traceable (the in-training evaluation's), and the safety
    filter's override_rate and unsafe_kept_rate (shares of the finished attempts' actions).

    An attempt the step budget cut short (outcome -1) counts as a time-out, so a short budget
    understates success rather than overstating it; with the protocol's default budget every
    attempt ends and these are `unit_metrics`' rates pooled over copies.
    """
    o = attempts.outcome
    n = o.size
    rates = {f"{name}_rate": jnp.sum(o == i) / n for i, name in enumerate(OUTCOMES)}
    rates["timeout_rate"] = rates["timeout_rate"] + jnp.sum(o < 0) / n
    if attempts.overrides is not None:  # Shares of the finished attempts' actions, as in the tables.
        steps = jnp.maximum(jnp.sum(jnp.where(o >= 0, attempts.actions, 0)), 1)
        rates["override_rate"] = jnp.sum(jnp.where(o >= 0, attempts.overrides, 0)) / steps
        rates["unsafe_kept_rate"] = jnp.sum(jnp.where(o >= 0, attempts.unsafe_kept, 0)) / steps
    return rates


def check_hint_follower(path_hint: bool, action_mode: str) -> None:
    """ValueError unless env options with this path_hint and action_mode can run `hint_follower`."""
    if not path_hint or action_mode != "omni":
        raise ValueError(f"the hint follower needs path_hint=True (got {path_hint}) and action_mode='omni' "
                         f"(got {action_mode!r})")


def hint_follower(env) -> Callable:
    """A scripted policy for an env with the path hint (omni actions): drive at full speed towards the
    hint's waypoint, no rotation. `policy(params, obs (..., D)) -> action (..., 3)`; params unused.

    The planner alone, without learning: how far following the hint gets, with the env's safety filter.
    Raises ValueError for an env without path_hint or with another action mode.
    """
    check_hint_follower(env.params.path_hint, env.params.action_mode)
    layout = env.layout

    def policy(params, obs):
        return observation.hint_action(obs, layout)

    return policy


SCRIPTED = ("hint", "dwa")  # Policies without learning: the hint follower, the DWA baseline (`otd3_jax.dwa`).


def check_scripted(name: str, path_hint: bool, action_mode: str) -> None:
    """ValueError unless env options with this path_hint and action_mode can run the scripted policy `name`."""
    from otd3_jax.dwa import check_dwa

    if name not in SCRIPTED:
        raise ValueError(f"scripted policy {name!r} is unknown: must be one of {SCRIPTED}")
    if name == "hint":
        check_hint_follower(path_hint, action_mode)
    else:
        check_dwa(action_mode)


def scripted_policy(env, name: str) -> Callable:
    """The scripted policy `name` (see SCRIPTED) for env: `policy(params, obs) -> action`, params unused."""
    from otd3_jax.dwa import make_dwa

    check_scripted(name, env.params.path_hint, env.params.action_mode)
    return hint_follower(env) if name == "hint" else make_dwa(env)


def runtime_inputs(env_cfg, policy: str = "trained") -> str:
    """What a stack reads at run time (docs/method.md D12-D13), for the "uses at run time" column.

    Args:
      env_cfg: the env options it runs under (`EnvConfig`: path_hint, safety_filter, safety_source).
      policy: "trained" (the network), or a scripted policy of SCRIPTED.
    """
    used = ["lidar", "odometry"]
    if env_cfg.path_hint or policy == "hint":
        used.append("static map (path hint)")
    if env_cfg.safety_filter:
        if env_cfg.safety_source == "scan":
            used.append("scan history (scan filter)")
        else:
            used.append("true pedestrian state and static map (oracle filter)")
    return ", ".join(used)


# ---------------------------------------------------------------------------------- statistics
# Every interval of every table, and every paired comparison, comes from one computation
# (docs/benchmark.md "Intervals"): each metric is a ratio of sums over attempts, pooled over every
# attempt of a row; its sampling variance is that of the linearised ratio over the row's crossed
# design, training seeds x episode clusters (a copy of a fixed scenario; a layout of a layout list,
# its evaluation seeds pooled). Learned and scripted rows alike: a script has one "seed".


def t_quantile(df: float, level: float = 0.95) -> float:
    """Two-sided Student-t quantile (inf df: the normal's)."""
    from scipy.stats import t

    return float(t.ppf(0.5 + level / 2.0, df))


def t_interval(values: np.ndarray) -> tuple[float, float]:
    """(mean, 95 % half-width) of independent values (NaNs dropped); half-width NaN for n < 2."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), float(t_quantile(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _host(a: Attempts) -> Attempts:
    """Fields as numpy arrays (None kept: a record without the crowd or filter measurements)."""
    return Attempts(*(None if x is None else np.asarray(x) for x in a))


def unit_sums(a: Attempts, dt: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every metric of `METRICS` as (numerator, denominator) sums per unit: fields (..., attempts) -> (...,).

    A metric is numerator / denominator, for one unit or pooled over many. Rates divide by finished
    attempts; time, actions, path ratio and energy use successful ones; the filter's and the crowd
    metrics (docs/metrics.md) use every finished attempt: override_rate, unsafe_kept_rate, discomfort,
    intrusion and stalled rates are shares of their actions, stalled_s stalled seconds per attempt,
    path_irregularity Σ|Δcourse| / Σ path length, min_ped_dist_m the mean of the attempts' smallest
    edge-to-edge distance over attempts that had a pedestrian. A record without a measurement gives
    zero denominators (NaN metrics).
    """
    a = _host(a)
    f = lambda x: np.asarray(x, np.float64).sum(-1)  # noqa: E731
    done = a.outcome >= 0
    ok = a.outcome == 0
    n, n_ok, steps = f(done), f(ok), f(a.actions * done)
    out = {f"{name}_rate": (f(a.outcome == i), n) for i, name in enumerate(OUTCOMES)}
    out["time_to_goal_s"] = (f(a.actions * ok) * dt, n_ok)
    out["actions_per_goal"] = (f(a.actions * ok), n_ok)
    out["path_ratio"] = (f(np.where(ok, _ratio(a.path_length, a.distance), 0.0)), n_ok)
    out["smooth_dv"] = (f(a.abs_dv * done), steps)
    out["smooth_dw"] = (f(a.abs_dw * done), steps)
    out["energy_per_m"] = (f(a.wheel_travel * ok), f(a.distance * ok))
    zero = np.zeros(n.shape)
    if a.overrides is None:
        out |= {k: (zero, zero) for k in ("override_rate", "unsafe_kept_rate")}
    else:
        out["override_rate"] = (f(a.overrides * done), steps)
        out["unsafe_kept_rate"] = (f(a.unsafe_kept * done), steps)
    if a.discomfort is None:
        return out | {k: (zero, zero) for k in ("discomfort_rate", "intrusion_rate", "min_ped_dist_m", "stalled_rate",
                                               "stalled_s", "path_irregularity")}
    out["discomfort_rate"] = (f(a.discomfort * done), steps)
    out["intrusion_rate"] = (f(a.intrusions * done), steps)
    seen = done & np.isfinite(a.min_ped_gap)
    out["min_ped_dist_m"] = (f(np.where(seen, a.min_ped_gap, 0.0)), f(seen))
    out["stalled_rate"] = (f(a.stalled * done), steps)
    out["stalled_s"] = (f(a.stalled * done) * dt, n)
    out["path_irregularity"] = (f(a.turning * done), f(a.path_length * done))
    return out


def unit_metrics(a: Attempts, dt: float) -> dict[str, np.ndarray]:
    """Every metric of `METRICS` for each unit; fields (units, attempts) -> {key: (units,)} (see `unit_sums`)."""
    return {k: _ratio(num, den) for k, (num, den) in unit_sums(a, dt).items()}


def _cells(a: Attempts, clusters: np.ndarray | None) -> Attempts:
    """`a` as (seeds, copies, attempts): a (copies, attempts) record is one seed."""
    a = _host(a)
    if a.outcome.ndim == 2:
        a = Attempts(*(None if x is None else x[None] for x in a))
    elif a.outcome.ndim != 3:
        raise ValueError(f"attempts must be (copies, targets) or (seeds, copies, targets), got {a.outcome.shape}")
    if clusters is not None and np.shape(clusters) != a.outcome.shape[1:2]:
        raise ValueError(f"clusters {np.shape(clusters)} must give one cluster per copy ({a.outcome.shape[1]})")
    return a


def _cluster_sums(x: np.ndarray, clusters: np.ndarray | None) -> np.ndarray:
    """(seeds, copies) sums -> (seeds, clusters): copies of one cluster (e.g. a layout) added up."""
    if clusters is None:
        return x
    ids, inv = np.unique(np.asarray(clusters), return_inverse=True)
    out = np.zeros((x.shape[0], ids.size))
    np.add.at(out, (slice(None), inv), x)
    return out


def _linearised(num: np.ndarray, den: np.ndarray) -> tuple[float, np.ndarray | None]:
    """The pooled ratio R = Σnum / Σden of (seeds, clusters) cells, and each cell's linearised value
    (num - R·den) / mean(den), whose mean is R's first-order error (the delta method); None when Σden = 0."""
    total = den.sum()
    if total <= 0:
        return math.nan, None
    r = num.sum() / total
    return float(r), (num - r * den) / (total / den.size)


def _seed_term(z: np.ndarray) -> tuple[float, float]:
    """(variance, df) the training seeds add to the mean of z (seeds, clusters): the spread of the seed
    means (which also holds each seed's episode noise once more: conservative); nothing with one seed."""
    s = z.shape[0]
    return (z.mean(1).var(ddof=1) / s, s - 1) if s > 1 else (0.0, math.inf)


def _cluster_term(means: np.ndarray) -> tuple[float, float]:
    """(variance, df) of the mean of per-cluster values (K,) (cluster means over seeds, or their paired differences)."""
    k = means.size
    return (means.var(ddof=1) / k, k - 1) if k > 1 else (0.0, math.inf)


def _half_width(terms: list[tuple[float, float]], level: float = 0.95) -> tuple[float, float, float]:
    """(half-width, standard error, df) for a sum of independent variance terms (v, df).

    The half-width adds each term's own Student-t half-width in quadrature, so a term estimated from
    3 training seeds keeps its 2 df (Welch-Satterthwaite's pooled df comes out liberal when such a term
    happens to be estimated small: 91 % coverage measured, tests/test_evaluate.py). `df` is the
    Student-t whose quantile is the half-width's multiplier, so that p < 1 − level exactly when the
    interval excludes 0 (inf: the normal's).
    """
    v = sum(t for t, _ in terms)
    if v <= 0:
        return 0.0, 0.0, math.inf
    half = math.sqrt(sum(t_quantile(d, level) ** 2 * t for t, d in terms if t > 0))
    return half, math.sqrt(v), _df_of_multiplier(half / math.sqrt(v), level)


def _df_of_multiplier(m: float, level: float) -> float:
    """The df whose two-sided Student-t quantile at `level` is m (inf when m is at most the normal's)."""
    from scipy.optimize import brentq

    if m <= t_quantile(math.inf, level) * (1 + 1e-12):
        return math.inf
    return float(np.exp(brentq(lambda ld: t_quantile(float(np.exp(ld)), level) - m, np.log(0.05), np.log(1e7))))


def ratio_interval(num: np.ndarray, den: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """(pooled ratio, 95 % half-width) of a ratio metric from (seeds, clusters) sums: the training seeds'
    and the clusters' (episodes') sampling both counted; half-width NaN with a single cell."""
    r, z = _linearised(num, den)
    if z is None:
        return math.nan, math.nan
    if z.size < 2:
        return r, math.nan
    return r, _half_width([_seed_term(z), _cluster_term(z.mean(0))], level)[0]


def summarize(attempts: Attempts, dt: float, clusters: np.ndarray | None = None) -> dict[str, tuple[float, float]]:
    """{metric: (value, 95 % half-width)}: each metric pooled over every finished attempt of the record.

    `attempts` fields are (copies, targets) (a scripted policy, or one training seed) or (seeds,
    copies, targets) (training seeds evaluated on the same copies: common random numbers). The interval
    counts both the training seeds and the episodes: the copies, or the clusters they belong to
    (`clusters` (copies,) ids, e.g. the layout of each copy of a layout list); see `ratio_interval`.
    """
    a = _cells(attempts, clusters)
    return {k: ratio_interval(_cluster_sums(num, clusters), _cluster_sums(den, clusters))
            for k, (num, den) in unit_sums(a, dt).items()}


class Difference(NamedTuple):
    """A paired difference a − b of one metric (`paired_difference`)."""

    a: float
    b: float
    diff: float
    half: float  # 95 % half-width.
    p: float  # Two-sided p-value of diff = 0 (Student-t, Welch-Satterthwaite df).
    df: float


def paired_difference(a: Attempts, b: Attempts, dt: float, metric: str = "success_rate",
                      clusters: np.ndarray | None = None, same_seeds: bool = False,
                      level: float = 0.95) -> Difference:
    """The difference of `metric` between two records of the same episodes, paired on their clusters.

    `a`, `b`: (copies, targets) or (seeds, copies, targets) records with the same copies (the same
    evaluation seeds, copy keys and counts: `experiments.benchmark` of one split). The clusters are
    shared, so the variance of a − b counts the spread of the per-cluster differences of the
    linearised values, where what the two share (scene, pedestrians' draws, first goals) cancels.
    Each side's training seeds are its own (independent, a seed term each), unless `same_seeds`: the
    same trained networks under two stacks (e.g. filter on and off), then paired seed by seed too.
    """
    ca, cb = _cells(a, clusters), _cells(b, clusters)
    if ca.outcome.shape[1:] != cb.outcome.shape[1:]:
        raise ValueError(f"records of different episodes cannot be paired: copies x targets {ca.outcome.shape[1:]} "
                         f"!= {cb.outcome.shape[1:]}")
    (na, da), (nb, db) = unit_sums(ca, dt)[metric], unit_sums(cb, dt)[metric]
    ra, za = _linearised(_cluster_sums(na, clusters), _cluster_sums(da, clusters))
    rb, zb = _linearised(_cluster_sums(nb, clusters), _cluster_sums(db, clusters))
    if za is None or zb is None:
        return Difference(ra, rb, math.nan, math.nan, math.nan, math.nan)
    if same_seeds:
        if za.shape != zb.shape:
            raise ValueError(f"same_seeds needs records of the same seeds: {za.shape} != {zb.shape}")
        terms = [_seed_term(za - zb)]
    else:
        terms = [_seed_term(za), _seed_term(zb)]
    half, se, df = _half_width(terms + [_cluster_term(za.mean(0) - zb.mean(0))], level)
    d = ra - rb
    if se == 0:
        p = 1.0 if d == 0 else 0.0
    else:
        from scipy.stats import t

        p = float(2.0 * t.sf(abs(d) / se, df))
    return Difference(ra, rb, d, half, p, df)


# Per-attempt crowd values for distributions: (key, axis label, scale).
ATTEMPT_VALUES = (
    ("discomfort_rate", "discomfort (% of actions)", 100.0),
    ("intrusion_rate", "intrusion < 0.5 m (% of actions)", 100.0),
    ("min_ped_dist_m", "min. distance to pedestrians (m)", 1.0),
    ("stalled_rate", "stalled (% of actions)", 100.0),
    ("path_irregularity", "path irregularity (rad/m)", 1.0),
)


def attempt_values(attempts: Attempts) -> dict[str, np.ndarray]:
    """Per finished attempt (flattened over every leading axis): the crowd metrics of ATTEMPT_VALUES,
    each a 1-D array; min_ped_dist_m only over attempts that had a pedestrian, path_irregularity over
    attempts that moved. Empty arrays for a record without the crowd measurements."""
    a = _host(attempts)
    done = a.outcome >= 0
    if a.discomfort is None:
        return {k: np.zeros(0) for k, _, _ in ATTEMPT_VALUES}
    steps = np.maximum(a.actions, 1)
    moved = done & (a.path_length > 0)
    return {"discomfort_rate": (a.discomfort / steps)[done], "intrusion_rate": (a.intrusions / steps)[done],
            "min_ped_dist_m": a.min_ped_gap[done & np.isfinite(a.min_ped_gap)],
            "stalled_rate": (a.stalled / steps)[done],
            "path_irregularity": (a.turning / np.where(moved, a.path_length, 1.0))[moved]}


def save_attempts(path: str, records: dict[str, Attempts], clusters: dict[str, np.ndarray | None]) -> None:
    """Write per-attempt records {scenario: Attempts} and each one's clusters as one .npz (no pickle)."""
    arrays = {}
    for name, rec in records.items():
        for field, x in zip(Attempts._fields, _host(rec)):
            if x is not None:
                arrays[f"{name}/{field}"] = x
        if clusters.get(name) is not None:
            arrays[f"{name}/_clusters"] = np.asarray(clusters[name])
    np.savez_compressed(path, **arrays)


def load_attempts(path: str) -> tuple[dict[str, Attempts], dict[str, np.ndarray | None]]:
    """What `save_attempts` wrote: ({scenario: Attempts}, {scenario: clusters or None})."""
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    names = list(dict.fromkeys(k.split("/", 1)[0] for k in data))
    recs = {n: Attempts(*(data.get(f"{n}/{f}") for f in Attempts._fields)) for n in names}
    return recs, {n: data.get(f"{n}/_clusters") for n in names}


# ---------------------------------------------------------------------------------- tables
def _fmt(mean: float, half: float, kind: str) -> str:
    if not math.isfinite(mean):
        return "–"
    scale, digits = (100.0, 1) if kind == "pct" else (1.0, int(kind[1:]))
    s = f"{mean * scale:.{digits}f}"
    return s + (f" ± {half * scale:.{digits}f}" if math.isfinite(half) else "")


def table_markdown(rows: dict[str, dict[str, tuple[float, float]]], title: str = "") -> str:
    """A markdown table, one row per policy, `mean ± 95 % half-width` per metric."""
    head = "| policy | " + " | ".join(t.replace("|", "\\|") for _, t, _ in METRICS) + " |"  # |Δv| must not split a cell.
    sep = "|---" * (len(METRICS) + 1) + "|"
    lines = ([f"### {title}", ""] if title else []) + [head, sep]
    for name, s in rows.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(*s[k], kind) for k, _, kind in METRICS) + " |")
    return "\n".join(lines) + "\n"


def write_tables(rows: dict[str, dict[str, tuple[float, float]]], out_dir: str, title: str = "") -> str:
    """Write `table.md` and `table.csv` (mean and ci95 columns per metric) into out_dir; returns the markdown."""
    os.makedirs(out_dir, exist_ok=True)
    md = table_markdown(rows, title)
    with open(os.path.join(out_dir, "table.md"), "w") as f:
        f.write(md)
    with open(os.path.join(out_dir, "table.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["policy"] + [c for k, _, _ in METRICS for c in (k, f"{k}_ci95")])
        for name, s in rows.items():
            w.writerow([name] + [f"{x:.6g}" for k, _, _ in METRICS for x in s[k]])
    return md


# ---------------------------------------------------------------------------------- trajectories
def goal_sequence(env, key: jax.Array, scenario, n: int) -> tuple[jax.Array, Any]:
    """A fixed sequence of n goals (n, 2) in a scene drawn from `key`, each from the previous one
    (docs/method.md D8's rule), and the first state: the same targets for every policy compared."""
    from otd3_jax.env.env import sample_goal

    st = env.reset_with(key, scenario)
    keys = jax.random.split(jax.random.fold_in(key, 1), n)

    def nxt(pos, k):
        g = sample_goal(k, st.pipeline_state.scene, pos, env.params)
        return g, g

    _, goals = jax.lax.scan(nxt, st.pipeline_state.goal, keys[1:])
    return jnp.concatenate([st.pipeline_state.goal[None], goals]), st


def follow_goals(env, policy: Callable, params, first_state, goals: jax.Array, steps: int):
    """Roll one robot through `goals` (n, 2) in order (after any episode end the next goal of the
    list is set; the list wraps around), deterministic policy, `steps` actions.

    Returns the stacked states (steps + 1 leading axis, the first state included), for paths,
    velocity profiles and GIFs; `state.metrics` say how each step ended.
    """
    n = goals.shape[0]

    def body(c, _):
        st, i = c
        nst = env.step(st, policy(params, st.obs[None])[0])
        i = i + (nst.done > 0)
        nst = jax.lax.cond(nst.done > 0, lambda s: env.with_goal(s, goals[i.astype(jnp.int32) % n]), lambda s: s, nst)
        return (nst, i), nst

    st0 = env.with_goal(first_state, goals[0])
    _, states = jax.lax.scan(body, (st0, jnp.zeros((), jnp.float32)), None, length=steps)
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), st0, states)
