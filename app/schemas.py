"""Pydantic models of every API response and request body: the one schema source (OpenAPI)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

Overlay = Literal["p", "psi", "led", "gt", "pred"]
OVERLAYS: tuple[str, ...] = ("p", "psi", "led", "gt", "pred")


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str


class ClientConfig(BaseModel):
    """What the page needs to know to build itself."""

    version: str
    token_required: bool
    viser_port: int | None = Field(description="port of the 3D scene, None when disabled")
    overlays: list[str]
    default_opacity: float


class LedInfo(BaseModel):
    name: str
    position: tuple[float, float, float]
    azimuth_deg: float


class RobotInfo(BaseModel):
    robot_id: str
    leds: list[LedInfo]
    has_camera: bool


class CameraInfo(BaseModel):
    camera: str
    width: int
    height: int
    rows: int = Field(description="index rows of this camera (one per frame and peer)")
    peers: list[str]
    fps: float = Field(description="frame rate measured from the timestamps")


class RecordingSummary(BaseModel):
    id: str = Field(description="path relative to the data folder")
    name: str
    size_bytes: int
    rows: int
    frames: int
    duration_s: float
    visible_share: float
    led_names: list[str]
    cameras: list[CameraInfo]
    robots: list[RobotInfo]
    source: str | None = None


class CheckpointSummary(BaseModel):
    id: str = Field(description="path relative to the runs folder")
    run: str
    name: str
    epoch: int
    builder: str
    input_size: tuple[int, int]
    input_width: int | None = Field(
        default=None, description="model.input_width when set: the builder runs at another size"
    )
    loss: str
    led_names: list[str]
    metrics: dict[str, float | None]
    evals: list[str] = Field(description="ids of evaluations made with this checkpoint")


class TimelineResponse(BaseModel):
    """Per-row series of one camera of a recording, for the scrubber and the strip plot."""

    recording: str
    camera: str
    peer: str
    rows: list[int]
    t_s: list[float] = Field(description="seconds since the recording's first frame")
    fps: float
    visible: list[bool]
    depth: list[float | None]
    psi_true_deg: list[float | None]
    leds: dict[str, list[int]] = Field(description="peer LED states: 1 on, 0 off, -1 unknown")
    facing: dict[str, list[bool]]
    errors_source: str | None = Field(description="evaluation the errors come from, if any")
    E_uv: list[float | None]
    E_psi: list[float | None]
    led_prob: dict[str, list[float | None]]


class Readout(BaseModel):
    u: float = Field(description="predicted image position [recording px]")
    v: float
    psi_deg: float
    led_prob: dict[str, float]
    presence: float = Field(description='"peer in view" score in [0, 1]')
    in_view: bool = Field(description="presence at least the threshold: the model sees a peer")


class Truth(BaseModel):
    visible: bool
    u: float | None
    v: float | None
    psi_deg: float | None
    depth: float | None
    leds: dict[str, int]
    facing: dict[str, bool]


class FrameInfo(BaseModel):
    recording: str
    row: int
    t_s: float
    camera: str
    peer: str
    width: int
    height: int
    truth: Truth


class MapsResponse(BaseModel):
    """The raw maps of one frame on the model's output grid, for hover inspection."""

    frame: FrameInfo
    checkpoint: str
    grid: tuple[int, int] = Field(description="(h, w) cells")
    cell_px: tuple[float, float] = Field(description="(height, width) of a cell [recording px]")
    p: list[list[float]] = Field(description="sigmoid presence P, rows of cells")
    p_n: list[list[float]] = Field(description="normalized belief P_n (sums to one)")
    psi_deg: list[list[float]] = Field(description="per-cell heading atan2(S, C) [deg]")
    led: dict[str, list[list[float]]]
    readout: Readout
    cached: bool = Field(description="the maps came from the cache (no inference ran)")


class SampleRow(BaseModel):
    recording: str | None = Field(description="recording id in the data folder, if found")
    recording_name: str
    row: int
    t_s: float
    camera: str
    peer: str
    visible: bool
    depth: float | None
    E_uv: float | None
    E_psi: float | None
    led_err: float | None = Field(description="largest |p - truth| over known LEDs")
    led_errs: dict[str, float | None]
    tag: SampleTagValue | None = Field(default=None, description="the sample's tag, if any")
    note: str = Field(default="", description="the sample's free-text note")


