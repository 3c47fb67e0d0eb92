"""`endomd-batch evaluate`: metrics.json per sequence, summary.csv and the cohort table."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from endomd_batch.cli.folders import sequence_dirs
from endomd_batch.errors import InputError
from endomd_batch.outputs_contract import (
    SUMMARY_NAME,
    SequenceOutputs,
)
from endomd_batch.paths import writable_file


def _gt_dir(data: Path | None, sequence_id: str) -> Path | None:
    """--data is a dataset root (…/groundtruth/<id>) or one sequence's ground-truth folder."""
    if data is None:
        return None
    if not data.is_dir():
        raise InputError("--data folder not found", data)
    cand = data / "groundtruth" / sequence_id
    if cand.is_dir():
        return cand
    if (data / "labels.csv").is_file() or (data / "clean").is_dir() or (data / "transient").is_dir():
        return data
    return None


def evaluate(
    output: Path = typer.Argument(..., help="A sequence output folder, or an output root "
                                            "(every sequence folder below it)."),
    data: Path | None = typer.Option(
        None, help="Dataset root holding groundtruth/<id>/ (default: beside each store's "
                   "source), or one sequence's ground-truth folder."),
    config: Path | None = typer.Option(
        None, help="Config YAML for the evaluation settings (default: each run's config.yaml)."),
    set_: list[str] = typer.Option([], "--set", help="Override a setting: evaluation.key=value."),
) -> None:
    """ATE/RPE, depth RMSE, PSNR/SSIM(/LPIPS), mask IoU/F1, gate P/R, runtime → metrics.json."""
    from endomd_batch.config import load_config
    from endomd_batch.evaluate.sequence import evaluate_sequence, run_config
    from endomd_batch.evaluate.summary import is_ablation, summary_rows, table2, write_summary

    dirs = sequence_dirs(output)
    single = dirs == [output]
    for d in dirs:  # metrics.json in each, summary.csv at the root: say now if they cannot be
        writable_file(SequenceOutputs(d).metrics, "metrics file")
    if not single:
        writable_file(output / SUMMARY_NAME, "summary table")
    console = Console(stderr=True)
    for d in dirs:
        if config is not None or set_:
            saved = SequenceOutputs(d).config
            cfg = load_config(config if config is not None else (
                saved if saved.is_file() else None), list(set_))
        else:
            cfg = run_config(d)
        with console.status(f"evaluating {d.name}…"):
            m = evaluate_sequence(d, cfg, _gt_dir(data, d.name))
        ate = m["trajectory"].get("ate_rmse_mm")
        console.print(f"{SequenceOutputs(d).metrics}: ATE "
                      f"{'n/a' if ate is None else f'{ate:.3f} mm'}")
    if not single:
        out = Console()
        out.print(write_summary(output))
        rows = summary_rows(output)
        if is_ablation(rows):
            out.print(table2(rows))
        console.print(f"{output / SUMMARY_NAME}")
