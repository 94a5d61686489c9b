"""Exported policies (ONNX and NumPy) act as the JAX policy on observations from real rollouts.

The observations: 16 copies of pretrained/otd3-path-mix (seed 0) driving in eval-2 for 63 steps
(1,008 observations, with the path hint). Policies without the hint take the same observations
with the 3 hint entries removed: what a hint-free env would observe in those states (the layout
is otherwise the same). The default suite reads them from tests/golden/export_obs.npz (the rollout
is an env program of its own, a minute of compiling); a slow test checks that file against a fresh
rollout. Regenerate it when a change is meant to alter rollouts:

    python tests/test_export.py --write
"""

import dataclasses
import functools
import importlib.util
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax import env as E
from otd3_jax import export
from otd3_jax.env import kinematics, observation, planner
from otd3_jax.env.observation import ObsLayout
from otd3_jax.learner import config as C
from otd3_jax.learner.networks import Actor, QNetwork
from otd3_jax.learner.run import load_policy, policy_config, save_policy
from experiments import export as export_cmd

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PRETRAINED = os.path.join(ROOT, "pretrained")
OBS_FILE = os.path.join(ROOT, "tests", "golden", "export_obs.npz")
TOL = 1e-5


def make_rollout():
    """(observations (1008, 59) with the hint, states of the last step, env) from a pretrained policy."""
    params, cfg, policy = load_policy(os.path.join(PRETRAINED, "otd3-path-mix"))
    p0 = jax.tree.map(lambda x: x[0], params)
    env = E.make("eval-2", share_with=("eval-2",), **C.env_kwargs(cfg))
    step = jax.jit(lambda st: env.step_batch(st, policy(p0, st.obs)))  # Held once: one compile.
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 16))
    obs = [np.asarray(st.obs)]
    for _ in range(62):
        st = step(st)
        obs.append(np.asarray(st.obs))
    return np.concatenate(obs), st, env


@pytest.fixture(scope="module")
def rollout():
    return make_rollout()


@pytest.fixture(scope="module")
def observations():
    """The committed (1008, 59) observations of `make_rollout` (float32)."""
    with np.load(OBS_FILE, allow_pickle=False) as f:
        return f["obs"]


@pytest.mark.slow  # Default-suite budget (issue 17): an env program of its own; -m slow runs it.
def test_committed_observations_are_the_rollouts(observations, rollout):
    # The first steps to float rounding; later ones may part on another CPU family (see test_golden).
    assert observations.shape == rollout[0].shape and observations.dtype == np.float32
    np.testing.assert_allclose(observations[:16 * 8], rollout[0][:16 * 8], rtol=0, atol=1e-4)
    assert np.isfinite(observations).all() and np.abs(observations).max() > 0.5


def _without_hint(obs: np.ndarray) -> np.ndarray:
    g = ObsLayout(40, 0, True).guide
    return np.delete(obs, np.arange(g.start, g.stop), axis=1)


def _runtime(folder: str):
    """The exported otd3_runtime.py, imported from its file (as a robot would)."""
    spec = importlib.util.spec_from_file_location(f"otd3_runtime_{abs(hash(folder))}", os.path.join(folder, "otd3_runtime.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def synthetic_dir(tmp_path_factory):
    """A one-seed policy with the egocentric view and the `hint` prior (no pretrained one has both),
    its weights drawn at full scale so that every output matters."""
    cfg = policy_config(os.path.join(PRETRAINED, "otd3-path-mid"))
    cfg = C.validate(C.merge_overrides(cfg, ["num_seeds=1", "learner.egocentric=true", "learner.action_prior=hint"]))
    lay = ObsLayout(40, 0, True)
    actor = Actor(tuple(cfg.learner.hidden), 3, functools.partial(observation.egocentric, layout=lay),
                  functools.partial(observation.hint_action, layout=lay))
    p = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, lay.size)))
    leaves, tree = jax.tree.flatten(p)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    p = jax.tree.unflatten(tree, [jax.random.normal(k, x.shape) / np.sqrt(x.shape[0] if x.ndim == 2 else 4.0)
                                  for k, x in zip(keys, leaves)])
    run = tmp_path_factory.mktemp("synthetic")
    save_policy(str(run), {"actor": p}, cfg)
    return str(run)


