"""Read tfvs MCAP logs, complete or truncated, and repair truncated ones.

A killed writer leaves a file without summary or footer, possibly ending in a partial record;
mcap's seeking reader then fails. This reader walks the records from the start instead and
checks that each record lies wholly inside the file before parsing it (mcap's stream reader
would hand back a silently shortened last message). It stops at the first *incomplete*
record: everything before it is returned and ``truncated`` is set.

Truncated is not damaged
------------------------
A cut-off file is a prefix of a good one, so every record wholly inside it is intact. A whole
record that fails a check is therefore damage, never truncation, and raises
:class:`~tfvs_cli.errors.LogFormatError` with ``"damaged: ..."`` in its message:

* a chunk whose decompressed records fail its ``uncompressed_crc`` (or will not decompress);
* an attachment failing its CRC;
* the data section failing the ``DataEnd`` CRC, when the writer stored one (mcap's Python
  writer only does with ``enable_data_crcs=True``): the one check that covers **metadata
  records**, which have no CRC of their own in MCAP;
* the summary section failing the footer's ``summary_crc``;
* a record that will not parse, or that runs past the end of a file ending in its closing
  magic (a length field was altered: a file cut at a random byte does not end in the magic);
* a data section that disagrees with its summary's statistics (message, chunk, metadata and
  attachment counts) or its chunk and metadata indexes (a record header was altered).

Without a data-section CRC nothing covers the *values* inside the header and metadata
records, nor the message index records (which only seeking readers use): a changed metadata
value of the same length reads back as written. A dataset's config is therefore also
guarded by its provenance ``config_hash`` (:func:`tfvs_cli.pipeline.record.load_dataset`).

Foreign MCAP files
------------------
``read_log(path, foreign=True)`` (and :func:`iter_log`) also read an MCAP of another recorder
(any header profile, no ``tfvs`` metadata record), with the same integrity checks; a tfvs log
of an older or invalid ``format_version`` is then read as such a foreign file
(``LogContents.tfvs`` False, ``note`` says why), a newer one is still refused. Used by
:mod:`tfvs_cli.pipeline.image_replay`, which needs only the Foxglove image and calibration
channels.

Decoded messages
----------------
* JSON channels: a ``dict`` (``null`` -> ``None``; the writer stores NaN/inf as ``null``).
* protobuf channels: the protobuf message object, e.g. a
  ``foxglove_schemas_protobuf.RawImage_pb2.RawImage``; convert with the helpers in
  :mod:`tfvs_cli.logs.foxglove` (``image_to_array``, ``transform_to_matrix``, ...) or with
  ``google.protobuf.json_format.MessageToDict``.
* any other encoding: the raw ``bytes``.

This module is over 400 lines because the record scanner, the decoders, :func:`read_log`,
:func:`iter_log` and :func:`repair_log` share the private scanner state (record offsets,
schemas, channels); splitting them would only turn those internals into a public interface.
"""

from __future__ import annotations

import importlib
import json
import os
import struct
import tempfile
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from io import BytesIO
from typing import Any

from google.protobuf import descriptor_pool, message_factory
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from tfvs_cli.errors import LogFormatError  # bad input: the file is not a readable tfvs log

from . import records
from .topics import FORMAT_VERSION, FRAME_PARTS, PROFILE, TFVS_METADATA, Topic

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])




@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a log.

    Attributes
    ----------
    topic, schema_name, schema_encoding, message_encoding : str
    n_messages : int
        Messages recovered from the file.
    view_of : str or None
        For a format-version-1 per-frame topic read from a version-2 log: the topic whose
        records it is a view of (:data:`~tfvs_cli.logs.topics.Topic.FRAME`).
    """

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    n_messages: int
    view_of: str | None = None


# --------------------------------------------------------------------------------------------
# record scanning


class _Stream(ReadDataStream):
    """mcap's record field reader, but a field cut short raises instead of coming back short."""

    def read(self, length: int) -> bytes:
        data = super().read(length) if length else b""
        if len(data) != length:
            raise ValueError(f"a field of {length} bytes runs past the end of its record")
        return data


