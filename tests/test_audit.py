"""Audits: the pure functions on synthetic tables with known faults (predictions are the truth plus
noise, never a trained model, so these test the audit logic), the store, exclusion lists, and the
CLI on small recordings."""

from __future__ import annotations

import dataclasses
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from ledpretext.audit import datafaults, leds, mocap, projection
from ledpretext.audit.exclusions import format_exclusion_list, write_exclusion_list
from ledpretext.audit.findings import KINDS, Finding
from ledpretext.audit.labelnoise import auc, label_error_posterior, logit
from ledpretext.audit.predictions import (
    aligned,
    assign_models,
    between_rooms,
    ensemble_headings,
    ensemble_leds,
)
from ledpretext.audit.run import AuditConfig, audit_index
from ledpretext.audit.store import AuditStore, ExclusionRule
from ledpretext.data import read_exclusions
from ledpretext.errors import ConfigError
from ledpretext.robots import ROBOMASTER_CAMERA, CameraIntrinsics

LEDS = ("bf", "bb", "tl", "tr")
T0 = 1_700_000_000_000_000_000
CAM = ROBOMASTER_CAMERA.scaled(160, 90)


# ============================================================================================
# A synthetic recording as tables: two robots filming each other, LED messages with faults
# ============================================================================================


@dataclass
class Table:
    index: pd.DataFrame
    true_events: dict[str, tuple[np.ndarray, np.ndarray]]
    events: dict[str, tuple[np.ndarray, np.ndarray]]  # as recorded: delayed, flipped
    flipped: dict[str, np.ndarray]  # per robot (K, n)
    truth: np.ndarray  # (rows, n) true LED states at each frame


def led_events(
    rng: np.random.Generator, minutes: float, period_s: float, jitter_s: float, phase_s: float
) -> tuple[np.ndarray, np.ndarray]:
    n = int(minutes * 60 / period_s) + 1
    t = T0 + ((np.arange(n) * period_s + phase_s) * 1e9).astype(np.int64)
    t[1:] += (rng.uniform(-jitter_s, jitter_s, n - 1) * 1e9).astype(np.int64)
    t[0] = T0 - 1_000_000_000  # the first state holds from before the first frame
    return t, rng.random((n, len(LEDS))) < 0.5


def synthetic_table(
    minutes: float = 10.0,
    *,
    fps: float = 3.0,
    period_s: float = 5.0,
    jitter_s: float = 1.5,
    delay_s: float = 0.0,
    flip: float = 0.0,
    visible_share: float = 0.7,
    seed: int = 0,
) -> Table:
    rng = np.random.default_rng(seed)
    robots = ("RM1", "RM2")
    true_events, events, flipped = {}, {}, {}
    for r, rid in enumerate(robots):
        t, states = led_events(rng, minutes, period_s, jitter_s, r * period_s / 2)
        true_events[rid] = (t, states)
        mask = rng.random(states.shape) < flip
        flipped[rid] = mask
        events[rid] = (t + int(delay_s * 1e9), states ^ mask)
    blocks = []
    for r, cam in enumerate(robots):
        peer = robots[1 - r]
        n = int(minutes * 60 * fps)
        t = T0 + 51_300_000 + r * 173_700_000 + (np.arange(n) * 1e9 / fps).astype(np.int64)
        visible = rng.random(n) < visible_share
        block = {"t_ns": t, "camera": cam, "peer": peer, "visible": visible}
        block["u"] = np.where(visible, rng.uniform(10, 150, n), 200.0)
        block["v"] = np.where(visible, rng.uniform(20, 70, n), 45.0)
        block["depth"] = rng.uniform(0.5, 3.0, n)
        block["psi"] = rng.uniform(-np.pi, np.pi, n)
        labels = leds.labels_at(t, events[peer])
        for j, name in enumerate(LEDS):
            block[f"led_{name}"] = labels[:, j]
            block[f"facing_{name}"] = visible & (rng.random(n) < 0.6)
        blocks.append(pd.DataFrame(block))
    index = pd.concat(blocks).sort_values(["t_ns", "camera"], ignore_index=True)
    index["row"] = np.arange(len(index))
    index["frame"] = np.arange(len(index))
    for column in ("cam_pose_held", "peer_pose_held"):
        index[column] = False
    truth = np.zeros((len(index), len(LEDS)), np.int8)
    for rid in robots:
        sel = (index["peer"] == rid).to_numpy()
        truth[sel] = leds.labels_at(index["t_ns"].to_numpy()[sel], true_events[rid])
    return Table(index, true_events, events, flipped, truth)


def noisy_predictions(
    table: Table, rng: np.random.Generator, spread: float = 1.5, mean: float = 2.5
) -> pd.DataFrame:
    """The model sees the true LED states, with logit noise."""
    index = table.index
    out = pd.DataFrame({"row": index["row"], "held_out": True})
    for j, name in enumerate(LEDS):
        z = np.where(table.truth[:, j] == 1, mean, -mean) + rng.normal(0, spread, len(index))
        out[f"led_{name}_prob"] = 1 / (1 + np.exp(-z))
    return out


def flipped_visible(table: Table) -> set[tuple[int, str]]:
    """(row, LED) whose label is wrong because of a flip, where the LED faces the camera."""
    index = table.index
    lone = leds.lone_visible(index)
    out = set()
    for j, name in enumerate(LEDS):
        label = index[f"led_{name}"].to_numpy()
        wrong = (label >= 0) & (label != table.truth[:, j])
        flipped = np.zeros(len(index), bool)  # the message in force has this LED inverted
        for rid, (t, _) in table.events.items():
            sel = (index["peer"] == rid).to_numpy()
            k = np.searchsorted(t, index["t_ns"].to_numpy()[sel], side="right") - 1
            flipped[np.flatnonzero(sel)] = table.flipped[rid][np.maximum(k, 0), j]
        use = wrong & flipped & lone & index[f"facing_{name}"].to_numpy()
        out |= {(int(r), name) for r in index["row"].to_numpy()[use]}
    return out


# ============================================================================================
# Label noise
# ============================================================================================


def test_posterior_finds_flipped_units_and_their_count() -> None:
    rng = np.random.default_rng(1)
    n = 400
    true = rng.random(n) < 0.5
    wrong = rng.random(n) < 0.06
    given = (true ^ wrong).astype(int)
    units = np.repeat(np.arange(n), 4)  # four samples per unit
    scores = np.repeat(np.where(true, 2.5, -2.5), 4) + rng.normal(0, 1.5, 4 * n)
    fit = label_error_posterior(np.repeat(given, 4), scores, units)
    assert fit is not None
    assert fit.flagged[wrong].mean() >= 0.9 and (~wrong[fit.flagged]).mean() <= 0.05
    assert fit.expected_errors == pytest.approx(wrong.sum(), rel=0.2)
    assert fit.separation > 2.5
    # One sample per unit carries less evidence: the same noise flags fewer units correctly.
    single = label_error_posterior(given, scores[::4])
    assert single is not None and single.flagged[wrong].mean() < fit.flagged[wrong].mean()


