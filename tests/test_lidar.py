"""Lidar (docs/method.md D8): analytic cases, beam convention, occlusion, pedestrians, noise, and a brute-force reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from otd3_jax.env import lidar
from otd3_jax.env.scene import arena_walls, make_scene
from otd3_jax.env.types import Pedestrians

# One compiled scan per (num_beams, max_range, noise) reused by every test: scenes share one padded shape.
SCAN = jax.jit(lidar.scan, static_argnames=("num_beams", "max_range", "ped_radius", "noise_std"))
MAX_SEG, MAX_CIRC, MAX_PEDS = 8, 4, 3
BIG_BOX = [(-10.0, -10.0, 10.0, -10.0), (10.0, -10.0, 10.0, 10.0), (10.0, 10.0, -10.0, 10.0), (-10.0, 10.0, -10.0, -10.0)]


def scene(circles=(), segments=()):
    return make_scene(circles=circles, segments=segments, bounds=(-10.0, -10.0, 10.0, 10.0),
                      max_circles=MAX_CIRC, max_segments=MAX_SEG)


def peds(pos, mask=None):
    mask = np.arange(MAX_PEDS) < len(pos) if mask is None else np.asarray(mask)
    pos = np.pad(np.asarray(pos, np.float32).reshape(-1, 2), ((0, MAX_PEDS - len(pos)), (0, 0)))
    z = jnp.zeros(MAX_PEDS)
    return Pedestrians(pos=jnp.asarray(pos), vel=jnp.zeros((MAX_PEDS, 2)), waypoint=jnp.asarray(pos), pref_speed=z,
                       timer=z, mask=jnp.asarray(mask))


def run(sc, pos, heading=0.0, n=360, max_range=10.0, **kw):
    return np.asarray(SCAN(sc, jnp.asarray(pos, jnp.float32), jnp.float32(heading), num_beams=n, max_range=max_range, **kw))


def np_raycast(segs, circles, pos, angles, max_range):
    """Independent float64 ray caster: first hit along each world angle (A,)."""
    d = np.stack([np.cos(angles), np.sin(angles)], -1)  # (A, 2)
    best = np.full(len(angles), np.inf)
    for x0, y0, x1, y1 in segs:
        q = np.array([x0, y0]) - pos
        e = np.array([x1 - x0, y1 - y0])
        den = d[:, 0] * e[1] - d[:, 1] * e[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (q[0] * e[1] - q[1] * e[0]) / den
            u = (q[0] * d[:, 1] - q[1] * d[:, 0]) / den
        ok = (np.abs(den) > 1e-12) & (t >= 0) & (u >= 0) & (u <= 1)
        best = np.where(ok, np.minimum(best, t), best)
    for cx, cy, r in circles:
        c = np.array([cx, cy]) - pos
        b = d @ c
        disc = b * b - (c @ c - r * r)
        t = b - np.sqrt(np.maximum(disc, 0))
        ok = (disc >= 0) & (b > 0)
        best = np.where(ok, np.minimum(best, t), best)
    return np.minimum(best, max_range)


def test_beam_angles_convention():
    a = lidar.beam_angles(8)
    np.testing.assert_allclose(a, np.arange(8) * np.pi / 4)
    assert a[-1] < 2 * np.pi  # No duplicated endpoint.


def test_walls_at_known_distance():
    box = scene(segments=arena_walls(4.0, 4.0))
    r = run(box, (1.0, 1.0), 0.0, n=360, max_range=10.0)
    assert r.shape == (360,) and r.dtype == np.float32
    np.testing.assert_allclose(r[[0, 90, 180, 270]], [3.0, 3.0, 1.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(r[45], 3.0 * np.sqrt(2.0), atol=1e-4)  # Into the far corner.
    np.testing.assert_allclose(r[225], np.sqrt(2.0), atol=1e-4)
    # With range 3.5 the far corner is out of range.
    r = run(box, (1.0, 1.0), 0.0, n=360, max_range=3.5)
    np.testing.assert_allclose(r[[0, 90, 180, 270]], [3.0, 3.0, 1.0, 1.0], atol=1e-5)
    assert r[45] == np.float32(3.5)


@pytest.mark.parametrize("heading", [0.0, 0.3, -2.0, np.pi])
def test_walls_all_beams_against_analytic_box(heading):
    n = 72
    r = run(scene(segments=arena_walls(4.0, 4.0)), (1.0, 1.5), heading, n=n, max_range=10.0)
    ang = heading + 2 * np.pi * np.arange(n) / n
    c, s = np.cos(ang), np.sin(ang)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (4.0 - 1.0) / c, np.where(c < 0, -1.0 / c, np.inf))
        ty = np.where(s > 0, (4.0 - 1.5) / s, np.where(s < 0, -1.5 / s, np.inf))
    np.testing.assert_allclose(r, np.minimum(tx, ty), atol=1e-4)


def test_tangent_disc_and_disc_profile():
    # Beam 0 grazes a disc centred 0.5 m to its side: it hits at the tangent point, 2 m away.
    r = run(scene(circles=[(2.0, 0.5, 0.5)], segments=BIG_BOX), (0.0, 0.0), 0.0, n=360, max_range=5.0)
    assert r[0] == pytest.approx(2.0, abs=1e-4)
    assert r[1] < 2.0  # Beams at +1 degree cut through it, nearer.
    assert r[359] == np.float32(5.0)  # Beams on the other side miss it.
    # A disc 3 m ahead: every beam against the analytic chord distance.
    n = 720
    r = run(scene(circles=[(3.0, 0.0, 0.5)], segments=BIG_BOX), (0.0, 0.0), 0.0, n=n, max_range=5.0)
    a = 2 * np.pi * np.arange(n) / n
    inside = (np.cos(a) > 0) & (3.0 * np.abs(np.sin(a)) < 0.5 - 1e-4)
    outside = 3.0 * np.abs(np.sin(a)) > 0.5 + 1e-4
    expected = 3.0 * np.cos(a) - np.sqrt(np.maximum(0.25 - 9.0 * np.sin(a) ** 2, 0.0))
    np.testing.assert_allclose(r[inside], expected[inside], atol=1e-4)
    assert inside.sum() > 20
    assert np.all(r[outside] == np.float32(5.0))


def test_occlusion_nearer_object_hides_farther():
    # The farther disc is listed first: the result must not depend on order.
    r = run(scene(circles=[(3.0, 0.0, 0.5), (1.5, 0.0, 0.3)], segments=BIG_BOX), (0.0, 0.0), 0.0, max_range=5.0)
    assert r[0] == pytest.approx(1.2, abs=1e-5)
    # A wall in front of a disc, and a disc in front of a wall.
    r = run(scene(circles=[(3.0, 0.0, 0.5)], segments=[(1.0, -1.0, 1.0, 1.0)]), (0.0, 0.0), 0.0, max_range=5.0)
    assert r[0] == pytest.approx(1.0, abs=1e-5)
    r = run(scene(circles=[(1.5, 0.0, 0.3)], segments=[(2.5, -1.0, 2.5, 1.0)]), (0.0, 0.0), 0.0, max_range=5.0)
    assert r[0] == pytest.approx(1.2, abs=1e-5)


def test_beam_index_increases_counter_clockwise():
    n = 360
    sc = scene(circles=[(1.0, 3.0, 0.3)], segments=BIG_BOX)
    r = run(sc, (1.0, 1.0), 0.0, n=n, max_range=5.0)  # Disc at +90 degrees (left of the robot).
    assert r[n // 4] == pytest.approx(1.7, abs=1e-5)
    assert r[3 * n // 4] == np.float32(5.0)
    # Turn the robot by +90 degrees: the same disc is now straight ahead (beam 0) and beam 3N/4 is to its right.
    r = run(sc, (1.0, 1.0), np.pi / 2, n=n, max_range=5.0)
    assert r[0] == pytest.approx(1.7, abs=1e-5)
    assert r[n // 4] == np.float32(5.0)
    # Disc behind a robot heading 90 degrees: beam N/2.
    r = run(scene(circles=[(1.0, -1.0, 0.3)], segments=BIG_BOX), (1.0, 1.0), np.pi / 2, n=n, max_range=5.0)
    assert r[n // 2] == pytest.approx(1.7, abs=1e-5)


def test_max_range_where_nothing_is_hit():
    empty = scene()  # All geometry masked out.
    r = run(empty, (0.0, 0.0), 0.3, n=90, max_range=3.5)
    assert np.all(r == np.float32(3.5))
    # Geometry beyond the range is not seen either, and masked geometry is ignored.
    r = run(scene(circles=[(4.0, 0.0, 0.3)], segments=[(0.0, 5.0, 1.0, 5.0)]), (0.0, 0.0), 0.0, n=90, max_range=3.5)
    assert np.all(r == np.float32(3.5))


def test_segment_extent_and_behind_sensor():
    sc = scene(segments=[(2.0, -0.5, 2.0, 0.5)])
    r = run(sc, (0.0, 0.0), 0.0, n=360, max_range=5.0)
    assert r[0] == pytest.approx(2.0, abs=1e-5)
    assert r[10] == pytest.approx(2.0 / np.cos(np.deg2rad(10)), abs=1e-4)  # tan(10 deg) * 2 < 0.5: hit.
    assert r[20] == np.float32(5.0)  # tan(20 deg) * 2 > 0.5: passes beside it.
    assert r[180] == np.float32(5.0)  # Not seen backwards.
    # Seen backwards when the robot turns around.
    r = run(sc, (0.0, 0.0), np.pi, n=360, max_range=5.0)
    assert r[180] == pytest.approx(2.0, abs=1e-5)


def test_inside_a_disc_reads_zero():
    r = run(scene(circles=[(0.1, 0.0, 0.5)]), (0.0, 0.0), 0.0, n=36, max_range=5.0)
    assert np.all(r == 0.0)


def test_pedestrians_seen_like_discs():
    as_disc = run(scene(circles=[(2.0, 1.0, 0.25)], segments=BIG_BOX), (0.0, 0.0), 0.2, n=360, max_range=5.0)
    as_ped = run(scene(segments=BIG_BOX), (0.0, 0.0), 0.2, n=360, max_range=5.0, peds=peds([(2.0, 1.0)]),
                 ped_radius=0.25)
    np.testing.assert_allclose(as_ped, as_disc, atol=1e-6)
    assert (as_ped < 5.0).sum() > 5
    # A masked-out pedestrian is invisible; a nearer pedestrian occludes a disc.
    hidden = run(scene(segments=BIG_BOX), (0.0, 0.0), 0.2, n=360, max_range=5.0,
                 peds=peds([(2.0, 1.0)], mask=[False, False, False]), ped_radius=0.25)
    assert np.all(hidden == np.float32(5.0))
    r = run(scene(circles=[(3.0, 0.0, 0.5)]), (0.0, 0.0), 0.0, n=360, max_range=5.0, peds=peds([(1.0, 0.0)]),
            ped_radius=0.25)
    assert r[0] == pytest.approx(0.75, abs=1e-5)


def test_noise_stays_in_range_and_only_on_hits():
    sc = scene(circles=[(1.0, 0.0, 0.3), (0.0, 3.3, 0.3)], segments=[(-3.0, -0.2, -3.0, 3.0)])
    clean = run(sc, (0.0, 0.0), 0.0, n=360, max_range=3.5)
    noisy = run(sc, (0.0, 0.0), 0.0, n=360, max_range=3.5, noise_std=0.5, key=jax.random.PRNGKey(0))
    assert np.all(noisy >= 0.0) and np.all(noisy <= 3.5)
    hit = clean < 3.5
    assert hit.sum() > 30 and (~hit).sum() > 100
    assert np.all(noisy[~hit] == np.float32(3.5))
    assert np.mean(noisy[hit] != clean[hit]) > 0.9
    # Hits are clipped into [0, max_range] (near ones at 0.7 m with std 0.5 sometimes go below 0,
    # far ones at ~3 m sometimes above 3.5): both clips must have happened for this test to mean anything.
    assert np.any(noisy[hit] == 0.0) and np.any(noisy[hit] == np.float32(3.5))
    other = run(sc, (0.0, 0.0), 0.0, n=360, max_range=3.5, noise_std=0.5, key=jax.random.PRNGKey(1))
    assert not np.array_equal(noisy, other)
    again = run(sc, (0.0, 0.0), 0.0, n=360, max_range=3.5, noise_std=0.5, key=jax.random.PRNGKey(0))
    assert np.array_equal(noisy, again)


def test_random_scenes_against_bruteforce_reference():
    rng = np.random.default_rng(0)
    n, max_range = 360, 3.5
    checked = 0
    for _ in range(12):
        segs = [tuple(rng.uniform(-3, 3, 4)) for _ in range(MAX_SEG)]
        circles = [(*rng.uniform(-3, 3, 2), rng.uniform(0.1, 0.6)) for _ in range(MAX_CIRC)]
        while True:
            pos = rng.uniform(-1.5, 1.5, 2)
            if all(np.hypot(pos[0] - c[0], pos[1] - c[1]) > c[2] + 0.05 for c in circles):
                break
        heading = rng.uniform(-np.pi, np.pi)
        r = run(scene(circles=circles, segments=segs), pos, heading, n=n, max_range=max_range)
        ang = heading + 2 * np.pi * np.arange(n) / n
        ref = np_raycast(segs, circles, pos, ang, max_range)
        # Beams that graze an endpoint or a rim may legitimately flip between hit and miss in float32.
        lo = np_raycast(segs, circles, pos, ang - 1e-4, max_range)
        hi = np_raycast(segs, circles, pos, ang + 1e-4, max_range)
        clear = (np.abs(lo - ref) < 1e-2) & (np.abs(hi - ref) < 1e-2)
        np.testing.assert_allclose(r[clear], ref[clear], atol=2e-4)
        checked += clear.sum()
    assert checked > 0.98 * 12 * n


def test_pool_sectors():
    r = jnp.arange(12.0)[::-1]
    np.testing.assert_array_equal(lidar.pool_sectors(r, 4), [9.0, 6.0, 3.0, 0.0])
    np.testing.assert_array_equal(lidar.pool_sectors(jnp.stack([r, r + 1]), 3), [[8.0, 4.0, 0.0], [9.0, 5.0, 1.0]])
    with pytest.raises(ValueError, match="bins=5"):
        lidar.pool_sectors(r, 5)


def test_scan_rejects_bad_static_arguments():
    with pytest.raises(ValueError, match="num_beams=0"):
        lidar.scan(scene(), jnp.zeros(2), jnp.float32(0.0), 0, 3.5)
    with pytest.raises(ValueError, match="max_range=-1"):
        lidar.scan(scene(), jnp.zeros(2), jnp.float32(0.0), 8, -1.0)


def test_scan_under_jit_vmap():
    sc = scene(circles=[(1.0, 3.0, 0.3)], segments=arena_walls(4.0, 4.0))
    pos = jnp.array([[1.0, 1.0], [2.0, 2.0], [3.0, 1.0], [0.5, 3.5]])
    head = jnp.array([0.0, 1.0, -2.0, 3.0])
    pd = peds([(2.0, 3.0), (3.0, 3.0)])
    scenes = jax.tree.map(lambda x: jnp.stack([x] * 4), sc)  # One scene per copy, batched with the poses.
    keys = jax.random.split(jax.random.PRNGKey(0), 4)

    def both(s, p, h, k):
        return lidar.scan(s, p, h, 90, 3.5, pd, 0.25, 0.1, k), lidar.scan(s, p, h, 90, 3.5, pd, 0.25)

    noisy, clean = jax.jit(jax.vmap(both))(scenes, pos, head, keys)
    assert noisy.shape == clean.shape == (4, 90)
    for i in range(4):  # Each copy against the unbatched scan (brute-force reference).
        ang = float(head[i]) + 2 * np.pi * np.arange(90) / 90
        circles = [(1.0, 3.0, 0.3), (2.0, 3.0, 0.25), (3.0, 3.0, 0.25)]
        ref = np_raycast(arena_walls(4.0, 4.0), circles, np.asarray(pos[i], np.float64), ang, 3.5)
        np.testing.assert_allclose(clean[i], ref, atol=1e-4)
    assert np.all((noisy >= 0) & (noisy <= 3.5))
    assert not np.allclose(noisy, clean)


@pytest.mark.parametrize("masked_wall", [None, 1, 2])
def test_arena_walls_fast_path_equals_segment_tests(masked_wall):
    """Scene.arena_walls (segments 0-3 = the bounds' edges) gives the scan of the four ray-segment tests."""
    walls = arena_walls(8.0, 6.0) + [(2.0, 1.0, 2.0, 5.0), (5.0, 3.0, 7.5, 3.0)]
    sc = make_scene(circles=[(6.0, 1.5, 0.4)], segments=walls, bounds=(0.0, 0.0, 8.0, 6.0), max_circles=MAX_CIRC,
                    max_segments=MAX_SEG)
    if masked_wall is not None:
        sc = sc.replace(segment_mask=sc.segment_mask.at[masked_wall].set(False))
    fast = sc.replace(arena_walls=True)
    rng = np.random.default_rng(0)
    headings = np.concatenate([[0.0, np.pi / 2, np.pi, -np.pi / 2], rng.uniform(-np.pi, np.pi, 12)])
    for h in headings:
        pos = rng.uniform([0.3, 0.3], [7.7, 5.7])
        for n in (4, 360):
            a, b = run(sc, pos, h, n=n, max_range=20.0), run(fast, pos, h, n=n, max_range=20.0)
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)
    # The fast path is not a no-op: with a wall masked, some beam escapes to max_range.
    assert masked_wall is None or np.any(run(fast, (4.0, 3.0), 0.0, n=360, max_range=20.0) == 20.0)
