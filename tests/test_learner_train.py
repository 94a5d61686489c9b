"""The training loop end to end on tiny settings: cadence, relabelling, resume, NaN, devices, smoke."""

import json
import os
import subprocess
import sys
import tempfile
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax.learner import buffer as B
from otd3_jax.learner import run as R
from otd3_jax.learner import train as T
from otd3_jax.learner.config import parse_overrides
from otd3_jax.learner.run import NonFiniteError, latest_checkpoint, run

# An open 5 m arena (walls only, no pedestrians): a small program that compiles fast and learns fast.
OPEN = os.path.join(tempfile.mkdtemp(prefix="otd3_open_"), "open.yaml")
with open(OPEN, "w") as _f:
    _f.write("arena: [5.0, 5.0]\n")

TINY = [f"scenario={OPEN}", "num_envs=16", "chunk_steps=10", "env.num_beams=36", "env.obs_bins=12", "learner.hidden=[32,32]",
        "learner.batch_size=32", "buffer_size=2048", "learning_starts=160", "eval_envs=4", "eval_steps=10",
        "progress=false", "curriculum.enabled=false"]


def tiny(*extra: str):
    return parse_overrides([*TINY, *extra])


# The one training program (init, chunk, evaluation) of the default suite's runs here, in test_resume and
# in test_python_api: conftest puts those files on one worker and JAX's cache compiles it once. 8-action
# episodes time out within a chunk; learning starts at the end of chunk 1. Its users add only keys that
# leave the programs as they are (those a resume may change, and where a run lives).
SHARED = ("algo=td3", "env.episode_time=2.0", "learning_starts=320")


def shared(*run_keys: str):
    for kv in run_keys:
        assert kv.split("=")[0] in (*R.RESUME_OVERRIDES, *R._PLACE_KEYS), f"{kv} would compile its own program"
    return tiny(*SHARED, *run_keys)


def _filled(tr, steps: int = 2):
    """A TrainState after `steps` chunks (the buffer holds real transitions)."""
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    chunk = jax.jit(tr.chunk, donate_argnums=0)  # As `run` jits it: the same program, served by JAX's cache.
    for _ in range(steps):
        ts, _ = chunk(ts)
    return ts


@pytest.fixture(scope="module")
def td3_trainer():
    return T.make_trainer(tiny("algo=td3", "learning_starts=100000"))  # Only collect; update by hand.


@pytest.mark.slow  # Default-suite budget (issue 17): a training program of its own; -m slow runs it.
def test_delayed_actor_and_target_updates(td3_trainer):
    tr = td3_trainer
    ts = _filled(tr)
    upd = jax.jit(tr.update)
    leaf = lambda t: np.asarray(jax.tree.leaves(t)[0])  # noqa: E731
    seen = []
    for i in range(4):
        new, m = upd(ts, jax.random.PRNGKey(i))
        critic_moved = not np.array_equal(leaf(new.params["critic"]), leaf(ts.params["critic"]))
        actor_moved = not np.array_equal(leaf(new.params["actor"]), leaf(ts.params["actor"]))
        target_moved = not np.array_equal(leaf(new.target["critic"]), leaf(ts.target["critic"]))
        seen.append((critic_moved, actor_moved, target_moved, float(m["actor_count"])))
        ts = new
    # Critic every update; actor and targets together on every 2nd (policy_delay = 2).
    assert seen == [(True, False, False, 0.0), (True, True, True, 1.0)] * 2
    assert int(ts.updates) == 4


def test_time_outs_are_stored_as_non_terminal():
    tr = T.make_trainer(shared())  # 8-action episodes.
    ts = _filled(tr, steps=2)
    buf = ts.buffer
    written = int(buf.col)
    # With 8-action episodes, every copy timed out at columns 7 and 15 unless it collided or arrived.
    trunc_cols = [7, 15]
    v = B.view(buf)
    term = np.asarray(v["terminal"][:, :written])
    rew = np.asarray(v["reward"][:, :written])
    for c in trunc_cols:
        timed_out = (rew[:, c] > -2000) & (rew[:, c] < 2000)
        assert timed_out.any()
        assert not term[timed_out, c].any()
    assert np.array_equal(term, np.abs(rew) > 2000)  # Terminal exactly on arrivals and collisions.


