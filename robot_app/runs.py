"""Run folders: everything a run needs to be inspected, resumed and evaluated.

    runs/<YYYYmmdd-HHMMSS>-<task>-<mode>/
        config.json         the resolved config (AsyncConfig or SequentialConfig) and its mode
        status.json         state (running, completed, stopped, crashed), reason, counts, times
        .lock               held (flock) by the process running the run, for its whole life;
                            its pid inside. "running" in status.json without a holder reads as
                            "interrupted" (the process died without a clean stop: SIGKILL, power)
        metrics/<stream>.csv  one row per record: data (per trajectory), model (per epoch),
                              policy (per step), eval (per evaluation), run (progress)
        tb/                 the same scalars for TensorBoard (`tensorboard --logdir runs`)
        checkpoints/        model.pt (ensemble, normalisers, Adam, early stopping), policy.pt
        data/               the journal: every collected trajectory, one .npz each (the buffer)
        data/quarantine/    trajectories set aside (NaN, wrong shape), and quarantine.jsonl: why
        params/             the live parameter blocks of the servers (scratch; safe to delete)
        eval/               what `robot-app eval` writes: episode video, learning-curve plot

Checkpoints hold tensors and plain values only and are read with torch.load(weights_only=True),
so loading a run folder never runs pickled code. Every file is written to NAME.tmp, fsynced,
renamed, and its folder fsynced (the rename is durable too); a run removes the .tmp leftovers
of a killed process when it takes the folder's lock. A resume checks every file it will read
before a worker starts (robot_app.learning.run_checks).
"""

from __future__ import annotations

import csv
import datetime
import fcntl
import json
import math
import os
import shlex
import time
from pathlib import Path

import torch

from robot_app.errors import BadInput

LOCK_NAME = ".lock"
LOCK_WAIT_S = 1.0  # a reader holds the lock shared for microseconds: retry this long first
LIVE_STATES = ("starting", "running")  # what status.json says while its process is alive
# what a resume does without a checkpoint that was moved away
CHECKPOINT_CONSEQUENCE = {
    "model.pt": "a resume then trains a new ensemble on every trajectory of the journal",
    "policy.pt": "a resume then starts from a new initial policy (the journal is kept); "
                 "`robot-app eval` needs a policy checkpoint",
    "success.pt": "the run then delivers (and eval and resume use) whichever of best.pt and "
                  "policy.pt remains",
    "best.pt": "the run then delivers (and eval and resume use) whichever of success.pt and "
               "policy.pt remains",
}


class RunError(BadInput):
    """A run folder is missing, incomplete or not of the kind asked for."""


class RunInUse(RunError):
    """Another live process (a run, a resume or a panel) holds the run folder."""


class RunLock:
    """A run folder claimed by this process: an exclusive flock on RUN/.lock, with the pid and
    start time inside. The kernel drops it when the process ends in any way (SIGKILL included),
    so a reader that can take the lock knows no process runs the run.

        lock = RunLock.acquire(run_dir)   # RunInUse, naming the holder, when one is alive
        ...                               # run the run
        lock.release()

    flock (not fcntl/lockf) because its locks belong to the open file: a second open in the same
    process (the panel listing the run it runs) sees the lock held, and closing that second file
    does not release the holder's lock. The file descriptor is not inherited by the workers
    (forked from a fork server that never had it: robot_app.learning.runtime.local).
    """

    def __init__(self, path: Path, handle) -> None:
        self.path, self._handle = path, handle

    @classmethod
    def acquire(cls, run_dir: str | Path, wait_s: float = LOCK_WAIT_S) -> RunLock:
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        path = run_dir / LOCK_NAME
        handle = path.open("a+")  # not "w": that would wipe a live holder's pid before we know
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    handle.close()
                    raise RunInUse(_in_use_message(run_dir, lock_holder(run_dir) or {})) from None
                time.sleep(0.05)
        handle.seek(0)
        handle.truncate()
        handle.write(json.dumps({"pid": os.getpid(), "started": time.time()}))
        handle.flush()
        return cls(path, handle)

    @property
    def held(self) -> bool:
        return not self._handle.closed

    def release(self) -> None:
        """Give the folder back (idempotent). The pid stays in the file: only the flock counts."""
        if not self._handle.closed:
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()


