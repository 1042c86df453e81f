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
    """The safe loader without aliases, with a nesting bound and no repeated keys; errors
    name the dotted key where they occur."""

    source = "<yaml>"

    def _fail(self, msg: str, mark) -> None:
        key = "".join(p if p.startswith("[") else ("." if i else "") + p
                      for i, p in enumerate(self._path)) or "<top>"
        raise ConfigError(f"{self.source}: {key}: {msg} (line {mark.line + 1})")

    def compose_document(self):
        self._path: list[str] = []
        return super().compose_document()

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            self._fail("YAML aliases are not allowed", self.peek_event().start_mark)
        if len(self._path) >= MAX_DEPTH:
            self._fail(f"nested deeper than {MAX_DEPTH} levels", self.peek_event().start_mark)
        return super().compose_node(parent, index)

    def compose_sequence_node(self, anchor):
        start = self.peek_event()
        node = yaml.SequenceNode("tag:yaml.org,2002:seq", [], start.start_mark, None,
                                 flow_style=start.flow_style)
        self.get_event()
        i = 0
        while not self.check_event(yaml.SequenceEndEvent):
            self._path.append(f"[{i}]")
            node.value.append(self.compose_node(node, i))
            self._path.pop()
            i += 1
        node.end_mark = self.get_event().end_mark
        if anchor is not None:
            self.anchors[anchor] = node
        return node

    def compose_mapping_node(self, anchor):
        start = self.get_event()
        tag = start.tag
        if tag is None or tag == "!":
            tag = self.resolve(yaml.MappingNode, None, start.implicit)
        node = yaml.MappingNode(tag, [], start.start_mark, None, flow_style=start.flow_style)
        if anchor is not None:
            self.anchors[anchor] = node
        seen = set()
        while not self.check_event(yaml.MappingEndEvent):
            key_node = self.compose_node(node, None)
            if not isinstance(key_node, yaml.ScalarNode):
                self._fail("a mapping key must be a plain value", key_node.start_mark)
            if key_node.value in seen:
                self._path.append(str(key_node.value))
                self._fail("duplicate key", key_node.start_mark)
            seen.add(key_node.value)
            self._path.append(str(key_node.value))
            value = self.compose_node(node, key_node)
            self._path.pop()
            node.value.append((key_node, value))
        node.end_mark = self.get_event().end_mark
        return node


def parse_yaml(text: str, source: str):
    """Parse YAML text with the restricted loader; errors name ``source``."""
    loader = None
    try:
        loader = _Loader(text)
        loader.source = source
        return loader.get_single_data()
    except ConfigError:
        raise
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        what = getattr(exc, "problem", None) or getattr(exc, "reason", None) or "not valid YAML"
        raise ConfigError(f"{source}: not valid YAML{where}: {what}") from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None
    finally:
        if loader is not None:
            loader.dispose()


def resolve_input(path: str, base_dir: str | os.PathLike | None) -> str:
    """Where a relative input path written in a study file points: relative to the study
    FILE's folder ``base_dir``, so that a study runs from any working directory (and from
    the installed package). A relative path that is not found there but is found from the
    working directory is taken from there (studies written before paths were relative to
    their file name them from the repository root). Absolute paths are kept.

    Returns
    -------
    str
        The path to open, normalised (``configs/studies/../scenarios/x.yaml`` becomes
        ``configs/scenarios/x.yaml``); the path as written when neither candidate exists,
        so that the caller's error names what the file says.
    """
    p = Path(path)
    if p.is_absolute() or base_dir is None:
        return path
    real = os.path.realpath(base_dir)
    if real != os.path.abspath(base_dir):
        # a folder reached through a link (tfvs_cli/data/configs -> configs): ``..`` goes up
        # from the link's target, as the file system does, not from the link
        here = os.getcwd() + os.sep
        base_dir = os.path.relpath(real) if real.startswith(here) else real
    beside = os.path.normpath(Path(base_dir) / p)
    return beside if os.path.exists(beside) else path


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
