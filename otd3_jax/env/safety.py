"""The safety filter's parts that do not read the simulator (docs/method.md D6, D13).

Two sources decide whether a twist is safe (`EnvParams.safety_source`):

- `oracle` (privileged, D13): `NavEnv._predicted_clearance` reads the scene's geometry and the
  pedestrians' true positions and velocities (`es.scene`, `es.peds`).
- `scan`: `scan_clearance` below, a pure function of what a robot holds: its current lidar scan,
  the previous scan and the odometry poses both were taken at, and the candidate twists. Nothing of
  the scene or the pedestrians is an argument, so nothing of them can leak in.

Both give the same three numbers per candidate twist (statically free, actions clear, clearance),
and one rule, `select_twist`, turns them into the executed twist: the candidates are the policy's
twist, zero and (evade) `EVADE_DIRECTIONS` full-speed body-frame translations (`candidate_twists`).

The scan source (choices written down in docs/method.md, D6):
- Returns are points: beam i at range r_i < max_range is the point at r_i along its beam from the
  odometry pose. Returns inside the robot's own disc (r < robot_radius) are self-hits and dropped.
- Motion is a per-sector range rate: the previous scan's returns are moved into the current
  robot frame by the two odometry poses (ego-motion compensation) and pooled into the
  observation's sectors; a sector's rate is the least closing of the changes (now - before) / dt of
  its RATE_ORDER nearest returns, j-th against j-th, so that a spurious return or a dropped beam
  (which shift one scan's order statistics) reads as no motion. A change larger than
  GATE_SPEED * dt + TOLERANCE is an occlusion change (something came into or left the sector), one
  within DEADBAND_SIGMAS of the lidar's specified range noise is noise, one where either scan has no
  return is unknown: each gives rate 0. Returns are predicted to close in along their beam at their
  sector's closing speed (rates > 0 count as 0: a receding return is treated as standing still).
- Segment motion (`EnvParams.scan_motion` "both", the default since 2026-12-18, or "segments";
  `segments`, `segment_motion`): small foreground segments of each scan are associated with the
  previous scan's by mutually nearest world-frame centre within the gate, and their returns are
  predicted at the centres' velocity, which the range rate cannot see when it is tangential; with
  "both" the unassociated returns keep their range rate. Walls and unassociated segments stand still.
- A return much shorter than anything its sector held in the previous scan (by more than the same
  gate) is unconfirmed and ignored for that step: a spurious short return does not repeat, a real
  object is confirmed one scan later.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from otd3_jax.env import kinematics, lidar, sensors
from otd3_jax.env.scene import FAR
from otd3_jax.env.types import EnvParams

EVADE_DIRECTIONS = 8  # Candidate escape translations of the "evade" safety fallback.
# Range changes of a sector between two scans faster than this (m/s) are occlusion changes, not
# motion: pedestrians here walk at most 1.3 m/s (social force caps speed at 1.3x a preferred speed
# of at most 1.0 m/s, `procgen-fast`); the robot's own motion is compensated by odometry.
GATE_SPEED = 2.0
TOLERANCE = 0.1  # m added to the gate: range noise (realistic sensors: ~0.03 m at 2 m).
# A sector's range change smaller than this many standard deviations of the difference of two
# readings (sqrt(2) x the range noise) is noise, not motion (realistic sensors: 0.085 m at 2 m,
# i.e. walkers slower than 0.34 m/s there are predicted standing; the static check still sees them).
DEADBAND_SIGMAS = 2.0
# A sector's range rate is the least closing change of its three nearest returns (`scan_motion`):
# realistic sensors put two spurious short returns into one of a scan's 40 nine-beam sectors in ~14 %
# of scans (1 % per beam), three in ~0.3 %.
RATE_ORDER = 3
# Segments (`scan_motion` "segments" | "both", `segment_motion`): consecutive returns further apart in
# range than SEG_JUMP m (+ 3 sigma of the difference of two noisy readings) start a new segment;
# 0.1 m breaks a wall only where it is seen at more than ~70 degrees off its normal at 3 m.
SEG_JUMP = 0.1
SEG_MIN_BEAMS = 3  # Fewer beams (a spurious return, a post) give no velocity: a walker at 3.5 m covers 8.
SEG_MAX_RADIUS = 0.4  # m, farthest point from the centroid: a walker's visible arc is <= 0.25 m; walls are longer.
MAX_SEGMENTS = 48  # Segments kept per scan (fixed size); later ones in beam order stand still.
# A centroid displacement smaller than this (m) + the range-noise deadband is no motion: the visible
# arc of a disc shifts its centroid by a few cm as the beams that hit it change.
CENTROID_TOL = 0.04
# The centroid of a disc's visible arc lies in front of its centre (2R/pi = 0.16 m for a 0.25 m walker
# seen whole): pushed this far away from the sensor, a walker passing sideways at 1 m is read at 0.56
# m/s of its 0.6 (0.47 from the arc's centroid itself, which sweeps a smaller circle).
SEG_DEPTH = 0.15
AWAY = 1e7  # m: where `scan_clearance` puts unconfirmed returns (squared, far beyond FAR).
ESCAPE_CAP = 1.0  # m beyond robot_radius + safety_margin: an escape's clearance observed up to this.


def candidate_twists(body: jax.Array, wheels: jax.Array, params: EnvParams) -> list[tuple[jax.Array, jax.Array]]:
    """The filter's candidates [(body (3,), wheels (3,)), ...]: the policy's twist first; with evade
    also zero and EVADE_DIRECTIONS full-speed body-frame translations (a unicycle: straight ahead)."""
    if params.safety_fallback == "stop":
        return [(body, wheels)]
    return [(body, wheels)] + escape_twists(params)


def escape_directions(params: EnvParams) -> int:
    """How many full-speed translations the evasive filter tries: EVADE_DIRECTIONS (omni), else one (ahead)."""
    return EVADE_DIRECTIONS if params.action_mode == "omni" else 1


def escape_twists(params: EnvParams) -> list[tuple[jax.Array, jax.Array]]:
    """The evasive filter's fixed candidates [(body (3,), wheels (3,)), ...]: zero, then the
    `escape_directions` full-speed body-frame translations."""
    zero = jnp.zeros(3, jnp.float32)
    angles = 2.0 * np.pi * np.arange(escape_directions(params)) / EVADE_DIRECTIONS
    return [(zero, zero)] + [
        kinematics.execute(jnp.asarray([np.cos(a), np.sin(a), 0.0][: params.action_size], jnp.float32), params)
        for a in angles]


def predicted_poses(pose: jax.Array, bodies: jax.Array, params: EnvParams) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(pose after dt (3, C), px (H, C), py (H, C)): each candidate twist bodies (C, 3) held for the
    safety_horizon H actions from `pose` (3,). Candidates lie on the minor axis (see scene.pick_best)."""
    twist = bodies.T  # (3, C)
    first = kinematics.integrate(jnp.broadcast_to(pose[:, None], twist.shape), twist, params.dt)
    poses = [first]
    for _ in range(1, params.safety_horizon):
        poses.append(kinematics.integrate(poses[-1], twist, params.dt))
    return first, jnp.stack([q[0] for q in poses]), jnp.stack([q[1] for q in poses])


