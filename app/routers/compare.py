"""Runs comparison: Table I and its point plot over chosen evaluations, two checkpoints on one
frame (the difference of their P maps, the frames where B is worse), and a run's epochs.
"""

from __future__ import annotations

import io
import re
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Annotated, Literal

import cv2
import pandas as pd
from fastapi import APIRouter, Query, Response

from app.errors import bad_request, not_found
from app.jobs.watch import epoch_rows, read_jsonl
from app.routers import ServicesDep
from app.schemas import (
    CompareRow,
    CompareTable,
    EpochCheckpoint,
    Evolution,
    FrameRanking,
    RankedFrame,
)
from app.services.catalog import EvalRef, finite_or_none
from app.services.compare import (
    EvalItem,
    group_replicas,
    p_on_frame,
    rank_frames,
    render_p_difference,
)
from app.state import Services
from ledpretext.errors import LedpretextError
from ledpretext.evaluate import point_plot, table_markdown, table_one

router = APIRouter(tags=["compare"])
EvalsQ = Query(description="evaluation ids (repeat the parameter), as /api/evals lists them")
EPOCH = re.compile(r"epoch_(\d+)\.safetensors$")
# Fan-out caps: Table I costs evaluations x resamples (200 x 20000 took 9 s of a shared CPU).
MAX_EVALS = 48
MAX_BOOTSTRAP = 5000
BootstrapQ = Query(default=2000, ge=10, le=MAX_BOOTSTRAP, description="bootstrap resamples")
_tables: OrderedDict[tuple, pd.DataFrame] = OrderedDict()
_lock = threading.Lock()


def _item(services: Services, ref: EvalRef) -> EvalItem:
    config: dict = {}
    if ref.checkpoint:
        try:
            config = services.catalog.checkpoint(ref.checkpoint).config
        except LedpretextError:
            config = {}  # unreadable now: the evaluation is then a group of its own
    checkpoint = Path(ref.checkpoint or str(ref.summary.get("checkpoint", "?"))).stem
    recordings = ref.summary.get("recordings") or []
    return EvalItem(
        eval_id=ref.id,
        run=ref.run,
        config=config,
        checkpoint=checkpoint,
        split=ref.split,
        recordings=tuple(Path(str(r)).name for r in recordings),
    )


def _grouped(services: Services, eval_ids: list[str], bootstrap: int) -> tuple[pd.DataFrame, dict]:
    if not eval_ids:
        raise bad_request("choose at least one evaluation (eval=...)")
    if len(set(eval_ids)) > MAX_EVALS:
        raise bad_request(
            f"{len(set(eval_ids))} evaluations asked; Table I compares at most {MAX_EVALS}"
        )
    refs = [services.catalog.eval(e) for e in dict.fromkeys(eval_ids)]
    groups = group_replicas([_item(services, ref) for ref in refs])
    by_id = {ref.id: ref for ref in refs}
    keys = tuple(services.catalog.eval_table(ref)[0] for ref in refs)
    cache_key = (tuple(by_id), keys, bootstrap)
    with _lock:
        hit = _tables.get(cache_key)
    if hit is None:
        tables = {
            label: [services.catalog.eval_table(by_id[m.eval_id])[1] for m in members]
            for label, members in groups.items()
        }
        hit = table_one(tables, n_bootstrap=bootstrap)
        with _lock:
            _tables[cache_key] = hit
            while len(_tables) > 16:
                _tables.popitem(last=False)
    return hit, groups


@router.get("/compare/table", response_model=CompareTable)
def compare_table(
    services: ServicesDep,
    eval: Annotated[list[str], EvalsQ] = [],  # noqa: A002, B006 (FastAPI copies defaults)
    bootstrap: int = BootstrapQ,
) -> CompareTable:
    """The paper's Table I for these evaluations: per model (replicas grouped) the mean over
    replicas of the median E_uv and E_psi on visible frames, with 95% bootstrap CIs."""
    table, groups = _grouped(services, eval, bootstrap)
    rows = []
    for record in table.to_dict("records"):
        rows.append(
            CompareRow(
                model=str(record["model"]),
                replicas=int(record["replicas"]),
                members=[m.eval_id for m in groups[record["model"]]],
                **{
                    k: finite_or_none(record[k])
                    for k in ("E_uv", "E_uv_lo", "E_uv_hi", "E_psi", "E_psi_lo", "E_psi_hi")
                },
                E_uv_replicas=str(record["E_uv_replicas"]),
                E_psi_replicas=str(record["E_psi_replicas"]),
                n_visible=int(record["n_visible"]),
            )
        )
    return CompareTable(rows=rows, markdown=table_markdown(table))


@router.get(
    "/compare/plot", response_class=Response, responses={200: {"content": {"image/png": {}}}}
)
def compare_plot(
    services: ServicesDep,
    eval: Annotated[list[str], EvalsQ] = [],  # noqa: A002, B006
    bootstrap: int = BootstrapQ,
) -> Response:
    """The paper's point plot of Table I: median errors with their 95% CIs, one row per model."""
    table, _ = _grouped(services, eval, bootstrap)
    # Rows by number and loss only: the table beside the plot says what tells them apart.
    names = [f"{k + 1}. {str(m).split(' (')[0]}" for k, m in enumerate(table["model"])]
    splits = sorted({services.catalog.eval(e).split for e in eval})
    buf = io.BytesIO()
    point_plot(table.assign(model=names), buf, f"visible samples of split {', '.join(splits)}")
    return Response(buf.getvalue(), media_type="image/png", headers={"Cache-Control": "no-cache"})


