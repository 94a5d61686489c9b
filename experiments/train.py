"""Train O-TD3, TD3 or DQN: `python -m experiments.train [key=value ...]` (Hydra-style overrides).

    python -m experiments.train                          # O-TD3 preset, CPU-sized default
    python -m experiments.train algo=td3 seed=1 num_envs=512 total_steps=2000000
    python -m experiments.train preset=otd3-plus num_seeds=3  # a named preset (NAMED_PRESETS in config.py)
    python -m experiments.train learner.batch_size=256 env.num_beams=180 run_dir=runs/mine
    python -m experiments.train checkpoint_buffer=true run_dir=runs/mine   # checkpoints that resume bitwise
    python -m experiments.train resume=runs/mine         # continue a run from its latest checkpoint
    python -m experiments.train resume=runs/mine total_steps=2000000   # ... for longer

Resume continues a run in its own directory from its latest checkpoint, with the run's saved
config.yaml as the base: only total_steps, eval_every, eval_envs, eval_targets, eval_steps,
checkpoint_every, checkpoint_buffer, keep_checkpoints and progress may be given with it
(`RESUME_OVERRIDES` in otd3_jax/learner/run.py says why); any other key is an error before anything
compiles. A resume is bitwise the uninterrupted run when its checkpoints hold the replay buffer
(checkpoint_buffer=true); otherwise the buffer refills from the restored policy (a warning says so).

What a run prints: the resolved config (also saved as <run_dir>/config.yaml), "compiling ..." while
the training chunk and the evaluation compile (minutes on a CPU the first time; JAX's cache makes
a rerun quick), then a progress bar over env transitions whose rate and ETA count training only:
  sps      env transitions per second over all copies (and seeds), last chunk
  success  share of the episodes that ended in the last chunk that reached their goal (training
           policy, exploration noise on, training scenarios)
  eval     success rate of the last evaluation: the benchmark's protocol (deterministic policy on
           eval_scenario, eval_envs copies x eval_targets consecutive targets, every attempt counted)
  overrides  the share of that evaluation's actions the safety filter replaced (0 without a filter;
           metrics.jsonl also has eval/unsafe_kept_rate)
  stage    curriculum stage (0: first scenario, 1: the training scenario)
The run directory holds metrics.jsonl (a row per chunk), tb/ (TensorBoard), the newest
keep_checkpoints checkpoints and, at the end, policy/ (what evaluate, benchmark and export read).

Top-level keys: preset algo scenario eval_scenario seed num_seeds num_envs total_steps buffer_size
learning_starts chunk_steps eval_every eval_envs eval_targets eval_steps checkpoint_every
checkpoint_buffer keep_checkpoints run_dir resume progress; nested groups: env.* learner.* her.* curriculum.*
distributed.* (see otd3_jax/learner/config.py for every key with its meaning).

Several processes (JAX's distributed runtime; docs/distributed.md): give every process the same
overrides plus distributed.coordinator=HOST:PORT distributed.num_processes=N distributed.process_id=I
(or distributed.auto=true under SLURM / Open MPI / Kubernetes); on one machine
`python -m experiments.launch processes=N -- <overrides>` does it for you. An unknown key or a bad value is an
error before anything compiles (with the nearest key: "did you mean 'learner.batch_size'?").
"""

from __future__ import annotations

import sys

from experiments import command_args


def parse(argv: list[str]):
    """The TrainConfig of the command line: the overrides on the preset, or with `resume=<run>` on
    that run's saved config. Raises ValueError for a bad override or a run that cannot resume."""
    resume = [a.split("=", 1)[1] for a in argv if a.startswith("resume=")]
    if not resume or not resume[-1]:
        from otd3_jax.learner.config import parse_overrides

        return parse_overrides(argv)
    from otd3_jax.learner.run import resume_config

    return resume_config(resume[-1], [a for a in argv if not a.startswith("resume=")])


def main(argv: list[str] | None = None) -> int:
    argv = command_args(argv, __doc__)
    if argv is None:
        return 0
    try:
        cfg = parse(argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import jax

    from otd3_jax.learner import distributed
    from otd3_jax.learner.run import NonFiniteError, run

    try:
        run(cfg)
    except NonFiniteError:
        return 1
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except jax.errors.JaxRuntimeError as e:
        if not distributed.enabled(cfg.distributed):
            raise
        # A peer died mid-collective: say which, then exit non-zero (the runtime's shutdown follows).
        print(f"error: {distributed.lost_message(e)}", file=sys.stderr, flush=True)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
