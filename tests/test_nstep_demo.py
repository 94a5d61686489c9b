"""n-step targets and the demonstrator-regularised actor loss (issue 15), against hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax.learner import buffer as B
from otd3_jax.learner import losses as L
from otd3_jax.learner.config import parse_overrides
from otd3_jax.learner.train import override_transitions


def _buffer(columns: int, steps: list[tuple[float, bool, bool]]) -> B.Buffer:
    """One copy; step t stores obs = next_obs - 1 = t, action t, reward r, terminal, done."""
    buf = B.init(1, columns, 1, 1, jnp.zeros((1, 2)))
    z1, z2 = jnp.zeros((1,)), jnp.zeros((1, 2))
    for t, (r, terminal, done) in enumerate(steps):
        buf = B.insert(buf, jnp.full((1, 1), t), jnp.full((1, 1), t), jnp.array([r]), jnp.full((1, 1), t + 1.0),
                       jnp.array([terminal]), jnp.array([done]), z1, z2, z2)
    return buf


COLLECT = ("env.path_hint=true", "her.strategy=none", "learner.demo=hint", "learner.demo_weight=1",
           "learner.demo_label=collect")  # Hint labels collected with each transition.


def _nstep(buf, cols, n, gamma=0.5, override=None):
    steps = B.gather_steps(buf, jnp.zeros(len(cols), jnp.int32), jnp.asarray(cols), n)
    steps = override_transitions(steps, override, 1.0)
    return {k: np.asarray(v) for k, v in L.n_step_batch(steps, gamma).items()}


def test_n_step_sums_rewards_and_cuts_at_episode_ends():
    # Episode 0: steps 0, 1 (1 ends in a collision or arrival: terminal). Episode 1: steps 2, 3 (3 is a
    # time-out: done, not terminal). Episode 2: step 4, still running (nothing written after it).
    buf = _buffer(8, [(1.0, False, False), (2.0, True, True), (3.0, False, False), (4.0, False, True),
                      (5.0, False, False)])
    b = _nstep(buf, [0, 1, 2, 3, 4], n=3)
    np.testing.assert_allclose(b["reward"], [1 + 0.5 * 2, 2, 3 + 0.5 * 4, 4, 5])
    np.testing.assert_array_equal(b["terminal"], [True, True, False, False, False])
    np.testing.assert_allclose(b["next_obs"][:, 0], [2, 2, 4, 4, 5])  # Step m-1's next_obs.
    np.testing.assert_allclose(b["discount"], [0.25, 0.5, 0.25, 0.5, 0.5])
    np.testing.assert_allclose(b["obs"][:, 0], [0, 1, 2, 3, 4])
    one = _nstep(buf, [0, 2], n=1)  # n = 1 is the stored transition.
    np.testing.assert_allclose(one["reward"], [1, 3])
    np.testing.assert_allclose(one["discount"], [0.5, 0.5])


def test_n_step_within_a_long_episode_uses_n_steps_and_never_wraps_into_old_columns():
    # One episode of 6 steps in a ring of 4 columns: column c holds steps c + 4 (c < 2) or c (c >= 2).
    # The newest is step 5 in column 1; columns 2, 3 hold older steps 2, 3 of the SAME episode, which
    # must not be read as what followed step 5.
    buf = _buffer(4, [(float(t + 1), False, False) for t in range(6)])
    b = _nstep(buf, [2, 0, 1], n=3)  # Steps 2 (followed by 3, 4), 4 (by 5 only), 5 (newest).
    np.testing.assert_allclose(b["reward"], [3 + 0.5 * 4 + 0.25 * 5, 5 + 0.5 * 6, 6])
    np.testing.assert_allclose(b["discount"], [0.125, 0.25, 0.5])
    np.testing.assert_allclose(b["next_obs"][:, 0], [5, 6, 6])


def test_n_step_learns_a_safety_override_as_the_collision_it_prevented():
    # Step 1 was overridden by the filter: with override_reward it becomes terminal, reward -10.
    buf = B.init(1, 8, 1, 1, jnp.zeros((1, 2)))
    z1, z2 = jnp.zeros((1,)), jnp.zeros((1, 2))
    for t, ov in enumerate([False, True, False]):
        buf = B.insert(buf, jnp.full((1, 1), t), jnp.zeros((1, 1)), jnp.array([1.0]), jnp.full((1, 1), t + 1.0),
                       jnp.array([False]), jnp.array([False]), z1, z2, z2, overridden=jnp.array([ov]))
    b = _nstep(buf, [0], n=3, override=-10.0)
    np.testing.assert_allclose(b["reward"], [1 + 0.5 * -10])
    assert b["terminal"][0] and b["discount"][0] == pytest.approx(0.25)


def test_demo_loss_pulls_the_action_towards_the_demonstrator_and_zero_weight_is_td3():
    q = jnp.array([-4.0, -2.0])
    a, demo = jnp.array([[0.0, 0.0], [1.0, 0.0]]), jnp.array([[1.0, 0.0], [1.0, 0.0]])
    # -mean Q / mean |Q| = 1, plus w * mean ||a - demo||^2 = w * 0.5.
    assert float(L.demo_actor_loss(q, a, demo, 0.0)) == pytest.approx(1.0)
    assert float(L.demo_actor_loss(q, a, demo, 2.0)) == pytest.approx(2.0)
    g = jax.grad(lambda x: L.demo_actor_loss(jax.lax.stop_gradient(q), x, demo, 1.0))(a)
    np.testing.assert_allclose(g, [[-1.0, 0.0], [0.0, 0.0]])  # d/da of 0.5 * mean_B sum (a - d)^2 * 2.


def test_bad_n_step_and_demo_values_are_refused_before_compiling():
    for bad, word in [(["learner.n_step=0"], "n_step"), (["learner.n_step=3", "her.strategy=final"], "her.strategy"),
                      (["learner.demo=hint"], "path_hint=False"), (["learner.demo=plan"], "one of"),
                      (["env.path_hint=true", "her.strategy=none", "learner.demo=hint", "algo=dqn"], "algo='dqn'"),
                      (["learner.demo_weight=-1"], "demo_weight"), (["learner.demo_decay=2"], "demo_decay")]:
        with pytest.raises(ValueError, match=word):
            parse_overrides(bad)


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_a_demo_trained_actor_moves_towards_the_hint_follower():
    """learner.demo=hint with n-step targets trains end to end; the actor's distance to the follower's
    action (where the untrained actor outputs ~0: distance ~1) shrinks."""
    from otd3_jax.env import observation
    from otd3_jax.learner import train as T
    from tests.test_learner_train import _filled, tiny

    tr = T.make_trainer(tiny("env.path_hint=true", "her.strategy=none", "learner.demo=hint", "learner.demo_weight=10",
                             "learner.n_step=3", "learner.updates_per_step=4"))
    ts0 = jax.jit(tr.init)(jax.random.PRNGKey(0))
    ts = _filled(tr, 6)
    obs = ts.env_state.obs
    follower = observation.hint_action(obs, tr.env.layout)
    gap = lambda p: float(jnp.mean(jnp.linalg.norm(tr.policy(p, obs) - follower, axis=-1)))  # noqa: E731
    assert gap(ts0.params) > 0.9 and gap(ts.params) < 0.5 * gap(ts0.params)


def test_temporal_smoothness_is_the_mean_squared_action_change():
    a = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    b = jnp.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    assert float(L.temporal_smoothness(a, b)) == pytest.approx((4.0 + 0.0) / 2)
    with pytest.raises(ValueError, match="smooth_weight"):
        parse_overrides(["algo=dqn", "learner.smooth_weight=0.1"])


def test_the_q_filter_imitates_only_where_the_demo_is_rated_higher():
    q = jnp.array([-1.0, -1.0])
    a, demo = jnp.zeros((2, 2)), jnp.ones((2, 2))
    # Row 0 kept (sq 2), row 1 dropped: mean = 1; Q part = 1.
    assert float(L.demo_actor_loss(q, a, demo, 1.0, jnp.array([True, False]))) == pytest.approx(2.0)
    g = jax.grad(lambda x: L.demo_actor_loss(q, x, demo, 1.0, jnp.array([True, False])))(a)
    np.testing.assert_allclose(g, [[-1.0, -1.0], [0.0, 0.0]])


def test_a_demonstrator_labelling_the_first_rows_imitates_on_those_only():
    """demo_rows: demo actions (K, A) for the first K of B rows; the Q part still averages all B rows."""
    q = jnp.array([-4.0, -2.0, -3.0])
    a = jnp.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
    demo = jnp.array([[1.0, 0.0], [1.0, 0.0]])  # K = 2: row 2 is not labelled.
    assert float(L.demo_actor_loss(q, a, demo, 2.0)) == pytest.approx(1.0 + 2.0 * 0.5)
    g = jax.grad(lambda x: L.demo_actor_loss(q, x, demo, 1.0))(a)
    np.testing.assert_allclose(g, [[-1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match="demo_rows"):
        parse_overrides(["learner.demo_rows=5000"])


def test_the_dwa_demonstrator_is_the_dwa_baseline_on_each_observation():
    """learner.demo=dwa: the actor loss's demonstrator is `otd3_jax.dwa.make_dwa`'s action; it needs omni actions."""
    from otd3_jax import dwa
    from otd3_jax.learner import networks
    from otd3_jax.learner import train as T
    from tests.test_learner_train import tiny

    cfg = tiny("learner.demo=dwa", "learner.demo_rows=8")
    env = T.build_env(cfg, cfg.scenario)
    obs = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 8)).obs
    d = networks.demonstrator("dwa", env)
    np.testing.assert_array_equal(np.asarray(d(obs)), np.asarray(dwa.make_dwa(env)(None, obs)))
    with pytest.raises(ValueError, match="action_mode='omni'"):
        parse_overrides(["learner.demo=dwa", "env.action_mode=unicycle"])


@pytest.mark.slow  # Default-suite budget (issue 17): a path-hint training program of its own; -m slow runs it.
def test_collected_demo_labels_are_stored_beside_the_action():
    """learner.demo_label=collect: every stored transition holds [action | demo(obs)]."""
    from otd3_jax.learner import networks
    from otd3_jax.learner import train as T
    from tests.test_learner_train import _filled, tiny

    tr = T.make_trainer(tiny(*COLLECT, "learning_starts=100000"))
    ts = _filled(tr, 1)
    v = B.view(ts.buffer)
    written = np.asarray(v["episode"]) >= 0
    A = tr.env.action_size
    assert v["action"].shape[-1] == 2 * A and written.sum() == 16 * 10
    demo = networks.demonstrator("hint", tr.env)
    obs, labels = np.asarray(v["obs"])[written], np.asarray(v["action"])[written][:, A:]
    np.testing.assert_allclose(labels, np.asarray(demo(jnp.asarray(obs))), atol=1e-6)
    assert np.abs(labels).max() > 0.5  # Real labels, not the zero fill.


def test_stored_demo_labels_give_the_actor_loss_of_labels_made_at_update_time():
    """The actor loss on a batch's stored labels (demo_label=collect) equals the one that labels the sampled
    observations at update time; the settings that cannot collect labels are refused."""
    from otd3_jax.learner import networks
    from otd3_jax.learner import train as T
    from tests.test_learner_train import tiny

    env = T.make_trainer(tiny(*COLLECT)).env  # Built, nothing compiled.
    A = env.action_size
    o = jax.random.uniform(jax.random.PRNGKey(0), (24, env.observation_size), minval=-1.0, maxval=1.0)
    demo = networks.demonstrator("hint", env)
    labels = demo(o)
    assert float(jnp.abs(labels).max()) > 0.5
    actor, critic = networks.Actor((32, 32), A), networks.TwinCritic((32, 32))
    pa, pc = actor.init(jax.random.PRNGKey(1), o), critic.init(jax.random.PRNGKey(2), o, jnp.zeros((24, A)))
    _, actor_loss = L.make_td3_losses(actor, critic, 0.99, 0.2, 0.5, demo, demo_rows=16)
    now = actor_loss(pa, pc, {"obs": o}, 1.0)[0]
    stored = actor_loss(pa, pc, {"obs": o, "demo": labels}, 1.0)[0]
    assert float(stored) == pytest.approx(float(now), rel=1e-6)
    for bad, word in [(["learner.demo_label=later"], "one of"),
                      (["learner.demo_label=collect", "her.strategy=final"], "relabelled goal"),
                      (["learner.demo=hint", "env.path_hint=true", "her.strategy=none", "learner.demo_shield=true"],
                       "demo_label='update'"),
                      ([*COLLECT, "learner.demo_skip_unsafe=true", "learner.demo_shield=true"], "demo_shield=True"),
                      (["learner.demo_skip_unsafe=true"], "demo='none'"),
                      ([*COLLECT, "learner.demo_shield=true", "learner.demo_filter_source=teacher"], "'env' or 'oracle'"),
                      ([*COLLECT, "learner.demo_filter_source=oracle"], "nothing else reads it")]:
        with pytest.raises(ValueError, match=word):
            parse_overrides(bad)
    # Shielded labels need the filter to train, not to evaluate (a policy may run with the filter off).
    for name in ("demo_shield", "demo_skip_unsafe"):
        off = tiny(*COLLECT, f"learner.{name}=true", "env.safety_filter=false")
        with pytest.raises(ValueError, match=f"{name}=True needs env.safety_filter=true to train"):
            T.make_trainer(off)


def test_labels_the_filter_would_override_get_no_imitation_term():
    """learner.demo_skip_unsafe: batch["demo_keep"] drops the imitation term on its False rows: all True is
    the plain loss, all False the weight-0 loss, and a mix sums the kept rows' squared distances only."""
    from otd3_jax.learner import networks

    A, D = 3, 10
    o = jax.random.uniform(jax.random.PRNGKey(0), (8, D), minval=-1.0, maxval=1.0)
    labels = jax.random.uniform(jax.random.PRNGKey(3), (8, A), minval=-1.0, maxval=1.0)
    actor, critic = networks.Actor((16, 16), A), networks.TwinCritic((16, 16))
    pa, pc = actor.init(jax.random.PRNGKey(1), o), critic.init(jax.random.PRNGKey(2), o, jnp.zeros((8, A)))
    _, actor_loss = L.make_td3_losses(actor, critic, 0.99, 0.2, 0.5, lambda x: labels)
    batch = {"obs": o, "demo": labels}
    loss = lambda keep, w=1.0: float(actor_loss(pa, pc, {**batch, "demo_keep": keep}, w)[0])
    plain, none = float(actor_loss(pa, pc, batch, 1.0)[0]), float(actor_loss(pa, pc, batch, 0.0)[0])
    assert loss(jnp.ones(8, bool)) == pytest.approx(plain, rel=1e-6)
    assert loss(jnp.zeros(8, bool)) == pytest.approx(none, rel=1e-6) and none != pytest.approx(plain)
    keep = jnp.arange(8) % 2 == 0
    sq = jnp.sum((actor.apply(pa, o) - labels) ** 2, -1)
    assert loss(keep) == pytest.approx(none + float(jnp.sum(jnp.where(keep, sq, 0.0))) / 8, rel=1e-5)
    # learner.escape_weight: batch["demo_scale"] weights each row's term (0 drops it, 1 is the plain term).
    scale = jnp.where(keep, 4.0, 1.0).at[7].set(0.0)
    scaled = float(actor_loss(pa, pc, {**batch, "demo_scale": scale}, 1.0)[0])
    assert scaled == pytest.approx(none + float(jnp.sum(sq * scale)) / 8, rel=1e-5)
    assert float(actor_loss(pa, pc, {**batch, "demo_scale": jnp.ones(8)}, 1.0)[0]) == pytest.approx(plain, rel=1e-6)
    from otd3_jax.learner.td3 import split_stored
    stored = jnp.concatenate([o[:, :A], labels, scale[:, None]], -1)
    split = split_stored({"action": stored}, A, collect=True, keep=True, weighted=True)
    np.testing.assert_array_equal(split["demo_scale"], scale)
    assert "demo_keep" not in split
    np.testing.assert_array_equal(split_stored({"action": stored}, A, True, True)["demo_keep"], scale > 0.5)


