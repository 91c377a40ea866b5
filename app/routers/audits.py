"""The audit review page: findings of a recording's latest audit, reviews, exclusion lists.

Audits are made by `ledpretext audit` (by hand, or as a job started here, or by any caller of
`ledpretext.audit.run_audit`) into the runs folder's SQLite store; this router reads them, stores
reviews, and writes exclusion lists to `<runs>/exclusions/`, where the Train form offers them.
"""

from __future__ import annotations

import datetime
import urllib.parse
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from app.db import db_path
from app.errors import bad_request, not_found
from app.paths import id_of, list_ids, resolve_id, within
from app.routers import ServicesDep
from app.routers.jobs import REFUSALS, jobs_of
from app.schemas import Job
from app.schemas_audit import (
    AuditFinding,
    AuditFindingPage,
    AuditRun,
    ClockOffset,
    ExclusionExport,
    ExclusionFile,
    ExclusionRequest,
    KindCount,
    KindInfo,
    ReviewRequest,
    ReviewResult,
)
from app.state import Services
from ledpretext.audit import KINDS, AuditStore, ExclusionRule, write_exclusion_list
from ledpretext.audit.store import SORTABLE, VERDICTS, RunRecord, StoredFinding
from ledpretext.data import read_exclusions
from ledpretext.errors import ConfigError

router = APIRouter(tags=["audit"])
EXCLUSIONS = "exclusions"  # folder below the runs folder
_stores: dict[Path, AuditStore] = {}


def audit_store(services: Services) -> AuditStore:
    """The runs folder's store (one object per file: it remembers that the schema exists)."""
    path = db_path(services.settings.runs_dir)
    if path not in _stores:
        _stores[path] = AuditStore(path)
    return _stores[path]


def _checkpoint_ids(services: Services, paths: list[str]) -> list[str]:
    ids = []
    for path in paths:
        found = id_of(services.settings.runs_dir, Path(path))
        if found is not None and (services.settings.runs_dir / found).is_file():
            ids.append(found)
    return ids


def _run(services: Services, run: RunRecord) -> AuditRun:
    offsets = [
        ClockOffset(
            camera=o["camera"],
            peer=o["peer"],
            offset_ms=float(o["offset_ms"]),
            ci_ms=(float(o["ci_ms"][0]), float(o["ci_ms"][1])),
            resolution_ms=float(o["resolution_ms"]),
            confidence=float(o["confidence"]),
            significant=bool(o["significant"]),
        )
        for o in run.summary.get("clock_offsets", [])
    ]
    notes = [*run.summary.get("notes", []), *run.summary.get("checkpoint_notes", [])]
    return AuditRun(
        id=run.id,
        recording=run.recording,
        started_at=run.started_at,
        finished_at=run.finished_at,
        checkpoints=_checkpoint_ids(services, run.checkpoints),
        counts={k: int(v) for k, v in run.summary.get("counts", {}).items()},
        clock_offsets=offsets,
        notes=[str(n) for n in notes],
    )


def _view(kind: str, subject: str) -> tuple[list[str], str | None]:
    """The overlays that show a finding, and the LED channel for the LED map."""
    group = KINDS[kind].group
    if group == "leds":
        return ["led", "gt", "pred"], subject or None
    if group == "projection":
        return ["p", "gt", "pred"], None
    if group == "mocap":
        return ["gt", "pred"], None
    return ["gt"], None


def _finding(f: StoredFinding, t0: int, led_names: tuple[str, ...]) -> AuditFinding:
    overlays, led = _view(f.kind, f.subject)
    example = f.data.get("example_row")
    return AuditFinding(
        id=f.id,
        kind=f.kind,
        group=KINDS[f.kind].group,
        score=round(f.score, 4),
        explanation=f.explanation,
        row=f.row,
        open_row=f.row if f.row is not None else (int(example) if example is not None else None),
        frame=f.frame,
        camera=f.camera,
        peer=f.peer,
        t_s=None if f.t_ns is None else round((f.t_ns - t0) / 1e9, 3),
        subject=f.subject,
        verdict=f.verdict,  # type: ignore[arg-type]
        reviewed_at=f.reviewed_at,
        overlays=overlays,
        led=led if led in led_names else None,
    )


