"""Kinematics (docs/method.md §1 eqs. 16-17, D1): the paper's F, its inverse, saturation, action modes, integration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax.env import kinematics
from otd3_jax.env.types import EnvParams

P = EnvParams()
UNI = EnvParams(action_mode="unicycle")


@pytest.mark.parametrize("r,L,f", [(0.05, 0.15, 1.0), (0.03, 0.2, 2.5), (0.1, 0.08, 0.5)])
def test_forward_matrix_is_exact_inverse_of_wheel_ik(r, L, f):
    F = kinematics.forward_matrix(r, L, f)
    J = kinematics.inverse_matrix(r, L, f)
    np.testing.assert_allclose(F @ J, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(J @ F, np.eye(3), atol=1e-12)


def test_forward_matrix_is_the_papers_F():
    r, L, f = 0.05, 0.15, 1.0
    s3 = np.sqrt(3.0)
    paper = f * np.array([[-r / s3, 0, r / s3], [r / 3, -2 * r / 3, r / 3], [r / (3 * L)] * 3])
    np.testing.assert_allclose(kinematics.forward_matrix(r, L, f), paper, rtol=1e-12)
    # The inverse is the usual omni-wheel IK with wheels at 60, 180, 300 degrees.
    a = np.deg2rad([60.0, 180.0, 300.0])
    twist = np.array([0.3, -0.2, 0.7])
    ik = (-np.sin(a) * twist[0] + np.cos(a) * twist[1] + L * twist[2]) / (r * f)
    np.testing.assert_allclose(kinematics.inverse_matrix(r, L, f) @ twist, ik, rtol=1e-12)


def test_jax_ik_fk_roundtrip():
    twists = jax.random.uniform(jax.random.PRNGKey(0), (64, 3), minval=-1.0, maxval=1.0)
    back = kinematics.forward_kinematics(kinematics.inverse_kinematics(twists, P), P)
    np.testing.assert_allclose(back, twists, atol=1e-5)


def test_pure_forward_command_gives_opposite_outer_wheels():
    body, wheels = kinematics.execute(jnp.array([1.0, 0.0, 0.0]), P)
    # +x points between wheels 1 and 3: they turn at equal and opposite speeds, wheel 2 idles.
    expected = np.sin(np.deg2rad(60.0)) * P.v_max / P.wheel_radius
    np.testing.assert_allclose(wheels, [-expected, 0.0, expected], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(body, [P.v_max, 0.0, 0.0], atol=1e-5)


def test_pure_rotation_turns_all_wheels_equally():
    body, wheels = kinematics.execute(jnp.array([0.0, 0.0, 1.0]), P)
    np.testing.assert_allclose(wheels, np.full(3, P.wheel_base * P.omega_max / P.wheel_radius), rtol=1e-5)
    np.testing.assert_allclose(body, [0.0, 0.0, P.omega_max], atol=1e-5)


@pytest.mark.parametrize("action,twist", [
    ([1.0, 0.0, 0.0], [0.5, 0.0, 0.0]),
    ([-1.0, 0.0, 0.0], [-0.5, 0.0, 0.0]),
    ([0.0, 1.0, 0.0], [0.0, 0.5, 0.0]),
    ([0.0, -1.0, 0.0], [0.0, -0.5, 0.0]),
    ([0.0, 0.0, -1.0], [0.0, 0.0, -2.0]),
])
def test_each_pure_command_of_the_action_box_is_feasible(action, twist):
    """wheel_limit's contract: pure commands execute unsaturated; only mixed commands saturate."""
    body, wheels = kinematics.execute(jnp.array(action), P)
    np.testing.assert_allclose(body, twist, atol=1e-5)
    assert float(jnp.max(jnp.abs(wheels))) <= kinematics.wheel_limit(P) * (1 + 1e-6)


def test_saturation_keeps_direction_and_respects_limit():
    limit = kinematics.wheel_limit(P)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (512, 3), minval=-1.0, maxval=1.0)
    actions = jnp.concatenate([actions, jnp.array([[1.0, 1.0, 1.0], [1.0, -1.0, 1.0], [-1.0, 1.0, -1.0]])])
    body, wheels = jax.vmap(lambda a: kinematics.execute(a, P))(actions)
    commanded = actions * jnp.array([P.v_max, P.v_max, P.omega_max])
    peak = np.abs(np.asarray(wheels)).max(-1)
    assert peak.max() <= limit * (1 + 1e-5)
    # Executed = k * commanded with 0 < k <= 1 (same direction in twist space).
    k = np.sum(np.asarray(body) * np.asarray(commanded), -1) / np.sum(np.asarray(commanded) ** 2, -1)
    np.testing.assert_allclose(np.asarray(body), k[:, None] * np.asarray(commanded), atol=1e-5)
    assert np.all(k > 0) and np.all(k <= 1 + 1e-5)
    saturated = k < 1 - 1e-4
    assert saturated.sum() > 50, "the test must exercise saturation"
    # A saturated command runs its fastest wheel exactly at the limit; an unsaturated one is unchanged.
    np.testing.assert_allclose(peak[saturated], limit, rtol=1e-5)
    unsat_ik = np.abs(np.asarray(commanded) @ kinematics.inverse_matrix(P.wheel_radius, P.wheel_base).T).max(-1)
    assert np.all(unsat_ik[~saturated] <= limit * (1 + 1e-4))
    assert np.all(unsat_ik[saturated] > limit)
    # The corner (1, 1, 1) must saturate.
    assert k[512] < 1


