"""The scenarios and studies that ship with the package, found by name from any directory.

``configs/`` at the repository root is the source of truth; the package reaches it through
``tfvs_cli/data/configs`` (a symlink in the checkout, a copy in a wheel, since setuptools
copies the files a symlink points to). So ``tfvs demo`` and ``tfvs evaluate noise`` work
after ``pip install`` from any working directory.
"""

from __future__ import annotations

import os
from pathlib import Path

from tfvs_cli.config.io import read_yaml
from tfvs_cli.errors import ConfigError

#: The shipped ``configs/`` folder (``scenarios/`` and ``studies/`` under it).
SHIPPED_CONFIGS = Path(__file__).resolve().parents[1] / "data" / "configs"
KINDS = ("scenarios", "studies")


def shipped(kind: str) -> dict[str, Path]:
    """Shipped YAML files of one kind, by name (the file stem), sorted.

    Parameters
    ----------
    kind : {"scenarios", "studies"}
    """
    if kind not in KINDS:
        raise ValueError(f"kind: must be one of {', '.join(KINDS)}, got {kind!r}")
    folder = SHIPPED_CONFIGS / kind
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in sorted(folder.glob("*.yaml"))}


def description(path: Path, width: int = 100) -> str:
    """A file's ``description`` on one line of at most ``width`` characters, cut at a word
    ("" if it has none)."""
    try:
        text = " ".join(str(read_yaml(path).get("description") or "").split())
    except ConfigError as exc:
        return f"(unreadable: {exc})"
    if len(text) <= width:
        return text
    return text[:width - 3].rsplit(" ", 1)[0] + " ..."


def find_config(arg: str | os.PathLike, kind: str) -> Path:
    """``arg`` if it names an existing path, else the shipped file of that name.

    A bare name (no folder, no ``.yaml``) that is not a file in the working directory is
    looked up among the shipped ``kind``; anything else is returned as given, so that the
    reader's own error (no such file, ...) names it.

    Raises
    ------
    ConfigError
        A bare name that is neither a file here nor a shipped one; the message lists the
        shipped names.
    """
    p = Path(arg)
    if p.exists() or p.suffix in (".yaml", ".yml") or len(p.parts) != 1:
        return p
    found = shipped(kind)
    if str(p) in found:
        # in a checkout the package data links to configs/: name the file as the checkout
        # does (reports cite their source), else the installed copy
        real = os.path.realpath(found[str(p)])
        here = os.getcwd() + os.sep
        return Path(os.path.relpath(real)) if real.startswith(here) else found[str(p)]
    what = "scenario" if kind == "scenarios" else "study"
    raise ConfigError(f"{arg}: no such file, nor a shipped {what} (shipped: "
                      f"{', '.join(found) or 'none'}; see tfvs list)")


__all__ = ["KINDS", "SHIPPED_CONFIGS", "description", "find_config", "shipped"]