def _in_use_message(run_dir: Path, holder: dict) -> str:
    pid = holder.get("pid", "?")
    since = (f", started {datetime.datetime.fromtimestamp(holder['started']):%Y-%m-%d %H:%M:%S}"
             if isinstance(holder.get("started"), (int, float)) else "")
    return (f"{run_dir} is in use: a live run holds it (process {pid}{since}). Stop that run "
            f"first (Ctrl-C where it runs, `kill {pid}`, or Stop in the panel), or wait until it "
            f"ends; `robot-app runs` shows its state")


def refuse_if_in_use(run_dir: str | Path) -> None:
    """RunInUse, naming the holder's pid, when a live process holds the run folder (check
    before changing a folder's config.json or starting a resume; RunLock.acquire then claims
    it)."""
    holder = lock_holder(run_dir)
    if holder is not None:
        raise RunInUse(_in_use_message(Path(run_dir), holder))


def lock_holder(run_dir: str | Path) -> dict | None:
    """{"pid", "started"} of the live process that holds the run folder, or None when none does
    (never locked, or its process ended). Takes the lock shared for an instant to find out."""
    path = Path(run_dir) / LOCK_NAME
    try:
        handle = path.open("r")
    except OSError:
        return None
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(handle.read() or "{}")
            except json.JSONDecodeError:  # the holder is writing its pid this very moment
                holder = {}
            return holder if isinstance(holder, dict) else {}
        fcntl.flock(handle, fcntl.LOCK_UN)
    return None


def run_state(run_dir: str | Path, status: dict) -> str:
    """The state of a run folder as it is now: "running" while a live process holds its lock;
    "interrupted" when status.json says running but no process does (it died without a clean
    stop); "unknown" when it never wrote a status; else the recorded state (completed, stopped,
    crashed)."""
    if lock_holder(run_dir) is not None:
        return "running"  # also while a resume starts, before it writes its status
    recorded = status.get("state")
    if recorded in LIVE_STATES:
        return "interrupted"
    return recorded or "unknown"


def new_run_dir(runs_dir: str | Path, task: str, mode: str) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(runs_dir) / f"{stamp}-{Path(task).stem}-{mode}"
    path, n = base, 1
    while path.exists():  # two runs started in the same second
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    path.mkdir(parents=True)
    return path


def save_checkpoint(path: str | Path, state: dict) -> None:
    """torch.save to a temporary file, fsync, rename: a checkpoint is whole or absent."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        torch.save(state, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def fsync_dir(folder: str | Path) -> None:
    """fsync a folder, so that a rename (or a new file) in it survives a power loss: fsyncing
    the file makes its bytes durable, but the entry that names it lives in the folder."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


TMP_FOLDERS = (".", "checkpoints", "data", "eval")  # where a run folder's atomic writes land


def remove_tmp_files(run_dir: str | Path) -> list[Path]:
    """Delete the `*.tmp` leftovers of atomic writes cut short (a SIGKILL or power loss between
    the write and its rename) in a run folder; the files they were to replace are intact.
    Call only while holding the folder's lock: a live run's .tmp files are writes in progress.
    Returns what was removed."""
    removed = []
    for sub in TMP_FOLDERS:
        for path in sorted((Path(run_dir) / sub).glob("*.tmp")):
            if path.is_file():
                path.unlink()
                removed.append(path)
    return removed


def damaged_message(path: Path, problem: str, consequence: str, move: str | None = None) -> str:
    """The one message for a damaged file in a run folder: which file, what is wrong, the
    command that moves it away (default: to PATH.damaged), and what happens without it."""
    move = move or f"mv {shlex.quote(str(path))} {shlex.quote(str(path) + '.damaged')}"
    return f"{path} is damaged: {problem}. Move it away (`{move}`) and try again: {consequence}"


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise RunError(f"no checkpoint at {path}: the run saved none yet (it stopped before its "
                       f"first model epoch or policy step)")
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        raise RunError(damaged_message(
            path, f"the checkpoint is unreadable ({type(exc).__name__}: {first}; cut short, "
                  f"or not a robot_app checkpoint)",
            CHECKPOINT_CONSEQUENCE.get(path.name, "the run goes on without it"))) from exc


