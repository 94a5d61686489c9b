"""Cheap bulk random numbers for candidate sampling.

`jax.random.uniform` (threefry) was measured at ~6 ms for 256 numbers in each of 4096 copies on this
2-core CPU, more than a whole 360-beam lidar scan. Rejection sampling of spawn poses, goals and
pedestrian waypoints needs hundreds of numbers per copy per step, so those use one threefry draw of a
32-bit seed and expand it with a counter-based integer hash (lowbias32, ~7 integer ops per number).
Its statistical quality is ample for picking candidate positions; keys still come from `jax.random`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_GOLDEN = 0x9E3779B9


def _hash(x: jax.Array) -> jax.Array:
    """lowbias32 integer hash (Chris Wellons), uint32 -> uint32."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def as_seed(key: jax.Array) -> jax.Array:
    """A uint32 seed () from a JAX PRNG key (one threefry draw), or a seed passed through."""
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.dtype == jnp.uint32 and key.shape == ():
        return key
    return jax.random.bits(key, (), jnp.uint32)


def split(seed: jax.Array, n: int) -> list[jax.Array]:
    """n independent-looking uint32 seeds from one (by hashing, no threefry)."""
    seed = as_seed(seed)
    return [_hash(seed ^ _hash(jnp.uint32(i + 1) * jnp.uint32(_GOLDEN))) for i in range(n)]


def uniform(key: jax.Array, shape: tuple[int, ...], minval=0.0, maxval=1.0) -> jax.Array:
    """Uniform float32 in [minval, maxval) of `shape`, from a seed (or key) and a hash."""
    seed = as_seed(key)
    n = 1
    for s in shape:
        n *= s
    idx = jnp.arange(n, dtype=jnp.uint32).reshape(shape)
    bits = _hash(_hash(idx * jnp.uint32(_GOLDEN) + seed) ^ seed)
    u = (bits >> 8).astype(jnp.float32) * (1.0 / (1 << 24))
    return minval + u * (jnp.asarray(maxval, jnp.float32) - minval)


def normal(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Standard normal float32 of `shape` by Box-Muller on two hashed uniforms."""
    u = uniform(key, (2, *shape))
    r = jnp.sqrt(-2.0 * jnp.log(jnp.maximum(u[0], 1e-7)))
    return r * jnp.cos(2.0 * jnp.pi * u[1])
