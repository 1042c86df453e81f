"""A study run and reported: the runs (resumed), then ``runs.csv``, ``table.csv``,
``table.md``, the figures and the reports index.

Only files tfvs created are overwritten or deleted (:mod:`tfvs_cli.studies.manifest`):
before anything runs, every existing file the study would write is checked, and a foreign one
stops the study (exit 2) unless ``force`` is given. Stale figures of an earlier version of
the study are deleted only if tfvs drew them. The index ``README.md`` one level up is
written only where tfvs wrote it before (or where there is none), whatever ``force`` says.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from tfvs_cli.config.study import Study
from tfvs_cli.errors import ConfigError
from tfvs_cli.reports.index import write_index
from tfvs_cli.reports.tables import META_JSON, write_reports, write_study_meta
from tfvs_cli.studies.manifest import MANIFEST, Manifest
from tfvs_cli.studies.runner import StudyResult, resolve_executor, run_study

#: The files a study writes at the top of its folder (figures are ``*.png``).
STUDY_FILES = (META_JSON, "study.yaml", "runs.csv", "table.csv", "table.md", "timing.csv")
INDEX = "README.md"


def check_outputs(study, *, force: bool = False, files=STUDY_FILES) -> None:
    """Refuse, before anything is written, a study folder holding files tfvs did not write:
    ``files`` at its top and its figures (closed-loop and replay studies alike).

    Raises
    ------
    ConfigError
        Naming the first foreign file.
    """
    out = study.output
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: the study output exists and is not a folder")
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"{existing}: not a writable folder for the study output {out}")
    manifest = Manifest(out)
    candidates = [out / f for f in files] + sorted(out.glob("*.png"))
    for f in candidates:
        if f.exists() and not manifest.may_write(f, force):
            raise ConfigError(f"{f}: not written by tfvs (no entry in {out / MANIFEST}); move "
                              "it away, choose another --output, or use --force")


def run_and_report(study: Study, *, force: bool = False, **kwargs) -> StudyResult:
    """:func:`tfvs_cli.studies.runner.run_study` with the same keyword arguments, then the
    study's reports and the index of the folder above it; ``files`` lists what was written.
    """
    resolve_executor(study, kwargs.get("executor"), kwargs.get("workers"),
                     kwargs.get("scheduler"))
    check_outputs(study, force=force)
    out = study.output
    out.mkdir(parents=True, exist_ok=True)
    manifest = Manifest(out)
    old_pngs = owned_figures(out)
    write_study_meta(study, out, study.n_runs)
    manifest.add(out / META_JSON, out / "study.yaml")
    manifest.save()
    res = run_study(study, force=force, **kwargs)
    res.files = write_reports(study, res.records, out)
    record_outputs(out, res.files, old_pngs)
    index = update_index(out.parent)
    if index is not None:
        res.files.append(index)
    return res


def owned_figures(out: Path) -> set[Path]:
    """The figures tfvs drew in ``out`` before this run (candidates for removal)."""
    manifest = Manifest(out)
    return {p for p in out.glob("*.png") if manifest.owns(p)}


def record_outputs(out: Path, files, old_figures: set[Path]) -> None:
    """Add the files just written to ``out``'s manifest and delete the figures of an earlier
    version of the study (``old_figures`` not drawn again)."""
    manifest = Manifest(out)  # reread: the runner may have added its own files
    manifest.add(*[f for f in files if Path(f).exists()])
    for png in old_figures - {Path(f) for f in files}:
        manifest.remove(png)
    manifest.save()


def update_index(root: Path) -> Path | None:
    """Regenerate ``root/README.md`` if tfvs wrote it before, or if there is none; returns
    it, or None when it was left alone. ``--force`` does not extend to it: the folder above a
    study may be a project's own (``--output mystudy`` from a repository's root)."""
    manifest = Manifest(root)
    readme = root / INDEX
    if not manifest.may_write(readme):
        print(f"tfvs: {readme} was not written by tfvs: the reports index is not updated",
              file=sys.stderr)
        return None
    write_index(root)
    manifest.add(readme)
    manifest.save()
    return readme
