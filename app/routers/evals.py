"""The per-sample error browser: evaluations, their tables (server-side filter/sort/paging),
per-sample tags and the exclusion lists made of them, and their error plots (as data for the
page's charts, and as PNG pictures).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Query, Response

from app.db import db_path
from app.errors import bad_request, not_found
from app.paths import within
from app.routers import ServicesDep
from app.routers.audits import EXCLUSIONS, _exclusion_file
from app.schemas import (
    EvalSummary,
    PlotData,
    PlotSample,
    SamplePage,
    SampleRow,
    SampleTag,
    SampleTagRequest,
    TagExclusionRequest,
    TagFilter,
)
from app.schemas_audit import ExclusionFile
from app.services.catalog import EvalRef, finite_or_none
from app.services.plots import PLOTS, plot_data, render_plot
from app.services.samples import FILTERABLE, SampleTable, parse_range
from app.services.tags import Tag, TagStore
from app.state import Services
from ledpretext.audit import write_exclusion_list

router = APIRouter(tags=["evaluations"])
_tables: OrderedDict[tuple[str, str], SampleTable] = OrderedDict()
_plots: OrderedDict[tuple[str, str, str, str], bytes] = OrderedDict()
_lock = threading.Lock()
MAX_RANGES = 16  # filters per request: more than the filterable columns is never needed
_tag_stores: dict[Path, TagStore] = {}


def tag_store(services: Services) -> TagStore:
    """The runs folder's tag store (one object per file: it remembers that the table exists)."""
    path = db_path(services.settings.runs_dir)
    with _lock:
        return _tag_stores.setdefault(path, TagStore(path))


def sample_table(services: Services, ref: EvalRef) -> SampleTable:
    key, table = services.catalog.eval_table(ref)
    cache_key = (str(ref.path), key)
    with _lock:
        hit = _tables.get(cache_key)
        if hit is not None:
            _tables.move_to_end(cache_key)
            return hit
    built = SampleTable(table)
    with _lock:
        _tables[cache_key] = built
        while len(_tables) > 4:
            _tables.popitem(last=False)
    return built


def _summary(ref: EvalRef, rows: int, recordings: list[str]) -> EvalSummary:
    summary: dict[str, float | str | None] = {}
    for k, v in ref.summary.items():
        if isinstance(v, bool | int | float):
            summary[k] = finite_or_none(v)
        elif isinstance(v, str):
            summary[k] = v
    return EvalSummary(
        id=ref.id,
        run=ref.run,
        split=ref.split,
        checkpoint=ref.checkpoint,
        rows=rows,
        recordings=recordings,
        summary=summary,
    )


@router.get("/evals", response_model=list[EvalSummary])
def list_evals(services: ServicesDep) -> list[EvalSummary]:
    """Evaluations (`<run>/eval/<split>/per_sample.parquet`) below the runs folder."""
    out = []
    for ref in services.catalog.evals():
        table = sample_table(services, ref)
        names = sorted(set(table.recording.tolist()))
        ids = [services.catalog.recording_id_for(n) or n for n in names]
        out.append(_summary(ref, len(table), ids))
    return out


@router.get("/samples", response_model=SamplePage)
def samples(
    services: ServicesDep,
    eval: str = Query(description="evaluation id (folder relative to the runs folder)"),  # noqa: A002
    sort: str = Query(default="row", description="column to sort by"),
    desc: bool = False,
    offset: int = Query(default=0, ge=0),
    limit: int = Query(default=50, ge=1, le=500),
    visible_only: bool = False,
    recording: str | None = Query(default=None, description="only rows of this recording id"),
    range_: Annotated[
        list[str],
        Query(alias="range", description="COLUMN:MIN:MAX filters, e.g. E_uv:10: (repeatable)"),
    ] = [],  # noqa: B006 (FastAPI copies defaults per request)
    tag: Annotated[TagFilter, Query(description="rows with this tag, any tag, or none")] = "any",
) -> SamplePage:
    """One page of an evaluation's per-sample table, filtered and sorted on the server."""
    ref = services.catalog.eval(eval)
    table = sample_table(services, ref)
    if sort not in table.sortable:
        raise bad_request(f"cannot sort by {sort!r}; columns: {', '.join(table.sortable)}")
    if len(range_) > MAX_RANGES:
        raise bad_request(f"{len(range_)} range filters given; at most {MAX_RANGES}")
    allowed = (*FILTERABLE, "row", *(f"led_err_{k}" for k in table.led_names))
    ranges = {}
    for text in range_:
        try:
            column, bounds = parse_range(text, allowed)
        except ValueError as exc:
            raise bad_request(str(exc)) from None
        ranges[column] = bounds
    names = None
    if recording:
        wanted = services.catalog.recording_path(recording)  # refuses hostile ids
        matches = [
            n
            for n in set(table.recording.tolist())
            if services.catalog.recording_id_for(n) == recording
        ]
        names = matches[0] if matches else str(wanted)
    ids = services.catalog.recording_id_for
    tags = tag_store(services).of(i for i in map(ids, set(table.recording.tolist())) if i)
    keep = None
    if tag != "any":
        keep = table.tag_mask(table.row_keys(ids), tags, tag)
    page = table.page(sort, desc, offset, limit, visible_only, names, ranges, keep)
    rows = []
    for i in page.indices:
        record = table.record(i, ids)
        found = tags.get((record["recording"], record["row"]))
        if found is not None:
            record |= {"tag": found.tag, "note": found.note}
        rows.append(SampleRow(**record))
    return SamplePage(
        eval=ref.id,
        total=page.total,
        total_unfiltered=len(table),
        offset=offset,
        limit=limit,
        sort=sort,
        descending=desc,
        rows=rows,
        led_names=table.led_names,
    )


