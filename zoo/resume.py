"""Resumable ``zoo.train`` runs: periodic exact checkpoints, and the same command going on after a kill.

A ``ppo_advcomm`` run writes a :class:`ZooCheckpoint` (``sb3_advcomm.resume.ResumableCheckpoint``)
into ``<run>/checkpoints/`` every ``--save-freq`` env steps (:data:`DEFAULT_SAVE_FREQ` unless the
flag is given; ``-1`` or ``0`` turn it off). Restarted after the process was killed, the same
command finds the run (:func:`find_unfinished_run`) and continues it from its last checkpoint in
the same folder, so the final model, ``evaluations.npz`` and the logged rows are those of a run
never interrupted. What "the same command's unfinished run" is: a run folder of this env whose
``<env>/args.yml`` equals the new command's arguments (``seed`` left out when the command draws a
random one: the run's own is taken), that has no final ``<env>.zip``, holds a complete checkpoint
and is not being trained by a live process (:class:`RunLock`). Its ``config.yml`` must equal the
hyperparameters the command reads now, else the resume is refused (``ZooError``).

The run's log files are append-only and may hold what the killed process wrote after its last
checkpoint: :class:`RunFiles` records their extent in every checkpoint (``progress.csv``'s row
count, ``monitor.csv``'s size, the TensorBoard folder and its event files' sizes) and cuts them back
to it on resume, so that the resumed run appends exactly what the uninterrupted run wrote there.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import sys
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import (
    CSVOutputFormat,
    Figure,
    FormatUnsupportedError,
    HParam,
    HumanOutputFormat,
    Image,
    KVWriter,
    Logger,
    TensorBoardOutputFormat,
    Video,
    filter_excluded_keys,
)
from stable_baselines3.common.monitor import ResultsWriter
from stable_baselines3.common.utils import get_latest_run_id
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor

from sb3_advcomm.resume import (
    CorruptCheckpointError,
    ResumableCheckpoint,
    atomic_write,
    find_checkpoint,
    fsync_path,
    model_bytes,
    read_checkpoint,
)
from zoo.errors import ZooError

#: The checkpoint period (env steps, all worlds together) when ``--save-freq`` is not given.
#: A checkpoint costs well under a second (the model and optimizer, a few small arrays, a few
#: fsyncs), while 100k env steps take minutes on a CPU (about 500-800 env steps/s for the paper's
#: networks on 2 cores: 2-3 minutes) and tens of seconds on a GPU: a kill loses at most that much
#: work for well under 1% overhead. A period in wall time matters more than one in budget share
#: (1/20 of the 40M-step self-interested phase would be 2M steps, an hour of CPU work); runs shorter
#: than the period get one checkpoint at their end, and none in between.
DEFAULT_SAVE_FREQ = 100_000
#: The folder inside a run folder that :class:`ZooCheckpoint` writes into.
CHECKPOINTS = "checkpoints"
#: The lock file a training process holds (``flock``) while it trains in a run folder.
LOCK_FILE = ".train.lock"
#: The SB3 logger's rows, in the run folder.
PROGRESS_FILE = "progress.csv"
MONITOR_FILE = "monitor.csv"
#: SB3's name for the TensorBoard run folder (``<tensorboard_log>/<env>/MultiAgentPPO_<n>``).
TB_LOG_NAME = "MultiAgentPPO"
TB_EVENTS_PREFIX = "events.out.tfevents."


# ---------------------------------------------------------------------------------------- files
def _cut(path: Path, size: int, what: str) -> None:
    """Truncate ``path`` to ``size`` bytes (a warning if it is shorter: rows were lost)."""
    current = path.stat().st_size if path.exists() else 0
    if current < size:
        warnings.warn(f"{path} has {current} bytes, the checkpoint recorded {size}: {what} lost rows", stacklevel=3)
        return
    with open(path, "r+b") as file:
        file.truncate(size)


class RunLock:
    """An exclusive ``flock`` on ``<run>/.train.lock``, held while a process trains in the run folder.

    The kernel drops it when the process ends, however it ends (SIGKILL included), so a folder
    whose lock can be taken is not being trained. Where ``fcntl`` is missing (Windows) it always
    succeeds: two processes could then resume the same run.
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.path = Path(folder) / LOCK_FILE
        self._file: Any = None

    def acquire(self) -> bool:
        """Take the lock without waiting; False when another process holds it."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover (not POSIX)
            return True
        file = open(self.path, "a")  # noqa: SIM115 (held open while the run trains)
        try:
            fcntl.flock(file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            file.close()
            return False
        self._file = file
        return True

    def release(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


# ---------------------------------------------------------------------------------------- the logger
class AppendingCSVOutputFormat(CSVOutputFormat):
    """SB3's CSV writer that can go on with an existing file and counts its rows.

    ``keep_rows`` (resuming): the file keeps its header and its first ``keep_rows`` rows and is
    appended to; None: a new file. New keys join the header in sorted order (SB3 adds them in a
    set's order, which changes from process to process), so the same run writes the same file.
    """

    def __init__(self, filename: str | os.PathLike, keep_rows: int | None = None) -> None:
        self.path = Path(filename)
        self.separator = ","
        self.quotechar = '"'
        self.keys: list[str] = []
        #: Data rows in the file.
        self.rows = 0
        if keep_rows and self.path.exists():
            lines = self.path.read_text().splitlines(keepends=True)
            kept = lines[1 : 1 + keep_rows]
            if len(kept) < keep_rows:
                warnings.warn(
                    f"{self.path} has {len(kept)} rows, the checkpoint recorded {keep_rows}: rows were lost",
                    stacklevel=2,
                )
            if lines:
                self.keys = lines[0].rstrip("\n").split(self.separator)
                atomic_write(self.path, "".join([lines[0], *kept]).encode())
            self.rows = len(kept)
            self.file = open(self.path, "r+")  # noqa: SIM115 (closed by close())
            self.file.seek(0, os.SEEK_END)
        else:
            self.file = open(self.path, "w+")  # noqa: SIM115

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        key_values = filter_excluded_keys(key_values, key_excluded, "csv")
        extra_keys = sorted(key_values.keys() - set(self.keys))
        if extra_keys:  # as SB3: the file again with the wider header, older rows padded
            self.keys.extend(extra_keys)
            self.file.seek(0)
            lines = self.file.readlines()
            padded = [line[:-1] + self.separator * len(extra_keys) + "\n" for line in lines[1:]]
            self.file.close()  # rewritten whole or not at all (SB3 rewrites it in place)
            atomic_write(self.path, "".join([self.separator.join(self.keys) + "\n", *padded]).encode())
            self.file = open(self.path, "r+")  # noqa: SIM115 (closed by close())
            self.file.seek(0, os.SEEK_END)
        fields = []
        for key in self.keys:
            value = key_values.get(key)
            if isinstance(value, (Video, Figure, Image, HParam)):
                raise FormatUnsupportedError(["csv"], type(value).__name__.lower())
            if isinstance(value, str):
                fields.append(self.quotechar + value.replace(self.quotechar, 2 * self.quotechar) + self.quotechar)
            elif value is None:
                fields.append("")
            else:
                fields.append(str(value))
        self.file.write(self.separator.join(fields) + "\n")
        self.file.flush()
        self.rows += 1


def run_logger(
    run_folder: str | os.PathLike,
    verbose: int,
    tensorboard_folder: str | None,
    keep_rows: int | None = None,
) -> Logger:
    """The run's SB3 logger: stdout (``verbose >= 1``), ``<run>/progress.csv`` and TensorBoard (if a
    folder is given), as SB3's own logger but for the CSV file and a TensorBoard folder chosen by the zoo."""
    formats: list[KVWriter] = []
    if verbose >= 1:
        formats.append(HumanOutputFormat(sys.stdout))
    formats.append(AppendingCSVOutputFormat(Path(run_folder) / PROGRESS_FILE, keep_rows))
    if tensorboard_folder is not None:
        os.makedirs(tensorboard_folder, exist_ok=True)
        formats.append(TensorBoardOutputFormat(tensorboard_folder))
        if verbose >= 1:
            print(f"Logging to {tensorboard_folder}")
    return Logger(folder=str(run_folder), output_formats=formats)