class AuditJobRequest(BaseModel):
    """An audit to run as a job: a recording, the checkpoints whose predictions it reads."""

    recording: str = Field(description="recording id")
    checkpoints: list[str] = Field(
        default_factory=list,
        description="checkpoint ids (none: only the audits that need no model: mocap, data)",
    )
    name: str | None = Field(
        default=None, description="job name; default: audit-<recording>-<time>"
    )
    options: dict[str, Any] = Field(
        default_factory=dict, description="other `ledpretext audit` options (AuditConfig fields)"
    )


@router.post("/audit/jobs", response_model=Job, status_code=201, responses=REFUSALS)
def launch_audit(services: ServicesDep, request: AuditJobRequest) -> Job:
    """Queue `ledpretext audit` of a recording as a job (the job list shows its progress); its
    findings then open in the Audit tab. Refused (422, the field named) before it starts."""
    jobs = jobs_of(services)
    config = {**request.options, "recording": request.recording, "checkpoint": request.checkpoints}
    job = jobs.submit(jobs.check_audit(request.name, config))
    return Job(**jobs.view(job))


@router.get("/audit/kinds", response_model=list[KindInfo])
def kinds() -> list[KindInfo]:
    """Every kind of finding, with what it means and what its score says."""
    return [
        KindInfo(name=k.name, group=k.group, title=k.title, score=k.score) for k in KINDS.values()
    ]


@router.get("/audit/runs", response_model=list[AuditRun])
def runs(
    services: ServicesDep, recording: str = Query(description="recording id")
) -> list[AuditRun]:
    """The audits of a recording, newest first."""
    path = services.catalog.recording_path(recording)
    store = audit_store(services)
    if not store.path.is_file():
        return []
    return [_run(services, r) for r in store.runs(path.name)]


@router.get("/audit/findings", response_model=AuditFindingPage)
def findings(
    services: ServicesDep,
    recording: str = Query(description="recording id"),
    run: int | None = Query(default=None, description="audit run id (default: the latest)"),
    kind: Annotated[list[str], Query(description="only these kinds (repeatable)")] = [],  # noqa: B006
    min_score: float | None = Query(default=None, ge=0.0, le=1.0),
    verdict: str | None = Query(default=None, description="a verdict, or 'unreviewed'"),
    sort: str = Query(default="score", description=f"one of {', '.join(SORTABLE)}"),
    desc: bool = True,
    offset: int = Query(default=0, ge=0),
    limit: int = Query(default=50, ge=1, le=500),
) -> AuditFindingPage:
    """One page of the findings of a recording's audit, with their reviews and counts per kind."""
    rec = services.catalog.recording(recording)
    path = services.catalog.recording_path(recording)
    if len(kind) > len(KINDS):
        raise bad_request(f"{len(kind)} kinds given; there are only {len(KINDS)}")
    unknown = [k for k in kind if k not in KINDS]
    if unknown:
        raise bad_request(f"unknown kinds {unknown}; kinds: {', '.join(KINDS)}")
    if verdict not in (None, "", "unreviewed", *VERDICTS):
        raise bad_request(f"verdict must be one of {', '.join(VERDICTS)} or 'unreviewed'")
    if sort not in SORTABLE:
        raise bad_request(f"cannot sort by {sort!r}; columns: {', '.join(SORTABLE)}")
    store = audit_store(services)
    empty = AuditFindingPage(
        recording=recording, run=None, total=0, offset=offset, limit=limit, sort=sort,
        descending=desc, counts={}, findings=[],
    )  # fmt: skip
    if not store.path.is_file():
        return empty
    if run is None:
        record = store.latest_run(path)
        if record is None:
            return empty
    else:
        try:
            record = store.run(run)
        except LookupError as exc:
            raise not_found(str(exc)) from None
        if record.recording != path.name:
            raise bad_request(f"audit run {run} is of {record.recording}, not of {recording}")
    page = store.findings(
        record.id,
        kinds=kind,
        min_score=min_score,
        verdict=verdict or None,
        sort=sort,
        descending=desc,
        offset=offset,
        limit=limit,
    )
    t0 = int(rec.index["t_ns"].min()) if len(rec.index) else 0
    return AuditFindingPage(
        recording=recording,
        run=_run(services, record),
        total=page.total,
        offset=offset,
        limit=limit,
        sort=sort,
        descending=desc,
        counts={k: KindCount(**v) for k, v in store.counts(record.id).items()},
        findings=[_finding(f, t0, rec.led_names) for f in page.findings],
    )


