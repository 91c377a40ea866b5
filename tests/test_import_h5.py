"""`ledpretext import h5`: a small file in the authors' exact layout imports into a recording.

The test file's projections come from known poses through our geometry, so the import must keep
them as the labels (stored_label) and report a disagreement of ~0 px; shifted projections must be
kept as they are and the shift reported; a file without a required key gives one clear error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ledpretext import geometry
from ledpretext.cli import main
from ledpretext.errors import SourceError
from ledpretext.io.h5 import H5ImportConfig, import_h5
from ledpretext.recording import Recording
from ledpretext.robots import ROBOMASTER_CAMERA, ROBOMASTER_LEDS, robomaster_s1

h5py = pytest.importorskip("h5py")

RIDS = ("RM2", "RM6")
BODY_TO_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def planar_poses(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """(x, y, theta) per robot: RM2 near the origin looking along +x at RM6 about 1.8 m away;
    every fourth sample RM2 looks away (the peer is behind its camera)."""
    k = np.arange(n)
    rm2 = np.column_stack(
        [0.05 * np.sin(k), 0.1 * np.cos(k / 3), 0.15 * np.sin(k / 2) + np.pi * (k % 4 == 2)]
    )
    rm6 = np.column_stack(
        [1.8 + 0.1 * np.sin(k / 5), 0.2 * np.sin(k / 4), np.pi + rng.uniform(-1.5, 1.5, n)]
    )
    return {"RM2": rm2, "RM6": rm6}


def write_authors_h5(
    path: Path,
    *,
    n: int = 16,
    convention: str = "optical",
    proj_shift: tuple[float, float] = (0.0, 0.0),
    drop: tuple[str, ...] = (),
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """An HDF5 file in the layout of REFERENCE_NOTES; returns what it holds by key."""
    rng = np.random.default_rng(seed)
    cam = ROBOMASTER_CAMERA
    poses = planar_poses(n, rng)
    mount = geometry.mount_matrix(robomaster_s1("RM2").camera_mount)  # type: ignore[arg-type]
    base = {
        rid: geometry.pose_matrix(
            np.column_stack([p[:, :2], np.zeros(n)]),
            Rotation.from_euler("z", p[:, 2:3]).as_quat(),
        )
        for rid, p in poses.items()
    }
    T_cam = {rid: T @ mount for rid, T in base.items()}
    data: dict[str, np.ndarray] = {
        # half of the samples from each robot's camera, interleaved in time
        "robot_id": np.array([2 if i % 2 == 0 else 6 for i in range(n)], dtype=np.int64),
        "timestamp": 1_700_000_000.0 + np.arange(n) / 3.0,
    }
    ramp = np.linspace(0, 255, cam.width, dtype=np.float32)[None, :, None]
    data["image"] = np.stack(
        [
            np.broadcast_to(ramp * (0.3 + 0.05 * (i % 10)), (cam.height, cam.width, 3))
            for i in range(n)
        ]
    ).astype(np.uint8)
    for rid in RIDS:
        data[f"{rid}_pose"] = poses[rid]
        rotation = T_cam[rid][:, :3, :3]
        if convention == "body":  # the camera frame's axes as x forward, y left, z up
            rotation = rotation @ BODY_TO_OPTICAL.T
        quat = Rotation.from_matrix(rotation).as_quat()
        data[f"{rid}_camera_pose"] = np.column_stack([T_cam[rid][:, :3, 3], quat])
        for name in ROBOMASTER_LEDS:
            data[f"{rid}_led_{name}"] = rng.integers(0, 2, n).astype(np.uint8)
    for a in RIDS:
        for b in RIDS:
            if a == b:
                continue
            ref = robomaster_s1(b).reference_point
            u, v, z, _ = geometry.project_robot(T_cam[a], base[b], ref, cam)
            data[f"{a}_proj_uvz_{b}"] = np.column_stack([u + proj_shift[0], v + proj_shift[1], z])
            rel = geometry.invert_pose(base[a]) @ base[b]
            yaw = Rotation.from_matrix(rel[:, :3, :3]).as_euler("zyx")[:, 0]
            data[f"{a}_pose_rel_{b}"] = np.column_stack([rel[:, 0, 3], rel[:, 1, 3], yaw])
    with h5py.File(path, "w") as f:
        f.attrs["RIDs"] = list(RIDS)
        for key, value in data.items():
            if key not in drop:
                f.create_dataset(key, data=value)
    return data


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("h5")
    data = write_authors_h5(folder / "four_leds_test.h5")
    report = import_h5(
        folder / "four_leds_test.h5", folder / "out.mcap", H5ImportConfig(progress=False)
    )
    with Recording.open(folder / "out.mcap") as rec:
        index = rec.index.copy()
        first_image = rec.image(0)
        robots = dict(rec.robots)
    return data, report, index, first_image, robots


def their_rows(data: dict[str, np.ndarray], camera: str, peer: str) -> np.ndarray:
    rows = data["robot_id"] == int(camera[2:])
    return data[f"{camera}_proj_uvz_{peer}"][rows]


def test_their_projections_are_the_index_labels(imported):
    data, _, index, _, _ = imported
    assert len(index) == len(data["robot_id"])  # two robots: one row per sample
    assert index["stored_label"].all()
    for camera, peer in (("RM2", "RM6"), ("RM6", "RM2")):
        rows = index[index.camera == camera]
        theirs = their_rows(data, camera, peer)
        np.testing.assert_allclose(rows["u"], theirs[:, 0], atol=1e-9)
        np.testing.assert_allclose(rows["v"], theirs[:, 1], atol=1e-9)
        np.testing.assert_allclose(rows["depth"], theirs[:, 2], atol=1e-9)
        u, v, z = theirs.T
        their_visible = (u > 0) & (u < 640) & (v > 0) & (v < 360) & (z > 0)
        assert rows["visible"].tolist() == their_visible.tolist()
    assert index["visible"].any() and not index["visible"].all()


def test_labels_agree_with_the_ground_truth_geometry(imported):
    """The file's projections were made from the poses: ours must agree within 0.5 px."""
    _, report, index, _, _ = imported
    assert report.camera_pose == "optical"
    for pair in report.pairs:
        assert pair.n_visible > 0
        assert pair.uv_median_px < 0.01 and pair.uv_p90_px < 0.5
        assert pair.uv_direct_median_px < 0.01
        assert pair.visible_agreement == 1.0
        assert pair.bearing_median_deg < 1e-6
    for fit in report.mounts.values():
        assert fit.translation_spread_mm < 1e-6 and fit.rotation_spread_deg < 1e-4
    # psi comes from the poses (base pose + fitted mount): the peer's view of the camera
    assert index["psi"].notna().all()


