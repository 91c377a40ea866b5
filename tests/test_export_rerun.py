"""`ledpretext export rerun`: the .rrd passes rerun's own checks and holds what the recording has.

`rerun rrd verify` (rerun's CLI) checks that the file loads; rerun's RrdReader then gives every
entity's columns: the JPEGs, the truth points, the model's maps and predictions, the errors as
scalars and the `frame` / `time` timelines. (`rerun mcap convert` is tested in
test_rerun_convert.py.)
"""

from __future__ import annotations

import math
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from conftest import write_test_recording
from test_rerun_convert import rerun_command

from ledpretext.checkpoint import save_checkpoint
from ledpretext.cli import main
from ledpretext.configio import to_dict
from ledpretext.io.rerun_export import RerunExportConfig, arrow_direction, export_rerun
from ledpretext.model import ModelConfig, build_model, output_shape
from ledpretext.recording import Recording

rerun_chunk = pytest.importorskip("rerun.chunk", reason="rerun-sdk is not installed")


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """Per entity path: {column: values of every row}; timestamps as integer nanoseconds."""
    entities: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in rerun_chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            column = batch.column(name)
            if pa.types.is_timestamp(column.type):
                column = column.cast(pa.int64())
            entities[chunk.entity_path][name].extend(column.to_pylist())
    return entities


def verify(path: Path) -> None:
    result = subprocess.run(
        [*rerun_command(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("export")
    written = write_test_recording(folder / "rec.mcap", duration_s=2.0)
    model_config = ModelConfig(builder="cpu_160x90")
    model = build_model(model_config, n_leds=4)
    config = {"model": to_dict(model_config), "loss": {}, "data": {}}
    ckpt = save_checkpoint(folder / "m.safetensors", model, config, written.robots[0], epoch=1)
    out = folder / "rec.rrd"
    summary = export_rerun(
        written.path, out, RerunExportConfig(checkpoint=ckpt, progress=False, batch=7)
    )
    with Recording.open(written.path) as rec:
        index = rec.index.copy()
    return written, index, summary, out, output_shape(model, 160, 90)


def test_rerun_accepts_the_file(exported):
    _, _, summary, out, _ = exported
    verify(out)
    assert summary.with_predictions


def test_images_and_timelines(exported):
    written, index, summary, out, _ = exported
    entities = read_rrd(out)
    for cam_id, frames in written.images.items():
        image = entities[f"/camera/{cam_id}/image"]
        assert [bytes(b[0]) for b in image["EncodedImage:blob"]] == [jpeg for _, jpeg in frames]
        assert image["time"] == [t for t, _ in frames]
        rows = index[(index.camera == cam_id)]
        assert image["frame"] == rows["frame"].tolist()
    assert summary.frames == index["frame"].nunique()


def test_truth_points_arrows_and_clears(exported):
    _, index, _, out, _ = exported
    entities = read_rrd(out)
    rows = index[(index.camera == "RM1") & (index.peer == "RM2")]
    truth = entities["/camera/RM1/truth/RM2"]
    points = [p for p in truth["Points2D:positions"] if p is not None]
    seen = rows[rows.visible]
    assert len(seen) and len(seen) < len(rows)  # some frames without the peer: cleared there
    np.testing.assert_allclose(np.array([p[0] for p in points]), seen[["u", "v"]], atol=1e-3)
    arrows = [v for v in entities["/camera/RM1/truth/RM2/heading"]["Arrows2D:vectors"] if v]
    length = 0.12 * 160
    expected = [np.array(arrow_direction(psi)) * length for psi in seen["psi"]]
    np.testing.assert_allclose([a[0] for a in arrows], expected, atol=1e-3)
    assert any(c is not None for c in truth.get("Clear:is_recursive", []))


def test_maps_predictions_and_errors(exported):
    _, index, _, out, grid = exported
    entities = read_rrd(out)
    w, h = grid
    p_map = entities["/maps/RM1/p"]
    fmt = p_map["Image:format"][0][0]
    assert (fmt["width"], fmt["height"]) == (w, h)
    for name in ("bf", "bb", "tl", "tr"):
        assert f"/maps/RM1/led/{name}" in entities
        assert f"/leds/RM1/predicted/{name}" in entities
    assert "/maps/RM2/psi" in entities
    pred = np.array([p[0] for p in entities["/camera/RM1/prediction"]["Points2D:positions"]])
    assert len(pred) == (index.camera == "RM1").sum()
    assert (pred >= 0).all() and (pred[:, 0] <= 160).all() and (pred[:, 1] <= 90).all()
    # E_uv is the distance between the logged prediction and the logged truth, frame by frame
    rows = index[(index.camera == "RM1") & (index.peer == "RM2")].reset_index(drop=True)
    errors = entities["/errors/RM1/RM2/E_uv"]
    frame_to_pred = dict(zip(rows["frame"], pred, strict=True))
    e_uv = [e[0] for e in errors["Scalars:scalars"]]
    assert len(e_uv) == rows.visible.sum()
    for frame, err in zip(errors["frame"], e_uv, strict=True):
        row = rows[rows.frame == frame].iloc[0]
        assert err == pytest.approx(math.hypot(*(frame_to_pred[frame] - (row.u, row.v))), abs=1e-3)
    psi_errors = [e[0] for e in entities["/errors/RM1/RM2/E_psi"]["Scalars:scalars"]]
    assert all(0 <= e <= 180 for e in psi_errors)


def test_without_a_checkpoint_and_through_the_cli(tmp_path: Path, capsys):
    written = write_test_recording(tmp_path / "rec.mcap", duration_s=2.0)
    out = tmp_path / "plain.rrd"
    argv = ["export", "rerun", str(written.path), "-o", str(out), "--every", "2", "--no-progress"]
    assert main(argv) == 0
    assert "wrote" in capsys.readouterr().out
    verify(out)
    entities = read_rrd(out)
    assert not any(path.startswith(("/maps", "/errors")) for path in entities)
    images = sum(len(entities[f"/camera/{c}/image"]["EncodedImage:blob"]) for c in ("RM1", "RM2"))
    assert images == 10  # every 2nd of the 20 frames of both cameras
    assert "/leds/RM1/RM2/bf" in entities
    bad = ["export", "rerun", str(written.path), "-o", str(out), "--checkpoint", "nope.safetensors"]
    assert main(bad) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such checkpoint file" in err
