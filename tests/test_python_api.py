"""The Python API: `run(cfg, progress_fn=...)`, and training / loading on any brax Env the user passes."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from otd3_jax.learner import train as T
from otd3_jax.learner.run import load_policy, run
from test_learner_train import PointEnv, shared, tiny

# 16 updates per step: with the default 2 (600 updates in all), 4 of 4 seeds ended below the untrained
# policy (about -1.1 against -0.7); with 16, every one reached about -0.14.
POINT = ("algo=td3", "num_envs=16", "total_steps=4800", "learning_starts=320", "learner.batch_size=64",
         "learner.updates_per_step=16", "eval_envs=16", "eval_steps=10")


def _eval_rows(run_dir: str) -> list[dict]:
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    return [r for r in rows if any(k.startswith("eval/") for k in r)]


def test_progress_fn_gets_every_evaluation_row(tmp_path):
    """Our env, 4 chunks evaluated every 2: two calls, each with that evaluation's metrics.jsonl row."""
    calls = []
    cfg = shared("total_steps=640", "eval_every=2", f"run_dir={tmp_path / 'run'}")
    out = run(cfg, log=lambda *_: None, progress_fn=lambda step, m: calls.append((step, m)))
    rows = _eval_rows(out["run_dir"])
    assert len(rows) == len(calls) == 2
    assert [s for s, _ in calls] == [r["env_steps"] for r in rows] == [320, 640]
    for (step, m), row in zip(calls, rows):
        assert isinstance(step, int) and set(m) == set(row) and m == row
        assert {"eval/success_rate", "eval/avg_reward", "training/critic_loss"} <= set(m)


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_make_train_trains_any_brax_env():
    """The jittable entry point on a 2-D point env (not navigation): the return beats the untrained one."""
    env = PointEnv()
    cfg = tiny(*POINT)
    key = jax.random.PRNGKey(0)
    tr = T.make_trainer(cfg, env=env, eval_env=env)
    untrained = jax.jit(tr.init)(T.train_key(key)).params
    before = float(jax.jit(tr.evaluate)(untrained, T.eval_key(key))["avg_reward"])
    ts, metrics, ev = jax.jit(T.make_train(cfg, env=env, eval_env=env))(key)
    assert metrics["critic_loss"].shape == (T.num_chunks(cfg),)
    assert float(ev["avg_reward"]) > before + 0.1, (before, float(ev["avg_reward"]))


@pytest.mark.slow  # Default-suite budget (issue 17): a training run; -m slow runs it.
def test_run_and_load_policy_on_any_brax_env(tmp_path):
    """`run(cfg, env=...)` trains the point env; `load_policy(path, env=...)` gives back the same actions."""
    env, calls = PointEnv(), []
    cfg = tiny(*POINT, f"run_dir={tmp_path / 'run'}")
    out = run(cfg, log=lambda *_: None, progress_fn=lambda step, m: calls.append(step), env=env, eval_env=env)
    per_chunk, n = cfg.num_envs * cfg.chunk_steps, T.num_chunks(cfg)
    assert calls == [(i + 1) * per_chunk for i in range(n) if (i + 1) % cfg.eval_every == 0 or i == n - 1]
    assert out["eval"]["avg_reward"] > -0.4, out["eval"]  # Untrained: about -0.7 (test_make_train_...).
    params, loaded_cfg, policy = load_policy(out["run_dir"], env=PointEnv())
    assert loaded_cfg.algo == "td3"
    obs = jax.random.uniform(jax.random.PRNGKey(3), (32, 2), minval=-1.0, maxval=1.0)
    tr = T.make_trainer(cfg, env=env, eval_env=env)
    np.testing.assert_array_equal(np.asarray(policy(params, obs)), np.asarray(tr.policy(out["state"].params, obs)))
    with pytest.raises(ValueError, match="env="):
        load_policy(out["run_dir"])

    class Wider(PointEnv):
        observation_size = 3

    with pytest.raises(ValueError, match="observation_size 2"):
        load_policy(out["run_dir"], env=Wider())