def new_tensorboard_folder(tensorboard_log: str) -> str:
    """SB3's choice for a new run: ``<tensorboard_log>/MultiAgentPPO_<latest + 1>``."""
    return os.path.join(tensorboard_log, f"{TB_LOG_NAME}_{get_latest_run_id(tensorboard_log, TB_LOG_NAME) + 1}")


def _monitor(env: VecEnv | None) -> VecMonitor | None:
    while env is not None:
        if isinstance(env, VecMonitor):
            return env
        env = env.venv if isinstance(env, VecEnvWrapper) else None
    return None


def attach_monitor_file(env: VecEnv, path: str | os.PathLike) -> None:
    """Let the env's ``VecMonitor`` (made without a file) append to an existing ``monitor.csv``, its
    times counted from the run's start (the file's header), as if the run had never stopped."""
    monitor = _monitor(env)
    if monitor is None:
        return
    path = Path(path)
    header = path.read_text().split("\n", 1)[0] if path.exists() else ""
    if header.startswith("#") and path.stat().st_size > len(header) + 1:
        with contextlib.suppress(ValueError, KeyError, TypeError):
            monitor.t_start = float(json.loads(header[1:])["t_start"])
        monitor.results_writer = ResultsWriter(str(path), extra_keys=monitor.info_keywords, override_existing=False)
    else:
        header_dict = {"t_start": monitor.t_start, "env_id": str(getattr(monitor.venv.spec, "id", None))}
        monitor.results_writer = ResultsWriter(str(path), header=header_dict, extra_keys=monitor.info_keywords)


