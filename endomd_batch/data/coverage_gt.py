"""A source sequence's own coverage mesh (C3VDv2 `coverage_mesh.obj`), kept beside its frame
store as ground truth for the coverage evaluation."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from endomd_batch.atomic import atomic_path
from endomd_batch.data.c3vd import discover_sequence
from endomd_batch.outputs_contract import SOURCE_COVERAGE_NAME


def keep_coverage_mesh(seq_dir: Path, dest: Path) -> bool:
    """Copy `seq_dir`'s coverage_mesh.obj to `dest` (atomic; kept when already a copy of the same
    size and modification time); remove a `dest` whose source is gone. Returns whether the
    sequence has one."""
    src = discover_sequence(seq_dir).root / SOURCE_COVERAGE_NAME
    if not src.is_file():
        Path(dest).unlink(missing_ok=True)
        return False
    st = src.stat()
    if dest.is_file():
        d = dest.stat()
        if (d.st_size, d.st_mtime_ns) == (st.st_size, st.st_mtime_ns):
            return True
    with atomic_path(dest) as tmp:
        shutil.copyfile(src, tmp)
        os.utime(tmp, ns=(st.st_atime_ns, st.st_mtime_ns))
    return True