@pytest.mark.slow  # Default-suite budget (issue 17): a training program of its own; -m slow runs it.
def test_hindsight_final_relabels_goal_reward_and_arrival():
    tr = T.make_trainer(tiny("algo=otd3", "scenario=train-dynamic2", "env.safety_filter=false",
                             "learning_starts=100000", "her.strategy=final", "env.episode_time=5.0"))
    ts = _filled(tr, steps=4)
    buf, env = ts.buffer, tr.env
    rows, cols = B.sample_indices(buf, jax.random.PRNGKey(3), 512)
    batch = B.gather(buf, rows, cols)
    from otd3_jax.learner.relabel import GoalFns, relabel_batch

    fns = GoalFns(env.achieved_goal, env.relabel, env.relabel_transition)
    out = relabel_batch(buf, rows, cols, batch, jax.random.PRNGKey(4), "final", 1, fns, 1.0)
    use = np.asarray(out["relabelled"])
    assert use.any() and not use.all()
    rows, cols = np.asarray(rows), np.asarray(cols)
    table = {k: np.asarray(x) for k, x in B.episode_table(buf).items()}
    slot = np.asarray(B.view(buf)["episode"])[rows, cols] % buf.columns
    goal = table["final"][rows, slot]
    lay = env.layout
    # The goal block of both observations encodes the episode's final achieved position.
    g_obs = np.asarray(env.relabel(batch["obs"], goal))
    np.testing.assert_allclose(np.asarray(out["obs"])[use], g_obs[use], atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["obs"])[use][:, lay.goal_block][:, :2] * 10.0, goal[use], atol=1e-4)
    # Only failed episodes are relabelled.
    status = table["status"][rows, slot]
    assert (status[use] == B.FAILED).all()
    # Reward and terminal recomputed by the env for the new goal (d0 from the episode start).
    d0 = np.linalg.norm(goal - table["start"][rows, slot], axis=-1)
    r, term = env.relabel_transition(batch["next_obs"], jnp.asarray(goal), jnp.asarray(d0))
    np.testing.assert_allclose(np.asarray(out["reward"])[use], np.asarray(r)[use], rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out["terminal"])[use], np.asarray(term)[use])
    # The last step of a relabelled time-out episode reaches its new goal: +2500 and terminal.
    last = use & (cols == table["end"][rows, slot] % buf.columns) & (np.asarray(batch["reward"]) > -2000)
    if last.any():
        assert (np.asarray(out["reward"])[last] == 2500.0).all() and np.asarray(out["terminal"])[last].all()
    # Non-relabelled rows are the originals.
    np.testing.assert_array_equal(np.asarray(out["obs"])[~use], np.asarray(batch["obs"])[~use])


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_resume_continues_exactly(tmp_path):
    args = ["algo=td3", "learning_starts=160", "checkpoint_every=1", "eval_every=0", "checkpoint_buffer=true"]
    full = run(tiny(*args, "total_steps=640", f"run_dir={tmp_path / 'full'}"), log=lambda s: None)
    run(tiny(*args, "total_steps=320", f"run_dir={tmp_path / 'part'}"), log=lambda s: None)
    resumed = run(tiny(*args, "total_steps=640", f"resume={tmp_path / 'part'}"), log=lambda s: None)
    a, b = full["state"], resumed["state"]
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(np.asarray(a.env_state.obs), np.asarray(b.env_state.obs))
    rows = [json.loads(line) for line in open(tmp_path / "part" / "metrics.jsonl")]
    assert [r["chunk"] for r in rows] == [0, 1, 2, 3]


def test_nan_stops_training_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    # A NaN in the target critic, as an overflowing loss leaves one, reaches the critic loss at the first
    # update, at the end of chunk 1; chunk 0 is checkpointed before. Put there after `init`, outside the
    # compiled programs, so that the run is the shared one.
    jitted = R._jitted

    def poisoned(*args, **kwargs):
        init, chunk, evaluate = jitted(*args, **kwargs)

        def init_nan(keys):
            ts = init(keys)
            nan = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), ts.target["critic"])
            return ts.replace(target={**ts.target, "critic": nan})

        return init_nan, chunk, evaluate

    monkeypatch.setattr(R, "_jitted", poisoned)
    cfg = shared("checkpoint_every=1", "eval_every=0", "total_steps=640", f"run_dir={tmp_path}")
    msgs = []
    with pytest.raises(NonFiniteError, match="chunk 1"):
        run(cfg, log=msgs.append)
    mark = latest_checkpoint(str(tmp_path))
    assert mark is not None and mark["chunk"] == 0
    assert os.path.isdir(os.path.join(mark["path"], "state"))
    assert any("non-finite" in m and "Last good checkpoint" in m for m in msgs)


