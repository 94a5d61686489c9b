"""Gymnasium front-ends of the navigation env: one copy (`NavGymEnv`) and a batch (`NavVectorEnv`).

NumPy in, NumPy out; the JAX env runs underneath, its functions jitted once per object (a
`jax.jit` built per call would recompile every step). Needs the `gym` extra (gymnasium >= 1.0).

    from otd3_jax.gym import NavGymEnv, NavVectorEnv
    env = NavGymEnv("eval-2", render_mode="rgb_array", num_beams=36, obs_bins=12)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    envs = NavVectorEnv(64, "train-crowded")      # env.step_batch under gymnasium's VectorEnv API

Episodes are the env's goal attempts (`otd3_jax.env.env`): `terminated` = arrival or collision,
`truncated` = the time limit (the env's `info["truncation"]`), never both.

Auto-reset. The env resets itself: after an arrival or a time-out the robot keeps its pose and gets
the next goal; after a collision it respawns. `NavVectorEnv` follows gymnasium's
`AutoresetMode.SAME_STEP`: where an episode ended, the returned observation is already the next
episode's first one, and the episode's true final observation is in `info["final_obs"]` (an object
array, None elsewhere; `info["_final_obs"]` marks the rows), as `SyncVectorEnv` does in that mode.
`NavGymEnv` returns the final observation itself (a single gymnasium env's contract) and expects
`reset()`; stepping on without it continues from the env's own auto-reset, as the vector env does.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import otd3_jax.env
from otd3_jax.env import NavEnv
from otd3_jax.env.observation import ObsLayout

INFO_KEYS = ("overridden", "goals", "static_collisions", "ped_collisions", "timeouts")


def observation_space(nav: NavEnv) -> spaces.Box:
    """The Box of one observation (D,) float32: [-1, 1] for cosines, sines and wheel speeds (saturated
    at the wheel limit), [0, 1] for the lidar and the collision flag, unbounded elsewhere."""
    lay = ObsLayout.of(nav.params)
    low = np.full(lay.size, -np.inf, np.float32)
    high = np.full(lay.size, np.inf, np.float32)

    def bound(sl, lo, hi):
        low[sl], high[sl] = lo, hi

    bound(lay.heading, -1.0, 1.0)
    bound(lay.wheels, -1.0, 1.0)
    bound(lay.collision, 0.0, 1.0)
    bound(slice(lay.lidar.start, lay.lidar_history.stop), 0.0, 1.0)
    if lay.guided:
        bound(slice(lay.guide.start, lay.guide.start + 2), -1.0, 1.0)
    g = lay.goal_block.start
    bound(slice(g + 3, g + 5), -1.0, 1.0)
    return spaces.Box(low, high, dtype=np.float32)


def action_space(nav: NavEnv) -> spaces.Box:
    """The Box of one action (A,) in [-1, 1] (scaled by the velocity bounds inside the env)."""
    return spaces.Box(-1.0, 1.0, (nav.action_size,), np.float32)


def _make(scenario: str, env: NavEnv | None, options: dict) -> NavEnv:
    if env is not None and options:
        raise ValueError(f"env options {sorted(options)} with env=...: pass one or the other")
    return otd3_jax.env.make(scenario, **options) if env is None else env


class NavGymEnv(gymnasium.Env):
    """One copy of the navigation env as a `gymnasium.Env`.

    Args:
      scenario: a preset name or YAML path (`otd3_jax.env.make`).
      render_mode: None or "rgb_array" (`render()` returns an (H, W, 3) uint8 frame from
        `otd3_jax.env.viewer`).
      env: an already built NavEnv instead of `scenario` and options.
      **options: env options for `make` (e.g. num_beams=36, safety_filter=True).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scenario: str = "train-crowded", render_mode: str | None = None, env: NavEnv | None = None,
                 **options: Any):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r} is invalid: must be None or one of "
                             f"{self.metadata['render_modes']}")
        self.nav = _make(scenario, env, options)
        self.render_mode = render_mode
        self.observation_space = observation_space(self.nav)
        self.action_space = action_space(self.nav)
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.nav.params.dt}
        self._reset_fn = jax.jit(self.nav.reset)
        self._step_fn = jax.jit(self.nav.step)
        self._state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """A fresh scene, pose, pedestrians and goal, drawn from the env's NumPy generator (seeded by `seed`)."""
        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._state = self._reset_fn(key)
        return np.asarray(self._state.obs), {}

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One control period. Returns the transition's next observation (before any auto-reset)."""
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        st = self._step_fn(self._state, jnp.asarray(action, jnp.float32))
        self._state = st
        out = jax.device_get((st.done, st.reward, st.info, st.metrics))  # NumPy from here.
        done, reward, st_info, metrics = out
        truncated = bool(st_info["truncation"] > 0)
        terminated = bool(done > 0) and not truncated
        info = {k: float(st_info[k] if k == "overridden" else metrics[k]) for k in INFO_KEYS}
        info["is_success"] = bool(metrics["goals"] > 0)
        return st_info["last_obs"], float(reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The current state as an (H, W, 3) uint8 RGB frame (render_mode="rgb_array"), else None."""
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        from otd3_jax.env.viewer import frame_to_array

        return frame_to_array(self._state, self.nav.params)


class NavVectorEnv(VectorEnv):
    """`num_envs` copies stepped by the env's `step_batch`, as a `gymnasium.vector.VectorEnv`
    (autoreset mode SAME_STEP, see the module docstring).

    `reset(seed=s)` with an int draws copy i from `jax.random.split(PRNGKey(s), num_envs)[i]`
    (what `jax.vmap(env.reset)` of those keys gives); a list seeds copy i with `PRNGKey(seed[i])`;
    None draws a seed from the env's NumPy generator.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int, scenario: str = "train-crowded", env: NavEnv | None = None, **options: Any):
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs} is invalid: must be >= 1")
        self.nav = _make(scenario, env, options)
        self.num_envs = num_envs
        self.single_observation_space = observation_space(self.nav)
        self.single_action_space = action_space(self.nav)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._reset_fn = jax.jit(jax.vmap(self.nav.reset))
        self._step_fn = jax.jit(self.nav.step_batch)
        self._state = None

    def _keys(self, seed) -> jax.Array:
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed has {len(seed)} entries for num_envs={self.num_envs}")
            return jnp.stack([jax.random.PRNGKey(int(s)) for s in seed])
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        return jax.random.split(jax.random.PRNGKey(int(seed)), self.num_envs)

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Every copy freshly drawn (see the class docstring for the keys)."""
        super().reset(seed=seed if isinstance(seed, int) else None)
        self._state = self._reset_fn(self._keys(seed))
        return np.asarray(self._state.obs), {}

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """One control period for every copy: (obs, rewards, terminated, truncated, info), leading axis num_envs."""
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        st = self._step_fn(self._state, jnp.asarray(actions, jnp.float32))
        self._state = st
        done = np.asarray(st.done) > 0
        truncated = np.asarray(st.info["truncation"]) > 0
        terminated = done & ~truncated
        final = np.full(self.num_envs, None, dtype=object)
        last = np.asarray(st.info["last_obs"])
        for i in np.flatnonzero(done):
            final[i] = last[i]
        info: dict[str, Any] = {"final_obs": final, "_final_obs": done}
        every = np.ones(self.num_envs, bool)
        for k in INFO_KEYS:
            info[k] = np.asarray(st.info["overridden"] if k == "overridden" else st.metrics[k])
            info[f"_{k}"] = every
        return np.asarray(st.obs), np.asarray(st.reward), terminated, truncated, info
