"""experiments.benchmark: arguments, where it writes, and (slow) a whole small run."""

from __future__ import annotations

import json
import os

import pytest

from experiments import benchmark

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OTD3 = os.path.join(ROOT, "pretrained", "otd3")


def test_bad_arguments_are_clear_errors(capsys):
    assert benchmark.main([f"run_dir={OTD3}", "split=validation"]) == 2
    assert "split='validation' is invalid: must be one of ['dev', 'test']" in capsys.readouterr().err
    assert benchmark.main(["run_dir=/nonexistent", "split=dev"]) == 2
    assert benchmark.main([f"run_dir={OTD3}", "copies=0"]) == 2
    assert benchmark.main([f"run_dir={OTD3}", "policy=planner"]) == 2
    assert benchmark.main([f"run_dir={OTD3}", "spilt=dev"]) == 2  # Unknown key.
    assert benchmark.main([f"run_dir={OTD3}", "filter=maybe"]) == 2


def test_default_out_dir_is_outside_the_policy_folder():
    cfg = benchmark.parse([f"run_dir={OTD3}/", "split=test"])
    assert benchmark.default_out_dir(cfg) == os.path.join("eval", "otd3", "benchmark-test")
    cfg = benchmark.parse([f"run_dir={OTD3}", "split=dev", "policy=hint"])
    assert benchmark.default_out_dir(cfg).endswith("benchmark-dev-hint")
    cfg = benchmark.parse([f"run_dir={OTD3}", "split=dev", "policy=dwa"])
    assert benchmark.default_out_dir(cfg).endswith("benchmark-dev-dwa")
    for off in ("filter=off", "filter=false"):  # YAML reads "off" as false.
        cfg = benchmark.parse([f"run_dir={OTD3}", "split=test", "policy=hint", off])
        assert cfg.filter is False and benchmark.default_out_dir(cfg).endswith("benchmark-test-hint-filter-off")
    assert benchmark.parse([f"run_dir={OTD3}", "filter=on"]).filter is True


def test_other_sensors_and_filter_source_are_env_overrides(capsys):
    cfg = benchmark.parse([f"run_dir={OTD3}", "split=dev", "sensors=realistic", "safety_source=scan", "filter=off"])
    assert benchmark.env_overrides(cfg) == ("env.safety_filter=false", "env.sensors=realistic", "env.safety_source=scan")
    assert benchmark.default_out_dir(cfg).endswith("benchmark-dev-filter-off-realistic-scan")
    assert benchmark.row_label(OTD3, "dwa", True, {"sensors": "realistic", "safety_source": ""}) == \
        "otd3 (DWA), sensors=realistic"
    assert benchmark.env_overrides(benchmark.parse([f"run_dir={OTD3}"])) == ()  # The run's options.
    assert benchmark.main([f"run_dir={OTD3}", "sensors=noisy"]) == 2
    assert "sensors='noisy' is invalid: must be '' (the run's) or one of ('ideal', 'realistic')" in capsys.readouterr().err
    assert benchmark.main([f"run_dir={OTD3}", "safety_source=lidar"]) == 2


@pytest.mark.slow
def test_small_dev_benchmark_writes_one_table(tmp_path):
    """One row per dev scenario; the layout list runs one copy per layout; intervals over 3 training seeds."""
    rows = benchmark.run(benchmark.parse([f"run_dir={OTD3}", "split=dev", "targets=2", "copies=2",
                                          "list_targets=1", f"out_dir={tmp_path}"]))
    assert list(rows) == ["eval-1", "eval-2", "eval-3", "procgen-dev"]
    md = (tmp_path / "table.md").read_text()
    assert "| scenario |" in md and "| procgen-dev |" in md and "\\|Δv\\|" in md and "discomfort %" in md
    assert (tmp_path / "distributions.png").stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["seeds"] == [0] and 0.0 <= summary["rows"]["eval-2"]["success_rate"][0] <= 1.0


def test_randomised_sensor_levels_are_evaluated_at_their_nominal_levels():
    from experiments.evaluate import evaluation_overrides
    from otd3_jax.learner.config import merge_overrides, validate
    from otd3_jax.learner.run import policy_config

    field = policy_config(os.path.join(ROOT, "pretrained", "otd3-field"))
    assert field.env.sensor_randomize and field.env.sensors == "realistic"
    over = evaluation_overrides(field, ("env.sensors=ideal",))
    assert over == ("env.sensor_randomize=false", "env.sensors=ideal")
    cfg = validate(merge_overrides(field, list(over), what="env option"))  # Ideal sensors: valid once not randomised.
    assert cfg.env.sensors == "ideal" and not cfg.env.sensor_randomize
    assert evaluation_overrides(policy_config(OTD3), ("env.safety_filter=false",)) == ("env.safety_filter=false",)
    mixed = merge_overrides(field, ["env.filter_off_share=0.25"])  # Trained with the filter off on some copies:
    over = evaluation_overrides(mixed, ("env.safety_filter=false",))  # evaluated on all, or (here) on none.
    assert over == ("env.sensor_randomize=false", "env.filter_off_share=0", "env.safety_filter=false")
    assert validate(merge_overrides(mixed, list(over), what="env option")).env.filter_off_share == 0.0
