"""Training configuration: typed dataclasses, the presets of docs/method.md §5, Hydra-style overrides.

Overrides use Hydra's syntax (`algo=td3 learner.batch_size=256 env.num_beams=36`) and are merged
by OmegaConf (Hydra's configuration layer) onto a structured config, so an unknown key or a value
of the wrong type fails at once; `validate` then checks ranges. All of this happens before JAX
compiles anything.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

ALGOS = ("otd3", "td3", "dqn")
HER_STRATEGIES = ("none", "final", "future")
ACTION_PRIORS = ("none", "hint", "hint-mix")
DEMOS = ("none", "hint", "dwa")
DEMO_LABELS = ("update", "collect")


@dataclass(frozen=True)
class EnvConfig:
    """Environment options passed to `otd3_jax.env.make` (see `EnvParams` for their meaning)."""

    num_beams: int = 360  # Lidar beams (D8).
    obs_bins: int = 40  # Min-pooled sectors in the observation (D8); 0 = raw beams.
    lidar_history: int = 0  # Previous pooled scans also observed (0 = eq. 19; >0 shows pedestrian motion).
    max_range: float = 3.5
    lidar_noise_std: float = 0.0
    action_mode: str = "omni"  # omni (3 actions) | unicycle (2).
    dt: float = 0.25  # Control period (D2).
    substeps: int = 5
    episode_time: float = 60.0  # s simulated per goal attempt (D2).
    # D6; on in the otd3 preset. It reads the simulator's true pedestrian state (an oracle, D13): every
    # table states the share of actions it replaced (override_rate) beside the network's own result.
    safety_filter: bool = False
    safety_margin: float = 0.05
    safety_fallback: str = "stop"  # D6 stop (hold pose, the paper) | evade (step away from pedestrians).
    safety_horizon: int = 1  # evade: actions of look-ahead at pedestrians (1 = the next pose only).
    # Training only: the share of respawns whose copy then runs without the filter (its own collisions
    # learned), the rest with it; every evaluation runs the filter on all copies (or none).
    filter_off_share: float = 0.0
    # What the filter reads (D13): oracle (privileged: the simulator's geometry and pedestrians) |
    # scan (the robot's current and previous lidar scans, own twist and odometry; `env.safety`).
    safety_source: str = "oracle"
    scan_motion: str = "both"  # scan: rate | segments | both (how moving returns are predicted; `env.safety`).
    sensors: str = "ideal"  # D14 ideal | realistic (noise, dropped and spurious beams, latency; `env.sensors`).
    sensor_randomize: bool = False  # realistic: noise levels drawn in [0, 2 x nominal] at every respawn.
    scan_despike: bool = True  # realistic: the scan filter bridges single-beam outliers first (`env.safety`).
    scan_centroid_deadband: bool = True  # realistic: segment motion's deadband is its centroid's noise (`env.safety`).
    scan_occluded_segments: bool = True  # scan: segments partly hidden by a nearer return may move too (`env.safety`).
    observe_pending: bool = False  # realistic: the last commanded action (executed next) is observed too.
    observe_escape: bool = False  # the scan filter's view of zero and its escape translations is observed (`env.safety`).
    escape_after_pending: bool = False  # realistic: those escapes start where the pending action takes the robot.
    # Not in the paper: observe and follow the direction of a free path to the goal (a geodesic field
    # over a path_grid^2 grid of the static map, `otd3_jax.env.planner`). Needs her.strategy=none.
    path_hint: bool = False
    path_grid: int = 32
    # Wanted clearance (m) of the hint's route: 0 = shortest path; e.g. 0.4 = through the middle of gaps.
    path_clearance: float = 0.0
    # Reward coefficients (D4) to change, by `RewardCoefs` field name: env.reward.near_threshold=0.4.
    reward: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class LearnerConfig:
    """TD3 / DQN hyperparameters (docs/method.md D5, §5). The defaults are the td3 preset's: Fujimoto et al.'s
    values where TD3 has one, plus this trainer's stabilisers (max_grad_norm, reward_scale,
    updates_per_step; LayerNorm in `networks.MLP`), which Fujimoto's TD3 does not have (`preset`)."""

    hidden: tuple[int, ...] = (256, 256)  # MLP widths of actor, critics and Q-network.
    batch_size: int = 256
    discount: float = 0.99
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    tau: float = 0.005  # Polyak rate of the target networks.
    policy_noise: float = 0.2  # Target-policy smoothing std (D5: the paper's "2" read as 0.2).
    noise_clip: float = 0.5
    policy_delay: int = 2  # Actor and target updates every `policy_delay` critic updates.
    expl_noise: float = 0.1  # Gaussian exploration std, relative to the action bound.
    max_grad_norm: float = 10.0  # Global-norm gradient clipping (a shared stabiliser; not in TD3).
    reward_scale: float = 0.01  # Rewards are multiplied by this before learning (returns of ±2500; not in TD3).
    # Gradient updates per vectorised env step of num_envs transitions: 2 at 256 copies = 0.008 per
    # transition (TD3 and the paper: 1 per transition).
    updates_per_step: int = 2
    # Not in the paper: the networks see only the robot-frame part of the observation (no world
    # position, heading or goal x, y; `otd3_jax.env.observation.egocentric`). Needs our env.
    egocentric: bool = False
    # Not in the paper: "hint" adds the hint follower's full-speed step towards the path hint's
    # waypoint to the actor's pre-tanh output (`networks.Actor`), so that learning starts from the
    # planner's route and learns a correction; "hint-mix" acts (1 - prior_mix) * follower +
    # prior_mix * tanh(MLP): the learned part bends and slows the follower, and cannot stop it while
    # prior_mix < 1 / (1 + sqrt 2) = 0.41 (commanded speed along the route >= 1 - (1 + sqrt 2) prior_mix).
    # Needs env.path_hint=true, omni actions, a TD3 algo.
    action_prior: str = "none"
    prior_mix: float = 0.35  # hint-mix's share of the learned action, in (0, 1).
    # Not in the paper: n-step TD targets (1 = TD3's one-step target): rewards of up to n_step stored
    # steps of the same episode, cut at its end (`losses.n_step_batch`). Needs her.strategy=none.
    n_step: int = 1
    # Not in the paper: "hint" regularises the actor towards the hint follower's action (a full-speed
    # step towards the path hint's waypoint) as TD3+BC does towards a dataset's actions
    # (`losses.demo_actor_loss`), at training time only: at run time the actions are the network's
    # (less those a safety filter replaces, its override_rate).
    # "dwa" towards the DWA local planner's action (`otd3_jax.dwa`: it steers by the lidar, towards
    # the hint's waypoint when observed). demo_weight decays linearly to 0 over the first demo_decay of
    # total_steps (0 = constant). "hint" needs env.path_hint=true; both omni actions and a TD3 algo.
    demo: str = "none"
    demo_weight: float = 0.0
    demo_decay: float = 0.0
    # Imitate only where the critic rates the demonstrator's action above the actor's (Nair et al.
    # 2018's Q-filter), so the actor may leave the follower where it has learned better.
    demo_filter: bool = False
    # Rows of each batch the imitation term uses (the first ones of a uniform sample; 0 = all). With
    # demo_label=update the demonstrator labels them at every actor update, so a costly one (DWA
    # simulates ~100 candidate twists per row) labels fewer.
    demo_rows: int = 0
    # When the demonstrator labels an observation: "update" (the sampled rows, at every actor update) or
    # "collect" (each transition once, as it is collected, its label stored in the buffer beside the
    # action: num_envs labels per env step, whatever the batch). Needs her.strategy=none (a relabelled
    # goal would outdate the stored label).
    demo_label: str = "update"
    # Label with the demonstrator's action as the safety filter would pass it: where the env's filter
    # (its own source, env.safety_source) would override the demonstrator's twist executed now, the
    # label is the twist the filter executes instead (`NavEnv.shielded_action`), so the actor imitates
    # a teacher that needs no override. Needs demo_label=collect and env.safety_filter=true.
    demo_shield: bool = False
    # Imitate only where the env's filter would keep the demonstrator's twist executed now: the rows it
    # would override get no imitation term, so there the critic (which learns overrides as collisions,
    # override_reward) alone moves the actor. The flag is stored beside the label (`Agent.store_dim` 2 A
    # + 1). Needs demo_label=collect and env.safety_filter=true; not with demo_shield.
    demo_skip_unsafe: bool = False
    # Which filter decides demo_shield's label and demo_skip_unsafe's flag: "env" (the env's own,
    # env.safety_source) or "oracle" (the simulator's true pedestrians, whatever the env's source: a
    # privileged teacher at training time only; the network and the deployed filter still read only
    # the sensors).
    demo_filter_source: str = "env"
    # Imitate the filter's escapes: where the step's filter replaced the executed twist by one of its
    # moving candidates (an escape translation, not a stop) and the step did not end in a collision,
    # the row's label is the action of the twist the filter executed, and it is kept, so the actor is
    # pulled towards the evasion the filter did where the critic (override_reward) pushes it off its
    # own ask. Needs learner.demo set with demo_weight > 0, demo_label=collect, env.safety_filter=true and
    # env.safety_fallback=evade.
    imitate_escapes: bool = False
    # With imitate_escapes: only escapes taken with a pedestrian's centre within this distance (m) of the
    # robot's at the step's start (0 = every escape). Reads the simulator's pedestrians: a privileged rule
    # for training labels only, like demo_filter_source=oracle; the network and the filter read the sensors.
    escape_walker_range: float = 0.0
    # With imitate_escapes: which filter's escapes are the labels. "env": the step's own filter (what was
    # executed); "oracle": the evasive filter on the simulator's true pedestrians, asked of the same twist
    # at the same state (whatever the env's source: a privileged teacher for training labels only, like
    # demo_filter_source=oracle; the network and the filter it runs with read only the sensors).
    escape_source: str = "env"
    # With imitate_escapes: the weight of an escape row's imitation term against a demonstrator row's 1 (a
    # stronger pull towards the evasion; the mean over the batch keeps demo_weight's share otherwise).
    # With demo_skip_unsafe the skipped rows' weight stays 0.
    escape_weight: float = 1.0
    # With demo=dwa: DWA plans from where the pending action takes the robot in one control period (read
    # from the observation: needs env.observe_pending=true), so under realistic sensors' latency its label
    # is an action for the pose it will start executing from (`otd3_jax.dwa.DWAParams.from_pending`).
    demo_from_pending: bool = False
    # Not in the paper: CAPS's temporal smoothness term in the actor loss (`losses.temporal_smoothness`),
    # weight on mean ||mu(s) - mu(s')||^2 (0 = off). A TD3 algo.
    smooth_weight: float = 0.0
    # Safety-filter transitions (D6) are learned as the collision they prevented: this reward and
    # terminal. Without it a filtered policy never sees a collision and learns to push against
    # obstacles (docs/experiments.md). None = learn them as executed.
    override_reward: float | None = -2500.0
    # DQN only.
    dqn_lr: float = 3e-4
    dqn_levels: int = 3  # Discrete levels per action dimension: 3 -> {-1, 0, 1}^3 = 27 twists.
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 200_000  # Env transitions (all copies) over which epsilon decays, after learning_starts.
    target_update_every: int = 0  # DQN hard target update period in updates; 0 = Polyak with tau.