def test_led_states_time_and_images(imported):
    data, _, index, first_image, robots = imported
    assert robots["RM2"].led_names == ("bf", "bb", "tl", "tr")
    for camera, peer in (("RM2", "RM6"), ("RM6", "RM2")):
        rows = index[index.camera == camera]
        mask = data["robot_id"] == int(camera[2:])
        for name in ("bf", "bb", "tl", "tr"):
            assert rows[f"led_{name}"].tolist() == data[f"{peer}_led_{name}"][mask].tolist()
    expected_t = np.round(data["timestamp"] * 1e9).astype(np.int64)
    assert index["t_ns"].tolist() == sorted(expected_t.tolist())
    original = data["image"][0].astype(np.float64)
    assert first_image.shape == (360, 640, 3)
    assert np.abs(first_image - original).mean() < 3.0  # JPEG at quality 95


def test_body_frame_camera_poses_are_detected(tmp_path: Path):
    write_authors_h5(tmp_path / "body.h5", convention="body")
    report = import_h5(tmp_path / "body.h5", tmp_path / "out.mcap", H5ImportConfig(progress=False))
    assert report.camera_pose == "body"
    assert all(p.uv_direct_median_px < 0.01 and p.uv_median_px < 0.01 for p in report.pairs)
    forced = import_h5(
        tmp_path / "body.h5",
        tmp_path / "forced.mcap",
        H5ImportConfig(camera_pose="optical", progress=False),
    )
    # the wrong reading shows: no agreement in position, and visibility disagrees
    assert not any(p.uv_direct_median_px < 1 for p in forced.pairs)
    assert min(p.visible_agreement for p in forced.pairs) <= 0.5


def test_shifted_projections_are_kept_and_the_shift_is_reported(tmp_path: Path):
    data = write_authors_h5(tmp_path / "shift.h5", proj_shift=(6.0, -2.0))
    report = import_h5(tmp_path / "shift.h5", tmp_path / "out.mcap", H5ImportConfig(progress=False))
    for pair in report.pairs:
        assert pair.du_mean_px == pytest.approx(-6.0, abs=0.01)
        assert pair.dv_mean_px == pytest.approx(2.0, abs=0.01)
        assert pair.uv_median_px == pytest.approx(np.hypot(6, 2), abs=0.01)
    with Recording.open(tmp_path / "out.mcap") as rec:
        rows = rec.index[rec.index.camera == "RM2"]
        np.testing.assert_allclose(rows["u"], their_rows(data, "RM2", "RM6")[:, 0], atol=1e-9)
    assert "mean du -6.00" in report.format()


def test_a_file_without_an_expected_key_gives_one_clear_error(tmp_path: Path, capsys):
    write_authors_h5(tmp_path / "broken.h5", drop=("RM6_camera_pose",))
    with pytest.raises(SourceError, match=r"missing dataset RM6_camera_pose .*the file has: "):
        import_h5(tmp_path / "broken.h5", tmp_path / "out.mcap", H5ImportConfig(progress=False))
    code = main(["import", "h5", str(tmp_path / "broken.h5"), "-o", str(tmp_path / "o.mcap")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "RM6_camera_pose" in err and "Traceback" not in err


def test_not_an_hdf5_file_and_missing_rids(tmp_path: Path):
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(SourceError, match="not a readable HDF5 file"):
        import_h5(tmp_path / "text.h5", tmp_path / "out.mcap")
    with h5py.File(tmp_path / "bare.h5", "w") as f:
        f.create_dataset("image", data=np.zeros((1, 4, 4, 3), np.uint8))
    with pytest.raises(SourceError, match="no root attribute 'RIDs'"):
        import_h5(tmp_path / "bare.h5", tmp_path / "out.mcap")


def test_cli_import_prints_the_report(tmp_path: Path, capsys):
    write_authors_h5(tmp_path / "ok.h5", n=8)
    out = tmp_path / "ok.mcap"
    assert main(["import", "h5", str(tmp_path / "ok.h5"), "-o", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "imported 8 samples" in text and "RM2 sees RM6" in text
    with Recording.open(out) as rec:
        assert rec.info().n_frames == 8
