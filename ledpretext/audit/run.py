"""`AuditConfig` (the `ledpretext audit` command's) and the runner: every audit over one recording,
its findings stored in the SQLite store.

`audit_index` is the whole audit as a function of the recording's data (index, raw streams,
predictions) and returns findings and a summary; `run_audit` reads those from a recording and a
checkpoint, then stores the result.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ledpretext.audit import datafaults, leds, mocap, projection
from ledpretext.audit.findings import Finding
from ledpretext.audit.store import AuditStore, now_utc
from ledpretext.config import SEEDS, Range, check_device, check_ranges
from ledpretext.configio import to_dict
from ledpretext.errors import ConfigError
from ledpretext.recording import Recording
from ledpretext.robots import CameraIntrinsics, LedSpec

# Bounds of AuditConfig's numeric fields (led_max_offset_radii may be inf: "anywhere"), far
# beyond useful values but refusing NaN, inf and sizes that would exhaust the machine.
AUDIT_RANGES: dict[str, Range] = {
    "max_speed_m_s": Range(0, 1000, low_open=True),
    "max_yaw_rate_deg_s": Range(0, 100_000, low_open=True),
    "offset_max_ms": Range(0, 60_000, low_open=True),
    "offset_step_ms": Range(0, 60_000, low_open=True),
    "offset_tolerance_ms": Range(0, 60_000, low_open=True),
    "min_offset_ms": Range(0, 60_000),
    "led_presence_quantile": Range(0, 1),
    "min_posterior": Range(0, 1),
    "min_presence_auc": Range(0, 1),
    "min_calibration_offset": Range(0, 1),
    "occlusion_threshold": Range(0, 10, low_open=True),
    "bootstrap": Range(10, 100_000, integer=True),
    "seed": SEEDS,
    "batch_size": Range(1, 4096, integer=True),
}


@dataclass
class AuditConfig:
    """Options of `ledpretext audit RECORDING` (the recording itself is an argument)."""

    # Checkpoints for the audits that need the model (LED labels, clock offset, projection). With
    # several, each row is predicted by one that did not train on it (cross-fitting).
    checkpoint: tuple[Path, ...] = ()
    store: Path = Path("runs/ledpretext.sqlite")  # the project's SQLite store (findings go here)
    images: bool = True  # decode every frame to find undecodable or cut-off images
    max_speed_m_s: float = 4.0  # mocap faster than this between two samples is a jump [m/s]
    max_yaw_rate_deg_s: float = 720.0  # mocap turning faster than this is a jump [deg/s]
    offset_max_ms: float = 1000.0  # LED/camera clock offsets searched: -max .. +max [ms]
    offset_step_ms: float = 5.0  # grid of the offset search [ms]
    offset_tolerance_ms: float = 25.0  # the offset's confidence: P(|error| <= this)
    min_offset_ms: float = 20.0  # smaller offsets are not reported as a fault [ms]
    # LED-label evidence (docs/audits.md): a facing row counts where the model's largest P logit
    # beats this quantile of it on the out-of-view rows (0: every row)
    led_presence_quantile: float = 0.95
    # LED-label evidence: and where the model's heading is within this of the LED's azimuth
    # [deg] (180: any; 90: where the pretext loss trains that LED's map at all, W_l > 0)
    led_max_angle_deg: float = 90.0
    # LED-label evidence: and where the model's P argmax is within this many of the peer's radii
    # (its farthest LED, at the row's depth) of mocap's projection (inf: anywhere)
    led_max_offset_radii: float = 2.0
    # LED-label evidence: read with a significant clock offset undone, so the frames its stale
    # labels cover count as looks at the message their image shows (False: left out)
    undo_offset: bool = True
    # A label is a finding where the label-noise fit puts the probability that it is wrong at
    # least this high: an LED message's state, or mocap's "in view" of a frame (0.5: more likely
    # wrong than right). Above 0.5 because the fit's two classes model neither looks at an LED
    # the image does not show (they read like a dark one) nor a model's misses of a peer it could
    # see; both only lean a right label toward "wrong" (docs/audits.md, "The flag threshold":
    # 0.9 met the flip targets on 17 of 18 model/room pairs, 0.95 on 12)
    min_posterior: float = 0.9
    flip_tta: bool = True  # heading and LED probabilities from the test-time flip (2 passes)
    min_presence_auc: float = 0.75  # the model must tell in-view frames this well (projection)
    min_calibration_offset: float = 0.02  # calibration offsets below this share of the width
    # A missed in-view frame whose lines of sight the other frames' misses mark as blocked at
    # least this much is an occlusion, not a finding (docs/audits.md; above 1: never)
    occlusion_threshold: float = 0.6
    bootstrap: int = 200  # resamples for the offset and calibration intervals
    seed: int = 0  # of the bootstrap resamples
    device: str = "auto"  # torch device for the predictions: "auto", "cpu", "cuda"
    batch_size: int = 64
    progress: bool = True

    def validate(self) -> None:
        for path in self.checkpoint:
            if not Path(path).is_file():
                raise ConfigError(f"no such checkpoint: {path}", field="checkpoint")
        check_ranges(AUDIT_RANGES, self)
        check_device(self.device)
        checks = [
            ("max_speed_m_s", self.max_speed_m_s > 0),
            ("max_yaw_rate_deg_s", self.max_yaw_rate_deg_s > 0),
            ("offset_max_ms", self.offset_max_ms > 0),
            ("offset_step_ms", 0 < self.offset_step_ms <= self.offset_max_ms),
            ("offset_tolerance_ms", self.offset_tolerance_ms > 0),
            ("bootstrap", self.bootstrap >= 10),
            ("batch_size", self.batch_size >= 1),
            ("led_presence_quantile", 0 <= self.led_presence_quantile < 1),
            ("led_max_angle_deg", 0 < self.led_max_angle_deg <= 180),
            ("led_max_offset_radii", self.led_max_offset_radii > 0),  # NaN fails too; inf is fine
            # The offset grid has 2 x max / step points: a million is already slow.
            ("offset_step_ms", self.offset_max_ms / self.offset_step_ms <= 500_000),
            ("min_posterior", 0.5 <= self.min_posterior < 1),
            ("occlusion_threshold", self.occlusion_threshold > 0),
        ]
        for name, ok in checks:
            if not ok:
                raise ConfigError(f"invalid value {getattr(self, name)!r}", field=name)

    def mocap_options(self) -> mocap.MocapOptions:
        return mocap.MocapOptions(self.max_speed_m_s, self.max_yaw_rate_deg_s)

    def offset_options(self) -> leds.OffsetOptions:
        return leds.OffsetOptions(
            max_ms=self.offset_max_ms,
            step_ms=self.offset_step_ms,
            tolerance_ms=self.offset_tolerance_ms,
            min_offset_ms=self.min_offset_ms,
            bootstrap=self.bootstrap,
            seed=self.seed,
        )

    def evidence_options(self) -> leds.LedEvidence:
        return leds.LedEvidence(
            self.led_presence_quantile, self.led_max_angle_deg, self.led_max_offset_radii
        )

    def projection_options(self) -> projection.ProjectionOptions:
        return projection.ProjectionOptions(
            min_auc=self.min_presence_auc,
            min_calibration_offset=self.min_calibration_offset,
            occlusion_threshold=self.occlusion_threshold,
            min_posterior=self.min_posterior,
            bootstrap=self.bootstrap,
            seed=self.seed,
        )


@dataclass
class AuditResult:
    findings: list[Finding]
    summary: dict[str, Any] = field(default_factory=dict)  # JSON-able: what each audit measured

    def counts(self) -> dict[str, int]:
        return dict(Counter(f.kind for f in self.findings))


def audit_index(
    index: pd.DataFrame,
    *,
    led_names: Sequence[str],
    led_events: Mapping[str, tuple[np.ndarray, np.ndarray]],
    poses: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    cameras: Mapping[str, CameraIntrinsics],
    predictions: pd.DataFrame | None = None,
    read_jpeg: Callable[[int], bytes] | None = None,
    config: AuditConfig | None = None,
    led_azimuths: Mapping[str, np.ndarray] | None = None,
    peer_radius_m: Mapping[str, float] | None = None,
) -> AuditResult:
    """Every audit over one recording's data. Without predictions the model audits are skipped;
    without `read_jpeg` the images are not decoded; `led_azimuths` (peer -> its LEDs' azimuths in
    `led_names` order) lets the LED-label audit count only rows where the model's heading faces
    the LED; `peer_radius_m` (peer -> `projection.robot_radius`) lets it count only rows where
    the model's P is on that peer, and the projection audit leave out frames where an out-of-view
    robot still reaches into the image."""
    config = config or AuditConfig()
    index = index.reset_index(drop=True)
    period = leds.frame_period_s(index)
    findings: list[Finding] = []
    notes: list[str] = []
    summary: dict[str, Any] = {"rows": len(index), "frame_period_s": period}

    findings += datafaults.timestamp_findings(index)
    findings += datafaults.stream_timestamp_findings(
        {r: p[0] for r, p in poses.items()}, {r: e[0] for r, e in led_events.items()}
    )
    if read_jpeg is not None:
        findings += datafaults.image_findings(index, read_jpeg, cameras)
    else:
        notes.append("images not decoded")
    if not math.isfinite(period):
        notes.append("fewer than two frames per camera: mocap gaps not judged")
    findings += mocap.mocap_findings(index, poses, period, config.mocap_options())

    if predictions is None:
        notes.append("no checkpoint: LED, clock-offset and projection audits skipped")
    else:
        summary["predictions"] = {
            "rows": int(np.isfinite(predictions.get("u_pred", pd.Series(dtype=float))).sum()),
            "held_out_share": float(predictions["held_out"].mean())
            if "held_out" in predictions and len(predictions)
            else None,
        }
        found, model_notes = _model_audits(
            index, predictions, led_names, led_events, cameras, config, summary, led_azimuths,
            peer_radius_m,
        )  # fmt: skip
        findings += found
        notes += model_notes
    summary["notes"] = notes
    summary["counts"] = dict(Counter(f.kind for f in findings))
    return AuditResult(findings, summary)


def _model_audits(
    index: pd.DataFrame,
    predictions: pd.DataFrame,
    led_names: Sequence[str],
    led_events: Mapping[str, tuple[np.ndarray, np.ndarray]],
    cameras: Mapping[str, CameraIntrinsics],
    config: AuditConfig,
    summary: dict[str, Any],
    led_azimuths: Mapping[str, np.ndarray] | None = None,
    peer_radius_m: Mapping[str, float] | None = None,
) -> tuple[list[Finding], list[str]]:
    """LED, clock-offset and projection audits; what they measured goes into `summary`."""
    findings: list[Finding] = []
    notes: list[str] = []
    estimates = leds.estimate_clock_offsets(
        index, predictions, led_events, led_names, config.offset_options()
    )
    summary["clock_offsets"] = [e.to_dict() for e in estimates]
    findings += leds.clock_offset_findings(estimates)
    stale = leds.stale_label_findings(index, led_events, led_names, estimates)
    findings += stale
    explained = {(int(f.row), str(f.subject)) for f in stale if f.row is not None}
    reach = projection.radius_px(index, cameras, peer_radius_m) if peer_radius_m else None
    looks, threshold, evidence_notes = leds.evidence_rows(
        index, predictions, led_names, led_azimuths, config.evidence_options(), reach
    )
    summary["led_evidence"] = {"presence_threshold": threshold, "looks": int(looks.sum())}
    notes += evidence_notes
    shift = leds.undo_offsets_ns(index, estimates) if config.undo_offset else None
    led_findings, led_stats = leds.led_label_findings(
        index,
        predictions,
        led_names,
        led_events,
        explained,
        looks=looks,
        shift_ns=shift,
        min_posterior=config.min_posterior,
    )
    findings += led_findings
    summary["led_labels"] = [asdict(s) for s in led_stats]
    notes += [f"LED {s.led}: {s.note}" for s in led_stats if s.note]
    if led_findings:
        notes.append(led_message_note(led_stats))

    options = config.projection_options()
    ambiguous = projection.partly_in_view(index, cameras, peer_radius_m) if peer_radius_m else None
    projected, stats, sees = projection.projection_findings(
        index, predictions, options, ambiguous, peer_radius_m
    )
    findings += projected
    widths = {c: cam.width for c, cam in cameras.items()}
    calibration, cal_summary = projection.calibration_findings(
        index, predictions, sees, widths, options
    )
    findings += calibration
    stats.calibration = cal_summary
    summary["projection"] = asdict(stats)
    notes += projection_notes(stats)
    return findings, notes


def led_message_note(stats: Sequence[leds.LedAuditStats]) -> str:
    """The LED-label audit judges messages, not frames: how many rows come from how many."""
    rows = sum(s.flagged_rows for s in stats)
    flagged = sum(s.flagged_messages for s in stats)
    judged = sum(s.messages for s in stats)
    return (
        f"LED labels: {rows} led_label rows come from {flagged} of the {judged} LED messages "
        "judged (a message judged wrong is a finding on every facing row it labels)"
    )


def projection_notes(stats: projection.ProjectionStats) -> list[str]:
    """What the projection audit says beside its findings (shown by the CLI and the Audit page)."""
    notes = [stats.note] if stats.note else []
    if stats.explained_by_occlusion:
        notes.append(
            f"projection: {stats.explained_by_occlusion} in-view frames where the model sees "
            "nothing lie behind something other frames ran into (occluded, not findings)"
        )
    return notes


def audit_recording(
    rec: Recording, predictions: pd.DataFrame | None, config: AuditConfig
) -> AuditResult:
    """Every audit of one open recording, with (or without) a model's per-row predictions."""
    robots = sorted(rec.robots)
    return audit_index(
        rec.index,
        led_names=rec.led_names,
        led_events={r: rec.led_events(r) for r in robots},
        poses={r: rec.poses(r) for r in robots},
        cameras=rec.cameras,
        predictions=predictions,
        read_jpeg=rec.jpeg if config.images else None,
        config=config,
        led_azimuths={r: _azimuths(rec.robots[r].leds, rec.led_names) for r in robots},
        peer_radius_m={r: projection.robot_radius(rec.robots[r]) for r in robots},
    )


