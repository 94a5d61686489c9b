"""Export a saved policy for deployment: an ONNX model, or an `.npz` of weights run by NumPy alone.

Both carry the same metadata (a JSON object, `metadata(...)`): the observation layout entry by
entry (name, unit, scale), how lidar beams are pooled, the action's scaling and kinematics, and the
env options the policy was trained under (safety filter, path hint) that a robot must reproduce.
The command is `python -m experiments.export`; docs/deploy.md shows the robot side.

ONNX graphs are written with `onnx.helper` from the same weights the NumPy runtime
(`otd3_jax/export_runtime.py`) uses, op for op as `otd3_jax.learner.networks` computes (Flax's
LayerNorm with its fast variance). `engine="jax2onnx"` traces the JAX policy with jax2onnx instead;
jax2onnx is not a dependency: every release from 0.14 to 0.17.1 pins orbax-checkpoint < 0.11.37,
and this package needs orbax-checkpoint >= 0.12, so pip cannot install both (docs/deploy.md).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import numpy as np

from otd3_jax.env import kinematics, lidar, observation, safety
from otd3_jax.env.types import EnvParams
from otd3_jax.learner import config
from otd3_jax.learner import networks
from otd3_jax import export_runtime

FORMATS = ("onnx", "numpy")
ENGINES = ("onnx", "jax2onnx")
OPSET = 17
RUNTIME_NAME = "otd3_runtime.py"  # The NumPy runtime's name next to an exported .npz.


def env_params(cfg: config.TrainConfig) -> EnvParams:
    """The static env parameters a policy trained with (robot, lidar, filter, path hint), no scenario."""
    return config.env_params(config.deployed(cfg))


def observation_entries(p: EnvParams) -> list[dict]:
    """Every entry of the observation vector in order: index, name, unit (of the raw quantity), scale
    (the raw quantity is divided by it), meaning."""
    lay = observation.ObsLayout.of(p)
    pos, wl, L = observation.POS_SCALE, kinematics.wheel_limit(p), lay.lidar_size
    step = 2 * np.pi / (L if p.obs_bins else p.num_beams)
    out: list[dict] = []

    def add(name, unit, scale, meaning):
        out.append(dict(index=len(out), name=name, unit=unit, scale=float(scale), meaning=meaning))

    add("position_x", "m", pos, "robot x in the world frame")
    add("position_y", "m", pos, "robot y in the world frame")
    add("velocity_x", "m/s", p.v_max, "executed velocity x, world frame")
    add("velocity_y", "m/s", p.v_max, "executed velocity y, world frame")
    add("omega", "rad/s", p.omega_max, "executed angular velocity")
    add("cos_heading", "1", 1.0, "cos of the heading in the world frame")
    add("sin_heading", "1", 1.0, "sin of the heading in the world frame")
    for i in range(3):
        add(f"wheel_{i + 1}", "rad/s", wl, f"wheel {i + 1} speed (wheel at {60 + 120 * i} deg)")
    add("collision", "0/1", 1.0, "1 on the terminal observation of a collision, else 0")
    for h in range(1 + p.lidar_history):
        tag = "lidar" if h == 0 else f"lidar_prev{h}"
        for k in range(L):
            lo, hi = np.degrees(k * step), np.degrees((k + 1) * step)
            add(f"{tag}_{k}", "m", p.max_range, f"min range over beams at [{lo:.1f}, {hi:.1f}) deg CCW from the "
                f"robot's +x axis" + ("" if h == 0 else f", the scan {h} step(s) before"))
    if p.path_hint:
        add("hint_cos_bearing", "1", 1.0, "cos of the path hint's waypoint bearing in the robot frame")
        add("hint_sin_bearing", "1", 1.0, "sin of the path hint's waypoint bearing in the robot frame")
        add("hint_path_length", "m", pos, "path cost left to the goal along the hint's field")
    if p.observe_pending:
        for i, name in enumerate(["vx", "vy", "omega"] if p.action_mode == "omni" else ["v", "omega"]):
            add(f"pending_{name}", "1", 1.0, f"action {i} commanded at the last step (in [-1, 1]), which the base "
                "executes at this one")
    if p.observe_escape:
        n_esc = safety.escape_size(p) // 2
        names = ["zero"] + [f"escape_{round(360 * i / safety.EVADE_DIRECTIONS)}deg" for i in range(n_esc - 1)]
        for name in names:
            add(f"{name}_clear_share", "1", 1.0, f"scan filter: share of the safety horizon the {name} twist stays "
                "clear of the scans' predicted returns (0 unless free after dt)")
        for name in names:
            add(f"{name}_room", "m", safety.ESCAPE_CAP, f"scan filter: the {name} twist's clearance beyond "
                "robot_radius + safety_margin over the horizon, up to escape_cap")
    add("goal_x", "m", pos, "goal x in the world frame")
    add("goal_y", "m", pos, "goal y in the world frame")
    add("goal_distance", "m", pos, "straight-line distance to the goal")
    add("goal_cos_bearing", "1", 1.0, "cos of the goal bearing in the robot frame")
    add("goal_sin_bearing", "1", 1.0, "sin of the goal bearing in the robot frame")
    assert len(out) == lay.size
    return out


def _slice(s: slice) -> list[int]:
    return [s.start, s.stop]


def metadata(cfg: config.TrainConfig, hidden: list[int], source: dict) -> dict:
    """The JSON metadata of an exported policy (docs/deploy.md names every key)."""
    from otd3_jax.env import planner

    p = env_params(cfg)
    lay = observation.ObsLayout.of(p)
    lc = cfg.learner
    discrete = cfg.algo == "dqn"
    omni = p.action_mode == "omni"
    net = dict(type="q_network" if discrete else "actor", hidden=list(hidden), activation="relu",
               layer_norm_epsilon=1e-6, layer_norm="flax fast variance: max(0, E[x^2] - E[x]^2)",
               view="egocentric" if lc.egocentric else "full",
               prior="none" if discrete else lc.action_prior, prior_gain=networks.PRIOR_GAIN,
               prior_mix=lc.prior_mix if lc.action_prior == "hint-mix" else 0.0,
               output="twist_table[argmax Q]" if discrete else "tanh (see prior)")
    bins = p.obs_bins or p.num_beams
    angles = lidar.beam_angles(p.num_beams)
    guide = ("a geodesic distance field to the goal over a path_grid x path_grid grid of the static map "
             "(otd3_jax.env.planner.distance_field, once per goal) and the waypoint it gives from the robot's "
             "position (planner.waypoint, every step): the goal itself when the straight line is free, else the "
             "farthest of the next path_lookahead cells of steepest descent seen along a free line. The "
             "observation gets cos, sin of the waypoint's bearing in the robot frame and the path cost left / 10.")
    return {
        "format": export_runtime.FORMAT,
        "format_version": export_runtime.FORMAT_VERSION,
        "source": source,
        "algo": cfg.algo,
        "network": net,
        "observation": {
            "size": lay.size,
            "dtype": "float32",
            "layout": {"position": _slice(lay.position), "velocity": _slice(lay.velocity), "omega": lay.omega,
                       "heading": _slice(lay.heading), "wheels": _slice(lay.wheels), "collision": lay.collision,
                       "lidar": _slice(lay.lidar), "lidar_history": _slice(lay.lidar_history),
                       "guide": _slice(lay.guide), "pending": _slice(lay.pending), "escape": _slice(lay.escape), "goal_block": _slice(lay.goal_block)},
            "scales": {"position": observation.POS_SCALE, "velocity": p.v_max, "omega": p.omega_max,
                       "wheels": kinematics.wheel_limit(p), "lidar": p.max_range},
            "lidar": {"num_beams": p.num_beams, "bins": p.obs_bins, "pooling": "min" if p.obs_bins else "none",
                      "beams_per_bin": p.num_beams // bins, "max_range": p.max_range,
                      "beam_angle_rad": "2*pi*i/num_beams, counter-clockwise from the robot's +x axis",
                      "first_beam_rad": float(angles[0]), "beam_step_rad": float(2 * np.pi / p.num_beams),
                      "history": p.lidar_history, "noise_std_trained": p.lidar_noise_std},
            "entries": observation_entries(p),
        },
        "action": {
            "size": p.action_size,
            "mode": p.action_mode, "range": [-1.0, 1.0], "frame": "robot (body)",
            "names": ["vx", "vy", "omega"] if omni else ["v", "omega"],
            "scale": [p.v_max, p.v_max, p.omega_max] if omni else [p.v_max, p.omega_max],
            "units": ["m/s", "m/s", "rad/s"] if omni else ["m/s", "rad/s"],
            "dt": p.dt,
            "kinematics": {"wheel_radius": p.wheel_radius, "wheel_base": p.wheel_base, "gear_ratio": p.gear_ratio,
                           "wheel_angles_deg": [60.0, 180.0, 300.0], "wheel_limit": kinematics.wheel_limit(p),
                           "inverse_matrix": kinematics.inverse_matrix(p.wheel_radius, p.wheel_base,
                                                                       p.gear_ratio).tolist(),
                           "forward_matrix": kinematics.forward_matrix(p.wheel_radius, p.wheel_base,
                                                                       p.gear_ratio).tolist(),
                           "saturation": "all three wheels scaled together so none exceeds wheel_limit"},
        },
        "env": {
            "robot_radius": p.robot_radius, "goal_radius": p.goal_radius, "dt": p.dt,
            "safety_filter": p.safety_filter, "safety_fallback": p.safety_fallback,
            "safety_margin": p.safety_margin, "safety_horizon": p.safety_horizon,
            "safety_source": p.safety_source, "sensors": p.sensors,
            "scan_filter": {"sectors": safety.sectors(p), "gate_speed": safety.GATE_SPEED,
                            "tolerance": safety.TOLERANCE, "evade_directions": safety.EVADE_DIRECTIONS,
                            "escape_cap": safety.ESCAPE_CAP, "escape_after_pending": p.escape_after_pending,
                            "deadband_sigmas": safety.DEADBAND_SIGMAS, "rate_order": safety.rate_order(p),
                            "range_noise": [float(v) for v in safety.range_noise_spec(p)],
                            "motion": p.scan_motion, "despike": p.despikes_scans, "half_beam_sectors": True,
                            "segment": {
                                "jump": safety.SEG_JUMP, "min_beams": safety.SEG_MIN_BEAMS,
                                "max_radius": safety.SEG_MAX_RADIUS, "max_segments": safety.MAX_SEGMENTS,
                                "centroid_tol": safety.CENTROID_TOL, "depth": safety.SEG_DEPTH,
                                "centroid_noise": p.scan_centroid_deadband,
                                "occluded": p.scan_occluded_segments}},
            "ped_radius": p.ped_radius,
            "path_hint": p.path_hint, "path_grid": p.path_grid, "path_lookahead": p.path_lookahead,
            "path_clearance": p.path_clearance, "path_margin": planner.PATH_MARGIN,
            "path_clearance_cost": planner.PATH_CLEARANCE_COST,
            "path_hint_needs": guide if p.path_hint else None,
            "safety_filter_needs": (("the scan filter, which Policy.command runs from the raw scan and the "
                                     "odometry pose (otd3_jax.env.safety.scan_filter)") if p.safety_source == "scan" else
                                    ("before executing a twist, the pose predicted after dt must keep "
                                     "robot_radius + safety_margin from static geometry and pedestrians (otd3_jax.env."
                                     "env.NavEnv.safety_filter, an oracle: it read the simulator's truth, which the "
                                     "export cannot hold); else " + ("stop" if p.safety_fallback == "stop" else
                                     "the candidate twist clear longest, then farthest from pedestrians")))
            if p.safety_filter else None,
        },
        "config": config.to_yaml(cfg),
    }


def _hidden_of(net: dict) -> list[int]:
    mlp = net["params"]["MLP_0"]
    n = sum(k.startswith("LayerNorm_") for k in mlp)
    return [int(mlp[f"Dense_{i}"]["bias"].shape[-1]) for i in range(n)]


def weights_of(net: dict, cfg: config.TrainConfig) -> dict[str, np.ndarray]:
    """One seed's network as flat float32 arrays: dense{i}_kernel (in, out), dense{i}_bias,
    norm{i}_scale, norm{i}_bias, and DQN's twist_table (num_actions, A)."""
    mlp = net["params"]["MLP_0"]
    n = len(_hidden_of(net))
    out: dict[str, np.ndarray] = {}
    for i in range(n + 1):
        out[f"dense{i}_kernel"] = np.asarray(mlp[f"Dense_{i}"]["kernel"], np.float32)
        out[f"dense{i}_bias"] = np.asarray(mlp[f"Dense_{i}"]["bias"], np.float32)
    for i in range(n):
        out[f"norm{i}_scale"] = np.asarray(mlp[f"LayerNorm_{i}"]["scale"], np.float32)
        out[f"norm{i}_bias"] = np.asarray(mlp[f"LayerNorm_{i}"]["bias"], np.float32)
    if cfg.algo == "dqn":
        act = 3 if cfg.env.action_mode == "omni" else 2
        out["twist_table"] = networks.twist_table(act, cfg.learner.dqn_levels)
    return out


