"""Resuming a run (`resume=<run dir>`): exact, in place, from the run's own config and checkpoints,
refusing what would change training before anything compiles, and writing nothing it need not."""

import json
import os
import shutil

import jax
import numpy as np
import pytest

import test_learner_train as learner_train
from conftest import CompileCounter, trees_bitwise_equal
from experiments import train as train_cli
from otd3_jax.learner import run as R
from otd3_jax.learner import train as T
from otd3_jax.learner.config import parse_overrides

# The default suite's shared training program (test_learner_train.SHARED); only run-level keys added.
TINY = [*learner_train.TINY, *learner_train.SHARED, "eval_every=0", "checkpoint_every=2", "checkpoint_buffer=true"]
CHUNK = 16 * 10  # Transitions per chunk (num_envs x chunk_steps).
PRETRAINED = os.path.join(os.path.dirname(__file__), "..", "pretrained", "otd3")


def tiny(*extra: str):
    return parse_overrides([*TINY, *extra])


def quiet(_msg: str) -> None:
    pass


class LoweredChunks:
    """Records the text of every training chunk `run` lowers while active (jax.jit spied in `run`)."""

    def __init__(self):
        self.texts, self._patch = [], pytest.MonkeyPatch()

    def __enter__(self):
        real, texts = jax.jit, self.texts

        def jit(f, *args, **kwargs):
            jitted = real(f, *args, **kwargs)
            if getattr(f, "__name__", "") != "chunk":
                return jitted

            class Spied:
                def lower(self, *a):
                    low = jitted.lower(*a)
                    texts.append(low.as_text(debug_info=False))
                    return low

            return Spied()

        self._patch.setattr(R.jax, "jit", jit)
        return self

    def __exit__(self, *exc):
        self._patch.undo()
        return False


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 4-chunk run (checkpoints after chunks 1 and 3), its final parameters, and the text of
    the training chunk it lowered."""
    d = tmp_path_factory.mktemp("finished") / "run"
    with LoweredChunks() as lowered:
        out = R.run(tiny(f"total_steps={4 * CHUNK}", f"run_dir={d}"), log=quiet)
    return str(d), jax.device_get(out["state"].params), lowered.texts


def killed_copy(src: str, dst, chunk: int = 1) -> str:
    """A copy of finished run `src` as a kill -9 after chunk 3's metrics row would leave it:
    the latest checkpoint is `chunk`, later checkpoints and the policy are gone."""
    dst = str(dst)
    shutil.copytree(src, dst)
    marker = os.path.join(dst, "checkpoints", "latest.json")
    with open(marker) as f:
        mark = json.load(f)
    last = f"{mark['chunk']:06d}"
    shutil.rmtree(os.path.join(dst, "checkpoints", last))
    shutil.rmtree(os.path.join(dst, "policy"))
    mark.update(chunk=chunk, path=mark["path"].replace(last, f"{chunk:06d}"))
    mark.pop("policy", None)
    with open(marker, "w") as f:
        json.dump(mark, f)
    return dst


def snapshot(d: str) -> dict:
    """Every file under `d`: (size, mtime_ns, bytes)."""
    out = {}
    for root, _, files in os.walk(d):
        for name in files:
            p = os.path.join(root, name)
            with open(p, "rb") as f:
                out[os.path.relpath(p, d)] = (os.path.getsize(p), os.stat(p).st_mtime_ns, f.read())
    return out


def rows(d: str, strict: bool = True) -> list[dict]:
    """The rows of metrics.jsonl (with strict=False, those that parse)."""
    out = []
    with open(os.path.join(d, "metrics.jsonl")) as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                if strict:
                    raise
    return out


def read(path: str) -> bytes:
    with open(path, "rb") as f:
        return f.read()


def test_resume_of_a_finished_run_trains_and_writes_nothing(finished, tmp_path, capsys):
    d = shutil.copytree(finished[0], tmp_path / "run")
    before = snapshot(d)
    msgs = []
    with CompileCounter() as compiles:
        out = R.run(tiny(f"total_steps={4 * CHUNK}", f"resume={d}"), log=msgs.append)
    assert any("nothing left to train" in m for m in msgs), msgs
    assert compiles.count == 0
    assert snapshot(d) == before
    assert out["run_dir"] == str(d)
    assert train_cli.main([f"resume={d}"]) == 0
    assert "nothing left to train" in capsys.readouterr().out
    assert snapshot(d) == before


def test_plain_resume_continues_to_the_runs_own_total_steps(finished, tmp_path, monkeypatch):
    d = killed_copy(finished[0], tmp_path / "run")
    seen = []
    with monkeypatch.context() as m:
        m.setattr(R, "run", lambda cfg, log=print: seen.append(cfg))
        assert train_cli.main([f"resume={d}"]) == 0
    assert (seen[0].total_steps, seen[0].num_envs, list(seen[0].learner.hidden)) == (4 * CHUNK, 16, [32, 32])
    config = read(os.path.join(d, "config.yaml"))
    with LoweredChunks() as lowered:
        assert train_cli.main([f"resume={d}"]) == 0  # For real: chunks 2 and 3, and the same policy.
    # The fresh run's program exactly (restored arrays would add sharding annotations): JAX's cache serves it.
    assert len(finished[2]) == len(lowered.texts) == 1 and lowered.texts[0] == finished[2][0]
    params, _, _ = R.load_policy(d)
    assert trees_bitwise_equal(params["actor"], finished[1]["actor"])
    assert [r["chunk"] for r in rows(d)] == [0, 1, 2, 3]
    assert read(os.path.join(d, "config.yaml")) == config  # No override: the config is not rewritten.


@pytest.mark.slow  # Default-suite budget (issue 17): two resumed runs; -m slow runs it.
def test_moved_and_copied_runs_resume_from_their_own_checkpoints(finished, tmp_path):
    half = f"total_steps={2 * CHUNK}"
    R.run(tiny(half, "checkpoint_every=1", f"run_dir={tmp_path / 'orig'}"), log=quiet)
    mark = json.loads(read(str(tmp_path / "orig" / "checkpoints" / "latest.json")))
    assert not os.path.isabs(mark["path"]), mark
    shutil.copytree(tmp_path / "orig", tmp_path / "copy")
    shutil.move(tmp_path / "orig", tmp_path / "moved")
    for name in ("moved", "copy"):
        out = R.run(tiny(f"total_steps={4 * CHUNK}", f"resume={tmp_path / name}"), log=quiet)
        assert trees_bitwise_equal(jax.device_get(out["state"].params), finished[1])
    # Markers written before paths were relative: an absolute path is used only inside the run dir.
    for path, name in [(str(tmp_path / "old" / "checkpoints" / "000001"), "old"),
                       (str(tmp_path / "elsewhere" / "checkpoints" / "000001"), "old-copy")]:
        d = killed_copy(finished[0], tmp_path / name)
        with open(os.path.join(d, "checkpoints", "latest.json"), "w") as f:
            json.dump({"chunk": 1, "path": path, "buffer": True}, f)
        assert R.latest_checkpoint(d)["path"] == os.path.join(os.path.abspath(d), "checkpoints", "000001")


def test_resume_applies_safe_overrides_and_refuses_the_rest_before_compiling(finished, tmp_path, capsys):
    d = killed_copy(finished[0], tmp_path / "run")
    before = snapshot(d)
    with CompileCounter() as compiles:
        with pytest.raises(ValueError, match="num_envs"):
            R.run(tiny(f"total_steps={4 * CHUNK}", "num_envs=8", f"resume={d}"), log=quiet)
        assert train_cli.main([f"resume={d}", "algo=dqn", "learner.actor_lr=0.1", "eval_steps=12"]) == 2
    err = capsys.readouterr().err
    refused = err.split("allowed")[0]  # The message names the refused keys, then the allowed ones.
    assert err.startswith("error:") and "algo" in refused and "learner.actor_lr" in refused, err
    assert "eval_steps" not in refused, err
    assert compiles.count == 0 and snapshot(d) == before
    # Allowed keys that leave the programs as they are: the resumed run is the shared program.
    assert train_cli.main([f"resume={d}", "eval_every=1", f"total_steps={5 * CHUNK}"]) == 0
    cfg = R.policy_config(d)
    assert (cfg.eval_every, cfg.total_steps) == (1, 5 * CHUNK)
    saved = read(os.path.join(d, "config.yaml")).decode()
    assert "eval_every: 1" in saved and f"total_steps: {5 * CHUNK}" in saved
    record = [json.loads(line) for line in open(os.path.join(d, "resumes.jsonl"))][-1]
    assert record["changed"] == {"eval_every": [0, 1], "total_steps": [4 * CHUNK, 5 * CHUNK]}
    assert [r["chunk"] for r in rows(d)] == [0, 1, 2, 3, 4]
    assert all("eval/success_rate" in r for r in rows(d)[2:])  # Evaluated after every resumed chunk.


@pytest.mark.slow  # Default-suite budget (issue 17): a run of its own; -m slow runs it.
def test_resume_without_the_buffer_warns(finished, tmp_path):
    d = killed_copy(finished[0], tmp_path / "run")
    marker = os.path.join(d, "checkpoints", "latest.json")
    mark = json.loads(read(marker))
    mark["buffer"] = False  # As checkpoint_buffer=false saves it.
    with open(marker, "w") as f:
        json.dump(mark, f)
    msgs = []
    R.run(tiny(f"total_steps={4 * CHUNK}", f"resume={d}"), log=msgs.append)
    warnings = [m for m in msgs if m.startswith("warning:")]
    assert warnings and "buffer" in warnings[0] and "not exact" in warnings[0], msgs
    record = [json.loads(line) for line in open(os.path.join(d, "resumes.jsonl"))][-1]
    assert record["buffer_restored"] is False and "buffer" in record["warnings"][0]


@pytest.mark.slow  # Default-suite budget (issue 17): an evaluation program of its own; -m slow runs it.
def test_resume_with_another_evaluation_length_trains_the_same(finished, tmp_path):
    """eval_steps changes only the evaluation program: the resumed run compiles that one and trains as the
    uninterrupted run did."""
    d = killed_copy(finished[0], tmp_path / "run")
    assert train_cli.main([f"resume={d}", "eval_steps=12"]) == 0
    assert R.policy_config(d).eval_steps == 12
    record = [json.loads(line) for line in open(os.path.join(d, "resumes.jsonl"))][-1]
    assert record["changed"] == {"eval_steps": [10, 12]}
    params, _, _ = R.load_policy(d)
    assert trees_bitwise_equal(params["actor"], finished[1]["actor"])
    assert "eval/success_rate" in rows(d)[-1]


def test_resume_of_a_policy_folder_fails_before_writing(tmp_path, monkeypatch, capsys):
    d = shutil.copytree(PRETRAINED, tmp_path / "otd3")
    before = snapshot(d)
    monkeypatch.setattr(T, "make_trainer", lambda *a, **k: pytest.fail("built a trainer"))
    assert train_cli.main([f"resume={d}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and str(d) in err and "checkpoint" in err, err
    with pytest.raises(ValueError, match="checkpoint"):
        R.run(parse_overrides([f"resume={d}"]), log=quiet)
    assert snapshot(d) == before


def test_resume_of_a_missing_folder_is_a_clear_error(tmp_path, monkeypatch, capsys):
    missing = str(tmp_path / "nonexistent")
    monkeypatch.setattr(T, "make_trainer", lambda *a, **k: pytest.fail("built a trainer"))
    assert train_cli.main([f"resume={missing}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and missing in err, err
    with pytest.raises(ValueError, match="nonexistent"):
        R.run(parse_overrides([f"resume={missing}"]), log=quiet)
    assert not os.path.exists(missing)


@pytest.mark.slow  # Default-suite budget (issue 17): a run of its own; -m slow runs it.
def test_resume_drops_metrics_rows_of_chunks_after_the_checkpoint(finished, tmp_path):
    d = killed_copy(finished[0], tmp_path / "run")  # Rows 0-3 logged, checkpoint 1: chunks 2 and 3 rerun.
    with open(os.path.join(d, "metrics.jsonl"), "a") as f:
        f.write('{"chunk": 4, "env_st')  # A row cut short by the kill.
    config = read(os.path.join(d, "config.yaml"))
    out = R.run(tiny(f"total_steps={4 * CHUNK}", f"resume={d}"), log=quiet)
    chunks = [r["chunk"] for r in rows(d, strict=False)]
    assert chunks == [0, 1, 2, 3], chunks
    assert [r["env_steps"] for r in rows(d)] == [CHUNK, 2 * CHUNK, 3 * CHUNK, 4 * CHUNK]
    assert trees_bitwise_equal(jax.device_get(out["state"].params), finished[1])
    assert read(os.path.join(d, "config.yaml")) == config


@pytest.mark.slow  # Default-suite budget (issue 17): a run of its own; -m slow runs it.
def test_eval_keys_differ_from_every_training_key(tmp_path, monkeypatch):
    """Seed s's evaluation must not replay the training of any seed (no key derived by a shared split)."""
    train_keys, eval_keys = [], []
    make = T.make_trainer
    rows_of = lambda x: [tuple(int(v) for v in r) for r in np.asarray(x).reshape(-1, 2)]  # noqa: E731

    def recording(*a, **k):
        tr = make(*a, **k)

        def init(key):
            jax.debug.callback(lambda x: train_keys.extend(rows_of(x)), key)
            return tr.init(key)

        def evaluate(params, key):
            jax.debug.callback(lambda x: eval_keys.extend(rows_of(x)), key)
            return tr.evaluate(params, key)

        return tr._replace(init=init, evaluate=evaluate)

    monkeypatch.setattr(T, "make_trainer", recording)
    for seed, seeds in [(0, 2), (10_000, 1)]:
        R.run(tiny(f"total_steps={CHUNK}", f"seed={seed}", f"num_seeds={seeds}", f"run_dir={tmp_path / str(seed)}"),
              log=quiet)
    assert len(train_keys) == 3 and len(eval_keys) == 3
    assert not set(eval_keys) & set(train_keys), (eval_keys, train_keys)
    assert len(set(eval_keys)) == 3 and len(set(train_keys)) == 3


