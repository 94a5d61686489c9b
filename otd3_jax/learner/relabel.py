"""Hindsight experience replay (docs/method.md D7; Algorithm 1 lines 5, 20, 33-39).

The paper stores every transition of an episode that missed its goal a second time, with the final
achieved position as the goal and the reward recomputed. With the per-copy buffer layout this is done
at sampling time: a sampled transition whose episode has ended (and, for `final`, failed) is served
relabelled with probability `her.ratio` (`her_share`). By default (ratio None) that is k / (k + 1),
exactly the share relabelled copies would have among the stored rows of such episodes (k = 1 for
`final`: the original and one copy, so 1/2).

- `final`: the goal is the episode's final achieved position; for an episode that ended in a
  collision, the position reached just before it (never the collision point).
- `future`: the goal is the position achieved at a uniformly drawn step t' >= t of the same episode
  (the next_obs of step t'). For an episode that ended in a collision the last step's next_obs is the
  collision pose, so t' stops one step short of it (D7); the collision step itself, with no later
  pre-collision position, takes the episode's `final` position, the one it started from.

Relabelled goals recompute every goal-dependent part through the env's own functions: the goal block
of both observations, the reward (D4) with d0 measured from the episode's start, and the arrival
flag, which makes the transition terminal.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from otd3_jax.learner import buffer


class GoalFns(NamedTuple):
    """What relabelling needs from a goal-conditioned env (NavEnv provides all three)."""

    achieved_goal: Callable  # obs (..., D) -> (..., 2)
    relabel: Callable  # (obs (..., D), goal (..., 2)) -> obs
    relabel_transition: Callable  # (next_obs, goal, d0) -> (reward (...), terminal (...) bool)


def her_share(strategy: str, k: int, ratio: float | None) -> float:
    """The probability that an eligible sampled transition is served relabelled: `ratio`, or when it
    is None the stored-copies share, 1/2 for `final` (one copy) and k / (k + 1) for `future`."""
    if ratio is not None:
        return float(ratio)
    return 0.5 if strategy == "final" else k / (k + 1.0)


def relabel_batch(buf: buffer.Buffer, rows: jax.Array, cols: jax.Array, batch: dict, key: jax.Array,
                  strategy: str, k: int, fns: GoalFns, reward_scale: float, ratio: float | None = None) -> dict:
    """Relabel part of a sampled batch in place of the originals.

    Args:
      buf: the buffer the batch came from; rows, cols: (B,) where it came from.
      batch: dict from `buffer.gather` (rewards unscaled).
      strategy: "final" | "future" (anything else returns the batch unchanged).
      ratio: share of eligible transitions relabelled (`her_share`; None: the stored-copies share).
    Returns:
      The batch with `reward` scaled by reward_scale, plus `relabelled` (B,) bool.
    """
    n = rows.shape[0]
    none = jnp.zeros((n,), bool)
    if strategy not in ("final", "future"):
        return dict(batch, reward=batch["reward"] * reward_scale, relabelled=none)  # overridden passes through
    C = buf.columns
    ep = buffer.episode_at(buf, rows, cols)
    slot = ep % C
    info = buffer.episode_info(buf, rows, slot)
    known = (info["id"] == ep) & (ep >= 0)
    status = info["status"]
    k_coin, k_future = jax.random.split(key)
    if strategy == "final":
        eligible = known & (status == buffer.FAILED)
        goal = info["final"]
    else:
        eligible = known & (status != buffer.RUNNING)
        # Later steps of the same episode whose next_obs may serve: all up to its end, except the
        # collision step's (the collision pose, D7). span = -1: the collision step itself.
        span = (info["end"] % C - cols) % C - info["collided"].astype(jnp.int32)
        off = jnp.floor(jax.random.uniform(k_future, (n,)) * (jnp.maximum(span, 0) + 1)).astype(jnp.int32)
        later = fns.achieved_goal(buffer.next_obs_at(buf, rows, (cols + off) % C))
        goal = jnp.where((span >= 0)[:, None], later, info["final"])
    use = eligible & (jax.random.uniform(k_coin, (n,)) < her_share(strategy, k, ratio))
    d0 = jnp.linalg.norm(goal - info["start"], axis=-1)
    r, terminal = fns.relabel_transition(batch["next_obs"], goal, d0)
    out = dict(
        obs=jnp.where(use[:, None], fns.relabel(batch["obs"], goal), batch["obs"]),
        next_obs=jnp.where(use[:, None], fns.relabel(batch["next_obs"], goal), batch["next_obs"]),
        action=batch["action"],
        reward=jnp.where(use, r, batch["reward"]) * reward_scale,
        terminal=jnp.where(use, terminal, batch["terminal"]),
        overridden=batch["overridden"],
        relabelled=use,
    )
    return out
