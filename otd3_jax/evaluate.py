"""The evaluation protocol of SPEC §4: consecutive targets with a deterministic policy, and its tables.

One robot per env copy attempts `targets` consecutive goals; an attempt ends on arrival (success),
on a collision (a failure, split into static and pedestrian; the robot respawns and goes on with the
next target) or at the time limit (a time-out, also a failure). Every copy runs until it has
finished its `targets` attempts, all copies in one compiled `lax.while_loop`.

Per attempt the protocol records (`Attempts`, each (copies, targets)): the outcome, the actions
taken, the path length, the straight-line start-to-goal distance, Σ|Δv| and Σ|Δω| between
consecutive executed twists, and Σ|wheel speed|·dt. `summarize` turns them into the table's metrics,
each with a 95 % interval over independent units (training seeds when there are several, else env
copies): a Student-t interval of the unit means.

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
    ("time_to_goal_s", "time to goal s", "f2"),
    ("actions_per_goal", "actions / goal", "f1"),
    ("path_ratio", "path / straight", "f3"),
    ("smooth_dv", "|Δv| m/s per action", "f4"),
    ("smooth_dw", "|Δω| rad/s per action", "f4"),
    ("energy_per_m", "Σ|wheel|·dt rad/m", "f2"),
)


class Attempts(NamedTuple):
    """What the protocol records per target attempt; every field (..., copies, targets)."""

    outcome: jax.Array  # int32 index into OUTCOMES; -1 if the step budget ran out first.
    actions: jax.Array  # int32 actions taken.
    path_length: jax.Array  # m travelled.
    distance: jax.Array  # m, straight line from the attempt's start to its goal (d0).
    abs_dv: jax.Array  # Σ |Δ(vx, vy)| over the attempt's actions, m/s.
    abs_dw: jax.Array  # Σ |Δω|, rad/s.
    wheel_travel: jax.Array  # Σ_i Σ_t |wheel speed_i| · dt, rad.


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


def make_protocol(env, policy: Callable, targets: int = 100, copies: int = 16,
                  max_steps: int | None = None) -> Callable:
    """The jitted protocol `(params, key, scenario) -> Attempts` for one of our envs.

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

    def protocol(params, key: jax.Array, scenario) -> Attempts:
        keys = jax.random.split(key, copies)
        if scenario.num_peds.ndim:  # Per-copy data (copies, ...), e.g. env.scenario_batch of a layout list.
            st = jax.vmap(env.reset_with)(keys, scenario)
        else:
            st = jax.vmap(lambda k: env.reset_with(k, scenario))(keys)
        acc = jnp.zeros((copies, 5), jnp.float32)  # actions, path, |dv|, |dw|, wheel travel.
        rec = Attempts(zi - 1, zi, zf, zf, zf, zf, zf)
        carry = (st, acc, rec, jnp.zeros(copies, jnp.int32), jnp.zeros((), jnp.int32))

        def cond(c):
            return jnp.any(c[3] < targets) & (c[4] < budget)

        def body(c):
            st, acc, rec, idx, n = c
            nst = env.step_batch(st, policy(params, st.obs))
            step_len, dv, dw, wheel = _motion(st.obs, nst.info["last_obs"], p)
            acc = acc + jnp.stack([jnp.ones_like(dv), step_len, dv, dw, wheel], -1)
            ended = (nst.done > 0) & (idx < targets)
            rec = record(rec, idx, ended, (_outcome(nst.metrics), acc[:, 0], acc[:, 1], st.info["d0"],
                                           acc[:, 2], acc[:, 3], acc[:, 4]))
            acc = jnp.where((nst.done > 0)[:, None], 0.0, acc)
            return nst, acc, rec, idx + ended, n + 1

        return jax.lax.while_loop(cond, body, carry)[2]

    return jax.jit(protocol)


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


# ---------------------------------------------------------------------------------- statistics
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def t_interval(values: np.ndarray) -> tuple[float, float]:
    """(mean, 95 % half-width) of independent values (NaNs dropped); half-width NaN for n < 2."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    t = _T975[v.size - 2] if v.size - 1 <= len(_T975) else 1.960
    return float(v.mean()), float(t * v.std(ddof=1) / math.sqrt(v.size))


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def unit_metrics(a: Attempts, dt: float) -> dict[str, np.ndarray]:
    """Every metric of `METRICS` for each unit; fields (units, attempts) -> {key: (units,)}.

    Rates divide by finished attempts; time, actions, path ratio and energy use successful ones.
    """
    a = Attempts(*(np.asarray(x) for x in a))
    done = a.outcome >= 0
    ok = a.outcome == 0
    n = done.sum(-1)
    n_ok = ok.sum(-1)
    out = {f"{name}_rate": _ratio((a.outcome == i).sum(-1), n) for i, name in
           enumerate(("success", "static_collision", "ped_collision", "timeout"))}
    out["time_to_goal_s"] = _ratio((a.actions * ok).sum(-1) * dt, n_ok)
    out["actions_per_goal"] = _ratio((a.actions * ok).sum(-1), n_ok)
    out["path_ratio"] = _ratio(np.where(ok, _ratio(a.path_length, a.distance), 0.0).sum(-1), n_ok)
    steps = (a.actions * done).sum(-1)
    out["smooth_dv"] = _ratio((a.abs_dv * done).sum(-1), steps)
    out["smooth_dw"] = _ratio((a.abs_dw * done).sum(-1), steps)
    out["energy_per_m"] = _ratio((a.wheel_travel * ok).sum(-1), (a.distance * ok).sum(-1))
    return out


def summarize(attempts: Attempts, dt: float) -> dict[str, tuple[float, float]]:
    """{metric: (mean, 95 % half-width)} over units.

    `attempts` fields are (copies, targets) for one policy (units = copies) or (seeds, copies,
    targets) for several training seeds (units = seeds; each seed's copies are pooled first).
    """
    a = Attempts(*(np.asarray(x) for x in attempts))
    if a.outcome.ndim == 3:
        a = Attempts(*(x.reshape(x.shape[0], -1) for x in a))
    elif a.outcome.ndim != 2:
        raise ValueError(f"attempts must be (copies, targets) or (seeds, copies, targets), got {a.outcome.shape}")
    return {k: t_interval(v) for k, v in unit_metrics(a, dt).items()}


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
    (SPEC D8's rule), and the first state: the same targets for every policy compared."""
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
