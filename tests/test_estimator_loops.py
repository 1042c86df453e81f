"""Closed loops of the proposed controller with its estimator options on general_motion.

Free camera, points mode, 30 Hz. The paper's gains (k1 = 0.15, k2 = 0.3) bring the error to
only 1.5 % of its start in 400 frames, so the convergence tests use k1 = k2 = 1 for 300
frames (10 s); the monitor tests use the paper's gains. Bounds are in conftest.TOL.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TOL, load_scenario, servo_run

import tfvs_cli.pipeline.servo as servo_module
from tfvs_cli.control.base import Observation
from tfvs_cli.control.registry import make_controller
from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import pixels_to_normalized
from tfvs_cli.pipeline.record import teach
from tfvs_cli.pipeline.reference import compute_reference
from tfvs_cli.pipeline.servo import build_task, controller_params
from tfvs_cli.studies.metrics import pose_errors
from tfvs_cli.world.plants import make_plant
from tfvs_cli.world.seeding import STREAM_SERVO, rng_for
from tfvs_cli.world.sensors import make_sensor

SCENARIO = "general_motion"
P = "controller.params.proposed."
FAST = {P + "k1": 1.0, P + "k2": 1.0, "stop.max_iterations": 300}
NOISY = {"measurement.pixel_noise_std": 1.0}


def _errors(ds, res):
    """(initial, final) translation (m) and rotation (rad) errors of a run."""
    e_t, e_r = pose_errors(res.trajectory["w_T_c"][:1], ds.scenario.w_T_d)
    s = res.summary
    return (e_t[0], e_r[0]), (s["final_translation_error_m"], s["final_rotation_error_rad"])


def _roughness(twist) -> float:
    """RMS of the frame-to-frame change of the twist (6-vector norm)."""
    return float(np.sqrt(np.mean(np.sum(np.diff(twist, axis=0) ** 2, axis=1))))


def _controller_loop(overrides: dict, n: int, **params):
    """The servo loop without the pipeline: controller outputs of n frames (or up to the
    frame whose step raised, with the exception), with ``params`` over the config's."""
    cfg = load_scenario(SCENARIO, overrides)
    ds, _ = teach(cfg)
    ctl = make_controller("proposed", build_task(ds, compute_reference(ds)),
                          {**controller_params(cfg, "proposed"), **params})
    scn = ds.scenario
    plant = make_plant(cfg, scn)
    plant.reset(ds.initial.w_T_c)
    sensor = make_sensor(cfg, scn)
    sensor.start(ds.initial.uv)
    rng = rng_for(cfg.seed, STREAM_SERVO)  # the pipeline's noise stream
    K_inv = np.linalg.inv(scn.K_used)
    outs = []
    for k in range(n):
        m_c = pixels_to_normalized(sensor.measure(plant.w_T_c, rng).uv, K_inv)
        try:
            u = ctl.step(Observation(k, scn.dt, m_c))
        except Degenerate as exc:
            return outs, exc
        outs.append(u)
        plant.step(u.twist, scn.dt)
    return outs, None


# --------------------------------------------------------------------------------------------
# Estimators, noise-free
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def linear_run():
    return servo_run(SCENARIO, FAST)


@pytest.mark.parametrize("estimator", ["design", "design-gn", "constrained"])
def test_estimator_converges_noise_free(linear_run, estimator):
    ds, _, res = servo_run(SCENARIO, {**FAST, P + "estimator": estimator})
    (t0, r0), (t, r) = _errors(ds, res)
    assert res.summary["status"] == "converged", res.summary["message"]
    assert t0 > 0.8 and r0 > 0.8  # measured 0.834 m, 0.831 rad
    assert t < TOL["loop_translation_m"]  # measured 1.42e-5 m
    assert r < TOL["loop_rotation_rad"]  # measured 3.36e-5 rad
    assert t < TOL["loop_fraction"] * t0 and r < TOL["loop_fraction"] * r0
    # noise-free, every estimator recovers the same exact T_bar: the same twists as linear
    lin = linear_run[2].trajectory["twist"]
    tw = res.trajectory["twist"]
    assert tw.shape == lin.shape == (300, 6)
    assert np.abs(tw - lin).max() < TOL["loop_estimators_twist"]  # measured <= 3.2e-12


# --------------------------------------------------------------------------------------------
# Feature filter
# --------------------------------------------------------------------------------------------


def test_feature_filter_converges_noise_free():
    ds, _, res = servo_run(SCENARIO, {**FAST, P + "feature_filter": 0.5})
    (t0, r0), (t, r) = _errors(ds, res)
    assert res.summary["status"] == "converged", res.summary["message"]
    assert t < TOL["loop_translation_m"]  # measured 9.83e-6 m
    assert r < TOL["loop_rotation_rad"]  # measured 2.31e-5 rad
    assert t < TOL["loop_fraction"] * t0 and r < TOL["loop_fraction"] * r0


