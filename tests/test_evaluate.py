"""The evaluation protocol (docs/method.md §4) on scripted policies whose outcome is known, its statistics and tables."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax import env as E
from otd3_jax.evaluate import (METRICS, Attempts, attempt_rates, follow_goals, goal_sequence, make_protocol, summarize,
                               t_interval, write_tables)

EMPTY = E.ScenarioSpec("empty", arena=(8.0, 8.0))  # Walls only.
PRETRAINED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "pretrained")


def _env(**kw):
    return E.make(EMPTY, share_with=(), num_beams=36, obs_bins=12, **kw)


def _bearing(env, obs):
    g = env.layout.goal_block.start
    return obs[..., g + 3], obs[..., g + 4]  # cos e, sin e: goal bearing in the robot frame.


def to_goal(env):
    """Drive straight at the goal (body frame), no rotation."""
    def policy(params, obs):
        c, s = _bearing(env, obs)
        return jnp.stack([c, s, jnp.zeros_like(c)], -1)
    return policy


def away_from_goal(env):
    """Drive straight away from the goal: distance grows until a wall stops the robot."""
    def policy(params, obs):
        c, s = _bearing(env, obs)
        return jnp.stack([-c, -s, jnp.zeros_like(c)], -1)
    return policy


@pytest.fixture(scope="module")
def towards_or_away():
    """(env, protocol): one compiled protocol, 4 copies x 12 targets, whose policy drives at the goal
    when its params are True and away from it when False (both tests share the program)."""
    env = _env()
    at, away = to_goal(env), away_from_goal(env)
    policy = lambda params, obs: jnp.where(params, at(None, obs), away(None, obs))  # noqa: E731
    return env, make_protocol(env, policy, targets=12, copies=4)


@pytest.fixture(scope="module")
def straight(towards_or_away):
    env, protocol = towards_or_away
    return env, jax.device_get(protocol(jnp.bool_(True), jax.random.PRNGKey(0), env.scenario))


def test_straight_line_policy_in_empty_arena_scores_100_percent(straight):
    env, a = straight
    assert a.outcome.shape == (4, 12)
    assert np.all(a.outcome == 0)
    s = summarize(a, env.params.dt)
    assert s["success_rate"][0] == 1.0 and s["timeout_rate"][0] == 0.0
    assert s["static_collision_rate"][0] == 0.0 and s["ped_collision_rate"][0] == 0.0
    # A straight line stops at the goal radius: the path is the distance minus at most 0.3 m (+ one step).
    ok = a.distance >= 1.0 - 1e-3
    assert np.all(ok), a.distance.min()
    assert np.all(a.path_length <= a.distance + 1e-3)
    assert np.all(a.path_length >= a.distance - env.params.goal_radius - 1e-3)
    # Time is actions x dt; at most v_max, so at least (d - 0.3) / (v_max dt) actions.
    assert np.all(a.actions >= np.floor((a.distance - env.params.goal_radius) / (env.params.v_max * env.params.dt)))
    assert math.isclose(s["time_to_goal_s"][0], s["actions_per_goal"][0] * env.params.dt, rel_tol=1e-6)
    # No rotation is ever commanded.
    assert s["smooth_dw"][0] < 1e-4
    # A straight constant-velocity path: no turning, no stall; no pedestrian, so no discomfort and no distance.
    assert s["path_irregularity"][0] < 1e-3 and np.all(a.turning < 1e-3)
    assert s["stalled_rate"][0] == 0.0 and s["discomfort_rate"][0] == 0.0 and s["intrusion_rate"][0] == 0.0
    assert math.isnan(s["min_ped_dist_m"][0]) and np.all(np.isinf(a.min_ped_gap))


def test_table_columns_present_and_finite(straight, tmp_path):
    env, a = straight
    s = summarize(a, env.params.dt)
    assert set(k for k, _, _ in METRICS) == set(s)
    for k, (m, h) in s.items():  # Walls only: no pedestrian to measure a distance to.
        assert math.isfinite(m) == math.isfinite(h) == (k != "min_ped_dist_m"), k
    md = write_tables({"scripted": s}, str(tmp_path), title="empty")
    assert md.count("\n| scripted |") == 1
    rows = open(tmp_path / "table.csv").read().splitlines()
    assert rows[0].split(",")[1:] == [c for k, _, _ in METRICS for c in (k, f"{k}_ci95")]
    vals = [float(v) for v in rows[1].split(",")[1:]]
    assert len(vals) == 2 * len(METRICS) and sum(not math.isfinite(v) for v in vals) == 2  # min_ped_dist_m.
    # The columns before the crowd metrics keep their order; the crowd metrics are appended.
    keys = [k for k, _, _ in METRICS]
    assert keys[:12] == ["success_rate", "static_collision_rate", "ped_collision_rate", "timeout_rate",
                         "override_rate", "unsafe_kept_rate", "time_to_goal_s", "actions_per_goal", "path_ratio",
                         "smooth_dv", "smooth_dw", "energy_per_m"]
    assert keys[12:] == ["discomfort_rate", "intrusion_rate", "min_ped_dist_m", "stalled_rate", "stalled_s",
                         "path_irregularity"]


def test_policy_driving_into_the_wall_scores_zero_with_all_static_collisions(towards_or_away):
    env, protocol = towards_or_away
    a = jax.device_get(protocol(jnp.bool_(False), jax.random.PRNGKey(1), env.scenario))
    s = summarize(a, env.params.dt)
    assert s["success_rate"][0] == 0.0
    assert s["static_collision_rate"][0] == 1.0
    assert s["ped_collision_rate"][0] == 0.0 and s["timeout_rate"][0] == 0.0
    assert math.isnan(s["time_to_goal_s"][0])  # No successful attempt to time.


def test_with_the_safety_filter_the_wall_policy_times_out_instead():
    env = _env(safety_filter=True, episode_time=10.0)
    a = jax.device_get(make_protocol(env, away_from_goal(env), targets=3, copies=2)(None, jax.random.PRNGKey(1),
                                                                                      env.scenario))
    assert np.all(a.outcome == 3)
    assert np.all(a.actions == env.params.episode_steps)
    # Every action from the wall on is replaced by a stop, and counted: the table states the filter's share.
    assert np.all(a.overrides > 0) and np.all(a.overrides <= a.actions) and np.all(a.unsafe_kept == 0)
    assert np.all(a.overrides[:, 0] < a.actions[:, 0])  # The first attempt drove before it reached the wall.
    s = summarize(a, env.params.dt)
    assert s["override_rate"][0] == pytest.approx(a.overrides.sum() / a.actions.sum())
    assert s["unsafe_kept_rate"][0] == 0.0
    rates = jax.device_get(attempt_rates(a))
    assert rates["override_rate"] == pytest.approx(s["override_rate"][0])


def test_without_a_filter_no_action_is_counted_as_overridden(straight):
    env, a = straight
    assert not env.params.safety_filter and np.all(a.overrides == 0) and np.all(a.unsafe_kept == 0)
    assert summarize(a, env.params.dt)["override_rate"][0] == 0.0


def test_step_budget_leaves_unfinished_attempts_marked():
    env = _env()
    a = jax.device_get(make_protocol(env, to_goal(env), targets=50, copies=2, max_steps=30)(
        None, jax.random.PRNGKey(0), env.scenario))
    assert np.any(a.outcome == -1) and np.all(a.outcome[:, -1] == -1)
    s = summarize(a, env.params.dt)  # Rates count finished attempts only.
    assert s["success_rate"][0] == 1.0


def test_t_interval_and_seed_pooling():
    m, h = t_interval(np.array([1.0, 2.0, 3.0]))
    assert m == 2.0 and math.isclose(h, 4.303 * 1.0 / math.sqrt(3), rel_tol=1e-4)
    assert math.isnan(t_interval(np.array([5.0]))[1])
    # Three seeds x two copies: every attempt pooled.
    out = np.array([[[0, 0], [0, 1]], [[0, 0], [0, 0]], [[1, 1], [1, 1]]], np.int32)  # (3, 2, 2)
    z = np.ones_like(out, np.float32)
    a = Attempts(out, z.astype(np.int32), z, z, z, z, z)
    s = summarize(a, 0.25)
    assert math.isclose(s["success_rate"][0], 7 / 12)


def _crossed(rng, seeds, copies, targets, p, seed_sd, copy_sd):
    """Attempts of a crossed design: success probability p + seed effect + copy effect, per attempt."""
    pr = np.clip(p + rng.normal(0, seed_sd, (seeds, 1)) + rng.normal(0, copy_sd, (1, copies)), 0, 1)
    out = (rng.random((seeds, copies, targets)) >= pr[..., None]).astype(np.int32)  # 0 = success, else static.
    z = np.ones(out.shape, np.float32)
    return Attempts(out, z.astype(np.int32), z, z, z, z, z)


@pytest.mark.parametrize("seed_sd,copy_sd", [(0.02, 0.0), (0.0, 0.03), (0.02, 0.03)])
def test_the_interval_covers_the_mean_under_seed_and_episode_sampling(seed_sd, copy_sd):
    """3 training seeds x 48 copies x 100 targets: the 95 % interval covers the true success rate in at
    least 93 % of 400 draws whether the seeds, the episodes or both vary, and is less than 1.8x the
    width the estimate's true spread needs. Measured 2026-12-18: 95.5 / 99.8 / 96.3 % coverage (the
    copy-only case is conservative: the seed term counts each seed's episode noise once more); a
    t-interval over the seed means alone covered 100 % of the copy-only case, a pooled-df
    Welch-Satterthwaite interval 91 % of the seed-only case."""
    rng = np.random.default_rng(0)
    draws = [_crossed(rng, 3, 48, 100, 0.9, seed_sd, copy_sd) for _ in range(400)]
    rows = [summarize(a, 0.25)["success_rate"] for a in draws]
    est, half = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    assert np.mean(np.abs(est - 0.9) <= half) >= 0.93
    # Only the seeds vary: no wider than the seed means' t-interval (exact then) by more than 10 %.
    # Only the episodes vary: that interval, blind to them (every seed sees the same copies),
    # undercovers; ours stays within 1.8x of what the estimate's true spread needs.
    by_seed = [t_interval((a.outcome == 0).mean((1, 2))) for a in draws]
    if copy_sd == 0.0:
        assert half.mean() <= 1.1 * np.mean([h for _, h in by_seed])
    if seed_sd == 0.0:
        assert np.mean([abs(m - 0.9) <= h for m, h in by_seed]) < 0.9
        assert half.mean() < 1.8 * 1.96 * est.std()


def _first(a: Attempts) -> Attempts:
    return Attempts(*(None if x is None else x[0] for x in a))


def test_one_seed_interval_is_the_t_interval_over_copies():
    """A script (one "seed"): the interval is Student's over the copies' success rates (equal counts)."""
    a = _crossed(np.random.default_rng(1), 1, 16, 25, 0.8, 0.0, 0.1)
    rates = (a.outcome[0] == 0).mean(-1)
    m, h = t_interval(rates)
    s = summarize(_first(a), 0.25)["success_rate"]
    assert s[0] == pytest.approx(m) and s[1] == pytest.approx(h)
    # Clusters: copies 2k and 2k+1 as one layout: the interval is over 8 layout means.
    clustered = summarize(_first(a), 0.25, clusters=np.arange(16) // 2)["success_rate"]
    assert clustered == pytest.approx(t_interval(rates.reshape(8, 2).mean(-1)))


def test_paired_difference_of_identical_records_and_of_a_worse_one():
    from otd3_jax.evaluate import paired_difference

    rng = np.random.default_rng(2)
    a = _crossed(rng, 3, 48, 100, 0.9, 0.01, 0.03)
    same = paired_difference(a, a, 0.25)
    assert same.diff == 0.0 and same.diff - same.half <= 0.0 <= same.diff + same.half and same.p == 1.0
    assert paired_difference(a, a, 0.25, same_seeds=True).half == 0.0  # The same networks, the same episodes.
    # b: the same episodes with 3 % of a's successes turned into collisions.
    worse = np.where((a.outcome == 0) & (rng.random(a.outcome.shape) < 0.03), 1, a.outcome).astype(np.int32)
    d = paired_difference(a, a._replace(outcome=worse), 0.25, same_seeds=True)
    assert 0.02 < d.diff < 0.035 and d.diff - d.half > 0 and d.p < 0.01
    # Unpaired seeds (two trainings): wider, still one-sided here.
    assert paired_difference(a, a._replace(outcome=worse), 0.25).half > d.half
    with pytest.raises(ValueError, match="different episodes"):
        paired_difference(a, Attempts(*(None if x is None else x[:, :40] for x in a)), 0.25)


def test_bad_protocol_arguments_raise():
    env = _env()
    with pytest.raises(ValueError, match="targets=0"):
        make_protocol(env, to_goal(env), targets=0)
    with pytest.raises(ValueError, match="copies=0"):
        make_protocol(env, to_goal(env), copies=0)


def test_follow_goals_visits_the_same_goals_in_order():
    env = _env()
    goals, first = goal_sequence(env, jax.random.PRNGKey(3), env.scenario, 3)
    assert goals.shape == (3, 2)
    assert np.all(np.linalg.norm(np.diff(np.asarray(goals), axis=0), axis=-1) >= env.params.goal_min_dist - 1e-4)
    states = jax.jit(lambda g, s: follow_goals(env, to_goal(env), None, s, g, 120))(goals, first)
    reached = np.asarray(states.metrics["goals"][1:]) > 0
    assert reached.sum() >= 3
    hit = np.nonzero(reached)[0][:3] + 1
    pos = np.asarray(states.pipeline_state.pose[hit, :2])
    assert np.all(np.linalg.norm(pos - np.asarray(goals), axis=-1) < env.params.goal_radius)


def test_evaluate_command_env_options_are_checked_before_compiling(tmp_path):
    """experiments.evaluate env.<option>=: a bad value, an option that changes the observation, and gif=
    with env options each raise a ValueError naming it, before anything compiles."""
    from conftest import CompileCounter
    from experiments.evaluate import evaluate_policy, parse

    root = os.path.join(PRETRAINED, "otd3")
    cfg = parse([f"run_dir={root}", "scenario=eval-3", "env.safety_fallback=evade"])
    assert cfg.env == ("env.safety_fallback=evade",) and cfg.scenario == "eval-3"
    with pytest.raises(ValueError, match="gif=true"):
        parse([f"run_dir={root}", "gif=true", "env.safety_fallback=evade"])
    with CompileCounter() as compiles:
        with pytest.raises(ValueError, match=r"\['obs_bins'\]"):
            evaluate_policy(root, ["eval-3"], targets=2, copies=2, env_overrides=("env.obs_bins=0",), log=lambda *_: None)
        with pytest.raises(ValueError, match=r"safety_fallback='dodge'"):
            evaluate_policy(root, ["eval-3"], targets=2, copies=2, env_overrides=("env.safety_fallback=dodge",),
                            log=lambda *_: None)
        with pytest.raises(ValueError, match=r"env option.*bogus"):
            evaluate_policy(root, ["eval-3"], targets=2, copies=2, env_overrides=("env.bogus=1",), log=lambda *_: None)
        with pytest.raises(ValueError, match="path_hint=True"):  # The hint follower needs the hint.
            evaluate_policy(root, ["eval-3"], targets=2, copies=2, scripted=True, log=lambda *_: None)
    assert compiles.count == 0
    with pytest.raises(ValueError, match="policy='planner'"):
        parse([f"run_dir={root}", "policy=planner"])
    with pytest.raises(ValueError, match="gif=true"):
        parse([f"run_dir={root}", "policy=hint", "gif=true"])


def test_sensor_terms_command_checks_its_term_and_the_evaluation():
    """experiments.sensor_terms: one known term, realistic sensors, and evaluate's own checks (here
    a bad count), each a ValueError naming the bad value; main answers 2 without touching the sensor levels."""
    from experiments import sensor_terms
    from otd3_jax.env import sensors

    root = os.path.join(PRETRAINED, "otd3")
    ok = [f"run_dir={root}", "scenario=eval-3", "env.sensors=realistic"]
    assert sensor_terms.parse(["off=latency", *ok]) == ("latency", ok)
    with pytest.raises(ValueError, match="off='wind'"):
        sensor_terms.parse(["off=wind", *ok])
    with pytest.raises(ValueError, match=r"off= given 0 times"):
        sensor_terms.parse(ok)
    with pytest.raises(ValueError, match=r"off= given 2 times \(\['latency', 'spurious'\]\)"):
        sensor_terms.parse(["off=latency", "off=spurious", *ok])
    with pytest.raises(ValueError, match="needs env.sensors=realistic"):
        sensor_terms.parse(["off=spurious", f"run_dir={root}"])
    with pytest.raises(ValueError, match="targets=0"):
        sensor_terms.parse(["off=spurious", *ok, "targets=0"])
    levels = sensors.NOMINAL.copy()
    assert sensor_terms.main(["off=wind", *ok]) == 2
    assert sensors.LATENCY and np.array_equal(sensors.NOMINAL, levels)


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_evaluate_command_dwa(tmp_path, capsys):
    """policy=dwa runs the DWA baseline under a run's env options (here with the path hint)."""
    from experiments import evaluate

    root = os.path.join(PRETRAINED, "otd3-path")
    assert evaluate.main([f"run_dir={root}", "scenario=eval-2", "targets=2", "copies=2", "policy=dwa",
                          f"out_dir={tmp_path}"]) == 0
    out = capsys.readouterr().out
    assert "| DWA |" in out and "discomfort %" in out
    assert os.path.exists(tmp_path / "eval-2" / "table.csv")


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_evaluate_command_hint_follower(tmp_path, capsys):
    """policy=hint runs the scripted hint follower under a run's env options (one unit: its interval is
    over copies, not the run's seeds)."""
    from experiments import evaluate

    root = os.path.join(PRETRAINED, "otd3-path")
    assert evaluate.main([f"run_dir={root}", "scenario=eval-2", "targets=3", "copies=2", "policy=hint",
                          "env.path_clearance=0.4", f"out_dir={tmp_path}"]) == 0
    out = capsys.readouterr().out
    assert "| hint follower, env.path_clearance=0.4 |" in out
    assert os.path.exists(tmp_path / "eval-2" / "table.csv")