def test_actions_are_clipped():
    body_big, _ = kinematics.execute(jnp.array([5.0, 0.0, 0.0]), P)
    body_one, _ = kinematics.execute(jnp.array([1.0, 0.0, 0.0]), P)
    np.testing.assert_allclose(body_big, body_one)


def test_unicycle_mode_has_no_lateral_velocity():
    assert UNI.action_size == 2 and P.action_size == 3
    actions = jax.random.uniform(jax.random.PRNGKey(2), (256, 2), minval=-1.0, maxval=1.0)
    body, wheels = jax.vmap(lambda a: kinematics.execute(a, UNI))(actions)
    np.testing.assert_allclose(body[:, 1], 0.0, atol=1e-6)
    assert np.abs(np.asarray(wheels)).max() <= kinematics.wheel_limit(UNI) * (1 + 1e-5)
    body, _ = kinematics.execute(jnp.array([1.0, 0.0]), UNI)
    np.testing.assert_allclose(body, [UNI.v_max, 0.0, 0.0], atol=1e-5)
    body, _ = kinematics.execute(jnp.array([0.0, -1.0]), UNI)
    np.testing.assert_allclose(body, [0.0, 0.0, -UNI.omega_max], atol=1e-5)


def test_body_to_world_rotates_by_heading():
    w = kinematics.body_to_world(jnp.array([1.0, 0.0, 0.3]), jnp.float32(np.pi / 2))
    np.testing.assert_allclose(w, [0.0, 1.0, 0.3], atol=1e-6)
    w = kinematics.body_to_world(jnp.array([0.0, 1.0, 0.0]), jnp.float32(np.pi / 2))
    np.testing.assert_allclose(w, [-1.0, 0.0, 0.0], atol=1e-6)


def test_integrate_translation_and_rotation():
    pose = jnp.array([1.0, 2.0, np.pi / 2])
    out = kinematics.integrate(pose, jnp.array([0.4, 0.1, 0.0]), 0.5)
    # Body (0.4, 0.1) at heading 90 degrees is world (-0.1, 0.4).
    np.testing.assert_allclose(out, [1.0 - 0.05, 2.0 + 0.2, np.pi / 2], atol=1e-6)
    out = kinematics.integrate(jnp.array([1.0, 2.0, 3.0]), jnp.array([0.0, 0.0, 1.0]), 0.5)
    np.testing.assert_allclose(out[:2], [1.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(out[2], 3.5 - 2 * np.pi, atol=1e-6)  # Wrapped into [-pi, pi).


def test_integrate_arc_matches_fine_euler_and_half_circle():
    # Half a circle of radius v/w: ends 2v/w to the robot's left, facing backwards.
    v, w = 0.5, 2.0
    out = kinematics.integrate(jnp.array([0.0, 0.0, 0.0]), jnp.array([v, 0.0, w]), np.pi / w)
    np.testing.assert_allclose(out[:2], [0.0, 2 * v / w], atol=1e-5)
    assert abs(abs(float(out[2])) - np.pi) < 1e-5
    # General twist against fine Euler integration in float64.
    twist, pose0, dt = np.array([0.3, -0.2, 1.3]), np.array([0.5, -1.0, 0.7]), 0.8
    x = pose0.copy()
    n = 20000
    for _ in range(n):
        c, s = np.cos(x[2]), np.sin(x[2])
        x = x + dt / n * np.array([c * twist[0] - s * twist[1], s * twist[0] + c * twist[1], twist[2]])
    out = kinematics.integrate(jnp.asarray(pose0, jnp.float32), jnp.asarray(twist, jnp.float32), dt)
    np.testing.assert_allclose(out, x, atol=1e-4)


def test_wrap_angle_range():
    a = jnp.linspace(-20.0, 20.0, 1001)
    w = np.asarray(kinematics.wrap_angle(a))
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(np.asarray(a)), atol=1e-5)
    np.testing.assert_allclose(np.sin(w), np.sin(np.asarray(a)), atol=1e-5)


def test_execute_and_integrate_under_jit_vmap():
    actions = jax.random.uniform(jax.random.PRNGKey(3), (8, 3), minval=-1.0, maxval=1.0)
    body, wheels = jax.jit(jax.vmap(lambda a: kinematics.execute(a, P)))(actions)
    assert body.shape == (8, 3) and wheels.shape == (8, 3)
    for i in range(8):
        b, wh = kinematics.execute(actions[i], P)
        np.testing.assert_allclose(body[i], b, atol=1e-6)
        np.testing.assert_allclose(wheels[i], wh, atol=1e-5)
    poses = jax.random.uniform(jax.random.PRNGKey(4), (8, 3), minval=-2.0, maxval=2.0)
    dts = jnp.linspace(0.05, 0.5, 8)
    out = jax.jit(jax.vmap(kinematics.integrate))(poses, body, dts)
    assert out.shape == (8, 3)
    for i in range(8):
        np.testing.assert_allclose(out[i], kinematics.integrate(poses[i], body[i], dts[i]), atol=1e-5)
