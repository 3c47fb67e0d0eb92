"""Named fault points, for the fault-injection benchmark and tests only.

Code that has a window worth hitting on purpose calls `fault_point(name, detail)`: an atomic
write between its temporary file and the rename (`atomic`, detail = the destination's file
name), the ledger between its writes and COMMIT (`ledger.commit`), a SLAM checkpoint before it
is written (`checkpoint.save`), each step of the hindsight pass's re-fit (`refine.step`, detail
= the step). Without `ENDOMD_FAULTS` in the environment a point is one
dictionary lookup and does nothing.

`ENDOMD_FAULTS` = `;`-separated rules `POINT[:DETAIL_GLOB][@N]=ACTION`:
- `kill`: the process SIGKILLs itself there (at the N-th match in this process, default 1st);
- `fail`: it raises `InjectedFault` there (a stage's own failure, e.g. of the hindsight pass);
- `hold`: it writes `<ENDOMD_FAULTS_DIR>/<point>.<pid>.held` (one line: the detail) and waits
  until that file is removed, so a driver sees the window is open, acts (kills the process, fills
  the disk) and lets it go on by deleting the file.
Each rule fires once per process. Nothing in a normal run sets these variables.
"""

from __future__ import annotations

import fnmatch
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

ENV = "ENDOMD_FAULTS"
ENV_DIR = "ENDOMD_FAULTS_DIR"
HOLD_MAX_S = 600.0  # a forgotten hold must not keep a worker for ever


class InjectedFault(RuntimeError):
    """Raised by a `fail` rule."""


@dataclass
class _Rule:
    point: str
    detail_glob: str
    nth: int
    action: str
    seen: int = 0
    fired: bool = False


def _parse(text: str) -> list[_Rule]:
    rules = []
    for part in filter(None, (p.strip() for p in text.split(";"))):
        where, _, action = part.partition("=")
        where, _, nth = where.partition("@")
        point, _, glob = where.partition(":")
        if action not in ("kill", "hold", "fail"):
            raise ValueError(f"{ENV}: {part!r}: action must be kill, hold or fail")
        rules.append(_Rule(point, glob or "*", int(nth or 1), action))
    return rules


# per process (the counters of `@N`); parsed on first use so a spawned worker reads its own env
_STATE: dict[str, list[_Rule]] = {}


def fault_point(name: str, detail: str = "") -> None:
    text = os.environ.get(ENV)
    if not text:
        return
    rules = _STATE.get(text)
    if rules is None:
        rules = _STATE[text] = _parse(text)
    for rule in rules:
        if rule.fired or rule.point != name or not fnmatch.fnmatch(detail, rule.detail_glob):
            continue
        rule.seen += 1
        if rule.seen < rule.nth:
            continue
        rule.fired = True
        if rule.action == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        if rule.action == "fail":
            raise InjectedFault(f"injected fault at {name} {detail}".strip())
        _hold(name, detail)


def _hold(name: str, detail: str) -> None:
    folder = Path(os.environ.get(ENV_DIR) or ".")
    folder.mkdir(parents=True, exist_ok=True)
    flag = folder / f"{name}.{os.getpid()}.held"
    flag.write_text(detail + "\n")
    t_end = time.monotonic() + HOLD_MAX_S
    while flag.exists() and time.monotonic() < t_end:
        time.sleep(0.02)
