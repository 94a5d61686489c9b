"""Multi-process training on JAX's distributed runtime, on localhost (docs/distributed.md).

Every run here is a subprocess (`python -m experiments.launch` or `experiments.train`): a process's
JAX devices are fixed when JAX starts, and the runtime can start once per process. The two layouts
compared (2 processes x 1 device over gloo, 1 process x 2 forced devices) run in separate processes
on purpose: CPU collectives combined with a forced host device count have crashed XLA before
(openxla/xla#16430).
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np
import pytest

import test_learner_train as learner_train
from experiments import launch
from otd3_jax.learner import config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHUNK = 16 * 10  # Transitions per chunk of the tiny config (num_envs x chunk_steps).
# The default suite's tiny program, 3 chunks, learning from the end of chunk 1 (so that gradients are
# averaged over the devices in chunk 2), the buffer in the final checkpoint (the whole TrainState).
TINY = [*learner_train.TINY, *learner_train.SHARED, "eval_every=0", "checkpoint_every=0", "checkpoint_buffer=true",
        f"total_steps={3 * CHUNK}"]


def _env(**extra: str) -> dict[str, str]:
    """A subprocess's environment: CPU, this checkout first on the path, the tests' compilation cache
    (a rerun of the suite compiles nothing), no forced device count unless `extra` gives one."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OTD3_JAX_CACHE=os.environ.get("OTD3_TEST_JAX_CACHE",
                                             os.path.join(tempfile.gettempdir(), "otd3_jax_test_cache")))
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    return env


def _start(args: list[str], **env: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, env=_env(**env), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _finish(p: subprocess.Popen, timeout: float = 600) -> str:
    out, _ = p.communicate(timeout=timeout)
    assert p.returncode == 0, out[-4000:]
    return out


def _checkpoint(run_dir: str) -> dict[str, np.ndarray]:
    """The latest checkpoint of a run (state and buffer), every leaf whole on this process's one device."""
    import orbax.checkpoint as ocp

    with open(os.path.join(run_dir, "checkpoints", "latest.json")) as f:
        path = os.path.join(run_dir, json.load(f)["path"])
    ck, dev = ocp.StandardCheckpointer(), jax.sharding.SingleDeviceSharding(jax.devices()[0])
    out = {}
    for part in ("state", "buffer"):
        meta = ck.metadata(os.path.join(path, part))
        meta = getattr(meta, "item_metadata", meta)
        abstract = {k: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=dev) for k, m in dict(meta).items()}
        out.update({f"{part}{k}": np.asarray(v) for k, v in ck.restore(os.path.join(path, part), abstract).items()})
    return out


