"""Start one multi-process training run on this machine: `python -m experiments.launch processes=N -- <train overrides>`.

    python -m experiments.launch processes=2 -- algo=td3 num_envs=512 run_dir=runs/two
    python -m experiments.launch processes=2 devices=2 -- algo=td3 num_envs=512   # 2 x 2 devices
    python -m experiments.launch processes=2 -- resume=runs/two total_steps=2000000

Starts N processes of `python -m experiments.train <overrides>` that meet on 127.0.0.1 at a free
port (JAX's distributed runtime: `distributed.coordinator`, `num_processes`, `process_id` are set
for each), with JAX_PLATFORMS as you have it: on CPU their collectives go over gloo, on GPU over
NCCL. Each process gets one device unless `devices=K`: K forced host devices on CPU
(--xla_force_host_platform_device_count=K), K GPUs of CUDA_VISIBLE_DEVICES (or of all) on GPU.
Process 0's output is this command's; process i's goes to <run_dir>/process-<i>.log. If any process
fails, the others are ended and this command exits with its status (1 if it was killed by a signal).
The run directory is named here (run_dir=, resume=, or the default runs/... of experiments.train)
so that every process writes into the same one. Several hosts: docs/distributed.md.

Launcher keys (before `--`): processes (>= 1, required), devices (per process, default 1), port
(0 = a free one).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time

from experiments import command_args

LAUNCHER_KEYS = {"processes": 0, "devices": 1, "port": 0}  # processes=0: not given (it is required).
GRACE_S = 10.0  # How long an ended process may take to exit after SIGTERM before SIGKILL.


def parse_launcher(args: list[str]) -> dict[str, int]:
    """The launcher's `key=value` pairs as ints. Raises ValueError naming a bad one."""
    out = dict(LAUNCHER_KEYS)
    for a in args:
        k, sep, v = a.partition("=")
        if not sep or k not in LAUNCHER_KEYS:
            raise ValueError(f"launcher argument {a!r}: expected one of {', '.join(f'{k}=' for k in LAUNCHER_KEYS)} "
                             f"before `--` (training overrides come after it)")
        if not v.isdigit():
            raise ValueError(f"launcher argument {a!r}: {k} must be a whole number")
        out[k] = int(v)
    if out["devices"] < 1:
        raise ValueError(f"devices={out['devices']} is invalid: must be >= 1 (devices per process)")
    if out["processes"] < 1:
        raise ValueError("processes=N (N >= 1) is required: python -m experiments.launch processes=2 -- <overrides>")
    if not 0 <= out["port"] < 65536:
        raise ValueError(f"port={out['port']} is invalid: must be in [0, 65536)")
    return out


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def on_gpu() -> bool:
    """Whether JAX will run on GPUs: JAX_PLATFORMS names one, or is unset and nvidia-smi lists one.
    Asked without starting JAX here (a launcher that held the GPUs would starve its processes)."""
    platforms = os.environ.get("JAX_PLATFORMS", "").lower()
    if platforms:
        return any(p in platforms for p in ("cuda", "gpu", "rocm"))
    smi = shutil.which("nvidia-smi")
    if not smi:
        return False
    res = subprocess.run([smi, "-L"], capture_output=True, text=True)
    return res.returncode == 0 and "GPU" in res.stdout


def process_env(i: int, devices: int, gpu: bool) -> dict[str, str]:
    """The environment of process i: the user's, with its `devices` devices chosen (GPUs i*devices, ...
    of those visible; on CPU a forced host device count when more than one)."""
    env = dict(os.environ)
    if gpu:
        visible = [d for d in env.get("CUDA_VISIBLE_DEVICES", "").split(",") if d.strip()]
        mine = visible[i * devices:(i + 1) * devices] if visible else [str(d) for d in range(i * devices, (i + 1) * devices)]
        if len(mine) < devices:
            raise ValueError(f"process {i} needs {devices} GPU(s), but CUDA_VISIBLE_DEVICES={env['CUDA_VISIBLE_DEVICES']} "
                             f"lists {len(visible)}")
        env["CUDA_VISIBLE_DEVICES"] = ",".join(mine)
    else:
        # One device is the CPU's own: no forced count at all (forced counts with gloo: openxla/xla#16430).
        flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
        env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices}"] * (devices > 1))
    return env


