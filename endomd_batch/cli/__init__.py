"""The typer app. Thin: parse arguments, call the library, print. Each stage is a module here."""

from endomd_batch.cli.app import app, main

__all__ = ["app", "main"]
