"""Golden rollouts: per-target outcomes of two committed policies, pinned in tests/golden/outcomes.json.

Any change that alters a rollout (env, filter, planner, policy loading, protocol) fails here. When a
change is meant to alter rollouts, regenerate the file and say why in the commit:

    python tests/test_golden.py --write
"""

from __future__ import annotations

import json
import os
import sys

import jax
import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
GOLDEN = os.path.join(HERE, "golden", "outcomes.json")
POLICIES = ("otd3", "otd3-path-ahead")  # pretrained/<name>, training seed 0.
SCENARIOS = ("eval-2", "procgen-dev")  # procgen-dev: its first layout (a dev layout, never a test one).
COPIES, TARGETS, SEED = 2, 4, 0


def rollout(policy_name: str, scenario: str) -> dict:
    """{outcome, actions, path_mm}: (COPIES, TARGETS) lists from the protocol, training seed 0."""
    from otd3_jax import env as E
    from otd3_jax.evaluate import make_protocol
    from otd3_jax.learner.config import env_kwargs
    from otd3_jax.learner.run import load_policy

    params, cfg, policy = load_policy(os.path.join(ROOT, "pretrained", policy_name))
    params = jax.tree.map(lambda x: x[0], params)
    env = E.make(scenario, share_with=(scenario,), **env_kwargs(cfg))
    data = env.scenario_layouts(scenario)[0]
    a = jax.device_get(make_protocol(env, policy, targets=TARGETS, copies=COPIES)(params, jax.random.PRNGKey(SEED), data))
    return dict(outcome=np.asarray(a.outcome).tolist(), actions=np.asarray(a.actions).tolist(),
                path_mm=np.round(np.asarray(a.path_length) * 1000).astype(int).tolist())


CASES = [pytest.param(s, p, marks=() if (s, p) == ("eval-2", "otd3") else pytest.mark.slow)
         for s in SCENARIOS for p in POLICIES]  # One case in the default suite, all under -m slow.


@pytest.mark.parametrize("scenario,policy_name", CASES)
def test_golden_rollout(policy_name, scenario):
    with open(GOLDEN) as f:
        want = json.load(f)[f"{policy_name}/{scenario}"]
    got = rollout(policy_name, scenario)
    # Float rounding differs between CPU families (XLA vectorises for each ISA: the file was written on
    # a Xeon; on one AMD EPYC a procgen-dev target of otd3-path-ahead takes 19 actions instead of 47 to
    # the same outcome; on another, otd3's second procgen-dev copy drifts 27 mm over a 240-action
    # time-out and its last target ends otherwise), and a copy's later targets then start elsewhere.
    # So each copy must equal the file, outcome, actions and path within 2 mm, up to its first target
    # that differs in any of them: that target may not be its first, and at least half of all targets
    # must come before such a target. A change to the env, filter, planner or policy parts at the first.
    out, acts = np.asarray(got["outcome"]), np.asarray(got["actions"])
    same = ((out == np.asarray(want["outcome"])) & (acts == np.asarray(want["actions"]))
            & (np.abs(np.asarray(got["path_mm"]) - np.asarray(want["path_mm"])) <= 2))
    before = np.cumsum(~same, axis=1) == 0
    assert before[:, 0].all() and before.sum() >= before.size // 2, (
        f"per-target rollouts changed (see the module docstring): {got} != {want}")

if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit(f"usage: python {sys.argv[0]} --write   (regenerates {GOLDEN})")
    sys.path.insert(0, ROOT)
    out = {f"{p}/{s}": rollout(p, s) for p in POLICIES for s in SCENARIOS}
    os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
    with open(GOLDEN, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out))