@pytest.mark.slow  # A training program of its own (scan filter, collected DWA labels).
def test_skip_unsafe_stores_whether_the_filter_keeps_each_label():
    """learner.demo_skip_unsafe: each stored transition holds [action | label | keep], keep 1 where the env's
    filter keeps the label's twist and 0 where it overrides it (both occur among pedestrians)."""
    from otd3_jax.learner import train as T
    from tests.test_learner_train import _filled, tiny

    tr = T.make_trainer(tiny(*COLLECT, "learner.demo_skip_unsafe=true", "learning_starts=100000",
                             "env.safety_source=scan", "scenario=train-crowded"))
    ts = _filled(tr, 1)
    v = B.view(ts.buffer)
    written = np.asarray(v["episode"]) >= 0
    A = tr.env.action_size
    assert v["action"].shape[-1] == 2 * A + 1
    keep = np.asarray(v["action"])[written][:, 2 * A]
    assert set(np.unique(keep)) <= {0.0, 1.0}
    assert 0 < keep.sum() < keep.size  # Labels kept, and some the filter would override.


def test_escape_labels_replace_the_label_where_the_filter_escaped():
    """learner.imitate_escapes (`train.escape_labels`): a row whose step the filter overrode with a moving
    twist, without a collision, gets the executed twist's action as its label (kept); a stop, a collision
    and a row the filter let through keep theirs."""
    from types import SimpleNamespace

    from otd3_jax.env import kinematics, safety
    from otd3_jax.env.types import EnvParams
    from otd3_jax.learner.train import escape_labels

    p = EnvParams(safety_fallback="evade")
    env = SimpleNamespace(action_size=3, params=p)
    body, wheels = safety.escape_twists(p)[3]  # A full-speed translation.
    n = 6
    body4, wheels4 = safety.escape_twists(p)[6]
    w = jnp.stack([wheels, jnp.zeros(3), wheels, wheels, wheels4, wheels])  # Row 1: the stop.
    over = jnp.array([1.0, 1.0, 1.0, 0.0, 1.0, 1.0])
    # Rows 2 and 5 collided (their wheels would be a respawn's), with a pedestrian and with geometry.
    ped, static = jnp.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    nxt = SimpleNamespace(pipeline_state=SimpleNamespace(wheel_speeds=w), info={"overridden": over},
                          metrics={"static_collisions": static, "ped_collisions": ped})
    stored = jnp.concatenate([jnp.full((n, 3), 0.3), jnp.full((n, 3), -0.7), jnp.zeros((n, 1))], -1)
    out = np.asarray(escape_labels(env, stored, nxt, keep=True))
    want = np.asarray(kinematics.body_twist_to_action(body, p))
    np.testing.assert_allclose(out[0, 3:6], want, atol=1e-6)
    np.testing.assert_allclose(out[4, 3:6], np.asarray(kinematics.body_twist_to_action(body4, p)), atol=1e-6)
    assert np.abs(want[:2]).max() > 0.5 and abs(want[2]) < 1e-6  # A translation, no turn.
    assert np.abs(out[4, 3:5] - want[:2]).max() > 0.5  # Another direction: each row its own escape.
    np.testing.assert_array_equal(out[[1, 2, 3, 5]], np.asarray(stored)[[1, 2, 3, 5]])
    np.testing.assert_array_equal(out[:, 6], [1, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(out[:, :3], np.asarray(stored)[:, :3])  # The action itself is untouched.
    no_keep = np.asarray(escape_labels(env, stored[:, :6], nxt, keep=False))
    np.testing.assert_array_equal(no_keep, out[:, :6])
    # learner.escape_walker_range: row 0's escape had a pedestrian 1.0 m away, row 4's only one 2.0 m away
    # and a masked-out one at 0.5 m; with a range of 1.5 m only row 0 imitates.
    pos = jnp.zeros((n, 2, 2)).at[:, 0, 0].set(2.0).at[0, 0, 0].set(1.0).at[:, 1, 1].set(0.5)
    mask = jnp.zeros((n, 2), bool).at[:, 0].set(True)
    es = SimpleNamespace(pose=jnp.zeros((n, 3)), peds=SimpleNamespace(pos=pos, mask=mask))
    near = np.asarray(escape_labels(env, stored, nxt, keep=True, es=es, walker_range=1.5))
    np.testing.assert_array_equal(near[0], out[0])
    np.testing.assert_array_equal(near[1:], np.asarray(stored)[1:])
    np.testing.assert_array_equal(np.asarray(escape_labels(env, stored, nxt, True, es, 2.5)), out)
    # learner.escape_source=oracle: the teacher's escapes replace the step's, the collided row 2 included.
    t_label = jnp.tile(jnp.array([0.0, 0.9, 0.0]), (n, 1))
    t_escape = jnp.array([False, False, True, True, False, False])
    taught = np.asarray(escape_labels(env, stored, nxt, keep=True, teacher=(t_label, t_escape)))
    np.testing.assert_array_equal(taught[[2, 3], 3:6], np.asarray(t_label)[[2, 3]])
    np.testing.assert_array_equal(taught[:, 6], [0, 0, 1, 1, 0, 0])
    np.testing.assert_array_equal(taught[[0, 1, 4, 5]], np.asarray(stored)[[0, 1, 4, 5]])
    # learner.escape_weight: the escape rows' column is the weight, the others' stays.
    heavy = np.asarray(escape_labels(env, stored.at[:, 6].set(1.0), nxt, keep=True, weight=4.0))
    np.testing.assert_array_equal(heavy[:, 6], [4, 1, 1, 1, 4, 1])
    np.testing.assert_array_equal(heavy[:, :6], out[:, :6])
    for bad, word in [(["learner.imitate_escapes=true"], "demo='none'"),
                      ([*COLLECT, "learner.demo_label=update", "learner.imitate_escapes=true"], "demo_label='update'"),
                      ([*COLLECT, "learner.demo_weight=0", "learner.imitate_escapes=true"], "demo_weight=0"),
                      ([*COLLECT, "learner.escape_walker_range=1.5"], "escape_walker_range=1.5"),
                      ([*COLLECT, "learner.imitate_escapes=true", "learner.escape_walker_range=-1"],
                       "escape_walker_range=-1"),
                      ([*COLLECT, "learner.escape_source=oracle"], "escape_source='oracle'"),
                      ([*COLLECT, "learner.imitate_escapes=true", "learner.escape_source=scan"],
                       "escape_source='scan'"),
                      ([*COLLECT, "learner.escape_weight=4"], "escape_weight=4"),
                      ([*COLLECT, "learner.demo_from_pending=true"], "observe_pending=False"),
                      ([*COLLECT, "learner.imitate_escapes=true", "learner.escape_weight=0"], "escape_weight=0")]:
        with pytest.raises(ValueError, match=word):
            parse_overrides(bad)
    from otd3_jax.learner import train as T
    from tests.test_learner_train import tiny
    with pytest.raises(ValueError, match="imitate_escapes=True needs env.safety_filter=true"):
        T.make_trainer(tiny(*COLLECT, "learner.imitate_escapes=true", "env.safety_filter=false"))
    with pytest.raises(ValueError, match="safety_fallback='evade'"):
        T.make_trainer(tiny(*COLLECT, "learner.imitate_escapes=true", "env.safety_filter=true",
                            "env.safety_fallback=stop"))


@pytest.mark.slow  # Two training programs of their own (scan filter, collected labels).
def test_imitate_escapes_changes_only_the_labels_of_escaped_rows():
    """learner.imitate_escapes in the loop: filled from the same key, the buffer equals the one without
    the option except the labels of rows the filter overrode with an escape, which are full-speed
    translations (the filter's candidates) and there are some, among pedestrians."""
    from otd3_jax.learner import train as T
    from tests.test_learner_train import _filled, tiny

    base = (*COLLECT, "learning_starts=100000", "env.safety_filter=true", "env.safety_fallback=evade",
            "env.safety_source=scan", "scenario=train-crowded")
    bufs = [B.view(_filled(T.make_trainer(tiny(*base, *extra)), 3).buffer)
            for extra in ((), ("learner.imitate_escapes=true",))]
    A = 3
    written = np.asarray(bufs[0]["episode"]) >= 0
    for k in bufs[0]:
        if k != "action":
            np.testing.assert_array_equal(np.asarray(bufs[0][k]), np.asarray(bufs[1][k]), err_msg=k)
    a0, a1 = (np.asarray(b["action"])[written] for b in bufs)
    np.testing.assert_array_equal(a0[:, :A], a1[:, :A])
    changed = np.any(a0[:, A:] != a1[:, A:], -1)
    assert changed.sum() > 0
    assert np.asarray(bufs[0]["overridden"])[written][changed].all()
    label = a1[changed, A:2 * A]
    np.testing.assert_allclose(label[:, 2], 0.0, atol=1e-6)  # Translations: no turn.
    speed = np.linalg.norm(label[:, :2], axis=-1)
    assert np.ptp(speed) < 0.2 and speed.min() > 0.5  # Full-speed escapes (saturation scales the diagonals).