@router.get(
    "/compare/pdiff", response_class=Response, responses={200: {"content": {"image/png": {}}}}
)
def p_difference(
    services: ServicesDep,
    recording: str = Query(description="recording id"),
    row: int = Query(description="index row"),
    a: str = Query(description="checkpoint id A"),
    b: str = Query(description="checkpoint id B"),
    width: int | None = Query(default=None, ge=64, le=1920, description="output width [px]"),
) -> Response:
    """P_B - P_A on one frame: red where B believes the robot is more than A does, blue where
    less. Both maps are taken to the frame's pixels first, so different networks compare."""
    maps_a, _ = services.frames.maps(a, recording, row)
    maps_b, _ = services.frames.maps(b, recording, row)
    rec = services.catalog.recording(recording)
    rgb = rec.image(row)
    height, frame_w = rgb.shape[:2]
    image = render_p_difference(
        rgb,
        p_on_frame(maps_a, frame_w, height),
        p_on_frame(maps_b, frame_w, height),
        width or (640 if frame_w < 640 else None),
    )
    ok, data = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise bad_request("the difference map could not be encoded")
    return Response(
        data.tobytes(), media_type="image/png", headers={"Cache-Control": "private, max-age=60"}
    )


@router.get("/compare/frames", response_model=FrameRanking)
def worse_frames(
    services: ServicesDep,
    recording: str = Query(description="recording id"),
    a: str = Query(description="checkpoint id A"),
    b: str = Query(description="checkpoint id B"),
    by: Literal["E_uv", "E_psi"] = "E_uv",
    limit: int = Query(default=50, ge=1, le=1000),
) -> FrameRanking:
    """Frames of a recording where checkpoint B's error is larger than A's, worst first, from
    evaluations of both that cover the recording."""
    services.catalog.recording_path(recording)  # refuses hostile ids
    found = {}
    for name, checkpoint in (("A", a), ("B", b)):
        services.catalog.checkpoint_path(checkpoint)
        hit = services.catalog.eval_for(checkpoint, recording)
        if hit is None:
            raise not_found(
                f"checkpoint {name} ({checkpoint}) has no evaluation covering {recording}; "
                "evaluate it first"
            )
        found[name] = hit
    ranked = rank_frames(found["A"][1], found["B"][1], by)
    t0 = int(services.catalog.recording(recording).index["t_ns"].min())
    rows = [
        RankedFrame(
            row=int(r["row"]),
            t_s=(int(r["t_ns"]) - t0) / 1e9,
            camera=str(r["camera"]),
            E_uv_a=finite_or_none(r["E_uv_a"]),
            E_uv_b=finite_or_none(r["E_uv_b"]),
            E_psi_a=finite_or_none(r["E_psi_a"]),
            E_psi_b=finite_or_none(r["E_psi_b"]),
            delta=float(r["delta"]),
        )
        for r in ranked[ranked["delta"] > 0].head(limit).to_dict("records")
    ]
    return FrameRanking(
        a=a,
        b=b,
        a_eval=found["A"][0].id,
        b_eval=found["B"][0].id,
        recording=recording,
        by=by,
        compared=len(ranked),
        worse=int((ranked["delta"] > 0).sum()),
        rows=rows,
    )


@router.get("/compare/evolution", response_model=Evolution)
def evolution(
    services: ServicesDep, run: str = Query(description="run folder, relative to the runs folder")
) -> Evolution:
    """A run's per-epoch checkpoints (`<run>/checkpoints/epoch_NNN.safetensors`) in epoch order,
    with each epoch's logged metrics: the steps of the checkpoint-evolution slider."""
    prefix = f"{run.rstrip('/')}/checkpoints/"
    epochs = []
    for checkpoint_id in services.catalog.checkpoint_ids():  # only listed files, never `run`
        if checkpoint_id.startswith(prefix) and "/" not in checkpoint_id[len(prefix) :]:
            match = EPOCH.search(checkpoint_id)
            if match:
                epochs.append((int(match.group(1)), checkpoint_id))
    if not epochs:
        raise not_found(f"run {run!r} has no epoch checkpoints ({prefix}epoch_NNN.safetensors)")
    run_dir = services.catalog.checkpoint_path(epochs[0][1]).parent.parent
    metrics = {row["epoch"]: row for row in epoch_rows(read_jsonl(run_dir / "metrics.jsonl")[0])}
    return Evolution(
        run=run.rstrip("/"),
        checkpoints=[
            EpochCheckpoint(
                checkpoint=checkpoint_id,
                epoch=epoch,
                metrics={
                    k: finite_or_none(v)
                    for k, v in metrics.get(epoch, {}).items()
                    if isinstance(v, int | float) and not isinstance(v, bool)
                },
            )
            for epoch, checkpoint_id in sorted(epochs)
        ],
    )
