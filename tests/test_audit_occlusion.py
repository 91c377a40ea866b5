"""The occlusion map carved from lines of sight: frames behind something other frames ran into are
explained, a frame alone on a free line of sight is not, and the projection audit leaves the
explained ones out."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from ledpretext.audit import occlusion, projection

T0 = 1_700_000_000_000_000_000
OCCLUDER, OCCLUDER_R = np.array([0.0, 0.0]), 0.35  # a pillar in the middle of the room [m]
PEER_R = 0.18


def hidden_by_pillar(cam: np.ndarray, peer: np.ndarray) -> np.ndarray:
    """Per row, whether the segment camera -> peer passes within the pillar's radius."""
    d = peer - cam
    t = np.clip(np.einsum("ij,ij->i", OCCLUDER - cam, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    closest = cam + t[:, None] * d
    return np.linalg.norm(closest - OCCLUDER, axis=1) < OCCLUDER_R


def room(n: int = 1800, seed: int = 0, fault: slice = slice(900, 906)) -> pd.DataFrame:
    """Two robots in a 4 m room with a pillar, 3 frames per second; the model sees the peer
    unless the pillar hides it, except in `fault` (two seconds), where mocap puts the peer in
    the open, far from the pillar, but the model sees nothing (a wrong pose)."""
    rng = np.random.default_rng(seed)

    def outside_pillar(k: int) -> np.ndarray:
        p = rng.uniform(-2, 2, (k, 2))
        bad = np.linalg.norm(p - OCCLUDER, axis=1) < OCCLUDER_R + 0.3
        p[bad] = rng.uniform(1.2, 2, (int(bad.sum()), 2)) * rng.choice([-1, 1], (int(bad.sum()), 2))
        return p

    cam, peer = outside_pillar(n), outside_pillar(n)
    k = len(range(n)[fault])
    cam[fault] = np.array([-1.8, 1.6]) + rng.normal(0, 0.05, (k, 2))  # far from the pillar
    peer[fault] = np.array([-0.4, 1.7]) + rng.normal(0, 0.05, (k, 2))
    hidden = hidden_by_pillar(cam, peer)
    sees = np.where(hidden, 0.03, 0.97)
    index = pd.DataFrame(
        {
            "row": np.arange(n),
            "frame": np.arange(n),
            "t_ns": T0 + (np.arange(n) * 1e9 / 3).astype(np.int64),
            "camera": "RM1",
            "peer": "RM2",
            "cam_x": cam[:, 0],
            "cam_y": cam[:, 1],
            "peer_x": peer[:, 0],
            "peer_y": peer[:, 1],
            "visible": True,
            "u": rng.uniform(20, 140, n),
            "v": rng.uniform(20, 70, n),
            "depth": np.linalg.norm(peer - cam, axis=1),
        }
    )
    index["hidden"] = hidden
    index["sees"] = sees
    index["fault"] = False
    index.loc[fault, "fault"] = True
    index.loc[index["fault"], "sees"] = 0.03
    return index


def test_frames_behind_the_pillar_are_explained_and_a_lone_wrong_pose_is_not() -> None:
    index = room()
    scores = occlusion.occlusion_scores(index, index["sees"].to_numpy(), {"RM2": PEER_R})
    assert scores is not None and np.isfinite(scores).all()
    behind = index["hidden"].to_numpy() & ~index["fault"].to_numpy()
    open_fault = index["fault"].to_numpy() & ~index["hidden"].to_numpy()
    assert open_fault.sum() == 6
    assert np.mean(scores[behind] >= 0.8) >= 0.8  # most hidden frames: the pillar explains them
    assert np.all(scores[open_fault] < 0.5)  # the wrong pose has nothing on its line of sight


def test_a_frame_never_explains_itself() -> None:
    """One missed frame on a line no other frame crosses: its own miss does not count."""
    index = room(n=60, fault=slice(0, 0))
    index["sees"] = 0.97
    index.loc[10, "sees"] = 0.03
    scores = occlusion.occlusion_scores(index, index["sees"].to_numpy(), {"RM2": PEER_R})
    assert scores is not None and scores[10] == 0.0


def test_without_mocap_positions_there_is_no_map_and_rows_not_in_view_get_no_score() -> None:
    index = room(n=60)
    sees = index["sees"].to_numpy()
    assert occlusion.occlusion_scores(index.drop(columns="peer_x"), sees, {"RM2": PEER_R}) is None
    index.loc[:9, "visible"] = False
    scores = occlusion.occlusion_scores(index, sees, {"RM2": PEER_R})
    assert scores is not None and np.isnan(scores[:10]).all() and np.isfinite(scores[10:]).all()
    assert np.isnan(occlusion.occlusion_scores(index, sees, {"RM2": 0.0})).all()  # type: ignore[arg-type]


def with_out_of_view_rows(index: pd.DataFrame, k: int = 600) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The room plus out-of-view rows (the presence fit needs both classes), and predictions
    whose largest P logit follows the model's belief."""
    rng = np.random.default_rng(1)
    extra = index.iloc[:k].copy()
    extra["row"] = extra["frame"] = np.arange(len(index), len(index) + k)
    extra["t_ns"] = index["t_ns"].max() + (np.arange(1, k + 1) * 1e9 / 3).astype(np.int64)
    extra["visible"], extra["u"], extra["sees"] = False, np.nan, 0.03
    full = pd.concat([index, extra], ignore_index=True)
    logit = np.where(full["sees"] > 0.5, 4.0, -3.0) + rng.normal(0, 0.7, len(full))
    pred = pd.DataFrame({"row": full["row"], "p_max_logit": logit})
    pred["u_pred"], pred["v_pred"] = full["u"], full["v"]
    return full, pred


def test_the_projection_audit_reports_the_wrong_pose_and_not_the_pillar() -> None:
    index, pred = with_out_of_view_rows(room())
    radius = {"RM2": PEER_R}
    plain, plain_stats, _ = projection.projection_findings(index, pred)
    carved, stats, _ = projection.projection_findings(index, pred, peer_radius_m=radius)
    inside = lambda fs: {f.row for f in fs if f.kind == "projected_inside"}  # noqa: E731
    hidden = set(index["row"][index["hidden"] & ~index["fault"]])
    faults = set(index["row"][index["fault"] & ~index["hidden"]])
    assert len(inside(plain) & hidden) >= 0.6 * len(hidden)  # without the map: most reported
    assert faults <= inside(plain) and faults <= inside(carved)
    assert len(inside(carved) & hidden) <= 0.2 * len(hidden)
    assert stats.explained_by_occlusion >= 0.8 * len(inside(plain) & hidden)
    assert stats.flagged_inside == len(inside(carved)) and plain_stats.explained_by_occlusion == 0
    text = next(f.explanation for f in carved if f.row in faults)
    assert "saw nothing standing in the way" in text
    never = dataclasses.replace(projection.ProjectionOptions(), occlusion_threshold=1.5)
    off, _, _ = projection.projection_findings(index, pred, never, peer_radius_m=radius)
    assert inside(off) == inside(plain)
    strict = dataclasses.replace(projection.ProjectionOptions(), min_posterior=0.95)
    sure, _, _ = projection.projection_findings(index, pred, strict, peer_radius_m=radius)
    assert faults <= inside(sure)  # the wrong pose is not a case the fit only leans toward


def test_the_run_notes_count_the_frames_the_map_explained() -> None:
    from ledpretext.audit.run import projection_notes

    notes = projection_notes(projection.ProjectionStats(explained_by_occlusion=12))
    assert notes == [
        "projection: 12 in-view frames where the model sees nothing lie behind something other "
        "frames ran into (occluded, not findings)"
    ]
    assert projection_notes(projection.ProjectionStats()) == []
    assert projection_notes(projection.ProjectionStats(note="skipped")) == ["skipped"]
