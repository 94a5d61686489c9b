"""Run an exported otd3_jax policy with NumPy alone: no JAX, no Flax, no otd3_jax.

`python -m experiments.export format=numpy out=policy.npz` writes `policy.npz` (weights and the
metadata JSON), `policy.json` (the same metadata) and a copy of this file, `otd3_runtime.py`, next
to them. This module imports only `json` and `numpy`, so it is the one file a robot needs:

    from otd3_runtime import Policy
    policy = Policy.load("policy.npz")
    obs = policy.observation(position=(x, y), heading=th, velocity=(vx, vy), omega=w, wheels=wh,
                             ranges=scan, goal=(gx, gy))          # + waypoint=, path_length= with a path hint
    action = policy(obs)                                           # (A,) in [-1, 1]
    body_twist, wheel_speeds = policy.command(action)              # m/s, m/s, rad/s (robot frame); rad/s
    # A policy trained with env.safety_source=scan: the same scan filter, from the scan and odometry pose
    body_twist, wheel_speeds = policy.command(action, ranges=scan, pose=(x, y, th))

The forward pass is `otd3_jax.learner.networks` written in NumPy (float32, as the JAX policy runs):
Dense -> LayerNorm (Flax's: fast variance max(0, E[x^2] - E[x]^2), eps 1e-6) -> ReLU per hidden
layer, a Dense output, then tanh (TD3 / O-TD3 actor; with a path-hint prior, see `Policy.__call__`)
or argmax over the twist table (DQN). Metadata keys: docs/deploy.md.
"""

from __future__ import annotations

import json

import numpy as np

FORMAT = "otd3_jax-policy"
FORMAT_VERSION = 1
F32 = np.float32


def layer_norm(x: np.ndarray, scale: np.ndarray, bias: np.ndarray, eps: float) -> np.ndarray:
    """Flax `nn.LayerNorm` over the last axis (use_fast_variance=True, the default). (..., H) -> (..., H)."""
    mu = np.mean(x, axis=-1, keepdims=True)
    mu2 = np.mean(x * x, axis=-1, keepdims=True)
    var = np.maximum(np.float32(0.0), mu2 - mu * mu)
    mul = (np.float32(1.0) / np.sqrt(var + np.float32(eps))) * scale
    return (x - mu) * mul + bias


def mlp(x: np.ndarray, weights: dict[str, np.ndarray], num_hidden: int, eps: float) -> np.ndarray:
    """`networks.MLP`: ReLU(LayerNorm(Dense)) per hidden layer, then a Dense output. (..., I) -> (..., O)."""
    for i in range(num_hidden):
        x = x @ weights[f"dense{i}_kernel"] + weights[f"dense{i}_bias"]
        x = np.maximum(layer_norm(x, weights[f"norm{i}_scale"], weights[f"norm{i}_bias"], eps), np.float32(0.0))
    return x @ weights[f"dense{num_hidden}_kernel"] + weights[f"dense{num_hidden}_bias"]


def egocentric(obs: np.ndarray, layout: dict) -> np.ndarray:
    """`observation.egocentric`: the robot-frame part of observations (..., D) -> (..., D - 6).

    Kept: the velocity rotated into the robot frame (2), omega, wheel speeds, collision flag, lidar
    (and history), path hint, pending action, escapes, goal distance, cos e, sin e. Dropped: position,
    heading, goal x, y.
    """
    h, v, om, w, g = (layout[k] for k in ("heading", "velocity", "omega", "wheels", "goal_block"))
    c, s = obs[..., h[0]:h[0] + 1], obs[..., h[0] + 1:h[0] + 2]
    vx, vy = obs[..., v[0]:v[0] + 1], obs[..., v[0] + 1:v[0] + 2]
    body = [c * vx + s * vy, c * vy - s * vx]  # R(-heading) @ (vx, vy).
    return np.concatenate([*body, obs[..., om:om + 1], obs[..., w[0]:g[0]], obs[..., g[0] + 2:]], -1)


def hint_action(obs: np.ndarray, layout: dict) -> np.ndarray:
    """`observation.hint_action`: full speed towards the path hint's waypoint, no rotation. (..., D) -> (..., 3)."""
    g = layout["guide"][0]
    c, s = obs[..., g], obs[..., g + 1]
    return np.stack([c, s, np.zeros_like(c)], -1)


