"""Cost of one whole closed-loop frame: measure, estimate, control, plant, logging.

Median over 5 runs of 300 frames of ``general_motion`` (wall time / frames), for the free
camera in ``points`` mode with and without the MCAP log, and for the DART arm with rendered
images (the Quick start demo's configuration).

    .venv/bin/python benchmarks/bench_frame.py
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from tfvs_cli.config.scenario import load_config, with_overrides
from tfvs_cli.pipeline.record import teach
from tfvs_cli.pipeline.reference import compute_reference
from tfvs_cli.pipeline.servo import run_servo

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 300


def per_frame_ms(plant: str, mode: str, log: bool, repeat: int = 5) -> float:
    cfg = load_config(ROOT / "configs/scenarios/general_motion.yaml")
    cfg = with_overrides(cfg, {"plant.type": plant, "camera.mode": mode,
                               "stop.max_iterations": FRAMES, "stop.error_tol": 0.0})
    ds, _ = teach(cfg)
    ref = compute_reference(ds)
    times = []
    with tempfile.TemporaryDirectory() as d:
        for i in range(repeat):
            out = Path(d) / f"run{i}.mcap" if log else None
            t0 = time.perf_counter()
            res = run_servo(ds, ref, out=out)
            times.append((time.perf_counter() - t0) / res.summary["iterations"])
    return float(np.median(times) * 1e3)


def main() -> None:
    print(f"general_motion, {FRAMES} frames per run, median of 5 runs")
    for plant, mode, log in (("free", "points", False), ("free", "points", True),
                             ("arm", "points", True), ("arm", "image", True)):
        ms = per_frame_ms(plant, mode, log, repeat=5 if mode == "points" else 3)
        print(f"  {plant:4s} {mode:6s} log={'yes' if log else 'no ':3s}  {ms:7.3f} ms/frame")


if __name__ == "__main__":
    main()