@pytest.mark.slow  # Default-suite budget (issue 17): an integration run; -m slow runs it.
def test_failures_extent_and_stall_report(capsys):
    from experiments import failures

    run = os.path.join(PRETRAINED, "otd3-path")
    track = np.array([[1.0, 1.0], [1.1, 0.9], [1.05, 1.2]])
    assert failures.extent(track) == pytest.approx(np.hypot(0.1, 0.3))
    assert failures.main([f"run_dir={run}", "scenario=eval-1", "copies=2", "steps=3", "policy_seed=3"]) == 2
    assert "policy_seed=3" in capsys.readouterr().err
    assert failures.main([f"run_dir={run}", "scenario=eval-1", "copies=2", "steps=3"]) == 0
    out = capsys.readouterr().out
    assert "time-outs 0: stalled" in out and "start room -> goal room" in out
    # env options as experiments.evaluate takes them: checked before anything loads, then applied.
    assert failures.main([f"run_dir={run}", "scenario=eval-1", "env.obs_bins=0"]) == 2
    assert "['obs_bins']" in capsys.readouterr().err
    assert failures.main([f"run_dir={run}", "scenario=eval-3", "copies=2", "steps=3", "env.safety_filter=false"]) == 0
    assert "eval-3: 2 copies x 3 actions" in capsys.readouterr().out