class SamplePage(BaseModel):
    eval: str
    total: int = Field(description="rows after filtering")
    total_unfiltered: int
    offset: int
    limit: int
    sort: str
    descending: bool
    rows: list[SampleRow]
    led_names: list[str]


# --- per-sample tags (the error browser) and plot data (the Plots tab) ---

SampleTagValue = Literal["good", "bad", "review"]
TagFilter = Literal["any", "tagged", "untagged", "good", "bad", "review"]


class SampleTagRequest(BaseModel):
    recording: str = Field(description="recording id")
    row: int = Field(ge=0, description="index row")
    tag: SampleTagValue | None = Field(default=None, description="null clears the tag")
    note: str = Field(default="", max_length=500, description="free text; empty clears it")


class SampleTag(BaseModel):
    recording: str = Field(description="recording id")
    row: int
    tag: SampleTagValue | None
    note: str
    updated_at: float = Field(description="Unix time of the last change")


class TagExclusionRequest(BaseModel):
    tags: list[SampleTagValue] = Field(
        default=["bad"], min_length=1, description="tags to leave out"
    )
    recording: str | None = Field(default=None, description="only this recording id")


class PlotSeries(BaseModel):
    name: str
    kind: Literal["bars", "scatter", "line"]
    colour: str
    x: list[float | None]
    y: list[float | None]
    dash: bool = False
    pick: bool = Field(default=False, description="points open their frame on a click")
    sample: list[int] | None = Field(default=None, description="per point, its index in samples")


class PlotPanel(BaseModel):
    title: str
    x_label: str
    y_label: str
    y_range: list[float] | None = None
    series: list[PlotSeries]


class PlotSample(BaseModel):
    recording: str | None = Field(description="recording id in the data folder, if found")
    row: int
    camera: str
    peer: str
    E_uv: float | None
    E_psi: float | None


class PlotData(BaseModel):
    eval: str
    kind: str
    title: str
    note: str = Field(description="what was left out of the scatter, if anything")
    panels: list[PlotPanel]
    samples: list[PlotSample] = Field(description="the frames behind the scatter points")


class EvalSummary(BaseModel):
    id: str = Field(description="folder of the evaluation, relative to the runs folder")
    run: str
    split: str
    checkpoint: str | None = Field(description="checkpoint id the evaluation was made with")
    rows: int
    recordings: list[str]
    summary: dict[str, float | str | None]


class SceneRequest(BaseModel):
    recording: str
    row: int


class SceneState(BaseModel):
    enabled: bool
    port: int | None
    clients: int
    recording: str | None
    row: int | None


class VideoRequest(BaseModel):
    recording: str
    checkpoint: str | None = None
    camera: str | None = Field(default=None, description="default: the first camera")
    peer: str | None = None
    start_row: int = 0
    end_row: int | None = Field(default=None, description="inclusive; default: the last row")
    overlays: list[Overlay] = Field(default_factory=lambda: ["p", "gt", "pred"])
    opacity: float = Field(default=0.5, ge=0.0, le=1.0)
    led: str | None = None
    fps: float = Field(default=3.0, gt=0.0, le=120.0)
    width: int | None = Field(default=None, ge=64, le=1920)
    max_frames: int = Field(default=2000, ge=1, le=20_000)


class VideoJob(BaseModel):
    id: str
    status: Literal["queued", "running", "done", "failed"]
    frames_done: int
    frames_total: int
    error: str | None = None
    mp4_url: str | None = None
    frames_url: str | None = None


class ErrorResponse(BaseModel):
    detail: str
    field: str | None = Field(default=None, description="the config field at fault, if any")


# --- jobs ---

JobKind = Literal["train", "eval", "audit"]
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class FormFieldInfo(BaseModel):
    """One field of a launch form, generated from the config dataclass."""

    path: str = Field(description="dotted path in the config, e.g. optim.epochs")
    label: str
    kind: Literal[
        "int",
        "float",
        "bool",
        "choice",
        "text",
        "recordings",
        "checkpoint",
        "exclusions",
        "numbers",
        "strings",
    ]
    default: Any
    help: str = Field(description="the comment on the field in the dataclass' source")
    section: str = Field(description="first path component; '' for top-level fields")
    choices: list[Any] | None = None
    nullable: bool = Field(description="an empty value means None")
    count: int | None = Field(default=None, description="numbers: how many")
    advanced: bool = Field(
        default=False, description="folded away: the recipe's value is what most runs want"
    )


