"""Random navigation of the robots, their LED schedules, motion capture and lighting over time.

Each stream is generated on its own (from its own Generator) so that faults can later be injected
into one without touching the others: the true trajectories, the mocap samples drawn from them,
and the LED states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ledpretext.geometry import wrap_angle
from ledpretext.synth.scene import ROBOT_RADIUS, Scene

MAX_SPEED = 0.5  # [m/s]
MIN_SPEED = 0.2
CLEARANCE = 0.03  # kept between a robot's footprint and obstacles or walls [m]
ROBOT_GAP = 0.15  # kept between the two robots' footprints [m]
LOOK_OFFSET = 0.4  # when looking at the peer, the aim is off by up to this [rad]


@dataclass
class Trajectories:
    """True planar trajectories sampled at the simulation rate (linear/slerp in between)."""

    robot_ids: list[str]
    t_ns: np.ndarray  # (N,) int64
    xy: np.ndarray  # (R, N, 2) base position [m]
    yaw: np.ndarray  # (R, N) [rad], unwrapped
    look_at_peer: np.ndarray  # (R, N) bool: the policy was in its look-at-peer mode

    def positions(self, r: int) -> np.ndarray:
        return np.concatenate([self.xy[r], np.zeros((len(self.t_ns), 1))], axis=1)

    def quats(self, r: int) -> np.ndarray:
        return Rotation.from_euler("z", self.yaw[r][:, None]).as_quat()

    def poses_at(self, r: int, t_ns: np.ndarray) -> np.ndarray:
        """(M, 4, 4) true base poses at arbitrary times.

        Linear in position and yaw between samples: for rotations about z this is exactly the
        reader's slerp (`geometry.interpolate_poses`), without its per-call cost.
        """
        t = np.clip(np.asarray(t_ns, np.int64), self.t_ns[0], self.t_ns[-1])
        right = np.clip(np.searchsorted(self.t_ns, t), 1, len(self.t_ns) - 1)
        left = right - 1
        span = (self.t_ns[right] - self.t_ns[left]).astype(np.float64)
        s = ((t - self.t_ns[left]).astype(np.float64) / span)[:, None]
        xy = self.xy[r, left] * (1 - s) + self.xy[r, right] * s
        yaw = self.yaw[r, left] * (1 - s[:, 0]) + self.yaw[r, right] * s[:, 0]
        T = np.zeros((len(t), 4, 4))
        c, sn = np.cos(yaw), np.sin(yaw)
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -sn, sn, c
        T[:, 2, 2] = T[:, 3, 3] = 1.0
        T[:, :2, 3] = xy
        return T

    def yaw_rate_at(self, r: int, t_ns: np.ndarray) -> np.ndarray:
        rate = np.gradient(self.yaw[r], self.t_ns.astype(np.float64) * 1e-9)
        return np.interp(t_ns.astype(np.float64), self.t_ns.astype(np.float64), rate)


class _Obstacles:
    """Signed distances from a point to the obstacles and walls, with the direction away."""

    def __init__(self, scene: Scene) -> None:
        self.half = scene.size / 2
        fps = scene.obstacle_footprints()
        self.circles = [
            ((float(c[0]), float(c[1])), float(s[0])) for kind, c, _, s in fps if kind == "circle"
        ]
        self.boxes = [
            ((float(c[0]), float(c[1])), math.cos(yaw), math.sin(yaw), float(s[0]), float(s[1]))
            for kind, c, yaw, s in fps
            if kind == "box"
        ]

    def distance(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Smallest signed distance from p to anything solid, and the unit direction away from it."""
        # Plain floats: this runs several times per robot and simulation step.
        px, py = float(p[0]), float(p[1])
        best, ax, ay = self.half - abs(px), -math.copysign(1.0, px), 0.0
        if self.half - abs(py) < best:
            best, ax, ay = self.half - abs(py), 0.0, -math.copysign(1.0, py)
        for (cx, cy), r in self.circles:
            dx, dy = px - cx, py - cy
            n = math.hypot(dx, dy)
            if n - r < best:
                best, ax, ay = n - r, dx / max(n, 1e-9), dy / max(n, 1e-9)
        for (cx, cy), cs, sn, hx, hy in self.boxes:
            dx, dy = px - cx, py - cy
            lx, ly = cs * dx + sn * dy, -sn * dx + cs * dy
            qx, qy = abs(lx) - hx, abs(ly) - hy
            ox, oy = max(qx, 0.0), max(qy, 0.0)
            out = math.hypot(ox, oy)
            dist = out + min(max(qx, qy), 0.0)
            if dist < best:
                if out > 0:
                    gx, gy = math.copysign(ox, lx) / out, math.copysign(oy, ly) / out
                elif qx > qy:
                    gx, gy = math.copysign(1.0, lx), 0.0
                else:
                    gx, gy = 0.0, math.copysign(1.0, ly)
                best, ax, ay = dist, cs * gx - sn * gy, sn * gx + cs * gy
        return best, np.array([ax, ay])

    def free(self, p: np.ndarray, margin: float) -> bool:
        return self.distance(p)[0] >= ROBOT_RADIUS + margin


