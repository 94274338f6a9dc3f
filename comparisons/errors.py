"""The errors a user can cause: bad log files, bad configuration, an unusable output folder.

The CLI prints ``str(error)`` as one line and exits with status 2.
"""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad user input (a log file, a scenario, a config). One clear line, exit status 2."""


class LogFormatError(InputError):
    """A log file that cannot be read: names the file and (where there is one) the line."""

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        self.message = message
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        super().__init__(f"{where}: {message}")


class ConfigError(InputError):
    """A bad configuration or scenario value: names the file and the key."""

    def __init__(self, source: str | Path, key: str, message: str) -> None:
        self.source = str(source)
        self.key = key
        self.message = message
        super().__init__(f"{source}: {key}: {message}")


class OutputError(InputError):
    """An output folder that cannot be used (comparisons/output.py): names the option and path."""

    def __init__(self, option: str, path: str | Path, message: str) -> None:
        self.option = option
        self.path = Path(path)
        super().__init__(f"{option} {path}: {message}")
