"""Project exceptions. The CLI turns each into one line and exit code 2."""

from __future__ import annotations

from pathlib import Path


def one_line(text: str) -> str:
    """`text` as one line: its non-blank lines, stripped and joined with " / "."""
    return " / ".join(part.strip() for part in str(text).splitlines() if part.strip())


class EndoMDError(Exception):
    """An error a user can act on: names the file (when there is one) and the problem."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.message = message
        super().__init__(self.__str__())

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path is not None else self.message


class InputError(EndoMDError):
    """Bad input data: missing/corrupt frames, inconsistent sizes, malformed poses."""


class ConfigError(EndoMDError):
    """An unknown or invalid config key, or a malformed config/manifest file."""
