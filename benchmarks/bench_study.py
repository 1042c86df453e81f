"""Time the noise study (or a fraction of it): runs/s and closed-loop frames/s per core,
with the lockstep engine and, with ``--compare``, without it (the old path, one run at a
time) in the same process.

    .venv/bin/python benchmarks/bench_study.py                  # 4 methods x 4 sigma x 50 seeds
    .venv/bin/python benchmarks/bench_study.py --seeds 5        # a tenth of it
    .venv/bin/python benchmarks/bench_study.py --no-reuse --compare   # 800 loops, both paths
    .venv/bin/python benchmarks/bench_study.py --old-path       # the old path only

The runs go to a temporary folder (the study's reports are not touched). The real-points
variant of the study is left out unless ``--all-methods``: the 2-minute budget is for the
800 runs of the four methods. Noise-free runs draw nothing random and are run for one seed
only (``executor.reuse_seed_free``); ``--no-reuse`` runs all 800 closed loops. With
``--compare`` the two paths' records are also checked to be equal, bit for bit, apart from
``wall_s``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from tfvs_cli.config.study import load_study
from tfvs_cli.studies.runner import read_records, run_study

NOISE = "configs/studies/noise.yaml"


def _study(path: str, seeds: int | None, all_methods: bool, reuse: bool, output: Path):
    study = load_study(path)
    methods = study.methods if all_methods else tuple(m for m in study.methods
                                                      if not m.overrides)
    seeds_ = study.seeds if seeds is None else tuple(range(seeds))
    return dataclasses.replace(study, methods=methods, seeds=seeds_, output=output,
                               figures=study.figures.model_copy(update={"enabled": False}),
                               executor=study.executor.model_copy(
                                   update={"reuse_seed_free": reuse}))


def timed_run(path: str = NOISE, *, seeds: int | None = None, all_methods: bool = False,
              reuse: bool = True, executor: str = "processes", workers: int | None = None,
              lockstep: bool = True):
    """Run the study once in a temporary folder: (wall s, StudyResult, study, records)."""
    with tempfile.TemporaryDirectory(prefix="bench_study_") as tmp:
        st = _study(path, seeds, all_methods, reuse, Path(tmp) / "study")
        t0 = time.perf_counter()
        res = run_study(st, executor=executor, workers=workers, fresh=True, lockstep=lockstep)
        wall = time.perf_counter() - t0
        records = read_records(st.output / "runs.jsonl")
    return wall, res, st, records


def _same(a: dict, b: dict) -> list[str]:
    """Keys whose values differ between two records of one run (``wall_s`` aside)."""
    def eq(x, y):
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x)
                          and math.isnan(y))
    return [k for k in a if k != "wall_s" and not eq(a[k], b.get(k))]


def report(label: str, wall: float, res, st, records: dict, n_methods: int) -> None:
    runs = pd.DataFrame.from_records(list(records.values()))
    cores = res.workers
    ran = runs[runs["reused_from"].fillna("") == ""]
    frames = int(ran["iterations"].sum())
    print(f"[{label}] {len(runs)} runs ({n_methods} methods x {len(st.levels)} levels x "
          f"{len(st.seeds)} seeds), {len(ran)} closed loops run, {res.reused} seed-free runs "
          f"copied, on {res.executor} x{cores} ({os.cpu_count()} cores)")
    print(f"  wall {wall:.1f} s (pool {res.wall_s:.1f} s): {len(runs) / wall:.2f} runs/s, "
          f"{len(ran) / wall:.2f} closed loops/s, {frames / wall / cores:.0f} frames/s per "
          f"core ({frames} frames)")
    busy = ran.groupby("method").agg(frames=("iterations", "sum"), busy_s=("wall_s", "sum"))
    busy["ms_per_frame"] = 1e3 * busy["busy_s"] / busy["frames"]
    busy["share"] = busy["busy_s"] / busy["busy_s"].sum()
    print(busy.round(3).to_string())


def rows(repeats: int) -> list[dict]:
    """The rows of ``benchmarks/bench.py``: the whole 800-loop noise study (``--no-reuse``,
    2 workers), target 30 s, as a ratio to its tenth; a tenth of it (5 seeds: 80 closed
    loops, 2 workers) with the lockstep engine, ratio to the old path in the same process,
    target 30 s x 80 / 800; and the tenth with 1 worker, as a ratio to 2 (how the study
    scales with the cores). Too slow to repeat: one run of each, whatever ``repeats`` is (the
    median of one)."""
    whole, *_ = timed_run(reuse=False, workers=2)
    new, *_ = timed_run(seeds=5, reuse=False, workers=2)
    old, *_ = timed_run(seeds=5, reuse=False, workers=2, lockstep=False)
    one, *_ = timed_run(seeds=5, reuse=False, workers=1)
    return [{"metric": "noise study, all 800 loops (--no-reuse, 2 workers)",
             "target": "<= 30 s", "median_us": whole * 1e6, "unit": "s",
             "ratio": whole / new, "ratio_to": "its tenth, below", "met": whole <= 30.0},
            {"metric": "noise study, 80 of its 800 loops (5 seeds, --no-reuse, 2 workers)",
             "target": "<= 3 s", "median_us": new * 1e6, "unit": "s", "ratio": new / old,
             "ratio_to": "old path, one run at a time", "met": new <= 3.0},
            {"metric": "  the same on 1 worker", "target": "", "median_us": one * 1e6,
             "unit": "s", "ratio": one / new, "ratio_to": "2 workers", "met": None}]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=NOISE)
    ap.add_argument("--seeds", type=int, default=None, help="seeds (default: the study's)")
    ap.add_argument("--executor", default="processes", choices=("processes", "serial", "dask"))
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--all-methods", action="store_true", help="keep variants too")
    ap.add_argument("--no-reuse", action="store_true",
                    help="run the seed-free (noise-free) runs for every seed too")
    path = ap.add_mutually_exclusive_group()
    path.add_argument("--old-path", action="store_true",
                      help="one run at a time, without the lockstep engine")
    path.add_argument("--compare", action="store_true",
                      help="both paths in this process: times, ratio, records compared")
    args = ap.parse_args(argv)

    kw = dict(seeds=args.seeds, all_methods=args.all_methods, reuse=not args.no_reuse,
              executor=args.executor, workers=args.workers)
    runs = [("old path", False)] if args.old_path else [("lockstep", True)]
    if args.compare:
        runs.append(("old path", False))
    walls, recs = {}, {}
    for label, lockstep in runs:
        wall, res, st, records = timed_run(args.study, lockstep=lockstep, **kw)
        report(label, wall, res, st, records, len(st.methods))
        walls[label], recs[label] = wall, records
    if args.compare:
        bad = {rid: _same(recs["old path"][rid], r) for rid, r in recs["lockstep"].items()}
        bad = {rid: keys for rid, keys in bad.items() if keys}
        print(f"lockstep / old path: {walls['lockstep'] / walls['old path']:.3f} "
              f"({walls['lockstep']:.1f} s / {walls['old path']:.1f} s); records differing "
              f"(wall_s aside): {len(bad)} of {len(recs['lockstep'])}")
        for rid, keys in list(bad.items())[:5]:
            print(f"  {rid}: {keys}")
    if args.seeds is not None:
        full = load_study(args.study).seeds
        for label, wall in walls.items():
            print(f"  [{label}] extrapolated to {len(full)} seeds: "
                  f"{wall * len(full) / args.seeds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