def wrap_angle(a):
    """Wrap to [-pi, pi), as the env does."""
    return (np.asarray(a, np.float64) + np.pi) % (2.0 * np.pi) - np.pi


class Policy:
    """An exported deterministic policy: `policy(obs (..., D)) -> action (..., A)` in [-1, 1]."""

    def __init__(self, weights: dict[str, np.ndarray], metadata: dict):
        if metadata.get("format") != FORMAT or metadata.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"not an {FORMAT} v{FORMAT_VERSION} export (format={metadata.get('format')!r}, "
                             f"format_version={metadata.get('format_version')!r})")
        self.weights = {k: np.asarray(v, np.float32) for k, v in weights.items()}
        self.metadata = metadata
        self.network = metadata["network"]
        self.layout = metadata["observation"]["layout"]
        self.obs_size = int(metadata["observation"]["size"])
        self.action_size = int(metadata["action"]["size"])
        self._prev = None  # The scan filter's previous (scan, odometry pose), see `command`.
        self._seen = None  # The observed escapes' previous (scan, pose), see `observation`.
        self._scan_filter = None  # Built on first use (`scan_filter`): exports older than the scan filter lack its keys.
        self.last_overridden = False

    @classmethod
    def load(cls, path: str) -> "Policy":
        """Read an `.npz` written by `experiments.export` (never unpickles: allow_pickle=False)."""
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["metadata_json"]))
            weights = {k: z[k] for k in z.files if k != "metadata_json"}
        return cls(weights, meta)

    def _logits(self, obs: np.ndarray) -> np.ndarray:
        x = egocentric(obs, self.layout) if self.network["view"] == "egocentric" else obs
        return mlp(x, self.weights, len(self.network["hidden"]), self.network["layer_norm_epsilon"])

    def _checked(self, obs) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        if obs.shape[-1:] != (self.obs_size,):
            raise ValueError(f"observation of shape {obs.shape}: the policy takes (..., {self.obs_size})")
        return obs

    def q_values(self, obs) -> np.ndarray:
        """DQN only: Q(obs, .) over the twist table, (..., num_actions)."""
        if self.network["type"] != "q_network":
            raise ValueError(f"q_values: a {self.network['type']} has none (only a DQN's q_network)")
        return self._logits(self._checked(obs))

    def __call__(self, obs) -> np.ndarray:
        """Deterministic action (..., A) in [-1, 1] for observations (..., D), float32.

        Actor (`networks.Actor`): tanh(MLP(obs)); with the path-hint prior `hint`,
        tanh(MLP(obs) + prior_gain * hint(obs)); with `hint-mix`, (1 - mix) * hint(obs) + mix * tanh(MLP(obs)).
        Q-network: the twist table's row of the largest Q-value (first one on ties, as jnp.argmax).
        """
        obs = self._checked(obs)
        logits = self._logits(obs)
        net = self.network
        if net["type"] == "q_network":
            return self.weights["twist_table"][np.argmax(logits, axis=-1)]
        if net["prior"] == "none":
            return np.tanh(logits)
        prior = hint_action(obs, self.layout)
        if net["prior"] == "hint-mix":
            mix = np.float32(net["prior_mix"])
            return (np.float32(1.0) - mix) * prior + mix * np.tanh(logits)
        return np.tanh(logits + np.float32(net["prior_gain"]) * prior)

    # ------------------------------------------------------------------ on the robot
    def pool(self, ranges) -> np.ndarray:
        """The observation's lidar sectors (L,) in metres from a raw scan (num_beams,) in metres.

        Beam i must point at 2*pi*i/num_beams rad from the robot's +x axis, counter-clockwise;
        NaN, inf and returns beyond max_range count as max_range, negatives as 0; sectors are the
        minimum over consecutive groups of num_beams / bins beams.
        """
        lid = self.metadata["observation"]["lidar"]
        r = self.clean_scan(ranges)
        bins = lid["bins"] or lid["num_beams"]
        return r.reshape(*r.shape[:-1], bins, lid["num_beams"] // bins).min(-1)

    def observation(self, *, position, heading, velocity, omega, wheels, ranges, goal, collided: bool = False,
                    history=None, waypoint=None, path_length=None, pending=None, prev_ranges=None,
                    prev_pose=None) -> np.ndarray:
        """One observation (D,) float32 in the layout the policy was trained on.

        Args (SI units, one frame `world` for position, velocity, goal and waypoint, e.g. map or odom):
          position: (2,) m; heading: rad; velocity: (2,) executed m/s in the world frame;
          omega: rad/s; wheels: (3,) wheel speeds rad/s (omni; the last executed command will do);
          ranges: (num_beams,) raw scan in metres (see `pool`); goal: (2,) m;
          collided: the env's collision flag (0 on a robot that is still driving);
          history: (lidar_history, L) previous *pooled* scans in metres, newest first (lidar_history > 0);
          waypoint: (2,) m and path_length: m, the path hint's aim and path cost left (path_hint only);
          pending: (action_size,) the action commanded at the last step, which the base executes now
            (observe_pending, or escapes observed after it; zero right after a reset).
          prev_ranges: (num_beams,) m and prev_pose: (x, y, heading), the previous raw scan and its
            odometry pose (observe_escape only: the scan filter's view of its escapes, built from
            this scan and that one; both or neither); default: those of the last call (after
            `reset_filter`, this scan: nothing moves). Call once per control step. With
            observe_escape, `position` and `heading` must be the odometry pose the scan was taken at
            (one continuous frame: a map frame's corrections would read as motion). Right after a
            reset the env holds a second, independent reading of the standing robot's scan as the
            previous one (realistic sensors), so a spurious return in one is not confirmed by the
            other; on a robot, pass the sensor's previous frame as prev_ranges / prev_pose then.
        """
        meta, lay = self.metadata, self.layout
        sc = meta["observation"]["scales"]
        lid = meta["observation"]["lidar"]
        x, y = (float(v) for v in position)
        beams = self.pool(ranges)
        if lid["history"]:
            if history is None:
                raise ValueError(f"lidar_history={lid['history']}: pass history=(H, L) previous pooled scans")
            beams = np.concatenate([beams, np.asarray(history, np.float64).reshape(-1)])

        def bearing(px, py):
            e = wrap_angle(np.arctan2(py - y, px - x) - heading)
            return np.cos(e), np.sin(e)

        parts = [[x / sc["position"], y / sc["position"]],
                 [velocity[0] / sc["velocity"], velocity[1] / sc["velocity"]], [omega / sc["omega"]],
                 [np.cos(heading), np.sin(heading)], list(np.asarray(wheels, np.float64) / sc["wheels"]),
                 [1.0 if collided else 0.0], list(beams / lid["max_range"])]
        if lay["guide"][1] > lay["guide"][0]:
            if waypoint is None or path_length is None:
                raise ValueError("this policy observes a path hint: pass waypoint=(x, y) and path_length=m "
                                 "(docs/deploy.md, 'Path hint')")
            parts.append([*bearing(*waypoint), path_length / sc["position"]])
        if pending is not None:
            pending = np.asarray(pending, np.float64).reshape(-1)
            if pending.shape != (self.action_size,):
                raise ValueError(f"pending has {pending.size} values: the action commanded at the last step has "
                                 f"{self.action_size} (the policy's action size)")
        pend = lay.get("pending", [0, 0])
        if pend[1] > pend[0]:
            if pending is None:
                raise ValueError("this policy observes the pending action: pass pending=the action commanded at "
                                 "the last step (docs/deploy.md)")
            parts.append(list(np.clip(pending, -1.0, 1.0)))
        esc = lay.get("escape", [0, 0])
        if esc[1] > esc[0]:
            now, here = self.clean_scan(ranges), np.array([x, y, heading], np.float64)
            before, there = self._previous(prev_ranges, prev_pose, self._seen, now, here)
            flt, lead = self.scan_filter(), None
            if flt.escape_after_pending:  # The chosen action starts after the pending one.
                if pending is None:
                    raise ValueError("this policy's escapes start after the pending action: pass pending=the "
                                     "action commanded at the last step (docs/deploy.md)")
                lead = self._execute(pending)[0]
            self._seen = (now, here)
            parts.append(list(flt.escape_features(now, before, here, there, lead)))
        gx, gy = (float(v) for v in goal)
        parts.append([gx / sc["position"], gy / sc["position"], np.hypot(gx - x, gy - y) / sc["position"],
                      *bearing(gx, gy)])
        obs = np.concatenate([np.asarray(p, np.float64) for p in parts]).astype(np.float32)
        assert obs.shape == (self.obs_size,), (obs.shape, self.obs_size)
        return obs

    def _execute(self, action) -> tuple[np.ndarray, np.ndarray]:
        return execute(action, self.metadata["action"])

    def command(self, action, ranges=None, pose=None, prev_ranges=None,
                prev_pose=None) -> tuple[np.ndarray, np.ndarray]:
        """(body twist (3,) or (..., 3) vx, vy m/s and omega rad/s in the robot frame, wheel speeds rad/s).

        What the env executes for `action` (`kinematics.execute`): clip to [-1, 1], scale by the
        velocity bounds (unicycle: vy = 0), inverse kinematics, scale all three wheels together so
        none exceeds the wheel limit, forward kinematics. Send the twist (e.g. geometry_msgs/Twist)
        or the wheel speeds.

        A policy trained with the scan-only safety filter (metadata env.safety_filter and
        env.safety_source "scan") needs `ranges` (num_beams,) m, the raw scan the observation was
        built from, and `pose` (3,) x, y, heading, the odometry pose it was taken at: the twist is
        then filtered as the env filters it (`ScanFilter`, `otd3_jax.env.safety.scan_filter`),
        against the previous call's scan and pose (or `prev_ranges`, `prev_pose` when given, both
        or neither; the first call after `reset_filter` uses the current ones: nothing moves, where
        the env holds a second reading of the standing robot's scan: pass the sensor's previous
        frame to match it). `last_overridden` says whether the filter replaced the twist. An oracle
        filter (the simulator's truth) is not part of this: a robot has no equivalent of it
        (docs/deploy.md).
        """
        body, wheels = self._execute(action)
        env = self.metadata["env"]
        self.last_overridden = False
        if not (env.get("safety_filter") and env.get("safety_source", "oracle") == "scan"):
            return body, wheels
        if ranges is None or pose is None:
            raise ValueError("this policy's safety filter reads the scan: pass ranges=(num_beams,) m and "
                             "pose=(x, y, heading) (odometry) to command")
        if np.ndim(action) != 1:
            raise ValueError(f"command with the scan filter takes one action (A,), got shape {np.shape(action)}")
        ranges = self.clean_scan(ranges)
        pose = np.asarray(pose, np.float64)
        prev_ranges, prev_pose = self._previous(prev_ranges, prev_pose, self._prev, ranges, pose)
        body, wheels, self.last_overridden = self.scan_filter()(ranges, prev_ranges, pose, prev_pose, body, wheels)
        self._prev = (ranges, pose)
        return body, wheels

    def _previous(self, prev_ranges, prev_pose, last, ranges: np.ndarray, pose: np.ndarray):
        """The previous raw scan (num_beams,) and its odometry pose (3,) for the scan filter's two-scan view:
        the ones given (both or neither), else `last` (the previous call's), else this scan and pose
        (`ranges`, cleaned, and `pose`: nothing moves)."""
        if (prev_ranges is None) != (prev_pose is None):
            given, missing = ("prev_ranges", "prev_pose") if prev_pose is None else ("prev_pose", "prev_ranges")
            raise ValueError(f"{given} was passed without {missing}: pass prev_ranges=(num_beams,) m and "
                             "prev_pose=(x, y, heading) together, or neither (the last call's are used)")
        if prev_ranges is None:
            return (ranges, pose) if last is None else last
        there = np.asarray(prev_pose, np.float64)
        if there.shape != (3,):
            raise ValueError(f"prev_pose must be (x, y, heading), shape (3,); got shape {there.shape}")
        if np.shape(prev_ranges) != ranges.shape:
            raise ValueError(f"prev_ranges must be one scan of shape {ranges.shape}; got shape {np.shape(prev_ranges)}")
        return self.clean_scan(prev_ranges), there

    def scan_filter(self) -> "ScanFilter":
        """The metadata's `ScanFilter` (constants only), built once and shared by `observation` and `command`."""
        if self._scan_filter is None:
            self._scan_filter = ScanFilter(self.metadata)
        return self._scan_filter

    def reset_filter(self) -> None:
        """Forget the previous scan (after the robot was moved by hand, or at start)."""
        self._prev = self._seen = None

    def clean_scan(self, ranges) -> np.ndarray:
        """Raw scans (..., num_beams) in metres, cleaned: NaN, inf and beyond range -> max_range; negatives -> 0."""
        lid = self.metadata["observation"]["lidar"]
        r = np.asarray(ranges, np.float64)
        if r.shape[-1:] != (lid["num_beams"],):
            raise ValueError(f"scan of shape {r.shape}: the policy needs {lid['num_beams']} beams "
                             f"(resample the sensor to the angles in metadata['observation']['lidar'])")
        return np.clip(np.nan_to_num(r, nan=lid["max_range"], posinf=lid["max_range"]), 0.0, lid["max_range"])


def execute(action, act: dict) -> tuple[np.ndarray, np.ndarray]:
    """`kinematics.execute` for actions (..., A) under the metadata's `action` block: (body twist (..., 3),
    wheel speeds (..., 3)), float64."""
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    if act["mode"] == "omni":
        body = a * np.asarray(act["scale"], np.float64)
    else:
        body = np.stack([a[..., 0] * act["scale"][0], np.zeros_like(a[..., 0]), a[..., 1] * act["scale"][1]], -1)
    kin = act["kinematics"]
    wheels = body @ np.asarray(kin["inverse_matrix"]).T
    peak = np.max(np.abs(wheels), axis=-1, keepdims=True)
    wheels = wheels * np.minimum(1.0, kin["wheel_limit"] / np.maximum(peak, 1e-9))
    return wheels @ np.asarray(kin["forward_matrix"]).T, wheels


def integrate(pose: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
    """`kinematics.integrate`: the pose (3, ...) after dt under a constant body twist (3, ...) (exact arc)."""
    vx, vy, w = twist[0], twist[1], twist[2]
    th = pose[2]
    dth = w * dt
    small = np.abs(dth) < 1e-6
    safe = np.where(small, 1.0, dth)
    sa = np.where(small, 1.0 - dth ** 2 / 6.0, np.sin(safe) / safe)
    ca = np.where(small, dth / 2.0, (1.0 - np.cos(safe)) / safe)
    dx, dy = (vx * sa - vy * ca) * dt, (vx * ca + vy * sa) * dt
    c, s = np.cos(th), np.sin(th)
    return np.stack([pose[0] + c * dx - s * dy, pose[1] + s * dx + c * dy, wrap_angle(th + dth)])


class ScanFilter:
    """The scan-only safety filter in NumPy (`otd3_jax.env.safety`, docs/method.md D6): a pure function of
    the current and previous scan, their odometry poses and the twist; its constants from the metadata."""

    def __init__(self, metadata: dict):
        env, lid = metadata["env"], metadata["observation"]["lidar"]
        sf = env["scan_filter"]
        self.n, self.rmax = int(lid["num_beams"]), float(lid["max_range"])
        self.sectors, self.gate_speed, self.tol = int(sf["sectors"]), float(sf["gate_speed"]), float(sf["tolerance"])
        self.dt, self.horizon, self.fallback = float(env["dt"]), int(env["safety_horizon"]), env["safety_fallback"]
        self.need = float(env["robot_radius"]) + float(env["safety_margin"])
        self.radius = float(env["robot_radius"])
        self.directions = int(sf["evade_directions"])
        self.escape_cap = float(sf.get("escape_cap", 1.0))  # Observed escapes (observe_escape) only.
        # The escapes start after the pending action (exports before 2026-12-24: no such option).
        self.escape_after_pending = bool(sf.get("escape_after_pending", False))
        # Exports written before the deadband (2026-12-18) have no deadband: noise-free sensors.
        self.deadband = float(sf.get("deadband_sigmas", 0.0))
        self.order = int(sf.get("rate_order", 1))  # Before it: the sector's nearest return.
        self.noise_std, self.noise_rel = (float(v) for v in sf.get("range_noise", (0.0, 0.0)))
        self.action = metadata["action"]
        self.angles = 2.0 * np.pi * np.arange(self.n) / self.n
        # Exports written before segment motion (2026-12-18) predict with range rates only.
        self.motion_model = sf.get("motion", "rate")
        self.seg = sf.get("segment", {})
        self.despike = bool(sf.get("despike", False))  # Exports before 2026-12-18's despike: none.
        self.half_beam = bool(sf.get("half_beam_sectors", False))

    def _jump(self, r) -> np.ndarray:
        """`safety.segment_jump`: the range difference that separates two surfaces near range r."""
        return self.seg["jump"] + 3.0 * np.sqrt(2.0) * (self.noise_std + self.noise_rel * r)

    def bridged(self, ranges) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ranges with single-beam outliers bridged, returns, bridged) (`safety.bridged`)."""
        hit = (ranges < self.rmax) & (ranges >= self.radius)
        rl, rr, hl, hr = np.roll(ranges, 1), np.roll(ranges, -1), np.roll(hit, 1), np.roll(hit, -1)
        mid = 0.5 * (rl + rr)
        jump = self._jump(mid)
        out = hl & hr & (np.abs(rl - rr) <= jump) & (~hit | (np.abs(ranges - mid) > jump))
        return np.where(out, mid, ranges), hit, out

    def _segments(self, ranges, pose) -> tuple[np.ndarray, ...]:
        """(segment per beam (N,), MAX_SEGMENTS where none; centre x, y (K,); candidate (K,); beams (K,);
        extent (K,)) (`safety.segments`)."""
        g, k = self.seg, int(self.seg["max_segments"])
        r, hit, over = self.bridged(ranges)
        member = hit | over
        r_left, m_left = np.roll(r, 1), np.roll(member, 1)
        start = member & (~m_left | (np.abs(r - r_left) > self._jump(np.minimum(r, r_left))))
        starts = np.cumsum(start)
        seg = np.maximum(np.where(starts == 0, starts[-1], starts) - 1, 0)
        seg = np.where(member & (seg < k), seg, k)
        ang = pose[2] + self.angles
        px, py = pose[0] + r * np.cos(ang), pose[1] + r * np.sin(ang)
        count = np.bincount(seg, minlength=k + 1)[:k].astype(float)
        cx = np.bincount(seg, px, minlength=k + 1)[:k] / np.maximum(count, 1.0)
        cy = np.bincount(seg, py, minlength=k + 1)[:k] / np.maximum(count, 1.0)
        inside = seg < k
        far2, occluded = np.zeros(k), np.zeros(k, bool)
        d2 = np.zeros(self.n)
        d2[inside] = (px[inside] - cx[seg[inside]]) ** 2 + (py[inside] - cy[seg[inside]]) ** 2
        np.maximum.at(far2, seg[inside], d2[inside])
        end = member & np.roll(~member | start, -1)
        r_occ = np.where(member, r, np.where(ranges < self.rmax, ranges, 1e6))
        occ = (start & (np.roll(r_occ, 1) < r)) | (end & (np.roll(r_occ, -1) < r))
        np.logical_or.at(occluded, seg[inside], occ[inside])
        ox, oy = cx - pose[0], cy - pose[1]
        push = g["depth"] / np.maximum(np.sqrt(ox * ox + oy * oy), 1e-3)
        cx, cy = cx + push * ox, cy + push * oy
        # "occluded" false or absent (exports before 2026-12-24): foreground segments only.
        cand = (count >= g["min_beams"]) & (far2 <= g["max_radius"] ** 2) & (~occluded | g.get("occluded", False))
        return seg, cx, cy, cand, count, np.sqrt(far2)

    def segment_motion(self, ranges, prev, pose, prev_pose) -> tuple[np.ndarray, np.ndarray]:
        """(world velocity (N, 2) m/s per current return, associated (N,) bool) (`safety.segment_motion`)."""
        k = int(self.seg["max_segments"])
        seg, cx, cy, cand, count, extent = self._segments(ranges, pose)
        _, qx, qy, qcand, qcount, qextent = self._segments(prev, prev_pose)
        d2 = (cx[:, None] - qx[None, :]) ** 2 + (cy[:, None] - qy[None, :]) ** 2
        d2 = np.where(cand[:, None] & qcand[None, :], d2, 1e6)
        back = np.argmin(d2, axis=1)
        mutual = np.argmin(d2, axis=0)[back] == np.arange(k)
        gate = self.gate_speed * self.dt + self.tol
        assoc = mutual & (d2.min(axis=1) <= gate * gate)
        dx, dy = cx - qx[back], cy - qy[back]
        rng = np.sqrt((cx - pose[0]) ** 2 + (cy - pose[1]) ** 2)
        spread, lost = np.sqrt(2.0), 0.0  # centroid_noise false or absent (exports before 2026-12-23).
        if self.seg.get("centroid_noise", False):
            n0, n1 = qcount[back], count
            spread = np.sqrt(1.0 / np.maximum(n0, 1.0) + 1.0 / np.maximum(n1, 1.0))
            lost = np.abs(n1 - n0) / np.maximum(np.maximum(n0, n1), 1.0) * np.maximum(extent, qextent[back])
        still = self.seg["centroid_tol"] + self.deadband * spread * (self.noise_std + self.noise_rel * rng) + lost
        moving = assoc & (dx * dx + dy * dy > still * still)
        vel = np.concatenate([np.where(moving[:, None], np.stack([dx, dy], -1) / self.dt, 0.0), np.zeros((1, 2))])
        return vel[seg], np.append(assoc, False)[seg]

    def _nearest(self, values: np.ndarray, member: np.ndarray) -> np.ndarray:
        """The rate_order smallest (S, k), ascending, of values (S, N) where member (`safety.nearest`)."""
        return np.sort(np.where(member, values, self.rmax), axis=-1)[:, :self.order]

    def _previous_in_frame(self, prev, prev_pose, pose) -> np.ndarray:
        hit = prev < self.rmax
        wx = prev_pose[0] + prev * np.cos(prev_pose[2] + self.angles)
        wy = prev_pose[1] + prev * np.sin(prev_pose[2] + self.angles)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        dx, dy = wx - pose[0], wy - pose[1]
        lx, ly = c * dx + s * dy, c * dy - s * dx
        rho = np.sqrt(lx * lx + ly * ly)
        # Sectors span their beams +- half a beam (exports since 2026-12-24; before: from the first beam on).
        shift = np.pi / self.n if self.half_beam else 0.0
        sector = np.minimum(np.floor(((np.arctan2(ly, lx) + shift) % (2.0 * np.pi)) * (self.sectors / (2.0 * np.pi))),
                            self.sectors - 1).astype(int)
        member = (sector[None, :] == np.arange(self.sectors)[:, None]) & hit[None, :]
        return self._nearest(np.broadcast_to(rho[None, :], member.shape), member)

    def motion(self, ranges, prev, pose, prev_pose) -> tuple[np.ndarray, np.ndarray]:
        """(closing rate per beam (num_beams,) m/s, confirmed returns (num_beams,) bool) (`safety.scan_motion`)."""
        before = self._previous_in_frame(prev, prev_pose, pose)
        per = self.n // self.sectors
        now = self._nearest(ranges.reshape(self.sectors, per), np.ones((self.sectors, per), bool))
        gate = self.gate_speed * self.dt + self.tol
        jump = now - before
        deadband = self.deadband * np.sqrt(2.0) * (self.noise_std + self.noise_rel * np.minimum(now, before))
        seen = (now < self.rmax) & (before < self.rmax)
        moving = seen & (np.abs(jump) <= gate) & (np.abs(jump) > deadband)
        rate = np.where(moving, np.minimum(jump, 0.0), 0.0).max(-1) / self.dt
        confirmed = (ranges < self.rmax) & (ranges >= self.radius) & (ranges >= np.repeat(before[:, 0], per) - gate)
        return np.repeat(rate, per), confirmed

    def clearance(self, ranges, prev, pose, prev_pose, bodies, lead=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(free, steps clear, clearance), each (C,), for body twists (C, 3) (`safety.scan_clearance`); `lead`
        (3,): a body twist held for one dt before they start (every check one dt later), or None."""
        if self.despike:
            ranges, prev = self.bridged(ranges)[0], self.bridged(prev)[0]
        twist = bodies.T
        t0 = 0.0 if lead is None else self.dt
        start = pose if lead is None else integrate(pose, np.asarray(lead, np.float64), self.dt)
        poses = [integrate(np.broadcast_to(start[:, None], twist.shape), twist, self.dt)]
        for _ in range(1, self.horizon):
            poses.append(integrate(poses[-1], twist, self.dt))
        rate, confirmed = self.motion(ranges, prev, pose, prev_pose)
        vel = np.zeros((self.n, 2))
        if self.motion_model != "rate":
            vel, assoc = self.segment_motion(ranges, prev, pose, prev_pose)
            rate = np.where(assoc, 0.0, rate) if self.motion_model == "both" else np.zeros_like(rate)
        cos_a, sin_a = np.cos(pose[2] + self.angles), np.sin(pose[2] + self.angles)

        def gap2(qx, qy, rng, t=0.0):
            wx, wy = pose[0] + rng * cos_a + vel[:, 0] * t, pose[1] + rng * sin_a + vel[:, 1] * t
            d2 = (qx[:, None] - wx) ** 2 + (qy[:, None] - wy) ** 2
            return np.min(np.where(confirmed, d2, 1e6), axis=-1)

        now = gap2(poses[0][0], poses[0][1], ranges + rate * t0, t0)
        free = np.sqrt(now) >= self.need
        if self.fallback == "evade":
            rows = np.stack([gap2(q[0], q[1], ranges + rate * ((k + 1) * self.dt + t0), (k + 1) * self.dt + t0)
                             for k, q in enumerate(poses)])
            rows[0] = np.minimum(rows[0], now)
        else:
            rows = now[None]
        clear = np.sqrt(np.minimum.accumulate(rows, axis=0))
        return free, np.sum(clear >= self.need, axis=0), clear[-1]

    def escapes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The evasive fallback's fixed candidates (`safety.escape_twists`): zero, then the full-speed
        body-frame translations, each (body (3,), wheels (3,))."""
        size = int(self.action["size"])
        out = [(np.zeros(3), np.zeros(3))]
        for a in 2.0 * np.pi * np.arange(self.directions if size == 3 else 1) / self.directions:
            out.append(execute(np.array([np.cos(a), np.sin(a), 0.0][:size]), self.action))
        return out

    def escape_features(self, ranges, prev, pose, prev_pose, lead=None) -> np.ndarray:
        """`safety.escape_features`: for zero and each escape translation, the share of the horizon it
        stays clear (0 unless free after dt), then its clearance beyond the margin up to escape_cap over it;
        `lead` (3,): the pending body twist they start after (escape_after_pending), or None."""
        free, steps, clear = self.clearance(ranges, prev, pose, prev_pose, np.stack([b for b, _ in self.escapes()]),
                                            lead)
        share = np.where(free, steps, 0) / self.horizon
        return np.concatenate([share, np.clip(clear - self.need, 0.0, self.escape_cap) / self.escape_cap])

    def __call__(self, ranges, prev, pose, prev_pose, body, wheels) -> tuple[np.ndarray, np.ndarray, bool]:
        """(body (3,), wheels (3,), overridden) for the twist body (3,) with wheel speeds (3,) (`safety.select_twist`)."""
        cands = [(body, wheels)] + (self.escapes() if self.fallback == "evade" else [])
        free, steps, clear = self.clearance(ranges, prev, pose, prev_pose, np.stack([b for b, _ in cands]))
        if free[0] and steps[0] == self.horizon:
            return body, wheels, False
        if self.fallback == "stop":
            return np.zeros(3), np.zeros(3), True
        best, best_key, own = (np.zeros(3), np.zeros(3)), (0, -1e6), False
        for i, (b, w) in enumerate(cands):  # The policy's own twist first, kept on ties.
            if free[i] and steps[i] >= 1 and (steps[i] > best_key[0] or (steps[i] == best_key[0] and clear[i] > best_key[1])):
                best, best_key, own = (b, w), (steps[i], clear[i]), i == 0
        return best[0], best[1], not own


def main(argv: list[str] | None = None) -> int:
    """`python otd3_runtime.py policy.npz obs.npy out.npy`: actions for saved observations (N, D)."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 3:
        print("usage: python otd3_runtime.py POLICY.npz OBS.npy OUT.npy", file=sys.stderr)
        return 2
    policy = Policy.load(args[0])
    np.save(args[2], policy(np.load(args[1], allow_pickle=False)), allow_pickle=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
