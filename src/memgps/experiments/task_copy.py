"""A task-file run's own copy of its task: the run folder holds what it depends on.

A run of a task file (``memgps train --task-file F``, the registered task
``mujoco``) reads the task from ``F`` and from the MJCF files ``F`` names.
If it read them from where they are, an edit of ``F`` between a run and its
``--resume`` would silently continue the run on another task, and moving
``F`` would leave a folder that cannot be plotted or loaded. So at its
start a run copies them into its folder and, from then on, reads only the
copy::

    RUN/task/files.json          the source files, their SHA-256 at copy time, their copies
    RUN/task/NAME.toml           the task file the run loads (model paths pointing into models/)
    RUN/task/original/NAME.toml  the task file as it was, byte for byte (to show what changed)
    RUN/task/models/K/...        the K-th MJCF file it names, with the files that one names
                                 (``<include>``, meshes, textures, ...) at the same relative paths

``config.toml`` keeps the source path (what the user asked for, and what a
sweep compares); :func:`folder_config` gives the configuration that reads
the copy. :func:`source_changes` compares the sources with the hashes: a
``--resume`` refuses a run whose task file changed, a sweep reruns it.

Files an MJCF names by an absolute path are hashed but not copied; relative
paths must stay inside the MJCF's folder (``../`` is refused, naming the
file). ``memgps:`` assets and ``model.env`` models are part of the installed
packages (their versions are in results.json), not copied.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import os
import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w

from memgps.errors import ConfigError, RunFolderError
from memgps.experiments.run_folder import TASK_COPY_DIR as COPY_DIR
from memgps.settings import plain, read_toml
from memgps.tasks.mujoco_task import ASSET_PREFIX
from memgps.tasks.registry import FILE_TASK

RECORD_FILE = "files.json"
ORIGINAL_DIR = "original"
MODELS_DIR = "models"
DIFF_LINES = 16
"""The most lines of a changed task file's difference shown in a message."""


@dataclass(frozen=True)
class SourceFile:
    """One file a task file run depends on.

    Attributes:
        role: what names it, e.g. ``"task file"``, ``"model.file"``,
            ``"conditions[1].model.file > meshes/link.stl"``.
        source: its absolute path.
        copy: its path in ``RUN/task`` (None: named by an absolute path, hashed only).
    """

    role: str
    source: Path
    copy: str | None


def is_task_file_run(config) -> bool:
    return config.task == FILE_TASK and isinstance(config.task_options.get("file"), str)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --------------------------------------------------------------------------- #
# What a task file depends on
# --------------------------------------------------------------------------- #
def _model_tables(data: dict) -> list[tuple[str, dict]]:
    """``(where, table)`` of the task file's ``[model]`` and its conditions' models."""
    tables = []
    if isinstance(data.get("model"), dict):
        tables.append(("model", data["model"]))
    for m, condition in enumerate(data.get("conditions") or []):
        if isinstance(condition, dict) and isinstance(condition.get("model"), dict):
            tables.append((f"conditions[{m}].model", condition["model"]))
    return tables


def _user_model_path(text: Any) -> bool:
    return isinstance(text, str) and not text.startswith(ASSET_PREFIX)


def _referenced_files(mjcf: Path, role: str) -> list[tuple[str, Path, str | None]]:
    """The files an MJCF file names (following ``<include>``): ``(role,
    path, path relative to the MJCF's folder or None if absolute)``."""
    root_dir = mjcf.parent
    found: list[tuple[str, Path, str | None]] = []
    seen: set[Path] = {mjcf.resolve()}
    dirs = {"meshdir": "", "texturedir": "", "assetdir": ""}

    def parse(path: Path) -> ET.Element | None:
        try:
            return ET.parse(path).getroot()
        except (ET.ParseError, OSError):
            return None  # not XML: building the task says what is wrong with it

    def walk(element: ET.Element) -> None:
        for compiler in element.iter("compiler"):
            for key in dirs:
                if compiler.get(key) is not None:
                    dirs[key] = compiler.get(key)
        for node in element.iter():
            for attribute, value in node.attrib.items():
                if not attribute.startswith("file") or node.tag == "compiler" or not value:
                    continue
                if node.tag == "include":
                    base = ""
                elif node.tag == "texture":
                    base = dirs["texturedir"] or dirs["assetdir"]
                elif node.tag in ("mesh", "hfield", "skin"):
                    base = dirs["meshdir"] or dirs["assetdir"]
                else:
                    base = dirs["assetdir"]
                given = Path(base) / value
                path = given if given.is_absolute() else root_dir / given
                relative = None if given.is_absolute() else os.path.normpath(given)
                if relative is not None and (relative == ".." or relative.startswith(".." + os.sep)):
                    raise ConfigError(
                        f"{role} {str(mjcf)!r} names {value!r} ({node.tag} {attribute}) outside its folder; "
                        "a run folder copies a task's files, so keep the files an MJCF names in its folder "
                        "(or give an absolute path)"
                    )
                if path.resolve() in seen:
                    continue
                seen.add(path.resolve())
                found.append((f"{role} > {value}", path, relative))
                if node.tag == "include" and path.is_file():
                    child = parse(path)
                    if child is not None:
                        walk(child)

    root = parse(mjcf)
    if root is not None:
        walk(root)
    return found


