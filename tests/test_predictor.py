"""`ledpretext.predictor`: one checkpoint-to-readout path, whichever backend runs the network.

The four callers (the dashboard's frame service, the audits' predictions table, the Rerun export
and `ledpretext eval`) read one frame through `Predictor` and get the same readout; every backend
this installation has gives eager PyTorch's argmax and headings; `auto` never keeps a backend that
disagrees, and works without the `fast` extra.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import write_test_recording

from ledpretext import predictor as predictor_module
from ledpretext.checkpoint import save_checkpoint
from ledpretext.configio import to_dict
from ledpretext.data import decode_frame, jpeg_size
from ledpretext.errors import ConfigError
from ledpretext.model import OUTPUT_KEYS, ModelConfig, build_model
from ledpretext.predictor import Predictor, available_backends
from ledpretext.recording import Recording


@pytest.fixture(scope="module")
def subject(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(recording, checkpoint): a short synthetic recording and a network with trained-like
    weights (random, then its P logits sharpened so that its argmax is clear of near-ties)."""
    folder = tmp_path_factory.mktemp("predictor")
    written = write_test_recording(folder / "rec.mcap", duration_s=2.0)
    torch.manual_seed(0)
    config = ModelConfig(builder="cpu_128x72", p_gain=4.0)
    model = build_model(config, n_leds=4)
    ckpt = folder / "m.safetensors"
    save_checkpoint(
        ckpt, model, {"model": to_dict(config), "loss": {}, "data": {}}, written.robots[0], 1
    )
    return written.path, ckpt


def frames_of(recording: Path, rows: range) -> list[bytes]:
    with Recording.open(recording) as rec:
        return [rec.jpeg(r) for r in rows]


def test_jpeg_size_reads_the_header_without_decoding() -> None:
    for width, height in ((640, 360), (33, 17), (1920, 1080)):
        image = np.zeros((height, width, 3), np.uint8)
        for progressive in (0, 1):
            ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, progressive])
            assert ok and jpeg_size(data.tobytes()) == (width, height)
    assert jpeg_size(b"not a jpeg") is None
    assert jpeg_size(b"\xff\xd8\xff") is None  # truncated after the start marker


def test_decode_frame_is_a_full_decode_resized_when_no_reduction_fits() -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (90, 160, 3), np.uint8)
    data = cv2.imencode(".jpg", image)[1].tobytes()
    full = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), 4)
    assert (decode_frame(data, (160, 90)) == full).all()
    assert decode_frame(data, (40, 22)).shape == (22, 40, 3)


@pytest.mark.parametrize("backend", [b for b in available_backends() if b != "torch"])
def test_every_backend_gives_eager_torchs_readouts(subject, backend: str) -> None:
    recording, ckpt = subject
    jpegs = frames_of(recording, range(0, 20, 2))
    reference = Predictor.from_checkpoint(ckpt, backend="torch").predict(jpegs)
    got = Predictor.from_checkpoint(ckpt, backend=backend).predict(jpegs)  # type: ignore[arg-type]
    assert (got.uv == reference.uv).all()
    dpsi = np.degrees(np.abs(np.angle(np.exp(1j * (got.psi - reference.psi)))))
    assert dpsi.max() <= predictor_module.HEADING_TOLERANCE_DEG
    np.testing.assert_allclose(got.led_prob, reference.led_prob, atol=1e-4)


def test_arrays_at_the_recording_size_and_jpegs_give_readouts_in_recording_pixels(subject) -> None:
    recording, ckpt = subject
    jpegs = frames_of(recording, range(3))
    arrays = np.stack(
        [cv2.cvtColor(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR), 4) for j in jpegs]
    )
    predictor = Predictor.from_checkpoint(ckpt, backend="torch")
    from_jpegs = predictor.predict(jpegs)
    from_arrays = predictor.predict(arrays)
    height, width = arrays.shape[1:3]
    assert ((from_jpegs.uv >= 0) & (from_jpegs.uv <= (width, height))).all()
    maps = predictor.maps(jpegs)
    scale = np.array([width, height]) / np.array(predictor.input_size)
    np.testing.assert_allclose(from_jpegs.uv, np.stack([m.uv for m in maps]) * scale)
    # the two inputs differ only by the decoder's reduction: the same cells almost everywhere
    assert np.abs(from_arrays.uv - from_jpegs.uv).max() <= 2 * max(predictor.stride) * scale.max()
    with pytest.raises(ConfigError, match="RGB uint8"):
        predictor.predict([np.zeros((4, 4), np.float32)])


def test_auto_never_keeps_a_backend_that_disagrees(subject, monkeypatch) -> None:
    _, ckpt = subject

    def wrong(model, cache, threads):
        def forward(image: torch.Tensor) -> tuple[torch.Tensor, ...]:
            out = model(image)
            return tuple(getattr(out, k).flip(-1) for k in OUTPUT_KEYS)  # mirrored maps

        return forward

    monkeypatch.setattr(predictor_module, "available_backends", lambda: ["onnxruntime", "torch"])
    monkeypatch.setitem(predictor_module._BUILDERS, "onnxruntime", wrong)
    predictor = Predictor.from_checkpoint(ckpt, backend="auto")
    assert predictor.backend == "torch"
    assert "onnxruntime not used" in predictor.describe()


