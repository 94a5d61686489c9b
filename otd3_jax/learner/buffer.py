"""A device replay buffer laid out per env copy, with episode bookkeeping for hindsight relabelling.

Layout: column-major over env copies. Every transition is one packed float32 row of `data`
(columns, num_envs, W), W = 2 D + A + 3:

    obs (D) | next_obs (D) | action (A) | reward | terminal (0/1) | overridden (0/1)

All copies step in lockstep, so one vectorised env step writes one column for every copy: a single
contiguous (num_envs, W) block (`dynamic_update_index_in_dim` on axis 0), O(num_envs) whatever the
capacity (the jitted caller donates the buffer, so nothing is copied). Sampling gathers `batch`
contiguous rows. `episode` (columns, num_envs) holds each transition's episode id, in the same layout.
Read the buffer through `gather`, `next_obs_at`, `episode_at`, `episode_info` (and, for inspection,
`view` / `episode_table`), never through the packed arrays.

Each copy's episodes therefore occupy consecutive columns (wrapping around). A small per-copy episode
table (indexed by episode id mod `columns`) records each episode's start position, its final
achieved position (the pre-collision position when it ended in a collision, D7), its last column,
how it ended and whether it ended in a collision (then its last transition's next_obs is the collision
pose, which `future` relabelling must not use as a goal). It is packed too: `table` (columns,
num_envs, 8) float32, one 32-byte entry per (slot, copy) = id | start (2) | final (2) | end | status |
collided, the integer fields bit-cast (collided 0 / 1; buffers saved before it existed hold 0 there).
Hindsight relabelling (`relabel.py`) reads it at sampling time, which serves the paper's "store the
episode again with the final position as goal" without a second copy of the data.

The copy axis is axis 1 of `data`, `episode` and `table` and axis 0 of `cur_ep`; `buffer_spec` gives
the matching PartitionSpecs for sharding it over a 'data' mesh axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

RUNNING, FAILED, SUCCEEDED = 0, 1, 2
TABLE_W = 8  # id | start x, y | final x, y | end | status | collided


@struct.dataclass
class Buffer:
    data: jax.Array  # (C, N, W) float32 packed transitions (see the module docstring).
    episode: jax.Array  # (C, N) int32 episode id of each transition (-1 = never written).
    col: jax.Array  # () int32 total columns written (the next column is col % C).
    table: jax.Array  # (C, N, 8) float32 episode table, slot = episode id % C (see `episode_info`).
    cur_ep: jax.Array  # (N,) int32 current episode id of each copy.
    obs_dim: int = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)  # DQN: 1, the action index.

    @property
    def num_envs(self) -> int:
        return self.data.shape[1]

    @property
    def columns(self) -> int:
        return self.data.shape[0]


def _layout(D: int, A: int) -> dict[str, slice]:
    """Where each field lies in a packed row."""
    return dict(obs=slice(0, D), next_obs=slice(D, 2 * D), action=slice(2 * D, 2 * D + A),
                reward=2 * D + A, terminal=2 * D + A + 1, overridden=2 * D + A + 2)


def _unpack(buf: Buffer, rows: jax.Array) -> dict[str, jax.Array]:
    """Packed rows (..., W) -> the transition fields (..., ...); terminal / overridden bool."""
    lay = _layout(buf.obs_dim, buf.act_dim)
    out = {k: rows[..., s] for k, s in lay.items()}
    out["terminal"] = out["terminal"].astype(bool)
    out["overridden"] = out["overridden"].astype(bool)
    return out


_i2f = lambda x: jax.lax.bitcast_convert_type(x.astype(jnp.int32), jnp.float32)  # noqa: E731
_f2i = lambda x: jax.lax.bitcast_convert_type(x, jnp.int32)  # noqa: E731


def _pack_ep(id, start, final, end, status, collided) -> jax.Array:
    """Episode-table entries (..., 8) from id, end, status, collided (...) int / bool and start, final (..., 2)."""
    return jnp.concatenate([_i2f(id)[..., None], start, final, _i2f(end)[..., None], _i2f(status)[..., None],
                            _i2f(collided)[..., None]], axis=-1)


def _unpack_ep(e: jax.Array) -> dict[str, jax.Array]:
    return dict(id=_f2i(e[..., 0]), start=e[..., 1:3], final=e[..., 3:5], end=_f2i(e[..., 5]), status=_f2i(e[..., 6]),
                collided=_f2i(e[..., 7]) != 0)


def columns_for(capacity: int, num_envs: int) -> int:
    """Columns per copy for a requested capacity (>= 1; capacity is rounded down to N * C)."""
    return max(1, capacity // num_envs)


def init(num_envs: int, columns: int, obs_dim: int, act_dim: int, start_pos: jax.Array) -> Buffer:
    """An empty buffer; `start_pos` (N, 2) is where each copy's first episode starts."""
    N, C = num_envs, columns
    i = lambda v: jnp.full((C, N), v, jnp.int32)  # noqa: E731
    z2 = jnp.zeros((C, N, 2), jnp.float32)
    table = _pack_ep(i(-1).at[0].set(0), z2.at[0].set(start_pos), z2, i(0), i(RUNNING), i(0))
    return Buffer(data=jnp.zeros((C, N, 2 * obs_dim + act_dim + 3), jnp.float32), episode=i(-1),
                  col=jnp.zeros((), jnp.int32), table=table, cur_ep=jnp.zeros((N,), jnp.int32),
                  obs_dim=obs_dim, act_dim=act_dim)