def test_flip_rate_prior_keeps_a_lone_wrong_label_of_a_clean_class_judged() -> None:
    # No "on" label is wrong but one: the plain estimate of that class's flip rate falls toward
    # 0 and with it the prior odds of any "on" label being wrong, so a label the scores place
    # with the "off" class stays unflagged. The Beta prior keeps the rate near what it expects.
    rng = np.random.default_rng(0)
    scores = np.r_[rng.normal(3.3, 3.2, 200), rng.normal(-3.5, 2.3, 200), -5.0]
    labels = np.r_[np.ones(200), np.zeros(200), 1].astype(int)
    plain = label_error_posterior(labels, scores, prior_units=0)
    fit = label_error_posterior(labels, scores)
    assert plain is not None and fit is not None
    assert plain.flip_rate[1] < 0.02 < fit.flip_rate[1]  # measured 0.016, 0.028
    assert not plain.flagged[-1] and fit.flagged[-1]  # p_wrong 0.47, 0.65


def test_posterior_refuses_a_model_that_does_not_see_the_label() -> None:
    rng = np.random.default_rng(2)
    labels = rng.random(200) < 0.5
    backwards = np.where(labels, -1.0, 1.0) + rng.normal(0, 0.3, 200)
    assert label_error_posterior(labels.astype(int), backwards) is None
    assert label_error_posterior(np.ones(20, int), np.zeros(20)) is None  # one class only
    with pytest.raises(ValueError, match="unit's label"):
        label_error_posterior(np.array([0, 1]), np.zeros(2), np.array([7, 7]))


def test_auc_and_logit() -> None:
    assert auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    assert auc(np.array([1.0, 1.0]), np.array([0, 1])) == pytest.approx(0.5)
    assert np.isnan(auc(np.array([1.0]), np.array([1])))
    assert logit(np.array([0.5]))[0] == 0.0 and np.isfinite(logit(np.array([0.0, 1.0]))).all()


# ============================================================================================
# LED audits
# ============================================================================================


def test_clock_offset_is_found_within_the_tolerance() -> None:
    table = synthetic_table(delay_s=0.3, seed=3)
    pred = noisy_predictions(table, np.random.default_rng(0))
    estimates = leds.estimate_clock_offsets(table.index, pred, table.events, LEDS)
    assert {(e.camera, e.peer) for e in estimates} == {("RM1", "RM2"), ("RM2", "RM1")}
    for e in estimates:
        assert e.significant and abs(e.offset_ms - 300) <= 25, e.describe()
        assert e.ci_ms[0] <= e.offset_ms <= e.ci_ms[1] and e.confidence > 0.7
    assert len(leds.clock_offset_findings(estimates)) == 2


def test_no_offset_is_reported_without_a_delay() -> None:
    table = synthetic_table(seed=4)
    pred = noisy_predictions(table, np.random.default_rng(1))
    estimates = leds.estimate_clock_offsets(table.index, pred, table.events, LEDS)
    assert all(not e.significant and abs(e.offset_ms) < 40 for e in estimates)
    assert leds.clock_offset_findings(estimates) == []
    assert leds.stale_label_findings(table.index, table.events, LEDS, estimates) == []


def test_led_changes_locked_to_the_frames_give_a_flat_top_but_right_stale_labels() -> None:
    # 5 s = 15 frames at 3 Hz and no jitter: every change sits at the same phase to the frames.
    table = synthetic_table(delay_s=0.3, jitter_s=0.0, seed=5)
    pred = noisy_predictions(table, np.random.default_rng(2), spread=0.5)
    estimates = leds.estimate_clock_offsets(table.index, pred, table.events, LEDS)
    for e in estimates:
        assert e.resolution_ms > 100 and e.confidence < 0.5, e.describe()
        assert e.offset_ms - e.resolution_ms <= 300 <= e.offset_ms + e.resolution_ms
    stale = leds.stale_label_findings(table.index, table.events, LEDS, estimates)
    index = table.index
    wrong = {
        (int(index["row"].iloc[i]), LEDS[j])
        for i, j in zip(*np.nonzero((index[[f"led_{k}" for k in LEDS]].to_numpy() >= 0)
                                    & (index[[f"led_{k}" for k in LEDS]].to_numpy() != table.truth)),
                        strict=True)
    }  # fmt: skip
    found = {(f.row, f.subject) for f in stale}
    assert found and found == wrong and all(f.score > 0.8 for f in stale)


def test_flipped_labels_are_found_and_stale_ones_are_no_evidence() -> None:
    table = synthetic_table(delay_s=0.3, flip=0.05, seed=6)
    pred = noisy_predictions(table, np.random.default_rng(3))
    estimates = leds.estimate_clock_offsets(table.index, pred, table.events, LEDS)
    stale = leds.stale_label_findings(table.index, table.events, LEDS, estimates)
    explained = {(int(f.row), str(f.subject)) for f in stale}
    findings, stats = leds.led_label_findings(table.index, pred, LEDS, table.events, explained)
    found = {(f.row, f.subject) for f in findings}
    truth = flipped_visible(table)
    recall = len(found & truth) / len(truth)
    precision = len(found & truth) / len(found)
    assert recall >= 0.9 and precision >= 0.9, (recall, precision)
    # A stale row of a flipped message carries the flipped label: both audits name it, and it
    # is a finding only where its message was judged wrong.
    both = found & explained
    assert both and both <= truth
    # ...but no evidence: the fit leaves the offset's rows out.
    _, unexplained = leds.led_label_findings(table.index, pred, LEDS, table.events, set())
    assert all(s.looks < u.looks for s, u in zip(stats, unexplained, strict=True))
    assert {s.led for s in stats} == set(LEDS) and all(s.separation > 2 for s in stats)
    assert all(0 <= f.score <= 1 and "LED message" in f.explanation for f in findings)


