"""What the tool wrote in a folder, so that it deletes or overwrites only its own files.

Every study folder (and the reports root, for its ``README.md`` index) holds
``.tfvs-manifest.json``: the relative paths of the files tfvs created there. A file that is
not listed is somebody else's: a study refuses to overwrite it without ``--force`` and never
deletes it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from tfvs_cli.errors import ConfigError

MANIFEST = ".tfvs-manifest.json"


class Manifest:
    """The files tfvs created under ``folder`` (relative POSIX paths)."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.files: set[str] = set()
        path = self.folder / MANIFEST
        if path.is_file():
            try:
                data = json.loads(path.read_text())
                self.files = {str(f) for f in data.get("files", []) if isinstance(f, str)}
            except (OSError, ValueError, AttributeError):
                raise ConfigError(f"{path}: damaged manifest; remove it to start afresh "
                                  "(tfvs will then treat every file here as foreign)") from None

    def _rel(self, path) -> str:
        return Path(path).resolve().relative_to(self.folder.resolve()).as_posix()

    def owns(self, path) -> bool:
        """Whether tfvs created ``path`` (a path inside the folder)."""
        try:
            return self._rel(path) in self.files
        except ValueError:
            return False

    def may_write(self, path, force: bool = False) -> bool:
        """``path`` is absent, tfvs's own, or ``force`` is given."""
        return force or not Path(path).exists() or self.owns(path)

    def add(self, *paths) -> None:
        for p in paths:
            self.files.add(self._rel(p))

    def remove(self, path) -> bool:
        """Delete ``path`` if tfvs created it; returns whether it was deleted."""
        if not self.owns(path):
            return False
        Path(path).unlink(missing_ok=True)
        self.files.discard(self._rel(path))
        return True

    def save(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.folder / (MANIFEST + ".part")
        tmp.write_text(json.dumps({"tool": "tfvs", "files": sorted(self.files)}, indent=1))
        os.replace(tmp, self.folder / MANIFEST)