CASES = {  # name -> (policy folder, observations with the hint?)
    "otd3": ("otd3", False),
    "dqn": ("dqn", False),
    "otd3-path-mid": ("otd3-path-mid", True),
    "otd3-path-mix": ("otd3-path-mix", True),  # hint-mix prior
    "egocentric+hint": (None, True),
}


@pytest.mark.parametrize("case", [pytest.param(c, marks=() if c == "otd3" else pytest.mark.slow) for c in CASES])
def test_numpy_and_onnx_equal_the_jax_policy(case, observations, synthetic_dir, tmp_path):
    folder, hinted = CASES[case]
    run_dir = synthetic_dir if folder is None else os.path.join(PRETRAINED, folder)
    obs = observations if hinted else _without_hint(observations)
    assert obs.shape[0] >= 1000
    ex = export.load(run_dir, 0)
    ref = np.asarray(jax.jit(ex.policy)(ex.params, obs))
    npz, js, runtime = export.write_numpy(ex, str(tmp_path / "policy.npz"))
    rt = _runtime(str(tmp_path))
    pol = rt.Policy.load(npz)
    meta = json.load(open(js))
    assert meta == pol.metadata and meta["observation"]["size"] == obs.shape[1]
    assert [e["index"] for e in meta["observation"]["entries"]] == list(range(obs.shape[1]))
    out = pol(obs)
    if ex.metadata["algo"] == "dqn":
        hidden = tuple(ex.metadata["network"]["hidden"])
        q_ref = np.asarray(QNetwork(hidden, 27).apply(ex.params["q"], obs))
        np.testing.assert_allclose(pol.q_values(obs), q_ref, rtol=TOL, atol=TOL)
        top2 = np.sort(q_ref, -1)[:, -2:]
        clear = top2[:, 1] - top2[:, 0] > 1e-4  # Near-ties may pick either twist.
        assert clear.mean() > 0.99
        np.testing.assert_array_equal(out[clear], ref[clear])
    else:
        np.testing.assert_allclose(out, ref, rtol=0, atol=TOL)
        assert np.abs(ref).max() > 0.5  # The comparison is not between near-zero outputs.

    ort = pytest.importorskip("onnxruntime")
    onnx_path, _ = export.write_onnx(ex, str(tmp_path / "policy.onnx"))
    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    assert json.loads(sess.get_modelmeta().custom_metadata_map["otd3_jax"]) == meta
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"obs": obs})))
    if ex.metadata["algo"] == "dqn":
        np.testing.assert_allclose(got["q_values"], q_ref, rtol=TOL, atol=TOL)
        np.testing.assert_array_equal(got["action"][clear], ref[clear])
    else:
        np.testing.assert_allclose(got["action"], ref, rtol=0, atol=TOL)


def test_jax2onnx_engine_equals_the_jax_policy(observations, tmp_path):
    pytest.importorskip("jax2onnx")  # Optional: not installable beside orbax-checkpoint >= 0.12 (docs/deploy.md).
    ort = pytest.importorskip("onnxruntime")
    ex = export.load(os.path.join(PRETRAINED, "otd3-path-mix"), 1)
    obs = observations
    path, _ = export.write_onnx(ex, str(tmp_path / "j.onnx"), engine="jax2onnx")
    sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    got = sess.run(None, {sess.get_inputs()[0].name: obs})[0]
    np.testing.assert_allclose(got, np.asarray(ex.policy(ex.params, obs)), rtol=0, atol=TOL)