def test_undoing_the_offset_reads_stale_rows_as_looks_at_the_message_they_show() -> None:
    # One message a second and 300 ms of delay: a third of the rows are stale. Undone, they are
    # looks at the message their image shows, each with that message's label.
    table = synthetic_table(period_s=1.0, jitter_s=0.3, delay_s=0.3, flip=0.05, seed=8)
    pred = noisy_predictions(table, np.random.default_rng(5), spread=3.0)
    estimates = leds.estimate_clock_offsets(table.index, pred, table.events, LEDS)
    assert all(e.significant for e in estimates)
    stale = leds.stale_label_findings(table.index, table.events, LEDS, estimates)
    explained = {(int(f.row), str(f.subject)) for f in stale}
    shift = leds.undo_offsets_ns(table.index, estimates)
    assert set(np.unique(shift)) == {int(round(e.offset_ms * 1e6)) for e in estimates}
    corrected = leds.corrected_labels(table.index, table.events, LEDS, shift)
    # The undone labels are the true ones wherever a flip does not say otherwise.
    flips = np.zeros_like(corrected, bool)
    for rid, (t, _) in table.events.items():
        sel = (table.index["peer"] == rid).to_numpy()
        k = np.searchsorted(t, table.index["t_ns"].to_numpy()[sel] + shift[sel], side="right") - 1
        flips[sel] = table.flipped[rid][np.maximum(k, 0)]
    known = corrected >= 0
    assert (corrected[known & ~flips] == table.truth[known & ~flips]).mean() > 0.99
    left_out, left_stats = leds.led_label_findings(table.index, pred, LEDS, table.events, explained)
    undone, stats = leds.led_label_findings(
        table.index, pred, LEDS, table.events, explained, shift_ns=shift
    )
    assert all(s.looks > u.looks for s, u in zip(stats, left_stats, strict=True))
    truth = flipped_visible(table)

    def recall(found: list) -> float:
        return len({(f.row, f.subject) for f in found} & truth) / len(truth)

    assert recall(undone) > recall(left_out), (recall(undone), recall(left_out))
    # Without an offset nothing changes.
    none = np.zeros(len(table.index), np.int64)
    same, _ = leds.led_label_findings(
        table.index, pred, LEDS, table.events, explained, shift_ns=none
    )
    assert [(f.row, f.subject) for f in same] == [(f.row, f.subject) for f in left_out]


def test_led_audit_without_message_ids_judges_rows_and_leaves_a_blind_model_alone() -> None:
    table = synthetic_table(minutes=4, flip=0.05, seed=7)
    pred = noisy_predictions(table, np.random.default_rng(4), spread=0.5)
    findings, _ = leds.led_label_findings(table.index, pred, LEDS)  # no events: rows are units
    truth = flipped_visible(table)
    found = {(f.row, f.subject) for f in findings}
    assert len(found & truth) / len(truth) >= 0.9 and len(found & truth) / len(found) >= 0.9
    blind = pred.copy()
    for name in LEDS:
        blind[f"led_{name}_prob"] = 0.5 + np.random.default_rng(5).normal(0, 0.01, len(pred))
    findings, stats = leds.led_label_findings(table.index, blind, LEDS, table.events)
    assert len(findings) <= 3 and all(s.flagged_rows <= 3 for s in stats)


def test_leds_the_model_cannot_see_are_not_evidence_against_their_labels() -> None:
    # A Pretext model reads a hidden LED as it reads an empty image: about "off", weakly. Counted
    # as looks, such rows turn "on" labels into findings; the presence gate (the P logit maximum
    # against the out-of-view rows) keeps them out, and the flips stay found.
    table = synthetic_table(flip=0.05, seed=9)
    rng = np.random.default_rng(9)
    index = table.index
    pred = noisy_predictions(table, rng, spread=1.0)
    visible = index["visible"].to_numpy(bool)
    # Obstacles hide the robot for seconds at a time (whole LED messages): in view but unseen.
    span = (index["t_ns"].to_numpy() - T0) // 7_000_000_000 * 2 + (index["camera"] == "RM2")
    hidden = visible & (rng.random(int(span.max()) + 1) < 0.4)[span]
    strength = np.where(visible & ~hidden, 8.0, 0.0) + rng.normal(0, 1.0, len(index))
    pred["p_max_logit"] = strength
    for name in LEDS:
        z = -1.0 + rng.normal(0, 0.3, len(index))
        pred.loc[hidden, f"led_{name}_prob"] = 1 / (1 + np.exp(-z[hidden]))
    shown = {(r, k) for r, k in flipped_visible(table) if not hidden[int(r)]}

    def scores(findings: list[Finding]) -> tuple[float, float]:
        found = {(f.row, f.subject) for f in findings}
        truth = flipped_visible(table)
        return len(found & shown) / len(shown), len(found & truth) / max(len(found), 1)

    every, _ = leds.led_label_findings(index, pred, LEDS, table.events)
    looks, threshold, notes = leds.evidence_rows(index, pred, LEDS, None)
    gated, stats = leds.led_label_findings(index, pred, LEDS, table.events, looks=looks)
    assert 1.0 < threshold < 4.0 and len(notes) == 2 and "heading gate skipped" in notes[0]
    assert "position gate skipped" in notes[1]  # no robot radius given
    # Measured: every row 0.33 / 1.00, gated 1.00 / 0.50 (recall of the shown flips, precision).
    # Every row as evidence, the hidden rows' weak "off" drags the classes together and most
    # flips go unseen (without the flip rate's prior one LED's fit took them all as flips:
    # 0.57 / 0.22). Gated, what is left are hidden rows past the gate (5% of them, by its
    # quantile) that read "off".
    recall, precision = scores(gated)
    recall_every, _ = scores(every)
    assert recall >= 0.9 and recall_every < 0.8, (recall, recall_every)
    assert precision > 0.4, precision
    assert all(s.looks < s.rows for s in stats)
    assert any("cannot make the LED out" in f.explanation for f in gated)  # hidden rows of a flip


def test_evidence_gates_on_the_models_heading_and_says_what_it_could_not_gate() -> None:
    n = 120
    index = pd.DataFrame({
        "peer": "RM2", "visible": np.arange(n) >= 60,  # 60 rows without a robot in view
    })  # fmt: skip
    psi = np.radians(np.linspace(-180, 180, n, endpoint=False))
    pred = pd.DataFrame({"row": np.arange(n), "psi_pred": psi, "p_max_logit": np.arange(n) % 60})
    index["row"] = np.arange(n)
    azimuths = {"RM2": np.array([0.0, np.pi])}  # front and back LED
    anywhere = leds.LedEvidence(max_offset_radii=float("inf"))  # no position gate
    looks, threshold, notes = leds.evidence_rows(index, pred, ("f", "b"), azimuths, anywhere)
    assert threshold == pytest.approx(np.quantile(np.arange(60), 0.95)) and notes == []
    strong = pred["p_max_logit"].to_numpy() > threshold
    off = np.degrees(np.abs(np.angle(np.exp(1j * psi))))
    assert (looks[:, 0] == (strong & (off <= 60))).all()
    assert (looks[:, 1] == (strong & (off >= 120))).all()
    few = leds.LedEvidence(min_null_rows=61)
    blind = pred.drop(columns="psi_pred")
    looks, threshold, notes = leds.evidence_rows(index, blind, ("f", "b"), azimuths, few)
    assert looks.all() and np.isnan(threshold) and len(notes) == 3
    assert "60 out-of-view rows" in notes[0] and "heading gate skipped" in notes[1]
    assert "position gate skipped" in notes[2]