def buffer_spec(buf: Buffer, axis: str = "data"):
    """The PartitionSpec tree sharding the copy axis of every field over mesh axis `axis`."""
    from jax.sharding import PartitionSpec as P

    return buf.replace(data=P(None, axis), episode=P(None, axis), col=P(), table=P(None, axis), cur_ep=P(axis))


def size(buf: Buffer) -> jax.Array:
    """Number of valid transitions ()."""
    return jnp.minimum(buf.col, buf.columns) * buf.num_envs


def insert(buf: Buffer, obs, action, reward, next_obs, terminal, done, succeeded, final_pos, next_start,
           overridden=None, collided=None) -> Buffer:
    """Write one transition per copy (one column) and close the episodes that ended.

    Args:
      obs, next_obs: (N, D); action: (N, A); reward, terminal, done, succeeded: (N,).
      final_pos: (N, 2) the position to relabel with if this step ends the episode.
      next_start: (N, 2) where the next episode starts (used when done).
      overridden: (N,) safety-filter flags (default: none).
      collided: (N,) whether this step ended the episode in a collision (default: none; read only when
        done). Then `final_pos` should be the position before the collision (D7).
    """
    overridden = jnp.zeros_like(done) if overridden is None else overridden
    collided = jnp.zeros_like(done) if collided is None else collided
    C, N = buf.columns, buf.num_envs
    c = buf.col % C
    D = buf.obs_dim
    f = lambda v: jnp.asarray(v).astype(bool).astype(jnp.float32)[:, None]  # noqa: E731
    tail = jnp.concatenate([action.astype(jnp.float32), jnp.asarray(reward).astype(jnp.float32)[:, None],
                            f(terminal), f(overridden)], axis=1)
    # Column c is one contiguous (N, W) block; three in-place writes into it (obs, next_obs, the rest)
    # measured faster on CPU than materialising the packed (N, W) rows first.
    data, z = buf.data, jnp.zeros((), c.dtype)
    for off, v in ((0, obs), (D, next_obs), (2 * D, tail)):
        data = jax.lax.dynamic_update_slice(data, v.astype(jnp.float32)[None], (c, z, z + off))
    episode = jax.lax.dynamic_update_index_in_dim(buf.episode, buf.cur_ep, c, 0)
    # Per-copy table writes at each copy's own slot: one scatter of N 32-byte entries per update
    # (copy n's entry is table[slot_n, n], so it stays local when the copy axis is sharded).
    n = jnp.arange(N)
    slot = buf.cur_ep % C
    e = _unpack_ep(buf.table[slot, n])
    status = jnp.where(succeeded, SUCCEEDED, FAILED)
    table = buf.table.at[slot, n].set(_pack_ep(
        e["id"], e["start"], jnp.where(done[:, None], final_pos, e["final"]), jnp.where(done, buf.col, e["end"]),
        jnp.where(done, status, e["status"]), jnp.where(done, jnp.asarray(collided).astype(bool), e["collided"])))
    new_ep = buf.cur_ep + done.astype(jnp.int32)
    nslot = new_ep % C
    # Open the next episode's slot (a no-op rewrite of the current slot for copies still running).
    e = _unpack_ep(table[nslot, n])
    table = table.at[nslot, n].set(_pack_ep(
        new_ep, jnp.where(done[:, None], next_start, e["start"]), e["final"], e["end"],
        jnp.where(done, RUNNING, e["status"]), e["collided"] & ~done))
    return buf.replace(data=data, episode=episode, col=buf.col + 1, table=table, cur_ep=new_ep)


