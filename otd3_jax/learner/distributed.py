"""Several processes, one run: JAX's distributed runtime set up from `TrainConfig.distributed`.

JAX's multi-controller model (D15): every process runs the same program over a global mesh of all
processes' devices; XLA's collectives (gloo on CPU, NCCL on GPU) all-reduce the gradients; nothing
here moves data between processes by hand. This module starts the runtime once, before any JAX
computation, says which process is the primary (process 0, which alone writes the run directory)
and checks that the run's sizes divide over the global devices. docs/distributed.md tells the whole.
"""

from __future__ import annotations

import jax

from otd3_jax.learner.config import DistributedConfig, TrainConfig

# A process that stops sending heartbeats for this long is declared lost, and the runtime ends every
# other process with an error naming it. jax's default (100 s) is longer than the minute within which
# a lost process must be noticed; a chunk's compute never delays the heartbeat (a thread of its own).
HEARTBEAT_TIMEOUT_S = 20
# How long the processes wait for each other to connect at start (a process that never comes) and
# to leave together at exit (jax's defaults: 300 s each, five minutes of hanging after a loss).
INITIALIZATION_TIMEOUT_S = 120
SHUTDOWN_TIMEOUT_S = 30


def enabled(dc: DistributedConfig) -> bool:
    """Whether the config asks for the distributed runtime."""
    return bool(dc.coordinator) or dc.auto


def initialize(dc: DistributedConfig) -> None:
    """Start JAX's distributed runtime for `dc` (nothing for one process); idempotent.

    Must come before any JAX computation (it fixes which devices exist). On CPU the collectives go
    over gloo (set explicitly: XLA's CPU client otherwise has none across processes).
    Raises:
      ValueError: JAX had already computed something in this process, so the runtime cannot start.
    """
    if not enabled(dc) or jax.distributed.is_initialized():
        return
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise ValueError("distributed: JAX has already run a computation in this process, so "
                         "jax.distributed.initialize can no longer be called; start the run (run(cfg) or "
                         "python -m experiments.train) before anything else touches JAX")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = dict(initialization_timeout=INITIALIZATION_TIMEOUT_S, heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S,
                  shutdown_timeout_seconds=SHUTDOWN_TIMEOUT_S)
    if dc.auto:  # SLURM / Open MPI / Kubernetes variables give address, count and index.
        jax.distributed.initialize(**kwargs)
    else:
        jax.distributed.initialize(dc.coordinator, dc.num_processes, dc.process_id, **kwargs)


def is_primary() -> bool:
    """Whether this process writes the run directory, logs metrics and shows progress (process 0)."""
    return jax.process_index() == 0


def layout() -> str:
    """The global devices in words, e.g. '4 devices (2 processes x 2)'."""
    n, p = jax.device_count(), jax.process_count()
    return f"{n} device{'s' * (n != 1)}" + (f" ({p} processes x {jax.local_device_count()})" if p > 1 else "")


def check_layout(cfg: TrainConfig) -> None:
    """ValueError, before anything compiles, unless num_envs and learner.batch_size divide over the
    global devices (each device steps num_envs / devices copies and samples its share of each batch),
    or unless the running process count is the configured one."""
    d = cfg.distributed
    if enabled(d) and not d.auto and jax.process_count() != d.num_processes:
        raise ValueError(f"distributed.num_processes={d.num_processes}, but JAX's runtime has "
                         f"{jax.process_count()} processes")
    n = jax.device_count()
    for key, value in (("num_envs", cfg.num_envs), ("learner.batch_size", cfg.learner.batch_size)):
        if value % n:
            raise ValueError(f"{key}={value} must be divisible by the global device count, {layout()}")


def barrier(name: str) -> None:
    """Every process waits here until all have come (no-op for one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def broadcast_int(value: int) -> int:
    """Process 0's `value` on every process (e.g. the time stamp of a default run directory's name)."""
    if jax.process_count() == 1:
        return value
    import numpy as np
    from jax.experimental import multihost_utils

    return int(multihost_utils.broadcast_one_to_all(np.int32(value)))


def lost_processes() -> list[int] | None:
    """The processes JAX's runtime has declared lost (they stopped sending heartbeats), asked after a
    collective failed; None when the coordination service itself (in process 0) cannot be reached.

    The runtime answers once it has decided about every process, so this may wait up to
    HEARTBEAT_TIMEOUT_S for a process that died a moment ago.
    """
    from jax._src import distributed as jax_distributed

    client = jax_distributed.global_state.client
    if client is None:
        return []
    everyone = list(range(jax.process_count()))
    try:
        live = client.get_live_nodes(everyone)
    except Exception:  # noqa: BLE001 - any failure to reach the service means it is gone.
        return None
    return [p for p in everyone if p not in live]


def lost_message(error: Exception) -> str:
    """A line naming the lost process(es) for `error`, a collective that failed in a distributed run."""
    first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    me = jax.process_index()
    lost = lost_processes()
    if lost is None:
        who = "process 0 (it runs the coordination service) is unreachable: it was lost"
    elif lost:
        who = f"process{'es' * (len(lost) > 1)} {', '.join(map(str, lost))} stopped sending heartbeats: lost"
    else:
        who = "no process is reported lost"
    return f"process {me} of {jax.process_count()}: a collective failed ({first}); {who}"
