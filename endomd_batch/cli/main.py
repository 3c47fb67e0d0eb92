"""The `endomd-batch` entry point and its error boundary: project errors become one line + exit
code 2."""

from __future__ import annotations

import errno
import os
import sys

import typer

from endomd_batch.errors import EndoMDError

# OSErrors that name a path and that the user can act on (the command's own checks, in
# endomd_batch.paths, catch most of them before any work; this is the net for the rest)
_USER_PATH_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT,
                     errno.EISDIR, errno.ENOTDIR, errno.ENOENT, errno.ENAMETOOLONG, errno.EEXIST}
_NAMELESS_OK = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}  # a write() names no file


def main() -> None:
    # Before torch loads: OpenMP's default spin-waiting makes every render many times slower
    # when the machine has other work (measured ~100× on 2 shared cores); a user's setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    # the commands load torch (through the config): imported only now, after the setting above
    from endomd_batch.cli.app import app

    try:
        # with standalone_mode=False click returns a typer.Exit's code instead of exiting
        rc = app(standalone_mode=False)
        if isinstance(rc, int) and rc != 0:
            sys.exit(rc)
    except EndoMDError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:
        # a path the user gave that cannot be written or read (a folder where a file goes, a
        # read-only filesystem, a full disk, no permission): one line, like bad input
        if exc.errno not in _USER_PATH_ERRNOS or (exc.filename is None
                                                  and exc.errno not in _NAMELESS_OK):
            raise
        # a rename (temp file → the user's path) names the destination second
        name = exc.filename2 if exc.filename2 is not None else exc.filename
        where = "" if name is None else f"{name}: "
        print(f"error: {where}{exc.strerror}", file=sys.stderr)
        sys.exit(2)
    except (typer.Abort, KeyboardInterrupt):
        print("aborted", file=sys.stderr)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except SystemExit:
        raise
    except Exception as exc:
        # click usage errors (unknown command or option): click's message, no traceback. Typer
        # vendors its own click (typer._click) in recent releases, so match by behaviour.
        if callable(getattr(exc, "show", None)) and isinstance(getattr(exc, "exit_code", None), int):
            exc.show()
            sys.exit(exc.exit_code)
        raise