def test_attempt_rates_pool_attempts_and_count_cut_ones_as_timeouts():
    """The in-training evaluation's rates: over all (copies, targets) attempts; -1 (budget ran out) is a
    time-out, so a short budget cannot raise the success rate above the finished attempts' share."""
    o = np.array([[0, 0, 1, -1], [0, 2, 3, 0]], np.int32)  # 4 successes, 1 static, 1 ped, 1 time-out, 1 cut.
    z = np.zeros(o.shape, np.float32)
    r = jax.device_get(attempt_rates(Attempts(o, o * 0, z, z, z, z, z)))
    assert r["success_rate"] == pytest.approx(4 / 8) and r["timeout_rate"] == pytest.approx(2 / 8)
    assert r["static_collision_rate"] == pytest.approx(1 / 8) and r["ped_collision_rate"] == pytest.approx(1 / 8)
    # With every attempt finished they are the tables' rates (summarize pools copies as one unit each).
    done = np.where(o < 0, 3, o)
    s = summarize(Attempts(done, done * 0, z + 1, z + 1, z, z, z), dt=0.25)
    r = jax.device_get(attempt_rates(Attempts(done, done * 0, z, z, z, z, z)))
    assert r["success_rate"] == pytest.approx(s["success_rate"][0])
    assert r["timeout_rate"] == pytest.approx(s["timeout_rate"][0])
