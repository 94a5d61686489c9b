"""Realistic sensors (docs/method.md D14): what a robot's lidar and odometry do that `ideal` ones do not.

`EnvParams.sensors="realistic"` adds, per scan and per step:
- range noise on every return, Gaussian with sigma = RANGE_STD + RANGE_REL * range, clipped to
  [0, max_range];
- dropped beams: each beam with probability DROP reads max_range (no return);
- spurious short returns: each beam with probability SPURIOUS reads a range drawn uniformly in
  [0, its true range) (dust, reflections, a glass edge);
- noise on the robot's own measured velocity (odometry): Gaussian, VEL_STD m/s on vx, vy and
  OMEGA_STD rad/s on omega; the observation and the reward see it (so relabelling reproduces it);
- latency: the action chosen at one step is executed at the next (`EnvState.pending`; the first
  step after a reset executes zero).

The levels are array data in `EnvState.sensor_noise` (NUM_LEVELS,), in the order of `NOMINAL`;
with `EnvParams.sensor_randomize` each respawn draws each level uniformly in [0, 2 x nominal], per
env copy, without recompiling.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.env import fastrand

RANGE_STD = 0.01  # m
RANGE_REL = 0.01  # of the range
DROP = 0.02  # probability per beam
SPURIOUS = 0.01  # probability per beam
VEL_STD = 0.02  # m/s
OMEGA_STD = 0.05  # rad/s
NOMINAL = np.array([RANGE_STD, RANGE_REL, DROP, SPURIOUS, VEL_STD, OMEGA_STD], np.float32)
NUM_LEVELS = len(NOMINAL)
# The realistic terms by name, with the levels each one sets (indices into NOMINAL); "latency" has none.
# Internal, for measuring each term's share (`experiments.sensor_terms`); the public options never change them.
TERMS = {"range_noise": (0, 1), "dropped": (2,), "spurious": (3,), "velocity_noise": (4, 5), "latency": ()}
LATENCY = True  # Whether realistic sensors execute an action one step late (read when the env is traced).


def levels(seed: jax.Array, randomize: bool) -> jax.Array:
    """An episode's noise levels (NUM_LEVELS,): NOMINAL, or (randomize) each uniform in [0, 2 x nominal]."""
    nominal = jnp.asarray(NOMINAL)
    if not randomize:
        return nominal
    return 2.0 * nominal * fastrand.uniform(seed, (NUM_LEVELS,))


def corrupt_scan(ranges: jax.Array, seed: jax.Array, noise: jax.Array, max_range: float) -> jax.Array:
    """A realistic reading (num_beams,) of the true scan ranges (num_beams,), from a seed and levels (NUM_LEVELS,)."""
    n = ranges.shape[-1]
    k_gauss, k_unif = fastrand.split(seed, 2)
    u = fastrand.uniform(k_unif, (3, n))
    hit = ranges < max_range
    sigma = noise[0] + noise[1] * ranges
    out = jnp.where(hit, jnp.clip(ranges + sigma * fastrand.normal(k_gauss, ranges.shape), 0.0, max_range), ranges)
    out = jnp.where(u[1] < noise[3], u[2] * ranges, out)  # Spurious: shorter than the true return.
    return jnp.where(u[0] < noise[2], jnp.float32(max_range), out)  # Dropped: no return.


def noisy_twist(twist: jax.Array, seed: jax.Array, noise: jax.Array) -> jax.Array:
    """Odometry's reading (3,) of the executed world twist (3,): Gaussian noise of levels noise[4] (vx, vy), noise[5] (omega)."""
    return twist + jnp.stack([noise[4], noise[4], noise[5]]) * fastrand.normal(seed, (3,))
