"""Shared CLI plumbing: exit codes, one-line errors, termination signals.

Importing this module is cheap (the standard library and :mod:`tfvs_cli.errors`; Typer is
imported when an error is printed), so that :func:`tfvs_cli.cli.app.main` can set up the
interrupt handling before Typer and the commands are imported.
"""

from __future__ import annotations

import functools
import signal
import sys
from typing import NoReturn

from tfvs_cli.errors import BadInput

#: Exit codes of every ``tfvs`` command (listed in each command's ``--help``).
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, also for SIGTERM

EXIT_CODES = {
    EXIT_OK: "success",
    EXIT_FAILED: "the run failed, a replay disagrees, or a study hit a bug",
    EXIT_USAGE: "bad usage or input (the message names the file and the key)",
    EXIT_INTERRUPTED: "interrupted by Ctrl-C or SIGTERM (tfvs evaluate resumes on a rerun)",
}


def exit_codes_epilog(rich: bool = True) -> str:
    """The exit codes for a ``--help`` epilog, one per line.

    Typer's rich help prints the epilog's lines as they are (square brackets would be read
    as markup: there are none); click's plain help rewraps a paragraph unless it starts
    with ``\\b``.
    """
    lines = "\n".join(f"{code:>3}  {meaning}" for code, meaning in EXIT_CODES.items())
    return f"Exit codes:\n{lines}" if rich else f"Exit codes:\n\n\b\n{lines}"


#: The line printed on stderr when a command is interrupted.
INTERRUPTED_MESSAGE = "tfvs: interrupted"

_interrupt_reported = False


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``tfvs: error: message`` on stderr and exit with ``code``."""
    import typer

    typer.echo(f"tfvs: error: {message}", err=True)
    raise typer.Exit(code)


def report_interrupted(detail: str | None = None) -> None:
    """Print ``tfvs: interrupted[; detail]`` on stderr, once per process."""
    global _interrupt_reported
    if not _interrupt_reported:
        _interrupt_reported = True
        print(INTERRUPTED_MESSAGE + (f"; {detail}" if detail else ""), file=sys.stderr,
              flush=True)


def interrupted(detail: str | None = None) -> NoReturn:
    """Report an interrupt (see :func:`report_interrupted`) and exit with 130."""
    import typer

    report_interrupted(detail)
    raise typer.Exit(EXIT_INTERRUPTED)


def _sigterm(signum, frame):
    raise KeyboardInterrupt


def terminate_like_interrupt() -> None:
    """Make SIGTERM raise :class:`KeyboardInterrupt`, like Ctrl-C, in the main thread.

    A SIGTERM that the parent process set to be ignored stays ignored.
    """
    import threading

    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN:
        signal.signal(signal.SIGTERM, _sigterm)


def cli_errors(func):
    """Map bad input to exit code 2 with a one-line message; SIGTERM acts like Ctrl-C."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        terminate_like_interrupt()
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
