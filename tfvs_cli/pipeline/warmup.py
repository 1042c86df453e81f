"""Compile and cache every numba kernel now: ``python -m tfvs_cli.pipeline.warmup``.

numba compiles a kernel on its first call and caches the machine code on disk (``cache=True``,
next to the module), so without this the first run after an install pays the compilation
(about 25 s on a 2-core machine, most of it the image kernels) and later runs load the cache
(under 1 s). ``make`` runs this once after installing, so that the Quick start's first run
is a cache load. It runs a few frames of every code path that has kernels, with the types
the tool uses: each method in points mode (single run and a lockstep batch), the design
estimators, image mode and the textured scene, with and without a log. Nothing is written
outside a temporary folder; with the kernels off (``TFVS_JIT=0``, no numba) it says so and
does nothing.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path


def warm(out=sys.stdout) -> float:
    """Run the kernels' code paths once; returns the seconds it took."""
    from tfvs_cli import jit

    if not jit.available():
        print("tfvs warmup: compiled kernels are off; nothing to compile", file=out)
        return 0.0
    from tfvs_cli.config.scenario import validate_config, with_overrides
    from tfvs_cli.control.registry import METHODS
    from tfvs_cli.pipeline.lockstep import run_lockstep
    from tfvs_cli.pipeline.record import teach
    from tfvs_cli.pipeline.reference import compute_reference
    from tfvs_cli.pipeline.servo import run_servo

    t0 = time.perf_counter()
    frames = {"stop.max_iterations": 4}

    def setup(over: dict):
        ds, _ = teach(with_overrides(validate_config({}), {**frames, **over}, "warmup"))
        return ds, compute_reference(ds)

    points = {"plant.type": "free", "camera.mode": "points", "measurement.pixel_noise_std": 1.0}
    ds, ref = setup(points)
    with tempfile.TemporaryDirectory() as d:
        for method in METHODS:
            run_servo(ds, ref, method=method)
        run_servo(ds, ref, out=Path(d) / "run.mcap")
        run_lockstep([(ds, ref, m) for m in METHODS])
        for est in ("design", "design-gn"):
            ds_e, ref_e = setup({**points, "controller.params.proposed.estimator": est})
            run_servo(ds_e, ref_e)
        for mode in ("image", "textured"):
            over = {"plant.type": "free", "camera.mode": "image",
                    "camera.sensor_noise_std": 2.0, "camera.blur_sigma_px": 0.8}
            if mode == "textured":
                over["scene.type"] = "textured"
            ds_i, ref_i = setup(over)
            run_servo(ds_i, ref_i, out=Path(d) / f"{mode}.mcap")
    seconds = time.perf_counter() - t0
    print(f"tfvs warmup: kernels compiled and cached in {seconds:.1f} s ({jit.describe()})",
          file=out)
    return seconds


if __name__ == "__main__":
    warm()