@dataclass
class _Agent:
    p: np.ndarray
    yaw: float
    v: np.ndarray
    w: float = 0.0
    goal: np.ndarray | None = None
    speed: float = 0.3
    deadline: float = 0.0
    mode_peer: bool = False
    mode_until: float = 0.0
    yaw_target: float = 0.0
    yaw_target_until: float = 0.0
    w_max: float = 1.0
    look_offset: float = 0.0


def simulate(
    scene: Scene,
    robot_ids: list[str],
    duration_s: float,
    rate_hz: float,
    peer_bias: float,
    rng: np.random.Generator,
    start_ns: int = 0,
) -> Trajectories:
    """Random-waypoint navigation with obstacle avoidance and a look-at-the-peer mode.

    Each robot drives (omnidirectionally, 0.2-0.5 m/s) to random free waypoints, sometimes pausing,
    and independently turns its body: for 2-6 s at a time it either tracks the peer (with
    probability `peer_bias`, aiming up to LOOK_OFFSET off so the peer lands across the image) or
    turns to random headings. Robots never enter obstacles, walls or each other.
    """
    world = _Obstacles(scene)
    n = int(math.floor(duration_s * rate_hz)) + 1
    dt = 1.0 / rate_hz
    t_ns = start_ns + np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    agents: list[_Agent] = []
    for _ in robot_ids:
        for _ in range(10000):
            p = rng.uniform(-scene.size / 2, scene.size / 2, 2)
            far = all(np.linalg.norm(p - a.p) > 1.0 for a in agents)
            if world.free(p, 0.1) and far:
                break
        else:
            raise RuntimeError("could not place the robots in the room: too many obstacles")
        agents.append(_Agent(p, float(rng.uniform(-np.pi, np.pi)), np.zeros(2)))
    xy = np.zeros((len(agents), n, 2))
    yaw = np.zeros((len(agents), n))
    look = np.zeros((len(agents), n), bool)
    for i in range(n):
        t = i * dt
        for r, a in enumerate(agents):
            xy[r, i], yaw[r, i], look[r, i] = a.p, a.yaw, a.mode_peer
        for r, a in enumerate(agents):
            others = [b.p for k, b in enumerate(agents) if k != r]
            _step_translation(a, others, world, t, dt, rng, scene.size)
            watched = any(b.mode_peer for k, b in enumerate(agents) if k != r)
            _step_yaw(a, others, watched, t, dt, peer_bias, rng)
    return Trajectories(list(robot_ids), t_ns, xy, yaw, look)


