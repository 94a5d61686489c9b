"""Single-process throughput of the IR-SIM simulator on our navigation scene.

What is measured
----------------
Environment steps per second of one IR-SIM (``ir-sim``, imported as
``irsim``) environment in one Python process, on a scene built to match our
JAX benchmark, so the JAX simulator's throughput can be compared against a
widely used CPU robot simulator:

* a 10 m x 10 m arena (IR-SIM world bounds) closed by a static ``linestring``
  wall obstacle along its border -- IR-SIM's lidar only sees objects, not the
  world bounds, so the walls must exist as an obstacle to produce returns;
* one omnidirectional robot (IR-SIM kinematics ``omni``), a circle of radius
  0.2 m, carrying a 2D lidar of ``B`` beams over 360 degrees with a range of
  3.5 m;
* ``P`` pedestrians: omnidirectional circles of radius 0.25 m;
* ``S`` static circles of radius 0.4 m.

Each timed step draws a uniformly random velocity command ``[vx, vy]`` for the
robot, calls ``env.step(action)`` (kinematics of every object, pedestrian
behaviours, STRtree rebuild, lidar ray casting and IR-SIM's default ``stop``
collision checking) and reads the observation with ``env.get_lidar_scan()``.
After 100 steps, or as soon as ``env.done()`` reports the robot stopped
(collision) or arrived, the environment is reset with ``env.reset()``, as the
IR-SIM examples do. Reset time is included in the measured rate; environment
construction (YAML parsing, object creation) is reported separately as setup
time, and a short warm-up is excluded from the timing.

The cost of a scan depends strongly on how many obstacles are within lidar
range (IR-SIM only ray-casts against the boundary segments of objects that
intersect the beams), so one layout gives a biased rate: the timed steps are
split evenly over ``--scenes`` (default 10) layouts, each sampled without
overlap from ``--seed + k`` and built as its own environment, and the
reported rate is total timed steps / total timed seconds.

Pedestrian behaviour
--------------------
IR-SIM has no pure random-walk behaviour. The closest is its random-waypoint
mode: behaviour ``dash`` with ``wander: True``, in which each pedestrian walks
straight at full speed to a goal drawn uniformly in the arena and draws a new
goal on arrival. ``dash`` ignores the other agents, as random walkers do;
this is the default. ``--ped-behavior rvo``
uses IR-SIM's reciprocal-velocity-obstacle avoidance instead (also with
``wander``), which is costlier. Under the ``stop`` collision mode, a
pedestrian that touches another object stops until the next reset.

Rendering is fully off: matplotlib uses the ``Agg`` backend and the
environment is created with ``headless=True`` (no figure, window, keyboard or
mouse handler is created).

The world YAML is generated into a temporary directory at run time.

Usage::

    python -m experiments.bench_irsim --beams 360 --pedestrians 6 --static 4 --steps 2000

The last line printed is ``irsim_steps_per_s=<float>``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MPLBACKEND", "Agg")

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import yaml  # noqa: E402

# Importing irsim tries the interactive backends (TkAgg, Qt5Agg) in turn and
# prints a line for each one that fails on a headless machine; silence that
# and force Agg back afterwards.
with contextlib.redirect_stdout(io.StringIO()):
    import irsim  # noqa: E402
matplotlib.use("Agg")

if TYPE_CHECKING:
    from irsim.env import EnvBase

ARENA_SIZE = 10.0  # m, square arena side
ROBOT_RADIUS = 0.2  # m
PEDESTRIAN_RADIUS = 0.25  # m
STATIC_RADIUS = 0.4  # m
LIDAR_RANGE = 3.5  # m
ROBOT_VMAX = 1.0  # m/s per axis (omni action [vx, vy])
PEDESTRIAN_VMAX = 1.0  # m/s per axis
STEP_TIME = 0.1  # s
EPISODE_STEPS = 100  # reset after this many steps
SPAWN_MARGIN = 0.5  # m, keep spawn points this far from the walls
SPAWN_GAP = 0.3  # m, extra free space between spawned objects


@dataclass(frozen=True)
class Disc:
    """A circular object's spawn position and radius (metres)."""

    x: float
    y: float
    radius: float


