"""`endomd-batch synth`: write a synthetic degraded sequence in the C3VDv2 layout."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from pydantic import ValidationError
from rich.console import Console

from endomd_batch.config.loader import _format_validation_error, parse_set_options
from endomd_batch.errors import ConfigError
from endomd_batch.paths import writable_dir


def synth(
    out_root: Path = typer.Argument(..., help="Dataset root to write into (C3VDv2 layout)."),
    name: str = typer.Option("synth_000", help="Sequence name (folder and summary-sheet row)."),
    frames: int = typer.Option(150, help="Number of frames."),
    width: int = typer.Option(337, help="Image width (1350:1080 aspect)."),
    height: int = typer.Option(270, help="Image height."),
    seed: int = typer.Option(0, help="Seed: the same seed gives byte-identical files."),
    drops: bool | None = typer.Option(None, "--drops/--no-drops", help="Water drops on the lens."),
    debris: bool | None = typer.Option(None, "--debris/--no-debris", help="Debris on the lens."),
    flushes: int | None = typer.Option(None, help="Number of water-flush intervals."),
    flush_frames: int | None = typer.Option(None, help="Frames per flush interval."),
    flush_travel_mm: float | None = typer.Option(None, help="Camera travel across each flush (mm)."),
    depth_corruption: bool | None = typer.Option(
        None, "--depth-corruption/--no-depth-corruption", help="Corrupt depth under the covered lens."
    ),
    set_: list[str] = typer.Option([], "--set", help="Any other SynthSpec field: key=value."),
) -> None:
    """Generate one synthetic degraded colonoscopy sequence plus its ground truth."""
    from endomd_batch.data.synth import SynthSpec, generate_sequence

    data: dict[str, Any] = {"name": name, "frames": frames, "width": width, "height": height,
                            "seed": seed}
    optional = {"drops": drops, "debris": debris, "flush_count": flushes,
                "flush_frames": flush_frames, "flush_travel_mm": flush_travel_mm,
                "depth_corruption": depth_corruption}
    data.update({k: v for k, v in optional.items() if v is not None})
    data.update(parse_set_options(set_))
    try:
        spec = SynthSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc), "synth options") from None
    writable_dir(out_root, "dataset root")
    console = Console(stderr=True)
    with console.status(f"generating {spec.name} ({spec.frames} frames, {spec.width}x{spec.height})"):
        result = generate_sequence(out_root, spec)
    console.print(f"{out_root / spec.name}: {spec.frames} frames written")
    del result