def test_bad_overrides_fail_before_compiling():
    for bad, word in [("nope=1", "nope"), ("learner.batch_size=-4", "batch_size"), ("algo=ppo", "ppo"),
                      ("learner.discount=1.5", "discount"), ("num_envs=abc", "num_envs"), ("scenario", "key=value"),
                      ("her.strategy=all", "strategy"),
                      ("env.filter_off_share=1.5", r"env.filter_off_share=1.5 is invalid: must be in \[0, 1\)"),
                      # EnvParams' own checks, run by the config's validation before any env is built.
                      ("env.safety_margin=-1", r"EnvParams.safety_margin=-1.0 is invalid: must be >= 0"),
                      ("env.lidar_history=9", r"EnvParams.lidar_history=9 is invalid: must be in \[0, 8\]")]:
        with pytest.raises(ValueError, match=word):
            parse_overrides([bad])
    with pytest.raises(ValueError, match=r"0 unless env.safety_filter=true"):  # td3 trains without the filter.
        parse_overrides(["algo=td3", "env.filter_off_share=0.2"])
    with pytest.raises(ValueError, match="nowhere"):
        T.make_trainer(tiny("scenario=nowhere"))


@pytest.mark.parametrize("algo", [pytest.param("otd3", marks=pytest.mark.slow), "td3",
                                  pytest.param("dqn", marks=pytest.mark.slow)])
def test_smoke_train_improves_over_untrained_policy(algo, tmp_path):
    """Each preset, a few thousand transitions in an open arena: eval return beats the untrained one."""
    big = os.path.join(os.path.dirname(OPEN), "open10.yaml")  # Room to learn goal-seeking before walls.
    with open(big, "w") as f:
        f.write("arena: [10.0, 10.0]\n")
    cfg = tiny(f"algo={algo}", f"scenario={big}", "num_envs=32", "total_steps=19200", "learning_starts=960",
               "learner.batch_size=128", "eval_envs=32", "eval_steps=60", "env.episode_time=10.0",
               "learner.updates_per_step=8", "learner.eps_decay_steps=8000", "chunk_steps=50")
    tr = T.make_trainer(cfg)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    ev = jax.jit(tr.evaluate)
    before = float(ev(ts.params, jax.random.PRNGKey(1))["avg_reward"])
    chunk = jax.jit(tr.chunk, donate_argnums=0)
    for _ in range(T.num_chunks(cfg)):
        ts, _ = chunk(ts)
    out = jax.device_get(ev(ts.params, jax.random.PRNGKey(1)))
    after = float(out["avg_reward"])
    assert after > before + 1.0, (before, after)
    # The protocol's count: every copy's eval_targets attempts, each ending one way (a cut one a time-out).
    assert out["episodes"] == cfg.eval_envs * cfg.eval_targets, out
    assert abs(out["success_rate"] + out["collision_rate"] + out["timeout_rate"] - 1.0) < 1e-6, out