@dataclass(frozen=True)
class HerConfig:
    """Hindsight relabelling (D7)."""

    strategy: str = "none"  # none | final | future.
    k: int = 1  # Relabelled goals per transition (future); final uses 1.
    # Fraction of sampled, relabel-eligible transitions that are served relabelled (`relabel.her_share`).
    # None = the stored-copies scheme's share, k / (k + 1) with k copies stored per original: 1/2 for
    # final (the paper's one extra copy), k / (k + 1) for future. Saved configs from before this
    # default hold `ratio: 0.5`, which is what their `final` runs used.
    ratio: float | None = None


# The paper's curriculum: 5000 of its 12000 training episodes in the static scene, then 7000 crowded.
PAPER_FIRST_FRACTION = 5000 / 12000


@dataclass(frozen=True)
class CurriculumConfig:
    """Static -> crowded curriculum (the paper's 5000 then 7000 episodes), as a share of training.

    The paper trained one simulator, so its episode count was a measure of experience. Counted over
    all env copies an episode count is not (at 4096 copies, 5000 episodes are ~1 per copy), so the
    first stage lasts `first_fraction` of total_steps env transitions (all copies): the same share of
    the run whatever num_envs. The switch happens after the vectorised step that reaches it.
    """

    enabled: bool = False
    first: str = "train-static"  # The second stage is `scenario`.
    first_fraction: float = PAPER_FIRST_FRACTION  # Share of total_steps (transitions) spent in `first`.
    # Legacy, for config.yaml files saved before first_fraction existed (they hold first_episodes: 5000):
    # when set, the switch comes once this many episodes have ended over all copies, as those runs
    # trained (a length that changes with num_envs), and first_fraction is ignored. Leave it null.
    first_episodes: int | None = None


