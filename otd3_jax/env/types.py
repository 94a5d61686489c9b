"""Data types of the navigation world.

Static parameters (`EnvParams`) are a frozen, hashable dataclass: they fix shapes, counts and
modes, i.e. everything that changes the compiled program. Everything that may differ per env copy
or per curriculum stage (scene geometry, pedestrian state, coefficients) is array data in
`flax.struct` dataclasses.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

ACTION_MODES = ("omni", "unicycle")
PED_MODELS = ("random_walk", "social_force")
# EnvParams.ped_model "mixed": both models compiled, each env copy walks by its ScenarioData.ped_model.
PED_MODEL_CHOICES = (*PED_MODELS, "mixed")
SAFETY_FALLBACKS = ("stop", "evade")
SAFETY_SOURCES = ("oracle", "scan")  # D13: the filter reads the simulator's truth, or the robot's scans.
# How the scan filter predicts motion (docs/method.md D6): per-sector range rates, associated segments, or both.
SCAN_MOTIONS = ("rate", "segments", "both")
SENSOR_MODELS = ("ideal", "realistic")  # D14, `otd3_jax.env.sensors`.


@dataclasses.dataclass(frozen=True)
class EnvParams:
    """Static (compile-time) parameters of the environment. docs/method.md D1, D2, D8, D9."""

    # Robot (D8).
    robot_radius: float = 0.2
    wheel_radius: float = 0.05
    wheel_base: float = 0.15  # L, centre-to-wheel distance.
    gear_ratio: float = 1.0  # f.
    v_max: float = 0.5
    omega_max: float = 2.0
    action_mode: str = "omni"
    # Time (D2).
    dt: float = 0.25
    substeps: int = 5
    episode_time: float = 60.0
    max_episode_steps: int = 0  # 0: derived as round(episode_time / dt).
    # Lidar (D8).
    num_beams: int = 360
    max_range: float = 3.5
    lidar_noise_std: float = 0.0
    obs_bins: int = 40  # 0 = raw beams in the observation.
    # Previous (pooled) scans also in the observation, newest first: 0 = eq. 19 exactly. One or two
    # let a policy see which way pedestrians move (a single scan cannot tell).
    lidar_history: int = 0
    # Goals (D8).
    goal_radius: float = 0.3
    goal_clearance: float = 0.4
    goal_min_dist: float = 1.0
    goal_max_dist: float = 5.0
    # Safety filter (D6).
    safety_filter: bool = False
    safety_margin: float = 0.05
    # What the filter executes instead of an unsafe action: "stop" (D6, the paper: zero velocity) or
    # "evade" (also checks pedestrians where they will be after dt; moves to the free candidate
    # pose farthest from them). See NavEnv.safety_filter.
    safety_fallback: str = "stop"
    # Actions of dt over which "evade" looks ahead: pedestrians at their current velocity, the robot
    # holding the twist. 1 = the next pose only. An action that is not clear over the whole horizon
    # is replaced by the candidate (itself included) that stays clear longest, then farthest.
    safety_horizon: int = 1
    # Training only: each respawn (and reset) draws, with this probability, that its copy runs without
    # the filter until its next respawn, so the network meets some of its own collisions while the
    # other copies learn from the filter's overrides. 0 = the filter on every copy (evaluations use 0).
    filter_off_share: float = 0.0
    # What the filter's decision reads (D13): "oracle" (privileged: the scene's geometry and the
    # pedestrians' true positions and velocities) or "scan" (the robot's current and previous lidar
    # scans, its twist and odometry only; `otd3_jax.env.safety`).
    safety_source: str = "oracle"
    # scan only: how moving returns are predicted (`otd3_jax.env.safety`): "rate" (per-sector range
    # rates along the beams), "segments" (small foreground segments associated between the two scans
    # by nearest world-frame centroid, moved at their centroid's velocity), or "both" (a segment's
    # velocity where it is associated, the range rate elsewhere).
    scan_motion: str = "both"
    # Sensors (D14, `otd3_jax.env.sensors`): "ideal" (noise-free, every beam returns, an action acts
    # at once) or "realistic" (range noise, dropped beams, spurious short returns, odometry velocity
    # noise, the action executed one step late).
    sensors: str = "ideal"
    # realistic only: each respawn draws every noise level uniformly in [0, 2 x nominal] (data, one
    # program), so that a policy trains over a range of sensors.
    sensor_randomize: bool = False
    # Realistic sensors: the scan filter bridges single-beam outliers of both scans first
    # (`safety.bridged`: spurious returns, dropped beams), the term that cost it most (docs/experiments.md).
    scan_despike: bool = True
    # Realistic sensors: a segment's centroid counts as moving beyond the deadband of the mean of its
    # returns (sigma / sqrt(beams), plus the shift of beams lost at an end), not of one reading's, which
    # reads walkers slower than ~0.5 m/s at 2 m as standing. On by default since 2026-12-24, with the
    # next option (chosen together on the dev split, docs/experiments.md); false: the filter before.
    scan_centroid_deadband: bool = True
    # Segment motion also for segments an end of which borders a nearer return (a walker partly hidden
    # by another, or behind a corner), not only for foreground ones: they were a third of the walker
    # returns left without a velocity (docs/experiments.md, 2026-12-24). False: foreground segments only.
    scan_occluded_segments: bool = True
    # Realistic sensors: also observe the action commanded at the last step, which the base executes at
    # this one (`EnvState.pending`; a robot knows what it sent). Without it the latency hides from the
    # learner which action a step's outcome belongs to.
    observe_pending: bool = False
    # Observe what the scan filter sees of the escapes (`safety.escape_features`): for zero and each of
    # the full-speed translations (EVADE_DIRECTIONS omni, one unicycle: 18 or 4 entries), the share of
    # the safety horizon it stays clear and its clearance, from the same scans, odometry and motion
    # prediction as the scan filter reads at the next step. The network can then tell when the filter
    # would act, and steer before it does (with realistic sensors' latency, the action chosen from this
    # observation is filtered one step later, against the next pair). Keeps the scan history. It
    # describes the scan filter whether or not that filter runs (oracle source, or the filter off).
    observe_escape: bool = False
    # Realistic sensors with observe_escape: the escapes are predicted from where the pending action
    # (`EnvState.pending`, executed during the next step) takes the robot, and from where the returns
    # will be then, one step on: the action chosen from this observation starts there, a step later.
    # Without it they describe escapes starting now, which the latency has already closed to the policy.
    # With the latency switched off (`sensors.LATENCY`, experiments.sensor_terms off=latency) nothing is
    # pending and the escapes start now; the NumPy runtime always shifts (a robot's base has the latency).
    escape_after_pending: bool = False
    # Path hint (not in the paper; see `planner`): observe, and be rewarded along, the direction of a
    # free path to the goal from a geodesic distance field over a path_grid x path_grid grid of the
    # static map, looking up to path_lookahead cells ahead. Goal-dependent: rules out HER.
    path_hint: bool = False
    path_grid: int = 32
    path_lookahead: int = 8
    # Wanted clearance (m, beyond the robot radius) of the hint's route; 0 = the shortest path. Above
    # PATH_MARGIN, cells nearer geometry cost more and a line must keep the clearance its ends have (up
    # to this), so the route runs through the middle of gaps instead of grazing corners (`planner`).
    path_clearance: float = 0.0
    # Pedestrians (D9): the model(s) compiled; "mixed" when the env's scenarios use both.
    ped_model: str = "random_walk"
    ped_radius: float = 0.25
    # Padded capacities (D10): scenes with fewer objects are masked.
    max_segments: int = 16  # Walls + 4 per box.
    max_circles: int = 4
    max_boxes: int = 3
    max_peds: int = 6
    # Compile the layout-randomisation path (needed when any scenario used with this env randomises).
    randomize_layouts: bool = True
    # Compile the procedural-layout generator (`procgen`; needed when a scenario of this env is procedural).
    procgen_layouts: bool = False
    # Sampling.
    spawn_tries: int = 16

    def __post_init__(self) -> None:
        checks = [
            ("robot_radius", self.robot_radius > 0, "> 0"),
            ("wheel_radius", self.wheel_radius > 0, "> 0"),
            ("wheel_base", self.wheel_base > 0, "> 0"),
            ("gear_ratio", self.gear_ratio > 0, "> 0"),
            ("v_max", self.v_max > 0, "> 0"),
            ("omega_max", self.omega_max > 0, "> 0"),
            ("dt", self.dt > 0, "> 0"),
            ("substeps", self.substeps >= 1, ">= 1"),
            ("episode_time", self.episode_time > 0, "> 0"),
            ("max_episode_steps", self.max_episode_steps >= 0, ">= 0 (0 = derived)"),
            ("num_beams", self.num_beams >= 1, ">= 1"),
            ("max_range", self.max_range > 0, "> 0"),
            ("lidar_noise_std", self.lidar_noise_std >= 0, ">= 0"),
            ("obs_bins", 0 <= self.obs_bins <= self.num_beams, f"in [0, num_beams={self.num_beams}]"),
            ("lidar_history", 0 <= self.lidar_history <= 8, "in [0, 8]"),
            ("goal_radius", self.goal_radius > 0, "> 0"),
            ("goal_clearance", self.goal_clearance >= 0, ">= 0"),
            ("goal_min_dist", self.goal_min_dist >= 0, ">= 0"),
            ("goal_max_dist", self.goal_max_dist > self.goal_min_dist, "> goal_min_dist"),
            ("safety_margin", self.safety_margin >= 0, ">= 0"),
            ("safety_horizon", 1 <= self.safety_horizon <= 16, "in [1, 16]"),
            ("filter_off_share", 0 <= self.filter_off_share < 1, "in [0, 1)"),
            ("ped_radius", self.ped_radius > 0, "> 0"),
            ("max_segments", self.max_segments >= 1, ">= 1"),
            ("max_circles", self.max_circles >= 1, ">= 1"),
            ("max_boxes", self.max_boxes >= 0, ">= 0"),
            ("max_peds", self.max_peds >= 0, ">= 0"),
            ("max_segments", self.max_segments >= 4 * self.max_boxes + 1, f">= 4 * max_boxes + 1 = {4 * self.max_boxes + 1}"),
            ("spawn_tries", self.spawn_tries >= 1, ">= 1"),
            ("path_grid", 4 <= self.path_grid <= 256, "in [4, 256]"),
            ("path_lookahead", 1 <= self.path_lookahead <= 32, "in [1, 32]"),
            ("path_clearance", 0 <= self.path_clearance <= 2, "in [0, 2] m"),
        ]
        for name, ok, allowed in checks:
            if not ok:
                raise ValueError(f"EnvParams.{name}={getattr(self, name)!r} is invalid: must be {allowed}")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"EnvParams.action_mode={self.action_mode!r}: must be one of {ACTION_MODES}")
        if self.safety_fallback not in SAFETY_FALLBACKS:
            raise ValueError(f"EnvParams.safety_fallback={self.safety_fallback!r}: must be one of {SAFETY_FALLBACKS}")
        if self.safety_source not in SAFETY_SOURCES:
            raise ValueError(f"EnvParams.safety_source={self.safety_source!r}: must be one of {SAFETY_SOURCES}")
        if self.scan_motion not in SCAN_MOTIONS:
            raise ValueError(f"EnvParams.scan_motion={self.scan_motion!r}: must be one of {SCAN_MOTIONS}")
        if self.sensors not in SENSOR_MODELS:
            raise ValueError(f"EnvParams.sensors={self.sensors!r}: must be one of {SENSOR_MODELS}")
        if self.sensor_randomize and self.sensors != "realistic":
            raise ValueError(f"EnvParams.sensor_randomize=True needs sensors='realistic' (got {self.sensors!r})")
        if self.observe_pending and self.sensors != "realistic":
            raise ValueError(f"EnvParams.observe_pending=True needs sensors='realistic' (got {self.sensors!r}): "
                             "with ideal sensors no action is pending")
        if self.observe_escape and self.safety_fallback != "evade":
            raise ValueError(f"EnvParams.observe_escape=True needs safety_fallback='evade' (got "
                             f"{self.safety_fallback!r}): the observed escapes are the evasive filter's candidates")
        if self.escape_after_pending and not (self.observe_escape and self.sensors == "realistic"):
            raise ValueError(f"EnvParams.escape_after_pending=True needs observe_escape=True and sensors='realistic' "
                             f"(got observe_escape={self.observe_escape!r}, sensors={self.sensors!r}): it shifts the "
                             "observed escapes past the pending action of realistic sensors' latency")
        if self.filter_off_share > 0 and not self.safety_filter:
            raise ValueError(f"EnvParams.filter_off_share={self.filter_off_share} needs safety_filter=True: it "
                             "turns the filter off for a share of the copies")
        if self.safety_horizon > 1 and self.safety_fallback != "evade":
            raise ValueError(f"EnvParams.safety_horizon={self.safety_horizon} needs safety_fallback='evade' "
                             f"(got {self.safety_fallback!r}); 'stop' checks the next pose only")
        if self.ped_model not in PED_MODEL_CHOICES:
            raise ValueError(f"EnvParams.ped_model={self.ped_model!r}: must be one of {PED_MODEL_CHOICES}")
        if self.obs_bins and self.num_beams % self.obs_bins:
            raise ValueError(
                f"EnvParams.obs_bins={self.obs_bins} must divide num_beams={self.num_beams} (or be 0)"
            )

    @property
    def episode_steps(self) -> int:
        """Actions per episode before truncation: `max_episode_steps` or round(episode_time/dt)."""
        return self.max_episode_steps or max(1, round(self.episode_time / self.dt))

    @property
    def scan_history(self) -> bool:
        """Whether the state keeps the previous raw scan and its pose (the scan-only filter and the
        observed escapes need them)."""
        return (self.safety_filter and self.safety_source == "scan") or self.observe_escape

    @property
    def realistic(self) -> bool:
        return self.sensors == "realistic"

    @property
    def despikes_scans(self) -> bool:
        """Whether the scan filter bridges single-beam outliers first (scan_despike, realistic sensors only)."""
        return self.realistic and self.scan_despike

    @property
    def action_size(self) -> int:
        return 3 if self.action_mode == "omni" else 2

    @property
    def lidar_obs_size(self) -> int:
        return self.obs_bins or self.num_beams


@struct.dataclass
class Scene:
    """Static geometry of one arena, padded (D10). Boxes and walls are stored as segments."""

    segments: jax.Array  # (max_segments, 4): x0, y0, x1, y1.
    segment_mask: jax.Array  # (max_segments,) bool.
    circles: jax.Array  # (max_circles, 3): x, y, r.
    circle_mask: jax.Array  # (max_circles,) bool.
    bounds: jax.Array  # (4,): xmin, ymin, xmax, ymax of the arena.
    # Boxes again as (cx, cy, w, h), so that their *interior* counts as inside geometry.
    boxes: jax.Array = struct.field(default_factory=lambda: jnp.zeros((0, 4), jnp.float32))  # (max_boxes, 4)
    box_mask: jax.Array = struct.field(default_factory=lambda: jnp.zeros((0,), bool))  # (max_boxes,)
    # Static: segments[0:4] are the edges of `bounds` (bottom, right, top, left, as `arena_walls`
    # makes them), as in every scenario's scene. Queries then treat them as the box they form:
    # a ray from inside exits it at min over two axes, a point inside is min(four gaps) from it.
    arena_walls: bool = struct.field(pytree_node=False, default=False)


@struct.dataclass
class Pedestrians:
    """Pedestrian discs (D9); rows beyond the scenario's count are masked out."""

    pos: jax.Array  # (max_peds, 2)
    vel: jax.Array  # (max_peds, 2)
    waypoint: jax.Array  # (max_peds, 2)
    pref_speed: jax.Array  # (max_peds,)
    timer: jax.Array  # (max_peds,) seconds left before a new waypoint.
    mask: jax.Array  # (max_peds,) bool.


