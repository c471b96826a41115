"""Background training jobs: one ``mepfrnn train`` subprocess per job, shared by the whole server.

The app stays responsive because training runs in its own process. :class:`JobManager` starts
jobs, tails each job's ``metrics.jsonl`` (one JSON object per epoch), notices when a process
ends (done, failed with its last stderr line, or cancelled) and cancels with SIGTERM, on which
the trainer stops cleanly; a checkpoint it already wrote stays valid. Nothing here is viser:
the server polls :meth:`JobManager.poll` and tells every tab what changed.
"""

from __future__ import annotations

import itertools
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.kinds import title
from mepfrnn.paths import REPO_DIR, is_installed
from mepfrnn.text import counted
from mepfrnn.train import EpochMetrics


class JobState(str, Enum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class TrainRequest(BaseModel):
    """What the Training panel asks for: a budget of epochs or of minutes, and data sizes."""

    model_config = ConfigDict(extra="forbid")

    world: str = Field(min_length=1)
    world_path: Path | None = None  # the world file, so jobs work with any worlds directory
    model: str = Field(min_length=1)
    epochs: int | None = Field(None, ge=1, le=100_000)
    minutes: float | None = Field(None, gt=0, le=7 * 24 * 60)
    train_size: int = Field(ge=1, le=1_000_000)
    val_size: int = Field(ge=1, le=1_000_000)

    @model_validator(mode="after")
    def _one_budget(self) -> TrainRequest:
        if (self.epochs is None) == (self.minutes is None):
            raise ValueError("give exactly one budget: epochs or minutes")
        return self

    @classmethod
    def parse(cls, **values: object) -> TrainRequest:
        """Validate, turning errors into one ``MepfrnnError`` line."""
        try:
            return cls.model_validate(values)
        except ValidationError as error:
            raise MepfrnnError(describe_validation_error(error, "training request")) from None


@dataclass
class TrainingJob:
    """One training run and what is known about it so far."""

    id: int
    request: TrainRequest
    out_dir: Path
    stdout_path: Path
    stderr_path: Path
    process: subprocess.Popen[bytes] | None
    state: JobState = JobState.RUNNING
    error: str | None = None
    metrics: list[EpochMetrics] = field(default_factory=list)
    started: float = field(default_factory=time.time)
    finished: float | None = None
    cancel_requested: bool = False
    _metrics_offset: int = 0
    _kill_deadline: float | None = None

    @property
    def label(self) -> str:
        return f"#{self.id} {title(self.request.model)} on {self.request.world}"

    @property
    def budget(self) -> str:
        r = self.request
        return counted(r.epochs, "epoch") if r.epochs is not None else f"{r.minutes:g} min"

    @property
    def progress(self) -> float:
        """0..1: epochs done over epochs asked, or elapsed over the minutes asked."""
        if self.state is JobState.DONE:
            return 1.0
        r = self.request
        if r.epochs is not None:
            done = self.metrics[-1].epoch if self.metrics else 0
            return min(max(done / r.epochs, 0.0), 1.0)
        end = self.finished or time.time()
        assert r.minutes is not None
        return min((end - self.started) / (r.minutes * 60.0), 1.0)

    @property
    def best_val_mse(self) -> float | None:
        values = [
            m.val_mse_c
            for m in self.metrics
            if m.val_mse_c is not None and math.isfinite(m.val_mse_c)
        ]
        return min(values) if values else None

    @property
    def has_checkpoint(self) -> bool:
        return (self.out_dir / "manifest.json").is_file()

    def read_metrics(self) -> bool:
        """Read the complete new lines of ``metrics.jsonl``; True when any were added."""
        path = self.out_dir / "metrics.jsonl"
        try:
            with path.open("rb") as handle:
                handle.seek(self._metrics_offset)
                chunk = handle.read()
        except OSError:
            return False
        end = chunk.rfind(b"\n")
        if end < 0:
            return False
        self._metrics_offset += end + 1
        added = False
        for line in chunk[:end].splitlines():
            try:  # the trainer's own model of a line: one reader for the CLI, docs and lab
                self.metrics.append(EpochMetrics.model_validate_json(line))
            except ValidationError:
                continue
            added = True
        return added

    def last_stderr_line(self) -> str | None:
        try:
            data = self.stderr_path.read_bytes()[-8192:]
        except OSError:
            return None
        lines = [
            ln.strip() for ln in data.decode("utf-8", "replace").replace("\r", "\n").split("\n")
        ]
        lines = [ln for ln in lines if ln]
        return lines[-1] if lines else None


class JobManager:
    """Starts, watches and cancels training jobs; shared by every tab of a server."""

    def __init__(
        self,
        checkpoints_root: Path,
        logs_dir: Path,
        *,
        data_dir: Path = Path("data"),
        python: str = sys.executable,
        max_running: int = 2,
        threads: int = 1,
    ) -> None:
        # Absolute paths: the jobs' files must not depend on any process's working directory.
        self.checkpoints_root = Path(checkpoints_root).resolve()
        self.logs_dir = Path(logs_dir).resolve()
        self.data_dir = Path(data_dir).resolve()
        #: The jobs' working folder: the server's (the work root), never the installed package.
        self.work_dir = Path.cwd()
        self.python = python
        self.max_running = max_running
        self.threads = threads  # torch threads per job: keep the app responsive on few cores
        self._lock = threading.RLock()
        self._jobs: dict[int, TrainingJob] = {}
        self._ids = itertools.count(1)
        self._fresh: list[TrainingJob] = []  # started since the last poll

    # --- reading ----------------------------------------------------------------------------

    def jobs(self) -> list[TrainingJob]:
        with self._lock:
            return list(self._jobs.values())

    def get(self, job_id: int) -> TrainingJob:
        with self._lock:
            if job_id not in self._jobs:
                raise MepfrnnError(f"no training job #{job_id}")
            return self._jobs[job_id]

    def running(self) -> list[TrainingJob]:
        return [j for j in self.jobs() if j.state is JobState.RUNNING]

    # --- acting -----------------------------------------------------------------------------

    def _out_dir(self, request: TrainRequest) -> Path:
        """A new run folder, created here (mkdir is atomic): jobs started in the same second,
        by this server or another sharing the folder, never get the same one."""
        stamp = time.strftime("%Y%m%d-%H%M%S")
        base = f"{request.model}-{request.world}-{stamp}"
        self.checkpoints_root.mkdir(parents=True, exist_ok=True)
        for n in itertools.count(1):
            candidate = self.checkpoints_root / (base if n == 1 else f"{base}-{n}")
            try:
                candidate.mkdir()
            except FileExistsError:
                continue
            return candidate
        raise AssertionError("unreachable")

    def command(self, request: TrainRequest, out_dir: Path) -> list[str]:
        world = str(request.world_path) if request.world_path is not None else request.world
        cmd = [self.python, "-m", "mepfrnn", "train", "--world", world, "--model", request.model]
        if request.epochs is not None:
            cmd += ["--epochs", str(request.epochs)]
        else:
            cmd += ["--minutes", f"{request.minutes:g}"]
        cmd += ["--train-size", str(request.train_size), "--val-size", str(request.val_size)]
        cmd += ["--threads", str(self.threads), "--data-dir", str(self.data_dir)]
        return cmd + ["--out", str(out_dir)]

    def start(self, request: TrainRequest) -> TrainingJob:
        """Launch a job in its own process (own session: a Ctrl-C in the terminal does not reach
        it; the server ends it on shutdown)."""
        with self._lock:
            if len(self.running()) >= self.max_running:
                raise MepfrnnError(
                    f"{self.max_running} training jobs are already running: wait or cancel one"
                )
            job_id = next(self._ids)
            out_dir = self._out_dir(request)
            self.logs_dir.mkdir(parents=True, exist_ok=True)
            self.checkpoints_root.mkdir(parents=True, exist_ok=True)
            stdout_path = self.logs_dir / f"job-{job_id}-{out_dir.name}.stdout.log"
            stderr_path = self.logs_dir / f"job-{job_id}-{out_dir.name}.stderr.log"
            env = dict(os.environ)
            if not is_installed():  # a clone: the job imports this very checkout
                env["PYTHONPATH"] = os.pathsep.join(
                    [str(REPO_DIR), *filter(None, [env.get("PYTHONPATH")])]
                )
            env.setdefault("PYTHONUNBUFFERED", "1")
            job = TrainingJob(job_id, request, out_dir, stdout_path, stderr_path, None)
            try:
                with stdout_path.open("wb") as out, stderr_path.open("wb") as err:
                    job.process = subprocess.Popen(
                        self.command(request, out_dir),
                        stdout=out,
                        stderr=err,
                        stdin=subprocess.DEVNULL,
                        cwd=self.work_dir,
                        env=env,
                        start_new_session=True,
                    )
            except OSError as error:
                job.state, job.error, job.finished = JobState.FAILED, str(error), time.time()
            self._jobs[job_id] = job
            self._fresh.append(job)
            return job

    def cancel(self, job_id: int) -> TrainingJob:
        """Ask a running job to stop (SIGTERM; SIGKILL after 15 s if it does not)."""
        with self._lock:
            job = self.get(job_id)
            if job.state is not JobState.RUNNING or job.process is None:
                raise MepfrnnError(f"job {job.label} is not running ({job.state.value})")
            job.cancel_requested = True
            job._kill_deadline = time.time() + 15.0
            self._signal(job, signal.SIGTERM)
            return job

    @staticmethod
    def _signal(job: TrainingJob, sig: signal.Signals) -> None:
        if job.process is None:
            return
        try:
            os.killpg(job.process.pid, sig)  # the trainer and anything it spawned
        except (ProcessLookupError, PermissionError):
            try:
                job.process.send_signal(sig)
            except ProcessLookupError:
                pass

    def poll(self) -> list[TrainingJob]:
        """Read new metrics and exits; returns the jobs that changed (new ones included)."""
        with self._lock:
            changed, self._fresh = self._fresh, []
            for job in self._jobs.values():
                if job.state is not JobState.RUNNING or job.process is None:
                    continue
                updated = job.read_metrics()
                code = job.process.poll()
                if code is None:
                    if job._kill_deadline is not None and time.time() > job._kill_deadline:
                        self._signal(job, signal.SIGKILL)
                    if (updated or job.request.minutes is not None) and job not in changed:
                        changed.append(job)  # minute budgets advance with the clock
                    continue
                job.read_metrics()
                job.finished = time.time()
                if job.cancel_requested:
                    job.state = JobState.CANCELLED
                elif code == 0:
                    job.state = JobState.DONE
                else:
                    job.state = JobState.FAILED
                    job.error = job.last_stderr_line() or f"exited with status {code}"
                if job not in changed:
                    changed.append(job)
        return changed

    def shutdown(self, timeout: float = 20.0) -> None:
        """End every running job (SIGTERM, then SIGKILL after ``timeout``) and wait for them."""
        with self._lock:
            running = [j for j in self._jobs.values() if j.state is JobState.RUNNING]
            for job in running:
                job.cancel_requested = True
                self._signal(job, signal.SIGTERM)
        deadline = time.time() + timeout
        for job in running:
            assert job.process is not None
            try:
                job.process.wait(max(deadline - time.time(), 0.1))
            except subprocess.TimeoutExpired:
                self._signal(job, signal.SIGKILL)
                job.process.wait(5)
        self.poll()
