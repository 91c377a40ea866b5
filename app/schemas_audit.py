"""Pydantic models of the audit review API (part of the OpenAPI schema, like app/schemas.py)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

VerdictName = Literal["bad_label", "fine", "unsure"]


class KindInfo(BaseModel):
    name: str
    group: str = Field(description="leds, mocap, projection or data")
    title: str = Field(description="what a finding of this kind means")
    score: str = Field(description="what its score says")


class KindCount(BaseModel):
    total: int
    unreviewed: int
    bad_label: int
    fine: int
    unsure: int


class ClockOffset(BaseModel):
    camera: str
    peer: str
    offset_ms: float = Field(description="> 0: the LED labels lag the images")
    ci_ms: tuple[float, float]
    resolution_ms: float
    confidence: float
    significant: bool


class AuditRun(BaseModel):
    id: int
    recording: str = Field(description="file name of the audited recording")
    started_at: str
    finished_at: str
    checkpoints: list[str] = Field(description="checkpoint ids (runs folder) it used, if there")
    counts: dict[str, int] = Field(description="findings per kind")
    clock_offsets: list[ClockOffset]
    notes: list[str]


class AuditFinding(BaseModel):
    id: int
    kind: str
    group: str
    score: float
    explanation: str
    row: int | None = Field(description="index row, None for findings about a whole stream")
    open_row: int | None = Field(description="the row to show: its own, or an example row")
    frame: int | None
    camera: str
    peer: str
    t_s: float | None = Field(description="seconds since the recording's first frame")
    subject: str = Field(description="LED name, robot id or topic the finding is about")
    verdict: VerdictName | None
    reviewed_at: str | None
    overlays: list[str] = Field(description="overlays that show what the finding is about")
    led: str | None = Field(description="LED channel of the 'led' overlay")


class AuditFindingPage(BaseModel):
    recording: str
    run: AuditRun | None = Field(description="the audit shown (the latest by default)")
    total: int = Field(description="findings after filtering")
    offset: int
    limit: int
    sort: str
    descending: bool
    counts: dict[str, KindCount]
    findings: list[AuditFinding]


class ReviewRequest(BaseModel):
    ids: list[int] = Field(min_length=1, max_length=10_000, description="finding ids")
    verdict: VerdictName | None = Field(description="None clears the review")
    reviewer: str = Field(default="", max_length=100)


class ReviewResult(BaseModel):
    updated: int
    verdict: VerdictName | None


class ExclusionRequest(BaseModel):
    recording: str = Field(description="recording id in the data folder")
    mode: Literal["reviewed", "score"] = "reviewed"
    min_score: float = Field(default=0.5, ge=0.0, le=1.0)
    kinds: list[str] = Field(default_factory=list, description="only these kinds (empty: all)")
    include_unsure: bool = False
    per_led: bool = Field(
        default=True,
        description="an LED finding leaves out that LED's label only (false: the whole frame)",
    )


class ExclusionFile(BaseModel):
    id: str = Field(description="path relative to the runs folder, for --exclude RUNS/ID")
    name: str
    rows: int = Field(description="index rows with anything left out")
    frames: int = Field(default=0, description="rows left out whole")
    led_labels: int = Field(default=0, description="single LED labels left out")
    recordings: list[str]
    modified: str
    download_url: str


class ExclusionExport(ExclusionFile):
    rule: str = Field(description="what the list holds")