class RunFiles(BaseCallback):
    """Keeps the run's log files in step with its checkpoints (tracked by :class:`ZooCheckpoint`).

    Its state, taken as each checkpoint is written (after flushing and fsyncing the files): the row
    count of ``progress.csv``, the size of ``monitor.csv``, the TensorBoard folder and the size of
    each of its event files. Restoring it cuts the files back to those extents (rows the killed
    process wrote after its checkpoint go; TensorBoard event files it started later are removed);
    the zoo then appends to them (:attr:`restored` says how).
    """

    def __init__(self, run_folder: str | os.PathLike) -> None:
        super().__init__()
        self.run_folder = Path(run_folder)
        #: The TensorBoard folder this run logs into (set when its logger is made).
        self.tensorboard_folder: str | None = None
        #: The state restored from a checkpoint, None for a new run.
        self.restored: dict[str, Any] | None = None

    def _on_step(self) -> bool:
        return True

    def _formats(self) -> list[KVWriter]:
        logger = getattr(self.model, "_logger", None) if self.model is not None else None
        return list(getattr(logger, "output_formats", []))

    def state_dict(self) -> dict[str, Any]:
        rows = None
        for output in self._formats():
            if isinstance(output, AppendingCSVOutputFormat):
                output.file.flush()
                fsync_path(output.path)
                rows = output.rows
            elif isinstance(output, TensorBoardOutputFormat):
                output.writer.flush()
        monitor = _monitor(self.model.get_env() if self.model is not None else None)
        monitor_path = self.run_folder / MONITOR_FILE
        monitor_bytes = None
        if monitor is not None and monitor.results_writer is not None:
            monitor.results_writer.file_handler.flush()
            fsync_path(monitor_path)
            monitor_bytes = monitor_path.stat().st_size
        events: dict[str, int] = {}
        if self.tensorboard_folder is not None and os.path.isdir(self.tensorboard_folder):
            for entry in sorted(Path(self.tensorboard_folder).iterdir()):
                if entry.name.startswith(TB_EVENTS_PREFIX):
                    fsync_path(entry)
                    events[entry.name] = entry.stat().st_size
        return {
            "progress_rows": rows,
            "monitor_bytes": monitor_bytes,
            "tensorboard_folder": self.tensorboard_folder,
            "tensorboard_events": events,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.restored = dict(state)
        if state["monitor_bytes"] is not None:
            _cut(self.run_folder / MONITOR_FILE, state["monitor_bytes"], MONITOR_FILE)
        folder = state["tensorboard_folder"]
        if folder is not None and os.path.isdir(folder):
            recorded = state["tensorboard_events"]
            for entry in Path(folder).iterdir():
                if entry.name in recorded:
                    _cut(entry, recorded[entry.name], "TensorBoard")
                elif entry.name.startswith(TB_EVENTS_PREFIX):  # begun after the checkpoint
                    entry.unlink()
        self.tensorboard_folder = folder


class ZooCheckpoint(ResumableCheckpoint):
    """``ResumableCheckpoint`` that, with ``snapshot_path``, also keeps each periodic checkpoint's model
    as rl_zoo3's ``rl_model_<steps>_steps.zip`` there (what ``--save-freq`` wrote before, which rl_zoo3's
    ``--load-checkpoint`` reads)."""

    def __init__(self, *args: Any, snapshot_path: str | os.PathLike | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.snapshot_path = None if snapshot_path is None else Path(snapshot_path)

    def _on_rollout_start(self) -> None:
        due = self.next_save is not None and self.model.num_timesteps >= self.next_save
        if self.snapshot_path is not None and due:
            # before the checkpoint: a kill in between redoes both (the rerun goes on from the one before)
            target = self.snapshot_path / f"rl_model_{self.model.num_timesteps}_steps.zip"
            atomic_write(target, model_bytes(self.model))
            if self.verbose >= 1:
                print(f"Saving model checkpoint to {target}")
        super()._on_rollout_start()


# ---------------------------------------------------------------------------------------- finding the run
def _round_trip(value: Any) -> Any:
    """``value`` as it reads back from rl_zoo3's yml files (dumped with ``yaml.dump``)."""
    return yaml.load(yaml.dump(value), Loader=yaml.UnsafeLoader)


def _read_yml(path: Path) -> dict[str, Any]:
    with open(path) as file:
        return dict(yaml.load(file, Loader=yaml.UnsafeLoader) or {})


def _differences(saved: dict[str, Any], current: dict[str, Any], limit: int = 3) -> list[str]:
    names = sorted(key for key in saved.keys() | current.keys() if saved.get(key) != current.get(key))
    shown = [f"{name} ({saved.get(name)!r} there, {current.get(name)!r} now)" for name in names[:limit]]
    return shown + ([f"{len(names) - limit} more"] if len(names) > limit else [])


def _run_folders(log_path: Path, env_name: str) -> list[Path]:
    """rl_zoo3's run folders of ``env_name`` (``<env>_<n>``, with ``--uuid`` ``<env>_<n>_<uuid>``), latest first."""
    pattern = re.compile(rf"^{re.escape(env_name)}_(\d+)(_[0-9a-f-]+)?$")
    found = []
    if log_path.is_dir():
        for entry in log_path.iterdir():
            match = pattern.match(entry.name)
            if match and entry.is_dir():
                found.append((int(match.group(1)), entry.stat().st_mtime, entry))
    return [entry for _, _, entry in sorted(found, reverse=True)]


@dataclass
class UnfinishedRun:
    """The run folder a command goes on with, its latest checkpoint and the lock this process holds on it."""

    folder: Path
    checkpoint: Path
    num_timesteps: int
    args: dict[str, Any]
    lock: RunLock


def find_unfinished_run(
    log_path: str | os.PathLike,
    env_name: str,
    args: dict[str, Any],
    config: dict[str, Any],
    ignore: tuple[str, ...] = (),
) -> UnfinishedRun | None:
    """The latest unfinished run of this command in ``log_path`` (see the module's doc), locked, or None.

    ``args`` are the command's arguments as ``args.yml`` records them, ``config`` the hyperparameters
    as ``config.yml`` does; ``ignore`` names arguments left out of the comparison. A run with the
    command's arguments but other hyperparameters is a :class:`ZooError` naming the folder and what
    differs. Prints why each other unfinished run of the env is not taken.
    """
    current = dict(_round_trip(OrderedDict(sorted(args.items()))))
    for name in ignore:
        current.pop(name, None)
    for folder in _run_folders(Path(log_path), env_name):
        args_file = folder / env_name / "args.yml"
        if (folder / f"{env_name}.zip").exists() or not args_file.is_file():
            continue  # finished, or stopped before it began
        saved = _read_yml(args_file)
        saved_compared = {key: value for key, value in saved.items() if key not in ignore}
        if saved_compared != current:
            print(f"Not resuming {folder}: another command ({', '.join(_differences(saved_compared, current))})")
            continue
        try:
            checkpoint = find_checkpoint(folder / CHECKPOINTS)
        except FileNotFoundError:
            print(f"Not resuming {folder}: it has no complete checkpoint (stopped before its first)")
            continue
        lock = RunLock(folder)
        if not lock.acquire():
            print(f"Not resuming {folder}: another process is training it")
            continue
        config_file = folder / env_name / "config.yml"
        saved_config = _read_yml(config_file) if config_file.is_file() else {}
        current_config = dict(_round_trip(config))
        if saved_config != current_config:
            lock.release()
            raise ZooError(
                f"cannot resume {folder}: it is an unfinished run of this command, but its hyperparameters "
                f"differ from those read now: {', '.join(_differences(saved_config, current_config))}; "
                "restore them, or pass --no-resume to start a new run"
            )
        try:
            manifest = read_checkpoint(checkpoint).manifest
        except (CorruptCheckpointError, OSError) as error:
            lock.release()
            raise ZooError(f"cannot resume {folder}: {error} (pass --no-resume to start a new run)") from error
        return UnfinishedRun(folder, checkpoint, int(manifest["num_timesteps"]), saved, lock)
    return None


def restore_model(model: Any, run: UnfinishedRun, callbacks: list[BaseCallback]) -> None:
    """Put ``model`` (built as the run was), its env and ``callbacks`` in the checkpoint's state; a
    checkpoint that does not fit (another env, phase, config) is a :class:`ZooError` naming the run."""
    from sb3_advcomm.resume import restore

    try:
        restore(model, run.checkpoint, callbacks)
    except (ValueError, TypeError) as error:
        raise ZooError(
            f"cannot resume {run.folder} from {run.checkpoint.name}: {error} (pass --no-resume to start a new run)"
        ) from error


__all__ = [
    "CHECKPOINTS",
    "DEFAULT_SAVE_FREQ",
    "AppendingCSVOutputFormat",
    "RunFiles",
    "RunLock",
    "UnfinishedRun",
    "ZooCheckpoint",
    "attach_monitor_file",
    "find_unfinished_run",
    "new_tensorboard_folder",
    "restore_model",
    "run_logger",
]
