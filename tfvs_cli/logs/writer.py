"""Write one tfvs MCAP log with bounded-interval flushing.

Durability
----------
MCAP keeps the messages of the chunk in progress in memory; a killed writer loses them. The
:class:`LogWriter` therefore closes the current chunk and hands it to the OS (``write(2)``,
no ``fsync``: a process kill, not a power cut, is the failure we guard against) whenever the
oldest unflushed message is older than ``flush_interval_s / 2``. The check runs on every write
*and* in a small daemon thread, so a message also reaches the file when the caller stops
writing (for example while it sleeps or hangs before being killed). Hence: **every message
written more than ``flush_interval_s`` ago is in the file**, whatever happens to the process
afterwards; what follows it is at worst a partial record, which :func:`tfvs_cli.logs.read_log`
skips. Chunks are also closed when they exceed ``chunk_size`` bytes. Data an owner holds back
to write in batches (:meth:`LogWriter.defer`, :meth:`LogWriter.hold`) count as written when
held: every flush writes them first.

Size: one class, the writer, whose message builders share its channel registry and its
flushing lock; splitting it would spread one invariant (flushed by the interval) over files.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import functools
import os
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from . import codec, foxglove, records
from .topics import FORMAT_VERSION, KINDS, PROFILE, TFVS_METADATA

#: Chunk compression: the name of foxglove-sdk's ``MCAPCompression`` member, or None.
_COMPRESSION = {"zstd": "Zstd", "lz4": "Lz4", "none": None, None: None}
#: zstd level of the chunks. Measured on a run log's messages (1.1 MB, 300 frames): level 1
#: compresses in 5.3 ms to 443 kB, the library default (3) in 11.6 ms to 457 kB.
ZSTD_LEVEL = 1

# Writers still open at interpreter exit are closed, so a script that forgets close() still
# leaves a complete, indexed file.
_OPEN_WRITERS: weakref.WeakSet[LogWriter] = weakref.WeakSet()


@atexit.register
def _close_open_writers() -> None:  # pragma: no cover - runs at interpreter exit
    for w in list(_OPEN_WRITERS):
        try:
            w.close()
        except Exception:  # noqa: BLE001 - best effort at exit, never mask the exit status
            pass


class LogWriter:
    """Writer of one tfvs MCAP log file (a context manager).

    Parameters
    ----------
    path : str or os.PathLike
        Output file, overwritten.
    kind : {"dataset", "run"}
        Stored in the ``tfvs`` metadata record.
    profile : str
        MCAP header profile; the reader only accepts ``"tfvs"``.
    format_version : int
        Stored in the ``tfvs`` metadata record.
    flush_interval_s : float
        Upper bound on how long a written message may stay only in memory (see the module
        docstring). ``0`` flushes after every message (one chunk per message: for tests).
    compression : {"zstd", "lz4", "none", None}
        Chunk compression.
    chunk_size : int
        Chunks are also closed once they hold this many (uncompressed) bytes.
    nonfinite : {"null", "raise"}
        NaN/inf in JSON payloads are written as ``null`` (read back as ``None``), or raise
        ``ValueError``.
    background_flush : bool
        Run the flusher thread (default). Without it, flushing only happens inside write calls.
    live : tfvs_cli.logs.live.LiveServer, optional
        Also serve every channel and message over the Foxglove WebSocket protocol
        (:mod:`tfvs_cli.logs.live`); each message goes to the file first. The caller owns
        and closes it. None (default): no extra work per message.

    Notes
    -----
    Thread-safe: every write holds one (re-entrant) lock. Not shared across ``fork``: in a
    child process writes raise and ``close`` leaves the parent's file untouched. Library code
    installs no signal handlers: to close cleanly on SIGTERM, the application should turn it
    into an exception (e.g. ``signal.signal(SIGTERM, lambda *_: sys.exit(143))``) so that
    ``with LogWriter(...)`` exits normally; SIGINT already raises ``KeyboardInterrupt``.

    All times are integer nanoseconds and become both ``log_time`` and ``publish_time``; the
    protobuf ``timestamp`` fields carry the same value.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        kind: str,
        profile: str = PROFILE,
        format_version: int = FORMAT_VERSION,
        flush_interval_s: float = 0.5,
        compression: str | None = "zstd",
        chunk_size: int = 1024 * 1024,
        nonfinite: str = "null",
        background_flush: bool = True,
        live=None,
    ):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
        if not flush_interval_s >= 0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
        if nonfinite not in ("null", "raise"):
            raise ValueError(f"nonfinite must be 'null' or 'raise', got {nonfinite!r}")
        self.path = os.fspath(path)
        self.kind = kind
        self.flush_interval_s = float(flush_interval_s)
        self._nonfinite = nonfinite
        self._live = live
        # flush at half the interval: the margin absorbs thread wake-up and compression time
        self._flush_after = self.flush_interval_s / 2
        self._cond = threading.Condition(threading.RLock())
        self._closed = True  # until the header is written
        self._pending_since: float | None = None
        self._channels: dict[str, tuple[object, str, str]] = {}  # topic -> (channel, schema, enc.)
        self._metadata_names: set[str] = set()
        self._drains: list[Callable[[], None]] = []
        self.n_messages = 0
        self.n_flushes = 0
        # a forked child shares the file descriptor: it must never write into the parent's file
        self._pid = os.getpid()
        self._file = _OwnFile(self.path, self._pid)
        try:
            # foxglove-sdk's MCAP writer (Rust), imported here: `tfvs --help` does not wait
            # for it. One context per writer: its channels reach this file only. The writer
            # keeps the chunk in memory and writes through _OwnFile when a chunk closes.
            import foxglove as sdk
            from foxglove.mcap import MCAPCompression, MCAPWriteOptions

            self._sdk = sdk
            comp = _COMPRESSION[compression]
            self._context = sdk.Context()
            self._mcap = sdk.open_mcap(self._file, context=self._context, writer_options=(
                MCAPWriteOptions(
                    compression=None if comp is None else getattr(MCAPCompression, comp),
                    profile=profile,
                    chunk_size=int(chunk_size), compression_level=ZSTD_LEVEL,
                    compression_threads=0,  # 2 cores: the loop keeps one, studies both
                    # data-section CRC: the reader then detects damage in metadata too
                    calculate_chunk_crcs=True, calculate_data_section_crc=True)))
            self._mcap.write_metadata(
                TFVS_METADATA, {"format_version": str(int(format_version)), "kind": kind}
            )
            self._metadata_names.add(TFVS_METADATA)
            # the header and format record must survive even an immediate kill
            self._mcap.flush()
        except BaseException:
            self._file.close()
            raise
        self._closed = False
        self._thread = None
        if background_flush and self.flush_interval_s > 0:
            self._thread = threading.Thread(
                target=_flusher_loop, args=(weakref.ref(self),), name="tfvs-log-flush",
                daemon=True,
            )
            self._thread.start()
        _OPEN_WRITERS.add(self)

    # ---------------------------------------------------------------------------- lifecycle

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    def close(self) -> None:
        """Write the summary and footer and close the file. Idempotent."""
        if os.getpid() != self._pid:
            # forked child: leave the parent's file alone (no flush, no footer), and don't
            # take the lock, which the fork may have copied in the held state
            self._closed = True
            return
        with self._cond:
            if self._closed:
                return
            try:
                self._drain()  # deferred data first, while writes are still allowed
            finally:
                self._closed = True
                self._cond.notify_all()
            try:
                self._sdk_call(self._mcap.close)
            finally:
                self._file.close()
                _OPEN_WRITERS.discard(self)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def __del__(self):
        # an abandoned writer still ends with a footer (best effort; close() is the API)
        if not getattr(self, "_closed", True):
            try:
                self.close()
            except Exception:  # noqa: BLE001 - never raise from a finalizer
                pass

    def flush(self) -> None:
        """Close the chunk in progress and hand everything written so far to the OS."""
        with self._open_locked():
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._drain()
        self._sdk_call(self._mcap.flush)
        self._pending_since = None
        self.n_flushes += 1

    def _sdk_call(self, call) -> None:
        """``call()`` of the SDK writer; its error after a failed write of the file is that
        write's ``OSError`` (the SDK's own names no cause)."""
        try:
            call()
        except RuntimeError:
            if self._file.error is not None:
                raise self._file.error from None
            raise

    def defer(self, drain: Callable[[], None]) -> None:
        """Register ``drain``, which writes what its owner holds back (a run's frames, encoded
        in batches: :class:`tfvs_cli.pipeline.runlog.FrameLog`). It runs with the lock held
        before every flush and at :meth:`close`, and its owner calls :meth:`hold` when it
        starts holding something back: deferred data then obey the bound of the module
        docstring as written messages do."""
        with self._open_locked():
            self._drains.append(drain)

    def hold(self) -> None:
        """Arm the flush deadline for deferred data, as the first unflushed message does."""
        with self._cond:
            if self._pending_since is None and not self._closed:
                self._pending_since = time.monotonic()
                self._cond.notify_all()

    def _drain(self) -> None:
        for drain in self._drains:
            drain()

    @contextlib.contextmanager
    def _open_locked(self):
        """Hold the lock of an open writer owned by this process."""
        if os.getpid() != self._pid:  # checked before locking: a fork may copy a held lock
            raise RuntimeError(f"LogWriter for {self.path} belongs to process {self._pid}")
        with self._cond:
            if self._closed:
                raise ValueError(f"LogWriter for {self.path} is closed")
            yield

    # ---------------------------------------------------------------------------- low level

    def _channel(self, topic: str, schema_name: str, encoding: str, schema_data):
        """The SDK channel of ``topic``, registering schema and channel on first use."""
        ch = self._channels.get(topic)
        if ch is not None:
            if ch[1] != schema_name or ch[2] != encoding:
                raise ValueError(
                    f"topic {topic!r} already carries {ch[1]} ({ch[2]}), "
                    f"not {schema_name} ({encoding})"
                )
            return ch[0]
        if not isinstance(topic, str) or not topic:
            raise ValueError(f"topic must be a non-empty str, got {topic!r}")
        schema_encoding = "protobuf" if encoding == "protobuf" else "jsonschema"
        data = schema_data()
        sdk = self._sdk
        channel = sdk.Channel(topic, message_encoding=encoding, context=self._context,
                              schema=sdk.Schema(name=schema_name, encoding=schema_encoding,
                                                data=data))
        self._channels[topic] = (channel, schema_name, encoding)
        if self._live is not None:
            self._live.add_channel(channel.id(), topic, encoding, schema_name, schema_encoding,
                                   data)
        return channel

    def _add(self, channel, data: bytes, t_ns: int) -> None:
        channel.log(data, log_time=t_ns)  # publish time = log time
        if self._file.error is not None:  # the SDK logs a failed write and goes on: we stop
            raise self._file.error
        self.n_messages += 1
        if self._live is not None:
            self._live.log(channel.id(), data, t_ns)
        now = time.monotonic()
        if self._pending_since is None:
            self._pending_since = now
            self._cond.notify_all()  # wake the flusher to arm its deadline
        if now - self._pending_since >= self._flush_after:
            self._flush_locked()

    def write_protobuf(self, topic: str, message, log_time_ns: int) -> None:
        """Write any protobuf message (schema = its full name, registered on first use)."""
        t_ns = codec.check_time_ns(log_time_ns)
        data = message.SerializeToString()
        cls = type(message)
        self._write(topic, cls.DESCRIPTOR.full_name, "protobuf",
                    lambda: codec.file_descriptor_set(cls), data, t_ns)

    # ---------------------------------------------------------------------------- metadata

    def write_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record (flushed at once).

        Parameters
        ----------
        name : str
            Unique per file; ``"tfvs"`` is reserved.
        data : dict of str to str
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"metadata name must be a non-empty str, got {name!r}")
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise TypeError(f"metadata {name!r}: keys and values must be str (bad keys: {bad})")
        with self._open_locked():
            if name in self._metadata_names:
                raise ValueError(f"metadata {name!r} was already written to {self.path}")
            self._mcap.write_metadata(name, dict(data))
            self._metadata_names.add(name)
            self._flush_locked()

    # ---------------------------------------------------------------------------- JSON

    def write_json(
        self,
        topic: str,
        schema_name: str,
        payload: Mapping[str, Any],
        log_time_ns: int,
        *,
        schema: Mapping[str, Any] | None = None,
    ) -> None:
        """Write a JSON message (prefer :meth:`write_record`, whose schema is generated).

        Parameters
        ----------
        topic : str
        schema_name : str
            Schema title, e.g. ``"tfvs.Twist"``; fixed per topic.
        payload : dict
            May hold numpy arrays and scalars (written as nested lists / numbers, floats
            bit-exact). NaN/inf follow the writer's ``nonfinite`` policy.
        log_time_ns : int
        schema : dict, optional
            JSON schema used when the schema is first registered; default: any object titled
            ``schema_name``.
        """
        t_ns = codec.check_time_ns(log_time_ns)
        data = codec.encode_json(payload, nonfinite=self._nonfinite)
        if schema is None:
            schema_bytes = lambda: codec.json_schema(schema_name)  # noqa: E731
        else:
            schema_bytes = lambda: codec.encode_json(schema)  # noqa: E731
        self._write(topic, schema_name, "json", schema_bytes, data, t_ns)

    def write_record(self, topic: str, record, log_time_ns: int) -> None:
        """Write a typed record of :mod:`tfvs_cli.logs.records` as JSON; its channel's schema
        is the one generated from the record's class (:func:`~tfvs_cli.logs.records.json_schema`).

        Parameters
        ----------
        topic : str
        record : dataclass instance of tfvs_cli.logs.records
            ``None`` fields are omitted, arrays of more than one dimension written flat
            (row-major), NaN/inf follow the writer's ``nonfinite`` policy.
        log_time_ns : int
        """
        cls = type(record)
        data = codec.encode_json(records.payload(record), nonfinite=self._nonfinite)
        self._write(topic, records.schema_name(cls), "json", lambda: _record_schema(cls),
                    data, codec.check_time_ns(log_time_ns))

    def write_many(self, messages: Iterable[tuple[str, type, Any, int]]) -> None:
        """Write ``(topic, cls, message, log_time_ns)`` messages in order, under one lock:
        ``cls`` a record class of :mod:`tfvs_cli.logs.records` and ``message`` the payload
        of one of its records (as :meth:`write_record` writes it), or ``cls`` a protobuf message
        class and ``message`` its serialized bytes (as :meth:`write_protobuf` writes it). The
        per-frame path of a run log, which writes a batch of frames at a time."""
        if os.getpid() != self._pid:
            raise RuntimeError(f"LogWriter for {self.path} belongs to process {self._pid}")
        with self._cond:
            if self._closed:
                raise ValueError(f"LogWriter for {self.path} is closed")
            for topic, cls, message, t_ns in messages:
                kind = _KINDS.get(cls) or _kind(cls)
                if kind[1] == "json":
                    message = codec.encode_json(message, nonfinite=self._nonfinite)
                channel = self._channel(topic, kind[0], kind[1], kind[2])
                self._add(channel, bytes(message), codec.check_time_ns(t_ns))

    def _write(self, topic: str, schema_name: str, encoding: str, schema_data, data: bytes,
               t_ns: int) -> None:
        """The one place every message goes through: channel lookup or registration, then the
        message (so a tee to another sink, e.g. a live server, hooks in here)."""
        if os.getpid() != self._pid:  # as _open_locked, without a generator per message
            raise RuntimeError(f"LogWriter for {self.path} belongs to process {self._pid}")
        with self._cond:
            if self._closed:
                raise ValueError(f"LogWriter for {self.path} is closed")
            self._add(self._channel(topic, schema_name, encoding, schema_data), data, t_ns)

    # ---------------------------------------------------------------------------- foxglove

    def write_raw_image(self, topic: str, frame_id: str, image, t_ns: int) -> None:
        """Write a ``foxglove.RawImage``: (H, W) mono8, (H, W, 3) rgb8 or (H, W) uint16 mono16."""
        self.write_protobuf(topic, foxglove.raw_image(frame_id, image, t_ns), t_ns)

    def write_compressed_image(
        self, topic: str, frame_id: str, data: bytes, t_ns: int, fmt: str = "jpeg"
    ) -> None:
        """Write a ``foxglove.CompressedImage`` of encoded bytes (``fmt``: jpeg, png, ...)."""
        self.write_protobuf(topic, foxglove.compressed_image(frame_id, data, t_ns, fmt), t_ns)

    def write_camera_calibration(
        self, topic: str, frame_id: str, K, width: int, height: int, t_ns: int, D=None
    ) -> None:
        """Write a ``foxglove.CameraCalibration`` (``plumb_bob``, ``P = K [I | 0]``)."""
        msg = foxglove.camera_calibration(frame_id, K, width, height, t_ns, D)
        self.write_protobuf(topic, msg, t_ns)

    def write_frame_transform(self, topic: str, parent: str, child: str, T, t_ns: int) -> None:
        """Write ``parent_T_child`` (4, 4) as a ``foxglove.FrameTransforms`` of one transform.

        ``FrameTransforms`` (not ``FrameTransform``) so one topic can mix single and batched
        writes (:meth:`write_frame_transforms`).
        """
        self.write_frame_transforms(topic, [(parent, child, T)], t_ns)

    def write_frame_transforms(
        self, topic: str, transforms: Iterable[tuple[str, str, Any]], t_ns: int
    ) -> None:
        """Write ``[(parent, child, parent_T_child), ...]`` as one ``foxglove.FrameTransforms``
        (each transform checked; a run log's frames encode theirs directly:
        :func:`~tfvs_cli.logs.foxglove.encode_frame_transforms`)."""
        self.write_protobuf(topic, foxglove.frame_transforms(transforms, t_ns), t_ns)

    def write_image_annotations(
        self,
        topic: str,
        points_uv,
        t_ns: int,
        *,
        labels: Sequence[str] | None = None,
        color=(1.0, 0.0, 0.0, 1.0),
        thickness: float = foxglove.POINT_SIZE_PX,
    ) -> None:
        """Write pixels (N, 2) as ``foxglove.ImageAnnotations`` (POINTS + optional labels).

        Pixels use the project's convention (top-left pixel centre at 0); they are shifted by
        :data:`~tfvs_cli.logs.foxglove.FOXGLOVE_PIXEL_OFFSET` for Foxglove. NaN rows are skipped.
        """
        msg = foxglove.image_annotations(
            points_uv, t_ns, labels=labels, color=color, thickness=thickness
        )
        self.write_protobuf(topic, msg, t_ns)

    def write_scene_points(
        self,
        topic: str,
        frame_id: str,
        points,
        t_ns: int,
        *,
        diameter: float = 0.01,
        color=(1.0, 0.5, 0.0, 1.0),
        entity_id: str = "points",
    ) -> None:
        """Write 3-D points (N, 3), m, as spheres in a ``foxglove.SceneUpdate``."""
        msg = foxglove.scene_points(
            frame_id, points, t_ns, diameter=diameter, color=color, entity_id=entity_id
        )
        self.write_protobuf(topic, msg, t_ns)