class _Scanner:
    """Walk an MCAP file record by record, telling a cut-off file from a damaged one.

    A file cut short (a killed writer) is a prefix of a good file: every record wholly inside
    it is intact, so reading stops at the first *incomplete* record and ``truncated`` is set.
    A record that is wholly present but fails a check is damage and raises
    :class:`LogFormatError` (``"damaged: ..."``): a chunk whose decompressed records fail its
    ``uncompressed_crc``, an attachment failing its CRC, a data section failing the
    ``DataEnd`` CRC (when the writer stored one), a summary failing the footer's CRC, a
    malformed record, a record running past the end of a file that ends in the closing magic
    (a length field was altered: a file cut at a random byte does not end in it), a footer
    without a data end record before it, bytes after the closing magic, or a data section
    that disagrees with its summary's statistics and indexes (a record header was altered).

    After iteration: ``truncated`` (no footer + closing magic was reached), ``valid_bytes``
    (end of the last complete record), ``problem`` (why reading stopped, or ``None``).
    """

    def __init__(self, path):
        self.path = os.fspath(path)
        self.truncated = True
        self.valid_bytes = 0
        self.problem: str | None = None
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        # what the data section held, to compare with the summary
        self._chunks: dict[int, tuple] = {}  # offset -> length, times, compression, sizes
        self._metadata: dict[int, tuple[int, str]] = {}  # offset -> length, name
        self._attachments = 0
        self._counts: dict[int, int] = {}  # channel id -> messages
        # what the summary says
        self._stats: Statistics | None = None
        self._chunk_index: dict[int, tuple] = {}
        self._metadata_index: dict[int, tuple[int, str]] = {}

    def _fail(self, reason: str) -> LogFormatError:
        return LogFormatError(f"{self.path}: {reason}")

    def _damaged(self, what: str) -> LogFormatError:
        return self._fail(f"damaged: {what}")

    def records(self) -> Iterator[Any]:
        """Yield Header, Metadata, Schema, Channel, Message and Attachment records in order."""
        try:
            f = open(self.path, "rb")  # noqa: SIM115 - closed in finally, generator-safe
        except IsADirectoryError as exc:
            raise self._fail("is a directory, not an MCAP log") from exc
        try:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise self._fail("empty file (0 bytes), not an MCAP log")
            magic = f.read(len(MAGIC))
            if magic != MAGIC:
                if len(magic) < len(MAGIC) and MAGIC.startswith(magic):
                    raise self._fail(f"truncated MCAP file ({size} bytes): no header")
                raise self._fail("not an MCAP file (bad magic bytes)")
            pos = self.valid_bytes = len(MAGIC)
            data_crc = zlib.crc32(MAGIC)
            in_summary = False
            while True:
                head = f.read(9)
                if len(head) < 9:
                    self._stop_short(f, size, (
                        f"ends at byte {pos} without a footer"
                        if not head
                        else f"record header cut off at byte {pos}"
                    ))
                    return
                opcode, length = struct.unpack("<BQ", head)
                end = pos + 9 + length
                if end > size:
                    self._stop_short(f, size, (
                        f"record (opcode 0x{opcode:02x}) at byte {pos} cut off: "
                        f"{size - pos} of {9 + length} bytes present"
                    ))
                    return
                body = f.read(length)
                if self.header is None and opcode != Opcode.HEADER:
                    raise self._fail("no MCAP header record at the start of the file")
                try:
                    recs = self._parse(opcode, body, in_summary, pos)
                except LogFormatError:
                    raise
                except Exception as exc:  # noqa: BLE001 - a whole record that won't parse
                    raise self._damaged(
                        f"record (opcode 0x{opcode:02x}) at byte {pos} is malformed: {exc}"
                    ) from exc
                if opcode == Opcode.DATA_END and not in_summary:
                    stored = recs.pop().data_section_crc
                    if stored and stored != data_crc:
                        raise self._damaged(
                            f"the data section fails its CRC (stored 0x{stored:08x}, "
                            f"computed 0x{data_crc:08x}): a record before byte {pos} was "
                            f"altered"
                        )
                    in_summary = True  # the summary repeats schemas/channels: don't yield
                elif not in_summary:
                    data_crc = zlib.crc32(body, zlib.crc32(head, data_crc))
                pos = self.valid_bytes = end
                if opcode == Opcode.FOOTER:
                    if not in_summary:
                        raise self._damaged(f"the footer at byte {end - 9 - length} follows no "
                                            f"data end record")
                    self._check_summary(f, recs[0], pos - 9 - length)
                    self._check_counts()
                    yield from recs
                    rest = f.read(len(MAGIC) + 1)
                    if rest == MAGIC:
                        self.truncated = False
                        self.valid_bytes = pos + len(MAGIC)
                    elif len(rest) < len(MAGIC) and MAGIC.startswith(rest):
                        self.problem = f"footer at byte {pos} not followed by the closing magic"
                    elif rest[: len(MAGIC)] == MAGIC:
                        raise self._damaged(
                            f"{size - pos - len(MAGIC)} bytes follow the closing magic at "
                            f"byte {pos}"
                        )
                    else:
                        raise self._damaged(f"the closing magic at byte {pos} is altered")
                    return
                yield from recs
        finally:
            f.close()

    def _stop_short(self, f, size: int, problem: str) -> None:
        """Stop at an incomplete record: truncation, unless the file ends in the closing magic
        (a file cut at a random byte does not, but a file whose record length or footer was
        altered does)."""
        if size >= 2 * len(MAGIC) + 9:
            f.seek(size - len(MAGIC))
            if f.read(len(MAGIC)) == MAGIC:
                raise self._damaged(
                    f"{problem}, yet the file ends in the closing magic of a complete file: a "
                    f"record header or the footer was altered"
                )
        self.problem = problem

    def _check_summary(self, f, footer: Footer, at: int) -> None:
        """The footer's CRC of the summary section (and of the footer's own fields)."""
        if not footer.summary_crc:
            return
        start = footer.summary_start or at
        if not 0 < start <= at:
            raise self._damaged(f"the footer at byte {at} points to a summary at byte {start}")
        here = f.tell()
        f.seek(start)
        crc = zlib.crc32(f.read(at + 9 + 16 - start))
        f.seek(here)
        if crc != footer.summary_crc:
            raise self._damaged(
                f"the summary section at bytes {start}-{at} fails its CRC (stored "
                f"0x{footer.summary_crc:08x}, computed 0x{crc:08x})"
            )

    def _check_counts(self) -> None:
        """The data section read must be the one the (CRC-checked) summary describes."""
        found = []
        st = self._stats
        if st is not None:
            n_msg = sum(self._counts.values())
            pairs = [
                ("messages", n_msg, st.message_count),
                ("chunks", len(self._chunks), st.chunk_count),
                ("metadata records", len(self._metadata), st.metadata_count),
                ("attachments", self._attachments, st.attachment_count),
            ]
            found += [f"{n} {what} where its summary counts {m}" for what, n, m in pairs if n != m]
            per_channel = {k: v for k, v in st.channel_message_counts.items() if v}
            if not found and per_channel and per_channel != self._counts:
                found.append("other message counts per channel than its summary")
        if self._chunk_index and self._chunk_index != self._chunks:
            found.append("other chunks (offsets, lengths, times or sizes) than its chunk index")
        if self._metadata_index and self._metadata_index != self._metadata:
            found.append("other metadata records (offsets, lengths, names) than its metadata "
                         "index")
        if found:
            raise self._damaged(
                f"the data section holds {'; '.join(found)}: a record header was altered"
            )

    def _parse(self, opcode: int, body: bytes, in_summary: bool, pos: int) -> list:
        stream = _Stream(BytesIO(body))
        if opcode == Opcode.HEADER:
            if self.header is not None:
                raise ValueError("second header record")
            self.header = Header.read(stream)
            return [self.header]
        if opcode == Opcode.FOOTER:
            return [Footer.read(stream)]
        if opcode == Opcode.DATA_END:
            return [DataEnd.read(stream)]
        if in_summary:
            if opcode == Opcode.STATISTICS:
                self._stats = Statistics.read(stream)
            elif opcode == Opcode.CHUNK_INDEX:
                ci = ChunkIndex.read(stream)
                self._chunk_index[ci.chunk_start_offset] = (
                    ci.chunk_length, ci.message_start_time, ci.message_end_time,
                    ci.compression, ci.compressed_size, ci.uncompressed_size)
            elif opcode == Opcode.METADATA_INDEX:
                mi = MetadataIndex.read(stream)
                self._metadata_index[mi.offset] = (mi.length, mi.name)
            return []
        if opcode == Opcode.METADATA:
            md = Metadata.read(stream)
            self._metadata[pos] = (9 + len(body), md.name)
            return [md]
        if opcode == Opcode.ATTACHMENT:
            stored = struct.unpack("<I", body[-4:])[0]
            if stored and zlib.crc32(body[:-4]) != stored:
                raise self._damaged(f"attachment at byte {pos} fails its CRC")
            self._attachments += 1
            return [Attachment.read(stream)]
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            inner = [_read_simple(opcode, stream, len(body))]
        elif opcode == Opcode.CHUNK:
            chunk = Chunk.read(stream)
            if stream.count != len(body):
                raise ValueError(f"{len(body) - stream.count} bytes after the chunk's records")
            self._chunks[pos] = (9 + len(body), chunk.message_start_time,
                                 chunk.message_end_time, chunk.compression, len(chunk.data),
                                 chunk.uncompressed_size)
            inner = self._chunk_records(chunk, pos)
        else:
            return []  # message indexes, unknown records
        out = []
        for r in inner:
            if isinstance(r, Schema):
                if r.id in self.schemas:
                    continue  # repeated schema record
                self.schemas[r.id] = r
            elif isinstance(r, Channel):
                if r.id in self.channels:
                    continue
                if r.schema_id != 0 and r.schema_id not in self.schemas:
                    raise ValueError(f"channel {r.topic!r} refers to unknown schema {r.schema_id}")
                self.channels[r.id] = r
            elif isinstance(r, Message):
                if r.channel_id not in self.channels:
                    raise ValueError(f"message refers to unknown channel {r.channel_id}")
                self._counts[r.channel_id] = self._counts.get(r.channel_id, 0) + 1
            out.append(r)
        return out

    def _chunk_records(self, chunk: Chunk, pos: int) -> list:
        """The records of a chunk, after checking its decompressed bytes against its CRC."""
        if chunk.compression not in ("", "zstd", "lz4"):
            raise self._damaged(
                f"chunk at byte {pos} names an unknown compression {chunk.compression!r}"
            )
        try:
            stream, n = get_chunk_data_stream(chunk, validate_crc=False)
            data = stream.read(n)
        except UnsupportedCompressionError as exc:
            raise self._fail(f"chunk at byte {pos}: {exc} (install its Python package)") from exc
        except Exception as exc:  # noqa: BLE001 - zstd/lz4 errors on altered data
            raise self._damaged(
                f"chunk at byte {pos} cannot be decompressed ({chunk.compression}: {exc})"
            ) from exc
        crc = zlib.crc32(data)
        if chunk.uncompressed_crc and crc != chunk.uncompressed_crc:
            raise self._damaged(
                f"chunk at byte {pos} fails its CRC (stored 0x{chunk.uncompressed_crc:08x}, "
                f"computed 0x{crc:08x} over its {len(data)} decompressed bytes)"
            )
        if len(data) != chunk.uncompressed_size:
            raise self._damaged(
                f"chunk at byte {pos} holds {len(data)} bytes, not the "
                f"{chunk.uncompressed_size} it declares"
            )
        stream = _Stream(BytesIO(data))
        out = []
        while stream.count < n:
            if n - stream.count < 9:
                raise ValueError(f"record header cut off inside the chunk at byte {pos}")
            opcode, length = stream.read1(), stream.read8()
            end = stream.count + length
            if end > n:
                raise ValueError(f"record inside the chunk at byte {pos} runs past its end")
            if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                out.append(_read_simple(opcode, stream, length))
            if stream.count > end:
                raise ValueError(f"record inside the chunk at byte {pos} overruns its length")
            if end > stream.count:
                stream.read(end - stream.count)  # unknown record, or fields added later
        return out


