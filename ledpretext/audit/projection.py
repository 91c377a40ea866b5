"""Projection audits: mocap says "in view" where the model sees nothing (or the reverse), and a
camera calibration the model's positions disagree with by a constant offset (pure).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ledpretext.audit.findings import (
    CALIBRATION,
    PROJECTED_INSIDE,
    PROJECTED_OUTSIDE,
    Finding,
    records,
    row_finding,
)
from ledpretext.audit.labelnoise import auc, label_error_posterior, logit
from ledpretext.audit.occlusion import OcclusionOptions, occlusion_scores
from ledpretext.audit.predictions import aligned
from ledpretext.robots import CameraIntrinsics, RobotDescription


@dataclass(frozen=True)
class ProjectionOptions:
    # The model's presence score must tell in-view from out-of-view frames at least this well
    # (ROC AUC against the mocap label) for its disagreements to mean anything.
    min_auc: float = 0.75
    # A calibration offset below this share of the image width is not reported.
    min_calibration_offset: float = 0.02
    min_calibration_rows: int = 30
    block_s: float = 10.0  # bootstrap block length for the calibration offset (frames correlate)
    bootstrap: int = 300
    seed: int = 0
    # An in-view frame where the model sees nothing is not a finding when its lines of sight run
    # into something the other frames' misses put on the floor (`occlusion`) with at least this
    # score (above 1: never explained).
    occlusion_threshold: float = 0.6
    occlusion: OcclusionOptions = OcclusionOptions()
    # A frame is a finding where the fit puts mocap's "in view" at least this likely wrong.
    min_posterior: float = 0.5


@dataclass
class ProjectionStats:
    n_frames: int = 0
    auc: float = float("nan")  # of the presence score against mocap's "in view"
    separation: float = float("nan")  # d' of the presence logits of in-view and out-of-view
    flagged_outside: int = 0
    flagged_inside: int = 0
    partly_in_view: int = 0  # out-of-view frames left out: the robot's body reaches into the image
    explained_by_occlusion: int = 0  # in-view frames the model misses, behind a carved occluder
    note: str = ""
    calibration: dict[str, dict] = field(default_factory=dict)  # per camera


def frame_rows(index: pd.DataFrame) -> pd.DataFrame:
    """One row per frame: its visible peer's row if exactly one is visible, its only row if it has
    one peer; frames with several visible peers (or several peers, none visible) are left out,
    since the network's single position cannot be matched to one of them."""
    visible = index["visible"].to_numpy(bool)
    frames = index["frame"].to_numpy()
    n_rows = pd.Series(1, index=frames).groupby(level=0).transform("sum").to_numpy()
    n_vis = pd.Series(visible, index=frames).groupby(level=0).transform("sum").to_numpy()
    keep = (visible & (n_vis == 1)) | ((n_rows == 1) & (n_vis == 0))
    return index[keep]


def partly_in_view(
    index: pd.DataFrame, cameras: Mapping[str, CameraIntrinsics], radius_m: Mapping[str, float]
) -> np.ndarray:
    """Per row: mocap says the peer is out of view, but its reference point projects within the
    peer's own radius (`radius_m` per peer, `robot_radius`) of the image, so part of its body
    shows.

    Mocap's "in view" is about one point, inside the image and inside the radius where the lens
    model is trusted; a robot whose centre is a few pixels past the border, or close to the camera
    at the image's edge, still fills part of the frame, and a model that sees it there is right.
    Measured on the audit benchmark's clean room (seed-0 Table I model): of 35 false
    `projected_outside` findings, 26 had the centre 1-11 px past the border and 9 inside the
    image beyond the trusted lens radius (at its edges, 0.4-1.2 m away); about 2,800 robot pixels
    drawn on average.
    """
    visible = index["visible"].to_numpy(bool)
    u, v = index["u"].to_numpy(np.float64), index["v"].to_numpy(np.float64)
    depth = index["depth"].to_numpy(np.float64)
    margin = radius_px(index, cameras, radius_m)
    width = per_camera(index, {c: cam.width for c, cam in cameras.items()})
    height = per_camera(index, {c: cam.height for c, cam in cameras.items()})
    with np.errstate(invalid="ignore"):
        near = (
            (depth > 0)
            & (u > -margin) & (u < width + margin)
            & (v > -margin) & (v < height + margin)
        )  # fmt: skip
    return near & ~visible


