"""tfvs_cli.logs layer (see docs/architecture.md): MCAP logs with Foxglove well-known schemas.

Write with :class:`LogWriter`, read with :func:`read_log` (or stream with :func:`iter_log`),
rewrite a truncated log with :func:`repair_log`.

Modules: :mod:`~tfvs_cli.logs.topics` (conventions: profile, topic, schema and frame names),
:mod:`~tfvs_cli.logs.codec` (log times, numpy -> JSON, protobuf schema bytes),
:mod:`~tfvs_cli.logs.records` (the typed JSON records and the schemas generated from them),
:mod:`~tfvs_cli.logs.foxglove` (Foxglove protobuf message builders and readers),
:mod:`~tfvs_cli.logs.writer` and :mod:`~tfvs_cli.logs.reader`.
"""

from .reader import ChannelInfo, LogContents, LogFormatError, iter_log, read_log, repair_log
from .topics import FORMAT_VERSION, FRAME_PARTS, PROFILE, Frame, SchemaName, Topic
from .writer import LogWriter

__all__ = [
    "FORMAT_VERSION",
    "FRAME_PARTS",
    "PROFILE",
    "ChannelInfo",
    "Frame",
    "LogContents",
    "LogFormatError",
    "LogWriter",
    "SchemaName",
    "Topic",
    "iter_log",
    "read_log",
    "repair_log",
]