def source_files(task_file: str | os.PathLike) -> tuple[dict, list[SourceFile]]:
    """The task file's data (TOML) and every file it depends on, the task
    file first. Raises ConfigError naming a file that cannot be copied."""
    from memgps.tasks.task_file import model_file_path

    path = Path(task_file).expanduser().resolve()
    data = read_toml(path, "task file")
    files = [SourceFile("task file", path, f"{ORIGINAL_DIR}/{path.name}")]
    k = 0
    for where, table in _model_tables(data):
        for key in ("file", "scene"):
            if not _user_model_path(table.get(key)):
                continue
            mjcf = model_file_path(table[key], path.parent)
            if not mjcf.is_file():
                continue  # loading the task names it
            folder = f"{MODELS_DIR}/{k}"
            k += 1
            role = f"{where}.{key}"
            files.append(SourceFile(role, mjcf, f"{folder}/{mjcf.name}"))
            for sub_role, sub_path, relative in _referenced_files(mjcf, role):
                if sub_path.is_file():
                    copy = None if relative is None else f"{folder}/{Path(relative).as_posix()}"
                    files.append(SourceFile(sub_role, sub_path, copy))
    return data, files


# --------------------------------------------------------------------------- #
# Making the copy, reading it
# --------------------------------------------------------------------------- #
def copy_task_files(config, run_dir: str | Path) -> dict[str, Any] | None:
    """Copy a task-file run's task into ``run_dir/task`` (see the module
    docstring); returns the record (source and combined SHA-256), None for
    a run of a registered task."""
    if not is_task_file_run(config):
        return None
    source = Path(config.task_options["file"]).expanduser().resolve()
    data, files = source_files(source)
    copy_dir = Path(run_dir) / COPY_DIR
    if copy_dir.exists():
        shutil.rmtree(copy_dir)
    entries = []
    for file in files:
        digest = sha256(file.source)
        if file.copy is not None:
            target = copy_dir / file.copy
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(file.source, target)
        entries.append({"role": file.role, "source": str(file.source), "copy": file.copy, "sha256": digest})
    loadable = _loadable(data, source, files)
    (copy_dir / f"{source.stem}.toml").write_text(
        f"# The task file {source} as this run read it (memgps copied it; see RUN/task/files.json).\n"
        + tomli_w.dumps(loadable)
    )
    record = {"source": str(source), "sha256": _combined(entries), "task": f"{source.stem}.toml", "files": entries}
    (copy_dir / RECORD_FILE).write_text(json.dumps(record, indent=1) + "\n")
    return {"source": record["source"], "sha256": record["sha256"]}


def _loadable(data: dict, source: Path, files: list[SourceFile]) -> dict:
    """The task file's data with its model paths pointing at the copies."""
    out = plain(data)  # a copy: the model tables are edited below
    out.setdefault("name", source.stem)
    copies = {f.role: f.copy for f in files}
    for where, table in _model_tables(out):
        for key in ("file", "scene"):
            if f"{where}.{key}" in copies:
                table[key] = copies[f"{where}.{key}"]
    return out


def _combined(entries: list[dict]) -> str:
    text = "\n".join(f"{e['role']}\t{e['sha256']}" for e in entries)
    return hashlib.sha256(text.encode()).hexdigest()


def read_record(run_dir: str | Path) -> dict[str, Any] | None:
    """The folder's ``task/files.json`` (None: a run of a registered task, or
    of a version of memgps before task copies)."""
    path = Path(run_dir) / COPY_DIR / RECORD_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or not isinstance(record.get("files"), list):
            raise ValueError("no list of files")
        return record
    except (ValueError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"{path} is damaged ({exc}); replace the run with --overwrite") from exc


def folder_config(config, run_dir: str | Path):
    """``config`` reading its task from the copy in ``run_dir`` (a task-file
    run whose folder has one); else ``config`` itself."""
    record = read_record(run_dir) if is_task_file_run(config) else None
    if record is None:
        return config
    copy = (Path(run_dir) / COPY_DIR / record["task"]).resolve()
    return dataclasses.replace(config, task_options={**config.task_options, "file": str(copy)})


@dataclass(frozen=True)
class SourceChanges:
    """How a run's source files differ from its copy.

    Attributes:
        changed: roles of files whose content changed.
        missing: roles of files no longer there (moved or deleted).
        diff: the task file's difference (unified, shortened), if it changed.
    """

    changed: tuple[str, ...]
    missing: tuple[str, ...]
    diff: str = ""

    def __bool__(self) -> bool:
        return bool(self.changed)

    def describe(self) -> str:
        """One line (then the task file's difference, if any)."""
        text = "changed since the run copied it: " + ", ".join(self.changed)
        return text + (f"\n{self.diff}" if self.diff else "")


def source_changes(run_dir: str | Path) -> SourceChanges | None:
    """What changed in a task-file run's sources since the copy (None: no copy)."""
    record = read_record(run_dir)
    if record is None:
        return None
    changed, missing, diff = [], [], ""
    for entry in record["files"]:
        path = Path(entry["source"])
        if not path.is_file():
            missing.append(entry["role"])
            continue
        if sha256(path) != entry["sha256"]:
            changed.append(f"{entry['role']} {entry['source']}")
            if entry["role"] == "task file" and entry["copy"]:
                diff = _diff(Path(run_dir) / COPY_DIR / entry["copy"], path)
    return SourceChanges(tuple(changed), tuple(missing), diff)


def _diff(old: Path, new: Path) -> str:
    try:
        lines = list(difflib.unified_diff(old.read_text().splitlines(), new.read_text().splitlines(),
                                          "as the run copied it", "now", n=0, lineterm=""))
    except (OSError, UnicodeDecodeError):
        return ""
    if len(lines) > DIFF_LINES:
        lines = lines[:DIFF_LINES] + [f"... ({len(lines) - DIFF_LINES} more lines)"]
    return "\n".join(lines)
