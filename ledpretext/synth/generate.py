"""SynthConfig and generate(): a synthetic two-robot recording, written as MCAP, plus its truth."""

from __future__ import annotations

import heapq
import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from tqdm import tqdm

from ledpretext import geometry
from ledpretext.errors import ConfigError
from ledpretext.fsio import atomic_output, check_output_folder
from ledpretext.robots import ROBOMASTER_CAMERA, CameraIntrinsics, RobotDescription, robomaster_s1
from ledpretext.synth import faults, policy
from ledpretext.synth.faults import FaultConfig
from ledpretext.synth.render import Lighting, Renderer, RobotState
from ledpretext.synth.scene import FLOOR_STYLES, Scene, build_scene

ROBOT_IDS = ("RM1", "RM2")
FloorChoice = Literal["random", "tiles", "wood", "carpet", "concrete"]
START_NS = 1_704_067_200_000_000_000  # 2024-01-01T00:00:00Z: a plausible wall-clock epoch


@dataclass
class SynthConfig:
    """What `ledpretext synth` generates. Defaults give about half the frames with the peer in view."""

    minutes: float = 10.0  # recording length [min]
    seed: int = 0  # one seed fixes everything: room, obstacles, paths, LEDs, lighting, noise
    width: int = 640  # image width [px]; other sizes scale the RoboMaster intrinsics
    height: int = 360  # image height [px]
    fps: float = 3.0  # frame rate of each robot's camera [Hz]
    mocap_hz: float = 50.0  # motion-capture rate, also the simulation step [Hz]
    led_period_s: float = 5.0  # each robot re-randomizes its LEDs this often [s]
    # Each LED change moves by up to +-this [s]. 0 keeps the changes in lock-step with the frame
    # clock (5 s = 15 frames at 3 Hz), which pins an LED/camera clock offset only to a frame.
    led_jitter_s: float = 0.0
    led_on_probability: float = 0.5  # chance that an LED is on after a re-randomization
    peer_bias: float = 0.4  # share of time a robot's policy turns to look at the peer (0..1)
    lighting_variation: float = 0.5  # 0: constant light; 1: strong brightness/colour drifts
    n_obstacles: int = 4  # free-standing boxes and cylinders in the room
    clutter: float = 0.5  # 0..1: wall furniture, posters, tape and cables on the floor
    room_size_m: float = 4.0  # the room is a square of this side [m]
    floor: FloorChoice = "random"  # floor material; "random" picks one from the seed
    mocap_noise_m: float = 0.0001  # motion-capture position noise, std per axis [m]
    mocap_noise_deg: float = 0.01  # motion-capture rotation noise, std per axis [deg]
    noise_std: float = 2.0  # sensor noise, std in 8-bit levels
    motion_blur: bool = True  # blur frames along the image motion while the robot turns
    exposure_s: float = 0.01  # exposure time for the motion blur [s]
    jpeg_quality: int = 88  # JPEG quality of the recorded frames (1-100)
    led_rgb: tuple[int, int, int] = (255, 40, 30)  # colour of a lit LED (RGB)
    # Faults written into the recorded label streams (LEDs, mocap, calibration); see faults.py.
    faults: FaultConfig = field(default_factory=FaultConfig)

    def __post_init__(self) -> None:
        checks: list[tuple[str, bool, str]] = [
            # Upper bounds keep a typo from filling the disk or memory: a day of frames, 4K.
            ("minutes", 0 < self.minutes <= 24 * 60, "must be in (0, 1440]"),
            ("seed", 0 <= self.seed < 2**32, "must be in [0, 2**32)"),
            ("width", 16 <= self.width <= 4096, "must be in [16, 4096]"),
            ("height", 16 <= self.height <= 4096, "must be in [16, 4096]"),
            ("fps", 0 < self.fps <= 240, "must be in (0, 240]"),
            ("mocap_hz", self.fps <= self.mocap_hz <= 1000, "must be in [fps, 1000]"),
            ("led_period_s", 0 < self.led_period_s <= 3600, "must be in (0, 3600]"),
            (
                "led_jitter_s",
                0 <= self.led_jitter_s < self.led_period_s / 2,
                "must be in [0, led_period_s / 2)",
            ),
            ("led_on_probability", 0 <= self.led_on_probability <= 1, "must be in [0, 1]"),
            ("peer_bias", 0 <= self.peer_bias <= 1, "must be in [0, 1]"),
            ("lighting_variation", 0 <= self.lighting_variation <= 1, "must be in [0, 1]"),
            ("n_obstacles", 0 <= self.n_obstacles <= 12, "must be in [0, 12]"),
            ("clutter", 0 <= self.clutter <= 1, "must be in [0, 1]"),
            ("room_size_m", 2.5 <= self.room_size_m <= 20, "must be in [2.5, 20]"),
            (
                "floor",
                self.floor in ("random", *FLOOR_STYLES),
                f"must be one of random, {', '.join(FLOOR_STYLES)}",
            ),
            ("mocap_noise_m", 0 <= self.mocap_noise_m <= 1, "must be in [0, 1]"),
            ("mocap_noise_deg", 0 <= self.mocap_noise_deg <= 180, "must be in [0, 180]"),
            ("noise_std", 0 <= self.noise_std <= 255, "must be in [0, 255]"),
            ("exposure_s", 0 <= self.exposure_s <= 1, "must be in [0, 1]"),
            ("jpeg_quality", 1 <= self.jpeg_quality <= 100, "must be in [1, 100]"),
            (
                "led_rgb",
                len(self.led_rgb) == 3 and all(0 <= c <= 255 for c in self.led_rgb),
                "must be three values in [0, 255]",
            ),
        ]
        for name, ok, problem in checks:
            if not ok:
                raise ConfigError(f"{problem}, got {getattr(self, name)!r}", field=name)
        self.faults.validate(self.duration_s, ROBOT_IDS)

    @property
    def duration_s(self) -> float:
        return self.minutes * 60.0