def sample_discs(
    rng: np.random.Generator, radii: list[float], max_tries: int = 10_000
) -> list[Disc]:
    """Place discs of the given radii uniformly in the arena without overlap."""
    placed: list[Disc] = []
    for radius in radii:
        low, high = SPAWN_MARGIN + radius, ARENA_SIZE - SPAWN_MARGIN - radius
        for _ in range(max_tries):
            x, y = rng.uniform(low, high, size=2)
            if all(
                math.hypot(x - d.x, y - d.y) > radius + d.radius + SPAWN_GAP
                for d in placed
            ):
                placed.append(Disc(float(x), float(y), radius))
                break
        else:
            raise RuntimeError("could not place all objects; scene too crowded")
    return placed


def build_world(
    beams: int, pedestrians: int, static: int, ped_behavior: str, seed: int
) -> dict[str, Any]:
    """Build the IR-SIM world description (a YAML-ready dict) of one layout."""
    rng = np.random.default_rng(seed)
    discs = sample_discs(
        rng,
        [ROBOT_RADIUS]
        + [PEDESTRIAN_RADIUS] * pedestrians
        + [STATIC_RADIUS] * static,
    )
    robot, peds, statics = discs[0], discs[1 : 1 + pedestrians], discs[1 + pedestrians :]

    def state(d: Disc) -> list[float]:
        return [d.x, d.y, 0.0]

    lo, hi = SPAWN_MARGIN, ARENA_SIZE - SPAWN_MARGIN
    robot_goal = rng.uniform(lo, hi, size=2).tolist() + [0.0]

    # IR-SIM spaces beams by angle_range / (number - 1), so a 2*pi range would
    # put the first and last beams on the same ray; this range gives B
    # distinct beams spaced 2*pi / B apart, i.e. a full 360-degree scan.
    angle_range = 2.0 * math.pi * (beams - 1) / beams if beams > 1 else 0.0

    obstacles: list[dict[str, Any]] = []
    for d in peds:
        obstacles.append(
            {
                "kinematics": {"name": "omni"},
                "shape": {"name": "circle", "radius": d.radius},
                "state": state(d),
                "goal": rng.uniform(lo, hi, size=2).tolist() + [0.0],
                "vel_max": [PEDESTRIAN_VMAX, PEDESTRIAN_VMAX],
                "vel_min": [-PEDESTRIAN_VMAX, -PEDESTRIAN_VMAX],
                "behavior": {
                    "name": ped_behavior,
                    "wander": True,
                    "range_low": [lo, lo, -math.pi],
                    "range_high": [hi, hi, math.pi],
                },
            }
        )
    for d in statics:
        obstacles.append(
            {
                "shape": {"name": "circle", "radius": d.radius},
                "state": state(d),
                "static": True,
            }
        )
    corners = [[0.0, 0.0], [ARENA_SIZE, 0.0], [ARENA_SIZE, ARENA_SIZE], [0.0, ARENA_SIZE]]
    obstacles.append(
        {
            "shape": {"name": "linestring", "vertices": corners + [corners[0]]},
            "state": [0.0, 0.0, 0.0],
            "static": True,
        }
    )

    world = {
        "world": {
            "height": ARENA_SIZE,
            "width": ARENA_SIZE,
            "step_time": STEP_TIME,
            "sample_time": STEP_TIME,
            "offset": [0.0, 0.0],
            "collision_mode": "stop",
            "control_mode": "auto",
        },
        "robot": [
            {
                "kinematics": {"name": "omni"},
                "shape": {"name": "circle", "radius": robot.radius},
                "state": state(robot),
                "goal": robot_goal,
                "vel_max": [ROBOT_VMAX, ROBOT_VMAX],
                "vel_min": [-ROBOT_VMAX, -ROBOT_VMAX],
                "sensors": [
                    {
                        "type": "lidar2d",
                        "range_min": 0.0,
                        "range_max": LIDAR_RANGE,
                        "angle_range": angle_range,
                        "number": beams,
                        "noise": False,
                    }
                ],
            }
        ],
        "obstacle": obstacles,
    }
    return world