def test_evidence_needs_the_models_p_on_the_peer_mocap_projects() -> None:
    # A hidden peer while P fires on something else above the presence threshold: the LED maps
    # read that something, not the peer's LEDs (seed 11's false findings, docs/audits.md).
    n = 8
    index = pd.DataFrame({
        "row": np.arange(n), "peer": "RM2", "visible": True,
        "u": 300.0, "v": 200.0, "depth": 2.0, "camera": "RM1",
    })  # fmt: skip
    # 0-3: P 10 px off, on the robot; 4: 59 px, 5: 61 px off; 6: no readout; 7: no depth
    du = np.array([10.0, -10.0, 0.0, 5.0, 59.0, 61.0, np.nan, 0.0])
    pred = pd.DataFrame({"row": np.arange(n), "u_pred": 300.0 + du, "v_pred": 200.0})
    index.loc[7, "depth"] = np.nan
    cameras = {"RM1": CameraIntrinsics(width=640, height=360, fx=300.0, fy=300.0, cx=320, cy=180)}
    reach = projection.radius_px(index, cameras, {"RM2": 0.2})  # 300 * 0.2 / 2 = 30 px
    assert reach[:7] == pytest.approx(30.0) and np.isnan(reach[7])
    no_presence = leds.LedEvidence(presence_quantile=0.0, max_angle_deg=180.0)
    looks, _, notes = leds.evidence_rows(index, pred, ("f",), None, no_presence, reach)
    assert notes == []
    assert looks[:, 0].tolist() == [True, True, True, True, True, False, False, False]


def test_the_flag_threshold_drops_messages_the_fit_only_leans_against() -> None:
    # LEDs the image does not show read weakly "off"; looks at them give labels saying "on"
    # posteriors of being wrong between 0.5 and the near-certainty of a real flip. A message is
    # a finding only at `min_posterior` or above: the flips stay, those messages go.
    table = synthetic_table(flip=0.05, seed=10)
    rng = np.random.default_rng(10)
    index = table.index
    pred = noisy_predictions(table, rng)
    truth = flipped_visible(table)
    # Whole messages hidden (an obstacle stands in front for seconds): 15% of bf's right "on"s.
    units = leds.message_ids(index, table.events)
    right_on = (index["led_bf"].to_numpy() == 1) & (table.truth[:, 0] == 1) & (units >= 0)
    picked = np.unique(units[right_on])
    picked = picked[rng.random(len(picked)) < 0.15]
    hidden = right_on & np.isin(units, picked)
    z = -0.5 + rng.normal(0, 1.0, len(index))  # "off", weakly: an LED no pixel of shows
    pred.loc[hidden, "led_bf_prob"] = 1 / (1 + np.exp(-z[hidden]))
    loose, _ = leds.led_label_findings(index, pred, LEDS, table.events, min_posterior=0.5)
    strict, stats = leds.led_label_findings(index, pred, LEDS, table.events, min_posterior=0.95)
    leaning = {(f.row, f.subject) for f in loose if f.score < 0.95}
    assert {(f.row, f.subject) for f in strict} == {
        (f.row, f.subject) for f in loose if f.score >= 0.95
    }
    # Measured: 294 findings at 0.5, 8 of them right labels; 284 at 0.95, none; 2 of 286 flips
    # lean too.
    assert len(leaning - truth) >= 5 and len(leaning & truth) <= 3
    found = {(f.row, f.subject) for f in strict}
    assert len(found & truth) / len(truth) >= 0.95 and found <= truth
    assert sum(s.flagged_rows for s in stats) == len(strict)


def test_clean_labels_give_almost_no_led_findings() -> None:
    table = synthetic_table(seed=8)
    pred = noisy_predictions(table, np.random.default_rng(6))
    findings, _ = leds.led_label_findings(table.index, pred, LEDS, table.events)
    assert len(findings) <= 5


# ============================================================================================
# Mocap audits
# ============================================================================================


def mocap_track(seconds: float = 20.0, hz: float = 50.0) -> tuple[np.ndarray, ...]:
    t = T0 + (np.arange(int(seconds * hz)) * 1e9 / hz).astype(np.int64)
    x = 0.3 * (t - T0) * 1e-9  # 0.3 m/s
    pos = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (len(t), 1))
    return t, pos, quat


def frame_index(seconds: float = 20.0, fps: float = 3.0) -> pd.DataFrame:
    t = T0 + 100_000_000 + (np.arange(int(seconds * fps)) * 1e9 / fps).astype(np.int64)
    n = len(t)
    return pd.DataFrame(
        {
            "row": np.arange(n),
            "frame": np.arange(n),
            "t_ns": t,
            "camera": "RM1",
            "peer": "RM2",
            "cam_pose_held": False,
            "peer_pose_held": False,
        }
    )


def test_mocap_gap_jump_and_held_pose_are_found() -> None:
    index = frame_index()
    t, pos, quat = mocap_track()
    keep = ~((t >= T0 + 5_000_000_000) & (t < T0 + 7_000_000_000))  # a 2 s dropout of RM2
    spike = pos.copy()
    spike[600] += [0.5, 0.0, 0.0]  # one sample 0.5 m off at 12 s: two jumps of 25 m/s
    poses = {"RM1": (t, pos, quat), "RM2": (t[keep], spike[keep], quat[keep])}
    early = t < T0 + 19_500_000_000  # RM1's mocap ends before the last frame: its pose is held
    poses["RM1"] = (t[early], pos[early], quat[early])
    index["cam_pose_held"] = index["t_ns"] > t[early].max()
    findings = mocap.mocap_findings(index, poses, 1 / 3)
    by_kind: dict[str, list[Finding]] = {}
    for f in findings:
        by_kind.setdefault(f.kind, []).append(f)
    gap_rows = {f.row for f in by_kind["mocap_gap"]}
    times = index.set_index("row")["t_ns"]
    assert gap_rows == {r for r, tt in times.items() if T0 + 4.98e9 < tt < T0 + 7e9}
    assert all(f.subject == "RM2" and f.score == pytest.approx(1 - (1 / 3) / 2.02, abs=0.01)
               for f in by_kind["mocap_gap"])  # fmt: skip
    jumps = by_kind["mocap_jump"]
    assert jumps and all(abs(int(times[f.row]) - (T0 + 12e9)) < 0.4e9 for f in jumps)
    assert all(f.data["speed_m_s"] > 20 and "m/s" in f.explanation for f in jumps)
    held = by_kind["mocap_held"]
    assert [f.row for f in held] == index["row"][index["cam_pose_held"]].tolist()
    assert held[0].subject == "RM1" and "after the last" in held[0].explanation