class PointEnv:
    """A brax Env that is not ours: a 2-D point pushed towards the origin, 10-step time limit."""

    def __init__(self):
        from otd3_jax._quiet import State

        self._State = State

    observation_size = 2
    action_size = 2
    backend = "test"

    def reset(self, rng):
        pos = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        z = jnp.zeros(())
        return self._State(pipeline_state={"pos": pos, "t": jnp.zeros((), jnp.int32), "key": rng}, obs=pos,
                           reward=z, done=z, metrics={}, info={"truncation": z, "last_obs": pos})

    def step(self, state, action):
        ps = state.pipeline_state
        pos = jnp.clip(ps["pos"] + 0.2 * action, -2.0, 2.0)
        t = ps["t"] + 1
        trunc = t >= 10
        key, sub = jax.random.split(ps["key"])
        fresh = jax.random.uniform(sub, (2,), minval=-1.0, maxval=1.0)
        nxt = jnp.where(trunc, fresh, pos)
        f = trunc.astype(jnp.float32)
        return state.replace(pipeline_state={"pos": nxt, "t": jnp.where(trunc, 0, t), "key": key}, obs=nxt,
                             reward=-jnp.linalg.norm(pos), done=f, info={"truncation": f, "last_obs": pos})


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_trains_any_brax_env():
    env = PointEnv()
    cfg = tiny("algo=td3", "num_envs=16", "total_steps=4800", "learning_starts=320", "learner.batch_size=64",
               "eval_envs=16", "eval_steps=10")
    tr = T.make_trainer(cfg, env=env, eval_env=env)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    ev = jax.jit(tr.evaluate)
    before = float(ev(ts.params, jax.random.PRNGKey(1))["avg_reward"])
    chunk = jax.jit(tr.chunk)
    for _ in range(T.num_chunks(cfg)):
        ts, _ = chunk(ts)
    assert not np.asarray(B.view(ts.buffer)["terminal"]).any()  # Only time-outs: never terminal.
    after = float(ev(ts.params, jax.random.PRNGKey(1))["avg_reward"])
    assert after > before + 0.1, (before, after)


