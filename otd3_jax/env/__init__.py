"""The crowd-navigation environment: `make(name_or_yaml_path, **overrides)` and its pure parts."""

from __future__ import annotations

import dataclasses

from otd3_jax.env import kinematics, lidar, observation, pedestrians, reward, scenarios, scene
from otd3_jax.env.env import METRIC_KEYS, NavEnv, sample_goal, sample_pose, step_batch
from otd3_jax.env.lidar import scan
from otd3_jax.env.scenarios import PRESETS, SCENARIO_NAMES, ScenarioSpec, get_spec, get_specs
from otd3_jax.env.scene import make_scene
from otd3_jax.env.types import PED_MODELS, EnvParams, EnvState, Pedestrians, RewardCoefs, ScenarioData, Scene

_SCENARIO_OVERRIDES = {"randomize", "num_peds", "ped_speed", "ped_heading_noise", "arena"}
_PARAM_FIELDS = {f.name for f in dataclasses.fields(EnvParams)}
_COEF_FIELDS = {f.name for f in dataclasses.fields(RewardCoefs)}


def make(
    name_or_path: str | ScenarioSpec = "train-crowded",
    share_with: tuple[str, ...] | None = None,
    **overrides,
) -> NavEnv:
    """Build the env for a preset name, a YAML path or a `ScenarioSpec`.

    Args:
      name_or_path: one of `SCENARIO_NAMES` or a `.yaml` scenario file (format in `scenarios`); a
        layout list (`procgen-dev`, `procgen-test`) resets into its first layout and fits them all.
      share_with: scenarios whose data must fit this env's padded capacities, so that swapping
        scenario data (curriculum, evaluation) never recompiles. Default: all presets (plus this one;
        not the procgen ones, whose capacities make every step dearer).
      **overrides: any `EnvParams` field (e.g. `num_beams=36`, `safety_filter=True`), a scenario
        field (`randomize`, `num_peds`, `ped_speed`, `ped_heading_noise`, `arena`) or a reward
        coefficient prefixed with `reward_` (e.g. `reward_goal_bonus=100.0`).
    Raises:
      ValueError: unknown scenario or key, bad value, geometry that cannot hold goals or pedestrians.
    """
    spec = name_or_path if isinstance(name_or_path, ScenarioSpec) else get_spec(name_or_path)
    scen_over = {k: overrides.pop(k) for k in list(overrides) if k in _SCENARIO_OVERRIDES}
    coef_over = {k[len("reward_"):]: overrides.pop(k) for k in list(overrides) if k.startswith("reward_")}
    unknown = set(overrides) - _PARAM_FIELDS
    bad_coef = set(coef_over) - _COEF_FIELDS
    if unknown or bad_coef:
        raise ValueError(
            f"unknown env option(s) {sorted(unknown | {'reward_' + c for c in bad_coef})}; allowed: EnvParams fields "
            f"{sorted(_PARAM_FIELDS)}, scenario fields {sorted(_SCENARIO_OVERRIDES)}, reward_<{'|'.join(sorted(_COEF_FIELDS))}>"
        )
    if overrides.get("ped_model") in PED_MODELS:  # One model asked for: this env's own scenario walks by it.
        scen_over["ped_model"] = overrides["ped_model"]
    if scen_over:
        scen_over = {k: (tuple(v) if isinstance(v, list) else v) for k, v in scen_over.items()}
        spec = dataclasses.replace(spec, **scen_over)
    # A layout list's other layouts (its first is `spec`); none for a single scenario, whose overridden
    # spec must not be padded for as it was before the overrides.
    own = get_specs(name_or_path)[1:] if isinstance(name_or_path, str) else ()
    others = [o for s in (PRESETS if share_with is None else share_with) for o in get_specs(s)]
    caps = scenarios.capacities([spec, *own, *others])
    # Pedestrian models: this scenario's and those it is explicitly shared with (not the default set,
    # which only sizes the padding): "mixed" compiles both and each copy walks by its scenario's model.
    models = {m for sp in [spec, *own, *(others if share_with is not None else [])] for m in sp.ped_models}
    overrides.setdefault("ped_model", models.pop() if len(models) == 1 else "mixed")
    overrides.setdefault("procgen_layouts", caps.pop("procgen_layouts"))
    randomize = caps.pop("randomize_layouts")
    overrides.setdefault("randomize_layouts", randomize)
    if randomize and not overrides["randomize_layouts"]:
        raise ValueError("randomize_layouts=False but a scenario used with this env randomises its layout")
    for k, v in caps.items():
        if k in overrides and overrides[k] < v:
            raise ValueError(f"{k}={overrides[k]} is too small for the scenarios: need >= {v}")
        overrides.setdefault(k, v)
    params = EnvParams(**overrides)
    scenarios.check_feasible(spec, params)
    import jax.numpy as jnp  # Local: keep module import light.

    coefs = RewardCoefs(**{k: jnp.float32(v) for k, v in coef_over.items()})
    return NavEnv(params, spec, coefs)


__all__ = [
    "make", "NavEnv", "EnvParams", "EnvState", "Pedestrians", "RewardCoefs", "ScenarioData", "Scene",
    "ScenarioSpec", "PRESETS", "SCENARIO_NAMES", "get_specs", "METRIC_KEYS", "make_scene", "scan", "sample_goal", "sample_pose", "step_batch",
    "kinematics", "lidar", "observation", "pedestrians", "reward", "scenarios", "scene",
]