@dataclass
class Synth:
    """Everything a recording is made of, before anything is rendered or written."""

    config: SynthConfig
    robots: list[RobotDescription]
    cam: CameraIntrinsics
    scene: Scene
    trajectories: policy.Trajectories
    mocap: dict[str, policy.MocapStream]
    leds: dict[str, policy.LedStream]
    lighting: policy.LightingDrift
    frame_times: dict[str, np.ndarray]  # per camera robot, int64 ns
    renderer: Renderer
    recorded: Recorded  # what the label topics carry: the streams above with the faults injected


@dataclass
class Recorded:
    """The streams as written to the recording (equal to the true ones without faults)."""

    mocap: dict[str, policy.MocapStream]
    leds: dict[str, policy.LedStream]
    cam: CameraIntrinsics  # calibration written for every camera
    flipped: dict[str, np.ndarray]  # per robot (K, n) bool: LED message states inverted
    dropouts_ns: dict[str, list[tuple[int, int]]]  # per robot: dropped mocap spans [start, end)


def camera_for(width: int, height: int) -> CameraIntrinsics:
    if (width, height) == (ROBOMASTER_CAMERA.width, ROBOMASTER_CAMERA.height):
        return ROBOMASTER_CAMERA
    return ROBOMASTER_CAMERA.scaled(width, height)


