"""The ``tfvs`` command: record, generate-reference, servo, evaluate, plot, demo, list.

Importing this module is cheap (the standard library and :mod:`tfvs_cli.cli.common`):
Typer and the commands (numpy, OpenCV, DART, ...) are imported by :func:`build_app`, which
:func:`main` calls with SIGINT and SIGTERM deferred. So a Ctrl-C or SIGTERM at any moment
after the interpreter has started, imports and option parsing included, ends with exit code
130 and one line ``tfvs: interrupted``. ``from tfvs_cli.cli.app import app`` still gives the
Typer application (built on first use).
"""

from __future__ import annotations

import signal
import sys

from tfvs_cli.cli import common
from tfvs_cli.cli.common import EXIT_INTERRUPTED, exit_codes_epilog

HELP = "Trifocal-tensor-based 6-DOF visual servoing (Zhang, Chaumette & Chen, IJRR 2019)."
COMMANDS = ("record", "generate-reference", "servo", "evaluate", "plot", "demo", "list")

#: Imported first, one by one, by :func:`build_app` (the slow part of the start-up).
_HEAVY_IMPORTS = ("typer", "numpy", "pydantic", "tfvs_cli.config.scenario",
                  "tfvs_cli.pipeline.record", "tfvs_cli.cli.reference", "tfvs_cli.cli.servo")

_app = None


def build_app():
    """The Typer application, every command with the exit codes in its ``--help``."""
    import importlib

    # The imports take about a second; a deferred Ctrl-C is acted on between them.
    for name in _HEAVY_IMPORTS:
        importlib.import_module(name)
        common.check_interrupt()
    import typer
    import typer.core

    from tfvs_cli.cli import demo, evaluate, plot, record, reference, servo
    from tfvs_cli.cli.list import list_configs

    epilog = exit_codes_epilog(rich=typer.core.HAS_RICH)
    app = typer.Typer(
        name="tfvs",
        help=HELP,
        epilog=epilog,
        no_args_is_help=True,
        add_completion=True,  # --install-completion / --show-completion
        pretty_exceptions_enable=False,
    )

    @app.callback()
    def _before_any_command():
        # Start-up is over: Ctrl-C and SIGTERM raise KeyboardInterrupt again (and one that
        # came during the imports or the parsing is raised now).
        common.raise_interrupts()

    funcs = (record.record, reference.generate_reference, servo.servo, evaluate.evaluate,
             plot.plot, demo.demo, list_configs)
    for name, func in zip(COMMANDS, funcs, strict=True):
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
        except ValueError:  # not the main thread
            pass


def main(argv: list[str] | None = None) -> None:
    """Run ``tfvs``. A Ctrl-C or SIGTERM anywhere, imports and option parsing included,
    exits with :data:`~tfvs_cli.cli.common.EXIT_INTERRUPTED` (130) and one line
    ``tfvs: interrupted`` on stderr, never a traceback."""
    common.reset_interrupts()
    common.defer_interrupts()  # until the command starts (the app's callback)
    code = EXIT_INTERRUPTED
    try:
        try:
            application = __getattr__("app")  # the imports
            common.raise_interrupts()  # one that came during the imports is raised here
            common.defer_interrupts()  # and again while Typer parses the options
            application(args=argv, prog_name="tfvs")
            code = 0  # not reached: Typer exits
        except SystemExit as exc:
            # Typer turns a KeyboardInterrupt inside a command into a silent exit 130
            code = exc.code
        if code != EXIT_INTERRUPTED:
            common.raise_interrupts()  # one deferred until the end (--help, bad usage)
    except KeyboardInterrupt:
        code = EXIT_INTERRUPTED
    if code == EXIT_INTERRUPTED:
        _default_signals()
        common.report_interrupted()
    sys.exit(code)
