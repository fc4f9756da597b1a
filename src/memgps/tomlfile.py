"""Reading TOML files (run configs, task files) with errors that name the file.

At the bottom of the package, so that tasks (task files) and experiments
(run configs) both use it without one importing the other."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from memgps.errors import ConfigError


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Parse a TOML file; every failure is a :class:`ConfigError` naming it."""
    path = Path(path)
    if not path.is_file():
        reason = "is a folder, not a file" if path.is_dir() else "does not exist"
        raise ConfigError(f"{what} {str(path)!r} {reason}")
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {str(path)!r} is not UTF-8 text (byte {exc.start}); TOML files must be UTF-8") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {str(path)!r} is not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"{what} {str(path)!r} cannot be read: {exc.strerror or exc}") from exc