def safe_twists(free: jax.Array, steps: jax.Array, params: EnvParams) -> jax.Array:
    """(C,) bool: which candidates are safe, free after dt and clear for the whole safety_horizon (free,
    steps (C,) from either source)."""
    return free & (steps == params.safety_horizon)


def select_twist(candidates: list[tuple[jax.Array, jax.Array]], free: jax.Array, steps: jax.Array,
                 clear: jax.Array, params: EnvParams) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """(body (3,), wheels (3,), overridden (), unsafe_kept ()): the executed twist, whichever source
    measured free, steps and clear (each (C,), `NavEnv._predicted_clearance` or `scan_clearance`).

    The policy's twist (candidates[0]) is executed when it is free and clear for the whole horizon.
    Otherwise "stop" executes zero; "evade" the best candidate that is free and clear for at least
    one action: clear for most actions, then farthest (the policy's own twist first, kept on ties;
    unsafe_kept flags that case); zero when none is. With a horizon of 1 the policy's own unsafe
    twist never qualifies.
    """
    body, wheels = candidates[0]
    safe = safe_twists(free, steps, params)[0]
    if params.safety_fallback == "stop":
        return jnp.where(safe, body, 0.0), jnp.where(safe, wheels, 0.0), ~safe, jnp.zeros((), bool)
    zero = jnp.zeros(3, jnp.float32)
    best_s, best_c, best_b, best_w, kept = jnp.int32(0), jnp.float32(-FAR), zero, zero, jnp.zeros((), bool)
    for i, (b, w) in enumerate(candidates):
        s, c = steps[i], clear[i]
        better = free[i] & (s >= 1) & ((s > best_s) | ((s == best_s) & (c > best_c)))
        best_s, best_c = jnp.where(better, s, best_s), jnp.where(better, c, best_c)
        best_b, best_w = jnp.where(better, b, best_b), jnp.where(better, w, best_w)
        kept = jnp.where(better, i == 0, kept)  # The policy's own twist is the best there is.
    return jnp.where(safe, body, best_b), jnp.where(safe, wheels, best_w), ~safe & ~kept, ~safe & kept