def test_clean_mocap_gives_no_findings() -> None:
    t, pos, quat = mocap_track(22.0)
    rng = np.random.default_rng(0)
    noisy = pos + rng.normal(0, 1e-4, pos.shape)
    findings = mocap.mocap_findings(
        frame_index(), {"RM1": (t, noisy, quat), "RM2": (t, noisy, quat)}, 1 / 3
    )
    assert findings == []


# ============================================================================================
# Projection audits
# ============================================================================================


def presence_table(n: int = 1500, seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame, np.ndarray]:
    """Frames with the peer in view or not, a model that sees it, and 3% of views mislabelled."""
    rng = np.random.default_rng(seed)
    truly = rng.random(n) < 0.6
    wrong = rng.random(n) < 0.03
    index = frame_index(n / 3.0)
    index["visible"] = truly ^ wrong
    index["u"] = np.where(index["visible"], rng.uniform(20, 140, n), 190.0)
    index["v"] = rng.uniform(20, 70, n)
    index["depth"] = rng.uniform(0.6, 3.0, n)
    z = np.where(truly, 0.0, -3.0) + rng.normal(0, 0.6, n)
    pred = pd.DataFrame(
        {"row": index["row"], "p_peak": 1 / (1 + np.exp(-z)), "u_pred": index["u"] + 1.0}
    )
    pred["v_pred"] = index["v"] - 1.0
    return index, pred, wrong


def test_projection_faults_both_ways() -> None:
    index, pred, wrong = presence_table()
    findings, stats, sees = projection.projection_findings(index, pred)
    found = {f.row for f in findings}
    truth = set(index["row"][wrong])
    assert len(found & truth) / len(truth) >= 0.85 and len(found & truth) / len(found) >= 0.8
    kinds = {f.kind for f in findings}
    assert kinds == {"projected_inside", "projected_outside"} and stats.auc > 0.9
    assert np.nanmean(sees[index["visible"].to_numpy() & ~wrong]) > 0.9
    # The audit's threshold (AuditConfig.min_posterior): the frames the fit is sure of stay.
    sure, _, _ = projection.projection_findings(
        index, pred, projection.ProjectionOptions(min_posterior=0.95)
    )
    kept = {f.row for f in sure}
    assert kept <= found and all(f.score >= 0.95 for f in sure)
    assert len(kept & truth) / len(truth) >= 0.85 and len(kept & truth) / len(kept) >= 0.95


def test_projection_audit_prefers_the_p_logit_maximum_over_the_saturating_peak_share() -> None:
    index, pred, wrong = presence_table(seed=2)
    saturated = pred.copy()
    saturated["p_peak"] = np.minimum(pred["p_peak"] * 4.0, 1.0)  # in-view frames all at 1.0
    saturated["p_max_logit"] = np.log(pred["p_peak"] / (1 - pred["p_peak"])) * 5.0 + 20.0
    findings, stats, _ = projection.projection_findings(index, saturated)
    found, truth = {f.row for f in findings}, set(index["row"][wrong])
    assert len(found & truth) / len(truth) >= 0.85 and len(found & truth) / len(found) >= 0.8
    assert all("largest P logit" in f.explanation for f in findings)
    peak_only, _, _ = projection.projection_findings(index, saturated.drop(columns="p_max_logit"))
    assert all("of the mass" in f.explanation for f in peak_only)


def test_an_out_of_view_robot_whose_body_reaches_into_the_image_is_not_judged() -> None:
    from ledpretext.robots import robomaster_s1

    radius = projection.robot_radius(robomaster_s1("RM2"))
    assert 0.1 < radius < 0.3  # the farthest LED from the reference point [m]
    index = frame_index(2.0)  # 6 rows, RM1 sees RM2 at 1 m
    index["depth"] = 1.0
    index["visible"] = [True, False, False, False, False, False]
    margin = CAM.fx * radius  # px at 1 m
    index["u"] = [80.0, -0.5 * margin, -2.0 * margin, CAM.width + 0.5 * margin, 80.0, np.nan]
    index["v"] = 45.0
    near = projection.partly_in_view(index, {"RM1": CAM}, {"RM2": radius})
    # In view: not ambiguous; half a radius past either border or inside the image (an untrusted
    # lens corner): ambiguous; two radii past, or behind the camera (NaN): out of view.
    assert near.tolist() == [False, True, False, True, True, False]
    assert not projection.partly_in_view(index, {"RM1": CAM}, {"RM2": 0.0}).any()
    index, pred, _ = presence_table(seed=3)
    ambiguous = np.zeros(len(index), bool)
    ambiguous[~index["visible"].to_numpy(bool)] = True  # every out-of-view frame
    findings, stats, _ = projection.projection_findings(index, pred, ambiguous=ambiguous)
    assert stats.partly_in_view == int((~index["visible"]).sum())
    assert "needs frames with and without" in stats.note and findings == []


def test_projection_audit_is_skipped_for_a_model_that_cannot_tell() -> None:
    index, pred, _ = presence_table(seed=1)
    pred["p_peak"] = np.random.default_rng(0).uniform(0.1, 0.2, len(pred))
    findings, stats, _ = projection.projection_findings(index, pred)
    assert findings == [] and "AUC" in stats.note


def calibration_case(offset: tuple[float, float], depth_term: tuple[float, float], seed: int = 0):
    rng = np.random.default_rng(seed)
    n = 600
    index = frame_index(n / 3.0)
    index["visible"] = True
    index["u"] = rng.uniform(10, 150, n)
    index["v"] = rng.uniform(20, 70, n)
    index["depth"] = rng.uniform(0.5, 3.0, n)
    pred = pd.DataFrame({"row": index["row"]})
    for axis, c, k in (("u", offset[0], depth_term[0]), ("v", offset[1], depth_term[1])):
        noise = rng.normal(0, 3.0, n) + (rng.random(n) < 0.03) * rng.normal(0, 60, n)
        pred[f"{axis}_pred"] = index[axis] + c + k / index["depth"] + noise
    return index, pred


def test_a_constant_offset_is_a_calibration_finding() -> None:
    index, pred = calibration_case((-6.0, 4.0), (3.0, -5.0))
    findings, summary = projection.calibration_findings(
        index, pred, np.ones(len(index)), {"RM1": 160}
    )
    assert len(findings) == 1 and findings[0].kind == "calibration"
    cu, cv = summary["RM1"]["offset_px"]
    assert cu == pytest.approx(-6.0, abs=1.0) and cv == pytest.approx(4.0, abs=1.0)
    assert summary["RM1"]["depth_term"][1] == pytest.approx(-5.0, abs=1.5)
    assert "RM1's calibration" in findings[0].explanation and findings[0].score > 0.9
    assert "beyond its own offset" not in findings[0].explanation  # no reference given


