"""Reading YAML files: unreadable files and bad YAML are ConfigErrors naming the file."""

from __future__ import annotations

from pathlib import Path

import yaml

from tfvs_cli.errors import ConfigError


def read_text(path, what: str = "file") -> str:
    """The text of a file; a missing, unreadable or non-UTF-8 file is a ConfigError."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def read_yaml(path, what: str = "file"):
    """Parse a YAML file (safe loader).

    Raises
    ------
    ConfigError
        Missing or unreadable file, or YAML that does not parse.
    """
    path = Path(path)
    text = read_text(path, what)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
