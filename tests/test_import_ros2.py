"""`ledpretext import ros2`: bags written here with rosbags import into correct recordings.

The bag is made from a synthetic scene (rendered frames, mocap samples, LED switches) with the
standard message types and the topic names of docs/examples/robomaster_topics.toml, which is the
map the import uses. Header stamps carry the capture times and log times lag behind them, so
only an import that reads the stamps gives the renderer's own labels (within 0.5 px).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from ledpretext.cli import main
from ledpretext.errors import SourceError
from ledpretext.recording import Recording

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from ledpretext.io.ros2 import import_ros2, load_topic_map, parse_topic_map  # noqa: E402
from ledpretext.synth import SynthConfig, prepare, render_frame  # noqa: E402

EXAMPLE_MAP = Path(__file__).parents[1] / "docs" / "examples" / "robomaster_topics.toml"
DRIVER_LED_ORDER = ("bb", "bl", "br", "bf", "tl", "tr")  # what the LED driver publishes
IMAGE_LATENCY_NS = 40_000_000  # log time - capture time of a frame
POSE_LATENCY_NS = 3_000_000
STORE = get_typestore(Stores.ROS2_HUMBLE)
T = STORE.types


@dataclass
class Scene:
    """What the bag is written from: synthetic streams, frames and the renderer's truth."""

    synth: Any
    frames: dict[str, list[tuple[int, bytes]]]
    truth: pd.DataFrame


@pytest.fixture(scope="module")
def scene() -> Scene:
    config = SynthConfig(
        minutes=0.2, width=160, height=90, seed=2, mocap_noise_m=0.0, mocap_noise_deg=0.0
    )
    synth = prepare(config)
    frames: dict[str, list[tuple[int, bytes]]] = {}
    rows = []
    for rid, times in synth.frame_times.items():
        frames[rid] = []
        for k, t in enumerate(times):
            jpeg, truth = render_frame(synth, rid, int(t), k)
            frames[rid].append((int(t), jpeg))
            rows += truth["rows"]
    return Scene(synth, frames, pd.DataFrame(rows))


# --- writing a bag with rosbags ---


def header(t_ns: int, frame_id: str) -> Any:
    stamp = T["builtin_interfaces/msg/Time"](
        sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000
    )
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def transform(t_ns: int, parent: str, child: str, xyz, quat) -> Any:
    return T["geometry_msgs/msg/TransformStamped"](
        header=header(t_ns, parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
        ),
    )


def camera_info(t_ns: int, frame_id: str, cam) -> Any:
    return T["sensor_msgs/msg/CameraInfo"](
        header=header(t_ns, frame_id),
        height=cam.height,
        width=cam.width,
        distortion_model="plumb_bob",
        d=np.array(cam.distortion, dtype=np.float64),
        k=np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1], dtype=np.float64),
        r=np.eye(3).ravel(),
        p=np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0], dtype=np.float64),
        binning_x=0,
        binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def led_array(states: np.ndarray, names: tuple[str, ...]) -> Any:
    by_name = dict(zip(names, states, strict=True))
    data = np.array([int(by_name.get(n, 0)) for n in DRIVER_LED_ORDER], dtype=np.uint8)
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    return T["std_msgs/msg/UInt8MultiArray"](layout=layout, data=data)