_KINDS: dict[type, tuple[str, str, Callable[[], bytes]]] = {}


def _kind(cls) -> tuple[str, str, Callable[[], bytes]]:
    """(schema name, message encoding, schema bytes) of a record or protobuf class."""
    if dataclasses.is_dataclass(cls):
        kind = (records.schema_name(cls), "json", lambda: _record_schema(cls))
    else:
        kind = (cls.DESCRIPTOR.full_name, "protobuf", lambda: codec.file_descriptor_set(cls))
    _KINDS[cls] = kind
    return kind


@functools.cache
def _record_schema(cls) -> bytes:
    """The encoded JSON schema of a record class, generated once per process (1.2 ms for
    :class:`~tfvs_cli.logs.records.ServoFrame`: a run log's header paid it every run)."""
    return codec.encode_json(records.json_schema(cls))


class _OwnFile:
    """The log file as the Rust writer sees it (``write``, ``seek``, ``flush``): writes from a
    forked child, for example the SDK writer's finalizer in a pool worker, are dropped, so
    they never reach the parent's file."""

    def __init__(self, path: str, pid: int):
        self._f = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._pid = pid
        self.error: OSError | None = None  # the first failed write (disk full, ...)

    def write(self, data) -> int:
        if os.getpid() != self._pid:
            return len(data)
        try:
            return self._f.write(data)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence) if os.getpid() == self._pid else 0

    def flush(self) -> None:
        if os.getpid() == self._pid:
            self._f.flush()

    def close(self) -> None:
        if os.getpid() == self._pid:
            self._f.close()


def _flusher_loop(ref: weakref.ref[LogWriter]) -> None:
    """Flush a writer whose oldest unflushed message reaches half the flush interval."""
    w = ref()
    if w is None:
        return
    cond = w._cond
    del w  # hold only the weak reference while waiting, so an abandoned writer can be freed
    with cond:
        while True:
            w = ref()
            if w is None or w._closed:
                return
            if w._pending_since is None:
                timeout = None
            else:
                timeout = w._pending_since + w._flush_after - time.monotonic()
                if timeout <= 0:
                    try:
                        w._flush_locked()
                    except Exception:  # noqa: BLE001 - e.g. disk full: the next write raises it
                        return
                    continue
            del w
            # a bounded wait lets the loop notice a writer that was garbage-collected
            cond.wait(timeout=5.0 if timeout is None else timeout)
