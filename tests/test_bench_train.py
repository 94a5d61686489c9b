"""experiments.bench_train --phases: arguments, and (slow) one small measurement end to end."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _bench(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.bench_train", *args], cwd=ROOT, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=timeout)


def test_phases_refuses_an_unknown_preset_and_bad_seed_counts():
    res = _bench("--phases", "--preset", "otd3-best")
    assert res.returncode == 2 and "--preset 'otd3-best': must be one of" in res.stdout
    res = _bench("--phases", "--phase-seeds", "0")
    assert res.returncode == 2 and "--phase-seeds [0]: every value must be >= 1" in res.stdout


@pytest.mark.slow
def test_phases_measures_compile_run_and_parts():
    small = ["num_envs=8", "eval_envs=4", "learner.batch_size=8", "buffer_size=4096"]
    res = _bench("--phases", "--phase-seeds", "1", "--chunk-steps", "2", "--repeats", "1", "--set", *small,
                 timeout=1500)
    assert res.returncode == 0, res.stdout[-3000:]
    out = res.stdout
    assert "side by side" in out and "compile_s_1_this=" in out
    for part in ("env step", "env step without the filter", "env step without the path hint",
                 "demonstrator labels", "buffer insert + sample", "2 gradient updates"):
        assert f"    {part} " in out, part
    for part in ("critic loss + gradient", "of it: the TD3 target", "actor loss + gradient", "clip + Adam (critic)",
                 "one batch sampled", "the whole update"):
        assert f"      {part} " in out, part