class FormSection(BaseModel):
    name: str
    title: str
    fields: list[FormFieldInfo]


class FormSchema(BaseModel):
    kind: JobKind
    config: str = Field(description="the dataclass the form fills in")
    name_help: str = Field(description="what a run / evaluation name may hold")
    sections: list[FormSection]


class JobRequest(BaseModel):
    """A job to launch: a name for what it writes and config fields over the defaults."""

    name: str | None = Field(
        default=None, description="run name (train) or evaluation name (eval); default: derived"
    )
    config: dict[str, Any] = Field(
        default_factory=dict,
        description="config fields, nested as the dataclass (recordings and checkpoints by id)",
    )


class ResumeRequest(BaseModel):
    epochs: int | None = Field(
        default=None, description="train to this many epochs in all (default: the config's)"
    )


class JobCheck(BaseModel):
    """A config that passed every check: what the job would run."""

    kind: JobKind
    name: str
    out_dir: str = Field(description="folder it writes, relative to the runs folder")
    config: dict[str, Any]


class JobProgress(BaseModel):
    phase: str = Field(description="loading | training | validating | evaluating | done | ...")
    epoch: int = Field(description="epoch being trained (1-based)")
    epochs: int
    step: int = Field(description="steps done in that epoch")
    steps: int
    loss: float | None = Field(description="running mean training loss of that epoch")
    fraction: float = Field(description="share of the whole job done, 0..1")
    eta_s: float | None = Field(description="seconds left, while it runs")
    elapsed_s: float | None
    updated_at: float | None


class Job(BaseModel):
    id: str
    kind: JobKind
    state: JobState
    name: str
    out_dir: str = Field(description="the run (train) or evaluation (eval) folder it writes")
    created_at: float = Field(description="unix seconds")
    started_at: float | None
    finished_at: float | None
    exit_code: int | None = Field(description="negative: killed by that signal")
    pid: int | None
    cancel_requested: bool
    error: str | None
    note: str | None
    resumed_from: str | None
    config: dict[str, Any]
    outputs: dict[str, Any] = Field(
        description="train: run, best, last, checkpoints, epochs_done; eval: eval, summary"
    )
    progress: JobProgress | None
    resumable: bool = Field(description="a failed or cancelled training with a checkpoint")


class JobLog(BaseModel):
    lines: list[str]
    size: int = Field(description="bytes in the log file")


class JobCurves(BaseModel):
    epochs: list[dict[str, Any]] = Field(description="metrics.jsonl rows, one per epoch")
    steps: list[dict[str, Any]] = Field(description="steps.jsonl rows: mean loss between writes")


# --- runs comparison ---


class CompareRow(BaseModel):
    """One row of Table I: a model (its replicas grouped) with median errors and 95% CIs."""

    model: str
    replicas: int
    members: list[str] = Field(description="evaluation ids of the replicas")
    E_uv: float | None
    E_uv_lo: float | None
    E_uv_hi: float | None
    E_uv_replicas: str
    E_psi: float | None
    E_psi_lo: float | None
    E_psi_hi: float | None
    E_psi_replicas: str
    n_visible: int


class CompareTable(BaseModel):
    rows: list[CompareRow]
    markdown: str = Field(description="the table as Markdown, as the benchmarks print it")


class RankedFrame(BaseModel):
    row: int
    t_s: float
    camera: str
    E_uv_a: float | None
    E_uv_b: float | None
    E_psi_a: float | None
    E_psi_b: float | None
    delta: float = Field(description="B's error minus A's, in the ranking's metric")


class FrameRanking(BaseModel):
    a: str
    b: str
    a_eval: str
    b_eval: str
    recording: str
    by: Literal["E_uv", "E_psi"]
    compared: int = Field(description="visible frames both evaluations cover")
    worse: int = Field(description="of them, frames where B's error is larger")
    rows: list[RankedFrame]


class EpochCheckpoint(BaseModel):
    checkpoint: str
    epoch: int
    metrics: dict[str, float | None]


class Evolution(BaseModel):
    run: str
    checkpoints: list[EpochCheckpoint]
