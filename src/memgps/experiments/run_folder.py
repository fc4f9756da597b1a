"""A run folder: one writer at a time, and never the files of two runs mixed.

* **Lock.** A run holds an exclusive ``fcntl.flock`` on ``.lock`` while it
  writes the folder. The kernel drops the lock when the process ends, however
  it ends (``kill -9`` included), so a stale lock cannot block a resume; a
  second writer gets :class:`~memgps.errors.RunFolderError` at once.
* **Replacing a run** (``--overwrite``). The old run's files move into
  ``.replaced/``; the folder then only ever holds the new run's files. Once
  the new run has finished (and checkpointed) its first iteration,
  ``.replaced/`` is deleted. If the new run stops before that, in an orderly
  way (an error, Ctrl-C, SIGTERM), the old run is moved back. After a
  ``kill -9`` in that window the folder holds the new run's ``config.toml``
  only; ``.replaced/`` stays until the new run (resumed) finishes an
  iteration, or another ``--overwrite`` replaces it.

The folder counts as holding a run when it has any of ``config.toml``,
``results.json`` or ``checkpoint.npz``.
"""

from __future__ import annotations

import errno
import json
import fcntl
import math
import os
import shutil
from pathlib import Path
from typing import Any, Literal

from memgps.errors import RunFolderError
from memgps.experiments.config import RunConfig, load_config

CONFIG_FILE = "config.toml"
RESULTS_FILE = "results.json"
PROGRESS_FILE = "progress.csv"
POLICY_FILE = "policy.npz"
LEGACY_POLICY_FILE = "policy.pt"
"""The policy file of run folders written before ``policy.npz`` (still read)."""
ROLLOUTS_FILE = "final_rollouts.npz"
CHECKPOINT_FILE = "checkpoint.npz"
LOCK_FILE = ".lock"
REPLACED_DIR = ".replaced"
TASK_COPY_DIR = "task"
"""A task-file run's copy of its task (:mod:`memgps.experiments.task_copy`)."""
RUN_MARKERS = (CONFIG_FILE, RESULTS_FILE, CHECKPOINT_FILE)
RUN_FILES = (CONFIG_FILE, RESULTS_FILE, PROGRESS_FILE, POLICY_FILE, LEGACY_POLICY_FILE, ROLLOUTS_FILE,
             CHECKPOINT_FILE, TASK_COPY_DIR, "distance_vs_samples.png", "cost_vs_samples.png", "trajectories.png")
"""What a run writes into its folder (a run that keeps nothing removes these, and nothing else)."""
WRITE_PROBE = ".write-probe"

Mode = Literal["new", "overwrite", "resume"]


