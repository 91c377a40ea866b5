"""Robot and camera descriptions: the data that says where LEDs sit and how cameras see.

Everything here is loaded from recordings (MCAP metadata, calibration messages) or from files a
user provides; the library never hard-codes a robot. `robomaster_s1()` builds the description of
the paper's robots from the facts in the reference notes, for the synthetic generator.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


class DescriptionError(ValueError):
    """A robot or camera description is malformed."""


@dataclass(frozen=True)
class LedSpec:
    """One robot-mounted LED, in the robot's base frame (x forward, y left, z up)."""

    name: str  # short id, e.g. "bf" (chassis front)
    position: tuple[float, float, float]  # LED centre in the base frame [m]
    azimuth: float  # planar direction the LED faces [rad], 0 = +x (front), +pi/2 = +y (left)
    half_angle: float = math.radians(80.0)  # LED counts as facing the camera within this [rad]


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera with OpenCV's plumb-bob distortion (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=np.float64)

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same lens at another image size (distortion is in normalized units, unchanged)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, self.distortion
        )


@dataclass(frozen=True)
class CameraMount:
    """Static transform from the robot base frame to the camera's optical frame.

    The optical frame follows OpenCV: x right, y down, z forward (the viewing direction).
    """

    translation: tuple[float, float, float]  # camera origin in the base frame [m]
    rotation_xyzw: tuple[float, float, float, float]  # optical frame orientation in the base frame


@dataclass(frozen=True)
class RobotDescription:
    """Everything the method needs to know about one robot."""

    robot_id: str
    leds: tuple[LedSpec, ...]
    # The point whose projection is the robot's image position (u, v), in the base frame [m].
    reference_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_mount: CameraMount | None = None  # None for a robot without a camera
    extra: dict[str, Any] = field(default_factory=dict)  # free-form, kept on round trips

    def __post_init__(self) -> None:
        if not self.robot_id:
            raise DescriptionError("robot description has an empty robot_id")
        names = [led.name for led in self.leds]
        if len(set(names)) != len(names):
            raise DescriptionError(f"robot {self.robot_id!r} has duplicate LED names: {names}")

    @property
    def led_names(self) -> tuple[str, ...]:
        return tuple(led.name for led in self.leds)

    @property
    def led_azimuths(self) -> np.ndarray:
        return np.array([led.azimuth for led in self.leds], dtype=np.float64)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> RobotDescription:
        try:
            leds = tuple(
                LedSpec(
                    name=str(led["name"]),
                    position=_vec(led["position"], 3, f"LED {led.get('name')} position"),
                    azimuth=float(led["azimuth"]),
                    half_angle=float(led.get("half_angle", math.radians(80.0))),
                )
                for led in data["leds"]
            )
            mount = data.get("camera_mount")
            camera_mount = (
                None
                if mount is None
                else CameraMount(
                    translation=_vec(mount["translation"], 3, "camera_mount.translation"),
                    rotation_xyzw=_vec(mount["rotation_xyzw"], 4, "camera_mount.rotation_xyzw"),
                )
            )
            return RobotDescription(
                robot_id=str(data["robot_id"]),
                leds=leds,
                reference_point=_vec(data.get("reference_point", (0, 0, 0)), 3, "reference_point"),
                camera_mount=camera_mount,
                extra=dict(data.get("extra", {})),
            )
        except (KeyError, TypeError) as exc:
            raise DescriptionError(
                f"robot description is missing or has a bad field: {exc}"
            ) from exc

    @staticmethod
    def from_json(text: str) -> RobotDescription:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DescriptionError(f"robot description is not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise DescriptionError("robot description must be a JSON object")
        return RobotDescription.from_dict(data)


def intrinsics_to_dict(cam: CameraIntrinsics) -> dict[str, Any]:
    return asdict(cam)


def intrinsics_from_dict(data: dict[str, Any]) -> CameraIntrinsics:
    try:
        return CameraIntrinsics(
            width=int(data["width"]),
            height=int(data["height"]),
            fx=float(data["fx"]),
            fy=float(data["fy"]),
            cx=float(data["cx"]),
            cy=float(data["cy"]),
            distortion=tuple(float(x) for x in data.get("distortion", (0, 0, 0, 0, 0))),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DescriptionError(f"camera intrinsics are missing or have a bad field: {exc}") from exc


def _vec(value: Any, n: int, what: str) -> tuple[float, ...]:
    out = tuple(float(x) for x in value)
    if len(out) != n:
        raise DescriptionError(f"{what} must have {n} numbers, got {len(out)}")
    return out  # type: ignore[return-value]


# --- The paper's robots (facts from the reference notes), used by the synthetic generator. ---

# Camera intrinsics of the reference calibration at 640x360.
ROBOMASTER_CAMERA = CameraIntrinsics(
    width=640,
    height=360,
    fx=314.267,
    fy=314.248,
    cx=322.317,
    cy=176.740,
    distortion=(-0.07174, 0.03849, -0.00146, 0.000217, -0.03831),
)


def optical_rotation_from_base(tilt_down_deg: float) -> tuple[float, float, float, float]:
    """Quaternion (xyzw) of an optical frame looking along base +x, pitched down by `tilt_down_deg`."""
    from scipy.spatial.transform import Rotation

    # Columns: optical x (right) = -y_base, optical y (down) = -z_base, optical z (fwd) = +x_base.
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pitch = Rotation.from_euler(
        "y", tilt_down_deg, degrees=True
    ).as_matrix()  # +y pitch = nose down
    return tuple(Rotation.from_matrix(pitch @ level).as_quat())  # type: ignore[return-value]


# The six LEDs of the RoboMaster S1 (reference notes): position in the base frame [m], facing
# azimuth and half-angle from the reference code's visibility ranges (bl [35, 145] deg -> 90 +- 55).
_deg = math.radians
ROBOMASTER_LEDS: dict[str, LedSpec] = {
    "bf": LedSpec("bf", (0.166, -0.002, 0.078), 0.0, _deg(80)),
    "bb": LedSpec("bb", (-0.167, -0.002, 0.065), math.pi, _deg(80)),
    "bl": LedSpec("bl", (-0.001, 0.097, 0.065), math.pi / 2, _deg(55)),
    "br": LedSpec("br", (-0.001, -0.097, 0.065), -math.pi / 2, _deg(55)),
    "tl": LedSpec("tl", (-0.002, 0.069, 0.206), math.pi / 2, _deg(90)),
    "tr": LedSpec("tr", (-0.002, -0.069, 0.206), -math.pi / 2, _deg(90)),
}
PAPER_LEDS = ("bf", "bb", "tl", "tr")  # the paper's n = 4; bl and br stay off


def robomaster_s1(
    robot_id: str, tilt_down_deg: float = 8.0, leds: tuple[str, ...] = PAPER_LEDS
) -> RobotDescription:
    """The paper's robot with the LEDs named in `leds` (default: its n=4 layout bf, bb, tl, tr)."""
    unknown = [name for name in leds if name not in ROBOMASTER_LEDS]
    if unknown:
        raise DescriptionError(
            f"the RoboMaster S1 has no LED {unknown[0]!r}; it has {', '.join(ROBOMASTER_LEDS)}"
        )
    return RobotDescription(
        robot_id=robot_id,
        leds=tuple(ROBOMASTER_LEDS[name] for name in leds),
        # The body's visual centre: where a detector's peak belongs (the base origin is on the floor).
        reference_point=(0.0, 0.0, 0.14),
        camera_mount=CameraMount((0.075, 0.0, 0.234), optical_rotation_from_base(tilt_down_deg)),
    )