def write_json(path: Path, value: dict) -> None:
    """Atomically, as strict JSON: NaN and infinities (e.g. a success time not reached yet)
    are written as null, which every JSON parser (jq, a browser's JSON.parse) accepts."""
    text = json.dumps(finite_or_null(value), indent=2, default=_jsonable, allow_nan=False)
    write_bytes_atomically(path, text.encode())


def write_bytes_atomically(path: Path, data: bytes) -> None:
    """data to a temporary file, fsync, rename: the file is whole or absent, and survives a
    power loss (fsync_dir)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())  # the bytes first, then the name (fsync_dir)
    os.replace(tmp, path)
    fsync_dir(path.parent)


def finite_or_null(value):
    """value with every NaN and infinity (in dicts, lists, numpy scalars) replaced by None."""
    if isinstance(value, dict):
        return {key: finite_or_null(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:  # numpy scalars
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunError(f"{path} is missing: {path.parent} is not a robot_app run folder") from None
    except json.JSONDecodeError as exc:
        raise RunError(f"{path} is not valid JSON ({exc}); the run folder is damaged") from exc


def _jsonable(value):
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def read_run(path: str | Path) -> tuple[dict, dict]:
    """(config.json, status.json) of a run folder; RunError with what is wrong otherwise.

    status["state"] is the state as it is now (run_state): "interrupted" for a run that says
    running but whose process is gone; then status["recorded_state"] keeps what the file says.
    """
    path = Path(path)
    if not path.is_dir():
        raise RunError(f"{path} is not a folder; give a run folder such as runs/<time>-reach-async")
    config = read_json(path / "config.json")
    status = read_json(path / "status.json") if (path / "status.json").exists() else {}
    state = run_state(path, status)
    if state != status.get("state"):
        status = {**status, "state": state, "recorded_state": status.get("state")}
    return config, status


def list_runs(runs_dir: str | Path) -> list[dict]:
    """Every run folder under runs_dir, newest first, as it is now (see run_summary)."""
    found = []
    for path in sorted(Path(runs_dir).glob("*/config.json"), reverse=True):
        try:
            found.append(run_summary(path.parent))
        except RunError:
            continue
    return found


def run_summary(path: str | Path) -> dict:
    """One run folder in a line: name, path, mode, task, state (running, interrupted,
    completed, stopped, crashed, unknown), reason, pid (while running), trajectories,
    robot_time_s (training robot time, s), success_robot_time_s (training robot time of the
    first evaluation success, s; None if none) and eval_success_rate (the last evaluation's;
    None if none). While a run is alive or after it was interrupted, status.json holds only
    its start, so the figures come from its metrics streams instead."""
    path = Path(path)
    config, status = read_run(path)
    inner = config.get("config", config)  # an older sequential folder holds the bare config
    summary = {"name": path.name, "path": str(path),
               "mode": config.get("mode") or status.get("mode"), "task": inner.get("task"),
               "state": status["state"], "reason": status.get("reason", ""), "pid": None,
               "trajectories": status.get("trajectories"),
               "robot_time_s": status.get("robot_time_s"),
               "success_robot_time_s": status.get("success_robot_time_s"),
               "eval_success_rate": status.get("eval_success_rate")}
    if summary["state"] in ("running", "interrupted"):
        summary.update(_figures_from_metrics(path, inner.get("success_rate", 1.0)))
        summary["pid"] = (lock_holder(path) or {}).get("pid")
    return finite_or_null(summary)


def _figures_from_metrics(path: Path, success_rate: float) -> dict:
    """The run's progress from metrics/data.csv and metrics/eval.csv (rows of every session)."""
    figures: dict = {}
    data = read_metrics(path, "data")
    if data:
        figures["trajectories"] = len(data)
        figures["robot_time_s"] = data[-1].get("total_robot_time_s", data[-1].get("robot_time_s"))
    evals = [r for r in read_metrics(path, "eval") if isinstance(r.get("success_rate"), float)]
    if evals:
        figures["eval_success_rate"] = evals[-1]["success_rate"]
        from robot_app.learning.telemetry import evaluation_passes

        first = next((r for r in evals if evaluation_passes(r, success_rate)), None)
        figures["success_robot_time_s"] = None if first is None else first.get("robot_time_s")
    return figures