@dataclasses.dataclass
class Exported:
    """One seed of a saved policy, ready to write."""

    weights: dict[str, np.ndarray]
    metadata: dict
    params: dict  # That seed's JAX parameters (for the policy function).
    policy: object  # (params, obs) -> action, the JAX policy.


def load(run_dir: str, seed_index: int = 0, env_overrides: tuple[str, ...] = ()) -> Exported:
    """Seed `seed_index` of the policy saved in `run_dir` (a run directory or a policy folder).

    `env_overrides`: `env.<option>=<value>` pairs the robot runs under instead of the trained ones
    (e.g. `env.safety_source=scan`: export the scan filter with a policy trained with the oracle's).

    Raises:
      ValueError: no policy there, or a seed index outside [0, num_seeds).
    """
    import jax

    from otd3_jax.learner.run import load_policy, policy_config

    cfg = policy_config(run_dir)  # Checks the folder before anything is built.
    if not 0 <= seed_index < cfg.num_seeds:
        raise ValueError(f"seed_index={seed_index} is invalid: {run_dir!r} holds {cfg.num_seeds} seed(s), "
                         f"so it must be in [0, {cfg.num_seeds - 1}]")
    params, cfg, policy = load_policy(run_dir)
    bad = [o for o in env_overrides if not o.startswith("env.")]
    if bad:
        raise ValueError(f"env_overrides {bad} are invalid: each must be env.<option>=<value>")
    cfg = config.validate(config.merge_overrides(cfg, list(env_overrides)))
    if cfg.num_seeds > 1:
        params = jax.tree.map(lambda x: x[seed_index], params)
    params = jax.tree.map(np.asarray, params)
    net = params["q" if cfg.algo == "dqn" else "actor"]
    source = {"run_dir": os.path.abspath(run_dir), "seed_index": seed_index, "num_seeds": cfg.num_seeds,
              "seed": cfg.seed}
    return Exported(weights_of(net, cfg), metadata(cfg, _hidden_of(net), source), params, policy)