@struct.dataclass
class RewardCoefs:
    """Coefficients of the reward, docs/method.md D4 (array data: changeable without recompiling)."""

    goal_bonus: jax.Array = struct.field(default_factory=lambda: jnp.float32(2500.0))
    collision_penalty: jax.Array = struct.field(default_factory=lambda: jnp.float32(-2500.0))
    bearing: jax.Array = struct.field(default_factory=lambda: jnp.float32(1.0))
    omega: jax.Array = struct.field(default_factory=lambda: jnp.float32(1.0))
    progress: jax.Array = struct.field(default_factory=lambda: jnp.float32(1.0))
    near_obstacle: jax.Array = struct.field(default_factory=lambda: jnp.float32(20.0))
    near_threshold: jax.Array = struct.field(default_factory=lambda: jnp.float32(0.22))
    speed: jax.Array = struct.field(default_factory=lambda: jnp.float32(4.84))
    step: jax.Array = struct.field(default_factory=lambda: jnp.float32(1.0))


@struct.dataclass
class ScenarioData:
    """A scene generator as data (D10): a layout, whether to randomise it, pedestrian settings.

    Switching scenario (curriculum, evaluation) swaps this pytree; shapes come from EnvParams.
    """

    walls: jax.Array  # (max_segments, 4) fixed segments (arena walls, interior walls).
    wall_mask: jax.Array  # (max_segments,) bool.
    discs: jax.Array  # (max_circles, 3) disc obstacles x, y, r (the fixed layout).
    disc_mask: jax.Array  # (max_circles,) bool.
    boxes: jax.Array  # (max_boxes, 4) axis-aligned boxes cx, cy, w, h.
    box_mask: jax.Array  # (max_boxes,) bool.
    bounds: jax.Array  # (4,) xmin, ymin, xmax, ymax.
    randomize: jax.Array  # () bool: redraw disc/box centres at every respawn.
    num_peds: jax.Array  # () int32.
    ped_speed: jax.Array  # (2,) min, max preferred speed (m/s).
    ped_waypoint_time: jax.Array  # (2,) min, max seconds before a new waypoint.
    ped_heading_noise: jax.Array  # () std of heading noise (rad / sqrt(s)).
    ped_model: jax.Array  # () int32 index into PED_MODELS: how this scenario's pedestrians walk.
    procedural: jax.Array  # () bool: draw a new `procgen` layout (geometry and pedestrians) at every respawn.
    fast_peds: jax.Array  # () bool: procedural draws with `procgen-fast`'s pedestrians (up to 1.0 m/s, half social force).