def _assert_bitwise(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    """Same leaves, same dtypes, same bytes (NaN padding of the buffer's episode table included)."""
    assert a.keys() == b.keys()
    differ = [k for k in a if a[k].dtype != b[k].dtype or a[k].tobytes() != b[k].tobytes()]
    assert not differ, {k: float(np.nanmax(np.abs(a[k].astype(float) - b[k].astype(float)))) for k in differ}


def test_distributed_keys_are_checked_before_jax_starts(monkeypatch):
    for bad, word in [(["distributed.coordinator=nohost"], "HOST:PORT"),
                      (["distributed.coordinator=h:1", "distributed.num_processes=2", "distributed.process_id=2"],
                       "process_id"),
                      (["distributed.num_processes=2"], "coordinator"),
                      (["distributed.auto=true", "distributed.num_processes=2"], "auto"),
                      (["distributed.coordinator=h:1", "distributed.num_processes=3"], "num_processes \\(3\\)"),
                      (["distributed.coordinator=h:1", "distributed.num_processes=2", "num_seeds=2"], "num_seeds")]:
        with pytest.raises(ValueError, match=word):
            config.parse_overrides([*learner_train.TINY, *bad])
    # The launcher checks the global device count (both numbers named) before starting anything.
    with pytest.raises(ValueError, match="num_envs=18 must be divisible by the global device count, 4 "
                                         "\\(2 processes x 2\\)"):
        launch.run_dir_of([*learner_train.TINY, "num_envs=18"], 2, 2)
    with pytest.raises(ValueError, match="set by the launcher"):
        launch.run_dir_of([*learner_train.TINY, "distributed.process_id=1"], 2, 1)
    for bad, word in [([], "processes=N"), (["processes=two"], "whole number"), (["algo=td3"], "before `--`"),
                      (["processes=2", "devices=0"], "devices=0")]:
        with pytest.raises(ValueError, match=word):
            launch.parse_launcher(bad)
    assert launch.parse_launcher(["processes=3"]) == {"processes": 3, "devices": 1, "port": 0}
    # One CPU device per process is the CPU's own: any forced count is removed (openxla/xla#16430).
    env = launch.process_env(1, 1, gpu=False)
    assert "xla_force_host_platform_device_count" not in env.get("XLA_FLAGS", "")
    assert "--xla_force_host_platform_device_count=2" in launch.process_env(1, 2, gpu=False)["XLA_FLAGS"]
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    assert launch.process_env(1, 2, gpu=True)["CUDA_VISIBLE_DEVICES"] == "2,3"
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,5,6,7")
    assert launch.process_env(1, 2, gpu=True)["CUDA_VISIBLE_DEVICES"] == "6,7"
    with pytest.raises(ValueError, match="CUDA_VISIBLE_DEVICES"):
        launch.process_env(2, 2, gpu=True)


def test_two_processes_train_as_one_process_with_two_devices(tmp_path):
    """2 processes x 1 device (gloo all-reduce) and 1 process x 2 devices train the same run bit for
    bit: one program over a 2-device mesh either way, each copy's key by its global index, each
    device's batch share by its global index, and a sum of two gradients is the same in any order."""
    two, one = str(tmp_path / "two"), str(tmp_path / "one")
    procs = [_start(["experiments.launch", "processes=2", "--", *TINY, f"run_dir={two}"]),
             _start(["experiments.train", *TINY, f"run_dir={one}"], XLA_FLAGS="--xla_force_host_platform_device_count=2")]
    out_two, out_one = _finish(procs[0]), _finish(procs[1])
    assert "data parallel over 2 devices (2 processes x 1): 8 copies each" in out_two, out_two[-3000:]
    assert "data parallel over 2 devices: 8 copies each" in out_one, out_one[-3000:]
    a, b = _checkpoint(two), _checkpoint(one)
    assert int(a["state.updates"]) == 2 * 11  # Learning from chunk 1's last step on: 2 all-reduced updates a step.
    _assert_bitwise(a, b)
    # Process 0 alone wrote the run directory: one row per chunk, the others' output in process-1.log.
    rows = [json.loads(line) for line in open(os.path.join(two, "metrics.jsonl"))]
    assert [r["chunk"] for r in rows] == [0, 1, 2]
    ref = [json.loads(line) for line in open(os.path.join(one, "metrics.jsonl"))]
    assert [{k: v for k, v in r.items() if k.startswith("training/")} for r in rows] == \
        [{k: v for k, v in r.items() if k.startswith("training/")} for r in ref]
    log1 = open(os.path.join(two, "process-1.log")).read()
    assert "data parallel over 2 devices (2 processes x 1)" in log1 and "compiled in" in log1
    assert config.from_yaml(os.path.join(two, "config.yaml")).distributed == config.DistributedConfig()
    with open(os.path.join(two, "checkpoints", "latest.json")) as f:
        assert json.load(f)["processes"] == 2


def _wait_for(path: str, text: str, count: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if os.path.exists(path) and open(path).read().count(text) >= count:
            return
        time.sleep(0.5)
    raise AssertionError(f"{text!r} not seen {count} times in {path} within {timeout} s")


@pytest.mark.slow  # Two runs of two processes that train until one is killed.
def test_a_killed_process_ends_the_others_within_a_minute(tmp_path):
    long = [*TINY, "total_steps=100000000"]
    # The runtime itself: processes started by hand, process 1 killed mid-training; process 0 ends non-zero
    # naming it (its heartbeat stops; distributed.HEARTBEAT_TIMEOUT_S).
    port = launch.free_port()
    logs = [str(tmp_path / f"p{i}.log") for i in range(2)]
    procs = []
    for i in range(2):
        with open(logs[i], "w") as f:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "experiments.train", *long, f"run_dir={tmp_path / 'bare'}",
                 f"distributed.coordinator=127.0.0.1:{port}", "distributed.num_processes=2",
                 f"distributed.process_id={i}"], cwd=ROOT, env=_env(), stdout=f, stderr=subprocess.STDOUT))
    try:
        for log in logs:
            _wait_for(log, "compiled in", 1, 600)
        time.sleep(2)  # Into the chunks: process 0 waits in the gradients' all-reduce for process 1.
        procs[1].send_signal(signal.SIGKILL)
        t0 = time.monotonic()
        procs[0].wait(timeout=60)
        took = time.monotonic() - t0
    finally:
        for p in procs:
            p.kill()
    assert procs[0].returncode != 0 and took < 60, (procs[0].returncode, took)
    assert "process 1 stopped sending heartbeats: lost" in open(logs[0]).read()

    # The launcher: it names the process that died and ends the others at once.
    run_dir = str(tmp_path / "launched")
    p = _start(["experiments.launch", "processes=2", "--", *long, f"run_dir={run_dir}"])
    try:
        _wait_for(os.path.join(run_dir, "process-1.log"), "compiled in", 1, 600)
        children = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()
        victim = [c for c in children if "distributed.process_id=1" in open(f"/proc/{c}/cmdline").read().replace("\0", " ")]
        assert len(victim) == 1, children
        time.sleep(2)
        os.kill(int(victim[0]), signal.SIGKILL)
        t0 = time.monotonic()
        out, _ = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode != 0 and time.monotonic() - t0 < 60
    assert "launch: process 1 was killed by signal 9 (SIGKILL)" in out and "ending the others" in out, out[-3000:]
    assert not subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True).stdout  # None left behind.