def acquire_lock(folder: Path, name: str, what: str) -> int:
    """An exclusive, non-blocking ``fcntl.flock`` on ``folder/name``, which
    then holds this process's pid; returns its file descriptor (for
    :func:`release_lock`). The kernel drops the lock when the process ends,
    however it ends, so a stale lock never blocks the next writer. ``what``
    names the folder in errors ("run folder", "sweep folder").

    Raises:
        RunFolderError: another process holds the lock (naming its pid), or
            the lock file cannot be created.
    """
    if (folder / name).is_dir():
        raise RunFolderError(f"{folder / name} is a folder; the lock file of a {what} must be a file "
                             "(move it away, or choose another folder)")
    try:
        fd = os.open(folder / name, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise RunFolderError(f"{what} {str(folder)!r} is not writable ({exc.strerror or exc}); choose another folder") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        if exc.errno in (errno.EAGAIN, errno.EACCES):
            raise RunFolderError(
                f"{what} {str(folder)!r} is in use by another memgps process (pid {owner}); "
                "wait for it to finish or choose another folder"
            ) from exc
        raise RunFolderError(f"cannot lock {what} {str(folder)!r}: {exc.strerror or exc}") from exc
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def release_lock(fd: int) -> None:
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


class RunFolder:
    """The folder of one run, locked by this process between :meth:`open`
    and :meth:`close` (or as a context manager).

    Args:
        path: the folder (created if missing).
        mode: ``"new"`` (refuse a folder that holds a run), ``"overwrite"``
            (move a run there aside) or ``"resume"`` (the folder must hold a
            run).
    """

    def __init__(self, path: str | Path, mode: Mode = "new"):
        if mode not in ("new", "overwrite", "resume"):
            raise ValueError(f"mode must be 'new', 'overwrite' or 'resume'; got {mode!r}")
        self.path = Path(path)
        self.mode = mode
        self._lock_fd: int | None = None

    def __enter__(self) -> RunFolder:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def file(self, name: str) -> Path:
        return self.path / name

    def holds_run(self) -> bool:
        return any((self.path / name).exists() for name in RUN_MARKERS)

    @property
    def replaced(self) -> Path:
        return self.path / REPLACED_DIR

    # ------------------------------------------------------------------ open
    def open(self) -> None:
        """Create and lock the folder, then prepare it for ``mode``."""
        self._create()
        self._lock()
        try:
            self._prepare()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._lock_fd is not None:
            release_lock(self._lock_fd)
            self._lock_fd = None

    def _create(self) -> None:
        if self.path.exists() and not self.path.is_dir():
            raise RunFolderError(f"run folder {str(self.path)!r} is a file; expected a folder (or a path to create)")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RunFolderError(f"cannot create run folder {str(self.path)!r}: {exc.strerror or exc}") from exc

    def _lock(self) -> None:
        self._lock_fd = acquire_lock(self.path, LOCK_FILE, "run folder")

    def _prepare(self) -> None:
        self._check_writable()
        if self.replaced.exists() and (self.path / CHECKPOINT_FILE).exists():
            # The run that replaced the old one finished an iteration, but was
            # killed before it could delete it.
            self.discard_replaced()
        if self.mode == "new" and self.holds_run():
            raise RunFolderError(
                f"run folder {str(self.path)!r} already holds a run; continue it with --resume, "
                "replace it with --overwrite, or choose another folder"
            )
        if self.mode == "resume" and not self.holds_run():
            raise RunFolderError(f"run folder {str(self.path)!r} holds no run to resume (no {CONFIG_FILE})")
        if self.mode == "overwrite" and self.holds_run():
            self._move_aside()

    def _check_writable(self) -> None:
        """A folder where the run's files cannot be created, or where one of
        them is a folder, is refused before the run starts."""
        for name in RUN_FILES:
            path = self.path / name
            if name != TASK_COPY_DIR and (path.is_dir() or (path.exists() and not path.is_file())):
                raise RunFolderError(f"{path} is not a regular file; a run folder's {name} must be one "
                                     "(move it away, or choose another folder)")
        probe = self.path / WRITE_PROBE
        try:
            os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644))
            probe.unlink()
        except OSError as exc:
            raise RunFolderError(
                f"run folder {str(self.path)!r} is not writable ({exc.strerror or exc}); choose another folder"
            ) from exc

    def remove_run_files(self) -> None:
        """Remove what a run wrote here (:data:`RUN_FILES`), leaving anything else."""
        self._remove([self.path / name for name in RUN_FILES if (self.path / name).exists()
                      or (self.path / name).is_symlink()])

    # ------------------------------------------------------------ replacing
    def _entries(self) -> list[Path]:
        """Everything in the folder but the lock and the replaced run."""
        return [p for p in self.path.iterdir() if p.name not in (LOCK_FILE, REPLACED_DIR)]

    def _move_aside(self) -> None:
        if self.replaced.exists():
            # An earlier replacement was killed before its first iteration:
            # the folder holds that run's config only, .replaced the last run
            # with results. Keep the latter.
            self._remove(self._entries())
            return
        self.replaced.mkdir()
        for entry in self._entries():
            entry.rename(self.replaced / entry.name)

    def restore_replaced(self) -> bool:
        """Put the replaced run back (removing the new run's files); returns
        whether there was one."""
        if not self.replaced.is_dir():
            return False
        self._remove(self._entries())
        for entry in self.replaced.iterdir():
            entry.rename(self.path / entry.name)
        self.replaced.rmdir()
        return True

    def discard_replaced(self) -> None:
        if self.replaced.exists():
            shutil.rmtree(self.replaced)

    @staticmethod
    def _remove(entries: list[Path]) -> None:
        for entry in entries:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()


def strict_json(data: Any) -> str:
    """``data`` as strict JSON (what every JSON reader accepts): a number
    that is not finite (a diverged run's distance) is written ``null``, not
    as Python's bare ``NaN`` / ``Infinity`` tokens."""
    return json.dumps(_finite_or_none(data), indent=1, allow_nan=False)


def _finite_or_none(data: Any) -> Any:
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {key: _finite_or_none(value) for key, value in data.items()}
    if isinstance(data, (list, tuple)):
        return [_finite_or_none(value) for value in data]
    return data


def _run_file(run_dir: str | Path, name: str) -> Path:
    """``run_dir/name``, which must exist."""
    path = Path(run_dir) / name
    if not path.is_file():
        raise RunFolderError(f"{path} does not exist: is {str(run_dir)!r} a memgps run folder?")
    return path


def load_run_config(run_dir: str | Path) -> RunConfig:
    """The run's configuration as it asked for it (a task file by its source
    path); :func:`load_folder_config` for the one that reads the folder's copy."""
    return load_config(_run_file(run_dir, CONFIG_FILE))


def load_folder_config(run_dir: str | Path) -> RunConfig:
    """The run's configuration reading its task from the folder (a task
    file's copy, :func:`memgps.experiments.task_copy.folder_config`): what
    plots, ``load_policy`` and ``memgps evaluate`` build the task from, so a
    run folder stays usable after its task file moved or changed."""
    from memgps.experiments.task_copy import folder_config

    return folder_config(load_run_config(run_dir), run_dir)


def load_results(run_dir: str | Path) -> dict[str, Any]:
    """The content of a run folder's ``results.json``; errors name the file."""
    path = _run_file(run_dir, RESULTS_FILE)
    try:
        results = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{path} is not valid JSON ({exc}); it is damaged (empty or truncated?)") from exc
    if not isinstance(results, dict) or not isinstance(results.get("iterations"), list):
        raise RunFolderError(f"{path} is not a memgps results file (no list of iterations)")
    return results
