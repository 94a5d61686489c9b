"""otd3_jax: O-TD3, TD3 and DQN for crowd navigation, vectorised end to end in JAX."""

from otd3_jax import _quiet  # noqa: F401  (silences brax's optional-backend prints)

__version__ = "0.1.0"
