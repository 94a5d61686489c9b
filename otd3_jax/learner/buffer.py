"""A device replay buffer laid out per env copy, with episode bookkeeping for hindsight relabelling.

Layout: every field is (num_envs, columns, ...). All copies step in lockstep, so one vectorised env
step writes one column for every copy: a single `dynamic_update_slice`, O(num_envs) whatever the
capacity (the jitted caller donates the buffer, so nothing is copied). Sampling gathers `batch` rows.

Each copy's episodes therefore occupy consecutive columns of its row. A small per-copy episode table
(indexed by episode id mod `columns`) records each episode's start position, its final achieved
position (the pre-collision position when it ended in a collision, D7), its last column and how it
ended. Hindsight relabelling (`relabel.py`) reads it at sampling time, which serves the paper's
"store the episode again with the final position as goal" without a second copy of the data.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

RUNNING, FAILED, SUCCEEDED = 0, 1, 2


@struct.dataclass
class Buffer:
    obs: jax.Array  # (N, C, D)
    action: jax.Array  # (N, C, A) float32 (DQN: the action index in [..., 0]).
    reward: jax.Array  # (N, C)
    next_obs: jax.Array  # (N, C, D) the true next observation (pre-reset).
    terminal: jax.Array  # (N, C) bool: arrival or collision (time-outs are not terminal).
    overridden: jax.Array  # (N, C) bool: the safety filter replaced the action (D6).
    episode: jax.Array  # (N, C) int32 episode id of each row.
    col: jax.Array  # () int32 total columns written (the next column is col % C).
    # Episode table, slot = episode id % C.
    ep_id: jax.Array  # (N, C) int32 (-1 = empty)
    ep_start: jax.Array  # (N, C, 2)
    ep_final: jax.Array  # (N, C, 2)
    ep_end: jax.Array  # (N, C) int32 last column (absolute count) of the episode.
    ep_status: jax.Array  # (N, C) int32 RUNNING / FAILED / SUCCEEDED.
    cur_ep: jax.Array  # (N,) int32 current episode id of each copy.

    @property
    def num_envs(self) -> int:
        return self.obs.shape[0]

    @property
    def columns(self) -> int:
        return self.obs.shape[1]


def columns_for(capacity: int, num_envs: int) -> int:
    """Columns per copy for a requested capacity (>= 1; capacity is rounded down to N * C)."""
    return max(1, capacity // num_envs)


def init(num_envs: int, columns: int, obs_dim: int, act_dim: int, start_pos: jax.Array) -> Buffer:
    """An empty buffer; `start_pos` (N, 2) is where each copy's first episode starts."""
    N, C = num_envs, columns
    f = jnp.float32
    return Buffer(
        obs=jnp.zeros((N, C, obs_dim), f), action=jnp.zeros((N, C, act_dim), f), reward=jnp.zeros((N, C), f),
        next_obs=jnp.zeros((N, C, obs_dim), f), terminal=jnp.zeros((N, C), bool), overridden=jnp.zeros((N, C), bool),
        episode=jnp.full((N, C), -1, jnp.int32), col=jnp.zeros((), jnp.int32),
        ep_id=jnp.full((N, C), -1, jnp.int32).at[:, 0].set(0), ep_start=jnp.zeros((N, C, 2), f).at[:, 0].set(start_pos),
        ep_final=jnp.zeros((N, C, 2), f), ep_end=jnp.zeros((N, C), jnp.int32),
        ep_status=jnp.zeros((N, C), jnp.int32), cur_ep=jnp.zeros((N,), jnp.int32),
    )


def size(buf: Buffer) -> jax.Array:
    """Number of valid transitions ()."""
    return jnp.minimum(buf.col, buf.columns) * buf.num_envs


def insert(buf: Buffer, obs, action, reward, next_obs, terminal, done, succeeded, final_pos, next_start,
           overridden=None) -> Buffer:
    """Write one transition per copy (one column) and close the episodes that ended.

    Args:
      obs, next_obs: (N, D); action: (N, A); reward, terminal, done, succeeded: (N,).
      final_pos: (N, 2) the position to relabel with if this step ends the episode.
      next_start: (N, 2) where the next episode starts (used when done).
      overridden: (N,) safety-filter flags (default: none).
    """
    overridden = jnp.zeros_like(done) if overridden is None else overridden
    C = buf.columns
    c = buf.col % C
    put = lambda arr, v: jax.lax.dynamic_update_index_in_dim(arr, v.astype(arr.dtype), c, 1)  # noqa: E731
    # Per-copy table writes at each copy's own slot: a vmapped update, so one scatter of N entries
    # (batched over the copy axis, which keeps it local when that axis is sharded).
    get = jax.vmap(lambda t, i: t[i])
    setv = jax.vmap(lambda t, i, v: t.at[i].set(v))
    slot = buf.cur_ep % C
    status = jnp.where(succeeded, SUCCEEDED, FAILED)
    ep_status = setv(buf.ep_status, slot, jnp.where(done, status, get(buf.ep_status, slot)))
    ep_final = setv(buf.ep_final, slot, jnp.where(done[:, None], final_pos, get(buf.ep_final, slot)))
    ep_end = setv(buf.ep_end, slot, jnp.where(done, buf.col, get(buf.ep_end, slot)))
    new_ep = buf.cur_ep + done.astype(jnp.int32)
    nslot = new_ep % C
    # Open the next episode's slot (a no-op rewrite of the current slot for copies still running).
    ep_id = setv(buf.ep_id, nslot, new_ep)
    ep_start = setv(buf.ep_start, nslot, jnp.where(done[:, None], next_start, get(buf.ep_start, nslot)))
    ep_status = setv(ep_status, nslot, jnp.where(done, RUNNING, get(ep_status, nslot)))
    return buf.replace(
        obs=put(buf.obs, obs), action=put(buf.action, action), reward=put(buf.reward, reward),
        next_obs=put(buf.next_obs, next_obs), terminal=put(buf.terminal, terminal),
        overridden=put(buf.overridden, overridden), episode=put(buf.episode, buf.cur_ep), col=buf.col + 1,
        ep_id=ep_id, ep_start=ep_start, ep_final=ep_final, ep_end=ep_end, ep_status=ep_status, cur_ep=new_ep,
    )


def sample_indices(buf: Buffer, key: jax.Array, batch: int) -> tuple[jax.Array, jax.Array]:
    """Uniform (row (B,), column (B,)) over the valid transitions."""
    k1, k2 = jax.random.split(key)
    rows = jax.random.randint(k1, (batch,), 0, buf.num_envs)
    cols = jax.random.randint(k2, (batch,), 0, jnp.maximum(jnp.minimum(buf.col, buf.columns), 1))
    return rows, cols


def gather(buf: Buffer, rows: jax.Array, cols: jax.Array) -> dict[str, jax.Array]:
    """The transitions at (rows, cols), as a dict of (B, ...) arrays."""
    return dict(obs=buf.obs[rows, cols], action=buf.action[rows, cols], reward=buf.reward[rows, cols],
                next_obs=buf.next_obs[rows, cols], terminal=buf.terminal[rows, cols],
                overridden=buf.overridden[rows, cols])