# ------------------------------------------------------------------ NumPy
def write_numpy(ex: Exported, out: str) -> list[str]:
    """`out` (.npz: weights + metadata_json), `<out>.json` beside it and the runtime `otd3_runtime.py`."""
    base = out[:-4] if out.endswith(".npz") else out
    npz, js = base + ".npz", base + ".json"
    os.makedirs(os.path.dirname(os.path.abspath(npz)), exist_ok=True)
    text = json.dumps(ex.metadata, indent=1)
    np.savez(npz, metadata_json=np.array(text), **ex.weights)
    with open(js, "w") as f:
        f.write(text + "\n")
    runtime = os.path.join(os.path.dirname(os.path.abspath(npz)), RUNTIME_NAME)
    shutil.copyfile(export_runtime.__file__, runtime)
    return [npz, js, runtime]


# ------------------------------------------------------------------ ONNX
def onnx_model(weights: dict[str, np.ndarray], meta: dict):
    """The policy as an ONNX graph (opset 17): input `obs` (batch, D) float32, output `action`
    (batch, A) (and `q_values` for DQN), the metadata JSON in metadata_props["otd3_jax"]."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    net, lay = meta["network"], meta["observation"]["layout"]
    D, A = meta["observation"]["size"], meta["action"]["size"]
    nodes, inits = [], [numpy_helper.from_array(np.asarray(v, np.float32), k) for k, v in weights.items()]
    count = [0]

    def const(value, dtype=np.float32) -> str:
        name = f"c{len(inits)}"
        inits.append(numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def op(kind: str, *inputs: str, **attrs) -> str:
        count[0] += 1
        name = f"{kind.lower()}{count[0]}"
        nodes.append(helper.make_node(kind, list(inputs), [name], name=name, **attrs))
        return name

    def cols(x: str, start: int, stop: int) -> str:
        return op("Slice", x, const([start], np.int64), const([stop], np.int64), const([1], np.int64))

    x = "obs"
    if net["view"] == "egocentric":  # observation.egocentric
        h, v, g = lay["heading"][0], lay["velocity"][0], lay["goal_block"][0]
        c, s, vx, vy = cols(x, h, h + 1), cols(x, h + 1, h + 2), cols(x, v, v + 1), cols(x, v + 1, v + 2)
        bx = op("Add", op("Mul", c, vx), op("Mul", s, vy))
        by = op("Sub", op("Mul", c, vy), op("Mul", s, vx))
        om = lay["omega"]
        x = op("Concat", bx, by, cols(x, om, om + 1), cols(x, lay["wheels"][0], g), cols(x, g + 2, D), axis=-1)
    n = len(net["hidden"])
    eps = const(net["layer_norm_epsilon"])
    for i in range(n):  # networks.MLP, Flax LayerNorm with fast variance.
        y = op("Add", op("MatMul", x, f"dense{i}_kernel"), f"dense{i}_bias")
        mu = op("ReduceMean", y, axes=[-1], keepdims=1)
        mu2 = op("ReduceMean", op("Mul", y, y), axes=[-1], keepdims=1)
        var = op("Max", op("Sub", mu2, op("Mul", mu, mu)), const(0.0))
        mul = op("Mul", op("Reciprocal", op("Sqrt", op("Add", var, eps))), f"norm{i}_scale")
        x = op("Relu", op("Add", op("Mul", op("Sub", y, mu), mul), f"norm{i}_bias"))
    logits = op("Add", op("MatMul", x, f"dense{n}_kernel"), f"dense{n}_bias")
    outputs = [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", A])]
    if net["type"] == "q_network":
        idx = op("ArgMax", logits, axis=-1, keepdims=0, select_last_index=0)
        nodes.append(helper.make_node("Gather", ["twist_table", idx], ["action"], axis=0))
        nodes.append(helper.make_node("Identity", [logits], ["q_values"]))
        outputs.append(helper.make_tensor_value_info("q_values", TensorProto.FLOAT, ["batch", len(weights["twist_table"])]))
    elif net["prior"] == "none":
        nodes.append(helper.make_node("Tanh", [logits], ["action"]))
    else:  # observation.hint_action: (cos, sin, 0) of the waypoint bearing.
        g = lay["guide"][0]
        prior = op("Mul", cols("obs", g, g + 3), const([1.0, 1.0, 0.0]))
        if net["prior"] == "hint-mix":
            mix = net["prior_mix"]
            nodes.append(helper.make_node("Add", [op("Mul", prior, const(1.0 - mix)),
                                                  op("Mul", op("Tanh", logits), const(mix))], ["action"]))
        else:
            nodes.append(helper.make_node("Tanh", [op("Add", logits, op("Mul", prior, const(net["prior_gain"])))],
                                          ["action"]))
    graph = helper.make_graph(nodes, "otd3_jax_policy",
                              [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", D])], outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="otd3_jax")
    model.ir_version = 8  # Readable by onnxruntime >= 1.10.
    onnx.checker.check_model(model)
    _set_metadata(model, meta)
    return model


def _set_metadata(model, meta: dict) -> None:
    from onnx import helper

    del model.metadata_props[:]
    helper.set_model_props(model, {"otd3_jax": json.dumps(meta), "format": meta["format"],
                                   "format_version": str(meta["format_version"]), "algo": meta["algo"]})


def jax2onnx_model(ex: Exported):
    """The JAX policy traced by jax2onnx (optional: see the module docstring), same metadata."""
    try:
        from jax2onnx import to_onnx
    except ImportError as e:
        raise ValueError(f"engine=jax2onnx needs jax2onnx importable ({e}); see docs/deploy.md") from None
    D = ex.metadata["observation"]["size"]
    model = to_onnx(lambda obs: ex.policy(ex.params, obs), [("batch", D)], return_mode="proto")
    _set_metadata(model, ex.metadata)
    return model


def write_onnx(ex: Exported, out: str, engine: str = "onnx") -> list[str]:
    """`out` (.onnx), the metadata also at `<out>.json`."""
    import onnx

    model = onnx_model(ex.weights, ex.metadata) if engine == "onnx" else jax2onnx_model(ex)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    onnx.save(model, out)
    js = (out[:-5] if out.endswith(".onnx") else out) + ".json"
    with open(js, "w") as f:
        f.write(json.dumps(ex.metadata, indent=1) + "\n")
    return [out, js]