def bag_messages(scene: Scene, omit: tuple[str, ...] = ()) -> list[tuple[int, str, str, Any]]:
    """(log time, topic, type, message) for the example map's topics, sorted by log time."""
    synth = scene.synth
    cam = synth.cam
    mount = synth.robots[0].camera_mount
    t0 = int(min(synth.mocap[r].t_ns[0] for r in synth.mocap))
    out: list[tuple[int, str, str, Any]] = []
    # RM1's mount as a two-link static chain: base_link -> camera_link -> optical frame.
    pitch_and_level = Rotation.from_quat(mount.rotation_xyzw)
    level = Rotation.from_matrix([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pitch = pitch_and_level * level.inv()
    static = T["tf2_msgs/msg/TFMessage"](
        transforms=[
            transform(t0, "rm1/base_link", "rm1/camera_link", mount.translation, pitch.as_quat()),
            transform(
                t0, "rm1/camera_link", "rm1/camera_optical_frame", (0, 0, 0), level.as_quat()
            ),
        ]
    )
    out.append((t0, "/tf_static", "tf2_msgs/msg/TFMessage", static))
    for rid, ns in (("RM1", "rm1"), ("RM2", "rm2")):
        info_topic = f"/{ns}/camera/camera_info"
        for t in range(t0, t0 + int(13e9), int(1e9)):  # CameraInfo at 1 Hz
            out.append(
                (
                    t,
                    info_topic,
                    "sensor_msgs/msg/CameraInfo",
                    camera_info(t, f"{ns}/camera_optical_frame", cam),
                )
            )
        mocap = synth.mocap[rid]
        for t, p, q in zip(mocap.t_ns.tolist(), mocap.position, mocap.quat_xyzw, strict=True):
            if rid == "RM1":
                pose = T["geometry_msgs/msg/PoseStamped"](
                    header=header(t, "world"),
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                        orientation=T["geometry_msgs/msg/Quaternion"](
                            x=q[0], y=q[1], z=q[2], w=q[3]
                        ),
                    ),
                )
                out.append(
                    (t + POSE_LATENCY_NS, "/mocap/rm1/pose", "geometry_msgs/msg/PoseStamped", pose)
                )
            else:
                tf = T["tf2_msgs/msg/TFMessage"](
                    transforms=[transform(t, "world", "rm2/base_link", p, q)]
                )
                out.append((t + POSE_LATENCY_NS, "/tf", "tf2_msgs/msg/TFMessage", tf))
        leds = synth.leds[rid]
        names = synth.robots[0].led_names
        for t, states in zip(leds.t_ns.tolist(), leds.states, strict=True):
            out.append((t, f"/{ns}/leds", "std_msgs/msg/UInt8MultiArray", led_array(states, names)))
        for t, jpeg in scene.frames[rid]:
            if rid == "RM1":
                msg = T["sensor_msgs/msg/CompressedImage"](
                    header=header(t, f"{ns}/camera_optical_frame"),
                    format="jpeg",
                    data=np.frombuffer(jpeg, dtype=np.uint8),
                )
                out.append(
                    (
                        t + IMAGE_LATENCY_NS,
                        "/rm1/camera/image_raw/compressed",
                        "sensor_msgs/msg/CompressedImage",
                        msg,
                    )
                )
            else:
                rgb = cv2.cvtColor(
                    cv2.imdecode(np.frombuffer(jpeg, np.uint8), 1), cv2.COLOR_BGR2RGB
                )
                msg = T["sensor_msgs/msg/Image"](
                    header=header(t, f"{ns}/camera_optical_frame"),
                    height=rgb.shape[0],
                    width=rgb.shape[1],
                    encoding="rgb8",
                    is_bigendian=0,
                    step=rgb.shape[1] * 3,
                    data=rgb.reshape(-1),
                )
                out.append(
                    (t + IMAGE_LATENCY_NS, "/rm2/camera/image_raw", "sensor_msgs/msg/Image", msg)
                )
    out = [m for m in out if m[1] not in omit]
    return sorted(out, key=lambda m: m[0])


def write_bag(
    path: Path, messages: list[tuple[int, str, str, Any]], storage: StoragePlugin
) -> Path:
    with Writer(path, version=9, storage_plugin=storage) as writer:
        connections: dict[str, Any] = {}
        for t, topic, msgtype, msg in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=STORE)
            writer.write(connections[topic], t, STORE.serialize_cdr(msg, msgtype))
    return path