BLOCKER = """
import sys
for name in ("jax", "jaxlib", "flax", "optax", "brax", "otd3_jax"):
    sys.modules[name] = None  # `import jax` now raises ImportError.
try:
    import jax  # noqa: F401
    raise SystemExit("jax was importable")
except ImportError:
    pass
sys.path.insert(0, sys.argv[1])
import otd3_runtime
sys.exit(otd3_runtime.main(sys.argv[2:]))
"""


@pytest.mark.slow  # Default-suite budget (issue 17): a subprocess; -m slow runs it.
def test_numpy_runtime_runs_without_jax(observations, tmp_path):
    ex = export.load(os.path.join(PRETRAINED, "otd3-path-mid"), 2)
    npz, _, _ = export.write_numpy(ex, str(tmp_path / "mid.npz"))
    obs = observations
    np.save(tmp_path / "obs.npy", obs)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "-c", BLOCKER, str(tmp_path), npz, str(tmp_path / "obs.npy"),
                          str(tmp_path / "act.npy")], cwd=str(tmp_path), env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    np.testing.assert_allclose(np.load(tmp_path / "act.npy"), np.asarray(ex.policy(ex.params, obs)), rtol=0, atol=TOL)


@pytest.mark.slow  # Default-suite budget (issue 17): an env program of its own; -m slow runs it.
def test_runtime_observation_and_command_match_the_env(rollout, tmp_path):
    """`Policy.observation` from the state's physical quantities equals the env's observation, and
    `Policy.command` equals `kinematics.execute`."""
    _, st, env = rollout
    ex = export.load(os.path.join(PRETRAINED, "otd3-path-mix"), 0)
    export.write_numpy(ex, str(tmp_path / "p.npz"))
    pol = _runtime(str(tmp_path)).Policy.load(str(tmp_path / "p.npz"))
    es = jax.device_get(st.pipeline_state)
    aim, length = jax.device_get(jax.vmap(lambda s: planner.waypoint(s.path_field, s.scene, s.pose[:2], s.goal,
                                                                    env.params))(st.pipeline_state))
    obs = np.asarray(st.obs)
    for i in range(obs.shape[0]):
        built = pol.observation(position=es.pose[i, :2], heading=es.pose[i, 2], velocity=es.twist[i, :2],
                                omega=es.twist[i, 2], wheels=es.wheel_speeds[i], ranges=es.lidar[i], goal=es.goal[i],
                                collided=bool(es.collided[i]), waypoint=aim[i], path_length=length[i])
        np.testing.assert_allclose(built, obs[i], rtol=0, atol=TOL)
    acts = np.random.default_rng(0).uniform(-1.5, 1.5, (64, 3)).astype(np.float32)
    body, wheels = jax.device_get(jax.vmap(lambda a: kinematics.execute(a, env.params))(jnp.asarray(acts)))
    got_body, got_wheels = pol.command(acts)
    np.testing.assert_allclose(got_body, body, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got_wheels, wheels, rtol=1e-5, atol=1e-5)


SCAN_FILE = os.path.join(ROOT, "tests", "golden", "scan_filter_rollout.npz")
SCAN_POLICY = ("otd3-plus", ("env.safety_source=scan",))  # Trained with the oracle filter, run with the scan's.


def make_scan_rollout(copies: int = 12, steps: int = 60) -> dict:
    """pretrained/otd3-plus (seed 0) in eval-3 with env.safety_source=scan: per step and copy the observation,
    the filter's inputs (scan, previous scan, their poses) and the twist the env executed (the JAX stack)."""
    from otd3_jax.env import safety

    params, cfg, policy = load_policy(os.path.join(PRETRAINED, SCAN_POLICY[0]))
    cfg = C.validate(C.merge_overrides(cfg, list(SCAN_POLICY[1])))
    p0 = jax.tree.map(lambda x: x[0], params)
    env = E.make("eval-3", share_with=("eval-3",), **C.env_kwargs(cfg))
    p = env.params

    def executed(es, action):  # What the env's step executes for `action`, filter included.
        return env._filter(es, *kinematics.execute(action, p))[:3]

    @jax.jit
    def step(st):
        action = policy(p0, st.obs)
        es = st.pipeline_state
        body, _, over = jax.vmap(executed)(es, action)
        rec = dict(obs=st.obs, ranges=es.lidar, prev_ranges=es.scan_prev, pose=es.pose, prev_pose=es.pose_prev,
                   body=body, overridden=over)
        return env.step_batch(st, action), rec

    assert safety.sectors(p) == 40
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(11), copies))
    recs = []
    for _ in range(steps):
        st, rec = step(st)
        recs.append(jax.device_get(rec))
    return {k: np.concatenate([r[k] for r in recs]) for k in recs[0]}


