"""The development / test split (docs/method.md D11), in one place that every tool reads.

Choosing anything (a configuration, a coefficient, a checkpoint) uses the dev split: evaluation seed
0 on eval-1/2/3 and the 32 `procgen-dev` layouts. Reported numbers use the test split: the evaluation
seeds below, never used while choosing, on eval-1/2/3 and the 64 `procgen-test` layouts. Every other
path (training and its monitor, `experiments.evaluate`, `experiments.failures`, `experiments.reproduce`,
`evaluate_policy`, `run(cfg, env=..., eval_env=...)`) refuses the test split through `refuse_test`;
only `python -m experiments.benchmark split=test` (`evaluate_split`) runs it.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import NamedTuple


class Split(NamedTuple):
    seeds: tuple[int, ...]  # Evaluation seeds (jax.random.PRNGKey(seed) of the protocol).
    scenarios: tuple[str, ...]  # Fixed presets and layout lists, in table order.


SPLITS = {
    "dev": Split(seeds=(0,), scenarios=("eval-1", "eval-2", "eval-3", "procgen-dev")),
    "test": Split(seeds=(1009, 2027, 3041), scenarios=("eval-1", "eval-2", "eval-3", "procgen-test")),
}
TEST_SCENARIOS = ("procgen-test",)  # Scenarios that exist for the test split only.
TEST_SEEDS = SPLITS["test"].seeds


def check_not_test(scenario: str, what: str) -> None:
    """ValueError if a scenario value (a name, a path, a mixture "a+b", or a layout "procgen-test/3" as
    an env's spec names it) uses a test-only scenario."""
    bad = [s for s in scenario.split("+") if re.sub(r"/\d+$", "", s) in TEST_SCENARIOS]
    if bad:
        raise ValueError(f"{what}={scenario!r} uses {bad}, which is held out for reported numbers (docs/method.md D11): "
                         f"tune on 'procgen-dev', report with `python -m experiments.benchmark split=test`")


def refuse_test(scenarios: Iterable[tuple[str, str]] = (), seeds: Iterable[tuple[str, int]] = ()) -> None:
    """The one check every path outside `experiments.benchmark` calls (D11), before anything compiles.

    Args:
      scenarios: (what, scenario value) pairs, e.g. ("scenario", "procgen-test") or a mixture "a+b".
      seeds: (what, evaluation seed) pairs.
    Raises:
      ValueError: the first value that belongs to the test split, named.
    """
    for what, scenario in scenarios:
        check_not_test(scenario, what)
    for what, seed in seeds:
        check_not_test_seed(int(seed), what)


def check_not_test_seed(seed: int, what: str = "seed") -> None:
    """ValueError if an evaluation seed is one of the test split's."""
    if seed in TEST_SEEDS:
        raise ValueError(f"{what}={seed} is a test-split evaluation seed {TEST_SEEDS}, held out for reported numbers "
                         f"(docs/method.md D11): use another, or `python -m experiments.benchmark split=test`")
