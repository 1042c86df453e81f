"""Shared CLI plumbing: exit codes, one-line errors, termination signals.

Importing this module is cheap (the standard library and :mod:`tfvs_cli.errors`; Typer is
imported when an error is printed), so that :func:`tfvs_cli.cli.app.main` can set up the
interrupt handling before Typer and the commands are imported.
"""

from __future__ import annotations

import functools
import signal
import sys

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


def fail(message: str, code: int = EXIT_USAGE) -> None:
    """Print ``tfvs: error: message`` on stderr and exit with ``code``."""
    import typer

    typer.echo(f"tfvs: error: {message}", err=True)
    raise typer.Exit(code)


def report_interrupted(detail: str | None = None) -> None:
    """Print ``tfvs: interrupted[; detail]`` on stderr, once per run of ``main``."""
    global _interrupt_reported
    if not _interrupt_reported:
        _interrupt_reported = True
        print(INTERRUPTED_MESSAGE + (f"; {detail}" if detail else ""), file=sys.stderr,
              flush=True)


def interrupted(detail: str | None = None) -> None:
    """Report an interrupt (see :func:`report_interrupted`) and exit with 130."""
    import typer

    report_interrupted(detail)
    raise typer.Exit(EXIT_INTERRUPTED)


# --- termination signals ------------------------------------------------------------------
#
# While ``tfvs`` starts (imports, building the Typer app) SIGINT and SIGTERM only record that
# they came (:func:`defer_interrupts`): a KeyboardInterrupt raised in the middle of an import
# can surface where nobody catches it (a weakref callback of the import system prints
# "Exception ignored ... Traceback") or make CPython end by SIGINT after the exit code was
# chosen. Before a command runs, :func:`raise_interrupts` turns them back into
# KeyboardInterrupt (SIGTERM like Ctrl-C) and raises the one that came meanwhile.

_INTERRUPTS = (signal.SIGINT, signal.SIGTERM)
_pending_signal: int | None = None
_saved_handlers: dict = {}


def _sigterm(signum, frame):
    raise KeyboardInterrupt


def _defer(signum, frame):
    global _pending_signal
    if _pending_signal is None:
        _pending_signal = signum


def _set(sig, handler) -> bool:
    try:
        signal.signal(sig, handler)
    except ValueError:  # not the main thread: the handlers are the main thread's business
        return False
    return True


def reset_interrupts() -> None:
    """Forget a deferred signal and whether an interrupt was reported (a new ``main``)."""
    global _pending_signal, _interrupt_reported
    _pending_signal, _interrupt_reported = None, False


def defer_interrupts() -> None:
    """From here until :func:`raise_interrupts`, SIGINT and SIGTERM are recorded, not
    raised. A signal that the parent process set to be ignored stays ignored."""
    for sig in _INTERRUPTS:
        old = signal.getsignal(sig)
        if old is not signal.SIG_IGN and old is not _defer and _set(sig, _defer):
            _saved_handlers[sig] = old


def interrupt_pending() -> bool:
    """A SIGINT or SIGTERM came while they were deferred."""
    return _pending_signal is not None


def check_interrupt() -> None:
    """Raise :class:`KeyboardInterrupt` now if a SIGINT or SIGTERM came while deferred."""
    global _pending_signal
    if _pending_signal is not None:
        _pending_signal = None
        raise KeyboardInterrupt


def raise_interrupts() -> None:
    """SIGINT and SIGTERM raise :class:`KeyboardInterrupt` from here on, in the main thread;
    one that came while they were deferred is raised now. A signal that the parent process
    set to be ignored stays ignored."""
    sigint = _saved_handlers.pop(signal.SIGINT, None)
    if sigint is not None:
        _set(signal.SIGINT, sigint)
    _saved_handlers.pop(signal.SIGTERM, None)
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN:
        _set(signal.SIGTERM, _sigterm)
    check_interrupt()


def cli_errors(func):
    """Map bad input to exit code 2 with a one-line message; SIGTERM acts like Ctrl-C."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        raise_interrupts()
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
    """Human-readable progress and summaries go to stderr when stdout carries JSON.

    A message that starts with ``tfvs: interrupted`` is the interrupt report: ``main`` then
    adds no second one.
    """
    global _interrupt_reported
    if message.startswith(INTERRUPTED_MESSAGE):
        _interrupt_reported = True
    print(message, file=sys.stderr)
