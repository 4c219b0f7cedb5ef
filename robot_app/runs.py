"""Run folders: everything a run needs to be inspected, resumed and evaluated.

    runs/<YYYYmmdd-HHMMSS>-<task>-<mode>/
        config.json         the resolved config (AsyncConfig or SequentialConfig) and its mode
        status.json         state (running, completed, stopped, crashed), reason, counts, times
        metrics/<stream>.csv  one row per record: data (per trajectory), model (per epoch),
                              policy (per step), eval (per evaluation), run (progress)
        tb/                 the same scalars for TensorBoard (`tensorboard --logdir runs`)
        checkpoints/        model.pt (ensemble, normalisers, Adam, early stopping), policy.pt
        data/               the journal: every collected trajectory, one .npz each (the buffer)
        params/             the live parameter blocks of the servers (scratch; safe to delete)
        eval/               what `robot-app eval` writes: episode video, learning-curve plot

Checkpoints hold tensors and plain values only and are read with torch.load(weights_only=True),
so loading a run folder never runs pickled code.
"""

from __future__ import annotations

import csv
import datetime
import json
import math
import os
from pathlib import Path

import torch

from robot_app.errors import RobotAppError


class RunError(RobotAppError):
    """A run folder is missing, incomplete or not of the kind asked for."""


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


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise RunError(f"no checkpoint at {path}: the run saved none yet (it stopped before its "
                       f"first model epoch or policy step)")
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:
        raise RunError(f"checkpoint {path} is unreadable ({type(exc).__name__}: {exc}); it is "
                       f"not a robot_app checkpoint or it is damaged") from exc


def write_json(path: Path, value: dict) -> None:
    """Atomically, as strict JSON: NaN and infinities (e.g. a success time not reached yet)
    are written as null, which every JSON parser (jq, a browser's JSON.parse) accepts."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(finite_or_null(value), indent=2, default=_jsonable,
                              allow_nan=False))
    os.replace(tmp, path)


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
    """(config.json, status.json) of a run folder; RunError with what is wrong otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise RunError(f"{path} is not a folder; give a run folder such as runs/<time>-reach-async")
    config = read_json(path / "config.json")
    status = read_json(path / "status.json") if (path / "status.json").exists() else {}
    return config, status


def list_runs(runs_dir: str | Path) -> list[dict]:
    """Every run folder under runs_dir, newest first: name, path, mode, task, status."""
    found = []
    for path in sorted(Path(runs_dir).glob("*/config.json"), reverse=True):
        try:
            config, status = read_run(path.parent)
        except RunError:
            continue
        found.append({"name": path.parent.name, "path": str(path.parent),
                      "mode": config.get("mode"), "task": config.get("config", {}).get("task"),
                      "state": status.get("state", "unknown")})
    return found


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
