"""Reading the project's text inputs (scenario, study and reference YAML) safely.

A file must be a regular UTF-8 file of bounded size; the YAML must parse with the safe
loader, hold a mapping, use no anchors or aliases (a config has no need of them, and an alias
bomb would expand without bound), nest at most :data:`MAX_DEPTH` levels and repeat no key.
Every failure is a :class:`~tfvs_cli.errors.ConfigError` naming the file (and the line).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import yaml

from tfvs_cli.errors import ConfigError

#: Largest text input read, bytes.
MAX_BYTES = 1_000_000
#: Deepest nesting of mappings and lists accepted.
MAX_DEPTH = 32


def check_regular_file(path, what: str = "file") -> Path:
    """``path`` if it is an existing regular file (not a directory, FIFO, device or symlink
    loop), else a ConfigError naming it."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{path}: is a directory, not a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{path}: not a regular file")
    return path


def read_text(path, what: str = "file") -> str:
    """The text of a file; a missing, special, oversized, unreadable or non-UTF-8 file is a
    ConfigError."""
    path = check_regular_file(path, what)
    try:
        if path.stat().st_size > MAX_BYTES:
            raise ConfigError(f"{path}: larger than {MAX_BYTES // 1000} kB")
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


class _Loader(yaml.SafeLoader):
    """The safe loader without aliases, with a nesting bound and no repeated keys."""

    source = "<yaml>"

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise ConfigError(f"{self.source}: line {mark.line + 1}: YAML aliases are not "
                              "allowed")
        self._depth = getattr(self, "_depth", 0) + 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise ConfigError(f"{self.source}: line {mark.line + 1}: nested deeper than "
                                  f"{MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                dup = key in seen
            except TypeError:
                raise ConfigError(f"{self.source}: line {key_node.start_mark.line + 1}: a "
                                  "mapping key must be a plain value") from None
            if dup:
                raise ConfigError(f"{self.source}: line {key_node.start_mark.line + 1}: "
                                  f"duplicate key {key!r}")
            seen.add(key)
        return super().construct_mapping(node, deep)


def parse_yaml(text: str, source: str):
    """Parse YAML text with the restricted loader; errors name ``source``."""
    loader = _Loader(text)
    loader.source = source
    try:
        return loader.get_single_data()
    except ConfigError:
        raise
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{source}: not valid YAML{where}") from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None
    finally:
        loader.dispose()


def read_yaml(path, what: str = "file"):
    """A YAML file holding a mapping (see the module docstring).

    Raises
    ------
    ConfigError
        Missing, special or unreadable file, bad YAML, aliases, deep nesting, repeated keys,
        an empty document, or a document that is not a mapping.
    """
    data = parse_yaml(read_text(path, what), str(path))
    if data is None:
        raise ConfigError(f"{path}: empty {what} (no keys)")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: <top>: expected a mapping, got {type(data).__name__}")
    return data