def _read_simple(opcode: int, stream: ReadDataStream, length: int):
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    return Message.read(stream, length)


#: Oldest log format version this reader understands (versions start at 1).
MIN_FORMAT_VERSION = 1


def _check_tfvs_metadata(scan: _Scanner, md: Metadata, foreign: bool = False):
    """``(version, kind, note)`` of the ``tfvs`` metadata record.

    A version newer than :data:`FORMAT_VERSION` is always refused (the writer may have changed
    anything). An invalid or older version than :data:`MIN_FORMAT_VERSION` is refused too,
    unless ``foreign``: then the file is read as a foreign MCAP (its ``tfvs`` records are not
    to be trusted) and ``note`` says why.
    """
    data = md.metadata
    raw = data.get("format_version")
    try:
        version = int(raw)
    except (TypeError, ValueError) as exc:
        if foreign:
            return None, "", (f"tfvs metadata has no valid format_version ({raw!r}): read as "
                              f"a foreign MCAP, its tfvs records ignored")
        raise scan._fail(f"tfvs metadata has no valid format_version ({raw!r})") from exc
    if version > FORMAT_VERSION:
        raise scan._fail(
            f"written in tfvs log format_version {version}, newer than the supported "
            f"{FORMAT_VERSION}: upgrade tfvs to read it"
        )
    if version < MIN_FORMAT_VERSION:
        supported = (f"{MIN_FORMAT_VERSION}" if MIN_FORMAT_VERSION == FORMAT_VERSION
                     else f"{MIN_FORMAT_VERSION} to {FORMAT_VERSION}")
        if foreign:
            return version, data.get("kind", ""), (
                f"tfvs log format_version {version} is older than the supported {supported}: "
                f"read as a foreign MCAP, its tfvs records ignored")
        raise scan._fail(
            f"invalid tfvs log format_version {version}: older than the supported {supported} "
            f"(no tfvs release wrote it)"
        )
    return version, data.get("kind", ""), None


