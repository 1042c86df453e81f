"""The ``tfvs`` command: record, generate-reference, servo, evaluate, demo.

Importing this module is cheap: Typer and the commands (numpy, OpenCV, DART, ...) are
imported by :func:`build_app`, which :func:`main` calls inside its interrupt handling, so a
Ctrl-C or SIGTERM at any moment, start-up included, ends with one line and exit code 130.
``from tfvs_cli.cli.app import app`` still gives the Typer application (built on first use).
"""

from __future__ import annotations

import signal
import sys

from tfvs_cli.cli import common
from tfvs_cli.cli.common import EXIT_INTERRUPTED, exit_codes_epilog

HELP = "Trifocal-tensor-based 6-DOF visual servoing (Zhang, Chaumette & Chen, IJRR 2019)."

_app = None


def build_app():
    """The Typer application, every command with the exit codes in its ``--help``."""
    import typer
    import typer.core

    from tfvs_cli.cli import demo, evaluate, record, reference, servo

    epilog = exit_codes_epilog(rich=typer.core.HAS_RICH)
    app = typer.Typer(
        name="tfvs",
        help=HELP,
        epilog=epilog,
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    for name, func in (("record", record.record),
                       ("generate-reference", reference.generate_reference),
                       ("servo", servo.servo),
                       ("evaluate", evaluate.evaluate),
                       ("demo", demo.demo)):
        app.command(name, epilog=epilog)(func)
    return app


def __getattr__(name: str):
    # ``app`` is built on first access (PEP 562), not at import.
    global _app
    if name == "app":
        if _app is None:
            _app = build_app()
        return _app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _default_signals() -> None:
    """After the first interrupt, a second Ctrl-C or SIGTERM ends the process at once
    (killed by the signal, no traceback)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            if signal.getsignal(sig) is not signal.SIG_IGN:
                signal.signal(sig, signal.SIG_DFL)
        except (ValueError, OSError):  # not the main thread
            pass


def main(argv: list[str] | None = None) -> None:
    """Run ``tfvs``. A Ctrl-C or SIGTERM anywhere, imports and option parsing included,
    exits with :data:`~tfvs_cli.cli.common.EXIT_INTERRUPTED` (130) and one line
    ``tfvs: interrupted`` on stderr, never a traceback."""
    common._interrupt_reported = False
    try:
        common.terminate_like_interrupt()
        try:
            __getattr__("app")(args=argv, prog_name="tfvs")
        except SystemExit as exc:
            # Typer turns a KeyboardInterrupt inside a command into a silent exit 130.
            if exc.code == EXIT_INTERRUPTED:
                _default_signals()
                common.report_interrupted()
            raise
    except KeyboardInterrupt:
        _default_signals()
        common.report_interrupted()
        sys.exit(EXIT_INTERRUPTED)
