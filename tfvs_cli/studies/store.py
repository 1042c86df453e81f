"""The run store of a study folder: ``runs.jsonl`` (one finished run per line, keyed by run
id, so that an interrupted study resumes) and the kept trajectories.

Only the parent process writes. A torn last line (a killed study) is ignored on reading.

A line of ``runs.jsonl`` is the run's record (the row of ``runs.csv``) plus
:data:`PROVENANCE_FIELDS`, the resolved configuration and pose perturbation that the row
traces to. :func:`read_records` hands back the record alone, so a resumed study reports
exactly the columns of a fresh one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from tfvs_cli.config.scenario import config_hash
from tfvs_cli.studies.spec import RunSpec

RUNS_JSONL = "runs.jsonl"
TRAJ_DIR = "trajectories"
#: Statuses that mean "not finished": such records are never stored.
UNFINISHED = ("interrupted",)
#: Fields a line of runs.jsonl carries for provenance only: not columns of the run's row.
PROVENANCE_FIELDS = ("config", "pose_delta")


def read_records(path: Path, *, provenance: bool = False) -> dict[str, dict]:
    """Finished runs of ``runs.jsonl`` by run id; a torn last line (a killed study) is
    ignored.

    Each record is the row the run was stored with, as :meth:`RunStore.add` returned it;
    ``provenance=True`` keeps the :data:`PROVENANCE_FIELDS` (``config``, ``pose_delta``) too.
    """
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    with path.open() as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and "run_id" in rec and rec.get("status") not in UNFINISHED:
                if not provenance:
                    for k in PROVENANCE_FIELDS:
                        rec.pop(k, None)
                out[rec["run_id"]] = rec
    return out


class RunStore:
    """Appends finished runs to runs.jsonl (only the parent process writes)."""

    def __init__(self, out: Path):
        self.out = out
        self.path = out / RUNS_JSONL
        self.traj = out / TRAJ_DIR
        # A killed study may leave a line without its newline: start on a fresh line.
        if self.path.exists() and self.path.stat().st_size:
            with self.path.open("rb") as f:
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
            if torn:
                with self.path.open("a") as f:
                    f.write("\n")
        self.f = self.path.open("a")

    def add(self, spec: RunSpec, result: dict) -> dict:
        rec = dict(result["record"])
        rec["twin_key"] = spec.twin_key or ""
        rec["reused_from"] = ""
        rec["trajectory_file"] = ""
        if result["trajectory"] is not None:
            self.traj.mkdir(exist_ok=True)
            target = self.traj / f"{rec['run_id']}.npz"
            tmp = self.traj / f"{rec['run_id']}.part.npz"
            np.savez_compressed(tmp, **result["trajectory"])
            os.replace(tmp, target)
            rec["trajectory_file"] = f"{TRAJ_DIR}/{target.name}"
        return self._append(rec, spec)

    def add_copy(self, spec: RunSpec, source: dict) -> dict:
        """Store a seed-free run as a copy of the same run under another seed."""
        rec = dict(source)
        rec.update(run_id=spec.run_id, seed=spec.seed, config_hash=config_hash(spec.cfg),
                   reused_from=source["run_id"], wall_s=0.0,
                   trajectory_file=source["trajectory_file"] if spec.keep_trajectory else "")
        return self._append(rec, spec)

    def _append(self, rec: dict, spec: RunSpec) -> dict:
        """One line of runs.jsonl: the record with its resolved configuration, flushed."""
        clash = set(PROVENANCE_FIELDS) & set(rec)
        if clash:
            raise ValueError(f"run {rec['run_id']}: {sorted(clash)} are runs.jsonl provenance "
                             "fields, not row columns")
        line = dict(rec, config=spec.cfg.dump(),
                    pose_delta=None if spec.pose_delta is None else list(spec.pose_delta))
        self.f.write(json.dumps(line, sort_keys=True) + "\n")
        self.f.flush()
        return rec

    def close(self):
        self.f.close()
