"""Reading YAML files: unreadable files and bad YAML are ConfigErrors naming the file."""

from __future__ import annotations

from pathlib import Path

import yaml

from tfvs_cli.errors import ConfigError


def read_yaml(path, what: str = "file"):
    """Parse a YAML file (safe loader).

    Raises
    ------
    ConfigError
        Missing or unreadable file, or YAML that does not parse.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
