"""The command line. Thin: parse arguments, call the library, print. Each stage's command is a
module here (`*_cmd`), `app` builds the typer app from them, `main` runs it."""

from endomd_batch.cli.main import main

__all__ = ["main"]