def _tfvs_records(scan: _Scanner, info: dict, foreign: bool = False) -> Iterator[Any]:
    """Scanner records, checked to be a tfvs log; fills ``info`` (profile, version, kind,
    ``tfvs``: a tfvs log of a supported version, ``note``).

    ``foreign``: any MCAP is accepted (another recorder's profile, no ``tfvs`` metadata, an
    old or invalid ``format_version``); only a tfvs log *newer* than this reader is refused.
    """
    seen_tfvs = False
    info.update(format_version=None, kind="", tfvs=False, note=None)
    for rec in scan.records():
        if isinstance(rec, Header):
            if rec.profile != PROFILE and not foreign:
                raise scan._fail(
                    f"not a tfvs log: MCAP profile is {rec.profile!r}, expected {PROFILE!r}"
                )
            info["profile"], info["library"] = rec.profile, rec.library
        elif isinstance(rec, Metadata) and rec.name == TFVS_METADATA and not seen_tfvs:
            version, kind, note = _check_tfvs_metadata(scan, rec, foreign)
            info.update(format_version=version, kind=kind, note=note, tfvs=note is None)
            seen_tfvs = True
        elif isinstance(rec, Message) and not seen_tfvs and not foreign:
            raise scan._fail("not a tfvs log: no 'tfvs' metadata record before the messages")
        yield rec
    if not seen_tfvs and not foreign:
        if scan.truncated:
            raise scan._fail(
                f"truncated at byte {scan.valid_bytes} before its 'tfvs' metadata record"
            )
        raise scan._fail("not a tfvs log: no 'tfvs' metadata record")