@struct.dataclass
class EnvState:
    """Everything that changes during an episode, for one env copy."""

    pose: jax.Array  # (3,): x, y, heading.
    twist: jax.Array  # (3,): executed world-frame velocity vx, vy, omega, as odometry measures it (realistic: noisy).
    wheel_speeds: jax.Array  # (3,) rad/s.
    goal: jax.Array  # (2,)
    d0: jax.Array  # () goal distance when the episode began.
    start: jax.Array  # (2,) position where the episode began.
    t: jax.Array  # () int32 actions taken in this episode.
    collided: jax.Array  # () bool: last step ended in a collision.
    lidar: jax.Array  # (num_beams,) last raw scan.
    lidar_hist: jax.Array  # (lidar_history, lidar_obs_size) previous pooled scans (m), newest first.
    path_field: jax.Array  # (path_grid, path_grid) path lengths to the goal (m), or (0, 0) without path_hint.
    # The scan-only filter's memory (EnvParams.scan_history; else (0,)): the previous raw scan and the
    # odometry pose it was taken at, as a robot's driver keeps them.
    scan_prev: jax.Array  # (num_beams,) or (0,)
    pose_prev: jax.Array  # (3,) or (0,)
    pending: jax.Array  # (action_size,) the action executed at the next step (realistic: latency), or (0,).
    sensor_noise: jax.Array  # (sensors.NUM_LEVELS,) this episode's noise levels (realistic), or (0,).
    filter_off: jax.Array  # (1,) bool: this copy runs without the filter until its next respawn (filter_off_share > 0), or (0,).
    scene: Scene
    peds: Pedestrians
    scenario: ScenarioData
    coefs: RewardCoefs
    key: jax.Array