def _step_translation(
    a: _Agent,
    others: list[np.ndarray],
    world: _Obstacles,
    t: float,
    dt: float,
    rng: np.random.Generator,
    size: float,
) -> None:
    if a.goal is None or t > a.deadline or math.hypot(*(a.goal - a.p)) < 0.08:
        if rng.random() < 0.2:  # pause where it is
            a.goal = a.p.copy()
            a.deadline = t + rng.uniform(0.5, 3.0)
        else:
            for _ in range(200):
                g = rng.uniform(-size / 2, size / 2, 2)
                if world.free(g, 0.08):
                    break
            a.goal = g
            a.speed = float(rng.uniform(MIN_SPEED, MAX_SPEED))
            a.deadline = t + float(np.linalg.norm(g - a.p)) / a.speed * 2.0 + 4.0
    to_goal = a.goal - a.p
    dist = math.hypot(to_goal[0], to_goal[1])
    v_des = to_goal / dist * a.speed * min(1.0, dist / 0.3) if dist > 1e-6 else np.zeros(2)
    # Repulsion from obstacles, walls and the peer.
    d, away = world.distance(a.p)
    margin = d - ROBOT_RADIUS
    if margin < 0.3:
        v_des = v_des + 0.6 * (0.3 - margin) / 0.3 * away
    for q in others:
        diff = a.p - q
        norm = math.hypot(diff[0], diff[1])
        gap = norm - 2 * ROBOT_RADIUS
        if gap < 0.6:
            v_des = v_des + 0.7 * (0.6 - gap) / 0.6 * diff / max(norm, 1e-9)
    speed = math.hypot(v_des[0], v_des[1])
    if speed > MAX_SPEED:
        v_des *= MAX_SPEED / speed
    a.v = a.v + (v_des - a.v) * min(1.0, dt / 0.35)
    p_new = a.p + a.v * dt
    blocked = not world.free(p_new, CLEARANCE) or any(
        math.hypot(p_new[0] - q[0], p_new[1] - q[1]) < 2 * ROBOT_RADIUS + ROBOT_GAP for q in others
    )
    if blocked:
        a.v = np.zeros(2)
        a.goal = None  # replan from here
    else:
        a.p = p_new


def _step_yaw(
    a: _Agent,
    others: list[np.ndarray],
    watched: bool,
    t: float,
    dt: float,
    peer_bias: float,
    rng: np.random.Generator,
) -> None:
    if t >= a.mode_until:
        a.mode_peer = bool(others) and bool(rng.random() < _look_probability(peer_bias, watched))
        a.mode_until = t + rng.uniform(2.0, 6.0)
        a.look_offset = rng.uniform(-LOOK_OFFSET, LOOK_OFFSET)
        a.w_max = rng.uniform(0.6, 2.0)
        a.yaw_target_until = t
    if a.mode_peer:
        d = others[0] - a.p
        target = math.atan2(d[1], d[0]) + a.look_offset
    else:
        if t >= a.yaw_target_until:
            a.yaw_target = a.yaw + rng.uniform(-np.pi, np.pi)
            a.yaw_target_until = t + rng.uniform(1.0, 4.0)
        target = a.yaw_target
    error = float(wrap_angle(target - a.yaw))
    w_cmd = float(np.clip(2.5 * error, -a.w_max, a.w_max))
    a.w += (w_cmd - a.w) * min(1.0, dt / 0.25)
    a.yaw += a.w * dt


def _look_probability(peer_bias: float, watched: bool) -> float:
    """Chance to start looking at the peer, so that the share of time spent looking is peer_bias.

    Robots avoid looking at each other at the same time where the bias allows it: two robots that
    face each other only ever see fronts, which would skew the viewing headings towards psi = 0.
    With p = peer_bias and modes of equal mean length, the stationary share x = x a + (1 - x) b is
    p for b = min(1, p / (1 - p)) when not watched and a = max(0, (2p - 1) / p) when watched.
    """
    p = peer_bias
    if p >= 1.0:
        return 1.0
    if watched:
        return max(0.0, (2 * p - 1) / p) if p > 0 else 0.0
    return min(1.0, p / (1 - p))