# --------------------------------------------------------------------------------------------
# decoding


def _protobuf_class(schema: Schema):
    """Message class for a protobuf schema: the installed Foxglove class, else built from data."""
    name = schema.name
    if name.startswith("foxglove.") and name.count(".") == 1:
        short = name.split(".", 1)[1]
        try:
            mod = importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2")
            return getattr(mod, short)
        except (ImportError, AttributeError):
            pass  # not in the installed version: fall back to the file's own descriptors
    fds = FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    by_name = {fd.name: fd for fd in fds.file}
    added: set[str] = set()

    def add(fd):
        added.add(fd.name)
        for dep in fd.dependency:
            if dep in by_name and dep not in added:
                add(by_name[dep])
        pool.Add(fd)

    for fd in fds.file:
        if fd.name not in added:
            add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


class _Decoders:
    def __init__(self, path: str, schemas: dict[int, Schema], channels: dict[int, Channel]):
        self.path = path
        self.schemas = schemas
        self.channels = channels
        self._cache: dict[int, Any] = {}

    def decoder(self, channel_id: int):
        dec = self._cache.get(channel_id)
        if dec is None:
            dec = self._cache[channel_id] = self._make(self.channels[channel_id])
        return dec

    def _make(self, ch: Channel):
        schema = self.schemas.get(ch.schema_id)
        if ch.message_encoding == "json":
            return json.loads
        if ch.message_encoding == "protobuf" and schema is not None:
            try:
                cls = _protobuf_class(schema)
            except Exception as exc:  # noqa: BLE001 - bad descriptors in a foreign file
                raise LogFormatError(
                    f"{self.path}: cannot build protobuf type {schema.name!r} of {ch.topic!r}: "
                    f"{exc}"
                ) from exc
            return cls.FromString
        return bytes

    def decode(self, channel_id: int, data: bytes, log_time: int):
        try:
            return self.decoder(channel_id)(data)
        except (ValueError, DecodeError) as exc:  # JSONDecodeError is a ValueError
            if isinstance(exc, LogFormatError):
                raise
            topic = self.channels[channel_id].topic
            raise LogFormatError(
                f"{self.path}: cannot decode message on {topic!r} at {log_time} ns: {exc}"
            ) from exc