def run_dir_of(overrides: list[str], n: int, devices: int) -> tuple[str, list[str]]:
    """(run directory, overrides naming it): the config is parsed and checked here for n processes of
    `devices` each, before any process starts (a resume also against the process count that saved
    its checkpoint), and a default run directory is named once for all of them.
    Raises ValueError for a config that cannot run so."""
    from experiments import train as train_cli

    if any(o.split("=", 1)[0].startswith("distributed.") for o in overrides):
        raise ValueError("distributed.* is set by the launcher; give processes= (and devices=) before `--` instead")
    meet = ["distributed.coordinator=127.0.0.1:1", f"distributed.num_processes={n}"] if n > 1 else []
    cfg = train_cli.parse([*overrides, *meet])
    for key, value in (("num_envs", cfg.num_envs), ("learner.batch_size", cfg.learner.batch_size)):
        if value % (n * devices):
            raise ValueError(f"{key}={value} must be divisible by the global device count, {n * devices} "
                             f"({n} processes x {devices})")
    if cfg.resume:
        from otd3_jax.learner.run import latest_checkpoint

        saved = int(latest_checkpoint(cfg.resume).get("processes", 1))  # parse() checked that there is one.
        if saved != n:
            raise ValueError(f"resume={cfg.resume!r}: its checkpoint was saved by {saved} process"
                             f"{'es' * (saved != 1)}, and this run has {n}; give processes={saved}")
        return cfg.resume, overrides
    if cfg.run_dir:
        return cfg.run_dir, overrides
    from otd3_jax.learner.run import default_run_dir

    run_dir = default_run_dir(cfg)
    return run_dir, [*overrides, f"run_dir={run_dir}"]


def _describe(code: int) -> str:
    return f"was killed by signal {-code} ({signal.Signals(-code).name})" if code < 0 else f"exited with status {code}"


def _end(procs: list[subprocess.Popen]) -> None:
    """SIGTERM every process still running, SIGKILL those still there after GRACE_S."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + GRACE_S
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def launch(n: int, overrides: list[str], devices: int = 1, port: int = 0, log=None) -> int:
    """Run `experiments.train` with `overrides` as n processes on 127.0.0.1; returns the exit status.

    0 when every process exits 0; otherwise the first failure's status (1 for a signal), the others ended.
    """
    log = log or (lambda s: print(f"launch: {s}", file=sys.stderr, flush=True))
    gpu = on_gpu()
    run_dir, overrides = run_dir_of(overrides, n, devices)
    port = port or free_port()
    os.makedirs(run_dir, exist_ok=True)
    log(f"{n} process{'es' * (n != 1)} on 127.0.0.1:{port} ({'GPU' if gpu else 'CPU, gloo collectives'}, "
        f"{devices} device{'s' * (devices != 1)} each); run_dir={run_dir}; process 0's output follows"
        + (f", process i's is in {os.path.join(run_dir, 'process-<i>.log')}" if n > 1 else ""))
    envs = [process_env(i, devices, gpu) for i in range(n)]  # Every error before the first process starts.
    procs, files = [], []
    try:
        for i in range(n):
            cmd = [sys.executable, "-m", "experiments.train", *overrides, f"distributed.coordinator=127.0.0.1:{port}",
                   f"distributed.num_processes={n}", f"distributed.process_id={i}"]
            out = None
            if i > 0:
                out = open(os.path.join(run_dir, f"process-{i}.log"), "w")
                files.append(out)
            procs.append(subprocess.Popen(cmd, env=envs[i], stdout=out,
                                          stderr=subprocess.STDOUT if out else None))
        while True:
            codes = [p.poll() for p in procs]
            failed = [(i, c) for i, c in enumerate(codes) if c not in (None, 0)]
            if failed:  # Several at once (one killed, one ended by the runtime for it): every one named.
                for i, code in failed:
                    where = "" if i == 0 else f" (its output: {os.path.join(run_dir, f'process-{i}.log')})"
                    log(f"process {i} {_describe(code)}{where}")
                log("ending the others")
                _end(procs)
                code = failed[0][1]
                return code if code > 0 else 1
            if all(c == 0 for c in codes):
                return 0
            time.sleep(0.2)
    except KeyboardInterrupt:
        log("interrupted; ending every process")
        _end(procs)
        return 130
    finally:
        for f in files:
            f.close()


def main(argv: list[str] | None = None) -> int:
    argv = command_args(argv, __doc__)
    if argv is None:
        return 0
    if "--" not in argv:
        print("error: usage: python -m experiments.launch processes=N [devices=K] [port=P] -- <train overrides>",
              file=sys.stderr)
        return 2
    cut = argv.index("--")
    try:
        opts = parse_launcher(argv[:cut])
        return launch(opts["processes"], argv[cut + 1:], opts["devices"], opts["port"])
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