def test_only_the_newest_checkpoints_are_kept(tmp_path):
    """keep_checkpoints: after saving chunk 4 with keep=2, checkpoints 3 and 4 stay; a later one (left by
    a run stopped after it and resumed from an earlier one) is not touched; keep=0 keeps all."""
    root = tmp_path / "checkpoints"
    for i in range(6):
        os.makedirs(root / f"{i:06d}")
    R._prune_checkpoints(str(tmp_path), 4, 2)
    assert sorted(os.listdir(root)) == ["000003", "000004", "000005"]
    assert R.config.parse_overrides(["keep_checkpoints=0"]).keep_checkpoints == 0
    with pytest.raises(ValueError, match="keep_checkpoints=-1"):
        R.config.parse_overrides(["keep_checkpoints=-1"])


def test_a_mistyped_key_names_the_nearest_one():
    with pytest.raises(ValueError, match="did you mean 'learner.batch_size'"):
        R.config.parse_overrides(["learner.batchsize=64"])
    with pytest.raises(ValueError, match="did you mean 'total_steps'"):
        R.config.parse_overrides(["totl_steps=64"])


def test_configs_are_frozen():
    import dataclasses

    cfg = R.config.parse_overrides(["preset=otd3-plus"])
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.learner.batch_size = 1  # type: ignore[misc]