# --- streams ---------------------------------------------------------------------------------


@dataclass
class MocapStream:
    """Motion-capture samples of one robot (what the recording's pose topic carries)."""

    t_ns: np.ndarray  # (N,) int64
    position: np.ndarray  # (N, 3) [m]
    quat_xyzw: np.ndarray  # (N, 4)


def mocap_stream(
    traj: Trajectories, r: int, noise_m: float, noise_deg: float, rng: np.random.Generator
) -> MocapStream:
    """The true trajectory plus small Gaussian noise (position per axis, rotation per axis)."""
    pos = traj.positions(r) + rng.normal(0.0, noise_m, (len(traj.t_ns), 3))
    jitter = Rotation.from_rotvec(rng.normal(0.0, math.radians(noise_deg), (len(traj.t_ns), 3)))
    quat = (jitter * Rotation.from_euler("z", traj.yaw[r][:, None])).as_quat()
    return MocapStream(traj.t_ns.copy(), pos, quat)


@dataclass
class LedStream:
    """LED states of one robot: states[k] holds from t_ns[k] on."""

    t_ns: np.ndarray  # (K,) int64
    states: np.ndarray  # (K, n_leds) bool

    def at(self, t_ns: int) -> np.ndarray:
        k = int(np.searchsorted(self.t_ns, t_ns, side="right")) - 1
        return self.states[max(k, 0)]


def led_stream(
    n_leds: int,
    start_ns: int,
    end_ns: int,
    period_s: float,
    offset_s: float,
    p_on: float,
    rng: np.random.Generator,
    jitter_s: float = 0.0,
) -> LedStream:
    """Re-randomize every LED (on with probability p_on, independently) every period_s.

    The first state holds from start_ns; changes come at start + offset + k * period, each moved
    by up to +-jitter_s (uniform; drawn after the states, so jitter 0 gives the same stream).
    """
    period_ns = int(round(period_s * 1e9))
    first = start_ns + int(round(offset_s * 1e9)) % period_ns
    ticks = [start_ns] + [t for t in range(first, end_ns + 1, period_ns) if t > start_ns]
    t = np.array(ticks, np.int64)
    states = rng.random((len(t), n_leds)) < p_on
    if jitter_s > 0 and len(t) > 1:
        shift = rng.uniform(-jitter_s, jitter_s, len(t) - 1) * 1e9
        t[1:] = np.clip(t[1:] + np.round(shift).astype(np.int64), start_ns + 1, end_ns)
    return LedStream(t, states)


@dataclass
class LightingDrift:
    """Slow drifts of brightness and colour temperature, plus per-camera white balance."""

    amplitude: float  # relative brightness swing
    temperature: float  # relative red-blue swing
    freqs: np.ndarray  # (2, K) [Hz]
    phases: np.ndarray  # (2, K)
    white_balance: dict[str, np.ndarray]  # per camera BGR gain

    def gain_bgr(self, camera: str, t_s: float) -> tuple[float, float, float]:
        waves = np.sin(2 * np.pi * self.freqs * t_s + self.phases).mean(axis=1)
        level = 1.0 + self.amplitude * waves[0]
        warm = self.temperature * waves[1]
        wb = self.white_balance.get(camera, np.ones(3))
        g = level * wb * np.array([1.0 - warm, 1.0, 1.0 + warm])
        return (float(g[0]), float(g[1]), float(g[2]))


def lighting_drift(variation: float, cameras: list[str], rng: np.random.Generator) -> LightingDrift:
    k = 3
    freqs = 1.0 / rng.uniform(20.0, 240.0, (2, k))
    phases = rng.uniform(0, 2 * np.pi, (2, k))
    wb = {c: 1.0 + rng.uniform(-0.04, 0.04, 3) * variation for c in cameras}
    return LightingDrift(0.45 * variation, 0.12 * variation, freqs, phases, wb)