@dataclass(frozen=True)
class DistributedConfig:
    """Several processes training one run on JAX's distributed runtime (docs/distributed.md).

    Off by default: one process, nothing initialised. With a coordinator (or `auto`), `run` calls
    `jax.distributed.initialize` before any JAX computation, and one program runs over the global
    mesh of every process's devices. These keys say how a run is launched, not what it trains: a
    resume may give them anew (a new port), but not a different process count (`run.plan_resume`).
    """

    coordinator: str = ""  # HOST:PORT of process 0's coordination service ("" = one process, unless auto).
    num_processes: int = 1  # Processes in the run (all of them, over every host).
    process_id: int = 0  # This process's index, in [0, num_processes); process 0 writes the run directory.
    # Let `jax.distributed.initialize()` read the three keys above from SLURM / Open MPI / Kubernetes
    # variables (they must then be left at their defaults).
    auto: bool = False


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs; saved as `config.yaml` in the run directory."""

    algo: str = "otd3"
    # Preset or YAML path; with a curriculum, its second stage. A mixture "a+b" splits the copies
    # evenly between scenarios a and b (copy i trains in the (i mod 2)-th).
    scenario: str = "train-crowded"
    eval_scenario: str = ""  # Default: the (first) training scenario.
    seed: int = 0
    num_seeds: int = 1  # Seeds trained at once, vmapped in one program.
    num_envs: int = 256
    total_steps: int = 600_000  # Env transitions over all copies (per seed).
    buffer_size: int = 262_144  # Transitions (rounded to a multiple of num_envs).
    learning_starts: int = 10_000  # Transitions of uniform-random actions before learning.
    chunk_steps: int = 50  # Vectorised env steps per compiled chunk (progress, logs, checkpoints).
    eval_every: int = 4  # Chunks between evaluations (0 = only at the end).
    eval_envs: int = 64  # Copies of the in-training evaluation (the protocol's, docs/method.md §4).
    eval_targets: int = 2  # Consecutive targets per copy.
    # Step budget (0: eval_targets x the episode length, so every attempt ends; an attempt cut short
    # counts as a time-out). A brax Env of your own runs eval_steps steps and needs it >= 1.
    eval_steps: int = 0
    checkpoint_every: int = 4  # Chunks between checkpoints (0 = only at the end).
    # Include the replay buffer in checkpoints: a resume is then bitwise the uninterrupted run; without
    # it a resume refills the buffer (warned). Off by default: the buffer is most of a checkpoint's size.
    checkpoint_buffer: bool = False
    keep_checkpoints: int = 3  # The newest checkpoints kept in the run directory (0 = all).
    run_dir: str = ""  # Default: runs/<algo>-<scenario>-<seed>-<time>.
    resume: str = ""  # A run directory to continue.
    progress: bool = True
    env: EnvConfig = field(default_factory=EnvConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    her: HerConfig = field(default_factory=HerConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)


def scenario_names(scenario: str) -> list[str]:
    """The scenarios of a `scenario` value: one name or path, or a mixture "a+b+..."."""
    return scenario.split("+")


def eval_scenario_of(cfg: "TrainConfig") -> str:
    """The scenario evaluated during training: `eval_scenario`, else the first training scenario."""
    return cfg.eval_scenario or scenario_names(cfg.scenario)[0]


def preset(algo: str) -> TrainConfig:
    """The presets of docs/method.md §5. Every preset trains through the same learner, so each also carries this
    trainer's shared stabilisers, which no source algorithm specifies (all `LearnerConfig` fields):

    - LayerNorm after every hidden layer of every network (`networks.MLP`; always on);
    - global-norm gradient clipping at max_grad_norm = 10;
    - rewards scaled by reward_scale = 0.01 before learning (terminal rewards of +-2500);
    - updates_per_step = 2 gradient updates per vectorised step of num_envs copies: at 256 copies
      2 / 256 = 0.008 updates per transition (Fujimoto et al. and the paper: 1);
    - the output layers initialised from U(-3e-3, 3e-3) (`networks.LAST_INIT_SCALE`).

    - otd3: the paper's hyperparameters (D5), HER final (D7), safety filter (D6), curriculum.
    - td3: TD3 (Fujimoto et al. 2018: its loss, and the defaults docs/method.md §5 names: 256-256, lr 3e-4,
      tau 0.005, batch 256, smoothing 0.2 / clip 0.5, delay 2, exploration 0.1) with the shared
      stabilisers above: Fujimoto's TD3 has no LayerNorm, no gradient clipping, no reward scaling and
      one update per transition. No HER, no filter, no curriculum.
    - dqn: double DQN with the same stabilisers (its loss is Huber), epsilon-greedy, Polyak targets.
    """
    if algo not in ALGOS:
        raise ValueError(f"algo={algo!r}: must be one of {ALGOS}")
    if algo == "otd3":
        # The paper's hyperparameters (§4): batch 1024, gamma 0.99, lr 0.003, tau 0.003,
        # "policy noise 2" (= 0.2, D5), policy update frequency 2; HER final (D7), safety filter (D6).
        return TrainConfig(algo=algo, learner=LearnerConfig(batch_size=1024, discount=0.99, actor_lr=3e-3,
                                                            critic_lr=3e-3, tau=0.003, policy_noise=0.2,
                                                            noise_clip=0.5, policy_delay=2),
                           her=HerConfig(strategy="final", k=1), env=EnvConfig(safety_filter=True),
                           curriculum=CurriculumConfig(enabled=True))
    if algo == "td3":
        # Fujimoto et al. 2018's loss and hyperparameters (256-256, lr 3e-4, tau 0.005, batch 256,
        # smoothing 0.2/0.5, delay 2, exploration 0.1) plus the shared stabilisers (docstring): not
        # Fujimoto's exact TD3, which has no LayerNorm, clipping or reward scale and 1 update per
        # transition. Numbers kept as they are: pretrained/td3 was trained with them.
        return TrainConfig(algo=algo, learner=LearnerConfig())
    return TrainConfig(algo=algo, learner=LearnerConfig(batch_size=256, tau=0.005))


def _check(name: str, ok: bool, allowed: str, value: Any) -> None:
    if not ok:
        raise ValueError(f"{name}={value!r} is invalid: must be {allowed}")


def validate(cfg: TrainConfig) -> TrainConfig:
    """Range checks with messages naming the value and the allowed range."""
    _check("algo", cfg.algo in ALGOS, f"one of {ALGOS}", cfg.algo)
    _check("scenario", all(scenario_names(cfg.scenario)), "a scenario name or path, or a mixture 'a+b'", cfg.scenario)
    from otd3_jax.splits import refuse_test  # Training and its monitor never see a test layout (D11).

    refuse_test(scenarios=[("scenario", cfg.scenario), ("eval_scenario", cfg.eval_scenario),
                           ("curriculum.first", cfg.curriculum.first)])
    _check("num_envs", cfg.num_envs >= 1, ">= 1", cfg.num_envs)
    _check("num_seeds", cfg.num_seeds >= 1, ">= 1", cfg.num_seeds)
    _check("total_steps", cfg.total_steps >= cfg.num_envs, f">= num_envs ({cfg.num_envs})", cfg.total_steps)
    _check("buffer_size", cfg.buffer_size >= cfg.num_envs, f">= num_envs ({cfg.num_envs})", cfg.buffer_size)
    _check("learning_starts", cfg.learning_starts >= 0, ">= 0", cfg.learning_starts)
    _check("chunk_steps", cfg.chunk_steps >= 1, ">= 1", cfg.chunk_steps)
    _check("eval_every", cfg.eval_every >= 0, ">= 0", cfg.eval_every)
    _check("eval_envs", cfg.eval_envs >= 1, ">= 1", cfg.eval_envs)
    _check("eval_targets", cfg.eval_targets >= 1, ">= 1", cfg.eval_targets)
    _check("eval_steps", cfg.eval_steps >= 0, ">= 0", cfg.eval_steps)
    _check("checkpoint_every", cfg.checkpoint_every >= 0, ">= 0", cfg.checkpoint_every)
    _check("keep_checkpoints", cfg.keep_checkpoints >= 0, ">= 0 (0 keeps all)", cfg.keep_checkpoints)
    from otd3_jax.env.types import SAFETY_SOURCES, SCAN_MOTIONS, SENSOR_MODELS

    _check("env.safety_source", cfg.env.safety_source in SAFETY_SOURCES, f"one of {SAFETY_SOURCES}", cfg.env.safety_source)
    _check("env.scan_motion", cfg.env.scan_motion in SCAN_MOTIONS, f"one of {SCAN_MOTIONS}", cfg.env.scan_motion)
    _check("env.sensors", cfg.env.sensors in SENSOR_MODELS, f"one of {SENSOR_MODELS}", cfg.env.sensors)
    _check("env.sensor_randomize", not cfg.env.sensor_randomize or cfg.env.sensors == "realistic",
           f"false unless env.sensors='realistic' (got sensors={cfg.env.sensors!r})", cfg.env.sensor_randomize)
    _check("env.filter_off_share", 0.0 <= cfg.env.filter_off_share < 1.0, "in [0, 1)", cfg.env.filter_off_share)
    _check("env.filter_off_share", cfg.env.filter_off_share == 0.0 or cfg.env.safety_filter,
           "0 unless env.safety_filter=true (it turns the filter off for a share of the copies)",
           cfg.env.filter_off_share)
    L = cfg.learner
    _check("learner.hidden", len(L.hidden) >= 1 and all(h >= 1 for h in L.hidden), "a non-empty list of widths >= 1", L.hidden)
    _check("learner.batch_size", L.batch_size >= 1, ">= 1", L.batch_size)
    _check("learner.discount", 0.0 <= L.discount < 1.0, "in [0, 1)", L.discount)
    for k in ("actor_lr", "critic_lr", "dqn_lr"):
        _check(f"learner.{k}", getattr(L, k) > 0, "> 0", getattr(L, k))
    _check("learner.tau", 0.0 < L.tau <= 1.0, "in (0, 1]", L.tau)
    _check("learner.policy_noise", L.policy_noise >= 0, ">= 0", L.policy_noise)
    _check("learner.noise_clip", L.noise_clip >= 0, ">= 0", L.noise_clip)
    _check("learner.policy_delay", L.policy_delay >= 1, ">= 1", L.policy_delay)
    _check("learner.expl_noise", L.expl_noise >= 0, ">= 0", L.expl_noise)
    _check("learner.max_grad_norm", L.max_grad_norm > 0, "> 0", L.max_grad_norm)
    _check("learner.reward_scale", L.reward_scale > 0, "> 0", L.reward_scale)
    _check("learner.updates_per_step", L.updates_per_step >= 0, ">= 0", L.updates_per_step)
    _check("learner.override_reward", L.override_reward is None or math.isfinite(L.override_reward), "finite or null",
           L.override_reward)
    _check("learner.dqn_levels", L.dqn_levels >= 2, ">= 2", L.dqn_levels)
    _check("learner.eps_start", 0 <= L.eps_start <= 1, "in [0, 1]", L.eps_start)
    _check("learner.eps_end", 0 <= L.eps_end <= L.eps_start, f"in [0, eps_start={L.eps_start}]", L.eps_end)
    _check("learner.eps_decay_steps", L.eps_decay_steps >= 1, ">= 1", L.eps_decay_steps)
    _check("learner.target_update_every", L.target_update_every >= 0, ">= 0", L.target_update_every)
    _check("her.strategy", cfg.her.strategy in HER_STRATEGIES, f"one of {HER_STRATEGIES}", cfg.her.strategy)
    _check("her.k", cfg.her.k >= 1, ">= 1", cfg.her.k)
    _check("her.ratio", cfg.her.ratio is None or 0.0 <= cfg.her.ratio <= 1.0, "in [0, 1] or null", cfg.her.ratio)
    _check("her.strategy", not (cfg.env.path_hint and cfg.her.strategy != "none"),
           "'none' with env.path_hint=true (the hint depends on the goal; a relabelled goal has none)", cfg.her.strategy)
    # The hint follower's action (the prior, the demonstrator) needs the hint, omni actions and an actor.
    omni_actor = cfg.env.action_mode == "omni" and cfg.algo != "dqn"  # What DWA's candidate twists need.
    hint_follower = cfg.env.path_hint and omni_actor
    needs_follower = (f"'none' unless env.path_hint=true, env.action_mode='omni' and algo is otd3 or td3 (got "
                      f"path_hint={cfg.env.path_hint}, action_mode={cfg.env.action_mode!r}, algo={cfg.algo!r})")
    _check("learner.action_prior", L.action_prior in ACTION_PRIORS, f"one of {ACTION_PRIORS}", L.action_prior)
    _check("learner.action_prior", L.action_prior == "none" or hint_follower, needs_follower, L.action_prior)
    _check("learner.n_step", L.n_step >= 1, ">= 1", L.n_step)
    _check("learner.n_step", L.n_step == 1 or cfg.her.strategy == "none",
           f"1 with her.strategy={cfg.her.strategy!r} (a relabelled goal changes every reward of the run)", L.n_step)
    _check("learner.demo", L.demo in DEMOS, f"one of {DEMOS}", L.demo)
    _check("learner.demo", L.demo != "hint" or hint_follower, needs_follower, L.demo)
    _check("learner.demo", L.demo != "dwa" or omni_actor,
           f"'none' or 'hint' unless env.action_mode='omni' and algo is otd3 or td3 (got "
           f"action_mode={cfg.env.action_mode!r}, algo={cfg.algo!r})", L.demo)
    _check("learner.demo_weight", L.demo_weight >= 0, ">= 0", L.demo_weight)
    _check("learner.smooth_weight", L.smooth_weight >= 0 and (L.smooth_weight == 0 or cfg.algo != "dqn"),
           ">= 0, and 0 with algo=dqn (no actor)", L.smooth_weight)
    _check("learner.demo_decay", 0.0 <= L.demo_decay <= 1.0, "in [0, 1]", L.demo_decay)
    _check("learner.demo_rows", 0 <= L.demo_rows <= L.batch_size, f"in [0, learner.batch_size={L.batch_size}]",
           L.demo_rows)
    _check("learner.demo_label", L.demo_label in DEMO_LABELS, f"one of {DEMO_LABELS}", L.demo_label)
    _check("learner.demo_label", L.demo_label == "update" or cfg.her.strategy == "none",
           f"'update' with her.strategy={cfg.her.strategy!r} (a relabelled goal outdates a stored label)",
           L.demo_label)
    # The filter it needs is checked when training starts (`train.make_trainer`): a policy trained with
    # it may still be evaluated with the filter off.
    _check("learner.demo_shield", not L.demo_shield or (L.demo != "none" and L.demo_label == "collect"),
           f"false unless learner.demo is set and learner.demo_label='collect' (got demo={L.demo!r}, "
           f"demo_label={L.demo_label!r})", L.demo_shield)
    _check("learner.demo_filter_source", L.demo_filter_source in ("env", "oracle"), "'env' or 'oracle'",
           L.demo_filter_source)
    _check("learner.demo_filter_source", L.demo_filter_source == "env" or L.demo_shield or L.demo_skip_unsafe,
           "'env' unless learner.demo_shield or learner.demo_skip_unsafe is true (nothing else reads it)",
           L.demo_filter_source)
    _check("learner.demo_skip_unsafe", not L.demo_skip_unsafe or (L.demo != "none" and L.demo_label == "collect"
                                                                and not L.demo_shield),
           f"false unless learner.demo is set, learner.demo_label='collect' and learner.demo_shield=false (got "
           f"demo={L.demo!r}, demo_label={L.demo_label!r}, demo_shield={L.demo_shield})", L.demo_skip_unsafe)
    _check("learner.imitate_escapes", not L.imitate_escapes or (L.demo != "none" and L.demo_label == "collect"
                                                                and L.demo_weight > 0),
           f"false unless learner.demo is set, learner.demo_label='collect' and learner.demo_weight > 0 (got "
           f"demo={L.demo!r}, demo_label={L.demo_label!r}, demo_weight={L.demo_weight})", L.imitate_escapes)
    _check("learner.escape_walker_range", L.escape_walker_range >= 0, ">= 0", L.escape_walker_range)
    _check("learner.escape_walker_range", L.escape_walker_range == 0 or L.imitate_escapes,
           "0 unless learner.imitate_escapes is true (nothing else reads it)", L.escape_walker_range)
    _check("learner.escape_source", L.escape_source in ("env", "oracle"), "'env' or 'oracle'", L.escape_source)
    _check("learner.escape_source", L.escape_source == "env" or L.imitate_escapes,
           "'env' unless learner.imitate_escapes is true (nothing else reads it)", L.escape_source)
    _check("learner.escape_weight", L.escape_weight > 0, "> 0", L.escape_weight)
    _check("learner.escape_weight", L.escape_weight == 1.0 or L.imitate_escapes,
           "1 unless learner.imitate_escapes is true (nothing else reads it)", L.escape_weight)
    _check("learner.demo_from_pending", not L.demo_from_pending or (L.demo == "dwa" and cfg.env.observe_pending),
           f"false unless learner.demo='dwa' and env.observe_pending=true (got demo={L.demo!r}, "
           f"env.observe_pending={cfg.env.observe_pending})", L.demo_from_pending)
    _check("learner.prior_mix", 0.0 < L.prior_mix < 1.0, "in (0, 1)", L.prior_mix)
    _check("curriculum.first_fraction", 0.0 <= cfg.curriculum.first_fraction <= 1.0, "in [0, 1]",
           cfg.curriculum.first_fraction)
    _check("curriculum.first_episodes", cfg.curriculum.first_episodes is None or cfg.curriculum.first_episodes >= 0,
           ">= 0 or null (legacy; use first_fraction)", cfg.curriculum.first_episodes)
    _check_distributed(cfg)
    env_params(cfg)  # EnvParams' own range checks, before any env is built or traced.
    return cfg


def env_params(cfg: TrainConfig):
    """The static EnvParams of the config's env options (robot, lidar, filter, path hint), no scenario:
    its capacities at their defaults (`env.make` sets them from the scenarios, and checks again)."""
    from otd3_jax.env.types import EnvParams

    fields = {f.name for f in dataclasses.fields(EnvParams)}
    return EnvParams(**{k: v for k, v in env_kwargs(cfg).items() if k in fields})


def _check_distributed(cfg: TrainConfig) -> None:
    """The distributed keys, as far as they can be checked before JAX starts (the global device count
    is known only then: `learner.distributed.check_layout`)."""
    d = cfg.distributed
    host, _, port = d.coordinator.rpartition(":")
    _check("distributed.coordinator", not d.coordinator or (bool(host) and port.isdigit() and 0 < int(port) < 65536),
           "HOST:PORT (e.g. 127.0.0.1:12345), or empty", d.coordinator)
    _check("distributed.num_processes", d.num_processes >= 1, ">= 1", d.num_processes)
    _check("distributed.process_id", 0 <= d.process_id < d.num_processes,
           f"in [0, distributed.num_processes={d.num_processes})", d.process_id)
    _check("distributed.num_processes", d.num_processes == 1 or bool(d.coordinator) or d.auto,
           "1 without distributed.coordinator (or distributed.auto=true)", d.num_processes)
    _check("distributed.auto", not (d.auto and (d.coordinator or d.num_processes != 1 or d.process_id)),
           "false when distributed.coordinator, num_processes or process_id is given (auto reads them from the "
           "cluster's variables)", d.auto)
    if d.coordinator or d.auto:
        _check("num_seeds", cfg.num_seeds == 1, "1 in a distributed run (several seeds are vmapped on one device)",
               cfg.num_seeds)
    _check("num_envs", cfg.num_envs % d.num_processes == 0,
           f"divisible by distributed.num_processes ({d.num_processes}): every process steps its own share",
           cfg.num_envs)


def _check_form(pairs: list[str], what: str) -> None:
    for o in pairs:
        if "=" not in o or o.startswith("="):
            raise ValueError(f"{what} {o!r} is not of the form key=value")


def _writable(base: Any):
    """`base` as an OmegaConf node that overrides can be merged into (a frozen dataclass gives a read-only one)."""
    node = OmegaConf.structured(base)

    def unlock(n) -> None:  # Each nested frozen dataclass sets its own flag.
        OmegaConf.set_readonly(n, False)
        for k in n:
            if OmegaConf.is_dict(n._get_node(k)):
                unlock(n._get_node(k))

    unlock(node)
    return node


def merge_overrides(base: Any, pairs: list[str], what: str = "override") -> Any:
    """`base` (a dataclass instance or class) with Hydra-style `key=value` pairs merged in by OmegaConf.

    Serves every command line of the project (training, evaluation, reproduction).
    Raises:
      ValueError: a pair not of the form key=value, an unknown key or a value of the wrong type;
        the message calls each pair a `what`.
    """
    _check_form(pairs, what)
    try:
        return OmegaConf.to_object(OmegaConf.merge(_writable(base), OmegaConf.from_dotlist(list(pairs))))
    except OmegaConfBaseException as e:
        msg = str(e).splitlines()[0]
        key = getattr(e, "full_key", None)
        near = difflib.get_close_matches(key, list(flat_config(base)), n=1, cutoff=0.8) if key else []
        hint = f"; did you mean {near[0]!r}?" if near and near[0] != key else ""
        raise ValueError(f"bad {what}{f' for {key!r}' if key else ''}: {msg}{hint}") from None


def flat_config(base: Any) -> dict[str, Any]:
    """Every leaf of a dataclass (instance or class) by dotted key ("learner.batch_size": 1024, ...),
    tuples as lists (as YAML gives them back)."""
    out: dict[str, Any] = {}

    def walk(prefix: str, node: dict) -> None:
        for k, v in node.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            else:
                out[f"{prefix}{k}"] = v

    walk("", OmegaConf.to_container(OmegaConf.structured(base)))
    return out


# Named presets beyond the three algorithms: overrides on an algorithm's preset (`preset=<name>` on
# the command line; later overrides win). Not the paper's method: `otd3` stays its reproduction.
NAMED_PRESETS: dict[str, list[str]] = {
    # O-TD3's learner (the paper's hyperparameters, safety filter) trained to beat the planner on unseen
    # maps: the path hint observed (0.4 m clear of geometry) with the two previous lidar scans, the
    # evasive filter looking 4 actions (1 s) ahead at pedestrians, a new procedural layout at every
    # respawn beside the crowded and rooms layouts, 5-step TD targets, and the actor regularised
    # towards the DWA local planner's action (`otd3_jax.dwa`, steering by the lidar towards the hint's
    # waypoint) at training time (TD3+BC's form: the executed actions are the network's, less the
    # evasive filter's overrides, ~4-10 % of them), every transition labelled once as it is collected.
    # docs/experiments.md has the evidence for each, chosen on the dev split.
    "otd3-plus": ["algo=otd3", "env.safety_fallback=evade", "env.safety_horizon=4", "env.path_hint=true",
                  "env.path_clearance=0.4", "env.reward.near_threshold=0.4", "env.lidar_history=2", "her.strategy=none",
                  "scenario=procgen+train-crowded+train-rooms", "eval_scenario=procgen-dev", "curriculum.enabled=false",
                  "learner.n_step=5", "learner.demo=dwa", "learner.demo_weight=0.5", "learner.demo_label=collect",
                  "total_steps=1024000",
                  "eval_every=10", "checkpoint_every=10", "checkpoint_buffer=false"],
}
# otd3-plus as a robot could run it: the filter reads only the lidar and odometry (scan), the sensors
# are realistic (noise, dropped and spurious beams, one step of latency) with their levels redrawn at
# every respawn, and a quarter of the copies walk among `procgen-fast` pedestrians (up to 1.0 m/s,
# half by social force). Overrides still train as collisions (learner.override_reward), which is what
# asks the network to need the filter rarely. docs/experiments.md says what it reaches.
NAMED_PRESETS["otd3-field"] = [*NAMED_PRESETS["otd3-plus"], "env.safety_source=scan", "env.sensors=realistic",
                               "env.sensor_randomize=true", "scenario=procgen+procgen-fast+train-crowded+train-rooms"]
# otd3-field imitating DWA only where the env's filter keeps its label (learner.demo_skip_unsafe):
# elsewhere the critic, which learns an override as a collision, alone moves the actor. Chosen on the
# dev split (docs/experiments.md, "Three training levers").
NAMED_PRESETS["otd3-field-skip"] = [*NAMED_PRESETS["otd3-field"], "learner.demo_skip_unsafe=true"]
# otd3-field observing the scan filter's escapes (env.observe_escape), chosen on the dev split: the network
# alone gains there, and on the test split the filter acts a third less often at the same success
# (docs/experiments.md). The reported field policy until 2026-12-25 (now otd3-field-imitate).
NAMED_PRESETS["otd3-field-escape"] = [*NAMED_PRESETS["otd3-field"], "env.observe_escape=true"]
# otd3-field-escape imitating the scan filter's escapes from walkers (learner.imitate_escapes with
# learner.escape_walker_range=1.5: the label of a row the filter overrode with an escape, a pedestrian
# within 1.5 m, is the escape; a privileged rule for training labels only), chosen on the dev split by a
# rule written before its three seeds were read (docs/experiments.md, "Imitating only the escapes from walkers").
# The reported field policy until 2026-12-25 (now otd3-field-pending).
NAMED_PRESETS["otd3-field-imitate"] = [*NAMED_PRESETS["otd3-field-escape"], "learner.imitate_escapes=true",
                                       "learner.escape_walker_range=1.5"]
# otd3-field-imitate observing the pending action, with DWA's labels planned from where it takes the robot
# (learner.demo_from_pending). Its three seeds passed a dev rule for the stack (docs/experiments.md, "DWA
# planning from the pending action"), and the test split was read once for it. The reported field policy.
NAMED_PRESETS["otd3-field-pending"] = [*NAMED_PRESETS["otd3-field-imitate"], "env.observe_pending=true",
                                       "learner.demo_from_pending=true"]


def parse_overrides(overrides: list[str]) -> TrainConfig:
    """Build a TrainConfig from Hydra-style `key=value` overrides (`algo=` picks the algorithm's preset;
    `preset=<name>` a `NAMED_PRESETS` entry, whose overrides come first).

    Raises:
      ValueError: malformed override, unknown key or preset, wrong type or out-of-range value.
    """
    _check_form(overrides, "override")
    named = [o.split("=", 1)[1] for o in overrides if o.split("=", 1)[0] == "preset"]
    overrides = [o for o in overrides if o.split("=", 1)[0] != "preset"]
    if named:
        if named[-1] not in NAMED_PRESETS:
            raise ValueError(f"preset={named[-1]!r} is invalid: must be one of {tuple(NAMED_PRESETS)}")
        overrides = [*NAMED_PRESETS[named[-1]], *overrides]
    algo = "otd3"
    for o in overrides:
        k, v = o.split("=", 1)
        if k == "algo":
            algo = v
    return validate(merge_overrides(preset(algo), overrides))


def to_yaml(cfg: TrainConfig) -> str:
    """The resolved config as YAML."""
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def from_yaml(path: str) -> TrainConfig:
    """Read a saved `config.yaml` back (safe YAML via OmegaConf, checked like overrides)."""
    try:
        loaded = OmegaConf.load(path)
        algo = loaded.get("algo", "otd3")
        cfg = OmegaConf.to_object(OmegaConf.merge(_writable(preset(algo)), loaded))
    except OmegaConfBaseException as e:
        raise ValueError(f"config file {path}: {str(e).splitlines()[0]}") from None
    except OSError as e:
        raise ValueError(f"config file {path}: cannot be read ({e.strerror or e})") from None
    return validate(cfg)


def deployed(cfg: TrainConfig) -> TrainConfig:
    """`cfg` as its policy runs outside training: the filter on every copy (env.filter_off_share=0, a
    training-time mix); evaluations, exports and figures build their envs from this."""
    if not cfg.env.filter_off_share:
        return cfg
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, filter_off_share=0.0))


def env_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    """Keyword arguments for `otd3_jax.env.make` (reward coefficients as `reward_<name>`)."""
    kw = dataclasses.asdict(cfg.env)
    kw.update({f"reward_{k}": float(v) for k, v in kw.pop("reward").items()})
    return kw
