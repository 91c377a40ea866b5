"""What an audit reports: `Finding`s of named kinds, each with a score in [0, 1] and a sentence."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pandas as pd

# Kinds of findings. Most name an index row (and can be excluded from training); clock offsets,
# calibrations and duplicated stream timestamps are about a camera, a robot or a whole stream.
LED_LABEL = "led_label"
LED_LAG = "led_lag"
CLOCK_OFFSET = "clock_offset"
MOCAP_GAP = "mocap_gap"
MOCAP_JUMP = "mocap_jump"
MOCAP_HELD = "mocap_held"
PROJECTED_OUTSIDE = "projected_outside"
PROJECTED_INSIDE = "projected_inside"
CALIBRATION = "calibration"
DUPLICATE_TIMESTAMP = "duplicate_timestamp"
OUT_OF_ORDER = "out_of_order"
BAD_IMAGE = "bad_image"


@dataclass(frozen=True)
class Kind:
    name: str
    group: str  # "leds", "mocap", "projection" or "data"
    title: str  # what the kind means, for the review page and the docs
    score: str  # what its score says


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind(
            LED_LABEL,
            "leds",
            "the model confidently sees this visible, camera-facing LED in the other state",
            "posterior probability that the label of this LED message is wrong, from the "
            "model's scores on that LED's on- and off-labelled messages",
        ),
        Kind(
            LED_LAG,
            "leds",
            "the LED label is stale: it changes only after the measured clock offset",
            "share of the offsets the data cannot tell apart at which the label is stale",
        ),
        Kind(
            CLOCK_OFFSET,
            "leds",
            "the LED labels are shifted in time against the camera",
            "probability that the offset lies within the tolerance of the estimate",
        ),
        Kind(
            MOCAP_GAP,
            "mocap",
            "motion capture has no sample for longer than a frame period around this frame",
            "1 - frame period / gap",
        ),
        Kind(
            MOCAP_JUMP,
            "mocap",
            "motion capture jumps faster than the robot can move next to this frame",
            "1 - speed bound / measured speed",
        ),
        Kind(
            MOCAP_HELD,
            "mocap",
            "the frame is outside the robot's mocap span: its pose was held, not interpolated",
            "1 - exp(-time to the nearest sample / frame period)",
        ),
        Kind(
            PROJECTED_OUTSIDE,
            "projection",
            "mocap puts the peer outside the image, the model confidently sees it inside",
            "posterior probability that 'not in view' is wrong, from the model's presence "
            "scores on in-view and out-of-view frames",
        ),
        Kind(
            PROJECTED_INSIDE,
            "projection",
            "mocap puts the peer inside the image, the model confidently sees nothing",
            "posterior probability that 'in view' is wrong, from the model's presence scores "
            "on in-view and out-of-view frames",
        ),
        Kind(
            CALIBRATION,
            "projection",
            "the model's position is off the projection by the same amount at every distance",
            "share of bootstrap resamples with an offset above the bound",
        ),
        Kind(
            DUPLICATE_TIMESTAMP,
            "data",
            "another message of the same topic has the same timestamp",
            "1",
        ),
        Kind(
            OUT_OF_ORDER,
            "data",
            "the frame was written after a frame with a later timestamp",
            "1",
        ),
        Kind(
            BAD_IMAGE,
            "data",
            "the frame's image does not decode, is cut off or has the wrong size",
            "1",
        ),
    )
}


@dataclass(frozen=True)
class Finding:
    """One thing an audit found. Row-level findings name an index row; others name none.

    `subject` says what in the row (or stream) it is about: an LED name for LED kinds, a robot id
    for mocap kinds, a topic for stream timestamps. (recording, row, kind, subject, camera) is
    the finding's identity: a review of it holds when the audit runs again.
    """

    kind: str
    score: float  # in [0, 1]: how sure the audit is that this is a fault
    explanation: str  # one sentence a reviewer can check against the frame
    row: int | None = None
    frame: int | None = None
    camera: str | None = None
    peer: str | None = None
    t_ns: int | None = None
    subject: str | None = None
    data: dict[str, Any] = field(default_factory=dict)  # numbers behind the explanation

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown finding kind {self.kind!r}; kinds: {', '.join(KINDS)}")
        if not 0.0 <= self.score <= 1.0:
            raise ValueError(f"score of a {self.kind} finding must be in [0, 1], got {self.score}")


IDENTITY = ("row", "frame", "camera", "peer", "t_ns")


def records(rows: pd.DataFrame, *extra: str) -> list[dict[str, Any]]:
    """Index rows as dicts of their identity columns (and `extra` ones): far cheaper than
    iterrows or iloc when an audit turns thousands of rows into findings."""
    return rows[[*IDENTITY, *extra]].to_dict("records")


def row_finding(
    index_row: pd.Series | dict[str, Any],
    kind: str,
    score: float,
    explanation: str,
    subject: str | None = None,
    **data: Any,
) -> Finding:
    """A finding about one index row (its frame, camera, peer and time copied from the index)."""
    return Finding(
        kind=kind,
        score=float(min(1.0, max(0.0, score))),
        explanation=explanation,
        row=int(index_row["row"]),
        frame=int(index_row["frame"]),
        camera=str(index_row["camera"]),
        peer=str(index_row["peer"]),
        t_ns=int(index_row["t_ns"]),
        subject=subject,
        data=data,
    )


def seconds(t_ns: int, t0_ns: int) -> str:
    """A recording time as seconds since its first frame, for explanations."""
    return f"{(t_ns - t0_ns) / 1e9:.2f} s"
