"""The ``--live`` options of ``tfvs servo`` and ``tfvs record`` (one definition for both).

The live server (:mod:`tfvs_cli.logs.live`, foxglove-sdk) is imported only when ``--live``
is given, so a command without it pays nothing.
"""

from __future__ import annotations

import contextlib
from typing import Annotated

import typer

LIVE_PANEL = "Live view (Foxglove WebSocket)"

Live = Annotated[bool, typer.Option(
    "--live", rich_help_panel=LIVE_PANEL,
    help="Serve the log's channels over the Foxglove WebSocket protocol while the run goes "
         "(open the printed ws:// URL in Foxglove).")]
LiveHost = Annotated[str, typer.Option(
    rich_help_panel=LIVE_PANEL,
    help="Address to serve on. A non-loopback address also needs --live-allow-remote.")]
LivePort = Annotated[int, typer.Option(
    rich_help_panel=LIVE_PANEL, help="TCP port; 0 picks a free one.")]
LiveAllowRemote = Annotated[bool, typer.Option(
    "--live-allow-remote", rich_help_panel=LIVE_PANEL,
    help="Allow a --live-host that is not loopback (the server has no authentication).")]
LiveSpeed = Annotated[float, typer.Option(
    rich_help_panel=LIVE_PANEL,
    help="With --live, simulated seconds per wall-clock second (1: real time, so a viewer "
         "can follow); 0: as fast as possible.")]


def live_server(live: bool, host: str, port: int, allow_remote: bool, speed: float):
    """A context giving the started :class:`~tfvs_cli.logs.live.LiveServer`, or None without
    ``--live``; the server is stopped however the context ends. Prints the URL on stderr.

    Raises
    ------
    tfvs_cli.errors.ConfigError
        A bad ``--live-*`` option, or the port is in use (before any file is written).
    """
    if not live:
        return contextlib.nullcontext(None)
    from tfvs_cli.logs.live import LiveServer, check_host

    server = LiveServer(check_host(host, allow_remote=allow_remote), port, speed=speed)
    try:
        typer.echo(f"tfvs: live on {server.url} (Foxglove: Open connection > Foxglove "
                   "WebSocket)", err=True)
    except BaseException:
        server.close()
        raise
    return server
