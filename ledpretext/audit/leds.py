"""LED audits: the LED/camera clock offset, stale labels it explains, and LED labels the model
confidently contradicts (pure: index, LED events and predictions in, findings out).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from ledpretext.audit.findings import (
    CLOCK_OFFSET,
    LED_LABEL,
    LED_LAG,
    Finding,
    records,
    row_finding,
)
from ledpretext.audit.labelnoise import label_error_posterior, logit
from ledpretext.audit.predictions import aligned
from ledpretext.geometry import angle_difference

LedEvents = Mapping[str, tuple[np.ndarray, np.ndarray]]  # robot -> (t_ns (K,), states (K, n))


def frame_period_s(index: pd.DataFrame) -> float:
    """Median time between consecutive frames of one camera [s] (NaN with too few frames)."""
    periods = []
    for _, part in index.groupby("camera", sort=True):
        t = np.unique(part["t_ns"].to_numpy())
        if len(t) > 1:
            periods.append(np.diff(t))
    if not periods:
        return float("nan")
    return float(np.median(np.concatenate(periods))) * 1e-9


def lone_visible(index: pd.DataFrame) -> np.ndarray:
    """Rows whose peer is visible and is the only visible peer of its frame.

    The network reads one robot per frame, so its LED readout can be compared with one peer's
    labels only where no other peer is in view.
    """
    visible = index["visible"].to_numpy(bool)
    per_frame = pd.Series(visible).groupby(index["frame"].to_numpy()).transform("sum").to_numpy()
    return visible & (per_frame == 1)


def labels_at(t_ns: np.ndarray, events: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """LED states at times t_ns (any shape): (..., n) int8, -1 before the first message."""
    t_e, states = events
    t = np.asarray(t_ns, np.int64)
    k = np.searchsorted(t_e, t.ravel(), side="right") - 1
    n = states.shape[1]
    out = np.full((t.size, n), -1, np.int8)
    known = k >= 0
    out[known] = states[k[known]].astype(np.int8)
    return out.reshape((*t.shape, n))


# --- the clock offset ---


@dataclass(frozen=True)
class OffsetEstimate:
    """The shift that best aligns one peer's LED label changes with the model's, seen by one camera."""

    camera: str
    peer: str
    offset_ms: float  # > 0: the labels lag the images (label at t = LED state at t - offset)
    ci_ms: tuple[float, float]  # 95% bootstrap interval of the estimate
    resolution_ms: float  # half-width of the correlation's flat top: shifts the data cannot tell
    confidence: float  # probability that the offset lies within the tolerance of the estimate
    correlation: float  # normalized cross-correlation of the changes at the estimate
    n_pairs: int  # consecutive frame pairs with the LED visible in both
    n_changes: int  # label changes within those pairs at the estimate
    significant: bool  # the interval excludes 0, |offset| >= the minimum, correlation > 0
    note: str = ""

    def describe(self) -> str:
        if not self.n_changes:
            return f"{self.camera} -> {self.peer}: no LED change seen in consecutive frames"
        sign = "lag" if self.offset_ms >= 0 else "lead"
        return (
            f"{self.camera} -> {self.peer}: LED labels {sign} the images by "
            f"{abs(self.offset_ms):.0f} ms (95% CI {self.ci_ms[0]:.0f} .. {self.ci_ms[1]:.0f} ms, "
            f"resolution +-{self.resolution_ms:.0f} ms, confidence {self.confidence:.2f}, "
            f"correlation {self.correlation:.2f}, {self.n_changes} label changes)"
        )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class OffsetOptions:
    max_ms: float = 1000.0  # shifts searched: -max .. +max [ms]
    step_ms: float = 5.0  # grid of the search [ms]
    tolerance_ms: float = 25.0  # confidence = P(|true - estimate| <= tolerance)
    min_offset_ms: float = 20.0  # smaller estimates are not reported as a fault
    min_changes: int = 10  # fewer label changes: no estimate worth reporting
    bootstrap: int = 200  # resamples of the frame pairs
    seed: int = 0


def estimate_clock_offsets(
    index: pd.DataFrame,
    predictions: pd.DataFrame,
    events: LedEvents,
    led_names: Sequence[str],
    options: OffsetOptions = OffsetOptions(),
) -> list[OffsetEstimate]:
    """One estimate per (camera, peer) pair: both clocks (camera, LED radio) enter the offset.

    Between consecutive frames f-1, f where an LED faces the camera in both, the model's change
    dm = m_f - m_{f-1} is correlated with the label change dL(d) = L(t_f + d) - L(t_{f-1} + d)
    read from the LED messages shifted by d. With LED changes at random phases to the frames the
    correlation is a triangle peaked at the true offset; changes locked to the frame clock give a
    flat top one frame period wide, reported as the resolution. The estimate is the centre of the
    top; the confidence is the share of bootstrap resamples of the pairs whose estimate lies
    within the tolerance, times tolerance / resolution where the top is wider than that.
    """
    index = index.reset_index(drop=True)  # positions = labels below
    grid = np.arange(-options.max_ms, options.max_ms + options.step_ms / 2, options.step_ms)
    period = frame_period_s(index)
    visible = lone_visible(index)
    out = []
    for (camera, peer), part in index.groupby(["camera", "peer"], sort=True):
        if peer not in events:
            continue
        positions = part.index.to_numpy()
        out.append(
            _estimate_pair(
                str(camera),
                str(peer),
                part,
                visible[positions],
                {k: aligned(predictions, part, f"led_{k}_prob") for k in led_names},
                events[str(peer)],
                led_names,
                grid,
                period,
                options,
            )
        )
    return out


def _estimate_pair(
    camera: str,
    peer: str,
    part: pd.DataFrame,
    visible: np.ndarray,
    probs: Mapping[str, np.ndarray],
    events: tuple[np.ndarray, np.ndarray],
    led_names: Sequence[str],
    grid_ms: np.ndarray,
    period_s: float,
    options: OffsetOptions,
) -> OffsetEstimate:
    t = part["t_ns"].to_numpy(np.int64)
    m = np.stack([probs[k] for k in led_names], axis=1)  # (F, n)
    facing = np.stack([part[f"facing_{k}"].to_numpy(bool) for k in led_names], axis=1)
    usable = facing & visible[:, None] & np.isfinite(m)
    close = np.diff(t) <= 1.5 * period_s * 1e9 if np.isfinite(period_s) else np.ones(len(t) - 1)
    pair_ok = usable[:-1] & usable[1:] & close[:, None]  # (P, n)
    empty = OffsetEstimate(camera, peer, 0.0, (0.0, 0.0), 0.0, 0.0, 0.0, 0, 0, False)
    if len(t) < 2 or not pair_ok.any():
        return _with_note(empty, "no consecutive frames with a facing LED")
    keep = pair_ok.any(axis=1)
    first, second = np.flatnonzero(keep), np.flatnonzero(keep) + 1
    ok = pair_ok[keep]  # (P, n)
    dm = np.where(ok, m[second] - m[first], 0.0)  # (P, n)
    shift = (grid_ms * 1e6).astype(np.int64)
    l0 = labels_at(t[first][:, None] + shift[None], events)  # (P, G, n) int8
    l1 = labels_at(t[second][:, None] + shift[None], events)
    known = (l0 >= 0) & (l1 >= 0) & ok[:, None, :]
    dl = np.where(known, l1 - l0, 0)
    # Per pair: its terms summed over LEDs, so the bootstrap resamples pairs.
    num = (dm[:, None, :] * dl).sum(axis=2)  # (P, G)
    den_m = (np.where(known, dm[:, None, :] ** 2, 0.0)).sum(axis=2)
    den_l = (dl**2).sum(axis=2).astype(np.float64)
    corr = _correlation(num.sum(0), den_m.sum(0), den_l.sum(0))
    rng = np.random.default_rng(options.seed)
    weights = rng.poisson(1.0, (options.bootstrap, len(num))).astype(np.float64)
    boot = _correlation(weights @ num, weights @ den_m, weights @ den_l)  # (B, G)
    best = int(np.nanargmax(corr)) if np.isfinite(corr).any() else 0
    lo, hi = _top(corr, best)
    estimate = float((grid_ms[lo] + grid_ms[hi]) / 2)
    resolution = float((grid_ms[hi] - grid_ms[lo]) / 2 + options.step_ms / 2)
    centres = []
    for row in boot:
        if np.isfinite(row).any():
            b_lo, b_hi = _top(row, int(np.nanargmax(row)))
            centres.append((grid_ms[b_lo] + grid_ms[b_hi]) / 2)
    ci = (
        (float(np.percentile(centres, 2.5)), float(np.percentile(centres, 97.5)))
        if centres
        else (estimate, estimate)
    )
    # A flat top wider than the tolerance is ambiguity no resampling shows: every shift on it
    # explains the data equally well, so the confidence shrinks with its width.
    agree = float(np.mean(np.abs(np.array(centres) - estimate) <= options.tolerance_ms))
    confidence = agree * min(1.0, options.tolerance_ms / resolution) if centres else 0.0
    n_changes = int(np.abs(dl[:, best]).sum())
    peak = float(corr[best]) if np.isfinite(corr[best]) else 0.0
    significant = (
        n_changes >= options.min_changes
        and peak > 0
        and abs(estimate) >= options.min_offset_ms
        and (ci[0] > 0 or ci[1] < 0)
    )
    note = "" if n_changes >= options.min_changes else "too few LED changes to estimate"
    return OffsetEstimate(
        camera,
        peer,
        estimate,
        ci,
        resolution,
        confidence if peak > 0 else 0.0,
        peak,
        len(num),
        n_changes,
        bool(significant),
        note,
    )


def _with_note(estimate: OffsetEstimate, note: str) -> OffsetEstimate:
    return dataclasses.replace(estimate, note=note)


def _correlation(num: np.ndarray, den_m: np.ndarray, den_l: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((den_m > 0) & (den_l > 0), num / np.sqrt(den_m * den_l), np.nan)


def _top(curve: np.ndarray, best: int) -> tuple[int, int]:
    """The contiguous run of grid points around `best` at its value (the correlation is piecewise
    constant in the shift: it changes only where a shifted frame time crosses a label change)."""
    level = curve[best] - 1e-9 * max(1.0, abs(float(curve[best])))
    lo = hi = best
    while lo > 0 and np.isfinite(curve[lo - 1]) and curve[lo - 1] >= level:
        lo -= 1
    while hi < len(curve) - 1 and np.isfinite(curve[hi + 1]) and curve[hi + 1] >= level:
        hi += 1
    return lo, hi


def clock_offset_findings(estimates: Sequence[OffsetEstimate]) -> list[Finding]:
    """A finding per (camera, peer) whose offset is significant."""
    return [
        Finding(
            kind=CLOCK_OFFSET,
            score=float(min(1.0, max(0.0, e.confidence))),
            explanation=(
                f"{e.peer}'s LED labels seen by {e.camera} "
                f"{'lag' if e.offset_ms > 0 else 'lead'} the images by {abs(e.offset_ms):.0f} ms "
                f"(95% CI {e.ci_ms[0]:.0f} .. {e.ci_ms[1]:.0f} ms, resolution "
                f"+-{e.resolution_ms:.0f} ms, from {e.n_changes} LED changes): the LED messages "
                "are stamped late or the camera clock is off"
            ),
            camera=e.camera,
            peer=e.peer,
            data=e.to_dict(),
        )
        for e in estimates
        if e.significant
    ]


def plausible_offsets_ms(estimate: OffsetEstimate, points: int = 9) -> np.ndarray:
    """Offsets the data cannot tell from the estimate: its bootstrap interval widened by the flat
    top, sampled evenly."""
    lo = min(estimate.ci_ms[0], estimate.offset_ms - estimate.resolution_ms)
    hi = max(estimate.ci_ms[1], estimate.offset_ms + estimate.resolution_ms)
    return np.linspace(lo, hi, points)


def stale_label_findings(
    index: pd.DataFrame,
    events: LedEvents,
    led_names: Sequence[str],
    estimates: Sequence[OffsetEstimate],
    min_share: float = 0.5,
) -> list[Finding]:
    """Rows whose LED label differs from the one in force once the measured offset is undone.

    For significant estimates only. A label is stale at offset d when the message stream read at
    t + d gives another (known) state; the score is the share of the plausible offsets at which it
    is stale, so a flat-topped estimate (LEDs switching in step with the frames) still names its
    stale rows with certainty: every offset on the top corrects the same labels.
    """
    out: list[Finding] = []
    t0 = int(index["t_ns"].min()) if len(index) else 0
    for e in estimates:
        if not e.significant or e.peer not in events:
            continue
        part = index[(index["camera"] == e.camera) & (index["peer"] == e.peer)]
        t = part["t_ns"].to_numpy(np.int64)
        now = np.stack([part[f"led_{k}"].to_numpy() for k in led_names], axis=1)  # (F, n)
        offsets = plausible_offsets_ms(e)
        shifted = labels_at(t[:, None] + (offsets * 1e6).astype(np.int64)[None], events[e.peer])
        stale = (now[:, None] >= 0) & (shifted >= 0) & (now[:, None] != shifted)  # (F, D, n)
        share = stale.mean(axis=1)  # (F, n)
        corrected = labels_at(t + int(round(e.offset_ms * 1e6)), events[e.peer])
        part_rows = records(part)
        for i, j in zip(*np.nonzero(share >= min_share), strict=True):
            r = part_rows[i]
            name = led_names[j]
            state = "on" if now[i, j] else "off"
            truly = "on" if corrected[i, j] == 1 else "off"
            out.append(
                row_finding(
                    r,
                    LED_LAG,
                    float(share[i, j]),
                    f"LED {name} is labelled {state}, but with {e.peer}'s labels lagging by "
                    f"{e.offset_ms:.0f} ms it was already {truly} at this frame "
                    f"({(int(r['t_ns']) - t0) / 1e9:.2f} s)",
                    subject=name,
                    offset_ms=e.offset_ms,
                    label=int(now[i, j]),
                    corrected=int(corrected[i, j]),
                )
            )
    return out


# --- labels the model contradicts ---


@dataclass(frozen=True)
class LedEvidence:
    """Which facing rows count as a look at an LED (docs/audits.md, "Which rows are evidence").

    A Pretext model reads an LED it cannot see (hidden by an obstacle, or turned away) about as
    it reads an empty image, i.e. as "off"; an LED labelled on there looks exactly like a label
    flipped on -> off. Measured on the audit benchmark's room: 41% of the facing rows of flipped
    labels showed no LED pixel, and with every facing row as evidence 4 of 5 findings were labels
    that were right. So a row counts only where the model itself says it sees the robot and that
    LED.
    """

    # The row's P logit maximum must exceed this quantile of it over the rows where no robot is in
    # view (what the model produces when there is nothing to see; no label beyond mocap's "in view").
    presence_quantile: float = 0.95
    # The model's own heading within this of the LED's azimuth: where W_l = cos(Psi - a_l) > 0,
    # the part of the map the pretext loss trains that LED on at all. Measured on three rooms
    # (docs/audits.md): 60 deg (W_l >= 0.5) lost a tenth of the shown flips on two of them, since
    # a dark LED pulls the model's heading away from it and a side LED faces the camera up to
    # 90 deg off; with the position gate the wider angle no longer costs precision.
    max_angle_deg: float = 90.0
    # The model's P argmax within this many of the peer's radii (at the row's depth) of mocap's
    # projection of it: the model looks at this peer, not at something else that fires P. P sits
    # on a facing LED, up to one radius from the reference point (docs/notebook/2026-12-method-measurements.md).
    max_offset_radii: float = 2.0
    min_null_rows: int = 50  # fewer out-of-view rows: no presence gate (a note says so)


def evidence_rows(
    index: pd.DataFrame,
    predictions: pd.DataFrame,
    led_names: Sequence[str],
    azimuths: Mapping[str, np.ndarray] | None,
    options: LedEvidence = LedEvidence(),
    radius_px: np.ndarray | None = None,
) -> tuple[np.ndarray, float, list[str]]:
    """(N, n) bool: the rows where the model sees the robot and faces each LED; the presence
    threshold (NaN without one) and notes on the gates that could not be applied.

    `azimuths` maps each peer to its LEDs' azimuths [rad] in `led_names` order (the robot
    description); without it, or without `psi_pred`, the heading gate is skipped. `radius_px`
    (per row, the peer's radius in pixels at its depth; `projection.radius_px`) enables the
    position gate; it also needs `u_pred`, `v_pred` and the index's projection `u`, `v`.
    """
    notes: list[str] = []
    gate = np.ones((len(index), len(led_names)), bool)
    strength = aligned(predictions, index, "p_max_logit")
    null = strength[~index["visible"].to_numpy(bool) & np.isfinite(strength)]
    threshold = float("nan")
    if len(null) >= options.min_null_rows and options.presence_quantile > 0:
        threshold = float(np.quantile(null, options.presence_quantile))
        gate &= (strength > threshold)[:, None]
    elif options.presence_quantile > 0:
        notes.append(
            f"LED evidence: {len(null)} out-of-view rows with a presence score (fewer than "
            f"{options.min_null_rows}): every facing row counts, seen or hidden"
        )
    psi = aligned(predictions, index, "psi_pred")
    if azimuths is not None and np.isfinite(psi).any() and options.max_angle_deg < 180:
        az = np.full((len(index), len(led_names)), np.nan)
        peers = index["peer"].to_numpy()
        for peer, values in azimuths.items():
            az[peers == peer] = np.asarray(values, np.float64)
        off = angle_difference(psi[:, None], az)
        gate &= off <= np.radians(options.max_angle_deg)  # NaN (no heading) is False
    elif options.max_angle_deg < 180:
        notes.append("LED evidence: no LED azimuths or no heading readout: heading gate skipped")
    if np.isfinite(options.max_offset_radii):
        near = near_projection(index, predictions, radius_px, options.max_offset_radii)
        if near is None:
            notes.append(
                "LED evidence: no projection, robot radius or position readout: position gate "
                "skipped"
            )
        else:
            gate &= near[:, None]
    return gate, threshold, notes


def near_projection(
    index: pd.DataFrame,
    predictions: pd.DataFrame,
    radius_px: np.ndarray | None,
    radii: float,
) -> np.ndarray | None:
    """Per row: the model's P argmax lies within `radii` of the peer's radii of mocap's projection
    (False where either is missing); None when the gate cannot be applied at all.

    Measured on the audit benchmark's room (seed 11) with the 2026-12-18 seed-0 Table I model:
    136 of its 137 false `led_label` findings were LEDs the image did not show, on frames whose
    peer was hidden while P fired elsewhere above the presence threshold; with this gate at 1 to
    3 radii precision went from 0.66 to 0.81-0.83 and no shown flip was lost (docs/audits.md).
    """
    if radius_px is None or not {"u", "v"} <= set(index.columns):
        return None
    u, v = aligned(predictions, index, "u_pred"), aligned(predictions, index, "v_pred")
    if not np.isfinite(u).any():
        return None
    du = u - index["u"].to_numpy(np.float64)
    dv = v - index["v"].to_numpy(np.float64)
    with np.errstate(invalid="ignore"):
        return np.hypot(du, dv) <= radii * np.asarray(radius_px, np.float64)  # NaN is False


@dataclass(frozen=True)
class LedAuditStats:
    """Per LED: what the label-noise fit found."""

    led: str
    rows: int  # visible, facing rows with a known label and a prediction
    looks: int  # of those, the rows counted as evidence (the model sees the robot and the LED)
    messages: int  # LED messages those rows fall under (the units judged)
    separation: float  # how far apart the model's scores of off and on LEDs are (d')
    flip_rate_off: float  # estimated share of wrong labels among messages labelled off
    flip_rate_on: float
    flagged_messages: int
    flagged_rows: int
    expected_errors: float  # sum of the posteriors: the expected number of wrong messages
    note: str = ""


def message_ids(
    index: pd.DataFrame, events: LedEvents | None, shift_ns: np.ndarray | None = None
) -> np.ndarray:
    """Per row, which LED message of its peer gives its labels (-1 before the first); with
    `shift_ns` (per row), the message in force at t + shift instead.

    Labels come from messages, so a message is the unit that is right or wrong: every frame it
    covers is one more look at the same label. Without events each row is its own unit.
    """
    ids = np.arange(len(index), dtype=np.int64) + (1 << 40)  # unique, apart from message ids
    if not events:
        return ids
    t = index["t_ns"].to_numpy(np.int64)
    if shift_ns is not None:
        t = t + np.asarray(shift_ns, np.int64)
    peers = index["peer"].to_numpy()
    for number, peer in enumerate(sorted(events)):
        sel = peers == peer
        k = np.searchsorted(events[peer][0], t[sel], side="right") - 1
        ids[sel] = np.where(k >= 0, number * (1 << 32) + k, -1)
    return ids


def undo_offsets_ns(index: pd.DataFrame, estimates: Sequence[OffsetEstimate]) -> np.ndarray:
    """Per row, the significant clock offset of its (camera, peer) in ns (0 where none): the
    labels at t + offset are the ones its image shows."""
    shift = np.zeros(len(index), np.int64)
    cameras, peers = index["camera"].to_numpy(), index["peer"].to_numpy()
    for e in estimates:
        if e.significant:
            shift[(cameras == e.camera) & (peers == e.peer)] = int(round(e.offset_ms * 1e6))
    return shift


def corrected_labels(
    index: pd.DataFrame, events: LedEvents, led_names: Sequence[str], shift_ns: np.ndarray
) -> np.ndarray:
    """(N, n) LED labels with the clock offset undone: the message in force at t + shift."""
    out = np.stack([index[f"led_{k}"].to_numpy() for k in led_names], axis=1).astype(np.int64)
    t = index["t_ns"].to_numpy(np.int64) + shift_ns
    peers = index["peer"].to_numpy()
    for peer, peer_events in events.items():
        sel = (peers == peer) & (shift_ns != 0)
        out[sel] = labels_at(t[sel], peer_events)
    return out


def led_label_findings(
    index: pd.DataFrame,
    predictions: pd.DataFrame,
    led_names: Sequence[str],
    events: LedEvents | None = None,
    explained: set[tuple[int, str]] | None = None,
    min_per_class: int = 5,
    looks: np.ndarray | None = None,
    shift_ns: np.ndarray | None = None,
    min_posterior: float = 0.5,
) -> tuple[list[Finding], list[LedAuditStats]]:
    """Visible, camera-facing LEDs whose label the model contradicts with confidence.

    Per LED, `label_error_posterior` on the logit of the model's LED probability, over the rows
    where that LED faces the camera, its peer is the frame's only visible one and, where `looks`
    (N, n) is given, the model sees the robot and that LED (`evidence_rows`), with the rows of one
    LED message as one unit. Every facing row of a message whose label is wrong with probability
    at least `min_posterior` (0.5: more likely wrong than right) is a finding (the label is wrong
    for the whole message), scored by that probability.
    Rows in `explained` (stale labels the clock offset accounts for) are not evidence: their
    image shows the next message's state. They still carry this message's label, so a message
    judged wrong is a finding on them too (beside their `led_lag` finding): its label is wrong
    there for both reasons.

    With `shift_ns` (per row, `undo_offsets_ns`: the measured clock offset) the evidence is read
    with the offset undone instead: a row is a look at the message in force at t + shift, the one
    its image shows, with that message's label, so the stale rows count too (for the next
    message). With LED messages every second and a 300 ms delay a third of the frames are
    stale; leaving them out left about two looks per message and camera. Findings still go to
    the rows that carry a wrong message's label in the recording.
    """
    explained = explained or set()
    index = index.reset_index(drop=True)
    lone = lone_visible(index)
    if looks is None:
        looks = np.ones((len(index), len(led_names)), bool)
    held = aligned(predictions, index, "held_out")
    units = message_ids(index, events)
    shifting = bool(events) and shift_ns is not None and bool(np.any(shift_ns != 0))
    if shifting:
        ev_units = message_ids(index, events, shift_ns)
        ev_labels = corrected_labels(index, events, led_names, np.asarray(shift_ns, np.int64))
    rows = index["row"].to_numpy()
    t0 = int(index["t_ns"].min()) if len(index) else 0
    findings: list[Finding] = []
    stats: list[LedAuditStats] = []
    for k, name in enumerate(led_names):
        p = aligned(predictions, index, f"led_{name}_prob")
        label = index[f"led_{name}"].to_numpy()
        stale = np.array([(int(r), name) in explained for r in rows], bool)
        seen = lone & index[f"facing_{name}"].to_numpy(bool) & np.isfinite(p)
        covered = seen & (label >= 0) & (units >= 0)
        facing = covered & ~stale
        positions = np.flatnonzero(facing)
        ev_label, ev_unit = (ev_labels[:, k], ev_units) if shifting else (label, units)
        use = seen & (ev_label >= 0) & (ev_unit >= 0) & looks[:, k]
        if not shifting:
            use &= ~stale  # their image shows the next message
        fit = label_error_posterior(
            ev_label[use], logit(p[use]), ev_unit[use], min_per_class=min_per_class
        )
        if fit is None:
            n_units = len(np.unique(ev_unit[use]))
            stats.append(
                LedAuditStats(
                    name, len(positions), int(use.sum()), n_units, np.nan, np.nan, np.nan, 0, 0,
                    0.0, "too few messages per state, or the model does not see this LED",
                )
            )  # fmt: skip
            continue
        p_wrong = pd.Series(fit.p_wrong, index=fit.units)
        frames = pd.Series(fit.count, index=fit.units)
        judged_wrong = fit.judged_wrong(min_posterior)
        flagged = np.flatnonzero(covered & np.isin(units, fit.units[judged_wrong]))
        for position, r in zip(flagged, records(index.iloc[flagged]), strict=True):
            unit = units[position]
            given = int(label[position])
            seen = "off" if given else "on"
            n = int(frames[unit])
            sample = "held-out" if held[position] else "in-sample (the model trained on it)"
            here = "here" if looks[position, k] else "here, where it cannot make the LED out"
            if stale[position]:
                here = "here, within the clock offset of the next change (also led_lag)"
            findings.append(
                row_finding(
                    r,
                    LED_LABEL,
                    float(p_wrong[unit]),
                    f"LED {name} faces the camera and is labelled {'on' if given else 'off'}, "
                    f"but the model sees it {seen}: p(on) = {p[position]:.2f} {here}, and the "
                    f"{n} frame{'s' * (n > 1)} of this LED message where it sees the LED make "
                    f"the label wrong with "
                    f"probability {p_wrong[unit]:.2f} ({sample} prediction, "
                    f"{(int(r['t_ns']) - t0) / 1e9:.2f} s)",
                    subject=name,
                    label=given,
                    p_on=float(p[position]),
                    message_frames=n,
                    held_out=bool(held[position]),
                )
            )
        stats.append(
            LedAuditStats(
                name,
                len(positions),
                int(use.sum()),
                len(fit.units),
                fit.separation,
                fit.flip_rate[0],
                fit.flip_rate[1],
                int(judged_wrong.sum()),
                len(flagged),
                fit.expected_errors,
            )
        )
    return findings, stats