# --------------------------------------------------------------------------------------------
# format version 1 views of version 2 frame records

_PART_CLASSES = records.part_classes()


def _frame_views(frame) -> Iterator[tuple[str, Any]]:
    """``(v1 topic, v1-shaped message)`` of each part a decoded frame record holds."""
    if not isinstance(frame, dict):
        return
    for topic, part in FRAME_PARTS.items():
        msg = frame.get(part)
        if isinstance(msg, dict):
            view = records.unflatten(_PART_CLASSES[part], msg)
            if topic == Topic.FEATURES:
                view = {"k": frame.get("k"), **_unmeasured_as_nan(view)}
            yield topic, view


def _unmeasured_as_nan(view: dict) -> dict:
    """Features of a partial-visibility frame: the points not measured (``visible`` false)
    are logged as zeros (JSON has no NaN); the view gives them back as NaN, as the run had."""
    vis = view.get("visible")
    if not isinstance(vis, list) or all(v is True for v in vis):
        return view
    out = dict(view)
    for key in ("uv", "m"):
        rows = view.get(key)
        if isinstance(rows, list) and len(rows) == len(vis):
            out[key] = [r if v is True or not isinstance(r, list) else [float("nan")] * len(r)
                        for r, v in zip(rows, vis, strict=True)]
    return out


# --------------------------------------------------------------------------------------------
# public API