def prepare(config: SynthConfig) -> Synth:
    """Build the scene and every stream from the seed (independent Generators per stream)."""
    scene_rng, path_rng, led_rng, mocap_rng, light_rng = np.random.default_rng(config.seed).spawn(5)
    robots = [robomaster_s1(rid) for rid in ROBOT_IDS]
    cam = camera_for(config.width, config.height)
    scene = build_scene(
        scene_rng,
        robots,
        size=config.room_size_m,
        n_obstacles=config.n_obstacles,
        clutter=config.clutter,
        floor_style=None if config.floor == "random" else config.floor,
    )
    traj = policy.simulate(
        scene,
        list(ROBOT_IDS),
        config.duration_s,
        config.mocap_hz,
        config.peer_bias,
        path_rng,
        start_ns=START_NS,
    )
    end_ns = int(traj.t_ns[-1])
    mocap = {
        rid: policy.mocap_stream(traj, r, config.mocap_noise_m, config.mocap_noise_deg, mocap_rng)
        for r, rid in enumerate(ROBOT_IDS)
    }
    # The two robots' LED schedules are offset by half a period.
    leds = {
        rid: policy.led_stream(
            len(robots[r].leds),
            START_NS,
            end_ns,
            config.led_period_s,
            r * config.led_period_s / 2,
            config.led_on_probability,
            led_rng,
            jitter_s=config.led_jitter_s,
        )
        for r, rid in enumerate(ROBOT_IDS)
    }
    lighting = policy.lighting_drift(config.lighting_variation, list(ROBOT_IDS), light_rng)
    # Unsynchronized cameras: RM2 runs half a frame after RM1, neither on the mocap clock.
    period_ns = 1e9 / config.fps
    frame_times = {}
    for r, rid in enumerate(ROBOT_IDS):
        offset = int(0.0513e9 + r * (period_ns / 2 + 0.0071e9))
        n = int((end_ns - START_NS - offset) // period_ns) + 1
        frame_times[rid] = START_NS + offset + np.round(np.arange(n) * period_ns).astype(np.int64)
    renderer = Renderer(
        scene,
        cam,
        noise_std=config.noise_std,
        motion_blur=config.motion_blur,
        exposure_s=config.exposure_s,
        led_rgb=config.led_rgb,
        seed=config.seed,
    )
    recorded = inject_faults(config, mocap, leds, cam)
    return Synth(
        config, robots, cam, scene, traj, mocap, leds, lighting, frame_times, renderer, recorded
    )


def inject_faults(
    config: SynthConfig,
    mocap: dict[str, policy.MocapStream],
    leds: dict[str, policy.LedStream],
    cam: CameraIntrinsics,
) -> Recorded:
    """The recorded streams: config.faults applied to the true ones (a Generator of its own, so
    the faults never change the frames, poses or LED states a clean twin of this seed gets)."""
    f = config.faults
    rng = np.random.default_rng([config.seed, 0xFA17])
    recorded_leds, flipped = {}, {}
    for rid in ROBOT_IDS:
        stream, flipped[rid] = faults.flip_led_states(leds[rid], f.flip_led_share, rng)
        recorded_leds[rid] = faults.delay_led_stream(stream, f.led_delay_s)
    spans = [(START_NS + int(a * 1e9), START_NS + int(b * 1e9)) for a, b in f.mocap_dropouts]
    dropped = set(f.mocap_dropout_robots or ROBOT_IDS)
    dropouts = {rid: spans if rid in dropped else [] for rid in ROBOT_IDS}
    recorded_mocap = {rid: faults.drop_mocap(mocap[rid], dropouts[rid]) for rid in ROBOT_IDS}
    for rid, stream in recorded_mocap.items():
        if not len(stream.t_ns):
            raise ConfigError(
                f"the dropouts remove every pose sample of {rid}", field="faults.mocap_dropouts"
            )
    recorded_cam = faults.perturb_calibration(cam, f.calibration_shift_px, f.calibration_scale)
    return Recorded(recorded_mocap, recorded_leds, recorded_cam, flipped, dropouts)


def render_frame(synth: Synth, camera: str, t_ns: int, frame_number: int) -> tuple[bytes, dict]:
    """Render and encode one frame of `camera` at t_ns; returns the JPEG and its truth rows."""
    cfg = synth.config
    rids = list(ROBOT_IDS)
    poses = {rid: synth.trajectories.poses_at(r, np.array([t_ns]))[0] for r, rid in enumerate(rids)}
    states = [RobotState(rid, poses[rid], synth.leds[rid].at(t_ns).tolist()) for rid in rids]
    r_cam = rids.index(camera)
    yaw_rate = float(synth.trajectories.yaw_rate_at(r_cam, np.array([t_ns]))[0])
    gain = synth.lighting.gain_bgr(camera, (t_ns - START_NS) * 1e-9)
    rng = np.random.default_rng([cfg.seed, r_cam, frame_number])
    frame = synth.renderer.render(camera, states, Lighting(gain), yaw_rate, rng)
    jpeg = synth.renderer.encode(frame, cfg.jpeg_quality)
    return jpeg, truth_rows(synth, camera, t_ns, poses, states, frame)


def truth_rows(
    synth: Synth, camera: str, t_ns: int, poses: dict, states: list[RobotState], frame: Any
) -> dict:
    desc = {d.robot_id: d for d in synth.robots}
    cam_desc = desc[camera]
    assert cam_desc.camera_mount is not None
    T_world_cam = geometry.camera_poses(poses[camera][None], cam_desc.camera_mount)
    rows = []
    for state in states:
        peer = state.robot_id
        if peer == camera:
            continue
        T_peer = poses[peer][None]
        u, v, depth, trusted = geometry.project_robot(
            T_world_cam, T_peer, desc[peer].reference_point, synth.cam
        )
        psi = geometry.viewing_heading(T_peer, T_world_cam)
        visible = geometry.robot_visible(u, v, trusted, synth.cam)
        facing = geometry.leds_facing_camera(psi, desc[peer].leds)[0] & visible[0]
        seen = frame.robots[peer]
        row: dict[str, Any] = {
            "t_ns": int(t_ns),
            "camera": camera,
            "peer": peer,
            "u": float(u[0]),
            "v": float(v[0]),
            "depth": float(depth[0]),
            "psi": float(psi[0]),
            "visible": bool(visible[0]),
            "peer_pixels": seen.pixels,
            "peer_pixels_unoccluded": seen.pixels_unoccluded,
            "occluded_fraction": (1.0 - seen.pixels / seen.pixels_unoccluded)
            if seen.pixels_unoccluded
            else float("nan"),
        }
        for k, led in enumerate(desc[peer].leds):
            row[f"led_{led.name}"] = bool(state.leds[k])
        for k, led in enumerate(desc[peer].leds):
            row[f"facing_{led.name}"] = bool(facing[k])
        for k, led in enumerate(desc[peer].leds):
            row[f"seen_{led.name}"] = bool(seen.led_seen[k])
        rows.append(row)
    return {"rows": rows}


def geometric_truth(synth: Synth) -> pd.DataFrame:
    """Per (frame, peer): u, v, depth, psi, visible from the true poses, without rendering.

    Cheap (no pixels): what `generate` returns minus the occlusion columns; for planning and for
    measuring the visible share of a configuration.
    """
    desc = {d.robot_id: d for d in synth.robots}
    blocks = []
    for r, cam_id in enumerate(ROBOT_IDS):
        t = synth.frame_times[cam_id]
        mount = desc[cam_id].camera_mount
        assert mount is not None
        T_cam = geometry.camera_poses(synth.trajectories.poses_at(r, t), mount)
        for p, peer_id in enumerate(ROBOT_IDS):
            if peer_id == cam_id:
                continue
            T_peer = synth.trajectories.poses_at(p, t)
            u, v, depth, trusted = geometry.project_robot(
                T_cam, T_peer, desc[peer_id].reference_point, synth.cam
            )
            blocks.append(
                pd.DataFrame(
                    {
                        "t_ns": t,
                        "camera": cam_id,
                        "peer": peer_id,
                        "u": u,
                        "v": v,
                        "depth": depth,
                        "psi": geometry.viewing_heading(T_peer, T_cam),
                        "visible": geometry.robot_visible(u, v, trusted, synth.cam),
                        "look_at_peer": np.interp(
                            t, synth.trajectories.t_ns, synth.trajectories.look_at_peer[r]
                        )
                        > 0.5,
                    }
                )
            )
    return pd.concat(blocks, ignore_index=True).sort_values(["t_ns", "camera"], ignore_index=True)


def _events(synth: Synth) -> Iterator[tuple[int, int, str, str, int]]:
    """All recorded messages in time order: (t_ns, kind rank, kind, robot, index in its stream)."""

    def stream(times: np.ndarray, rank: int, kind: str, rid: str) -> Iterator:
        return ((int(t), rank, kind, rid, i) for i, t in enumerate(times))

    streams = []
    for rid in ROBOT_IDS:
        streams.append(stream(synth.recorded.mocap[rid].t_ns, 0, "pose", rid))
        streams.append(stream(synth.recorded.leds[rid].t_ns, 1, "leds", rid))
        streams.append(stream(synth.frame_times[rid], 2, "image", rid))
    return heapq.merge(*streams)


def generate(config: SynthConfig, path: str | Path, progress: bool = True) -> pd.DataFrame:
    """Write a synthetic recording to `path` (MCAP) and return the renderer's truth per frame.

    One row per (camera frame, peer): t_ns, camera, peer, u, v, depth, psi, visible (reference
    point in the image and in front, as geometry.robot_visible), peer_pixels and
    peer_pixels_unoccluded (how much of the peer the frame shows, and would without occluders),
    occluded_fraction, led_<name> (the peer's LED states), facing_<name> (as the index defines
    it), seen_<name> (the LED is drawn, facing the camera and not hidden), and what the injected
    faults did (see `fault_columns`).

    `path` appears only when the whole recording is written (through a temporary file beside
    it); a folder that does not exist is refused before anything is rendered.
    """
    from ledpretext.recording import RecordingWriter

    check_output_folder(path, "out")
    synth = prepare(config)
    cams = {rid: synth.recorded.cam for rid in ROBOT_IDS}
    metadata = {
        "source": "ledpretext.synth",
        "synth_config": json.dumps(asdict(config), sort_keys=True),
        "floor": synth.scene.floor_style,
    }
    rows: list[dict] = []
    n_frames = sum(len(t) for t in synth.frame_times.values())
    frame_number = {rid: 0 for rid in ROBOT_IDS}
    with (
        # the bar closes on the way out, before the CLI prints an error as the last line;
        # a temporary file until the last frame: a failure leaves no recording that looks whole
        tqdm(total=n_frames, desc="synth", unit="frame", disable=not progress) as bar,
        atomic_output(path, make_parents=False) as partial,
        RecordingWriter(partial, robots=synth.robots, cameras=cams, metadata=metadata) as writer,
    ):
        for t, _, kind, rid, i in _events(synth):
            if kind == "pose":
                m = synth.recorded.mocap[rid]
                writer.write_pose(rid, t, m.position[i], m.quat_xyzw[i])
            elif kind == "leds":
                writer.write_leds(rid, t, synth.recorded.leds[rid].states[i].tolist())
            else:
                jpeg, truth = render_frame(synth, rid, t, frame_number[rid])
                frame_number[rid] += 1
                writer.write_image(rid, t, jpeg)
                rows.extend(truth["rows"])
                bar.update(1)
    return fault_columns(synth, pd.DataFrame(rows))


def fault_columns(synth: Synth, truth: pd.DataFrame) -> pd.DataFrame:
    """Add what the faults did to each truth row: label_<name> (the LED label the recording gives,
    -1 before the first LED message), flipped_<name> (the message in force had that LED inverted),
    cam_mocap_dropped / peer_mocap_dropped (the frame time is inside a dropped mocap span)."""
    if not len(truth):
        return truth
    out = truth.copy()
    t = out["t_ns"].to_numpy(np.int64)
    names = synth.robots[0].led_names
    labels = np.zeros((len(out), len(names)), np.int8)
    flipped = np.zeros((len(out), len(names)), bool)
    for rid in ROBOT_IDS:
        sel = (out["peer"] == rid).to_numpy()
        states, k = faults.state_at(t[sel], synth.recorded.leds[rid])
        labels[sel] = states
        flipped[sel] = np.where(
            k[:, None] >= 0, synth.recorded.flipped[rid][np.maximum(k, 0)], False
        )
    for j, name in enumerate(names):
        out[f"label_{name}"] = labels[:, j]
        out[f"flipped_{name}"] = flipped[:, j]
    for role in ("camera", "peer"):
        dropped = np.zeros(len(out), bool)
        for rid in ROBOT_IDS:
            sel = (out[role] == rid).to_numpy()
            dropped[sel] = faults.in_spans(t[sel], synth.recorded.dropouts_ns[rid])
        out[f"{'cam' if role == 'camera' else 'peer'}_mocap_dropped"] = dropped
    return out


def truth_path(recording: str | Path) -> Path:
    """Where `ledpretext synth` writes a recording's truth table: beside it, `<stem>.truth.parquet`."""
    path = Path(recording)
    return path.with_name(f"{path.stem}.truth.parquet")


def write_truth(truth: pd.DataFrame, recording: str | Path) -> Path:
    """Write `truth` to `truth_path(recording)` through a temporary file: a full disk leaves
    no table that looks whole (OutputError names the file)."""
    out = truth_path(recording)
    with atomic_output(out, make_parents=False) as partial:
        truth.to_parquet(partial, index=False)
    return out
