"""experiments.filter_agreement: arguments, the test split's door, and (slow) a tiny run's counts."""

from __future__ import annotations

import os

import numpy as np
import pytest

from experiments import filter_agreement

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIELD = os.path.join(ROOT, "pretrained", "otd3-field")


def test_bad_arguments_and_test_seeds_are_refused(capsys):
    assert filter_agreement.main([f"run_dir={FIELD}", "scenario=procgen-test"]) == 2
    assert "scenario='procgen-test' is invalid" in capsys.readouterr().err
    assert filter_agreement.main([f"run_dir={FIELD}", "sensors=noisy"]) == 2
    assert filter_agreement.main([f"run_dir={FIELD}", "copies=0"]) == 2
    assert filter_agreement.main([f"run_dir={FIELD}", "seed=1009"]) == 2  # A test-split evaluation seed.
    assert "1009" in capsys.readouterr().err
    assert filter_agreement.main([f"run_dir={FIELD}", "env.safety_margin=-1"]) == 2  # An env option, checked.
    assert "safety_margin" in capsys.readouterr().err
    cfg = filter_agreement.parse([f"run_dir={FIELD}", "env.scan_centroid_deadband=true", "copies=2"])
    assert cfg.env_overrides == ("env.scan_centroid_deadband=true",) and cfg.copies == 2


def test_collision_causes_reads_the_first_unsafe_step_of_each_window():
    """Five collisions in five copies, one per cause, each decided by the first oracle-unsafe executed
    twist within WINDOW steps up to it; an unsafe step before the window does not count."""
    t, c = 8, 5
    ped, exec_safe = np.zeros((t, c), bool), np.ones((t, c), bool)
    over, judged, any_safe = np.ones((t, c), bool), np.zeros((t, c), bool), np.ones((t, c), bool)
    ped[7] = True
    exec_safe[5, :4] = False
    over[5, 0] = False  # missed
    judged[5, 1] = True  # wrong_pick
    any_safe[5, 3] = False  # trapped; copy 2: false_trap
    exec_safe[6, 0] = False  # Later than the first unsafe step: not read.
    exec_safe[2, 4] = False  # Before the window: copy 4 is oracle_safe.
    got = filter_agreement.collision_causes(ped, exec_safe, over, judged, any_safe)
    assert got == dict(missed=1, wrong_pick=1, false_trap=1, trapped=1, oracle_safe=1)


def test_false_trap_counterfactuals_count_only_false_traps():
    """Counterfactual re-decisions and the pick's safety count only where the set was empty and the
    oracle had a safe candidate."""
    empty = np.array([[True, True, True, False]])
    any_safe = np.array([[True, True, False, True]])
    ideal = np.array([[True, False, True, True]])  # Step 2 is a true trap, step 3 not empty: neither counts.
    segments = np.array([[False, True, True, True]])
    pick = np.array([[False, True, True, True]])
    got = filter_agreement.false_trap_counterfactuals(empty, any_safe, pick, ideal, segments)
    assert got == dict(empty_sets=3, false_traps=2, false_traps_ideal_scans=1, false_traps_segments_only=1,
                       false_traps_pick_safe=1)


@pytest.mark.slow
def test_tiny_run_counts_are_consistent():
    c = filter_agreement.agreement(filter_agreement.parse([f"run_dir={FIELD}", "copies=4", "steps=30"]))
    assert c["steps"] == 3 * 4 * 30
    assert 0 <= c["false_alarms"] <= c["overrides"] <= c["steps"]
    assert 0 <= c["misses"] <= c["oracle_unsafe"] <= c["steps"]
    # Every override is either a false alarm or caught an oracle-unsafe twist.
    assert c["overrides"] - c["false_alarms"] == c["oracle_unsafe"] - c["misses"]
    assert 0 <= sum(c[f"collision_{k}"] for k in filter_agreement.CAUSES) <= c["steps"]
    assert 0 <= c["goals"] <= c["steps"]
    assert 0 <= c["false_traps"] <= c["empty_sets"] <= c["steps"]
    for k in ("false_traps_ideal_scans", "false_traps_segments_only", "false_traps_pick_safe"):
        assert 0 <= c[k] <= c["false_traps"]