@pytest.fixture(scope="module")
def scan_rollout():
    """The committed `make_scan_rollout` (720 rows)."""
    with np.load(SCAN_FILE, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def test_exported_stack_with_the_scan_filter_equals_the_jax_stack(scan_rollout, tmp_path):
    """The NumPy runner's observation -> action -> Policy.command(ranges, pose) executes, within 1e-5,
    the twist the env executed on a recorded otd3-plus rollout with the scan filter (720 steps, some of
    them overridden); and the committed twists are what the JAX filter gives for the recorded inputs."""
    from otd3_jax.env import safety

    r = scan_rollout
    ex = export.load(os.path.join(PRETRAINED, SCAN_POLICY[0]), 0, SCAN_POLICY[1])
    npz, _, _ = export.write_numpy(ex, str(tmp_path / "plus.npz"))
    pol = _runtime(str(tmp_path)).Policy.load(npz)
    assert pol.metadata["env"]["safety_source"] == "scan" and pol.metadata["env"]["safety_fallback"] == "evade"
    p = export.env_params(C.validate(C.merge_overrides(policy_config(os.path.join(PRETRAINED, SCAN_POLICY[0])),
                                                       list(SCAN_POLICY[1]))))
    jax_body = jax.jit(jax.vmap(lambda a, rg, pr, q, qp: safety.scan_filter(rg, pr, q, qp, *kinematics.execute(a, p),
                                                                            p)[0]))(
        jnp.asarray(np.asarray(ex.policy(ex.params, r["obs"]))), r["ranges"], r["prev_ranges"], r["pose"], r["prev_pose"])
    np.testing.assert_allclose(np.asarray(jax_body), r["body"], rtol=0, atol=1e-6)
    got, over = [], []
    for i in range(r["obs"].shape[0]):
        body, _ = pol.command(pol(r["obs"][i]), ranges=r["ranges"][i], pose=r["pose"][i],
                              prev_ranges=r["prev_ranges"][i], prev_pose=r["prev_pose"][i])
        got.append(body)
        over.append(pol.last_overridden)
    np.testing.assert_allclose(np.asarray(got), r["body"], rtol=0, atol=TOL)
    np.testing.assert_array_equal(np.asarray(over), r["overridden"])
    assert 10 <= r["overridden"].sum() <= 0.5 * len(over)  # The filter acted, and not everywhere.
    # Stateful use (the robot's loop): the runner keeps the previous scan itself.
    pol.reset_filter()
    first, _ = pol.command(pol(r["obs"][0]), ranges=r["ranges"][0], pose=r["pose"][0])
    np.testing.assert_allclose(first, r["body"][0], atol=TOL)
    with pytest.raises(ValueError, match="pass ranges="):
        pol.command(pol(r["obs"][0]))
    with pytest.raises(ValueError, match="prev_ranges was passed without prev_pose"):
        pol.command(pol(r["obs"][0]), ranges=r["ranges"][0], pose=r["pose"][0], prev_ranges=r["prev_ranges"][0])
    with pytest.raises(ValueError, match="prev_pose was passed without prev_ranges"):
        pol.command(pol(r["obs"][0]), ranges=r["ranges"][0], pose=r["pose"][0], prev_pose=r["prev_pose"][0])
    with pytest.raises(ValueError, match=r"prev_pose must be \(x, y, heading\), shape \(3,\); got shape \(2,\)"):
        pol.command(pol(r["obs"][0]), ranges=r["ranges"][0], pose=r["pose"][0], prev_ranges=r["prev_ranges"][0],
                    prev_pose=r["prev_pose"][0][:2])
    with pytest.raises(ValueError, match="prev_ranges must be one scan of shape"):
        pol.command(pol(r["obs"][0]), ranges=r["ranges"][0], pose=r["pose"][0], prev_ranges=r["prev_ranges"][:2],
                    prev_pose=r["prev_pose"][0])


@pytest.mark.parametrize("centroid,occluded", [(False, False), (True, False), (True, True)])
def test_exported_scan_filter_equals_the_jax_filter_with_realistic_sensors(centroid, occluded, scan_rollout, tmp_path):
    """With env.sensors=realistic (range-noise deadband, second-nearest sector ranges; with and without
    env.scan_centroid_deadband and env.scan_occluded_segments) the NumPy filter gives the JAX filter's
    twist within 1e-5 on the recorded inputs read through the realistic sensor model (noise, dropped and
    spurious beams), and overrides exactly where it does."""
    from otd3_jax.env import safety, sensors

    overrides = ("env.safety_source=scan", "env.sensors=realistic",
                 f"env.scan_centroid_deadband={str(centroid).lower()}",
                 f"env.scan_occluded_segments={str(occluded).lower()}")
    r = scan_rollout
    ex = export.load(os.path.join(PRETRAINED, SCAN_POLICY[0]), 0, overrides)
    npz, _, _ = export.write_numpy(ex, str(tmp_path / "plus.npz"))
    pol = _runtime(str(tmp_path)).Policy.load(npz)
    assert pol.metadata["env"]["scan_filter"]["range_noise"] == [sensors.RANGE_STD, sensors.RANGE_REL]
    assert pol.metadata["env"]["scan_filter"]["segment"]["centroid_noise"] is centroid
    assert pol.metadata["env"]["scan_filter"]["segment"]["occluded"] is occluded
    p = export.env_params(C.validate(C.merge_overrides(policy_config(os.path.join(PRETRAINED, SCAN_POLICY[0])),
                                                       list(overrides))))
    levels = jnp.asarray(sensors.NOMINAL)
    m = len(r["ranges"])

    def read(x, k):
        return jax.vmap(lambda rg, s: sensors.corrupt_scan(rg, s, levels, p.max_range))(
            jnp.asarray(x), jnp.arange(m, dtype=jnp.uint32) + k)

    ranges, prev = np.asarray(read(r["ranges"], 0)), np.asarray(read(r["prev_ranges"], 7919))
    acts = np.asarray(ex.policy(ex.params, r["obs"]))
    jax_body, _, jax_over, _ = jax.device_get(jax.jit(jax.vmap(
        lambda a, rg, pr, q, qp: safety.scan_filter(rg, pr, q, qp, *kinematics.execute(a, p), p)))(
        jnp.asarray(acts), ranges, prev, r["pose"], r["prev_pose"]))
    got, over = [], []
    for i in range(m):
        body, _ = pol.command(acts[i], ranges=ranges[i], pose=r["pose"][i], prev_ranges=prev[i],
                              prev_pose=r["prev_pose"][i])
        got.append(body)
        over.append(pol.last_overridden)
    # Rows where two evade candidates tie to float32 rounding (opposite diagonals, clearances within
    # 1e-5: float64 may pick the other) are left out of the twist comparison; they must be rare.
    def tie(a, rg, pr, q, qp):
        cands = safety.candidate_twists(*kinematics.execute(a, p), p)
        _, steps, clear = safety.scan_clearance(rg, pr, q, qp, jnp.stack([b for b, _ in cands]), p)
        top = jnp.sort(jnp.where(steps == jnp.max(steps), clear, -1e6))
        return jax.lax.abs(top[-1] - top[-2]) < 1e-5

    # So are rows where the previous scan's sectors differ: a return moved into the current frame on a
    # sector boundary (a beam every 9 degrees, when the robot stood) is pooled by float32 or float64
    # rounding into one sector or the next, and the range rates differ.
    def before(pr, q, qp):
        return safety.previous_in_frame(safety.bridged(pr, p)[0], qp, q, p)

    filt = _runtime(str(tmp_path)).ScanFilter(pol.metadata)
    numpy_before = np.stack([filt._previous_in_frame(filt.bridged(prev[i].astype(np.float64))[0],
                                                     r["prev_pose"][i].astype(np.float64),
                                                     r["pose"][i].astype(np.float64)) for i in range(m)])
    sector_ties = np.abs(np.asarray(jax.jit(jax.vmap(before))(prev, r["pose"], r["prev_pose"])) - numpy_before).max(
        axis=(1, 2)) > 1e-4
    ties = np.asarray(jax.jit(jax.vmap(tie))(jnp.asarray(acts), ranges, prev, r["pose"], r["prev_pose"])) & jax_over
    ties |= sector_ties
    assert ties.sum() <= 4
    np.testing.assert_allclose(np.asarray(got)[~ties], jax_body[~ties], rtol=0, atol=TOL)
    np.testing.assert_array_equal(np.asarray(over)[~sector_ties], jax_over[~sector_ties])
    assert 0 < jax_over.sum() < m  # The filter acted, and not everywhere.
    if occluded:  # The option reaches these inputs: it associates returns the default leaves standing.
        def tracked(q_):
            return int(jax.jit(jax.vmap(lambda rg, pr, q, qp: safety.segment_motion(rg, pr, q, qp, q_)[1]))(
                ranges, prev, r["pose"], r["prev_pose"]).sum())
        assert tracked(p) > tracked(dataclasses.replace(p, scan_occluded_segments=False))


@pytest.mark.slow  # Default-suite budget (issue 17): an env program of its own; -m slow runs it.
def test_committed_scan_rollout_is_the_rollouts(scan_rollout):
    fresh = make_scan_rollout()
    copies, steps = 12, 8  # Rows are step-major: row t * copies + c.
    # To float rounding, per copy up to the step where it parts: on another CPU family (XLA vectorises
    # for each ISA) a copy may part once a rounding difference flips a discrete choice (an AMD EPYC:
    # copy 7 at step 7, by 0.07 in three observation entries). Every copy must agree over the first half
    # of the steps and three quarters of the copies over all of them; a change to the code parts at once.
    agree = np.ones((steps, copies), bool)
    for k in ("obs", "ranges", "prev_ranges", "pose", "prev_pose", "body"):
        a, b = scan_rollout[k][:steps * copies], fresh[k][:steps * copies]
        agree &= (np.abs(a - b) <= 1e-4).reshape(steps, copies, -1).all(axis=-1)
    kept = np.cumsum(~agree, axis=0) == 0  # (steps, copies): the copy has not parted yet.
    assert kept[: steps // 2].all() and kept[-1].sum() >= 3 * copies // 4, (
        f"the committed scan rollout parted from today's code: steps agreeing per copy {kept.sum(axis=0)}")


@pytest.mark.parametrize("args,message", [
    ([], "run_dir= is required"),
    (["run_dir=/no/such/dir", "format=onnx"], "run_dir='/no/such/dir' does not exist"),
    (["run_dir=pretrained/otd3", "format=tflite"], "format='tflite' is invalid: must be one of ('onnx', 'numpy')"),
    (["run_dir=pretrained/otd3"], "format='' is invalid: must be one of ('onnx', 'numpy')"),
    (["run_dir=pretrained/otd3", "format=onnx", "engine=tf"], "engine='tf' is invalid: must be one of ('onnx', 'jax2onnx')"),
    (["run_dir=pretrained/otd3", "format=numpy", "colour=red"], "colour"),
    (["run_dir=pretrained/otd3", "format=numpy", "seed_index=3"], "seed_index=3 is invalid"),
    (["run_dir=tests", "format=numpy"], "holds no policy"),
])
def test_bad_arguments_exit_2_with_a_clear_error(args, message, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert export_cmd.main(args) == 2
    assert message in capsys.readouterr().err


def test_command_line_exit_status(tmp_path):
    res = subprocess.run([sys.executable, "-m", "experiments.export", "run_dir=pretrained/otd3", "format=tflite"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": ROOT})
    assert res.returncode == 2
    assert "format='tflite' is invalid: must be one of ('onnx', 'numpy')" in res.stderr


if __name__ == "__main__":
    if sys.argv[1:] not in (["--write"], ["--write-scan"]):
        sys.exit(f"usage: python {sys.argv[0]} --write | --write-scan   (regenerates {OBS_FILE} | {SCAN_FILE})")
    if sys.argv[1] == "--write-scan":
        rec = make_scan_rollout()
        np.savez_compressed(SCAN_FILE, **rec)
        print(f"{SCAN_FILE}: {rec['obs'].shape[0]} rows, {int(rec['overridden'].sum())} overridden")
        sys.exit(0)
    obs = make_rollout()[0]
    np.savez_compressed(OBS_FILE, obs=obs)
    print(f"{OBS_FILE}: {obs.shape} {obs.dtype}")


@pytest.mark.slow  # Default-suite budget: a realistic env's reset and step compiled; -m slow runs it.
def test_runtime_observes_the_pending_action(tmp_path):
    """env.observe_pending=true (realistic sensors): the env's observation holds the action commanded at
    the last step, and `Policy.observation(pending=...)` builds the same vector; the exported actor on
    it equals the JAX actor; without `pending` the runtime refuses with a clear error."""
    cfg = policy_config(os.path.join(PRETRAINED, "otd3-field"))
    cfg = C.validate(C.merge_overrides(cfg, ["num_seeds=1", "env.observe_pending=true", "env.sensor_randomize=false"]))
    env = E.make("eval-2", share_with=("eval-2",), **C.env_kwargs(cfg))
    lay = env.layout
    assert lay.pending.stop - lay.pending.start == 3 and lay.goal_block.start == lay.pending.stop
    actor = Actor(tuple(cfg.learner.hidden), 3)
    params = {"actor": actor.init(jax.random.PRNGKey(0), jnp.zeros((1, lay.size)))}
    run = tmp_path / "run"
    save_policy(str(run), params, cfg)
    acts = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (4, 3)), jnp.float32)
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(2), 4))
    st = jax.jit(env.step_batch)(st, acts)
    es = jax.device_get(st.pipeline_state)
    np.testing.assert_array_equal(np.asarray(st.obs)[:, lay.pending], np.asarray(acts))
    ex = export.load(str(run), 0)
    export.write_numpy(ex, str(tmp_path / "p.npz"))
    pol = _runtime(str(tmp_path)).Policy.load(str(tmp_path / "p.npz"))
    aim, length = jax.device_get(jax.vmap(lambda s: planner.waypoint(s.path_field, s.scene, s.pose[:2], s.goal,
                                                                    env.params))(st.pipeline_state))
    hist = np.asarray(es.lidar_hist)
    for i in range(4):
        kw = dict(position=es.pose[i, :2], heading=es.pose[i, 2], velocity=es.twist[i, :2], omega=es.twist[i, 2],
                  wheels=es.wheel_speeds[i], ranges=es.lidar[i], goal=es.goal[i], collided=bool(es.collided[i]),
                  history=hist[i], waypoint=aim[i], path_length=length[i])
        built = pol.observation(**kw, pending=es.pending[i])
        np.testing.assert_allclose(built, np.asarray(st.obs)[i], rtol=0, atol=TOL)
        np.testing.assert_allclose(pol(built), np.asarray(actor.apply(params["actor"], jnp.asarray(built))),
                                   rtol=0, atol=TOL)
        with pytest.raises(ValueError, match="pending action"):
            pol.observation(**kw)
        with pytest.raises(ValueError, match="pending has 2 values: .* has 3"):
            pol.observation(**kw, pending=np.zeros(2))