@pytest.mark.slow  # Three runs of two processes.
def test_two_process_resume_continues_bitwise_and_refuses_another_count(tmp_path):
    keys = [*TINY, "checkpoint_every=2"]
    full, part = str(tmp_path / "full"), str(tmp_path / "part")
    procs = [_start(["experiments.launch", "processes=2", "--", *keys, f"total_steps={4 * CHUNK}", f"run_dir={full}"]),
             _start(["experiments.launch", "processes=2", "--", *keys, f"total_steps={2 * CHUNK}", f"run_dir={part}"])]
    for p in procs:
        _finish(p)
    # Another process count is refused before anything compiles.
    for args, count in ((["experiments.train", f"resume={part}"], "this run has 1"),
                        (["experiments.launch", "processes=1", "--", f"resume={part}"], "this run has 1")):
        res = subprocess.run([sys.executable, "-m", *args, f"total_steps={4 * CHUNK}"], cwd=ROOT, env=_env(),
                             capture_output=True, text=True, timeout=300)
        assert res.returncode != 0 and "saved by 2 processes" in res.stderr and count in res.stderr, res.stderr[-2000:]
        assert "compiling" not in res.stdout
    out = _finish(_start(["experiments.launch", "processes=2", "--", f"resume={part}", f"total_steps={4 * CHUNK}"]))
    assert "resuming" in out
    _assert_bitwise(_checkpoint(full), _checkpoint(part))
    assert [json.loads(line)["chunk"] for line in open(os.path.join(part, "metrics.jsonl"))] == [0, 1, 2, 3]


def _slurm_job_id() -> str:
    """A SLURM job id whose coordinator port is free now (jax's SLURM detection: 61440 + id mod 4096)."""
    for job in random.sample(range(4096), 64):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", 61440 + job))
            except OSError:
                continue
            return str(job)
    raise AssertionError("no free port in 61440..65535")


@pytest.mark.slow  # Two runs of two processes.
def test_auto_reads_slurm_variables(tmp_path):
    """distributed.auto=true: jax.distributed.initialize() finds coordinator, count and index in SLURM's
    variables (set here by hand, as srun sets them for 2 tasks on one node), and the run is the one
    the launcher's explicit keys train."""
    auto, launched = str(tmp_path / "auto"), str(tmp_path / "launched")
    job = _slurm_job_id()
    slurm = dict(SLURM_JOB_ID=job, SLURM_STEP_NODELIST="localhost", SLURM_NTASKS="2", SLURM_STEP_NUM_NODES="1")
    procs = [_start(["experiments.train", *TINY, f"run_dir={auto}", "distributed.auto=true"], **slurm,
                    SLURM_PROCID=str(i), SLURM_LOCALID=str(i)) for i in range(2)]
    procs.append(_start(["experiments.launch", "processes=2", "--", *TINY, f"run_dir={launched}"]))
    outs = [_finish(p) for p in procs]
    assert "data parallel over 2 devices (2 processes x 1)" in outs[0] and "data parallel" in outs[1]
    _assert_bitwise(_checkpoint(auto), _checkpoint(launched))