def sample_indices(buf: Buffer, key: jax.Array, batch: int) -> tuple[jax.Array, jax.Array]:
    """Uniform (row (B,), column (B,)) over the valid transitions; a row is an env copy."""
    k1, k2 = jax.random.split(key)
    rows = jax.random.randint(k1, (batch,), 0, buf.num_envs)
    cols = jax.random.randint(k2, (batch,), 0, jnp.maximum(jnp.minimum(buf.col, buf.columns), 1))
    return rows, cols


def gather(buf: Buffer, rows: jax.Array, cols: jax.Array) -> dict[str, jax.Array]:
    """The transitions at (rows, cols), as a dict of (B, ...) arrays: obs, action, reward, next_obs,
    terminal (bool), overridden (bool). One contiguous packed row per transition."""
    return _unpack(buf, buf.data[cols, rows])


def gather_steps(buf: Buffer, rows: jax.Array, cols: jax.Array, n: int) -> dict[str, jax.Array]:
    """The transitions at (rows, cols) and the n - 1 that followed each in its copy, as a dict of
    (B, n, ...) arrays (the `gather` fields) plus `valid` (B, n) bool: step k was written and belongs
    to the same episode as step 0 (a copy's episodes occupy consecutive columns, so once a step is
    invalid every later one is too). Step 0 is always valid for a sampled transition."""
    C = buf.columns
    k = jnp.arange(n)
    at = (cols[:, None] + k) % C
    # Columns written after `cols` (the newest is (col - 1) % C, whether or not the ring has wrapped).
    written_after = jnp.mod((buf.col - 1) % C - cols, C)
    same = buf.episode[at, rows[:, None]] == buf.episode[cols, rows][:, None]
    out = _unpack(buf, buf.data[at, rows[:, None]])
    out["valid"] = same & (k[None] <= written_after[:, None])
    return out


def next_obs_at(buf: Buffer, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """The stored next observations (..., D) at (rows, cols)."""
    return buf.data[cols, rows, buf.obs_dim:2 * buf.obs_dim]


def episode_at(buf: Buffer, rows: jax.Array, cols: jax.Array) -> jax.Array:
    """The episode ids (...) int32 of the transitions at (rows, cols) (-1: never written)."""
    return buf.episode[cols, rows]


def episode_info(buf: Buffer, rows: jax.Array, slots: jax.Array) -> dict[str, jax.Array]:
    """Episode-table entries at (copy rows, slots = episode id % columns): id (-1 = empty), end (the
    episode's last column, absolute count), status (RUNNING / FAILED / SUCCEEDED), all int32 (...);
    collided (...) bool (ended in a collision); start, final (..., 2) positions."""
    return _unpack_ep(buf.table[slots, rows])


def view(buf: Buffer) -> dict[str, jax.Array]:
    """Every stored field per copy, (N, C, ...) indexed [copy, column], plus `episode` (N, C): a
    copy of the buffer for inspection and tests (use `gather` in compiled code)."""
    return dict(_unpack(buf, jnp.swapaxes(buf.data, 0, 1)), episode=buf.episode.T)


def episode_table(buf: Buffer) -> dict[str, jax.Array]:
    """The whole episode table per copy, (N, C, ...) indexed [copy, slot] (see `episode_info`)."""
    return _unpack_ep(jnp.swapaxes(buf.table, 0, 1))