@pytest.fixture(scope="module")
def bags(scene: Scene, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bags")
    messages = bag_messages(scene)
    return {
        "mcap": write_bag(folder / "bag_mcap", messages, StoragePlugin.MCAP),
        "sqlite3": write_bag(folder / "bag_sqlite3", messages, StoragePlugin.SQLITE3),
    }


def merged_with_truth(recording: Path, truth: pd.DataFrame) -> pd.DataFrame:
    with Recording.open(recording) as rec:
        index = rec.index
    merged = index.merge(truth, on=["t_ns", "camera", "peer"], suffixes=("", "_truth"))
    assert len(merged) == len(index) == len(truth)
    return merged


# --- what must hold ---


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_imports_with_the_labels_of_the_ground_truth(storage, bags, scene, tmp_path):
    out = tmp_path / "out.mcap"
    report = import_ros2(bags[storage], EXAMPLE_MAP, out)
    assert report.frames == {rid: len(f) for rid, f in scene.frames.items()}
    assert report.reencoded["RM2"] == report.frames["RM2"] and report.reencoded["RM1"] == 0
    assert report.mounts["RM1"].startswith("/tf_static") and report.mounts["RM2"] == "the topic map"
    m = merged_with_truth(out, scene.truth)
    assert m["visible"].tolist() == m["visible_truth"].tolist()
    assert m["visible"].any() and not m["visible"].all()
    seen = m[m["visible"]]
    err_uv = np.hypot(seen["u"] - seen["u_truth"], seen["v"] - seen["v_truth"])
    assert err_uv.max() < 0.5
    err_psi = np.degrees(np.abs(np.angle(np.exp(1j * (m["psi"] - m["psi_truth"])))))
    assert err_psi.max() < 0.5
    for name in ("bf", "bb", "tl", "tr"):
        assert (m[f"led_{name}"] == m[f"led_{name}_truth"].astype(int)).all(), name


def test_frames_pass_through_or_are_re_encoded(bags, scene, tmp_path):
    out = tmp_path / "out.mcap"
    import_ros2(bags["mcap"], EXAMPLE_MAP, out)
    with Recording.open(out) as rec:
        index = rec.index
        rm1 = index[index.camera == "RM1"].iloc[0]
        rm2 = index[index.camera == "RM2"].iloc[0]
        assert rec.jpeg(int(rm1.row)) == scene.frames["RM1"][0][1]  # CompressedImage JPEG as is
        original = cv2.imdecode(np.frombuffer(scene.frames["RM2"][0][1], np.uint8), 1)
        again = cv2.cvtColor(rec.image(int(rm2.row)), cv2.COLOR_RGB2BGR)
        assert np.abs(again.astype(int) - original).mean() < 3  # raw Image re-encoded at q95
        assert rec.cameras["RM1"] == scene.synth.cam


def test_log_times_when_asked(bags, scene, tmp_path):
    tmap = load_topic_map(EXAMPLE_MAP)
    from dataclasses import replace

    out = tmp_path / "log.mcap"
    import_ros2(bags["mcap"], replace(tmap, time="log"), out)
    with Recording.open(out) as rec:
        times = sorted(rec.index[rec.index.camera == "RM1"]["t_ns"].tolist())
    assert times == [t + IMAGE_LATENCY_NS for t, _ in scene.frames["RM1"]]


# --- bad input: one clear error each ---


def test_wrong_message_type_on_a_mapped_topic(bags, tmp_path):
    text = EXAMPLE_MAP.read_text().replace(
        'camera_info = "/rm1/camera/camera_info"', 'camera_info = "/mocap/rm1/pose"'
    )
    (tmp_path / "map.toml").write_text(text)
    with pytest.raises(SourceError) as err:
        import_ros2(bags["mcap"], tmp_path / "map.toml", tmp_path / "out.mcap")
    message = str(err.value)
    assert (
        "topic /mocap/rm1/pose (RM1 camera_info) has type geometry_msgs/msg/PoseStamped" in message
    )
    assert "expected sensor_msgs/msg/CameraInfo" in message
    assert "/rm2/camera/image_raw (sensor_msgs/msg/Image)" in message  # lists the bag's topics


def test_missing_camera_info(scene, tmp_path, capsys):
    bag = write_bag(
        tmp_path / "no_info",
        bag_messages(scene, omit=("/rm2/camera/camera_info",)),
        StoragePlugin.MCAP,
    )
    with pytest.raises(
        SourceError,
        match=r"camera_info topic /rm2/camera/camera_info is not in the bag; the bag has: .*/rm1/camera/camera_info \(sensor_msgs/msg/CameraInfo\)",
    ):
        import_ros2(bag, EXAMPLE_MAP, tmp_path / "out.mcap")
    code = main(
        ["import", "ros2", str(bag), "--map", str(EXAMPLE_MAP), "-o", str(tmp_path / "o.mcap")]
    )
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "/rm2/camera/camera_info" in err


def test_unmapped_topic_and_bad_maps(tmp_path):
    base = {
        "robots": {
            "RM1": {
                "image": "/a",
                "camera_info": "/b",
                "pose": "/c",
                "base_frame": "x",
                "led": {"topic": "/d", "field": "data"},
            },
            "RM2": {
                "image": "/a2",
                "camera_info": "/b2",
                "pose": "/c2",
                "base_frame": "x",
                "led": {"topic": "/d2", "field": "data"},
            },
        }
    }
    assert len(parse_topic_map(base).robots) == 2
    no_image = {
        "robots": {
            **base["robots"],
            "RM2": {k: v for k, v in base["robots"]["RM2"].items() if k != "image"},
        }
    }
    with pytest.raises(SourceError, match=r"\[robots.RM2\] has no 'image'"):
        parse_topic_map(no_image)
    bad_led = {
        "robots": {
            **base["robots"],
            "RM1": {
                **base["robots"]["RM1"],
                "led": {"topic": "/d", "field": "data", "names": ["bf", "xx"]},
            },
        }
    }
    with pytest.raises(SourceError, match=r"led.names has 'xx'"):
        parse_topic_map(bad_led)
    with pytest.raises(SourceError, match="not valid TOML"):
        (tmp_path / "bad.toml").write_text("robots = [")
        load_topic_map(tmp_path / "bad.toml")


def test_led_field_path_that_does_not_exist(bags, tmp_path):
    text = EXAMPLE_MAP.read_text().replace(
        'led = { topic = "/rm1/leds", field = "data"',
        'led = { topic = "/rm1/leds", field = "states"',
    )
    (tmp_path / "map.toml").write_text(text)
    with pytest.raises(
        SourceError,
        match=r"LED topic /rm1/leds of RM1: .*has no field 'states' \(fields: layout, data\)",
    ):
        import_ros2(bags["mcap"], tmp_path / "map.toml", tmp_path / "out.mcap")
