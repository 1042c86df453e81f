"""Shared CLI plumbing: exit codes, one-line errors, termination signals."""

from __future__ import annotations

import functools
import signal
import sys

import typer

from tfvs_cli.errors import BadInput

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def fail(message: str, code: int = EXIT_USAGE):
    """Print ``tfvs: error: message`` on stderr and exit with ``code``."""
    typer.echo(f"tfvs: error: {message}", err=True)
    raise typer.Exit(code)


def _sigterm(signum, frame):
    raise KeyboardInterrupt


def cli_errors(func):
    """Map bad input to exit code 2 with a one-line message; SIGTERM acts like Ctrl-C."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        signal.signal(signal.SIGTERM, _sigterm)
        try:
            return func(*args, **kwargs)
        except BadInput as exc:
            fail(str(exc))
        except FileNotFoundError as exc:
            fail(f"{exc.filename}: no such file")
        except IsADirectoryError as exc:
            fail(f"{exc.filename}: is a directory")

    return wrapper


def echo_err(message: str) -> None:
    """Human-readable progress and summaries go to stderr when stdout carries JSON."""
    print(message, file=sys.stderr)