@router.get("/plot", responses={200: {"content": {"image/png": {}}}}, response_class=Response)
def plot(
    services: ServicesDep,
    eval: str = Query(description="evaluation id"),  # noqa: A002
    kind: str = Query(description=f"one of {', '.join(PLOTS)}"),
) -> Response:
    """An error plot of an evaluation, as a PNG picture."""
    if kind not in PLOTS:
        raise bad_request(f"unknown plot {kind!r}; plots: {', '.join(PLOTS)}")
    ref = services.catalog.eval(eval)
    key, table = services.catalog.eval_table(ref)
    cache_key = (str(ref.path), key, kind, "")
    with _lock:
        data = _plots.get(cache_key)
    if data is None:
        title = f"{PLOTS[kind]} - {ref.id}"
        data = render_plot(kind, table, title)
        with _lock:
            _plots[cache_key] = data
            while len(_plots) > 32:
                _plots.popitem(last=False)
    return Response(data, media_type="image/png", headers={"Cache-Control": "private, max-age=60"})


@router.get("/plot_data", response_model=PlotData)
def plot_points(
    services: ServicesDep,
    eval: str = Query(description="evaluation id"),  # noqa: A002
    kind: str = Query(description=f"one of {', '.join(PLOTS)}"),
) -> PlotData:
    """An error plot of an evaluation as data for an interactive chart: panels of series, and
    the frames behind the scatter points (a click on one opens it)."""
    if kind not in PLOTS:
        raise bad_request(f"unknown plot {kind!r}; plots: {', '.join(PLOTS)}")
    ref = services.catalog.eval(eval)
    _, table = services.catalog.eval_table(ref)
    table = table.reset_index(drop=True)
    data = plot_data(kind, table)
    samples = []
    for position in data["positions"]:
        r = table.iloc[position]
        samples.append(
            PlotSample(
                recording=services.catalog.recording_id_for(str(r["recording"])),
                row=int(r["row"]),
                camera=str(r["camera"]),
                peer=str(r["peer"]),
                E_uv=finite_or_none(float(r["E_uv"])),
                E_psi=finite_or_none(float(r["E_psi"])),
            )
        )
    return PlotData(
        eval=ref.id,
        kind=kind,
        title=f"{PLOTS[kind]}: visible samples of split {ref.split} ({ref.id})",
        note=data["note"],
        panels=data["panels"],
        samples=samples,
    )


# --- tags ---


def _tag_view(tag: Tag) -> SampleTag:
    return SampleTag(
        recording=tag.recording,
        row=tag.row,
        tag=tag.tag,  # type: ignore[arg-type]
        note=tag.note,
        updated_at=tag.updated_at,
    )


@router.put("/tags", response_model=SampleTag)
def set_tag(services: ServicesDep, request: SampleTagRequest) -> SampleTag:
    """Tag a sample (a recording's index row) good, bad or review, with a note; no tag and an
    empty note remove it. Kept in the runs folder's SQLite store."""
    rows = len(services.catalog.recording(request.recording).index)  # 404 for unknown ones
    if request.row >= rows:
        raise not_found(f"row {request.row} is out of range: {request.recording} has {rows} rows")
    saved = tag_store(services).set(request.recording, request.row, request.tag, request.note)
    if saved is None:
        return SampleTag(recording=request.recording, row=request.row, tag=None, note="",
                         updated_at=0.0)  # fmt: skip
    return _tag_view(saved)


@router.get("/tags", response_model=list[SampleTag])
def list_tags(
    services: ServicesDep,
    recording: str = Query(description="recording id"),
) -> list[SampleTag]:
    """The tags of a recording's samples, by row."""
    services.catalog.recording_path(recording)  # refuses hostile ids
    found = tag_store(services).of([recording])
    return [_tag_view(t) for _, t in sorted(found.items())]


@router.post("/tags/exclusions", response_model=ExclusionFile)
def export_tag_exclusions(services: ServicesDep, request: TagExclusionRequest) -> ExclusionFile:
    """Write the samples carrying these tags as an exclusion list (whole frames) to
    `<runs>/exclusions/`, where the Train form offers it for `data.exclude`."""
    if request.recording is not None:
        services.catalog.recording_path(request.recording)  # refuses hostile ids
    tags = sorted(set(request.tags))
    found = tag_store(services).with_tags(tags, request.recording)
    scope = Path(request.recording).stem if request.recording else "all"
    file_id = f"{EXCLUSIONS}/tags-{'-'.join(tags)}-{scope}.csv"
    if within(services.settings.runs_dir, services.settings.runs_dir / file_id) is None:
        raise bad_request(f"runs/{EXCLUSIONS} leads out of the runs folder (a symlink); refused")
    write_exclusion_list(
        services.settings.runs_dir / file_id,
        [(Path(t.recording).name, t.row, "") for t in found],
        [
            f"samples tagged {' or '.join(tags)} in the error browser"
            + (f" ({request.recording})" if request.recording else ""),
            "use with: ledpretext train --data.exclude FILE",
        ],
    )
    return _exclusion_file(services, file_id)