def test_the_model_s_own_offset_on_its_validation_data_is_not_the_calibration() -> None:
    # A pretext model whose P sits (-6, +4) px off at every distance everywhere, also on the
    # recordings it was validated with: the audited camera is fine.
    index, pred = calibration_case((-6.0, 4.0), (3.0, -5.0))
    pred["u_ref_offset"], pred["v_ref_offset"] = -6.0, 4.0
    findings, summary = projection.calibration_findings(
        index, pred, np.ones(len(index)), {"RM1": 160}
    )
    assert findings == [] and not summary["RM1"]["significant"]
    assert summary["RM1"]["model_offset_px"] == pytest.approx((-6.0, 4.0))
    # The same model on a camera whose principal point is off by (+5, 0) px more.
    index, pred = calibration_case((-1.0, 4.0), (3.0, -5.0))
    pred["u_ref_offset"], pred["v_ref_offset"] = -6.0, 4.0
    findings, summary = projection.calibration_findings(
        index, pred, np.ones(len(index)), {"RM1": 160}
    )
    assert len(findings) == 1 and summary["RM1"]["offset_px"][0] == pytest.approx(5.0, abs=1.0)
    assert "beyond its own offset" in findings[0].explanation


def test_an_offset_within_how_far_the_model_s_own_moves_between_rooms_is_tolerated() -> None:
    # The model's offset is (-6, +4) px on average over its rooms and moves by +-8 px between
    # them: (+5, 0) px more on the audited camera is the model, (+20, 0) px is the camera.
    for extra, found in ((5.0, False), (20.0, True)):
        index, pred = calibration_case((-6.0 + extra, 4.0), (3.0, -5.0))
        pred["u_ref_offset"], pred["v_ref_offset"] = -6.0, 4.0
        pred["u_ref_tolerance"], pred["v_ref_tolerance"] = 8.0, 8.0
        findings, summary = projection.calibration_findings(
            index, pred, np.ones(len(index)), {"RM1": 160}
        )
        assert summary["RM1"]["model_tolerance_px"] == pytest.approx((8.0, 8.0))
        assert summary["RM1"]["offset_px"][0] == pytest.approx(extra, abs=1.0)
        assert bool(findings) is found and summary["RM1"]["significant"] is found
    assert "moves between them (+-8.0, +-8.0 px)" in findings[0].explanation


def test_an_offset_beyond_the_tolerance_counts_only_when_its_interval_clears_it() -> None:
    def fit(ci_u: tuple[float, float]) -> projection.CalibrationFit:
        return projection.CalibrationFit(
            camera="RM1",
            n=100,
            offset_px=(10.0, 0.0),
            ci_u=ci_u,
            ci_v=(-1.0, 1.0),
            depth_term=(0.0, 0.0),
            share_above=0.5,
            bound_px=3.2,
            example_row=0,
            tolerance_px=(8.0, 8.0),
        )

    assert not fit((5.0, 15.0)).significant  # +10 px, but the fit may be +5: within +-8
    assert fit((9.0, 11.0)).significant
    assert dataclasses.replace(fit((5.0, 15.0)), tolerance_px=(0.0, 0.0)).significant


def test_between_rooms_is_a_prediction_interval_over_recordings() -> None:
    c = np.array([[0.01, 0.03], [0.02, 0.05], [0.03, 0.04], [0.02, 0.04]])
    offset, tolerance = between_rooms(c)
    assert offset == pytest.approx((0.02, 0.04))
    # t(0.975, 3) = 3.182; sd 0.00816 on both axes; sqrt(1 + 1/4)
    assert tolerance == pytest.approx((3.182 * 0.008165 * 1.118,) * 2, rel=1e-3)
    # Two recordings say nothing about the spread: no tolerance.
    assert between_rooms(c[:2])[1] == (0.0, 0.0)
    # Beyond on one axis is beyond; no tolerance tolerates nothing.
    inside_outside = np.array([[0.8, 0.8], [1.2, 0.1], [0.0, -1.5]])
    assert projection.beyond_tolerance(inside_outside, (1.0, 1.0)).tolist() == [False, True, True]
    assert projection.beyond_tolerance(inside_outside[:1], (0.0, 0.0)).tolist() == [True]


def test_an_offset_that_falls_with_distance_is_the_model_not_the_calibration() -> None:
    index, pred = calibration_case((0.0, 0.0), (6.0, -8.0), seed=1)
    findings, summary = projection.calibration_findings(
        index, pred, np.ones(len(index)), {"RM1": 160}
    )
    assert findings == [] and not summary["RM1"]["significant"]


# ============================================================================================
# Data audits
# ============================================================================================


def test_longest_increasing_names_the_misplaced_frames() -> None:
    keep = datafaults.longest_increasing(np.array([1, 2, 3, 10, 4, 5, 6], float))
    assert keep.tolist() == [True, True, True, False, True, True, True]
    assert datafaults.longest_increasing(np.array([], float)).tolist() == []


