"""The navigation environment as a brax `Env`: reset, step, auto-reset (docs/method.md D1–D10).

One env object holds no state, only static parameters and default data; everything that changes
lives in `brax.envs.base.State`. Vectorise with `env.step_batch` (= `jax.vmap(env.step)`, faster).

- `state.pipeline_state`: `EnvState` (pose, twist, goal, scene, pedestrians, scenario, key, ...).
- `state.obs`: (observation_size,) float32, layout in `otd3_jax.env.observation`.
- `state.reward`, `state.done`: () float32; `done` is 1 at any episode end.
- `state.info["truncation"]`: 1 on a time-out (bootstrap through it; not terminal).
- `state.info["last_obs"]`: the observation *before* the auto-reset (the true next observation of
  the transition); equal to `state.obs` when the episode did not end. On a collision its lidar part
  is the previous step's scan (the transition is terminal, so it never feeds a bootstrap).
- `state.info["overridden"]`: 1 when the safety filter replaced the action (by zero velocity, or with
  "evade" by another candidate twist).
- `state.info["d0"]`, `state.info["start"]`: the episode's initial straight-line goal distance and position.
- `state.metrics`: per-step counts `goals`, `static_collisions`, `ped_collisions`, `timeouts`,
  `overrides`, `unsafe_kept` ("evade": the policy's own unsafe twist was executed as the best
  candidate there was), `episodes` (each 0 or 1 for one copy).
- `step` updates `info` and `metrics` rather than rebuilding them (`merge_step`): keys a wrapper
  added (brax's training wrappers: `steps`, `episode_metrics`, `first_obs`, ...) are kept, so brax's
  own trainers run on this env (docs/brax.md).

Episode semantics (D3): an episode is one goal attempt. It ends on arrival (terminal, +2500), on a
collision (terminal, -2500) or at the time limit (truncation). After arrival or time-out the robot
keeps its pose and gets the next goal from where it is; after a collision it respawns at a random
free pose (with a freshly drawn scene when the scenario is randomised, and new pedestrians).
Every copy draws from its own key: no cached first state is ever replayed.

Safety filter (D6, D13): `EnvParams.safety_source` "oracle" reads the scene and the pedestrians'
true state (`_predicted_clearance`, privileged); "scan" reads only the current and previous lidar
scans, their odometry poses and the twist (`otd3_jax.env.safety`). Sensors (D14): "realistic"
corrupts every scan, adds odometry noise to the measured twist and executes each action one step
late (`otd3_jax.env.sensors`, `EnvState.pending`).

Path hint (`EnvParams.path_hint`, not in the paper, `otd3_jax.env.planner`): when a goal is set, a
geodesic distance field over the static map is computed for it (`EnvState.path_field`); every step
the observation also carries the bearing of the waypoint it gives and the path length left, and D4's
bearing, speed and progress terms are taken towards that waypoint and along that length (`d0` is then
the path length at the start; `info["d0"]` stays the straight-line distance).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.env import fastrand
from otd3_jax._quiet import Env, State

from otd3_jax.env import kinematics, lidar, observation, pedestrians, planner, safety, sensors
from otd3_jax.env.reward import reward as compute_reward
from otd3_jax.env.scenarios import ScenarioSpec, draw_layout, get_spec, get_specs, to_data
from otd3_jax.env.scene import (inside_bounds, materialize, ped_clearance, ped_clearance_ahead, ped_clearance_xy,
                                pick_best, static_clearance, static_clearance_xy)
from otd3_jax.env.types import EnvParams, EnvState, RewardCoefs, ScenarioData, Scene

EVADE_DIRECTIONS = safety.EVADE_DIRECTIONS  # Candidate escape translations of the "evade" safety fallback.
METRIC_KEYS = ("goals", "static_collisions", "ped_collisions", "timeouts", "overrides", "unsafe_kept", "episodes")


def sample_goal(key: jax.Array, scene: Scene, position: jax.Array, params: EnvParams) -> jax.Array:
    """A goal (2,) in free space (clearance `goal_clearance`), goal_min_dist..goal_max_dist away.

    Candidates are drawn in an annulus around the robot; the first valid one wins. When none of
    `spawn_tries` is valid (rare, cramped layouts) the in-arena candidate with most clearance is used.
    """
    n = params.spawn_tries
    u = fastrand.uniform(key, (2, n))
    r = jnp.sqrt(params.goal_min_dist**2 + u[0] * (params.goal_max_dist**2 - params.goal_min_dist**2))
    a = (2.0 * u[1] - 1.0) * jnp.pi
    x, y = position[0] + r * jnp.cos(a), position[1] + r * jnp.sin(a)
    clear = static_clearance_xy(scene, x, y)
    inside = inside_bounds(scene, jnp.stack([x, y], -1), params.goal_clearance)
    ok = inside & (clear >= params.goal_clearance)
    score = jnp.where(ok, 1e3 - jnp.arange(n), jnp.where(inside, clear, -1e3))
    return jnp.stack(pick_best(score, x, y))


def sample_pose(key: jax.Array, scene: Scene, peds, params: EnvParams) -> jax.Array:
    """A free robot pose (3,): clearance robot_radius + 0.3 m to static geometry and pedestrians."""
    need = params.robot_radius + 0.3
    lo, hi = scene.bounds[:2] + need, scene.bounds[2:] - need
    n = params.spawn_tries
    u = fastrand.uniform(key, (3, n))
    x, y = lo[0] + u[0] * (hi[0] - lo[0]), lo[1] + u[1] * (hi[1] - lo[1])
    clear = jnp.minimum(static_clearance_xy(scene, x, y), ped_clearance_xy(peds, x, y, params.ped_radius))
    score = jnp.where(clear >= need, 1e3 - jnp.arange(n), clear)
    return jnp.stack(pick_best(score, x, y, (2.0 * u[2] - 1.0) * jnp.pi))


def step_batch(env: Env):
    """The batched step of any brax env: `env.step_batch` where it has one, else `jax.vmap(env.step)`."""
    return getattr(env, "step_batch", None) or jax.vmap(env.step)


def replace_rows(mask: jax.Array, fn, source, base, chunk: int):
    """`base` with row i replaced by fn(row i of `source`) where mask[i], computing fn only for those rows.

    Args:
      mask: (n,) bool, the rows to replace.
      fn: one row of `source` -> one row of `base` (vmapped over the gathered rows).
      source: pytree of arrays with leading axis n, fn's input.
      base: pytree of arrays with leading axis n.
      chunk: rows per pass (static); passes run while rows are pending, none when mask is all False.
    """
    n = mask.shape[0]

    def one_pass(carry):
        pending, tree = carry
        idx = jnp.nonzero(pending, size=chunk, fill_value=n)[0]  # n: a padding slot, dropped below.
        safe = jnp.minimum(idx, n - 1)
        rows = jax.vmap(fn)(jax.tree.map(lambda x: x[safe], source))
        tree = jax.tree.map(lambda t, r: t.at[idx].set(r, mode="drop"), tree, rows)
        return pending.at[idx].set(False, mode="drop"), tree

    return jax.lax.while_loop(lambda c: jnp.any(c[0]), one_pass, (mask, base))[1]


def merge_step(state: State, out: State) -> State:
    """`state` updated with the step's result `out`: brax's `Env.step` convention.

    `info` and `metrics` are updated, not rebuilt: the keys a wrapper put there (brax's
    `EpisodeWrapper` `steps` / `episode_metrics`, `AutoResetWrapper` `first_obs`, `EvalWrapper`'s
    `metrics["reward"]`, ...) survive the step, and the env's own keys take `out`'s values.
    """
    return state.replace(pipeline_state=out.pipeline_state, obs=out.obs, reward=out.reward, done=out.done,
                         metrics={**state.metrics, **out.metrics}, info={**state.info, **out.info})


class NavEnv(Env):
    """Omnidirectional robot with a 360° lidar among pedestrians (docs/method.md §1–§3).

    Observation: (observation_size,) float32, see `otd3_jax.env.observation` for the layout.
    Action: (3,) in [-1, 1] for `omni` (vx, vy, omega scaled by v_max, v_max, omega_max) or (2,)
    for `unicycle` (forward speed, omega).
    """

    def __init__(self, params: EnvParams, spec: ScenarioSpec, coefs: RewardCoefs | None = None):
        self.params = params
        self.spec = spec
        self.scenario = to_data(spec, params)
        self.coefs = RewardCoefs() if coefs is None else coefs
        self.layout = observation.ObsLayout.of(params)

    def scenario_data(self, name: str | ScenarioSpec) -> ScenarioData:
        """Data of a scenario (preset name, YAML path or spec) in this env's shapes: pass it to
        `reset_with` (curriculum stages, evaluation) without recompiling. ValueError if it does not fit."""
        return to_data(name if isinstance(name, ScenarioSpec) else get_spec(name), self.params)

    def scenario_layouts(self, name: str) -> list[ScenarioData]:
        """Data of every layout of a scenario name (one, or a layout list's 32 / 64) in this env's shapes."""
        return [to_data(s, self.params) for s in get_specs(name)]

    def scenario_batch(self, names: list[str] | str, n: int) -> ScenarioData:
        """Per-copy data (n, ...) for the layouts of `names` (a name or a list): copy i in layout i mod count."""
        datas = [d for name in ([names] if isinstance(names, str) else names) for d in self.scenario_layouts(name)]
        idx = np.arange(n) % len(datas)
        return jax.tree.map(lambda *xs: jnp.stack(xs)[idx], *datas)

    # ------------------------------------------------------------------ brax Env interface
    @property
    def observation_size(self) -> int:
        return self.layout.size

    @property
    def action_size(self) -> int:
        return self.params.action_size

    @property
    def backend(self) -> str:
        return "otd3_jax"

    def reset(self, rng: jax.Array) -> State:
        """A fresh state: scene, pose, pedestrians, goal drawn from `rng`."""
        return self.reset_with(rng, self.scenario, self.coefs)

    def reset_with(self, rng: jax.Array, scenario: ScenarioData, coefs: RewardCoefs | None = None) -> State:
        """`reset` for given scenario data (curriculum, evaluation) without recompiling."""
        coefs = self.coefs if coefs is None else coefs
        es = self._with_path(self._respawn(rng, scenario, coefs))
        obs = self._observe(es)
        zero = jnp.zeros((), jnp.float32)
        info = dict(truncation=zero, last_obs=obs, overridden=zero, d0=self._straight_d0(es), start=es.start)
        return State(pipeline_state=es, obs=obs, reward=zero, done=zero,
                     metrics={k: zero for k in METRIC_KEYS}, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        """One control period `dt` (D2): safety filter, substeps with collision checks, reward, auto-reset."""
        adv = self._advance(state.pipeline_state, action)
        after = self._after_episode(adv)
        nxt = jax.tree.map(lambda a, b: jnp.where(adv["done"], a, b), after, adv["stepped"])
        out = self._sense(state.pipeline_state, adv, nxt)
        return merge_step(state, out.replace(obs=jnp.where(adv["done"], self._observe(out.pipeline_state), out.obs)))

    def step_batch(self, state: State, action: jax.Array, chunk: int | None = None) -> State:
        """`jax.vmap(self.step)` for a batch of copies (leading axis), with the auto-reset compacted.

        The result equals `jax.vmap(self.step)(state, action)` (same keys, same draws). Only the few
        copies whose episode ended this step pay for a respawn / new goal: they are gathered in chunks
        of `chunk` rows, reset, and scattered back; a step where no
        episode ended does none of that work. Under `vmap` every copy computed the reset and a
        select kept it or not (measured ~8 of ~17 ms per step at 4096 copies, 360 beams).

        Args:
          state: batched State, leading axis n.
          action: (n, action_size).
          chunk: rows reset per pass (static; default max(n // 16, min(n, 8))).
        """
        adv = jax.vmap(self._advance)(state.pipeline_state, action)
        n = adv["done"].shape[0]
        chunk = max(n // 16, min(n, 8)) if chunk is None else chunk
        nxt = replace_rows(adv["done"], self._after_episode, adv, adv["stepped"], chunk)
        # One fence around the whole batch of scans: under vmap, a fence per copy becomes a while
        # loop with a per-copy predicate, i.e. a (n, num_beams) select and a zero fill per step.
        scan_all = lambda: jax.vmap(lambda s, k: self._scan(s, k, fence=False))(nxt, adv["k_noise"])  # noqa: E731
        ranges = materialize(scan_all, nxt.pose[:1, 0])
        out = jax.vmap(self._sense)(state.pipeline_state, adv, nxt, ranges)
        # obs equals last_obs except where an episode ended: observe only those rows again.
        return merge_step(state, out.replace(obs=replace_rows(adv["done"], self._observe, out.pipeline_state, out.obs,
                                                              chunk)))

    # ------------------------------------------------------------------ the three parts of a step
    def _advance(self, es: EnvState, action: jax.Array) -> dict:
        """Filter, substeps, episode end: the stepped EnvState and the step's flags and draws."""
        p = self.params
        # One threefry call per step; the many draws below are hashed from its seed (see fastrand).
        key, sub = jax.random.split(es.key)
        k_ped, k_wp, k_noise, k_goal, k_respawn = fastrand.split(sub, 5)

        # EXECUTE: the twist the wheels can really give (D1). Realistic sensors (D14): the action
        # chosen now is executed at the next step; this step executes the one chosen before. The
        # filter sits at the base and checks the twist when it is executed, with the newest scan.
        body, wheels = self.executed_twist(es, action)
        overridden = unsafe_kept = jnp.zeros((), bool)
        if p.safety_filter:
            safe_body, safe_wheels, overridden, unsafe_kept = self._filter(es, body, wheels)
            if p.filter_off_share > 0:  # This copy's episode without the filter: the asked twist, no override.
                on = ~es.filter_off[0]
                safe_body, safe_wheels = jnp.where(on, safe_body, body), jnp.where(on, safe_wheels, wheels)
                overridden, unsafe_kept = overridden & on, unsafe_kept & on
            body, wheels = safe_body, safe_wheels

        # SUBSTEPS: robot and pedestrians move; collisions checked at every substep (D2).
        sub_dt = p.dt / p.substeps
        v_pref = pedestrians.preferred_velocity(es.peds, k_ped, es.scenario, p.dt)

        def substep(carry, _):
            pose, peds, hit_static, hit_ped, blocked = carry
            moving = ~(hit_static | hit_ped)
            new_pose = jnp.where(moving, kinematics.integrate(pose, body, sub_dt), pose)
            new_peds, blk = pedestrians.move(peds, v_pref, es.scene, new_pose[:2], p.robot_radius, p.ped_radius,
                                             sub_dt, p.ped_model, es.scenario.ped_model)
            hs = (static_clearance(es.scene, new_pose[:2]) < p.robot_radius) | ~inside_bounds(
                es.scene, new_pose[:2], p.robot_radius)
            hp = ped_clearance(new_peds, new_pose[:2], p.ped_radius) < p.robot_radius
            return (new_pose, new_peds, hit_static | (moving & hs), hit_ped | (moving & hp & ~hs), blocked | blk), None

        f = jnp.zeros((), bool)
        carry = (es.pose, es.peds, f, f, jnp.zeros(es.peds.mask.shape, bool))
        for _ in range(p.substeps):  # Unrolled: lets XLA fuse across substeps (measured ~1.3x faster than a scan).
            carry, _ = substep(carry, None)
        pose, peds, hit_static, hit_ped, blocked = carry
        peds = pedestrians.renew_waypoints(peds, k_wp, es.scene, es.scenario, blocked, p.ped_radius)
        collided = hit_static | hit_ped
        twist = kinematics.body_to_world(body, pose[2])
        if p.realistic:  # Odometry measures the executed twist with noise (D14).
            twist = sensors.noisy_twist(twist, fastrand.split(k_noise, 2)[1], es.sensor_noise)

        # EPISODE END (D3): arrival depends on the pose only, so it is known before sensing.
        arrived = (jnp.linalg.norm(es.goal - pose[:2]) < p.goal_radius) & ~collided
        t = es.t + 1
        timeout = (t >= p.episode_steps) & ~collided & ~arrived
        stepped = es.replace(pose=pose, twist=twist, wheel_speeds=wheels, t=t, collided=collided, peds=peds, key=key,
                             pending=action if p.realistic else es.pending)
        return dict(stepped=stepped, hit_static=hit_static, hit_ped=hit_ped, collided=collided, arrived=arrived,
                    timeout=timeout, done=collided | arrived | timeout, overridden=overridden,
                    unsafe_kept=unsafe_kept, k_noise=k_noise,
                    k_goal=k_goal, k_respawn=k_respawn)

    def executed_twist(self, es: EnvState, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(body twist (3,), wheel speeds) the step executes for `action`, before the safety filter (D1):
        realistic sensors' latency executes the action chosen at the step before (`es.pending`)."""
        p = self.params
        return kinematics.execute(es.pending if p.realistic and sensors.LATENCY else action, p)

    def _after_episode(self, adv: dict) -> EnvState:
        """AUTO-RESET (D3): new goal from here after arrival / time-out; respawn after a collision."""
        p, stepped = self.params, adv["stepped"]
        pose = stepped.pose
        next_goal = self._restart(stepped, sample_goal(adv["k_goal"], stepped.scene, pose[:2], p))
        respawn = self._respawn(adv["k_respawn"], stepped.scenario, stepped.coefs, scan=False, key=stepped.key)
        return self._with_path(jax.tree.map(lambda a, b: jnp.where(adv["collided"], a, b), respawn, next_goal))

    @staticmethod
    def _restart(es: EnvState, goal: jax.Array) -> EnvState:
        """es with a new episode begun from its pose towards `goal` (2,) (before `_with_path`)."""
        return es.replace(goal=goal, d0=jnp.linalg.norm(goal - es.pose[:2]), start=es.pose[:2],
                          t=jnp.zeros_like(es.t), collided=jnp.zeros((), bool))

    def _with_path(self, es: EnvState) -> EnvState:
        """es with the path hint's field for its goal and d0 = the path length from its pose (path_hint only)."""
        if not self.params.path_hint:
            return es
        field = planner.distance_field(es.scene, es.goal, self.params)
        _, length = planner.waypoint(field, es.scene, es.pose[:2], es.goal, self.params)
        return es.replace(path_field=field, d0=length)

    def _straight_d0(self, es: EnvState) -> jax.Array:
        """The episode's straight-line start distance (es.d0 is the path length with the path hint)."""
        return jnp.linalg.norm(es.goal - es.start) if self.params.path_hint else es.d0

    def with_goal(self, state: State, goal: jax.Array) -> State:
        """A single-copy state whose current episode is restarted from its pose towards `goal` (2,)."""
        es = self._with_path(self._restart(state.pipeline_state, goal))
        info = {**state.info, "d0": self._straight_d0(es), "start": es.start}
        return state.replace(pipeline_state=es, obs=self._observe(es), info=info)

    def _guide(self, es: EnvState, pose: jax.Array) -> tuple[jax.Array, jax.Array] | tuple[None, None]:
        """(aim, path length) of the path hint at `pose` for es's goal; (None, None) without it."""
        if not self.params.path_hint:
            return None, None
        return planner.waypoint(es.path_field, es.scene, pose[:2], es.goal, self.params)

    def _scan(self, es: EnvState, key: jax.Array, fence: bool = True) -> jax.Array:
        """The lidar scan (num_beams,) from es's pose, scene and pedestrians (realistic: as the sensor reads it).

        With `_reads_twice`: (2, num_beams), the reading and a second, independent reading of the same
        ranges (see `_reads_twice`).
        """
        p = self.params
        ranges = lidar.scan(es.scene, es.pose[:2], es.pose[2], p.num_beams, p.max_range, es.peds, p.ped_radius,
                            p.lidar_noise_std, key, fence)
        return self._readings(ranges, key, es.sensor_noise)

    @property
    def _reads_twice(self) -> bool:
        """Whether a fresh scan history (a respawn) needs a second reading as its previous scan: with
        realistic sensors the scan-only filter confirms a return only when the previous scan had it, so
        the previous scan of a robot that has just been placed (standing) must be an independent reading,
        not the same one, or its spurious returns would count."""
        return self.params.scan_history and self.params.realistic

    def _readings(self, ranges: jax.Array, key: jax.Array, noise: jax.Array) -> jax.Array:
        """`_read` of true ranges (num_beams,), or with `_reads_twice` two independent readings (2, num_beams)."""
        first = self._read(ranges, key, noise)
        if not self._reads_twice:
            return first
        return jnp.stack([first, sensors.corrupt_scan(ranges, fastrand.split(key, 3)[2], noise, self.params.max_range)])

    def _read(self, ranges: jax.Array, key: jax.Array, noise: jax.Array) -> jax.Array:
        """The sensor's reading (num_beams,) of true ranges: themselves (ideal), or corrupted (realistic, D14)."""
        if not self.params.realistic:
            return ranges
        return sensors.corrupt_scan(ranges, fastrand.split(key, 2)[0], noise, self.params.max_range)

    def _sense(self, es: EnvState, adv: dict, nxt: EnvState, ranges: jax.Array | None = None) -> State:
        """SENSE AND REWARD (eq. 19, D4) for the transition es -> stepped and the next state nxt.

        `ranges`: nxt's scan when the caller made it (default: scanned here). Returns the step's
        State with `obs` = last_obs; the caller observes `nxt` where done.
        """
        p, stepped, collided, done = self.params, adv["stepped"], adv["collided"], adv["done"]
        # One scan serves both the transition and the next state: unless the robot collided, both
        # have the same pose, scene and pedestrians.
        ranges = self._scan(nxt, adv["k_noise"]) if ranges is None else ranges
        ranges, again = (ranges[0], ranges[1]) if self._reads_twice else (ranges, ranges)
        aim, length = self._guide(es, stepped.pose)
        r, _ = compute_reward(stepped.pose, stepped.twist, jnp.min(ranges), es.goal, es.d0, collided, es.coefs,
                              p.robot_radius, p.v_max, p.goal_radius, aim, length)
        hist = es.lidar_hist
        if p.lidar_history:  # Shift in the scan this step started from; a respawn starts a fresh history.
            hist = jnp.concatenate([observation.pooled(es.lidar, p)[None], es.lidar_hist[:-1]])
            fresh = jnp.broadcast_to(observation.pooled(ranges, p), hist.shape)
            nxt = nxt.replace(lidar_hist=jnp.where(collided, fresh, hist))
        nxt = nxt.replace(lidar=ranges)
        if p.scan_history:  # The scan this step started from, and its pose, become the previous one.
            nxt = nxt.replace(scan_prev=jnp.where(collided, again, es.lidar),
                              pose_prev=jnp.where(collided, nxt.pose, es.pose))
        seen = stepped.replace(lidar=jnp.where(collided, es.lidar, ranges), lidar_hist=hist)
        # The scan pair the filter reads next. A collision's last obs keeps the pair before the step, placed
        # at the collision pose: that obs is terminal (its value is never bootstrapped), so nothing learns from it.
        if p.observe_escape:
            seen = seen.replace(scan_prev=jnp.where(collided, es.scan_prev, es.lidar),
                                pose_prev=jnp.where(collided, es.pose_prev, es.pose))
        last_obs = self._observe(seen, None if aim is None else observation.guide_features(stepped.pose, aim, length))

        fl = lambda x: x.astype(jnp.float32)  # noqa: E731
        metrics = dict(goals=fl(adv["arrived"]), static_collisions=fl(adv["hit_static"]),
                       ped_collisions=fl(adv["hit_ped"]), timeouts=fl(adv["timeout"]),
                       overrides=fl(adv["overridden"]), unsafe_kept=fl(adv["unsafe_kept"]), episodes=fl(done))
        info = dict(truncation=fl(adv["timeout"]), last_obs=last_obs, overridden=fl(adv["overridden"]),
                    d0=self._straight_d0(nxt), start=nxt.start)
        return State(pipeline_state=nxt, obs=last_obs, reward=r.astype(jnp.float32), done=fl(done),
                     metrics=metrics, info=info)

    # ------------------------------------------------------------------ helpers
    def is_safe(self, es: EnvState, body: jax.Array) -> jax.Array:
        """Safety filter (D6, Algorithm 1 lines 10-14): is the pose predicted after dt free, and kept
        clear of pedestrians over the safety horizon? ()"""
        free, steps, _ = self._predicted_clearance(es, body[None])
        return safety.safe_twists(free, steps, self.params)[0]

    def _predicted_clearance(self, es: EnvState, bodies: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(statically free, steps clear of pedestrians, pedestrian clearance), each (C,), for twists bodies (C, 3):
        the oracle source (privileged, D13: it reads es.scene and es.peds; `safety.scan_clearance` is the scan's).

        Statically free: the pose predicted after dt is inside the arena and off static geometry by
        robot_radius + safety_margin. "stop" checks pedestrians' current discs at that pose (D6);
        "evade" also where they will be at their current velocity after each of the safety_horizon
        actions, the robot holding its twist, so that the filter acts before a pedestrian reaches it.
        Steps clear: the leading actions (0..safety_horizon) with the margin kept; clearance: the smallest.
        All candidates and actions go through two fenced queries (one static, one pedestrian): a
        query per candidate and action cost about 3x the rest of an env step (bench_env).
        """
        p = self.params
        need = p.robot_radius + p.safety_margin
        pose, px, py = safety.predicted_poses(es.pose, bodies, p)  # (3, C), (H, C), (H, C)
        free = inside_bounds(es.scene, pose[:2].T, need) & (static_clearance_xy(es.scene, pose[0], pose[1]) >= need)
        dt = p.dt if p.safety_fallback == "evade" else None
        clear = jax.lax.cummin(ped_clearance_ahead(es.peds, px, py, p.ped_radius, dt), axis=0)  # (H, C)
        return free, jnp.sum(clear >= need, axis=0, dtype=jnp.int32), clear[-1]

    def safety_filter(self, es: EnvState, body: jax.Array, wheels: jax.Array
                      ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(body, wheels, overridden): the twist executed for the policy's `body` twist (3,) (D6).

        An unsafe twist is replaced by zero velocity ("stop", the paper's hold-pose rule) or, with
        "evade", by the best of the candidates (the policy's twist, zero, then EVADE_DIRECTIONS
        full-speed body-frame translations) that are free after dt and clear of pedestrians for at
        least one action: clear for most actions of the horizon, then farthest from pedestrians; zero
        when none is. With a horizon of 1 the policy's own unsafe twist never qualifies. A stopped
        robot is still walked into by pedestrians that do not see it (most eval-3 failures).
        """
        return self._filter(es, body, wheels)[:3]

    def shielded_action(self, es: EnvState, action: jax.Array, source: str | None = None
                        ) -> tuple[jax.Array, jax.Array]:
        """(`action` (action_size,) as the safety filter would pass it if executed now (no latency), and
        whether the filter overrides it ()): itself where the filter keeps its twist, else the action of
        the twist the filter executes instead (a shielded demonstrator's label, `learner.demo_shield`;
        the flag, `learner.demo_skip_unsafe`). `source="oracle"` decides with the simulator's pedestrians
        whatever the env's own source (`learner.demo_filter_source`: a privileged teacher, training only)."""
        body, _, overridden, _ = self._filter(es, *kinematics.execute(action, self.params), source)
        return jnp.where(overridden, kinematics.body_twist_to_action(body, self.params), action), overridden

    def filter_escape(self, es: EnvState, action: jax.Array, source: str | None = None
                      ) -> tuple[jax.Array, jax.Array]:
        """(the action (action_size,) of the twist the filter executes for `action` at this step, and whether
        it is an escape ()): the filter replaced the twist the step executes (`executed_twist`: the pending
        action under realistic sensors' latency, as the step's own filter checks) by a moving candidate, not
        the stop. `source="oracle"` decides with the simulator's pedestrians (`learner.escape_source`: a
        privileged teacher's escapes as training labels only)."""
        body, wheels, overridden, _ = self._filter(es, *self.executed_twist(es, action), source)
        return kinematics.body_twist_to_action(body, self.params), overridden & (jnp.max(jnp.abs(wheels)) > 1e-6)

    def _filter(self, es: EnvState, body: jax.Array, wheels: jax.Array, source: str | None = None
                ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """`safety_filter` and a fourth flag (): the policy's twist was unsafe, and kept as the best candidate.

        The decision reads `source` (default `EnvParams.safety_source`): the oracle
        (`_predicted_clearance`) or the scans (`safety.scan_clearance`: the current and previous scan,
        their odometry poses, the twists); one rule (`safety.select_twist`) picks the executed twist for both.
        """
        p = self.params
        if (source or p.safety_source) == "scan":
            return safety.scan_filter(es.lidar, es.scan_prev, es.pose, es.pose_prev, body, wheels, p)
        candidates = safety.candidate_twists(body, wheels, p)
        free, steps, clear = self._predicted_clearance(es, jnp.stack([b for b, _ in candidates]))
        return safety.select_twist(candidates, free, steps, clear, p)

    def _respawn(self, seed: jax.Array, scenario: ScenarioData, coefs: RewardCoefs, scan: bool = True,
                 key: jax.Array | None = None) -> EnvState:
        """A fresh EnvState drawn from `seed` (key or fastrand seed); lidar scanned when `scan`.

        `key` is the state's next PRNG key (default: derived from `seed`, which must then be a key).
        """
        if key is None:
            key, seed = jax.random.split(seed)
        key_state = key
        k_scene, k_peds, k_pose, k_goal, k_noise = fastrand.split(seed, 5)
        p = self.params
        scene, scenario = draw_layout(k_scene, scenario, p.randomize_layouts, p.procgen_layouts)
        peds = pedestrians.init(k_peds, scene, scenario, p.max_peds, p.ped_radius)
        pose = sample_pose(k_pose, scene, peds, p)
        goal = sample_goal(k_goal, scene, pose[:2], p)
        noise = jnp.zeros((0,), jnp.float32)
        if p.realistic:  # Drawn from its own seed (a sixth split): the five above stay as they were.
            noise = sensors.levels(fastrand.split(seed, 6)[5], p.sensor_randomize)
        filter_off = jnp.zeros((0,), bool)
        if p.filter_off_share > 0:  # A seventh split, for the same reason.
            filter_off = fastrand.uniform(fastrand.split(seed, 7)[6], (1,)) < p.filter_off_share
        if scan:
            ranges = self._readings(lidar.scan(scene, pose[:2], pose[2], p.num_beams, p.max_range, peds,
                                               p.ped_radius, p.lidar_noise_std, k_noise), k_noise, noise)
        else:
            ranges = jnp.full((2, p.num_beams) if self._reads_twice else (p.num_beams,), p.max_range, jnp.float32)
        ranges, before = (ranges[0], ranges[1]) if self._reads_twice else (ranges, ranges)
        z3 = jnp.zeros(3, jnp.float32)
        hist = jnp.zeros((0, p.lidar_obs_size), jnp.float32)
        if p.lidar_history:
            hist = jnp.broadcast_to(observation.pooled(ranges, p), (p.lidar_history, p.lidar_obs_size))
        G = p.path_grid if p.path_hint else 0
        hb = p.num_beams if p.scan_history else 0
        return EnvState(scan_prev=before[:hb], pose_prev=pose[:3 if hb else 0],
                        pending=jnp.zeros((p.action_size if p.realistic else 0,), jnp.float32), sensor_noise=noise,
                        filter_off=filter_off,
                        lidar_hist=hist, path_field=jnp.zeros((G, G), jnp.float32), pose=pose, twist=z3, wheel_speeds=z3, goal=goal, d0=jnp.linalg.norm(goal - pose[:2]),
                        start=pose[:2], t=jnp.zeros((), jnp.int32), collided=jnp.zeros((), bool), lidar=ranges,
                        scene=scene, peds=peds, scenario=scenario, coefs=coefs, key=key_state)

    def _observe(self, es: EnvState, guide: jax.Array | None = None) -> jax.Array:
        """es's observation; `guide`: its path-hint block when the caller has it."""
        if self.params.path_hint and guide is None:
            guide = observation.guide_features(es.pose, *self._guide(es, es.pose))
        escape = None
        if self.params.observe_escape:
            # The pending action executes next (realistic sensors' latency): the chosen one starts after it.
            lead = (kinematics.execute(es.pending, self.params)[0]
                    if self.params.escape_after_pending and sensors.LATENCY else None)
            escape = safety.escape_features(es.lidar, es.scan_prev, es.pose, es.pose_prev, self.params, lead)
        return observation.observe(es.pose, es.twist, es.wheel_speeds, es.collided, es.lidar, es.goal, self.params,
                                   es.lidar_hist, guide, es.pending, escape)

    # ------------------------------------------------------------------ relabelling API (for HER)
    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        """Position reached, (..., 2)."""
        return observation.achieved_goal(obs)

    def relabel(self, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """Observation (..., D) with the goal block recomputed for `goal` (..., 2)."""
        return observation.relabel(obs, goal, self.params)

    def relabel_reward(self, next_obs: jax.Array, goal: jax.Array, d0: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(reward, arrived) of a transition ending in `next_obs` for a substitute goal (D4, D7)."""
        return observation.relabel_reward(next_obs, goal, d0, self.params, self.coefs)

    def relabel_transition(self, next_obs: jax.Array, goal: jax.Array, d0: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(reward, terminal) for a substitute goal: terminal on arrival or collision (D3, D7)."""
        r, arrived = self.relabel_reward(next_obs, goal, d0)
        return r, arrived | (next_obs[..., self.layout.collision] > 0.5)
