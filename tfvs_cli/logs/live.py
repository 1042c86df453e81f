"""Serve a log's channels live over the Foxglove WebSocket protocol while it is written.

A :class:`LiveServer` handed to :class:`~tfvs_cli.logs.LogWriter` (``live=``) mirrors every
channel the writer registers (topic, message encoding, schema name, schema encoding, schema
bytes) and every message (the same bytes, ``log_time`` = the log's simulation time in ns) to
a foxglove-sdk WebSocket server, so that Foxglove shows the run as it happens with the panels
that open its MCAP log. The MCAP log stays the record: each message is written to the file
first, then offered to the server, which drops what no client subscribed to.

Channels are latched: when a client subscribes to a channel, the channel's latest message is
sent again, so that a viewer who connects mid-run still gets what was written once (the
camera calibration, the scene points, the desired view) and the current state of the rest.

Cost when off: no server is started, and the writer's only extra work per message is one
``is not None`` test.

The server has no authentication: anyone who can reach the port sees the run. So
:func:`check_host` refuses an address that is not loopback unless the caller opts in.
"""

from __future__ import annotations

import ipaddress
import threading
import time

from tfvs_cli.errors import ConfigError

#: Default address and port (the Foxglove app's default connection string).
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Seconds close() waits, when a viewer subscribed, for the SDK to send the last messages
#: and for the viewer to subscribe to a channel advertised at the end (the summary).
DRAIN_S = 1.0