def test_image_problems() -> None:
    ok, jpeg = cv2.imencode(".jpg", np.zeros((90, 160, 3), np.uint8))
    good = jpeg.tobytes()
    assert datafaults.image_problem(good, CAM) is None
    assert "cut off" in datafaults.image_problem(good[: len(good) // 2], CAM)
    assert "not JPEG" in datafaults.image_problem(b"GIF89a....", CAM)
    assert "does not decode" in datafaults.image_problem(
        b"\xff\xd8" + b"\x00" * 50 + b"\xff\xd9", CAM
    )
    small = cv2.imencode(".jpg", np.zeros((36, 64, 3), np.uint8))[1].tobytes()
    assert "calibration says 160x90" in datafaults.image_problem(small, CAM)


def test_duplicated_and_out_of_order_frames(tmp_path: Path) -> None:
    from ledpretext.recording import Recording, RecordingWriter
    from ledpretext.robots import robomaster_s1

    robots = [robomaster_s1("RM1"), robomaster_s1("RM2")]
    jpeg = cv2.imencode(".jpg", np.full((90, 160, 3), 80, np.uint8))[1].tobytes()
    path = tmp_path / "disorder.mcap"
    frame_times = [T0 + k * 333_000_000 for k in range(8)]
    written = frame_times[:3] + [frame_times[5]] + frame_times[3:5] + frame_times[6:]
    written.append(frame_times[7])  # a repeated timestamp
    with RecordingWriter(path, robots, {"RM1": CAM}) as w:
        for rid in ("RM1", "RM2"):
            for k in range(-1, 60):
                w.write_pose(
                    rid, T0 + k * 50_000_000, (0.0 if rid == "RM1" else 2.0, 0, 0), (0, 0, 0, 1)
                )
        for t in written:
            w.write_image("RM1", t, jpeg)
    with Recording.open(path) as rec:
        findings = datafaults.timestamp_findings(rec.index)
        index = rec.index
    kinds = {f.kind: f for f in findings}
    assert set(kinds) == {"duplicate_timestamp", "out_of_order"}
    late = [f for f in findings if f.kind == "out_of_order"]
    assert [int(index.loc[f.row, "t_ns"]) for f in late] == [frame_times[5]]
    assert kinds["duplicate_timestamp"].t_ns == frame_times[7]


def test_stream_duplicates() -> None:
    t = np.array([1, 2, 2, 3], np.int64)
    found = datafaults.stream_timestamp_findings({"RM1": t}, {"RM2": np.arange(3)})
    assert len(found) == 1 and found[0].subject == "pose RM1" and found[0].row is None


# ============================================================================================
# The whole audit, the store and exclusion lists
# ============================================================================================


def test_the_injected_dropout_is_found_and_the_clean_twin_has_no_mocap_findings(
    faulty_pair,
) -> None:
    from ledpretext.recording import Recording

    faulty, _, clean, _ = faulty_pair
    found = {}
    for name, path in (("faulty", faulty), ("clean", clean)):
        with Recording.open(path) as rec:
            robots = sorted(rec.robots)
            found[name] = audit_index(
                rec.index,
                led_names=rec.led_names,
                led_events={r: rec.led_events(r) for r in robots},
                poses={r: rec.poses(r) for r in robots},
                cameras=rec.cameras,
                read_jpeg=rec.jpeg,
            ).findings
            start = int(rec.poses("RM1")[0][0])
    gaps = [f for f in found["faulty"] if f.kind == "mocap_gap"]
    assert gaps and {f.subject for f in gaps} == {"RM2"}
    assert all(f.data["start_ns"] <= start + 4e9 and f.data["end_ns"] >= start + 6e9 for f in gaps)
    assert [f.kind for f in found["faulty"]] == ["mocap_gap"] * len(gaps)
    assert found["clean"] == []


def test_audit_index_runs_every_audit_and_counts_them() -> None:
    table = synthetic_table(minutes=4, delay_s=0.3, flip=0.05, seed=9)
    index = table.index
    index["jpeg_offset"] = np.arange(len(index)) * 1000
    index["jpeg_length"] = 1000
    index["chunk_offset"] = index["chunk_jpeg_offset"] = -1
    pred = noisy_predictions(table, np.random.default_rng(7))
    t, pos, quat = mocap_track(250.0)
    result = audit_index(
        index,
        led_names=LEDS,
        led_events=table.events,
        poses={"RM1": (t, pos * 0, quat), "RM2": (t, pos * 0, quat)},
        cameras={"RM1": CAM, "RM2": CAM},
        predictions=pred,
    )
    counts = result.counts()
    assert counts["led_label"] > 0 and counts["led_lag"] > 0 and counts["clock_offset"] == 2
    assert "mocap_gap" not in counts and result.summary["counts"] == counts
    assert "images not decoded" in result.summary["notes"]
    stats = result.summary["led_labels"]
    flagged = sum(s["flagged_messages"] for s in stats)
    assert 0 < flagged < sum(s["flagged_rows"] for s in stats) == counts["led_label"]
    judged = sum(s["messages"] for s in stats)
    assert (
        f"LED labels: {counts['led_label']} led_label rows come from {flagged} of the {judged} "
        "LED messages judged"
    ) in " ".join(result.summary["notes"])
    assert {o["camera"] for o in result.summary["clock_offsets"]} == {"RM1", "RM2"}
    assert all(f.kind in KINDS for f in result.findings)


def sample_findings() -> list[Finding]:
    return [
        Finding("led_label", 0.9, "bf wrong", row=3, frame=3, camera="RM1", peer="RM2",
                t_ns=T0, subject="bf"),
        Finding("led_label", 0.4, "tl unsure", row=5, frame=5, camera="RM1", peer="RM2",
                t_ns=T0 + 1, subject="tl"),
        Finding("mocap_gap", 0.7, "gap", row=5, frame=5, camera="RM1", peer="RM2",
                t_ns=T0 + 1, subject="RM2", data={"gap_s": float("nan")}),
        Finding("clock_offset", 0.95, "lag", camera="RM1", peer="RM2"),
    ]  # fmt: skip


def test_store_runs_findings_reviews_and_exclusions(tmp_path: Path) -> None:
    store = AuditStore(tmp_path / "runs" / "ledpretext.sqlite")
    rec = tmp_path / "a.mcap"
    rec.write_bytes(b"")
    first = store.save_run(rec, sample_findings(), started_at="2024-01-01T00:00:00Z")
    page = store.findings(first)
    assert page.total == 4 and [f.score for f in page.findings] == [0.95, 0.9, 0.7, 0.4]
    assert page.findings[2].data == {"gap_s": None}  # NaN stored as null (browsers reject NaN)
    by_kind = store.findings(first, kinds=["led_label"], min_score=0.5)
    assert [f.subject for f in by_kind.findings] == ["bf"]
    ids = {f.explanation: f.id for f in page.findings}
    assert store.review([ids["bf wrong"], ids["gap"]], "bad_label", reviewer="me") == 2
    assert store.review([ids["tl unsure"]], "fine") == 1
    reviewed = store.finding(ids["bf wrong"])
    assert reviewed.verdict == "bad_label" and reviewed.reviewed_at.endswith("Z")
    counts = store.counts(first)
    assert counts["led_label"] == {"total": 2, "unreviewed": 0, "bad_label": 1, "fine": 1,
                                   "unsure": 0}  # fmt: skip
    assert store.findings(first, verdict="unreviewed").total == 1  # the clock offset
    # Running the audit again keeps the reviews (they belong to the finding, not the run).
    second = store.save_run(rec, sample_findings(), started_at="2024-01-02T00:00:00Z")
    assert store.latest_run(rec).id == second and [r.id for r in store.runs("a.mcap")] == [
        second,
        first,
    ]
    again = {f.explanation: f for f in store.findings(second).findings}
    assert again["bf wrong"].verdict == "bad_label" and again["tl unsure"].verdict == "fine"
    assert store.excluded_rows("a.mcap", ExclusionRule("reviewed")) == [3, 5]
    assert store.excluded_rows("a.mcap", ExclusionRule("reviewed", kinds=("led_label",))) == [3]
    # An LED finding leaves out that LED's label, a mocap finding the frame.
    assert store.exclusion_entries("a.mcap", ExclusionRule("reviewed")) == [(3, "bf"), (5, "")]
    whole = ExclusionRule("reviewed", per_led=False)
    assert store.exclusion_entries("a.mcap", whole) == [(3, ""), (5, "")]
    assert "LED findings as that LED's label" in ExclusionRule().describe()
    # By score: 0.9 and 0.7 pass 0.5; the 'fine' one (0.4) would not pass anyway.
    assert store.excluded_rows("a.mcap", ExclusionRule("score", 0.5)) == [3, 5]
    store.review([again["gap"].id], None)  # cleared
    store.review([again["bf wrong"].id], "fine")
    assert store.excluded_rows("a.mcap", ExclusionRule("score", 0.5)) == [5]
    assert store.excluded_rows("a.mcap", ExclusionRule("reviewed")) == []
    with pytest.raises(ConfigError, match="verdict"):
        store.review([1], "wrong")
    with pytest.raises(ConfigError, match="kinds"):
        store.excluded_rows("a.mcap", ExclusionRule("score", kinds=("nope",)))
    with sqlite3.connect(store.path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {t for t in tables if not t.startswith("sqlite")} == {
        "audit_meta", "audit_run", "audit_finding", "audit_review"
    }  # fmt: skip


def test_store_shares_the_file_with_other_tables(tmp_path: Path) -> None:
    path = tmp_path / "ledpretext.sqlite"
    with sqlite3.connect(path) as conn:  # as the job store (issue 5) would have made it
        conn.execute("CREATE TABLE job (id INTEGER PRIMARY KEY, state TEXT)")
        conn.execute("INSERT INTO job (state) VALUES ('running')")
    store = AuditStore(path)
    store.save_run(tmp_path / "x.mcap", sample_findings()[:1], started_at="t")
    with sqlite3.connect(path) as conn:
        assert conn.execute("SELECT state FROM job").fetchone()[0] == "running"


def test_led_ensemble_is_the_mean_logit_of_the_models_that_predicted() -> None:
    nan = np.nan
    probs = np.array([[[0.9, 0.5], [nan, nan], [0.2, nan]], [[0.5, 0.5], [nan, nan], [nan, nan]]])
    pooled = ensemble_leds(probs)  # (models 2, rows 3, LEDs 2)
    logit_09 = np.log(0.9 / 0.1)
    assert np.isclose(pooled[0, 0], 1 / (1 + np.exp(-logit_09 / 2)))  # 0.9 and 0.5 -> 0.75
    assert pooled[0, 1] == 0.5
    assert np.isnan(pooled[1]).all()  # no model predicted row 1 (undecodable frame)
    assert np.isclose(pooled[2, 0], 0.2) and np.isnan(pooled[2, 1])  # one model: its own value


def test_heading_ensemble_is_the_circular_mean_across_the_seam() -> None:
    nan = np.nan
    deg = np.radians
    psi = np.array([[deg(170), deg(10), nan, deg(30)], [deg(-170), deg(30), nan, nan]])
    pooled = np.degrees(ensemble_headings(psi))  # (models 2, rows 4)
    assert np.isclose(abs(pooled[0]), 180) and np.isclose(pooled[1], 20)  # not 0 at the seam
    assert np.isnan(pooled[2]) and np.isclose(pooled[3], 30)


def test_exclusion_list_round_trips_through_the_training_reader(tmp_path: Path) -> None:
    entries = [("/data/a.mcap", 5), ("a.mcap", 3), ("a.mcap", 5, ""), ("a.mcap", 5, "tl"),
               ("a.mcap", 6, "tl"), ("a.mcap", 6, "bf")]  # fmt: skip
    text = format_exclusion_list(entries, ["why"])
    # Row 5's whole frame is listed, so its LED entry is redundant.
    assert text.splitlines() == [
        "# why", "recording,row,led", "a.mcap,3,", "a.mcap,5,", "a.mcap,6,bf", "a.mcap,6,tl"
    ]  # fmt: skip
    path = write_exclusion_list(tmp_path / "sub" / "ex.csv", entries, ["one", "two"])
    assert read_exclusions(path) == {
        ("a.mcap", 3, ""), ("a.mcap", 5, ""), ("a.mcap", 6, "bf"), ("a.mcap", 6, "tl")
    }  # fmt: skip
    with pytest.raises(ValueError, match="cannot be written"):
        format_exclusion_list([("a,b.mcap", 1)])
    with pytest.raises(ValueError, match="cannot be written"):
        format_exclusion_list([("a.mcap", 1, "t,l")])


def test_model_assignment_prefers_held_out_models() -> None:
    trained = [np.array([True, True, False, False]), np.array([False, True, True, False])]
    model, held = assign_models(trained)
    assert model.tolist() == [1, 0, 0, 0] and held.tolist() == [True, False, True, True]
    pred = pd.DataFrame({"row": [2, 0], "x": [1.0, 2.0], "held_out": [True, False]})
    index = pd.DataFrame({"row": [0, 1, 2]})
    assert np.allclose(aligned(pred, index, "x"), [2.0, np.nan, 1.0], equal_nan=True)
    assert aligned(pred, index, "held_out").tolist() == [False, False, True]


def test_audit_config_names_bad_fields() -> None:
    with pytest.raises(ConfigError, match="offset_step_ms"):
        AuditConfig(offset_step_ms=0).validate()
    with pytest.raises(ConfigError, match="checkpoint"):
        AuditConfig(checkpoint=(Path("/nonexistent.safetensors"),)).validate()


# ============================================================================================
# The command line: audit, export, train --exclude
# ============================================================================================


def test_cli_audit_then_export_then_train_takes_the_list(
    recording_factory, tmp_path: Path, capsys, monkeypatch
) -> None:
    import ledpretext.train as train_module
    from ledpretext.cli import main

    written = recording_factory("cli.mcap")  # its first and last frames have held poses
    store = tmp_path / "runs" / "ledpretext.sqlite"
    assert main(["audit", str(written.path), "--store", str(store), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "mocap_held" in out and "no checkpoint" in out and f"run 1 in {store}" in out
    audit_store = AuditStore(store)
    run = audit_store.latest_run(written.path)
    page = audit_store.findings(run.id, kinds=["mocap_held"])
    assert page.total >= 2 and run.recording == "cli.mcap"
    audit_store.review([page.findings[0].id], "bad_label")

    listed = tmp_path / "exclude.csv"
    assert (
        main(["audit-export", str(written.path), "--out", str(listed), "--store", str(store)]) == 0
    )
    assert read_exclusions(listed) == {("cli.mcap", page.findings[0].row, "")}  # a whole frame
    by_score = tmp_path / "by_score.csv"
    args = ["audit-export", "cli.mcap", "--out", str(by_score), "--store", str(store)]
    assert main([*args, "--mode", "score", "--min-score", "0"]) == 0
    assert {r for _, r, _ in read_exclusions(by_score)} == {f.row for f in page.findings}
    assert main([*args, "--store", str(tmp_path / "none.sqlite")]) == 2

    seen = {}
    monkeypatch.setattr(train_module, "train", lambda config: seen.setdefault("c", config))
    code = main(["train", "--data.recordings", str(written.path), "--exclude", str(listed)])
    assert code == 0 and seen["c"].data.exclude == listed
    assert "exclusion list" in capsys.readouterr().out
    assert main(["audit", str(tmp_path / "missing.mcap"), "--store", str(store)]) == 2
