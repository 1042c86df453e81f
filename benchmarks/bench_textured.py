"""Cost of one closed-loop frame of the textured scenario (section 6.3): render the 640x480
image of the textured box, follow 40 corners with pyramidal KLT, control, log (with the image).

Per-frame cost = (cost of a 150-frame run - cost of a 50-frame run) / 100, which removes the
set-up (teaching, reference, sensor start); CPU time (``time.process_time``) as well as wall
time, because the two cores are shared. Reference: the same scenario in points mode (nine
dots, no image), measured in the same process. Median of 3 repeats.

    .venv/bin/python benchmarks/bench_textured.py
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from tfvs_cli.config.scenario import load_config, with_overrides
from tfvs_cli.pipeline.record import teach
from tfvs_cli.pipeline.reference import compute_reference
from tfvs_cli.pipeline.servo import run_servo

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "configs/scenarios/textured_general_motion.yaml"
POINTS = {"camera.mode": "points", "scene.type": "dots"}


def cost(overrides: dict, frames: int, out: Path) -> tuple[float, float]:
    """(CPU s, wall s) of the servo loop of one run of ``frames`` frames."""
    cfg = with_overrides(load_config(SCENARIO), {"stop.max_iterations": frames,
                                                 "stop.error_tol": 0.0, **overrides})
    ds, _ = teach(cfg)
    ref = compute_reference(ds)
    c0, w0 = time.process_time(), time.perf_counter()
    res = run_servo(ds, ref, out=out)
    if res.summary["iterations"] != frames:
        raise RuntimeError(f"the run stopped early: {res.summary['message']}")
    return time.process_time() - c0, time.perf_counter() - w0


def main(repeat: int = 3) -> None:
    per = {"textured": ([], []), "points": ([], [])}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeat):
            for name, ovr in (("textured", {}), ("points", POINTS)):
                c50, w50 = cost(ovr, 50, Path(tmp) / f"{name}{k}a.mcap")
                c150, w150 = cost(ovr, 150, Path(tmp) / f"{name}{k}b.mcap")
                per[name][0].append((c150 - c50) / 100)
                per[name][1].append((w150 - w50) / 100)
    for name, (cpu, wall) in per.items():
        print(f"{name:8s} CPU per frame: median {1e3 * statistics.median(cpu):.2f} ms "
              f"({', '.join(f'{1e3 * x:.2f}' for x in cpu)}); wall: median "
              f"{1e3 * statistics.median(wall):.2f} ms")
    ratio = statistics.median(per["textured"][0]) / statistics.median(per["points"][0])
    print(f"textured / points (CPU medians): {ratio:.1f}")


if __name__ == "__main__":
    main()