def is_loopback(host: str) -> bool:
    """Whether ``host`` is ``localhost`` or a loopback IP literal (127.0.0.0/8, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def check_host(host: str, *, allow_remote: bool = False) -> str:
    """``host`` if it is loopback, or if ``allow_remote``; else ConfigError naming the option.

    Raises
    ------
    ConfigError
        ``--live-host: ...``: empty, or not loopback without ``allow_remote``.
    """
    if not isinstance(host, str) or not host.strip():
        raise ConfigError("--live-host: an empty address")
    if not allow_remote and not is_loopback(host):
        raise ConfigError(
            f"--live-host: {host} is not a loopback address; the live server has no "
            "authentication, so anyone who reaches it sees the run. Pass --live-allow-remote "
            "to serve on it anyway")
    return host


class LiveServer:
    """A foxglove-sdk WebSocket server mirroring one log writer's channels (a context manager).

    Parameters
    ----------
    host : str
        Address to bind (checked by :func:`check_host` in the CLI).
    port : int
        TCP port, 0 to 65535; 0 picks a free one (read it back from :attr:`port`).
    speed : float
        Pacing of :meth:`pace`: simulated seconds per wall-clock second (1 = real time);
        0 does not pace.
    name : str
        Server name shown by Foxglove.

    Raises
    ------
    ConfigError
        ``--live-port`` / ``--live-host``: the port is out of range or in use, or the address
        cannot be bound. Nothing has been served then, and no file has been opened.

    Notes
    -----
    The writer calls :meth:`add_channel` and :meth:`log` under its lock, from one thread at a
    time; the SDK sends from its own threads and never blocks the caller on a slow client.
    A client sees the latest message of a channel when it subscribes (sent to every client
    subscribed to it: see :meth:`_send_latest`), then every message logged after (the SDK
    itself keeps no history).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 speed: float = 1.0, name: str = "tfvs"):
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ConfigError(f"--live-port: must be an integer from 0 to 65535, got {port!r}")
        if not speed >= 0:  # also refuses NaN
            raise ConfigError(f"--live-speed: must be >= 0 (0: no pacing), got {speed!r}")
        import foxglove  # foxglove-sdk, only with --live

        self._foxglove = foxglove
        self.host = host
        self.speed = float(speed)
        # a context of its own: the channels stay off the SDK's global context and any other
        # server or MCAP sink of the process
        self._context = foxglove.Context()
        self._channels: dict[int, object] = {}  # log channel id -> foxglove.Channel
        self._by_fg_id: dict[int, object] = {}  # foxglove channel id -> foxglove.Channel
        # latest (bytes, log time) by foxglove channel id; the lock keeps a latched message
        # from being sent to a new client after a newer one
        self._latest: dict[int, tuple[bytes, int]] = {}
        self._lock = threading.Lock()
        self._wall0: float | None = None
        self._closed = False  # before the server starts: its listener reads it
        self._subscribed = False  # a viewer subscribed: close() lets the last messages go
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._context,
                                                 server_listener=_latch(self))
        except RuntimeError as exc:
            reason = str(exc).removeprefix("FoxgloveError: ")
            if "in use" in reason:
                raise ConfigError(f"--live-port: cannot serve on {host}:{port}: {reason}; "
                                  "choose another port, or 0 for a free one") from None
            raise ConfigError(f"--live-host: cannot serve on {host}:{port}: {reason}") from None
        self.port = int(self._server.port)

    @property
    def url(self) -> str:
        """``ws://host:port`` to open in Foxglove (IPv6 literals in brackets)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # ------------------------------------------------------------------------- writer hooks

    def add_channel(self, channel_id: int, topic: str, message_encoding: str, schema_name: str,
                    schema_encoding: str, schema_data: bytes) -> None:
        """Advertise a log channel (called by the writer when it registers one).

        Parameters
        ----------
        channel_id : int
            The channel's id in the log; :meth:`log` names the channel by it.
        topic, message_encoding, schema_name, schema_encoding : str
            As in the MCAP channel and schema records (``json``/``jsonschema`` or
            ``protobuf``/``protobuf``).
        schema_data : bytes
            The schema record's bytes (JSON schema text, or a protobuf FileDescriptorSet).
        """
        if self._closed:
            return
        fg = self._foxglove
        schema = fg.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema_data))
        ch = fg.Channel(topic, message_encoding=message_encoding, schema=schema,
                        context=self._context)
        with self._lock:
            self._channels[channel_id] = ch
            self._by_fg_id[ch.id()] = ch

    def log(self, channel_id: int, data: bytes, log_time_ns: int) -> None:
        """Send one message's bytes on a channel added by :meth:`add_channel`.

        ``log_time_ns`` becomes the WebSocket message's receive timestamp, so Foxglove's
        timeline shows simulation time, as for the MCAP file.
        """
        ch = self._channels.get(channel_id)
        if ch is not None and not self._closed:
            with self._lock:
                ch.log(data, log_time=log_time_ns)
                self._latest[ch.id()] = (data, log_time_ns)

    def _send_latest(self, fg_channel_id: int) -> None:
        """Send a channel's latest message again (on a new subscription).

        To every viewer subscribed to the channel: ``log(sink_id=...)`` takes the SDK's sink
        id, and its Python ``Client`` carries only the client id, which equals the sink id
        only while the process has no other sink (an MCAP writer of the SDK is one). A viewer
        subscribed earlier thus sees the latest message twice.
        """
        with self._lock:
            ch = self._by_fg_id.get(fg_channel_id)
            latest = self._latest.get(fg_channel_id)
            if ch is not None and latest is not None and not self._closed:
                ch.log(latest[0], log_time=latest[1])

    # ------------------------------------------------------------------------- pacing

    def pace(self, t_ns: int) -> None:
        """Sleep until ``t_ns`` of simulation time is due on the wall clock at :attr:`speed`.

        The first call sets the origin (simulation time 0 = that call's wall time, less
        ``t_ns``); a run slower than the pace is not slowed further. Called between frames,
        outside the writer's lock, so that the flush interval still holds while it sleeps.
        """
        if self.speed == 0 or self._closed:
            return
        now = time.monotonic()
        if self._wall0 is None:
            self._wall0 = now - t_ns * 1e-9 / self.speed
            return
        delay = self._wall0 + t_ns * 1e-9 / self.speed - now
        if delay > 0:
            time.sleep(delay)

    # ------------------------------------------------------------------------- lifecycle

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    def close(self) -> None:
        """Unadvertise the channels and stop the server. Idempotent."""
        if self._closed:
            return
        if self._subscribed:
            # the SDK sends from its own thread: give the run's last messages time to leave
            # before the channels are unadvertised. A channel first written at the end (the
            # summary) is advertised then: the viewer's subscription to it arrives during
            # this wait and is answered by the latch, so the latch stays on until it ends
            time.sleep(DRAIN_S)
        with self._lock:
            self._closed = True
        try:
            for ch in self._channels.values():
                ch.close()
        finally:
            self._channels.clear()
            self._by_fg_id.clear()
            self._latest.clear()
            self._server.stop()

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


def _latch(live: LiveServer):
    """A foxglove-sdk server listener: a new subscription has the channel's latest message sent
    again.

    A subclass of the SDK's ``ServerListener`` (built here, as the SDK is imported lazily), so
    that every other callback has the SDK's default.
    """
    from foxglove.websocket import ServerListener

    class _Latch(ServerListener):
        def on_subscribe(self, client, channel) -> None:
            live._subscribed = True
            try:
                live._send_latest(channel.id)
            except Exception:  # noqa: BLE001 - on the SDK's thread: a viewer never stops a run
                pass

    return _Latch()