def read_metrics(path: str | Path, stream: str) -> list[dict[str, float]]:
    """Rows of metrics/<stream>.csv as floats (non-numbers kept as text)."""
    file = Path(path) / "metrics" / f"{stream}.csv"
    if not file.exists():
        return []
    with file.open(newline="") as handle:
        return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(handle)]


def _number(text: str):
    try:
        return float(text)
    except (TypeError, ValueError):
        return text


class MetricsWriter:
    """One CSV per stream (header from the first record; later new keys are dropped with a
    note in the file's first row set) and TensorBoard scalars, flushed per record."""

    def __init__(self, run_dir: Path, tensorboard: bool = True) -> None:
        self.folder = run_dir / "metrics"
        self.folder.mkdir(parents=True, exist_ok=True)
        self._files: dict[str, tuple] = {}
        self._steps: dict[str, int] = {}
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(run_dir / "tb"))

    def write(self, stream: str, record: dict) -> None:
        if stream not in self._files:
            path = self.folder / f"{stream}.csv"
            existing = path.exists() and path.stat().st_size > 0
            handle = path.open("a", newline="")
            fields = list(record)
            if existing:  # a resumed run appends under the header it already has
                with path.open(newline="") as read:
                    fields = next(csv.reader(read), fields)
                    self._steps[stream] = sum(1 for _ in read)
            writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
            if not existing:
                writer.writeheader()
            self._files[stream] = (handle, writer)
        handle, writer = self._files[stream]
        writer.writerow(record)
        handle.flush()
        step = self._steps.get(stream, 0)
        self._steps[stream] = step + 1
        if self._tb is not None:
            x = int(round(1000 * record["robot_time_s"])) if "robot_time_s" in record else step
            for key, value in record.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) \
                        and math.isfinite(value):
                    self._tb.add_scalar(f"{stream}/{key}", value, x)

    def close(self) -> None:
        for handle, _ in self._files.values():
            handle.close()
        self._files.clear()
        if self._tb is not None:
            self._tb.close()
            self._tb = None


TASK_COPY = "task.toml"  # RUN/task.toml: the task file the run was started with, byte for byte


def save_task_copy(run_dir: str | Path, task) -> Path:
    """Write RUN/task.toml, the bytes of `task`'s file (a robot_app.tasks.Task), atomically.
    The launcher and the experiment harness call it when they create a run folder, so that what
    reads the run later (evaluation, replay, resume, its own workers) uses the task it trained
    on, not tasks/NAME.toml as edited since, nor a /tmp copy that is gone. Returns the path."""
    path = Path(run_dir) / TASK_COPY
    write_bytes_atomically(path, Path(task.source).read_bytes())
    return path


def run_task(run_dir: str | Path, task_ref: str):
    """The Task of a run folder: its RUN/task.toml (save_task_copy) when it has one, else
    task_ref (the config's task: a name in tasks/ or a path), for run folders from before the
    copy was saved. Raises ConfigError for a malformed copy or an unknown task_ref."""
    from robot_app.tasks import load_task

    copy = Path(run_dir) / TASK_COPY
    return load_task(copy) if copy.is_file() else load_task(task_ref)


def write_run_config(run_dir: str | Path, mode: str, config, **extra) -> Path:
    """Write RUN/config.json, {"mode": mode, **extra, "config": config}, atomically; config is a
    pydantic model (dumped as JSON: AsyncConfig, SequentialConfig) or a plain dict. extra: e.g.
    runtime="local". The one writer of config.json: robot_app.learning.launch calls it when it
    creates a run folder and when a resume changes the saved budgets. Returns the path."""
    path = Path(run_dir) / "config.json"
    body = config.model_dump(mode="json") if hasattr(config, "model_dump") else dict(config)
    write_json(path, {"mode": mode, **extra, "config": body})
    return path
