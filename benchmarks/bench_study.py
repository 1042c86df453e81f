"""Time the noise study (or a fraction of it): runs/s and closed-loop frames/s per core.

    .venv/bin/python benchmarks/bench_study.py                  # 4 methods x 4 sigma x 50 seeds
    .venv/bin/python benchmarks/bench_study.py --seeds 5        # a tenth of it
    .venv/bin/python benchmarks/bench_study.py --executor serial --seeds 2

The runs go to a temporary folder (the study's reports are not touched). The real-points
variant of the study is left out unless ``--all-methods``: the 2-minute budget is for the
800 runs of the four methods. Noise-free runs draw nothing random and are run for one seed
only (``executor.reuse_seed_free``); ``--no-reuse`` runs all 800 closed loops.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from tfvs_cli.config.study import load_study
from tfvs_cli.studies.runner import read_records, run_study


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default="configs/studies/noise.yaml")
    ap.add_argument("--seeds", type=int, default=None, help="seeds (default: the study's)")
    ap.add_argument("--executor", default="processes", choices=("processes", "serial", "dask"))
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--all-methods", action="store_true", help="keep variants too")
    ap.add_argument("--no-reuse", action="store_true",
                    help="run the seed-free (noise-free) runs for every seed too")
    args = ap.parse_args(argv)

    study = load_study(args.study)
    methods = study.methods if args.all_methods else tuple(
        m for m in study.methods if not m.overrides)
    seeds = study.seeds if args.seeds is None else tuple(range(args.seeds))
    with tempfile.TemporaryDirectory(prefix="bench_study_") as tmp:
        st = dataclasses.replace(study, methods=methods, seeds=seeds,
                                 output=Path(tmp) / study.name,
                                 figures=study.figures.model_copy(update={"enabled": False}),
                                 executor=study.executor.model_copy(
                                     update={"reuse_seed_free": not args.no_reuse}))
        t0 = time.perf_counter()
        res = run_study(st, executor=args.executor, workers=args.workers,
                        fresh=True)
        wall = time.perf_counter() - t0
        runs = pd.DataFrame.from_records(list(read_records(st.output / "runs.jsonl").values()))
    cores = res.workers
    ran = runs[runs["reused_from"].fillna("") == ""]
    frames = int(ran["iterations"].sum())
    print(f"{args.study}: {len(runs)} runs ({len(methods)} methods x {len(st.levels)} levels x "
          f"{len(seeds)} seeds), {len(ran)} closed loops run, {res.reused} seed-free runs "
          f"copied, on {res.executor} x{cores} ({os.cpu_count()} cores)")
    print(f"  wall {wall:.1f} s (pool {res.wall_s:.1f} s): {len(runs) / wall:.2f} runs/s, "
          f"{len(ran) / wall:.2f} closed loops/s, {frames / wall / cores:.0f} frames/s per "
          f"core ({frames} frames)")
    busy = ran.groupby("method").agg(frames=("iterations", "sum"), busy_s=("wall_s", "sum"))
    busy["ms_per_frame"] = 1e3 * busy["busy_s"] / busy["frames"]
    busy["share"] = busy["busy_s"] / busy["busy_s"].sum()
    print(busy.round(3).to_string())
    if args.seeds is not None and study.seeds:
        full = wall * len(study.seeds) / len(seeds)
        print(f"  extrapolated to {len(study.seeds)} seeds: {full:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
