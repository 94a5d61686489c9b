"""The committed policies under pretrained/ load with `load_policy` and act in their own env."""

import os

import jax
import numpy as np
import pytest

from otd3_jax import env as E
from otd3_jax.learner.config import env_kwargs
from otd3_jax.learner.run import load_policy

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "pretrained")


FOLDERS = [("otd3", "otd3"), ("td3", "td3"), ("dqn", "dqn"), ("otd3-evade", "otd3"), ("otd3-path", "otd3"),
           ("otd3-path-near22", "otd3"), ("otd3-path-mid", "otd3"), ("otd3-path-mix", "otd3"), ("otd3-path-ahead", "otd3")]
DEFAULT = ("otd3",)  # The rest under -m slow (the default suite's budget).


@pytest.mark.parametrize("folder,algo", [pytest.param(f, a, marks=() if f in DEFAULT else pytest.mark.slow)
                                         for f, a in FOLDERS])
def test_pretrained_policy_loads_and_acts(folder, algo):
    params, cfg, policy = load_policy(os.path.join(ROOT, folder))
    assert cfg.algo == algo and cfg.num_seeds == 3
    assert cfg.env.safety_fallback == ("evade" if folder.startswith("otd3-") else "stop")
    assert cfg.env.path_hint == folder.startswith("otd3-path")
    assert cfg.env.path_clearance == (0.4 if folder in ("otd3-path-mid", "otd3-path-mix", "otd3-path-ahead") else 0.0)
    assert cfg.learner.action_prior == ("hint-mix" if folder in ("otd3-path-mix", "otd3-path-ahead") else "none")
    assert cfg.env.safety_horizon == (4 if folder == "otd3-path-ahead" else 1)
    leaves = jax.tree.leaves(params)
    assert leaves and all(x.shape[0] == 3 for x in leaves)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    env = E.make("eval-2", **env_kwargs(cfg))
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 8))
    acts = [np.asarray(policy(jax.tree.map(lambda x: x[s], params), st.obs)) for s in range(3)]
    for a in acts:
        assert a.shape == (8, env.action_size) and np.all(np.abs(a) <= 1.0 + 1e-6)
    assert not np.allclose(acts[0], acts[1])  # Seeds are different policies.


def test_load_policy_rejects_a_folder_without_one(tmp_path):
    with pytest.raises(ValueError, match="holds no policy"):
        load_policy(str(tmp_path))


def test_pretrained_otd3_plus_is_its_preset():
    """pretrained/otd3-plus, otd3-field, otd3-field-skip, otd3-field-escape and otd3-field-imitate were trained by `preset=<name> num_seeds=3`
    (otd3-field-skip as `preset=otd3-field learner.demo_skip_unsafe=true`, otd3-field-imitate as `preset=otd3-field-escape
    learner.imitate_escapes=true learner.escape_walker_range=1.5`: the same keys): each saved config
    is the preset's in every key but where the run lived and its logging."""
    from otd3_jax.learner.config import parse_overrides
    from otd3_jax.learner.run import config_changes, policy_config

    for name in ("otd3-plus", "otd3-field", "otd3-field-skip", "otd3-field-escape", "otd3-field-imitate",
                 "otd3-field-pending"):
        saved = policy_config(os.path.join(ROOT, name))
        preset = parse_overrides([f"preset={name}", "num_seeds=3"])
        changes = config_changes(saved, preset)
        changes.pop("progress", None)  # The progress bar: logging only (otd3-field trained with it off).
        assert changes == {}, name
    field = policy_config(os.path.join(ROOT, "otd3-field")).env
    assert (field.safety_source, field.sensors, field.sensor_randomize) == ("scan", "realistic", True)
