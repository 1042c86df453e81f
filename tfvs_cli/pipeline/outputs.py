"""Output files of the commands: checked before any work, written atomically, never over an
input or over an existing file without ``--force``.

One mechanism for ``record``, ``generate-reference`` and ``servo``:
:func:`check_output` refuses an empty path, a directory, a parent that is not a writable
directory, a path that is one of the command's inputs (even with ``force``) and an existing
file (unless ``force``); :class:`atomic_output` writes through a ``.part`` file that replaces
the target only when complete, and removes the folders it created if the write fails.
"""

from __future__ import annotations

import os
from pathlib import Path

from tfvs_cli.errors import ConfigError


def _same(a: Path, b: Path) -> bool:
    """Whether two paths name the same file (symlinks and ``..`` resolved)."""
    try:
        if a.exists() and b.exists() and os.path.samefile(a, b):
            return True
        return os.path.realpath(a) == os.path.realpath(b)
    except (OSError, RuntimeError, ValueError):
        return False


def check_output(out, *, inputs=(), force: bool = False, option: str = "--out",
                 suffixes: tuple[str, ...] = ()) -> Path:
    """The output path, checked before any work.

    Raises
    ------
    ConfigError
        ``option: ...`` naming the path and what is wrong with it.
    """
    if out is None or str(out) == "":
        raise ConfigError(f"{option}: an empty path")
    out = Path(out)
    if "\x00" in str(out):
        raise ConfigError(f"{option}: a path with a NUL character")
    if suffixes and out.suffix.lower() not in suffixes:
        raise ConfigError(f"{option}: {out} should end in {' or '.join(suffixes)}")
    for src in inputs:
        if src is not None and _same(out, Path(src)):
            raise ConfigError(f"{option}: {out} is an input of this command; choose another path")
    try:
        os.stat(out)
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise ConfigError(f"{option}: {out}: {exc.strerror}") from None
    if out.is_dir():
        raise ConfigError(f"{option}: {out} is a directory")
    parent = out.parent
    existing = parent
    while not existing.exists():
        if existing == existing.parent:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{option}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"{option}: {existing} is not writable")
    if out.exists() and not force:
        raise ConfigError(f"{option}: {out} exists; use --force to overwrite it")
    if out.exists() and not _written_by_tfvs(out):
        raise ConfigError(f"{option}: {out} exists and was not written by tfvs; not "
                          "overwriting it, even with --force")
    return out


#: How the start of a file shows that tfvs wrote it: an MCAP with the tfvs profile, or a
#: reference YAML with its header line.
REFERENCE_HEADER = b"# tfvs reference view"


def _written_by_tfvs(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    if head.startswith(b"\x89MCAP"):
        return b"tfvs" in head[:64]  # the header record's profile
    return head.startswith(REFERENCE_HEADER)


class atomic_output:
    """``with atomic_output(path) as tmp:`` write ``tmp``; on success it replaces ``path``.

    On any failure the partial file and the folders created for it are removed.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".part")
        self._created: list[Path] = []

    def __enter__(self) -> Path:
        self._created = make_parents(self.path)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            os.replace(self.tmp, self.path)
            return False
        self.tmp.unlink(missing_ok=True)
        for d in reversed(self._created):
            try:
                d.rmdir()
            except OSError:
                break
        return False


def make_parents(path) -> list[Path]:
    """Create the missing parent folders of ``path``; returns those created (deepest last)."""
    created = []
    p = Path(path).parent
    missing = []
    while not p.exists():
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        d.mkdir()
        created.append(d)
    return created