def test_feature_filter_smooths_the_twist_under_noise():
    """Under 1 px noise the twist jitter comes from the frame-to-frame noise of T_bar. The
    filter x <- a x + (1 - a) x_new on white noise scales the RMS of frame-to-frame
    differences by sqrt((1 - a)^2 / (1 + a)) = 0.408 at a = 0.5 (measured 0.410)."""
    a = 0.5
    rough = {}
    for f in (0.0, a):
        _, _, res = servo_run(SCENARIO, {**FAST, **NOISY, P + "feature_filter": f})
        assert res.summary["iterations"] == 300, res.summary["message"]
        rough[f] = _roughness(res.trajectory["twist"])
    ratio = rough[a] / rough[0.0]
    assert ratio < 0.5
    assert abs(ratio - np.sqrt((1 - a) ** 2 / (1 + a))) < TOL["filter_roughness"]


# --------------------------------------------------------------------------------------------
# Degeneracy monitor
# --------------------------------------------------------------------------------------------
# ``conditioning`` is s_second / s_min of the estimation system (>= 1): measured 20.2-106
# (median 36.2) for the linear estimate over the first 150 frames at 1 px, 1e5-1e299
# noise-free. The thresholds below come from an unmonitored run, so that some frames are
# flagged and some are not.

N_MONITOR = 150


@pytest.fixture(scope="module")
def unmonitored():
    """Controller outputs of the noisy loop without the monitor, and its conditioning."""
    outs, exc = _controller_loop(NOISY, N_MONITOR)
    assert exc is None
    cond = np.array([o.diag.conditioning for o in outs])
    assert not any(o.diag.degenerate for o in outs)
    assert 10 < cond.min() and cond.max() < 200  # measured 20.2-106, median 36.2
    return outs, cond


@pytest.mark.parametrize("action, factor", [("hold", 1.0), ("slow", 0.5)])
def test_hold_and_slow_repeat_or_halve_the_last_twist(unmonitored, action, factor):
    threshold = float(np.median(unmonitored[1]))
    outs, exc = _controller_loop(NOISY, N_MONITOR, min_conditioning=threshold,
                                 on_degenerate=action)
    assert exc is None and len(outs) == N_MONITOR
    flags = np.array([o.diag.degenerate for o in outs])
    cond = np.array([o.diag.conditioning for o in outs])
    np.testing.assert_array_equal(flags, cond < threshold)
    assert flags.sum() >= 20 and (~flags).sum() >= 20  # measured 81 (hold), 67 (slow) of 150
    twist = np.array([o.twist for o in outs])
    previous = np.vstack([np.zeros(6), twist[:-1]])
    for k in np.flatnonzero(flags):
        np.testing.assert_array_equal(twist[k], factor * previous[k])  # exactly
        if k + 1 < N_MONITOR:  # d^* is not adapted on a degenerate frame (36)
            assert outs[k + 1].diag.d_star_hat == outs[k].diag.d_star_hat
    # on the other frames the law (35) is applied: the command changes
    moved = [k for k in np.flatnonzero(~flags) if k > 0]
    assert all(np.abs(twist[k] - previous[k]).max() > 1e-9 for k in moved)


def test_stop_raises_at_the_first_degenerate_frame(unmonitored):
    outs0, cond0 = unmonitored
    threshold = float(np.quantile(cond0, 0.25))
    k_first = int(np.argmax(cond0 < threshold))
    assert k_first > 0  # measured 10
    outs, exc = _controller_loop(NOISY, N_MONITOR, min_conditioning=threshold,
                                 on_degenerate="stop")
    assert isinstance(exc, Degenerate) and "conditioning" in str(exc)
    assert len(outs) == k_first  # identical to the unmonitored loop until then
    np.testing.assert_array_equal([o.twist for o in outs],
                                  [o.twist for o in outs0[:k_first]])


@pytest.mark.parametrize("where", ["above_every_frame", "first_quartile"])
def test_stop_ends_the_run_with_status_degenerate(monkeypatch, unmonitored, where):
    """Through the pipeline: the monitor's Degenerate is a run outcome of status
    ``degenerate``, at frame 0 for a threshold above every frame's conditioning, else at the
    first frame below it. The threshold goes in through ``controller_params`` because the
    config cannot hold it (see the xfail below)."""
    cond0 = unmonitored[1]
    if where == "above_every_frame":
        threshold, expect_frame = 2.0 * float(cond0.max()), 0
    else:
        threshold = float(np.quantile(cond0, 0.25))
        expect_frame = int(np.argmax(cond0 < threshold))  # measured 10
    params = controller_params
    monkeypatch.setattr(servo_module, "controller_params", lambda cfg, method: {
        **params(cfg, method), "min_conditioning": threshold, "on_degenerate": "stop"})
    _, _, res = servo_run(SCENARIO, {**NOISY, "stop.max_iterations": N_MONITOR})
    s = res.summary
    assert s["status"] == "degenerate" and not s["converged"]
    assert s["iterations"] == expect_frame
    assert s["message"].startswith(f"frame {expect_frame}: degenerate tensor estimate")
    assert len(res.trajectory["twist"]) == expect_frame


def test_monitor_can_be_configured_above_the_measured_conditioning(unmonitored):
    threshold = 2.0 * float(unmonitored[1].max())
    _, _, res = servo_run(SCENARIO, {**NOISY, "stop.max_iterations": N_MONITOR,
                                     P + "min_conditioning": threshold,
                                     P + "on_degenerate": "stop"})
    assert res.summary["status"] == "degenerate" and res.summary["iterations"] == 0
