"""Fault injection: turn the true streams of a synthetic recording into faulty recorded ones.

The renderer always draws the truth (true poses, true LED states, true intrinsics); only what the
recording's label topics carry is corrupted, so the frames of a faulty recording are the frames of
its clean twin. Each function here is pure: a true stream in, the recorded stream (and what was
changed) out. See docs/audits.md for what the audits are expected to find.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ledpretext.errors import ConfigError
from ledpretext.robots import CameraIntrinsics
from ledpretext.synth.policy import LedStream, MocapStream


@dataclass
class FaultConfig:
    """Faults written into the recording's label streams; the truth table keeps what was injected."""

    # Share of (LED message, LED) pairs whose state is inverted, as a corrupted radio message:
    # the wrong state then holds until that robot's next LED message.
    flip_led_share: float = 0.0
    # Delay of every LED message's timestamp [s]: > 0 = the LED labels lag the images, as radio
    # latency stamped at reception. The first LED state then starts late (labels unknown before).
    led_delay_s: float = 0.0
    # Motion-capture dropouts: (start, end) in seconds from the recording's start; pose samples in
    # [start, end) are not written.
    mocap_dropouts: tuple[tuple[float, float], ...] = ()
    # Robots whose motion capture drops out in those spans; empty = every robot.
    mocap_dropout_robots: tuple[str, ...] = ()
    # Error of the recorded camera calibration: principal point shift (dx, dy) [px at the image
    # size]. The renderer keeps the true intrinsics, so the index projects the peer off by this.
    calibration_shift_px: tuple[float, float] = (0.0, 0.0)
    # Error of the recorded focal lengths, as a factor (1 = none).
    calibration_scale: float = 1.0

    def validate(self, duration_s: float, robot_ids: tuple[str, ...]) -> None:
        if not 0 <= self.flip_led_share < 1:
            raise ConfigError(
                f"must be in [0, 1), got {self.flip_led_share}", field="faults.flip_led_share"
            )
        if abs(self.led_delay_s) >= duration_s:
            raise ConfigError(
                f"must be shorter than the recording ({duration_s:g} s), got {self.led_delay_s}",
                field="faults.led_delay_s",
            )
        for start, end in self.mocap_dropouts:
            if not 0 <= start < end:
                raise ConfigError(
                    f"each dropout needs 0 <= start < end [s], got ({start}, {end})",
                    field="faults.mocap_dropouts",
                )
        unknown = sorted(set(self.mocap_dropout_robots) - set(robot_ids))
        if unknown:
            raise ConfigError(
                f"unknown robots {unknown}; robots: {', '.join(robot_ids)}",
                field="faults.mocap_dropout_robots",
            )
        if not 0.5 <= self.calibration_scale <= 2.0:
            raise ConfigError(
                f"must be in [0.5, 2], got {self.calibration_scale}",
                field="faults.calibration_scale",
            )

    @property
    def any(self) -> bool:
        return self != FaultConfig()


def flip_led_states(
    stream: LedStream, share: float, rng: np.random.Generator
) -> tuple[LedStream, np.ndarray]:
    """Invert each (message, LED) state with probability `share`; returns the stream and the mask."""
    flipped = rng.random(stream.states.shape) < share
    return LedStream(stream.t_ns.copy(), stream.states ^ flipped), flipped


def delay_led_stream(stream: LedStream, delay_s: float) -> LedStream:
    """Every message stamped `delay_s` later (earlier when negative)."""
    shift = int(round(delay_s * 1e9))
    return LedStream(stream.t_ns + shift, stream.states.copy())


def drop_mocap(stream: MocapStream, spans_ns: list[tuple[int, int]]) -> MocapStream:
    """The samples outside every [start, end) span."""
    keep = np.ones(len(stream.t_ns), bool)
    for start, end in spans_ns:
        keep &= ~((stream.t_ns >= start) & (stream.t_ns < end))
    return MocapStream(stream.t_ns[keep], stream.position[keep], stream.quat_xyzw[keep])


def perturb_calibration(
    cam: CameraIntrinsics, shift_px: tuple[float, float], scale: float
) -> CameraIntrinsics:
    """Intrinsics with the principal point moved by `shift_px` and the focal lengths scaled."""
    return dataclasses.replace(
        cam,
        fx=cam.fx * scale,
        fy=cam.fy * scale,
        cx=cam.cx + shift_px[0],
        cy=cam.cy + shift_px[1],
    )


def state_at(t_ns: np.ndarray, stream: LedStream) -> tuple[np.ndarray, np.ndarray]:
    """(states (N, n) as int8 with -1 = no message yet, index of the message in force or -1)."""
    k = np.searchsorted(stream.t_ns, np.asarray(t_ns, np.int64), side="right") - 1
    states = np.where(k[:, None] >= 0, stream.states[np.maximum(k, 0)], False).astype(np.int8)
    states[k < 0] = -1
    return states, k


def in_spans(t_ns: np.ndarray, spans_ns: list[tuple[int, int]]) -> np.ndarray:
    """Which times fall inside any [start, end) span."""
    t = np.asarray(t_ns, np.int64)
    inside = np.zeros(len(t), bool)
    for start, end in spans_ns:
        inside |= (t >= start) & (t < end)
    return inside