def per_camera(index: pd.DataFrame, values: Mapping[str, float]) -> np.ndarray:
    """Per row, its camera's value (NaN for a camera not in `values`)."""
    return index["camera"].astype(str).map(values).to_numpy(np.float64)


def radius_px(
    index: pd.DataFrame, cameras: Mapping[str, CameraIntrinsics], radius_m: Mapping[str, float]
) -> np.ndarray:
    """Per row, the peer's radius (`radius_m` per peer) in pixels at its depth; NaN where the
    camera, the radius or a positive depth is missing."""
    focal = per_camera(index, {c: max(cam.fx, cam.fy) for c, cam in cameras.items()})
    known = {p: r for p, r in radius_m.items() if r > 0}
    radius = index["peer"].astype(str).map(known).to_numpy(np.float64)
    depth = index["depth"].to_numpy(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = focal * radius / depth
    return np.where(depth > 0, out, np.nan)


def robot_radius(robot: RobotDescription) -> float:
    """How far the robot's body reaches from its reference point [m], taken as the distance of
    its farthest LED (LEDs sit on the outside of the chassis); 0 without LEDs."""
    ref = np.asarray(robot.reference_point, np.float64)
    if not robot.leds:
        return 0.0
    pos = np.array([led.position for led in robot.leds], np.float64)
    return float(np.max(np.linalg.norm(pos - ref, axis=1)))


def projection_findings(
    index: pd.DataFrame,
    predictions: pd.DataFrame,
    options: ProjectionOptions = ProjectionOptions(),
    ambiguous: np.ndarray | None = None,
    peer_radius_m: Mapping[str, float] | None = None,
) -> tuple[list[Finding], ProjectionStats, np.ndarray]:
    """Frames where the model confidently contradicts mocap's "in view".

    `label_error_posterior` on a presence score against the index's `visible`, one frame per
    unit: the largest P logit (`p_max_logit`) where the predictions have it, else the logit of
    `p_peak`. (Measured on the audit benchmark's room, seed-0 Table I model: AUC 0.85 against
    mocap's "in view" for the logit, 0.78 for `p_peak`, which saturates at 1 on half the
    in-view frames.) Also returns, per index row, whether the model sees the peer (the fit's
    class 1 is the more likely one; NaN where not judged), for the calibration audit. Rows in
    `ambiguous` (per index row; `partly_in_view`) are not judged. With `peer_radius_m` (peer ->
    `robot_radius`) and mocap positions in the index, an in-view frame the model misses is not
    a finding where `occlusion.occlusion_scores` puts an occluder on its lines of sight
    (`options.occlusion_threshold`; counted in the stats instead).
    """
    index = index.reset_index(drop=True)
    stats = ProjectionStats()
    sees = np.full(len(index), np.nan)
    frames = frame_rows(index)
    if ambiguous is not None:
        left_out = np.asarray(ambiguous, bool)[frames.index.to_numpy()]
        stats.partly_in_view = int(left_out.sum())
        frames = frames[~left_out]
    score, describe = presence_score(predictions, frames)
    use = np.isfinite(score)
    frames, score = frames[use], score[use]
    stats.n_frames = len(frames)
    labels = frames["visible"].to_numpy(bool)
    if len(frames) < 10 or labels.all() or not labels.any():
        stats.note = "needs frames with and without the peer in view"
        return [], stats, sees
    stats.auc = auc(score, labels)
    if not stats.auc >= options.min_auc:
        stats.note = (
            f"the model's presence score tells in-view from out-of-view frames with AUC "
            f"{stats.auc:.2f} < {options.min_auc}: projection audit skipped"
        )
        return [], stats, sees
    fit = label_error_posterior(labels.astype(np.int64), score)
    if fit is None:
        stats.note = "too few frames with or without the peer in view"
        return [], stats, sees
    stats.separation = fit.separation
    # Units are the frames in order (ids 0..n-1), so the fit's arrays line up with `frames`.
    p_wrong = fit.p_wrong
    sees[frames.index.to_numpy()] = np.where(labels, 1.0 - p_wrong, p_wrong)
    typical = describe(float(np.median(score[labels])))
    hidden = np.full(len(index), np.nan)
    if peer_radius_m:
        carved = occlusion_scores(index, sees, peer_radius_m, options.occlusion)
        hidden = hidden if carved is None else carved
    findings = []
    t0 = int(index["t_ns"].min())
    flagged = np.flatnonzero(fit.judged_wrong(options.min_posterior))
    for k, r in zip(flagged, records(frames.iloc[flagged], "u", "v", "depth"), strict=True):
        when = f"{(int(r['t_ns']) - t0) / 1e9:.2f} s"
        if labels[k]:
            behind = float(hidden[int(frames.index[k])])
            if behind >= options.occlusion_threshold:
                stats.explained_by_occlusion += 1
                continue
            clear = (
                f"; the other frames saw nothing standing in the way (occluder score {behind:.2f})"
                if np.isfinite(behind)
                else ""
            )
            stats.flagged_inside += 1
            text = (
                f"mocap projects {r['peer']} into the image at ({r['u']:.0f}, {r['v']:.0f}) px, "
                f"{r['depth']:.2f} m away, but the model barely sees a robot: "
                f"{describe(score[k])} (in-view frames: {typical} in the median; {when}"
                f"{clear}): occluded, or the pose is wrong"
            )
            kind = PROJECTED_INSIDE
        else:
            stats.flagged_outside += 1
            where = (
                f"outside the image at ({r['u']:.0f}, {r['v']:.0f}) px"
                if np.isfinite(r["u"])
                else "behind the camera"
            )
            u, v = predictions_at(predictions, int(r["row"]))
            text = (
                f"mocap puts {r['peer']} {where}, but the model sees a robot at ({u:.0f}, "
                f"{v:.0f}) px: {describe(score[k])}, as on in-view frames ({typical} in the "
                f"median; {when})"
            )
            kind = PROJECTED_OUTSIDE
        findings.append(
            row_finding(
                r, kind, float(p_wrong[k]), text, subject=str(r["peer"]), presence=float(score[k])
            )
        )
    return findings, stats, sees


def presence_score(
    predictions: pd.DataFrame, rows: pd.DataFrame
) -> tuple[np.ndarray, Callable[[float], str]]:
    """Per row, how strongly the model sees a robot (a logit), and how to say a value of it."""
    strength = aligned(predictions, rows, "p_max_logit")
    if np.isfinite(strength).any():
        return strength, lambda x: f"largest P logit {x:.1f}"
    peak = aligned(predictions, rows, "p_peak")
    return logit(peak), lambda x: f"P_n peak holds {1 / (1 + np.exp(-x)):.0%} of the mass"


def predictions_at(predictions: pd.DataFrame, row: int) -> tuple[float, float]:
    hit = predictions[predictions["row"] == row]
    if not len(hit):
        return float("nan"), float("nan")
    return float(hit["u_pred"].iloc[0]), float(hit["v_pred"].iloc[0])


@dataclass(frozen=True)
class CalibrationFit:
    """Offset of the model's positions from the projections: d = c + k / depth, per axis."""

    camera: str
    n: int
    offset_px: tuple[float, float]  # c = (c_u, c_v): the same at every distance
    ci_u: tuple[float, float]
    ci_v: tuple[float, float]
    depth_term: tuple[float, float]  # k [px m]: what the model tracks vs the reference point
    share_above: float  # bootstrap share with |c| above the bound and outside the tolerance
    bound_px: float
    example_row: int
    tolerance_px: tuple[float, float] = (0.0, 0.0)  # how far the model's own offset moves

    @property
    def significant(self) -> bool:
        # The 95% interval must clear, on one axis, the range the model's own offset moves in
        # between recordings (zero where unknown): both the audited camera's fit and the
        # model's habit are uncertain, and only an offset beyond both is the camera's.
        tu, tv = self.tolerance_px
        u0, u1 = self.ci_u
        v0, v1 = self.ci_v
        clears = u0 > tu or u1 < -tu or v0 > tv or v1 < -tv
        return bool(clears and float(np.hypot(*self.offset_px)) >= self.bound_px)


def beyond_tolerance(c: np.ndarray, tolerance: tuple[float, float]) -> np.ndarray:
    """(n, 2) offsets -> (n,) whether each is beyond the tolerance on at least one axis (any
    nonzero offset is where the tolerance is (0, 0): unknown)."""
    return np.any(np.abs(c) > np.asarray(tolerance, np.float64), axis=1)


def fit_offsets(
    du: np.ndarray, dv: np.ndarray, inv_depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares (c, k) per axis of d = c + k / depth; returns (c (2,), k (2,))."""
    X = np.stack([np.ones_like(inv_depth), inv_depth], axis=1)
    coef, *_ = np.linalg.lstsq(X, np.stack([du, dv], axis=1), rcond=None)
    return coef[0], coef[1]


def robust_rows(du: np.ndarray, dv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Rows with finite offsets and depth, within four robust deviations of the median offset
    on both axes (the rest are misdetections, not calibration)."""
    ok = np.isfinite(du) & np.isfinite(dv) & (depth > 0)
    for d in (du, dv):
        med = np.median(d[ok]) if ok.any() else 0.0
        mad = 1.4826 * np.median(np.abs(d[ok] - med)) if ok.any() else 0.0
        ok &= np.abs(d - med) <= 4 * max(mad, 1.0)
    return ok


def calibration_fit(
    part: pd.DataFrame,
    u_pred: np.ndarray,
    v_pred: np.ndarray,
    width: int,
    options: ProjectionOptions,
    tolerance_px: tuple[float, float] = (0.0, 0.0),
) -> CalibrationFit | None:
    """The constant offset of one camera's confident in-view rows, with block-bootstrap CIs.

    A principal-point (or mount-rotation) error moves every projection by the same pixels; what
    the model localizes instead of the reference point (e.g. the lit LEDs above it) is a fixed
    3D offset, whose image shift falls with distance: the 1/depth term takes it. Rows more than
    four robust standard deviations off the median are left out (misdetections). An offset
    inside `tolerance_px` (how far the model's own offset moves between recordings) is the
    model's, not the camera's.
    """
    du = u_pred - part["u"].to_numpy()
    dv = v_pred - part["v"].to_numpy()
    depth = part["depth"].to_numpy()
    ok = robust_rows(du, dv, depth)
    if ok.sum() < options.min_calibration_rows:
        return None
    du, dv, inv = du[ok], dv[ok], 1.0 / depth[ok]
    t = part["t_ns"].to_numpy()[ok]
    c, k = fit_offsets(du, dv, inv)
    blocks = np.floor((t - t.min()) / (options.block_s * 1e9)).astype(np.int64)
    ids = np.unique(blocks)
    rng = np.random.default_rng(options.seed)
    bound = options.min_calibration_offset * width
    boot = []
    for _ in range(options.bootstrap):
        pick = rng.choice(ids, len(ids))
        sel = np.concatenate([np.flatnonzero(blocks == b) for b in pick])
        if len(np.unique(inv[sel])) < 2:
            continue
        boot.append(fit_offsets(du[sel], dv[sel], inv[sel])[0])
    boot_arr = np.array(boot) if boot else np.zeros((1, 2)) + c
    ci_u = (float(np.percentile(boot_arr[:, 0], 2.5)), float(np.percentile(boot_arr[:, 0], 97.5)))
    ci_v = (float(np.percentile(boot_arr[:, 1], 2.5)), float(np.percentile(boot_arr[:, 1], 97.5)))
    above = (np.hypot(boot_arr[:, 0], boot_arr[:, 1]) >= bound) & beyond_tolerance(
        boot_arr, tolerance_px
    )
    share = float(above.mean())
    residual = np.hypot(du - c[0] - k[0] * inv, dv - c[1] - k[1] * inv)
    offsets = np.hypot(du - c[0], dv - c[1])
    example = int(part["row"].to_numpy()[ok][np.argmin(offsets + residual)])
    return CalibrationFit(
        camera=str(part["camera"].iloc[0]),
        n=int(ok.sum()),
        offset_px=(float(c[0]), float(c[1])),
        ci_u=ci_u,
        ci_v=ci_v,
        depth_term=(float(k[0]), float(k[1])),
        share_above=share,
        bound_px=bound,
        example_row=example,
        tolerance_px=tolerance_px,
    )


def calibration_findings(
    index: pd.DataFrame,
    predictions: pd.DataFrame,
    sees: np.ndarray,
    widths: dict[str, int],
    options: ProjectionOptions = ProjectionOptions(),
) -> tuple[list[Finding], dict[str, dict]]:
    """Per camera: a finding when its confident in-view rows sit off the projection by a constant.

    `sees` (from `projection_findings`) picks rows where the model sees the peer (>= 0.5).
    """
    index = index.reset_index(drop=True)
    findings: list[Finding] = []
    summary: dict[str, dict[str, Any]] = {}
    confident = np.nan_to_num(sees, nan=0.0) >= 0.5
    # The model's own constant offset on the recordings of its data config
    # (`u_ref_offset`, `v_ref_offset`; predictions.reference_offset): a pretext model's P sits a
    # cell or two off the reference point at every distance, exactly what a principal-point error
    # does, so only the offset beyond the model's own is the camera's; and beyond how far the
    # model's own moves between recordings (`u_ref_tolerance`, `v_ref_tolerance`).
    ref_u = np.nan_to_num(aligned(predictions, index, "u_ref_offset"), nan=0.0)
    ref_v = np.nan_to_num(aligned(predictions, index, "v_ref_offset"), nan=0.0)
    tol_u = np.nan_to_num(aligned(predictions, index, "u_ref_tolerance"), nan=0.0)
    tol_v = np.nan_to_num(aligned(predictions, index, "v_ref_tolerance"), nan=0.0)
    u_pred = aligned(predictions, index, "u_pred") - ref_u
    v_pred = aligned(predictions, index, "v_pred") - ref_v
    for camera in sorted(index["camera"].unique()):
        sel = (index["camera"] == camera).to_numpy() & confident & index["visible"].to_numpy(bool)
        tolerance = (
            (float(np.mean(tol_u[sel])), float(np.mean(tol_v[sel]))) if sel.any() else (0, 0)
        )
        fit = calibration_fit(
            index[sel], u_pred[sel], v_pred[sel], widths.get(str(camera), 640), options, tolerance
        )
        if fit is None:
            summary[str(camera)] = {"note": "too few confident in-view frames"}
            continue
        summary[str(camera)] = {
            "n": fit.n,
            "offset_px": fit.offset_px,
            "model_offset_px": (float(np.mean(ref_u[sel])), float(np.mean(ref_v[sel]))),
            "ci_u": fit.ci_u,
            "ci_v": fit.ci_v,
            "depth_term": fit.depth_term,
            "model_tolerance_px": fit.tolerance_px,
            "significant": fit.significant,
        }
        if not fit.significant:
            continue
        cu, cv = fit.offset_px
        beyond = (
            ", beyond its own offset on its training and validation recordings"
            if np.any(ref_u[sel]) or np.any(ref_v[sel])
            else ""
        )
        if any(fit.tolerance_px):
            beyond += (
                f" and beyond how far that moves between them (+-{fit.tolerance_px[0]:.1f}, "
                f"+-{fit.tolerance_px[1]:.1f} px)"
            )
        findings.append(
            Finding(
                kind=CALIBRATION,
                score=fit.share_above,
                explanation=(
                    f"the model's position sits ({cu:+.1f}, {cv:+.1f}) px from the projection at "
                    f"every distance{beyond} (95% CI u {fit.ci_u[0]:+.1f} .. {fit.ci_u[1]:+.1f}, "
                    f"v {fit.ci_v[0]:+.1f} .. {fit.ci_v[1]:+.1f}; {fit.n} confident in-view "
                    f"frames of {camera}): {camera}'s calibration (principal point or camera "
                    f"mount rotation) may be off by about ({-cu:+.1f}, {-cv:+.1f}) px"
                ),
                camera=str(camera),
                data={**summary[str(camera)], "example_row": fit.example_row},
            )
        )
    return findings, summary