class LogContents:
    """What :func:`read_log` recovered from one file.

    Attributes
    ----------
    path : str
    profile : str
        MCAP header profile (``"tfvs"``).
    library : str
        MCAP header library string of the writer.
    format_version : int or None
        None for a foreign MCAP read with ``read_log(..., foreign=True)`` that has no valid
        ``tfvs`` record.
    kind : str
        ``"dataset"`` or ``"run"`` (``""`` for a foreign MCAP).
    tfvs : bool
        A tfvs log of a supported format version (always True unless ``foreign=True``).
    note : str or None
        With ``foreign=True``: why a file that looks like a tfvs log is read as a foreign one
        (an older or invalid ``format_version``).
    metadata : dict of str to dict of str to str
        Metadata records by name (the last one wins if a name repeats).
    channels : dict of str to ChannelInfo
        By topic, in order of first appearance.
    truncated : bool
        True when the file is cut short (no footer and closing magic: writer killed, copy
        cut off); every complete record before that point was still read. A damaged file
        raises instead (see the module docstring).
    valid_bytes : int
        End of the last complete record.
    problem : str or None
        Why reading stopped early, for messages to the user.
    """

    def __init__(self, scan: _Scanner, info: dict, metadata, messages, counts, loaded,
                 asked=None):
        self.path = scan.path
        self._asked = set() if asked is None else asked
        self.profile: str = info["profile"]
        self.library: str = info["library"]
        self.format_version: int | None = info["format_version"]
        self.kind: str = info["kind"]
        self.tfvs: bool = info["tfvs"]
        self.note: str | None = info["note"]
        self.metadata: dict[str, dict[str, str]] = metadata
        self.truncated: bool = scan.truncated
        self.valid_bytes: int = scan.valid_bytes
        self.problem: str | None = scan.problem
        self._decoders = _Decoders(scan.path, scan.schemas, scan.channels)
        self._messages: dict[str, list[tuple[int, int, bytes]]] = messages
        self._loaded = loaded
        self.channels: dict[str, ChannelInfo] = {}
        for cid, ch in scan.channels.items():
            sc = scan.schemas.get(ch.schema_id)
            prev = self.channels.get(ch.topic)
            self.channels[ch.topic] = ChannelInfo(
                topic=ch.topic,
                schema_name=sc.name if sc else "",
                schema_encoding=sc.encoding if sc else "",
                message_encoding=ch.message_encoding,
                n_messages=counts.get(cid, 0) + (prev.n_messages if prev else 0),
            )
        # version 2: the v1 per-frame topics, as views of the frame records
        self._views: dict[str, list[tuple[int, Any]]] = {}
        frames = [(t, cid, data) for t, cid, data in messages.get(Topic.FRAME, [])]
        for t, cid, data in sorted(frames, key=lambda r: r[0]):
            for topic, view in _frame_views(self._decoders.decode(cid, data, t)):
                self._views.setdefault(topic, []).append((t, view))
        for topic, rows in self._views.items():
            if topic in self.channels:  # a real channel of that name wins
                continue
            self.channels[topic] = ChannelInfo(
                topic=topic, schema_name=records.schema_name(_PART_CLASSES[FRAME_PARTS[topic]]),
                schema_encoding="jsonschema", message_encoding="json", n_messages=len(rows),
                view_of=Topic.FRAME)
        if loaded is not None and Topic.FRAME in loaded and Topic.FRAME not in self._asked:
            self._loaded = loaded - {Topic.FRAME}  # kept for the views only

    @property
    def topics(self) -> list[str]:
        """Topics in order of first appearance."""
        return list(self.channels)

    @property
    def n_messages(self) -> int:
        """Number of messages recovered, all topics."""
        return sum(c.n_messages for c in self.channels.values())

    def loaded(self, topic: str) -> bool:
        """Whether the payloads of ``topic`` were kept (``read_log(..., topics=...)``)."""
        return topic in self.channels and (self._loaded is None or topic in self._loaded)

    def messages(self, topic: str) -> list[tuple[int, Any]]:
        """Decoded messages of one topic as ``[(log_time_ns, message), ...]``, by log time.

        Raises
        ------
        KeyError
            The log has no such topic.
        ValueError
            The topic was left out by ``read_log(..., topics=...)``.
        LogFormatError
            A message cannot be decoded.
        """
        if topic not in self.channels:
            raise KeyError(f"{self.path} has no topic {topic!r}; topics: {self.topics}")
        if self._loaded is not None and topic not in self._loaded:
            raise ValueError(f"topic {topic!r} was not loaded (read_log(..., topics=...))")
        if self.channels[topic].view_of is not None:
            return list(self._views[topic])
        rows = sorted(self._messages.get(topic, []), key=lambda r: r[0])  # stable
        dec = self._decoders
        return [(t, dec.decode(cid, data, t)) for t, cid, data in rows]

    def __repr__(self) -> str:
        state = "truncated" if self.truncated else "complete"
        return (
            f"LogContents({self.path!r}, kind={self.kind!r}, {state}, "
            f"{self.n_messages} messages on {len(self.channels)} topics)"
        )


def read_log(path: str | os.PathLike, *, topics: Iterable[str] | None = None,
             foreign: bool = False) -> LogContents:
    """Read a tfvs log, complete or truncated.

    Parameters
    ----------
    path : str or os.PathLike
    topics : iterable of str, optional
        Keep the payloads of these topics only (saves memory on image-heavy runs); counts and
        channel information cover all topics.
    foreign : bool
        Also read an MCAP of another recorder (any profile, no ``tfvs`` metadata), or a tfvs
        log of an older or invalid ``format_version`` as if it were one (``LogContents.tfvs``
        is then False and ``note`` says why). The integrity checks are the same; a tfvs log
        *newer* than this reader is still refused.

    Returns
    -------
    LogContents

    Raises
    ------
    LogFormatError
        Empty file, not an MCAP file, a foreign MCAP (profile not ``"tfvs"`` or no ``tfvs``
        metadata), a newer ``format_version`` than this reader supports, or a damaged file
        (``"{path}: damaged: ..."``, e.g. a chunk failing its CRC; see the module docstring).
        With ``foreign=True`` only the newer version and the file checks apply.
    OSError
        The file cannot be opened (missing, permissions).
    """
    keep = asked = None if topics is None else set(topics)
    if keep is not None:
        keep = keep | {Topic.FRAME}  # small; its records also serve the v1 per-frame topics
    scan = _Scanner(path)
    info: dict = {}
    metadata: dict[str, dict[str, str]] = {}
    messages: dict[str, list[tuple[int, int, bytes]]] = {}
    counts: dict[int, int] = {}
    for rec in _tfvs_records(scan, info, foreign):
        if isinstance(rec, Message):
            counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
            topic = scan.channels[rec.channel_id].topic
            if keep is None or topic in keep:
                messages.setdefault(topic, []).append((rec.log_time, rec.channel_id, rec.data))
        elif isinstance(rec, Metadata):
            metadata[rec.name] = dict(rec.metadata)
    return LogContents(scan, info, metadata, messages, counts, keep, asked)


