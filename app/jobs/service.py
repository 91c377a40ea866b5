"""The jobs the dashboard holds: submit (after every check), cancel, resume, and what to show of
each one (state, progress, curves, log), live.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import anyio

from app.db import db_path
from app.jobs.forms import Launcher
from app.jobs.runner import JOBS_DIR, Runner, audit_bar, collect_outputs
from app.jobs.store import TERMINAL, JobRecord, JobStateError, JobStore, new_job_id
from app.jobs.watch import (
    Progress,
    clean_rows,
    epoch_rows,
    log_tail,
    read_json,
    read_jsonl,
    read_new_text,
    training_progress,
)
from app.paths import redact_paths
from ledpretext.checkpoint import checkpoint_epoch
from ledpretext.config import TrainConfig
from ledpretext.configio import from_dict, to_dict
from ledpretext.errors import ConfigError
from ledpretext.evaluate import EvalConfig
from ledpretext.recipes import StagePlan, stage_plans
from ledpretext.train import preflight as train_preflight

STEP_ROWS = 5000  # the most step-loss points a curve gets (the latest)


@dataclass(frozen=True)
class Checked:
    """A config that passed every check (what a dry run answers, and what a job runs)."""

    kind: str
    name: str
    out_dir: str  # relative to the runs folder
    config: dict[str, Any]


class Jobs:
    def __init__(
        self,
        data_dir: Path,
        runs_dir: Path,
        max_parallel: int = 1,
        cancel_grace_s: float = 15.0,
        start: bool = True,
    ) -> None:
        self.runs_dir = Path(runs_dir).resolve()
        self.store = JobStore(db_path(self.runs_dir))
        self.runner = Runner(
            self.store, self.runs_dir, max_parallel, cancel_grace_s, cwd=Path(data_dir).resolve()
        )
        self.launcher = Launcher(data_dir, self.runs_dir, busy=self._busy)
        if start:
            self.runner.start()

    def close(self) -> None:
        self.runner.close()
        self.store.close()

    def _busy(self, out_dir: str) -> bool:
        return bool(self.store.active_for(out_dir))

    # --- submitting ---

    def check_train(self, name: str | None, config: Any) -> Checked:
        run, cfg = self.launcher.train_config(name, config)
        return Checked("train", run, run, to_dict(cfg))

    def check_eval(self, name: str | None, config: Any) -> Checked:
        eval_name, cfg, out_dir = self.launcher.eval_config(name, config)
        return Checked("eval", eval_name, out_dir, to_dict(cfg))

    def check_audit(self, name: str | None, config: Any) -> Checked:
        audit_name, cfg, key, recording, path = self.launcher.audit_config(name, config)
        stored = {"recording": recording, "recording_file": str(path), "config": to_dict(cfg)}
        return Checked("audit", audit_name, key, stored)

    def submit(self, checked: Checked, resumed_from: str | None = None) -> JobRecord:
        job_id = new_job_id()
        metrics = {"train": "metrics.jsonl", "eval": "summary.json"}.get(checked.kind)
        # The job's folder first: on a full disk the launch fails before a job is queued.
        (self.runs_dir / JOBS_DIR / job_id).mkdir(parents=True, exist_ok=True)
        job = self.store.create(
            checked.kind,  # type: ignore[arg-type]
            checked.name,
            checked.config,
            out_dir=checked.out_dir,
            log_path=f"{JOBS_DIR}/{job_id}/log.txt",
            metrics_path=None if metrics is None else f"{checked.out_dir}/{metrics}",
            resumed_from=resumed_from,
            job_id=job_id,
        )
        self.runner.wake()
        return job

    def resume(self, job_id: str, epochs: int | None = None) -> JobRecord:
        """A new job that continues a training's run from its last checkpoint (optionally for
        more epochs: the learning-rate schedule then stretches to the new total)."""
        job = self.store.get(job_id)
        if job.kind != "train":
            raise JobStateError("only training jobs can be resumed")
        if job.active:
            raise JobStateError(f"job {job_id} is {job.state}; it can be resumed once it ended")
        others = self.store.active_for(job.out_dir)
        if others:
            raise JobStateError(f"job {others[0].id} is already writing run {job.out_dir!r}")
        last = self.runs_dir / job.out_dir / "last.safetensors"
        if not last.is_file():
            raise JobStateError(
                f"nothing to resume: run {job.out_dir!r} has no checkpoint (it stopped before its "
                "first epoch ended); launch it again instead"
            )
        done = checkpoint_epoch(last)
        config = from_dict(TrainConfig, job.config)
        plans = stage_plans(config)
        total = sum(p.config.optim.epochs for p in plans)
        if epochs is not None:
            if epochs <= done:
                raise ConfigError(
                    f"the run has {done} epochs done; give more to continue it, got {epochs}",
                    field="optim.epochs",
                )
            config = with_total_epochs(config, plans, epochs)
        elif done >= total:
            raise JobStateError(
                f"run {job.out_dir!r} has done all its {done} epochs; give more epochs to "
                "continue it"
            )
        config.resume = True
        self.launcher.output_dir(job.out_dir, "name")  # a symlink may have been put there since
        self.launcher.check_inside(config)  # the server may run on other folders now
        train_preflight(config)  # the recordings may have gone since
        checked = Checked("train", job.name, job.out_dir, to_dict(config))
        return self.submit(checked, resumed_from=job_id)

    def cancel(self, job_id: str) -> JobRecord:
        return self.runner.cancel(job_id)

    # --- what to show ---

    def get(self, job_id: str) -> JobRecord:
        return self.store.get(job_id)

    def list(self, limit: int = 200) -> list[JobRecord]:
        return self.store.list(limit=limit)

    def view(self, job: JobRecord, now: float | None = None) -> dict[str, Any]:
        """The job as the API shows it: its record, progress and outputs so far."""
        now = time.time() if now is None else now
        outputs = job.outputs if job.state in TERMINAL else {}
        if job.state == "running":
            outputs = collect_outputs(job, self.runs_dir)
        progress = self.progress(job, outputs, now)
        view = {
            "id": job.id,
            "kind": job.kind,
            "state": job.state,
            "name": job.name,
            "out_dir": job.out_dir,
            "created_at": job.created_at,
            "started_at": job.started_at,
            "finished_at": job.finished_at,
            "exit_code": job.exit_code,
            "pid": job.pid,
            "cancel_requested": job.cancel_requested,
            "error": self._public(job.error),
            "note": self._public(job.note),
            "resumed_from": job.resumed_from,
            "config": job.config,
            "outputs": {k: v for k, v in outputs.items() if k != "progress"},
            "progress": None if progress is None else asdict(progress),
            "resumable": self.resumable(job),
        }
        return view

    def _public(self, text: str | None) -> str | None:
        """A job's error or note as the browser gets it: no absolute server path."""
        if text is None:
            return None
        roots = {self.launcher.data_dir: "data", self.runs_dir: "runs"}
        return redact_paths(text, roots)

    def progress(self, job: JobRecord, outputs: dict[str, Any], now: float) -> Progress | None:
        if job.state == "queued":
            return None
        if job.kind == "audit":
            return audit_progress(job, self.runs_dir, now)
        if job.kind == "eval":
            done = job.state == "succeeded"
            return Progress(
                phase="done" if done else ("evaluating" if job.state == "running" else job.state),
                epoch=0, epochs=0, step=0, steps=0, loss=None,
                fraction=1.0 if done else 0.0, eta_s=0.0 if done else None,
                elapsed_s=_elapsed(job, now), updated_at=None,
            )  # fmt: skip
        if job.state == "running":
            state = read_json(self.runs_dir / job.out_dir / "progress.json")
            # A progress file older than this job is its predecessor's (a resumed run).
            if state is not None and float(state.get("started", 0)) < (job.started_at or 0):
                state = None
        else:
            state = outputs.get("progress")
        progress = training_progress(state, now)
        if progress is None and job.state == "running":  # the process is still importing
            epochs = int(job.config.get("optim", {}).get("epochs", 0))
            return Progress("starting", 0, epochs, 0, 0, None, 0.0, None, _elapsed(job, now), None)
        if progress is None:
            return None
        if job.state != "running":
            progress = Progress(**(asdict(progress) | {"eta_s": None}))
        return progress

    def resumable(self, job: JobRecord) -> bool:
        return (
            job.kind == "train"
            and job.state in ("failed", "cancelled")
            and (self.runs_dir / job.out_dir / "last.safetensors").is_file()
        )

    def curves(self, job: JobRecord) -> dict[str, list[dict[str, Any]]]:
        """Epoch metrics and step losses of a training's run (all of it: a resumed run's curves
        continue those of the jobs before)."""
        if job.kind != "train":
            return {"epochs": [], "steps": []}
        run = self.runs_dir / job.out_dir
        epochs = epoch_rows(read_jsonl(run / "metrics.jsonl")[0])
        steps = clean_rows(read_jsonl(run / "steps.jsonl")[0])[-STEP_ROWS:]
        return {"epochs": epochs, "steps": steps}

    def log(self, job: JobRecord, lines: int = 200) -> tuple[list[str], int]:
        return log_tail(self.runs_dir / job.log_path, lines)

    # --- live ---

    async def events(
        self,
        job_id: str,
        disconnected: Callable[[], Awaitable[bool]],
        tick_s: float = 0.5,
        max_s: float = 25.0,
    ) -> AsyncIterator[str]:
        """Server-sent events of one job: `job` (its view, when it changed), `epochs` and
        `steps` (new curve rows), `log` (new lines), then `end` once it ended.

        Each connection starts with everything (`reset: true`); a stream closes after `max_s`
        (the browser reconnects by itself) so that no connection keeps a stopping server up.
        """
        job = await anyio.to_thread.run_sync(self.store.get, job_id)
        run = self.runs_dir / job.out_dir
        log_path = self.runs_dir / job.log_path
        yield "retry: 1000\n\n"
        first = await anyio.to_thread.run_sync(self._snapshot, job)
        for name, payload in first["events"]:
            yield _sse(name, payload)
        last_view = first["view"]
        offsets = first["offsets"]
        started = time.monotonic()
        while last_view["state"] not in TERMINAL:
            if time.monotonic() - started > max_s or await disconnected():
                return
            await anyio.sleep(tick_s)
            job = await anyio.to_thread.run_sync(self.store.get, job_id)
            view = await anyio.to_thread.run_sync(self.view, job)
            # Read after the state: the files of a job that just ended are complete by now.
            news = await anyio.to_thread.run_sync(_news, job.kind, run, log_path, offsets)
            for name, payload in news:
                yield _sse(name, payload)
            if _changed(view, last_view):
                yield _sse("job", view)
            last_view = view
        yield _sse("end", {"state": last_view["state"]})

    def _snapshot(self, job: JobRecord) -> dict[str, Any]:
        run = self.runs_dir / job.out_dir
        view = self.view(job)
        lines, log_size = self.log(job)
        events: list[tuple[str, Any]] = [("job", view)]
        offsets = {"log": log_size, "epochs": 0, "steps": 0}
        if job.kind == "train":
            rows, offsets["epochs"] = read_jsonl(run / "metrics.jsonl")
            steps, offsets["steps"] = read_jsonl(run / "steps.jsonl")
            events.append(("epochs", {"reset": True, "rows": epoch_rows(rows)}))
            events.append(("steps", {"reset": True, "rows": clean_rows(steps)[-STEP_ROWS:]}))
        events.append(("log", {"reset": True, "lines": lines}))
        return {"view": view, "events": events, "offsets": offsets}


