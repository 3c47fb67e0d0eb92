"""The sequence output folders a command was pointed at (one folder, or a cohort root's)."""

from __future__ import annotations

from pathlib import Path

from endomd_batch.errors import InputError
from endomd_batch.outputs_contract import TRAJECTORY_NAME, sequence_output_dirs


def sequence_dirs(path: Path) -> list[Path]:
    """`[path]` when it is a sequence output folder, else its sub-folders that are; a one-line
    error naming `path` when it is no folder or holds none."""
    if not path.is_dir():
        raise InputError("output folder not found", path)
    found = sequence_output_dirs(path)
    if not found:
        raise InputError(f"no sequence output here (no {TRAJECTORY_NAME} in it or its "
                         "sub-folders)", path)
    return found