def sectors(params: EnvParams) -> int:
    """Sectors of the range rate: the observation's (obs_bins), or every beam when it observes raw beams."""
    return params.obs_bins or params.num_beams


def range_noise_spec(params: EnvParams) -> tuple[float, float]:
    """(sigma at range 0 (m), sigma per metre of range) of the lidar's range noise, from its
    specification (`sensors.RANGE_STD`, `RANGE_REL` with realistic sensors; 0, 0 with ideal ones): what
    a driver reads in the datasheet, not the episode's drawn levels (`sensor_randomize` varies them
    up to twice these)."""
    return (sensors.RANGE_STD, sensors.RANGE_REL) if params.realistic else (0.0, 0.0)


def range_noise(r: jax.Array, params: EnvParams) -> jax.Array:
    """The lidar's range noise sigma (m) at ranges r (`range_noise_spec`)."""
    std, rel = range_noise_spec(params)
    return std + rel * r


def nearest(values: jax.Array, member: jax.Array, fill: float, k: int) -> jax.Array:
    """The k smallest (S, k), ascending, of values (S, N) where member (S, N); `fill` where fewer."""
    return -jax.lax.top_k(-jnp.where(member, values, fill), k)[0]


def rate_order(params: EnvParams) -> int:
    """Which nearest return of a sector (1-based) its range rate follows: RATE_ORDER, or every return
    a sector has when it has fewer beams."""
    return min(RATE_ORDER, params.num_beams // sectors(params))


def previous_in_frame(prev_ranges: jax.Array, prev_pose: jax.Array, pose: jax.Array,
                      params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """The previous scan (num_beams,) taken at prev_pose (3,), seen from `pose` (3,): its returns moved
    into the current robot frame and pooled into `sectors(params)` sectors: the rate_order(params)
    nearest returns of each, (S, rate_order) m ascending (max_range where none falls; dropped beams
    are no return). A sector spans its beams' bearings +- half a beam, as the current scan's sectors
    (consecutive beams) do: a standing robot's previous returns then fall in their own beam's sector
    whatever the rounding, not on a boundary (every num_beams / sectors-th beam was, and float32 put
    some of them in the sector before)."""
    n, s_count, rmax = params.num_beams, sectors(params), params.max_range
    ang = jnp.asarray(lidar.beam_angles(n), jnp.float32)
    hit = prev_ranges < rmax
    wx = prev_pose[0] + prev_ranges * jnp.cos(prev_pose[2] + ang)
    wy = prev_pose[1] + prev_ranges * jnp.sin(prev_pose[2] + ang)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    dx, dy = wx - pose[0], wy - pose[1]
    lx, ly = c * dx + s * dy, c * dy - s * dx
    rho = jnp.sqrt(lx * lx + ly * ly)
    bearing = (jnp.arctan2(ly, lx) + np.pi / n) % (2.0 * np.pi)
    sector = jnp.minimum(jnp.floor(bearing * (s_count / (2.0 * np.pi))).astype(jnp.int32), s_count - 1)
    return sector_nearest(rho, sector, hit, s_count, rmax, rate_order(params))


def sector_nearest(values: jax.Array, sector: jax.Array, member: jax.Array, count: int, fill: float,
                   k: int) -> jax.Array:
    """The k smallest (count, k), ascending, of values (N,) in each of `count` sectors (sector (N,) int32
    ids) where member (N,) bool; `fill` where fewer, and no value above `fill` (as `nearest` over the
    (count, N) membership table, which holds N - members fills per row). k rounds of a segment minimum,
    each removing one first occurrence of its minimum: bitwise the same values, without the table
    (count x N per copy, which made this the scan filter's costliest part)."""
    n = values.shape[0]
    ids = jnp.where(member, sector, count)  # Non-members in a bucket of their own.
    x = jnp.where(member, values, jnp.inf)
    beam = jnp.arange(n, dtype=jnp.int32)
    out = []
    for j in range(k):
        low = jax.ops.segment_min(x, ids, num_segments=count + 1)
        out.append(jnp.minimum(low[:count], fill))
        if j + 1 < k:
            first = jax.ops.segment_min(jnp.where(x == low[ids], beam, n), ids, num_segments=count + 1)
            x = jnp.where(beam == first[ids], jnp.inf, x)
    return jnp.stack(out, -1)


def scan_motion(ranges: jax.Array, prev_ranges: jax.Array, pose: jax.Array, prev_pose: jax.Array,
                params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """(closing rate per beam (num_beams,) m/s, <= 0; confirmed (num_beams,) bool): which of the
    current returns count as obstacles and how fast they come nearer, from the two scans and poses.

    A sector's rate is the least closing of the changes of its rate_order nearest returns, j-th now
    against j-th before (`rate_order`): a real object (a pedestrian covers 8 or more beams at 3.5 m)
    moves all of them, while a spurious short return or a dropped beam shifts the order statistics of
    one scan only, which makes some change positive or of another size. Each change counts as zero
    when it is an occlusion change (beyond the gate), within DEADBAND_SIGMAS standard deviations of
    the difference of two noisy readings (`range_noise`), or where either scan lacks that return
    (unknown, not motion). A return counts (confirmed) unless it is shorter by more than the gate
    than the nearest return its sector held in the previous scan."""
    n, s_count, k = params.num_beams, sectors(params), rate_order(params)
    per_beam = n // s_count
    before = previous_in_frame(prev_ranges, prev_pose, pose, params)  # (S, k)
    now = nearest(ranges.reshape(s_count, per_beam), jnp.ones((s_count, per_beam), bool), params.max_range, k)
    gate = GATE_SPEED * params.dt + TOLERANCE
    jump = now - before  # (S, k)
    deadband = DEADBAND_SIGMAS * np.sqrt(2.0) * range_noise(jnp.minimum(now, before), params)
    seen = (now < params.max_range) & (before < params.max_range)
    moving = seen & (jnp.abs(jump) <= gate) & (jnp.abs(jump) > deadband)
    rate = jnp.max(jnp.where(moving, jnp.minimum(jump, 0.0), 0.0), axis=-1) / params.dt  # (S,)
    confirmed = (ranges < params.max_range) & (ranges >= params.robot_radius) & (
        ranges >= jnp.repeat(before[:, 0], per_beam) - gate)
    return jnp.repeat(rate, per_beam), confirmed


def segment_jump(r: jax.Array, params: EnvParams) -> jax.Array:
    """The range difference (shape of r) above which two neighbouring readings near range r belong to
    different surfaces: SEG_JUMP + 3 sigma of two readings' difference."""
    return SEG_JUMP + 3.0 * np.sqrt(2.0) * range_noise(r, params)


def bridged(ranges: jax.Array, params: EnvParams) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(ranges with single-beam outliers bridged, returns (num_beams,) bool, bridged (num_beams,) bool) of a
    scan (num_beams,): a beam whose two neighbours agree with each other (within SEG_JUMP + 3 sigma of
    two readings' difference) but not with it (a spurious short return, a dropped beam, a self-hit)
    reads their mean. Nothing here is one beam wide (a walker at 3.5 m covers 8 beams), so a real
    return is not bridged away; two outliers side by side stay."""
    hit = (ranges < params.max_range) & (ranges >= params.robot_radius)
    rl, rr, hl, hr = jnp.roll(ranges, 1), jnp.roll(ranges, -1), jnp.roll(hit, 1), jnp.roll(hit, -1)
    mid = 0.5 * (rl + rr)
    jump = segment_jump(mid, params)
    out = hl & hr & (jnp.abs(rl - rr) <= jump) & (~hit | (jnp.abs(ranges - mid) > jump))
    return jnp.where(out, mid, ranges), hit, out


class Segments(NamedTuple):
    """A scan cut into segments (`segments`); K = MAX_SEGMENTS."""

    seg: jax.Array  # (num_beams,) int32 segment of each beam, K where none.
    cx: jax.Array  # (K,) world-frame centre x (the centroid pushed SEG_DEPTH away from the sensor).
    cy: jax.Array  # (K,) centre y.
    candidate: jax.Array  # (K,) bool: may move (small, foreground, SEG_MIN_BEAMS or more).
    beams: jax.Array  # (K,) float32 beams in the segment.
    extent: jax.Array  # (K,) m, farthest return from the centroid.


def segments(ranges: jax.Array, pose: jax.Array, params: EnvParams) -> Segments:
    """A scan (num_beams,) at odometry pose (3,) cut into segments.

    Consecutive returns within SEG_JUMP (+ noise) of each other in range are one segment (the ring of
    beams wraps). A single beam whose two neighbours agree with each other but not with it (a dropped
    beam, a spurious short return) is bridged: it takes their mean and breaks nothing. A segment is a
    candidate for motion when it has SEG_MIN_BEAMS beams or more, lies within SEG_MAX_RADIUS of its
    centroid and is in the foreground: neither end borders a nearer return (a wall piece cut out by an
    occluding walker or seen at grazing incidence borders one; a walker in front of a wall does not).
    With `scan_occluded_segments` the foreground test is dropped: a walker partly hidden by another is
    a candidate too (its centroid shifts as it is uncovered, the shift `scan_centroid_deadband` allows for).
    """
    n, rmax, k = params.num_beams, params.max_range, MAX_SEGMENTS
    r, hit, over = bridged(ranges, params)
    member = hit | over
    r_left, m_left = jnp.roll(r, 1), jnp.roll(member, 1)
    start = member & (~m_left | (jnp.abs(r - r_left) > segment_jump(jnp.minimum(r, r_left), params)))
    starts = jnp.cumsum(start.astype(jnp.int32))
    # Beams before the first start continue the last segment (the ring wraps); no start: one segment.
    seg = jnp.maximum(jnp.where(starts == 0, starts[-1], starts) - 1, 0)
    seg = jnp.where(member & (seg < k), seg, k)
    ang = pose[2] + jnp.asarray(lidar.beam_angles(n), jnp.float32)
    px, py = pose[0] + r * jnp.cos(ang), pose[1] + r * jnp.sin(ang)
    total = functools.partial(jax.ops.segment_sum, segment_ids=seg, num_segments=k + 1)
    count = total(jnp.ones(n, jnp.float32))[:k]
    cx, cy = total(px)[:k] / jnp.maximum(count, 1.0), total(py)[:k] / jnp.maximum(count, 1.0)
    far2 = jax.ops.segment_max((px - cx.at[seg].get(mode="fill", fill_value=0.0)) ** 2
                               + (py - cy.at[seg].get(mode="fill", fill_value=0.0)) ** 2, seg, num_segments=k + 1)[:k]
    end = member & jnp.roll(~member | start, -1)
    # A neighbour occludes when it is nearer: a member, or a return dropped as a self-hit (a spurious
    # one inside the robot's radius still hides what is behind it); a beam without a return never does.
    r_occ = jnp.where(member, r, jnp.where(ranges < rmax, ranges, FAR))
    occluded = (start & (jnp.roll(r_occ, 1) < r)) | (end & (jnp.roll(r_occ, -1) < r))
    occluded = jax.ops.segment_max(occluded.astype(jnp.int32), seg, num_segments=k + 1)[:k] > 0
    ox, oy = cx - pose[0], cy - pose[1]
    push = SEG_DEPTH / jnp.maximum(jnp.sqrt(ox * ox + oy * oy), 1e-3)
    cx, cy = cx + push * ox, cy + push * oy  # The object's centre, behind its visible arc.
    candidate = (count >= SEG_MIN_BEAMS) & (far2 <= SEG_MAX_RADIUS ** 2) & (~occluded | params.scan_occluded_segments)
    return Segments(seg, cx, cy, candidate, count, jnp.sqrt(jnp.maximum(far2, 0.0)))  # An empty segment's max: -inf.


def segment_motion(ranges: jax.Array, prev_ranges: jax.Array, pose: jax.Array, prev_pose: jax.Array,
                   params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """(world velocity (num_beams, 2) m/s of each current return, associated (num_beams,) bool): the
    velocity of the segment each return belongs to, from the two scans and their odometry poses.

    Candidate segments (`segments`) of the current and the previous scan are associated when each is
    the other's nearest in the world frame, within the gate (GATE_SPEED * dt + TOLERANCE); the
    velocity is the centroids' displacement / dt, zero when the displacement is within CENTROID_TOL +
    the range-noise deadband (DEADBAND_SIGMAS; with `scan_centroid_deadband` that of the two centroids'
    difference, the noise over the square root of each segment's beams, plus the shift of beams lost at
    an end). Every other return (walls, unassociated segments, segments beyond MAX_SEGMENTS) stands
    still and is not associated."""
    seg, cx, cy, cand, count, extent = segments(ranges, pose, params)
    _, qx, qy, qcand, qcount, qextent = segments(prev_ranges, prev_pose, params)
    d2 = (cx[:, None] - qx[None, :]) ** 2 + (cy[:, None] - qy[None, :]) ** 2
    d2 = jnp.where(cand[:, None] & qcand[None, :], d2, FAR)
    back = jnp.argmin(d2, axis=1)  # (K,) nearest previous segment of each current one
    mutual = jnp.argmin(d2, axis=0)[back] == jnp.arange(MAX_SEGMENTS)
    gate = GATE_SPEED * params.dt + TOLERANCE
    dist2 = jnp.min(d2, axis=1)
    assoc = mutual & (dist2 <= gate * gate)
    dx, dy = cx - qx[back], cy - qy[back]
    rng = jnp.sqrt((cx - pose[0]) ** 2 + (cy - pose[1]) ** 2)
    spread, lost = np.sqrt(2.0), 0.0  # One reading's deadband (scan_centroid_deadband=false).
    if params.scan_centroid_deadband:
        # The mean of n noisy returns is sqrt(n) times steadier than one reading; but a segment that
        # lost or gained beams at an end (a dropped pair, a split) shifts its centroid by about the
        # lost share of its half-width, which is no motion.
        n0, n1 = qcount[back], count
        spread = jnp.sqrt(1.0 / jnp.maximum(n0, 1.0) + 1.0 / jnp.maximum(n1, 1.0))
        lost = jnp.abs(n1 - n0) / jnp.maximum(jnp.maximum(n0, n1), 1.0) * jnp.maximum(extent, qextent[back])
    still = CENTROID_TOL + DEADBAND_SIGMAS * spread * range_noise(rng, params) + lost
    moving = assoc & (dx * dx + dy * dy > still * still)
    vel = jnp.where(moving[:, None], jnp.stack([dx, dy], -1) / params.dt, 0.0)  # (K, 2)
    per_beam = vel.at[seg].get(mode="fill", fill_value=0.0)
    return per_beam, assoc.at[seg].get(mode="fill", fill_value=False)


def scan_clearance(ranges: jax.Array, prev_ranges: jax.Array, pose: jax.Array, prev_pose: jax.Array,
                   bodies: jax.Array, params: EnvParams, lead: jax.Array | None = None
                   ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(free, steps clear, clearance), each (C,), for candidate twists bodies (C, 3), from the scans alone.

    Args:
      ranges: (num_beams,) the current scan (m), taken at `pose`.
      prev_ranges: (num_beams,) the previous scan (m), taken at `prev_pose` (equal to the current
        scan and pose right after a reset: nothing moves).
      pose, prev_pose: (3,) odometry poses x, y, heading of the two scans.
      bodies: (C, 3) body twists, each held for safety_horizon actions.
      lead: (3,) a body twist held for one dt before the candidates start (the pending action of
        realistic sensors' latency, `escape_features`), or None: they start now. With it every check
        below happens one dt later, the returns predicted to then ("now" becomes "after dt").
    Returns:
      free: the pose after dt keeps robot_radius + safety_margin from every confirmed return as it is
      now; steps: the leading actions (0..H) with that margin kept from the returns where "evade"
      predicts them (after k * dt, moving along their beams' lines at their sector's closing rate; the first
      action also from where they are now; "stop": now only); clearance: the smallest over the horizon.
    """
    p = params
    if p.despikes_scans:  # Single-beam outliers bridged before anything reads the scans.
        ranges, prev_ranges = bridged(ranges, p)[0], bridged(prev_ranges, p)[0]
    need = p.robot_radius + p.safety_margin
    start = pose if lead is None else kinematics.integrate(pose, lead, p.dt)
    first, px, py = predicted_poses(start, bodies, p)
    rate, confirmed = scan_motion(ranges, prev_ranges, pose, prev_pose, p)
    if p.scan_motion != "rate":
        vel, assoc = segment_motion(ranges, prev_ranges, pose, prev_pose, p)
        # "both": an associated segment's velocity replaces its returns' range rate; "segments": no rate.
        rate = jnp.where(assoc, 0.0, rate) if p.scan_motion == "both" else jnp.zeros_like(rate)
    ang = pose[2] + jnp.asarray(lidar.beam_angles(p.num_beams), jnp.float32)
    cos_a, sin_a = jnp.cos(ang), jnp.sin(ang)

    # FAR where any return is unconfirmed, as if each such return stood FAR away: what the minimum over
    # the confirmed ones is clipped to. Moving the unconfirmed returns out of reach (AWAY, whose squared
    # distance exceeds FAR) instead of masking every (point, return) distance is the same minimum and
    # ~5x faster on CPU (XLA fuses the masked reduction poorly).
    cap = jnp.where(jnp.all(confirmed), jnp.inf, FAR)

    def gap2(qx, qy, rng, t=None):  # Smallest squared distance from points (...) to the returns at ranges
        # rng (num_beams,), moved t seconds at their segment's velocity when given.
        wx, wy = pose[0] + rng * cos_a, pose[1] + rng * sin_a
        if t is not None:
            wx, wy = wx + vel[:, 0] * t, wy + vel[:, 1] * t
        wx, wy = jnp.where(confirmed, wx, AWAY), jnp.where(confirmed, wy, AWAY)
        d2 = (qx[..., None] - wx) ** 2 + (qy[..., None] - wy) ** 2
        return jnp.minimum(jnp.min(d2, axis=-1), cap)

    if lead is None:
        now = gap2(first[0], first[1], ranges)  # (C,) squared
    else:  # The returns where they will be when the candidates start.
        now = gap2(first[0], first[1], ranges + rate * p.dt, None if p.scan_motion == "rate" else p.dt)
    free = jnp.sqrt(now) >= need
    if p.safety_fallback == "evade":
        ahead = jnp.arange(1, p.safety_horizon + 1, dtype=jnp.float32)[:, None] * p.dt  # (H, 1)
        if lead is not None:
            ahead = ahead + p.dt
        # Along the beam's line: a return predicted past the sensor goes on to the other side (a walker
        # keeps walking), rather than stopping at the robot's start, where every candidate would tie.
        rng = ranges[None, :] + rate[None, :] * ahead  # (H, num_beams)
        if p.scan_motion == "rate":
            rows = jax.vmap(gap2)(px, py, rng)  # (H, C)
        else:
            rows = jax.vmap(gap2)(px, py, rng, ahead[:, 0])
        rows = rows.at[0].min(now)
    else:
        rows = now[None]
    clear = jnp.sqrt(jax.lax.cummin(rows, axis=0))  # (H, C)
    return free, jnp.sum(clear >= need, axis=0, dtype=jnp.int32), clear[-1]


def scan_filter(ranges: jax.Array, prev_ranges: jax.Array, pose: jax.Array, prev_pose: jax.Array,
                body: jax.Array, wheels: jax.Array, params: EnvParams
                ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The scan-only safety filter: (body (3,), wheels (3,), overridden (), unsafe_kept ()) for the
    policy's executed twist body (3,) with wheel speeds (3,), from the scan history and odometry only
    (arguments as in `scan_clearance`)."""
    cands = candidate_twists(body, wheels, params)
    free, steps, clear = scan_clearance(ranges, prev_ranges, pose, prev_pose, jnp.stack([b for b, _ in cands]),
                                        params)
    return select_twist(cands, free, steps, clear, params)


def escape_size(params: EnvParams) -> int:
    """Width of `escape_features`: two values for zero and for each full-speed escape translation."""
    return 2 * (1 + escape_directions(params))


def escape_features(ranges: jax.Array, prev_ranges: jax.Array, pose: jax.Array, prev_pose: jax.Array,
                    params: EnvParams, lead: jax.Array | None = None) -> jax.Array:
    """What the scan filter sees of its escapes, (escape_size,) in [0, 1] (arguments as in `scan_clearance`):
    for zero and each of the full-speed body-frame translations (`escape_twists`; the "evade"
    fallback, which `EnvParams` requires with observe_escape), the share of the safety horizon it
    stays clear (0 unless free after dt), then its clearance beyond robot_radius + safety_margin up
    to ESCAPE_CAP, over ESCAPE_CAP. The same scans, odometry and motion prediction as the filter's
    decision: a network that observes them can tell when the filter would replace its twist and
    which way is open. `lead` (3,): the pending body twist the escapes start after
    (`EnvParams.escape_after_pending`; `scan_clearance`)."""
    bodies = jnp.stack([b for b, _ in escape_twists(params)])
    free, steps, clear = scan_clearance(ranges, prev_ranges, pose, prev_pose, bodies, params, lead)
    share = jnp.where(free, steps, 0).astype(jnp.float32) / params.safety_horizon
    room = jnp.clip(clear - (params.robot_radius + params.safety_margin), 0.0, ESCAPE_CAP) / ESCAPE_CAP
    return jnp.concatenate([share, room])
