"""Median time of one control step's vision maths for 9 points.

Estimate T (3), form Q (17), normalise (25), pick the elements (Algorithm 2), form e_T, e_Q
and L_Q (31), (34); then the same plus the law (35)-(36) (the whole proposed controller step).
Then the baselines' steps (2.5d, tensor-pose, pbvs) and the PBVS pose estimate, each with its
numpy twin (``jit.available`` patched to False) timed in the same process.

    .venv/bin/python benchmarks/bench_vision_step.py
"""

from __future__ import annotations

import time

import numpy as np

from tfvs_cli import jit
from tfvs_cli.config.scenario import validate_config
from tfvs_cli.control.base import Observation, Task
from tfvs_cli.control.proposed import ProposedController
from tfvs_cli.control.registry import make_controller
from tfvs_cli.geometry import add_pixel_noise, make_T, se3_inverse
from tfvs_cli.reference import generate_reference
from tfvs_cli.tensor import (
    LinearTensorEstimator,
    TensorNormalizer,
    error_features,
    estimate_tensor,
    select_error_elements,
)
from tfvs_cli.tensor.design import DesignTensorEstimator
from tfvs_cli.tensor.pose import PointPoseEstimator
from tfvs_cli.world.scenario import build_scenario, view_of


def median_us(fn, repeat=2000, warmup=200) -> float:
    for _ in range(warmup):
        fn()
    times = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def main() -> None:
    cfg = validate_config({})
    scn = build_scenario(cfg)
    rng = np.random.default_rng(0)
    norm = scn.camera.pixels_to_normalized
    uv_d, Z_d = view_of(scn, scn.w_T_d)
    m_d = norm(add_pixel_noise(uv_d, 1.0, rng))
    m_i = norm(add_pixel_noise(view_of(scn, scn.w_T_i)[0], 1.0, rng))
    ref = generate_reference(m_i, m_d)
    w_T_c = scn.w_T_d @ make_T(np.eye(3), [0.05, -0.03, 0.1]) @ se3_inverse(np.eye(4))
    m_c = norm(add_pixel_noise(view_of(scn, w_T_c)[0], 1.0, rng))

    # F*, F_d and the design are constant during servoing: set up once per task
    estimate = LinearTensorEstimator(ref.m_s, m_d)
    normalize = TensorNormalizer(ref.d_R_s, ref.d_t_s)
    sel = select_error_elements(ref.d_R_s, ref.d_t_s)

    def vision_maths():
        T = estimate(m_c)
        T_bar, Q_bar = normalize(T)
        return error_features(T_bar, Q_bar, ref.T_bar_d, ref.Q_bar_d, sel)

    ctl = ProposedController(Task(ref, m_d, m_i))
    obs = Observation(0, 1 / 30, m_c)
    parts = {
        "estimate_tensor (3), one-shot": lambda: estimate_tensor(ref.m_s, m_c, m_d),
        "Algorithm 2 (once per task)": lambda: select_error_elements(ref.d_R_s, ref.d_t_s),
        "LinearTensorEstimator (3), F* and F_d cached": lambda: estimate(m_c),
        "vision maths: (3) + (17) + (25) + (31) + (34)": vision_maths,
        "proposed controller step (incl. law 35-36)": lambda: ctl.step(obs),
    }
    constrained = LinearTensorEstimator(ref.m_s, m_d, constrained=True)
    parts["estimator constrained: (3) + H&Z Alg. 16.2 step"] = lambda: constrained(m_c)
    for est in ("design", "design-gn"):
        d = DesignTensorEstimator(ref.m_s, m_d, ref.d_R_s, ref.d_t_s, refine=est == "design-gn")
        parts[f"estimator {est}: T_bar, Q_bar"] = lambda d=d: d(m_c)
        c = ProposedController(Task(ref, m_d, m_i), estimator=est)
        parts[f"proposed controller step, estimator {est}"] = lambda c=c: c.step(obs)
    print(f"numpy {np.__version__}; 9 points; median of 2000 calls")
    for name, fn in parts.items():
        print(f"  {name:55s} {median_us(fn):8.1f} us")

    task = Task(ref, m_d, m_i, Z_d)
    ctls = {m: make_controller(m, task, {}) for m in ("2.5d", "tensor-pose", "pbvs")}
    baselines = {f"{m} controller step": lambda c=c: c.step(obs) for m, c in ctls.items()}
    resect = PointPoseEstimator((m_d / m_d[:, 2:3]) * Z_d[:, None])
    baselines["PBVS pose estimate (resection + Gauss-Newton)"] = lambda: resect(m_c)
    print("baselines: compiled, numpy twin (same process), ratio")
    for name, fn in baselines.items():
        fast = median_us(fn)
        saved, jit.available = jit.available, lambda: False
        try:
            slow = median_us(fn, repeat=200, warmup=20)
        finally:
            jit.available = saved
        print(f"  {name:55s} {fast:8.1f} us {slow:8.1f} us {fast / slow:6.3f}")


if __name__ == "__main__":
    main()