@pytest.mark.slow
@pytest.mark.parametrize("after_pending", [False, True])
def test_runtime_observes_the_scan_filters_escapes(tmp_path, after_pending):
    """env.observe_escape=true: `Policy.observation` builds the escapes from the scan and the previous
    one (NumPy `ScanFilter.escape_features`) as the env does, within 1e-5, over a few steps of a
    crowded scenario with realistic sensors; with env.escape_after_pending=true, from where the pending
    action (passed as `pending`) takes the robot."""
    cfg = policy_config(os.path.join(PRETRAINED, "otd3-field"))
    cfg = C.validate(C.merge_overrides(cfg, ["num_seeds=1", "env.observe_escape=true", "env.sensor_randomize=false",
                                             f"env.escape_after_pending={str(after_pending).lower()}"]))
    env = E.make("eval-3", share_with=("eval-3",), **C.env_kwargs(cfg))
    lay = env.layout
    actor = Actor(tuple(cfg.learner.hidden), 3)
    run = tmp_path / "run"
    save_policy(str(run), {"actor": actor.init(jax.random.PRNGKey(0), jnp.zeros((1, lay.size)))}, cfg)
    ex = export.load(str(run), 0)
    export.write_numpy(ex, str(tmp_path / "p.npz"))
    pol = _runtime(str(tmp_path)).Policy.load(str(tmp_path / "p.npz"))
    assert [e["name"] for e in ex.metadata["observation"]["entries"]][lay.escape][:2] == [
        "zero_clear_share", "escape_0deg_clear_share"]
    step = jax.jit(env.step_batch)
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 4))
    rng = np.random.default_rng(2)
    for _ in range(3):
        st = step(st, jnp.asarray(rng.uniform(-1, 1, (4, 3)), jnp.float32))
        es = jax.device_get(st.pipeline_state)
        aim, length = jax.device_get(jax.vmap(lambda s: planner.waypoint(s.path_field, s.scene, s.pose[:2], s.goal,
                                                                        env.params))(st.pipeline_state))
        for i in range(len(es.pose)):  # A collided row's obs is its respawned state's, from that state's pair.
            built = pol.observation(position=es.pose[i, :2], heading=es.pose[i, 2], velocity=es.twist[i, :2],
                                    omega=es.twist[i, 2], wheels=es.wheel_speeds[i], ranges=es.lidar[i],
                                    goal=es.goal[i], history=np.asarray(es.lidar_hist)[i], waypoint=aim[i],
                                    path_length=length[i], prev_ranges=es.scan_prev[i], prev_pose=es.pose_prev[i],
                                    pending=es.pending[i] if after_pending else None)
            np.testing.assert_allclose(built, np.asarray(st.obs)[i], rtol=0, atol=TOL)
    if after_pending:  # The escapes depend on the pending action, which must be given.
        kw = dict(position=es.pose[0, :2], heading=es.pose[0, 2], velocity=es.twist[0, :2], omega=es.twist[0, 2],
                  wheels=es.wheel_speeds[0], ranges=es.lidar[0], goal=es.goal[0], history=np.asarray(es.lidar_hist)[0],
                  waypoint=aim[0], path_length=length[0], prev_ranges=es.scan_prev[0], prev_pose=es.pose_prev[0])
        still = pol.observation(**kw, pending=np.zeros(3))
        assert np.abs(still[lay.escape] - np.asarray(st.obs)[0][lay.escape]).max() > 1e-3
        with pytest.raises(ValueError, match="pending"):
            pol.observation(**kw)
