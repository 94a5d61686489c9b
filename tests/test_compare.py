"""experiments.compare: the paired comparison of two benchmarks, on records whose difference is known."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from experiments import compare
from otd3_jax.evaluate import Attempts, save_attempts

SCENARIOS = ("eval-3", "procgen-test")


def _records(rng, seeds: int, p) -> dict[str, Attempts]:
    """(seeds, copies, targets) records: 48 copies x 50 targets on eval-3, 2 x 8 layouts x 10 on the list;
    p: the success probability, or one per seed."""
    out = {}
    p = np.broadcast_to(np.asarray(p, np.float64), (seeds,))[:, None, None]
    for name, (copies, targets) in zip(SCENARIOS, ((48, 50), (16, 10))):
        o = (rng.random((seeds, copies, targets)) >= p).astype(np.int32)
        one = np.ones(o.shape, np.float32)
        out[name] = Attempts(o, one.astype(np.int32) * 40, one, one, one, one, one,
                             overrides=np.full(o.shape, 4, np.int32), unsafe_kept=np.zeros(o.shape, np.int32))
    return out


def _benchmark(path, records, run_dir="pretrained/otd3-plus", policy="trained", **summary) -> str:
    os.makedirs(path, exist_ok=True)
    save_attempts(os.path.join(path, "attempts.npz"), records,
                  {"eval-3": None, "procgen-test": np.arange(16) % 8})  # 8 layouts x 2 evaluation seeds.
    meta = dict(run_dir=run_dir, split="test", policy=policy, filter="on", seeds=[1009, 2027, 3041],
                training_seeds=3, targets=100, copies=16, list_targets=25, env={"dt": 0.25, "path_hint": True})
    with open(os.path.join(path, "summary.json"), "w") as f:
        json.dump(meta | summary, f)
    return str(path)


def _rows(out_dir) -> list[dict]:
    with open(os.path.join(out_dir, "compare.csv")) as f:
        return list(csv.DictReader(f))


def test_identical_benchmarks_differ_by_zero(tmp_path):
    recs = _records(np.random.default_rng(0), 3, 0.9)
    a = _benchmark(tmp_path / "a", recs)
    b = _benchmark(tmp_path / "b", recs, run_dir="pretrained/other")
    out = tmp_path / "out"
    assert compare.main([f"a={a}", f"b={b}", f"out_dir={out}"]) == 0
    rows = _rows(out)
    assert [r["scenario"] for r in rows] == list(SCENARIOS)
    for r in rows:
        assert float(r["diff"]) == 0.0 and float(r["ci95_lo"]) <= 0.0 <= float(r["ci95_hi"]) and float(r["p"]) == 1.0
    assert "not told apart" in (out / "compare.md").read_text()


def test_a_deliberately_worse_policy_is_told_apart(tmp_path):
    rng = np.random.default_rng(1)
    recs = _records(rng, 3, 0.95)
    # b: the same episodes, a tenth of a's successes turned into pedestrian collisions.
    worse = {n: r._replace(outcome=np.where((r.outcome == 0) & (rng.random(r.outcome.shape) < 0.1), 2,
                                            r.outcome).astype(np.int32)) for n, r in recs.items()}
    a, b = _benchmark(tmp_path / "a", recs), _benchmark(tmp_path / "b", worse, run_dir="pretrained/worse")
    rows = compare.compare(compare.parse([f"a={a}", f"b={b}", f"out_dir={tmp_path / 'out'}",
                                          "metrics=[success_rate,ped_collision_rate]"]), log=lambda *_: None)
    succ = {r["scenario"]: r for r in rows if r["metric"] == "success_rate"}
    for name in SCENARIOS:
        assert 0.06 < succ[name]["diff"] < 0.13 and succ[name]["lo"] > 0.0 and succ[name]["p"] < 0.05
    ped = [r for r in rows if r["metric"] == "ped_collision_rate"]
    assert all(r["hi"] < 0.0 for r in ped)
    md = (tmp_path / "out" / "compare.md").read_text()
    assert "a ahead" in md and "b higher" in md


def test_the_same_networks_are_paired_seed_by_seed(tmp_path):
    """filter on vs off of one run: its training seeds are shared, so they pair too and their spread
    (here 80 / 88 / 96 % success) cancels: a narrower interval."""
    rng = np.random.default_rng(2)
    recs = _records(rng, 3, [0.8, 0.88, 0.96])
    worse = {n: r._replace(outcome=np.where((r.outcome == 0) & (rng.random(r.outcome.shape) < 0.05), 2,
                                            r.outcome).astype(np.int32)) for n, r in recs.items()}
    a = _benchmark(tmp_path / "a", recs)
    same = compare.compare(compare.parse([f"a={a}", f"b={_benchmark(tmp_path / 'b', worse, filter='off')}",
                                          f"out_dir={tmp_path / 'o1'}"]), log=lambda *_: None)
    other = compare.compare(compare.parse([f"a={a}", f"b={_benchmark(tmp_path / 'c', worse, run_dir='x')}",
                                           f"out_dir={tmp_path / 'o2'}"]), log=lambda *_: None)
    assert all(s["hi"] - s["lo"] < o["hi"] - o["lo"] for s, o in zip(same, other))
    assert "paired seed by seed" in (tmp_path / "o1" / "compare.md").read_text()


def test_benchmarks_of_other_episodes_are_refused(tmp_path, capsys):
    recs = _records(np.random.default_rng(3), 3, 0.9)
    a = _benchmark(tmp_path / "a", recs)
    b = _benchmark(tmp_path / "b", recs, split="dev", seeds=[0])
    assert compare.main([f"a={a}", f"b={b}"]) == 2
    assert "not of the same episodes" in capsys.readouterr().err
    assert compare.main([f"a={a}", f"b={tmp_path}"]) == 2
    assert "summary.json" in capsys.readouterr().err
    assert compare.main([f"a={a}", f"b={a}", "metrics=[success]"]) == 2
    assert "metrics=['success'] is invalid" in capsys.readouterr().err
    assert compare.main([f"a={a}"]) == 2


@pytest.mark.slow
def test_compare_of_two_small_benchmarks(tmp_path):
    """End to end: two dev benchmarks of pretrained/otd3 (filter on, off), then compare."""
    from experiments import benchmark

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    small = [f"run_dir={os.path.join(root, 'pretrained', 'otd3')}", "split=dev", "targets=2", "copies=2",
             "list_targets=1"]
    benchmark.run(benchmark.parse(small + [f"out_dir={tmp_path / 'on'}"]), log=lambda *_: None)
    benchmark.run(benchmark.parse(small + [f"out_dir={tmp_path / 'off'}", "filter=off"]), log=lambda *_: None)
    on = json.loads((tmp_path / "on" / "summary.json").read_text())
    assert "oracle filter" in on["uses_at_run_time"] and on["rows"]["eval-3"]["override_rate"][0] >= 0.0
    off = json.loads((tmp_path / "off" / "summary.json").read_text())
    assert off["rows"]["eval-3"]["override_rate"][0] == 0.0 and "filter" not in off["uses_at_run_time"]
    assert compare.main([f"a={tmp_path / 'on'}", f"b={tmp_path / 'on'}", f"out_dir={tmp_path / 'same'}"]) == 0
    assert all(float(r["diff"]) == 0.0 for r in _rows(tmp_path / "same"))
    assert compare.main([f"a={tmp_path / 'on'}", f"b={tmp_path / 'off'}", f"out_dir={tmp_path / 'cmp'}"]) == 0
    assert len(_rows(tmp_path / "cmp")) == 4
