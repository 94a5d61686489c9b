"""Regression tests for learner bugs: each test failed before its fix (see the commit that added it)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax.learner import buffer as B
from otd3_jax.learner import train as T
from otd3_jax.learner.config import parse_overrides
from otd3_jax.learner.networks import Actor
from otd3_jax.learner.relabel import GoalFns, her_share, relabel_batch


def test_fresh_actor_is_centred_and_last_layer_is_symmetric():
    """The last layer's init is symmetric around 0, so an untrained actor is unbiased (was U[0, 3e-3):
    every actor started at about +0.15 per axis)."""
    actor = Actor((256, 256), 3)
    obs = jax.random.normal(jax.random.PRNGKey(0), (512, 20))
    params = jax.vmap(lambda k: actor.init(k, obs[:1]))(jax.random.split(jax.random.PRNGKey(1), 16))
    mean = np.asarray(jax.vmap(lambda p: actor.apply(p, obs).mean(0))(params))  # (seeds, 3)
    assert np.all(np.abs(mean.mean(0)) < 0.02), mean.mean(0)
    last = np.asarray(params["params"]["MLP_0"]["Dense_2"]["kernel"])
    assert (last > 0).any() and (last < 0).any()
    assert np.abs(last).max() <= 3e-3 and np.abs(last).max() > 2.5e-3


def test_dqn_epsilon_decays_from_learning_starts():
    """epsilon is 1 during the uniform warm-up, then decays linearly over eps_decay_steps counted from
    learning_starts (it used to count from step 0, so part of the decay was spent in the warm-up)."""
    cfg = parse_overrides(["algo=dqn", "learning_starts=1000", "learner.eps_decay_steps=4000",
                           "learner.eps_start=1.0", "learner.eps_end=0.1"])
    eps = lambda n: float(T.epsilon(jnp.int32(n), cfg))  # noqa: E731
    assert eps(0) == 1.0 and eps(999) == 1.0
    assert eps(1000) == pytest.approx(1.0)
    assert eps(3000) == pytest.approx(0.55)
    assert eps(5000) == pytest.approx(0.1)
    assert eps(50_000) == pytest.approx(0.1)
    cfg = parse_overrides(["algo=dqn", "learning_starts=1000", "learner.eps_decay_steps=4000",
                           "learner.eps_start=0.5", "learner.eps_end=0.1"])
    assert eps(999) == 1.0 and eps(1000) == pytest.approx(0.5) and eps(3000) == pytest.approx(0.3)


# A hand-built buffer for relabelling: obs = [x, y, goal x, goal y]; the achieved position is (x, y).
# Copy 0: episode 0 = steps 0-4, collides at step 4; episode 1 = steps 5-9, times out; episode 2 =
# steps 10-13, reaches its goal; episode 3 = steps 14-19, running. Copy 1: episode 0 = steps 0-9,
# collides at step 9; episode 1 = steps 10-19, running. At step t copy n is at (t + 100 n, 0) and
# moves to (t + 1 + 100 n, 0), except on a collision step, which ends at the collision pose
# (t + 0.5 + 100 n, 7): a position no other step reaches.
COLLIDE = {0: (4,), 1: (9,)}
TIMEOUT = {0: (9,), 1: ()}
SUCCESS = {0: (13,), 1: ()}
STEPS = 20
FNS = GoalFns(achieved_goal=lambda o: o[..., :2], relabel=lambda o, g: o.at[..., 2:4].set(g),
              relabel_transition=lambda no, g, d0: (jnp.zeros(no.shape[:-1]), jnp.zeros(no.shape[:-1], bool)))


def _hand_buffer() -> B.Buffer:
    n = 2
    buf = B.init(n, 32, 4, 1, jnp.array([[0.0, 0.0], [100.0, 0.0]]))
    for t in range(STEPS):
        x = t + 100.0 * np.arange(n)
        hit = np.array([t in COLLIDE[i] for i in range(n)])
        ok = np.array([t in SUCCESS[i] for i in range(n)])
        done = hit | ok | np.array([t in TIMEOUT[i] for i in range(n)])
        obs = np.stack([x, 0 * x, 0 * x, 0 * x], -1)
        nxt = np.where(hit[:, None], np.stack([x + 0.5, 0 * x + 7.0, 0 * x, 0 * x], -1),
                       np.stack([x + 1.0, 0 * x, 0 * x, 0 * x], -1))
        final = np.where(hit[:, None], obs[:, :2], nxt[:, :2])  # Before the collision (train.py's rule).
        buf = B.insert(buf, jnp.asarray(obs), jnp.zeros((n, 1)), jnp.zeros(n), jnp.asarray(nxt), jnp.asarray(hit | ok),
                       jnp.asarray(done), jnp.asarray(ok), jnp.asarray(final), jnp.asarray(nxt[:, :2]),
                       collided=jnp.asarray(hit))
    return buf


def _relabel_all(buf, strategy, key, ratio=None, reps=200):
    """Relabel every stored transition `reps` times: (rows, cols, out) as NumPy."""
    rows, cols = np.meshgrid(np.arange(buf.num_envs), np.arange(STEPS), indexing="ij")
    rows, cols = np.tile(rows.ravel(), reps), np.tile(cols.ravel(), reps)
    r, c = jnp.asarray(rows), jnp.asarray(cols)
    kw = {} if ratio is None else dict(ratio=ratio)
    out = relabel_batch(buf, r, c, B.gather(buf, r, c), key, strategy, 1, FNS, 1.0, **kw)
    return rows, cols, {k: np.asarray(v) for k, v in out.items()}


def _episode(n: int, t: int) -> tuple[int, str]:
    """(last step, how it ended: collided | timeout | success | running) of the episode holding step t
    of copy n (last = STEPS - 1 while running)."""
    ends = sorted(COLLIDE[n] + TIMEOUT[n] + SUCCESS[n])
    last = min([e for e in ends if e >= t], default=None)
    if last is None:
        return STEPS - 1, "running"
    return last, "collided" if last in COLLIDE[n] else "timeout" if last in TIMEOUT[n] else "success"


def test_future_relabelling_never_uses_the_collision_pose():
    """D7: a collided episode is relabelled with positions reached before the collision. `future` drew
    from every later next_obs, the last of which is the collision pose."""
    buf = _hand_buffer()
    rows, cols, out = _relabel_all(buf, "future", jax.random.PRNGKey(0))
    use = out["relabelled"]
    goal = out["obs"][:, 2:4]
    assert use.sum() > 1000
    assert not (goal[use, 1] == 7.0).any(), "a relabelled goal is a collision pose"
    seen_last = False
    for i in np.nonzero(use)[0]:
        n, t = rows[i], cols[i]
        last, how = _episode(n, t)
        assert how != "running", "a running episode was relabelled"
        hit = how == "collided"
        x = goal[i, 0] - 100.0 * n
        np.testing.assert_array_equal(out["next_obs"][i, 2:4], goal[i])  # Both observations get the goal.
        if hit and t == last:  # The collision step itself: the position it started from (its own obs).
            assert x == t
            seen_last = True
        else:  # Positions reached at later steps of the same episode, before any collision.
            assert t + 1 <= x <= (last if hit else last + 1), (n, t, x)
    assert seen_last
    # Every allowed later position is drawn for an early step of the collided episode (not a constant).
    early = use & (rows == 0) & (cols == 0)
    assert set(goal[early, 0]) == {1.0, 2.0, 3.0, 4.0}


def test_her_ratio_is_the_share_of_eligible_transitions_relabelled():
    """her.ratio sets the relabelled share of eligible transitions (relabel_batch used 0.5 for final
    and k / (k + 1) for future whatever the config said)."""
    buf = _hand_buffer()
    rows, cols = np.meshgrid(np.arange(2), np.arange(STEPS), indexing="ij")
    status = {(n, t): _episode(n, t)[1] for n, t in zip(rows.ravel(), cols.ravel())}
    for strategy, ok in (("final", {"collided", "timeout"}), ("future", {"collided", "timeout", "success"})):
        for ratio in (0.2, 0.8):
            rows, cols, out = _relabel_all(buf, strategy, jax.random.PRNGKey(int(ratio * 10)), ratio=ratio, reps=500)
            eligible = np.array([status[n, t] in ok for n, t in zip(rows, cols)])
            use = out["relabelled"]
            assert not use[~eligible].any()
            assert abs(use[eligible].mean() - ratio) < 0.02, (strategy, ratio, use[eligible].mean())
    # Default (ratio None): final 1/2, future k / (k + 1).
    assert her_share("final", 1, None) == 0.5 and her_share("future", 4, None) == 0.8
    assert her_share("future", 4, 0.3) == 0.3


# Curriculum runs: 640 transitions, the first stage 0.375 of them (240), HER on; learning never starts.
CURRICULUM = ["algo=otd3", "scenario=train-dynamic2", "curriculum.enabled=true", "curriculum.first=train-static",
              "total_steps=640", "curriculum.first_fraction=0.375", "chunk_steps=5", "env.num_beams=36", "env.obs_bins=12",
              "learner.hidden=[16]", "learner.batch_size=16", "buffer_size=1024", "learning_starts=100000",
              "learner.updates_per_step=0", "eval_envs=2", "eval_steps=2", "progress=false", "env.safety_filter=false"]


@pytest.fixture(scope="module")
def curriculum_runs():
    """{num_envs: (trainer, final TrainState, second-stage transitions)} for 8 and 16 copies."""
    runs = {}
    for n in (8, 16):
        cfg = parse_overrides([*CURRICULUM, f"num_envs={n}"])
        tr = T.make_trainer(cfg)
        ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
        chunk = jax.jit(tr.chunk)
        late = 0.0
        for _ in range(T.num_chunks(cfg)):
            ts, m = chunk(ts)
            late += float(m["second_stage_transitions"])
        runs[n] = tr, ts, late
    return runs


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_curriculum_length_is_a_share_of_training_not_of_copies(curriculum_runs):
    """The first stage lasts curriculum.first_fraction x total_steps env transitions whatever num_envs
    (it was an episode count over all copies: about one episode per copy at 4096 copies)."""
    assert parse_overrides(CURRICULUM).curriculum.first_episodes is None
    assert T.first_stage_steps(parse_overrides(CURRICULUM)) == 240
    for n, (tr, ts, late) in curriculum_runs.items():
        assert int(ts.stage) == 1 and int(ts.env_steps) == 640
        assert 640 - late == 240, (n, late)


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_curriculum_switch_closes_the_open_episodes(curriculum_runs):
    """The switch resets every copy into the second stage's scene, so the buffer's open episodes end
    there (not reached: relabelled like a time-out with a position of the first scene) and the next
    transition opens a new episode starting at the reset pose. They used to run on across the switch,
    mixing both scenes in one episode (its HER goal and d0 from the other scene)."""
    for n, (tr, ts, _) in curriculum_runs.items():
        switch = 240 // n  # The first column written in the second stage.
        buf = ts.buffer
        assert int(buf.col) <= buf.columns  # Nothing overwritten: columns are steps.
        v, table = B.view(buf), B.episode_table(buf)
        ep = np.asarray(v["episode"])
        before, after = ep[:, switch - 1], ep[:, switch]
        assert (before != after).all(), "an episode spans the curriculum switch"
        rows, C = np.arange(buf.num_envs), buf.columns
        closed = {k: np.asarray(x)[rows, before % C] for k, x in table.items()}
        assert (closed["id"] == before).all() and (closed["status"] != B.RUNNING).all()
        np.testing.assert_array_equal(closed["end"], switch - 1)
        opened = {k: np.asarray(x)[rows, after % C] for k, x in table.items()}
        np.testing.assert_allclose(opened["start"], np.asarray(tr.env.achieved_goal(v["obs"][:, switch])))
        # The first-stage episode's final position is one it reached in the first scene.
        last = np.asarray(tr.env.achieved_goal(v["next_obs"][:, switch - 1]))
        pre = np.asarray(tr.env.achieved_goal(v["obs"][:, switch - 1]))
        np.testing.assert_allclose(closed["final"], np.where(closed["collided"][:, None], pre, last))
        # Most copies were mid-episode at the switch (the check above is not only about ended ones).
        assert (ep[:, switch - 2] == before).mean() > 0.5


def test_training_and_evaluation_keys_are_distinct_named_streams():
    """make_train draws its training and evaluation keys with fold_in under named tags (T.KEY_TAGS),
    far from any index a split reaches: under threefry_partitionable split(k, 1)[0] == split(k, 16)[0]
    and fold_in(k, i) == split(k, n)[i], so keys taken by position from different splits coincide."""
    assert set(T.KEY_TAGS) >= {"train", "eval"} and len(set(T.KEY_TAGS.values())) == len(T.KEY_TAGS)
    for seed in range(3):
        k = jax.random.PRNGKey(seed)
        tk, ek = np.asarray(T.train_key(k)), np.asarray(T.eval_key(k))
        assert not np.array_equal(tk, ek)
        siblings = np.concatenate([np.asarray(jax.random.split(k, n)) for n in (1, 2, 3, 16, 64)])
        for x in (tk, ek):
            assert not (siblings == x).all(-1).any()
        np.testing.assert_array_equal(tk, np.asarray(jax.random.fold_in(k, T.KEY_TAGS["train"])))


def test_total_steps_rounds_up_to_whole_chunks_and_says_so():
    """total_steps is rounded up to whole chunks in one place (T.chunk_plan), and the rounding is
    spelled out for the run log (T.length_note) instead of being silent."""
    cfg = parse_overrides([])  # Defaults: 256 copies x 50 steps = 12,800 transitions per chunk.
    assert T.chunk_plan(cfg) == (47, 601_600) and T.num_chunks(cfg) == 47
    note = T.length_note(cfg)
    assert "600000" in note.replace(",", "") and "601600" in note.replace(",", "") and "588800" in note.replace(",", "")
    exact = parse_overrides(["total_steps=1600000"])
    assert T.chunk_plan(exact) == (125, 1_600_000) and T.length_note(exact) == ""
    assert T.chunk_plan(parse_overrides(["total_steps=300", "num_envs=256"])) == (1, 12_800)


def test_override_reward_turns_filtered_transitions_into_the_collision_they_prevented():
    """learner.override_reward: overridden rows get the (scaled) reward and become terminal; others untouched."""
    from otd3_jax.learner.train import override_transitions

    batch = dict(reward=jnp.array([1.0, -2.0, 3.0]), terminal=jnp.array([False, False, True]),
                 overridden=jnp.array([True, False, False]), obs=jnp.zeros((3, 2)))
    out = override_transitions(batch, -2500.0, 0.01)
    np.testing.assert_allclose(np.asarray(out["reward"]), [-25.0, -2.0, 3.0])
    assert np.asarray(out["terminal"]).tolist() == [True, False, True]
    assert out["obs"] is batch["obs"]
    same = override_transitions(batch, None, 0.01)
    assert same is batch  # None: learned as executed.
