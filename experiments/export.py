"""Export a trained policy for a robot: an ONNX model, or NumPy weights with a NumPy-only runner.

    python -m experiments.export run_dir=pretrained/otd3-path-mid format=onnx out=exports/otd3-path-mid.onnx
    python -m experiments.export run_dir=pretrained/otd3-path-mid format=numpy out=exports/otd3-path-mid.npz
    python -m experiments.export run_dir=runs/<run> format=numpy seed_index=2

Keys: run_dir (a run directory or a policy folder), format (onnx | numpy), out (the file to write;
default exports/<policy folder>-s<seed_index>.onnx or .npz), seed_index (which of the run's
trained seeds, 0), safety_source (scan: the policy's safety filter, run by `Policy.command` of the
NumPy runner, reads the scans, whatever it trained with; default: as trained), engine (onnx: the graph written from the weights with the `onnx` package, the
default; jax2onnx: the JAX policy traced by jax2onnx, which must be importable).

format=onnx writes <out> (input `obs` (batch, D) float32, output `action` (batch, A), and
`q_values` for DQN; the metadata JSON in metadata_props["otd3_jax"]) and <out>.json.
format=numpy writes <out>.npz (weights and `metadata_json`, loadable with allow_pickle=False),
<out>.json and `otd3_runtime.py` beside them, which runs the policy with NumPy alone.
The metadata (observation layout, lidar pooling, action scaling, safety filter and path hint
needs) and a robot loop: docs/deploy.md.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

from experiments import check_run_dir, main_of


@dataclass
class ExportConfig:
    run_dir: str = ""
    format: str = ""  # onnx | numpy
    out: str = ""
    seed_index: int = 0
    engine: str = "onnx"  # onnx | jax2onnx (format=onnx only)
    safety_source: str = ""  # "" = as trained; scan: ship the scan-only filter (Policy.command) with it.


def parse(argv: list[str]) -> ExportConfig:
    """ExportConfig from `key=value` arguments; ValueError names a bad key or value and what is allowed."""
    from otd3_jax.export import ENGINES, FORMATS
    from otd3_jax.learner.config import merge_overrides

    cfg = merge_overrides(ExportConfig, argv, what="argument")
    check_run_dir(cfg.run_dir)
    if cfg.format not in FORMATS:
        raise ValueError(f"format={cfg.format!r} is invalid: must be one of {FORMATS}")
    if cfg.engine not in ENGINES:
        raise ValueError(f"engine={cfg.engine!r} is invalid: must be one of {ENGINES}")
    if cfg.engine != "onnx" and cfg.format != "onnx":
        raise ValueError(f"engine={cfg.engine!r} makes an ONNX model: use it with format=onnx")
    if cfg.seed_index < 0:
        raise ValueError(f"seed_index={cfg.seed_index} is invalid: must be >= 0")
    if not cfg.out:
        name = os.path.basename(os.path.normpath(cfg.run_dir))
        cfg.out = os.path.join("exports", f"{name}-s{cfg.seed_index}.{'onnx' if cfg.format == 'onnx' else 'npz'}")
    return cfg


def run(cfg: ExportConfig) -> list[str]:
    """Export as `cfg` says; returns the paths written."""
    from otd3_jax import export

    ex = export.load(cfg.run_dir, cfg.seed_index,
                     (f"env.safety_source={cfg.safety_source}",) if cfg.safety_source else ())
    if cfg.format == "onnx":
        return export.write_onnx(ex, cfg.out, cfg.engine)
    return export.write_numpy(ex, cfg.out)


def main(argv: list[str] | None = None) -> int:
    def body(args: list[str]) -> int:
        for path in run(parse(args)):
            print(f"wrote {path}")
        return 0

    return main_of(body, argv, __doc__)


if __name__ == "__main__":
    sys.exit(main())