@router.post("/audit/reviews", response_model=ReviewResult)
def review(services: ServicesDep, request: ReviewRequest) -> ReviewResult:
    """Mark findings "bad_label", "fine" or "unsure" (or clear them with null)."""
    store = audit_store(services)
    if not store.path.is_file():
        raise not_found("no audit store in the runs folder: run `ledpretext audit` first")
    updated = store.review(request.ids, request.verdict, request.reviewer)
    if updated != len(set(request.ids)):
        raise not_found(f"{len(set(request.ids)) - updated} of the finding ids do not exist")
    return ReviewResult(updated=updated, verdict=request.verdict)


def _exclusion_file(services: Services, file_id: str) -> ExclusionFile:
    path = services.settings.runs_dir / file_id
    try:
        entries = read_exclusions(path)
    except ConfigError:
        entries = set()
    stamp = datetime.datetime.fromtimestamp(path.stat().st_mtime, tz=datetime.UTC)
    return ExclusionFile(
        id=file_id,
        name=path.name,
        rows=len({(name, row) for name, row, _ in entries}),
        frames=sum(not led for _, _, led in entries),
        led_labels=sum(bool(led) for _, _, led in entries),
        recordings=sorted({name for name, _, _ in entries}),
        modified=stamp.isoformat(timespec="seconds").replace("+00:00", "Z"),
        download_url=f"/api/audit/exclusions/download?id={urllib.parse.quote(file_id)}",
    )


@router.get("/audit/exclusions", response_model=list[ExclusionFile])
def exclusion_files(services: ServicesDep) -> list[ExclusionFile]:
    """Exclusion lists in `<runs>/exclusions/` (what the Train form offers for --exclude)."""
    folder = services.settings.runs_dir / EXCLUSIONS
    if within(services.settings.runs_dir, folder) is None:  # a symlink out: not listed, not read
        return []
    return [_exclusion_file(services, f"{EXCLUSIONS}/{i}") for i in list_ids(folder, ".csv")]


@router.post("/audit/exclusions", response_model=ExclusionExport)
def export_exclusions(services: ServicesDep, request: ExclusionRequest) -> ExclusionExport:
    """Write the exclusion list of a recording's reviews (or findings above a score)."""
    path = services.catalog.recording_path(request.recording)
    rule = ExclusionRule(
        request.mode,
        request.min_score,
        tuple(request.kinds),
        request.include_unsure,
        per_led=request.per_led,
    )
    try:
        rule.validate()
    except ConfigError as exc:
        raise bad_request(str(exc)) from None
    store = audit_store(services)
    entries = store.exclusion_entries(path.name, rule) if store.path.is_file() else []
    suffix = "reviewed" if rule.mode == "reviewed" else f"score{rule.min_score:.2f}"
    name = f"{path.stem}-{suffix}.csv"
    file_id = f"{EXCLUSIONS}/{name}"
    if within(services.settings.runs_dir, services.settings.runs_dir / file_id) is None:
        raise bad_request(f"runs/{EXCLUSIONS} leads out of the runs folder (a symlink); refused")
    write_exclusion_list(
        services.settings.runs_dir / file_id,
        [(path.name, r, led) for r, led in entries],
        [f"{path.name}: {rule.describe()}", "use with: ledpretext train --exclude FILE"],
    )
    return ExclusionExport(**_exclusion_file(services, file_id).model_dump(), rule=rule.describe())


@router.get(
    "/audit/exclusions/download",
    responses={200: {"content": {"text/csv": {}}}},
    response_class=FileResponse,
)
def download_exclusions(
    services: ServicesDep,
    id: str = Query(description="exclusion list id"),  # noqa: A002
) -> FileResponse:
    """An exclusion list as a CSV download."""
    if not id.startswith(f"{EXCLUSIONS}/"):
        raise bad_request(f"exclusion list ids start with {EXCLUSIONS}/")
    path = resolve_id(services.settings.runs_dir, id, ".csv", "exclusion list")
    return FileResponse(path, media_type="text/csv", filename=path.name)