def _azimuths(specs: Sequence[LedSpec], names: Sequence[str]) -> np.ndarray:
    """The robot's LED azimuths [rad] in `names` order (NaN for an LED it does not have)."""
    by_name = {led.name: led.azimuth for led in specs}
    return np.array([by_name.get(n, np.nan) for n in names], np.float64)


def run_audit(recording: Path, config: AuditConfig) -> tuple[int, AuditResult]:
    """Audit a recording (with the checkpoints' predictions) and store it; returns the run id."""
    from ledpretext.audit.predictions import predict_rows
    from ledpretext.predictor import resolve_device

    if not Path(recording).is_file():
        raise ConfigError(f"no such recording: {recording}", field="recording")
    config.validate()
    store = AuditStore(config.store)
    started = now_utc()
    with Recording.open(recording) as rec:
        store.check()  # a store that is not SQLite fails now, not after the whole audit
        predictions: pd.DataFrame | None = None
        notes: list[str] = []
        if config.checkpoint:
            predictions, notes = predict_rows(
                rec,
                config.checkpoint,
                device=resolve_device(config.device),
                batch_size=config.batch_size,
                progress=config.progress,
                flip_tta=config.flip_tta,
            )
        result = audit_recording(rec, predictions, config)
    result.summary["checkpoint_notes"] = notes
    run_id = store.save_run(
        Path(recording),
        result.findings,
        started_at=started,
        checkpoints=[str(Path(p).resolve()) for p in config.checkpoint],
        config=to_dict(config),
        summary=result.summary,
    )
    return run_id, result


def format_result(run_id: int, store: Path, recording: Path, result: AuditResult) -> str:
    """The CLI's report: counts per kind, clock offsets, notes."""
    from ledpretext.audit.findings import KINDS

    counts = result.counts()
    lines = [f"audit of {recording}: {len(result.findings)} findings (run {run_id} in {store})"]
    for kind, info in KINDS.items():
        if counts.get(kind):
            top = max(f.score for f in result.findings if f.kind == kind)
            lines.append(f"  {kind:<20} {counts[kind]:>6}  top score {top:.2f}  ({info.title})")
    for e in result.summary.get("clock_offsets", []):
        estimate = leds.OffsetEstimate(**{**e, "ci_ms": tuple(e["ci_ms"])})
        lines.append(f"clock offset {estimate.describe()}")
    for note in result.summary.get("notes", []) + result.summary.get("checkpoint_notes", []):
        lines.append(f"note: {note}")
    return "\n".join(lines)
