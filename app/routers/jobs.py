"""Training and evaluation jobs: the launch forms, launching (after every check), the job list,
one job's progress, curves and log (also as server-sent events), cancel and resume.
"""

from __future__ import annotations

import re
from dataclasses import asdict

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from app.errors import ApiError, not_found
from app.jobs.forms import NAME_HELP, SECTIONS, FormField, eval_form, train_form
from app.jobs.service import Checked, Jobs
from app.routers import ServicesDep
from app.schemas import (
    ErrorResponse,
    FormFieldInfo,
    FormSchema,
    FormSection,
    Job,
    JobCheck,
    JobCurves,
    JobKind,
    JobLog,
    JobRequest,
    ResumeRequest,
)
from app.state import Services
from ledpretext.errors import ConfigError
from ledpretext.recipes import recipe_names

router = APIRouter(tags=["jobs"])
JOB_ID = re.compile(r"[0-9a-f]{12}")
REFUSALS = {
    404: {"model": ErrorResponse, "description": "unknown job"},
    409: {"model": ErrorResponse, "description": "the job's state does not allow it"},
    422: {"model": ErrorResponse, "description": "a config field is invalid (`field` names it)"},
}


def jobs_of(services: Services) -> Jobs:
    if services.jobs is None:
        raise ApiError(503, services.jobs_off_reason or "jobs are off")
    return services.jobs


def _job_id(job_id: str) -> str:
    if not JOB_ID.fullmatch(job_id):
        raise not_found(f"unknown job {job_id!r}: job ids are 12 hex digits")
    return job_id


def _view(jobs: Jobs, job_id: str) -> Job:
    return Job(**jobs.view(jobs.get(_job_id(job_id))))


# --- forms ---


def _schema(kind: JobKind, fields: list[FormField], config: str) -> FormSchema:
    sections: dict[str, list[FormFieldInfo]] = {}
    for f in fields:
        sections.setdefault(f.section, []).append(FormFieldInfo(**asdict(f)))
    return FormSchema(
        kind=kind,
        config=config,
        name_help=NAME_HELP,
        sections=[
            FormSection(name=name, title=SECTIONS.get(name, name.title()), fields=items)
            for name, items in sections.items()
        ],
    )


@router.get("/jobs/forms/train", response_model=FormSchema, responses=REFUSALS)
def train_form_schema(recipe: str = "cpu") -> FormSchema:
    """The Train form: every TrainConfig field but the launcher's own, with help, and as
    defaults the first stage of `recipe` (later stages change some fields; `stage` edits them)."""
    if recipe not in recipe_names():
        raise ConfigError(f"unknown recipe {recipe!r} (known: {', '.join(recipe_names())})",
                          field="recipe")  # fmt: skip
    return _schema("train", train_form(recipe), "ledpretext.config.TrainConfig")


@router.get("/jobs/forms/eval", response_model=FormSchema)
def eval_form_schema() -> FormSchema:
    """The Evaluate form: the EvalConfig fields (checkpoint and recordings by id)."""
    return _schema("eval", eval_form(), "ledpretext.evaluate.EvalConfig")


# --- launching ---


def _check(jobs: Jobs, kind: JobKind, request: JobRequest) -> Checked:
    if kind == "train":
        return jobs.check_train(request.name, request.config)
    if kind == "audit":
        return jobs.check_audit(request.name, request.config)
    return jobs.check_eval(request.name, request.config)


@router.post("/jobs/{kind}/check", response_model=JobCheck, responses=REFUSALS)
def check(services: ServicesDep, kind: JobKind, request: JobRequest) -> JobCheck:
    """Run every check a launch runs and answer the config the job would run; starts nothing."""
    checked = _check(jobs_of(services), kind, request)
    return JobCheck(**asdict(checked))  # type: ignore[arg-type]


@router.post("/jobs/{kind}", response_model=Job, status_code=201, responses=REFUSALS)
def launch(services: ServicesDep, kind: JobKind, request: JobRequest) -> Job:
    """Queue a training or an evaluation; refused (422, the field named) before it starts."""
    jobs = jobs_of(services)
    job = jobs.submit(_check(jobs, kind, request))
    return Job(**jobs.view(job))


# --- watching ---


@router.get("/jobs", response_model=list[Job])
def list_jobs(services: ServicesDep, limit: int = Query(default=200, ge=1, le=1000)) -> list[Job]:
    """Jobs, newest first."""
    jobs = jobs_of(services)
    return [Job(**jobs.view(job)) for job in jobs.list(limit)]


@router.get("/jobs/{job_id}", response_model=Job, responses=REFUSALS)
def get_job(services: ServicesDep, job_id: str) -> Job:
    return _view(jobs_of(services), job_id)


@router.get("/jobs/{job_id}/log", response_model=JobLog, responses=REFUSALS)
def job_log(
    services: ServicesDep, job_id: str, lines: int = Query(default=200, ge=1, le=5000)
) -> JobLog:
    """The last lines of the job's log (its process' stdout and stderr)."""
    jobs = jobs_of(services)
    text, size = jobs.log(jobs.get(_job_id(job_id)), lines)
    return JobLog(lines=text, size=size)


@router.get("/jobs/{job_id}/curves", response_model=JobCurves, responses=REFUSALS)
def job_curves(services: ServicesDep, job_id: str) -> JobCurves:
    """Loss and metric curves of a training's run so far."""
    jobs = jobs_of(services)
    return JobCurves(**jobs.curves(jobs.get(_job_id(job_id))))


@router.get(
    "/jobs/{job_id}/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}, **REFUSALS},
)
def job_events(services: ServicesDep, job_id: str, request: Request) -> StreamingResponse:
    """Server-sent events: `job` (the Job, when it changes), `epochs` and `steps` (new curve
    rows), `log` (new lines), `end` (it ended). Each connection starts with everything
    (`reset: true`) and closes after about 25 s; EventSource reconnects by itself."""
    jobs = jobs_of(services)
    jobs.get(_job_id(job_id))  # 404 before the stream starts
    return StreamingResponse(
        jobs.events(job_id, request.is_disconnected),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


# --- acting ---


@router.post("/jobs/{job_id}/cancel", response_model=Job, responses=REFUSALS)
def cancel(services: ServicesDep, job_id: str) -> Job:
    """Cancel a job: queued ones at once; running ones get SIGTERM (SIGKILL after the grace
    time) and the answer comes once the process ended. Checkpoints it wrote stay."""
    jobs = jobs_of(services)
    jobs.cancel(_job_id(job_id))
    return _view(jobs, job_id)


@router.post("/jobs/{job_id}/resume", response_model=Job, status_code=201, responses=REFUSALS)
def resume(services: ServicesDep, job_id: str, request: ResumeRequest | None = None) -> Job:
    """A new job that continues a training's run from its last checkpoint."""
    jobs = jobs_of(services)
    job = jobs.resume(_job_id(job_id), request.epochs if request else None)
    return Job(**jobs.view(job))