def _news(kind: str, run: Path, log_path: Path, offsets: dict[str, int]) -> list[tuple[str, Any]]:
    """New curve rows and log lines since `offsets` (updated in place)."""
    out: list[tuple[str, Any]] = []
    if kind == "train":
        rows, offsets["epochs"] = read_jsonl(run / "metrics.jsonl", offsets["epochs"])
        if rows:
            out.append(("epochs", {"reset": False, "rows": epoch_rows(rows)}))
        steps, offsets["steps"] = read_jsonl(run / "steps.jsonl", offsets["steps"])
        if steps:
            out.append(("steps", {"reset": False, "rows": clean_rows(steps)}))
    lines, offsets["log"] = read_new_text(log_path, offsets["log"])
    if lines:
        out.append(("log", {"reset": False, "lines": lines}))
    return out


def _changed(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two views differ in more than the clock (elapsed time, ETA move every tick)."""

    def stable(view: dict[str, Any]) -> str:
        progress = dict(view.get("progress") or {})
        progress.pop("elapsed_s", None)
        progress.pop("eta_s", None)
        return json.dumps({**view, "progress": progress}, sort_keys=True, default=str)

    return stable(a) != stable(b)


def _sse(event: str, payload: Any) -> str:
    return f"event: {event}\ndata: {json.dumps(_json_safe(payload), default=str)}\n\n"


def _json_safe(value: Any) -> Any:
    """NaN and infinities as null: the browser's JSON.parse accepts no NaN."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def audit_progress(job: JobRecord, runs_dir: Path, now: float) -> Progress:
    """An audit's progress: its prediction's progress bar (most of its time), then the audits."""
    done = job.state == "succeeded"
    bar = audit_bar(runs_dir / job.log_path) if job.state == "running" else None
    step, steps = bar or (0, 0)
    if done:
        phase, fraction = "done", 1.0
    elif job.state != "running":
        phase, fraction = job.state, 0.0
    elif bar is None:
        phase, fraction = "loading", 0.0
    elif step < steps:
        phase, fraction = "predicting", 0.9 * step / max(steps, 1)
    else:
        phase, fraction = "auditing", 0.9
    return Progress(
        phase=phase, epoch=0, epochs=0, step=step, steps=steps, loss=None, fraction=fraction,
        eta_s=0.0 if done else None, elapsed_s=_elapsed(job, now), updated_at=None,
    )  # fmt: skip


def _elapsed(job: JobRecord, now: float) -> float | None:
    if job.started_at is None:
        return None
    return (job.finished_at or now) - job.started_at


__all__ = ["Checked", "EvalConfig", "Jobs"]


def with_total_epochs(config: TrainConfig, plans: list[StagePlan], epochs: int) -> TrainConfig:
    """`config` with its last stage lengthened (or shortened) so that all stages take `epochs`."""
    before = sum(p.config.optim.epochs for p in plans[:-1])
    if epochs <= before:
        raise ConfigError(
            f"its stages before the last take {before} epochs; give more than that",
            field="optim.epochs",
        )
    last = plans[-1]
    if last.index == 0:
        return dataclasses.replace(config, optim=dataclasses.replace(config.optim, epochs=epochs))
    kept = tuple(s for s in config.stage if not s.startswith((f"{last.name}.optim.epochs=",
                                                            f"{last.index + 1}.optim.epochs=")))  # fmt: skip
    return dataclasses.replace(config, stage=(*kept, f"{last.name}.optim.epochs={epochs - before}"))