def iter_log(
    path: str | os.PathLike, *, topics: Iterable[str] | None = None, foreign: bool = False
) -> Iterator[tuple[str, int, Any]]:
    """Stream decoded messages as ``(topic, log_time_ns, message)`` in file order.

    Memory stays bounded by one chunk, for replays of long runs. Same checks and errors as
    :func:`read_log`; a truncated file simply ends early. Damage is raised where it is met:
    a chunk failing its CRC before any of its messages, the data-section and summary checks
    after the last message. ``foreign``: as in :func:`read_log`. A version-2 frame record is
    followed by its views on the version-1 per-frame topics (as in :func:`read_log`).
    """
    keep = None if topics is None else set(topics)
    scan = _Scanner(path)
    decoders = _Decoders(scan.path, scan.schemas, scan.channels)
    views = keep is None or not keep.isdisjoint(FRAME_PARTS)
    for rec in _tfvs_records(scan, {}, foreign):
        if isinstance(rec, Message):
            topic = scan.channels[rec.channel_id].topic
            if topic == Topic.FRAME and views:
                frame = decoders.decode(rec.channel_id, rec.data, rec.log_time)
                if keep is None or topic in keep:
                    yield topic, rec.log_time, frame
                for part, view in _frame_views(frame):
                    if keep is None or part in keep:
                        yield part, rec.log_time, view
            elif keep is None or topic in keep:
                yield topic, rec.log_time, decoders.decode(rec.channel_id, rec.data, rec.log_time)


def repair_log(src: str | os.PathLike, dst: str | os.PathLike) -> int:
    """Rewrite a (truncated) tfvs log as a complete, indexed MCAP file.

    Every complete record of ``src`` is copied in order (header, metadata, schemas, channels,
    messages with their times and sequence numbers, attachments), then a metadata record
    ``tfvs.repair`` tells where the source stopped. ``dst`` is written through a temporary
    file and renamed, so ``dst == src`` is allowed.

    Returns
    -------
    int
        Number of messages recovered.

    Raises
    ------
    LogFormatError
        ``src`` is not a readable tfvs log, or is damaged (see :func:`read_log`): only a
        file cut short is repaired, damage is never rewritten into a clean-looking file.
    """
    dst = os.fspath(dst)
    scan = _Scanner(src)
    info: dict = {}
    fd, tmp = tempfile.mkstemp(prefix=".repair-", suffix=".mcap", dir=os.path.dirname(dst) or ".")
    n = 0
    try:
        with os.fdopen(fd, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD, enable_data_crcs=True)
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for rec in _tfvs_records(scan, info):
                if isinstance(rec, Header):
                    w.start(profile=rec.profile, library=rec.library)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Schema):
                    schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    channel_ids[rec.id] = w.register_channel(
                        rec.topic,
                        rec.message_encoding,
                        schema_ids.get(rec.schema_id, 0),
                        dict(rec.metadata),
                    )
                elif isinstance(rec, Message):
                    w.add_message(
                        channel_ids[rec.channel_id],
                        log_time=rec.log_time,
                        data=rec.data,
                        publish_time=rec.publish_time,
                        sequence=rec.sequence,
                    )
                    n += 1
                elif isinstance(rec, Attachment):
                    w.add_attachment(
                        rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data
                    )
            w.add_metadata(
                "tfvs.repair",
                {
                    "source": os.path.basename(scan.path),
                    "source_truncated": str(scan.truncated).lower(),
                    "source_valid_bytes": str(scan.valid_bytes),
                    "source_problem": scan.problem or "",
                    "recovered_messages": str(n),
                },
            )
            w.finish()
        os.replace(tmp, dst)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return n
