"""Evaluate with one term of the realistic sensors switched off, to measure what each term costs.

    python -m experiments.sensor_terms off=spurious run_dir=pretrained/otd3-plus scenario=eval-3 copies=8 \
        targets=25 env.safety_source=scan env.sensors=realistic out_dir=/tmp/x

off: one of range_noise | dropped | spurious | velocity_noise | latency (`otd3_jax.env.sensors.TERMS`);
every other argument goes to `python -m experiments.evaluate` unchanged (its split rules included).
The term is switched off in this process only, before anything is traced: its levels in
`sensors.NOMINAL` are set to 0 (latency: `sensors.LATENCY = False`). Needs env.sensors=realistic.
"""

from __future__ import annotations

import sys

from experiments import command_args


def parse(argv: list[str]) -> tuple[str, list[str]]:
    """The term to switch off and the arguments left for `experiments.evaluate` (checked by its `parse`).

    Raises ValueError naming a bad `off=` or a missing env.sensors=realistic, before anything is traced."""
    from otd3_jax.env import sensors
    from experiments import evaluate

    offs = [a.split("=", 1)[1] for a in argv if a.startswith("off=")]
    rest = [a for a in argv if not a.startswith("off=")]
    if len(offs) != 1:
        raise ValueError(f"off= given {len(offs)} times ({offs}): give exactly one of {tuple(sensors.TERMS)}")
    if offs[0] not in sensors.TERMS:
        raise ValueError(f"off={offs[0]!r}: must be one of {tuple(sensors.TERMS)}")
    if "env.sensors=realistic" not in rest:
        raise ValueError("switching a realistic term off needs env.sensors=realistic")
    evaluate.parse(rest)
    return offs[0], rest


def main(argv: list[str] | None = None) -> int:
    argv = command_args(argv, __doc__)
    if argv is None:
        return 0
    from otd3_jax.env import sensors

    try:
        term, rest = parse(argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if term == "latency":
        sensors.LATENCY = False
    else:
        sensors.NOMINAL = sensors.NOMINAL.copy()
        sensors.NOMINAL[list(sensors.TERMS[term])] = 0.0
    print(f"realistic sensors without {term}: levels {sensors.NOMINAL.tolist()}, latency {sensors.LATENCY}")
    from experiments import evaluate

    return evaluate.main(rest)


if __name__ == "__main__":
    sys.exit(main())