def test_auto_works_without_the_fast_extra(subject, monkeypatch) -> None:
    _, ckpt = subject
    real = predictor_module.importlib.util.find_spec
    monkeypatch.setattr(
        predictor_module.importlib.util,
        "find_spec",
        lambda name, *a: None if name in ("onnxruntime", "onnx") else real(name, *a),
    )
    assert "onnxruntime" not in available_backends()
    predictor = Predictor.from_checkpoint(ckpt, backend="auto")
    assert predictor.backend in ("compiled", "torch"), predictor.describe()
    with pytest.raises(ConfigError, match="backend"):
        Predictor.from_checkpoint(ckpt, backend="nonsense")  # type: ignore[arg-type]


def test_the_onnx_graph_is_cached_beside_the_checkpoint_keyed_by_its_weights(
    subject, tmp_path
) -> None:
    pytest.importorskip("onnxruntime")
    _, ckpt = subject
    copy = tmp_path / "m.safetensors"
    copy.write_bytes(ckpt.read_bytes())
    Predictor.from_checkpoint(copy, backend="onnxruntime")
    graphs = list(tmp_path.glob("m.*.onnx"))
    assert len(graphs) == 1
    mtime = graphs[0].stat().st_mtime_ns
    Predictor.from_checkpoint(copy, backend="onnxruntime")  # reads the cache
    assert graphs[0].stat().st_mtime_ns == mtime
    # other weights under the same name: a new graph, the old one removed
    model = build_model(ModelConfig(builder="cpu_128x72", p_gain=4.0), n_leds=4)
    first = Predictor.from_checkpoint(copy, backend="torch").checkpoint
    assert first is not None
    save_checkpoint(copy, model, first.config, first.robot, 2)
    Predictor.from_checkpoint(copy, backend="onnxruntime")
    again = list(tmp_path.glob("m.*.onnx"))
    assert len(again) == 1 and again != graphs


@pytest.fixture
def counted_forwards(monkeypatch) -> Iterator[list[int]]:
    """How many batches went through Predictor.forward."""
    calls: list[int] = []
    real = Predictor.forward

    def forward(self, image):
        calls.append(len(image))
        return real(self, image)

    monkeypatch.setattr(Predictor, "forward", forward)
    yield calls


def test_the_four_callers_read_one_frame_through_the_predictor_alike(
    subject, tmp_path, counted_forwards, monkeypatch
) -> None:
    from app.services.cache import MapCache
    from app.services.catalog import Catalog
    from app.services.frames import FrameService
    from ledpretext.audit.predictions import predict_rows
    from ledpretext.evaluate import EvalConfig, evaluate
    from ledpretext.io import rerun_export

    recording, ckpt = subject
    with Recording.open(recording) as rec:
        index = rec.index
        row = int(np.flatnonzero(index["visible"].to_numpy(bool))[0])
        camera = rec.cameras[str(index["camera"].iloc[row])]
        width, height = camera.width, camera.height
        readouts: dict[str, tuple[float, float, float]] = {}

        # the audits' predictions table
        table, _ = predict_rows(rec, [ckpt])
        r = table.set_index("row").loc[row]
        readouts["audit"] = (r["u_pred"], r["v_pred"], r["psi_pred"])
    assert counted_forwards

    # the dashboard's frame service
    data, runs = tmp_path / "data", tmp_path / "runs"
    data.mkdir(), runs.mkdir()
    (data / "rec.mcap").write_bytes(recording.read_bytes())
    (runs / "m.safetensors").write_bytes(ckpt.read_bytes())
    catalog = Catalog(data, runs)
    frames = FrameService(catalog, MapCache(tmp_path / "cache", max_bytes=1 << 24))
    maps, _ = frames.maps(catalog.checkpoint_ids()[0], catalog.recording_ids()[0], row)
    sx, sy = width / maps.input_size[0], height / maps.input_size[1]
    readouts["dashboard"] = (maps.uv[0] * sx, maps.uv[1] * sy, maps.psi)

    # `ledpretext eval`
    summary_dir = tmp_path / "eval"
    evaluate(EvalConfig(ckpt, recordings=(recording,), split="all", out_dir=summary_dir,
                        bootstrap=1, progress=False))  # fmt: skip
    import pandas as pd

    table = pd.read_parquet(summary_dir / "per_sample.parquet").set_index("row")
    e = table.loc[row]
    readouts["eval"] = (e["u_pred"], e["v_pred"], e["psi_pred"])

    # the Rerun export: what it logs for the frame
    logged: dict[int, object] = {}
    real_log = rerun_export._log_frame

    def log_frame(stream, rec, rows, jpeg, maps, predictor):
        logged[int(rows.iloc[0]["row"])] = maps
        real_log(stream, rec, rows, jpeg, maps, predictor)

    monkeypatch.setattr(rerun_export, "_log_frame", log_frame)
    frame_number = int(index["frame"].iloc[row])
    rerun_export.export_rerun(
        recording,
        tmp_path / "x.rrd",
        rerun_export.RerunExportConfig(
            checkpoint=ckpt, start=frame_number, end=frame_number, progress=False
        ),
    )
    m = logged[row]
    readouts["rerun"] = (m.uv[0] * sx, m.uv[1] * sy, m.psi)  # type: ignore[attr-defined]

    reference = readouts["audit"]
    for caller, (u, v, psi) in readouts.items():
        assert (u, v) == pytest.approx(reference[:2], abs=1e-6), caller
        assert psi == pytest.approx(reference[2], abs=np.radians(0.5)), caller
    assert len(counted_forwards) >= 4
