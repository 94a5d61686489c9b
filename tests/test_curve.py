"""experiments.curve's figure: success against training wall time per seed, from runs' metrics."""

import json
import os

import pytest

from otd3_jax.figures import success_vs_time
from otd3_jax.learner.config import parse_overrides, to_yaml


def _run(tmp_path, name, seeds, rows):
    d = tmp_path / name
    d.mkdir()
    (d / "config.yaml").write_text(to_yaml(parse_overrides([f"num_seeds={seeds}"])))
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return str(d)


def test_success_vs_time_plots_evaluated_rows_and_refuses_runs_without_them(tmp_path):
    a = _run(tmp_path, "a", 3, [{"env_steps": 100, "time_s": 60.0, "eval/success_rate": 0.5},
                                {"env_steps": 200, "time_s": 120.0},  # No evaluation in this chunk: skipped.
                                {"env_steps": 300, "time_s": 180.0, "eval/success_rate": 0.9}])
    b = _run(tmp_path, "b", 1, [{"env_steps": 100, "time_s": 30.0, "eval/success_rate": 0.2}])
    out = success_vs_time({"plus": a, "otd3": b}, str(tmp_path / "fig.png"))
    assert os.path.getsize(out) > 1000
    none = _run(tmp_path, "c", 1, [{"env_steps": 100, "time_s": 30.0}])
    with pytest.raises(ValueError, match="eval/success_rate"):
        success_vs_time({"c": none}, str(tmp_path / "fig2.png"))