def nearest_surface(env: EnvBase) -> float:
    """Analytic distance from the robot's centre to the nearest obstacle surface.

    Uses the current positions of the circular obstacles and the four walls;
    a correct 360-degree scan's minimum range should match it up to the beam
    spacing and IR-SIM's polygonal approximation of circles.
    """
    rx, ry = (float(v) for v in env.robot.state[:2, 0])
    best = min(rx, ry, ARENA_SIZE - rx, ARENA_SIZE - ry)
    for obj in env.obstacle_list:
        if obj.shape == "circle":
            ox, oy = (float(v) for v in obj.state[:2, 0])
            best = min(best, math.hypot(rx - ox, ry - oy) - obj.radius)
    return best


@dataclass
class SceneResult:
    """Timing and sanity-check counters of one sampled scene."""

    setup_s: float
    elapsed_s: float
    steps: int
    resets: int
    collisions: int
    changed_steps: int
    returns: int
    scan_min: float
    lidar_ms: float
    final_scan_min: float
    final_nearest_surface: float


def make_env(world: dict[str, Any], seed: int) -> tuple[EnvBase, float]:
    """Write ``world`` to a temporary YAML file and build a headless env from it."""
    with tempfile.TemporaryDirectory(prefix="irsim_bench_") as tmp:
        yaml_path = Path(tmp) / "irsim_bench_world.yaml"
        yaml_path.write_text(yaml.safe_dump(world, sort_keys=False))
        t0 = time.perf_counter()
        env = irsim.make(
            str(yaml_path), display=False, headless=True, log_level="ERROR", seed=seed
        )
        setup_s = time.perf_counter() - t0
    return env, setup_s


def run_scene(args: argparse.Namespace, seed: int, steps: int, warmup: int) -> SceneResult:
    """Build the scene sampled from ``seed`` and time ``steps`` steps of it."""
    world = build_world(args.beams, args.pedestrians, args.static, args.ped_behavior, seed)
    env, setup_s = make_env(world, seed)
    lidar = env.robot.lidar
    assert lidar is not None and lidar.number == args.beams
    rng = np.random.default_rng([seed, 1])  # action stream, apart from the layout's
    episode_len = 0

    def advance() -> tuple[np.ndarray, bool]:
        """One benchmark step: act, observe, reset when the episode ends."""
        nonlocal episode_len
        env.step(rng.uniform(-ROBOT_VMAX, ROBOT_VMAX, size=(2, 1)))
        ranges = env.get_lidar_scan()["ranges"]
        episode_len += 1
        collided = bool(env.robot.collision)
        if env.done() or episode_len >= EPISODE_STEPS:
            env.reset()
            episode_len = 0
        return ranges, collided

    if warmup:
        for _ in range(warmup):
            advance()
        env.reset()
        episode_len = 0

    changed = collisions = resets = returns = 0
    scan_min = math.inf
    prev = env.get_lidar_scan()["ranges"].copy()

    t0 = time.perf_counter()
    for _ in range(steps):
        ranges, collided = advance()
        # ``ranges`` is the sensor's own buffer, updated in place each step.
        changed += not np.array_equal(ranges, prev)
        prev[:] = ranges
        returns += int(lidar.valid.sum())
        scan_min = min(scan_min, float(ranges.min()))
        collisions += collided
        resets += episode_len == 0
    elapsed = time.perf_counter() - t0

    # Lidar cost on its own: re-cast the scan from the current state.
    n_lidar = 50
    t0 = time.perf_counter()
    for _ in range(n_lidar):
        lidar.step(env.robot.state[:3])
    lidar_ms = 1e3 * (time.perf_counter() - t0) / n_lidar

    result = SceneResult(
        setup_s=setup_s,
        elapsed_s=elapsed,
        steps=steps,
        resets=resets,
        collisions=collisions,
        changed_steps=changed,
        returns=returns,
        scan_min=scan_min,
        lidar_ms=lidar_ms,
        final_scan_min=float(env.get_lidar_scan()["ranges"].min()),
        final_nearest_surface=nearest_surface(env),
    )
    env.end(0)
    return result


