"""Run brax's own trainers (`brax.training.agents.*`) under the jax this package uses.

brax 0.14.2's PPO and SAC (`agents/ppo/train.py`, `agents/sac/train.py`, `training/pmap.py`) place
their training state on the local devices with `jax.device_put_replicated`, which jax deprecated in
0.8.1 and jax 0.10 no longer has (`AttributeError: jax.device_put_replicated is deprecated; use
jax.device_put instead`; brax issue #671). It is the only removed API those trainers reach on our
env: they call `jax.tree_util.tree_map` (not the removed `jax.tree_map`) and `jax.pmap`, which jax
0.10 still has (built on `jit` and `shard_map`). `install()` puts a replacement back on the `jax`
module, only where it is missing, so a jax that has it (or a brax that no longer calls it) is left
alone. Usage and the wrapper contract: docs/brax.md.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np


def device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    """Every leaf of `x` stacked `len(devices)` times on a new leading axis, slice i on devices[i].

    What jax's removed function returned (the layout `jax.pmap` takes, one slice per device), built
    from `jax.device_put` and a `NamedSharding` over a 1-D mesh of `devices`.
    """
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated: `devices` is empty")
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("replica",)),
                                          jax.sharding.PartitionSpec("replica"))

    def put(leaf):
        leaf = jnp.asarray(leaf)
        return jax.device_put(jnp.broadcast_to(leaf[None], (len(devices), *leaf.shape)), sharding)

    return jax.tree.map(put, x)


def install() -> list[str]:
    """Put the jax functions brax's trainers need back on `jax` where they are missing.

    Idempotent; changes nothing when jax has them. Returns the names installed by this call.
    """
    installed = []
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = device_put_replicated
        installed.append("device_put_replicated")
    return installed
