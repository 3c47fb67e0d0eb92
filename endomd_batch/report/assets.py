"""Files a report folder shares: plotly's JavaScript bundle, written once per folder (every page
references it as a relative path, so the folder opens from file:// with no network), and the
folder's size."""

from __future__ import annotations

from pathlib import Path

from endomd_batch.atomic import write_text_atomic

PLOTLY_JS = "plotly.min.js"


def write_plotly_js(report_dir: Path) -> Path:
    """`report_dir/plotly.min.js` from the installed plotly package (rewritten only when the
    installed bundle differs from the one there)."""
    from plotly.offline import get_plotlyjs

    path = Path(report_dir) / PLOTLY_JS
    js = get_plotlyjs()
    if not path.is_file() or path.stat().st_size != len(js.encode()) \
            or path.read_text(encoding="utf-8") != js:
        write_text_atomic(path, js)
    return path


def folder_size(folder: Path) -> tuple[int, int]:
    """(bytes, files) of every regular file below `folder`."""
    files = [p for p in Path(folder).rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files), len(files)


def human_size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GB"