@pytest.mark.slow  # Default-suite budget (issue 17): a training program of its own; -m slow runs it.
def test_egocentric_networks_see_the_robot_frame_view():
    tr, plain = T.make_trainer(tiny("learner.egocentric=true")), T.make_trainer(tiny())
    ts = _filled(tr, 1)
    lay = tr.env.layout
    assert ts.params["actor"]["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == lay.egocentric_size
    assert ts.params["critic"]["params"]["q1"]["Dense_0"]["kernel"].shape[0] == lay.egocentric_size + 3
    # Moving only the world-frame entries (position, goal x, y) leaves the action as it is; the
    # plain networks see them.
    obs = ts.env_state.obs
    g = lay.goal_block.start
    moved = obs.at[:, lay.position].add(0.1).at[:, g:g + 2].add(0.1)
    np.testing.assert_allclose(tr.policy(ts.params, moved), tr.policy(ts.params, obs), atol=1e-6)
    pp = jax.jit(plain.init)(jax.random.PRNGKey(0)).params
    assert np.abs(np.asarray(plain.policy(pp, moved) - plain.policy(pp, obs))).max() > 0
    with pytest.raises(ValueError, match="egocentric"):
        T.make_trainer(tiny("algo=td3", "learner.egocentric=true"), env=PointEnv(), eval_env=PointEnv())


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_action_prior_starts_as_the_hint_follower_and_learns_a_correction():
    """learner.action_prior=hint: mu = tanh(MLP + 2 * hint follower); with the MLP's last layer at zero
    the actor is exactly tanh(2 * follower), and the follower's action turns with the hint's bearing.
    hint-mix: mu = (1 - m) * follower + m * tanh(MLP), within m of the scaled follower on every axis."""
    from otd3_jax.env import observation
    from otd3_jax.learner.networks import PRIOR_GAIN
    tr = T.make_trainer(tiny("env.path_hint=true", "her.strategy=none", "learner.action_prior=hint"))
    ts = _filled(tr, 2)  # 320 transitions: past learning_starts, so the actor has been updated.
    lay, obs = tr.env.layout, ts.env_state.obs
    follower = observation.hint_action(obs, lay)
    np.testing.assert_allclose(np.linalg.norm(follower[:, :2], axis=-1), 1.0, atol=1e-5)
    assert np.all(np.asarray(follower[:, 2]) == 0)
    last = jax.tree.map(jnp.zeros_like, ts.params["actor"]["params"]["MLP_0"]["Dense_2"])
    zeroed = {**ts.params, "actor": {"params": {"MLP_0": {**ts.params["actor"]["params"]["MLP_0"], "Dense_2": last}}}}
    np.testing.assert_allclose(tr.policy(zeroed, obs), jnp.tanh(PRIOR_GAIN * follower), atol=1e-6)
    g = lay.guide.start  # A hint pointing the other way flips the translation.
    flipped = obs.at[:, g:g + 2].multiply(-1.0)
    np.testing.assert_allclose(tr.policy(zeroed, flipped)[:, :2], -jnp.tanh(PRIOR_GAIN * follower[:, :2]), atol=1e-6)
    # Trained params stay finite and differ from the prior (the MLP's correction).
    a = np.asarray(tr.policy(ts.params, obs))
    assert np.all(np.isfinite(a)) and np.abs(a - np.asarray(jnp.tanh(PRIOR_GAIN * follower))).max() > 1e-4
    mixed = T.make_trainer(tiny("env.path_hint=true", "her.strategy=none", "learner.action_prior=hint-mix",
                                "learner.prior_mix=0.3"))
    am = np.asarray(mixed.policy(ts.params, obs))  # Same parameter shapes: the MLP is the same network.
    np.testing.assert_allclose(mixed.policy(zeroed, obs), 0.7 * follower, atol=1e-6)
    # The learned part moves the action by at most 0.3 per axis, so the step along the route stays >= 0.4.
    assert np.abs(am - 0.7 * np.asarray(follower)).max() <= 0.3 + 1e-6
    assert np.all(np.sum(am[:, :2] * np.asarray(follower[:, :2]), -1) >= 0.7 - 0.3 * np.sqrt(2) - 1e-6)
    for bad, word in [(("algo=dqn", "env.path_hint=true", "her.strategy=none", "learner.action_prior=hint"), "algo='dqn'"),
                      (("env.path_hint=true", "her.strategy=none", "learner.action_prior=hint-mix", "learner.prior_mix=1.0"),
                       "prior_mix"),
                      (("learner.action_prior=hint",), "path_hint=False"), (("learner.action_prior=plan",), "one of")]:
        with pytest.raises(ValueError, match=word):
            parse_overrides(list(bad))
    with pytest.raises(ValueError, match="action_prior"):
        T.make_trainer(tiny("algo=td3", "env.path_hint=true", "learner.action_prior=hint"), env=PointEnv(),
                       eval_env=PointEnv())


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_four_simulated_devices_train(tmp_path):
    code = textwrap.dedent(f"""
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
        import jax
        assert len(jax.devices()) == 4
        from otd3_jax.learner.config import parse_overrides
        from otd3_jax.learner.run import run
        cfg = parse_overrides({TINY!r} + ["algo=td3", "total_steps=480", "learning_starts=160",
                                            "run_dir={tmp_path}", "eval_every=0"])
        out = run(cfg, log=lambda s: None)
        ts = out["state"]
        buf = ts.buffer  # Sharded on the copy axis: axis 1 of the packed fields.
        for x in (buf.data, buf.episode, buf.table):
            assert x.sharding.spec[1] == "data" and x.addressable_shards[0].data.shape[1] == buf.num_envs // 4, x.sharding
        assert buf.cur_ep.sharding.spec[0] == "data", buf.cur_ep.sharding
        assert int(ts.updates) > 0
        print("OK", int(ts.updates))
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "OK" in res.stdout


@pytest.mark.slow  # Default-suite budget (issue 17): a training program of its own; -m slow runs it.
def test_scenario_mixture_splits_copies():
    """scenario=a+b: copy i trains in scenario i mod 2, from the first reset and after respawns."""
    cfg = tiny("algo=td3", "scenario=train-dynamic2+eval-2", "learning_starts=100000", "env.num_beams=36")
    tr = T.make_trainer(cfg)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    peds = np.asarray(ts.env_state.pipeline_state.scenario.num_peds)
    np.testing.assert_array_equal(peds, np.tile([2, 4], cfg.num_envs // 2))
    ts, _ = jax.jit(tr.chunk)(ts)
    np.testing.assert_array_equal(np.asarray(ts.env_state.pipeline_state.scenario.num_peds), peds)
    with pytest.raises(ValueError, match="nowhere"):
        T.make_trainer(tiny("scenario=train-dynamic2+nowhere"))


def test_compile_side_by_side_gives_the_programs_compiled_one_after_the_other():
    from otd3_jax.learner.run import compile_side_by_side

    x = jnp.arange(6.0)
    lowered = [jax.jit(lambda v: jnp.cumsum(v) * 2.0).lower(x), jax.jit(lambda v: jnp.sin(v) + v).lower(x)]
    both = compile_side_by_side(lowered)
    assert len(both) == 2
    for compiled, lo in zip(both, lowered):
        assert jnp.array_equal(compiled(x), lo.compile()(x))
    assert jnp.array_equal(compile_side_by_side(lowered[:1])[0](x), jnp.cumsum(x) * 2.0)
