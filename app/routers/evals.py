"""The per-sample error browser: evaluations, their tables (server-side filter/sort/paging) and
their error plots.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Annotated

from fastapi import APIRouter, Query, Response

from app.errors import bad_request
from app.routers import ServicesDep
from app.schemas import EvalSummary, SamplePage, SampleRow
from app.services.catalog import EvalRef, finite_or_none
from app.services.plots import PLOTS, render_plot
from app.services.samples import FILTERABLE, SampleTable, parse_range
from app.state import Services

router = APIRouter(tags=["evaluations"])
_tables: OrderedDict[tuple[str, str], SampleTable] = OrderedDict()
_plots: OrderedDict[tuple[str, str, str, str], bytes] = OrderedDict()
_lock = threading.Lock()
MAX_RANGES = 16  # filters per request: more than the filterable columns is never needed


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
    page = table.page(sort, desc, offset, limit, visible_only, names, ranges)
    rows = [SampleRow(**table.record(i, services.catalog.recording_id_for)) for i in page.indices]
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