def run(args: argparse.Namespace) -> float:
    """Run the benchmark described by ``args``; return steps per second.

    The timed steps are split evenly over ``args.scenes`` independently
    sampled layouts: the cost of a scan depends strongly on how many
    obstacles lie within lidar range, so a single layout gives a biased rate.
    """
    print(
        f"irsim {irsim.__version__}: beams={args.beams} pedestrians={args.pedestrians} "
        f"static={args.static} ped_behavior={args.ped_behavior}+wander "
        f"scenes={args.scenes} steps={args.steps}"
    )
    per_scene = [
        args.steps // args.scenes + (k < args.steps % args.scenes)
        for k in range(args.scenes)
    ]
    results = [
        run_scene(args, args.seed + k, n, args.warmup if k == 0 else 0)
        for k, n in enumerate(per_scene)
        if n > 0
    ]

    steps = sum(r.steps for r in results)
    elapsed = sum(r.elapsed_s for r in results)
    rates = [r.steps / r.elapsed_s for r in results]
    print(
        f"setup_s={results[0].setup_s:.3f} (first env; mean over "
        f"{len(results)} envs {np.mean([r.setup_s for r in results]):.3f})"
    )
    print(
        f"timed_steps={steps} elapsed_s={elapsed:.3f} "
        f"resets={sum(r.resets for r in results)} "
        f"robot_collisions={sum(r.collisions for r in results)}"
    )
    print(
        f"ms_per_step={1e3 * elapsed / steps:.3f} "
        f"lidar_only_ms_per_scan={np.mean([r.lidar_ms for r in results]):.3f} "
        f"per_scene_steps_per_s=[{', '.join(f'{x:.0f}' for x in rates)}]"
    )
    print(
        f"scan_changed_steps={sum(r.changed_steps for r in results)}/{steps} "
        f"mean_beams_with_return={sum(r.returns for r in results) / steps:.2f}"
        f"/{args.beams} min_range_over_run={min(r.scan_min for r in results):.3f}"
    )
    last = results[-1]
    print(
        f"final_scan_min_range={last.final_scan_min:.3f} "
        f"(analytic nearest surface {last.final_nearest_surface:.3f})"
    )
    return steps / elapsed


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--beams", type=int, default=360, help="lidar beams over 360 deg")
    parser.add_argument("--pedestrians", type=int, default=6, help="moving obstacles")
    parser.add_argument("--static", type=int, default=4, help="static circular obstacles")
    parser.add_argument("--steps", type=int, default=2000, help="timed steps")
    parser.add_argument("--warmup", type=int, default=50, help="untimed warm-up steps")
    parser.add_argument(
        "--ped-behavior",
        choices=("dash", "rvo"),
        default="dash",
        help="IR-SIM pedestrian behaviour, used with wander (random waypoints)",
    )
    parser.add_argument(
        "--scenes", type=int, default=10, help="sampled layouts the steps are split over"
    )
    parser.add_argument("--seed", type=int, default=0, help="layout k uses seed + k")
    args = parser.parse_args(argv)
    if min(args.beams, args.steps, args.scenes) < 1:
        parser.error("--beams, --steps and --scenes must be >= 1")
    if min(args.pedestrians, args.static, args.warmup) < 0:
        parser.error("--pedestrians, --static and --warmup must be >= 0")
    return args


def main(argv: list[str] | None = None) -> None:
    steps_per_s = run(parse_args(argv))
    print(f"irsim_steps_per_s={steps_per_s:.1f}")


if __name__ == "__main__":
    main()
