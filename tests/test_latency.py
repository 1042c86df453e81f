"""Measurement latency (tfvs_cli/world/latency.py), the generic gain scale
(``controller.gain_scale``), the first-order delay bounds and the ``latency`` study report.

Each wrapper test compares with an explicit twin: the measurement the command at frame k
uses is that of frame max(k - d_k, index used before, 0).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import load_scenario, servo_run

from tfvs_cli.config.scenario import with_overrides
from tfvs_cli.config.study import validate_study
from tfvs_cli.control.base import Observation
from tfvs_cli.control.registry import LOOP_GAINS, METHODS, make_controller, method_parameters
from tfvs_cli.errors import ConfigError, FeatureLost
from tfvs_cli.geometry import pixels_to_normalized, se3_exp
from tfvs_cli.reports.figures.delay import (
    continuous_gain_bound,
    discrete_gain_bound,
    loop_rates,
    margins,
    method_gains,
    stability_boundary,
)
from tfvs_cli.reports.study import run_and_report
from tfvs_cli.world import batch
from tfvs_cli.world.latency import MAX_LATENCY_FRAMES, DelayedSensor
from tfvs_cli.world.scenario import build_scenario
from tfvs_cli.world.seeding import STREAM_SERVO, rng_for
from tfvs_cli.world.sensors import Measurement, PointSensor, make_sensor

sys.path.insert(0, str(Path(__file__).parent))
from test_controllers import random_scene  # noqa: E402  (the controllers' seeded scene)

ROOT = Path(__file__).resolve().parents[1]
TWIST = np.array([0.02, -0.01, 0.03, 0.05, -0.04, 0.02])  # m/s, rad/s: a gentle sweep


class CountingSensor:
    """Frame k's measurement carries k in every pixel; ``lose_at`` raises FeatureLost."""

    def __init__(self, lose_at: int | None = None):
        self.k, self.lose_at, self.started = 0, lose_at, None

    def teach(self, w_T_c, rng, std=None):
        return Measurement(np.full((9, 2), -1.0), np.zeros((9, 2)), np.ones(9))

    def start(self, teach_uv):
        self.k, self.started = 0, teach_uv

    def measure(self, w_T_c, rng):
        if self.k == self.lose_at:
            raise FeatureLost(f"point 3 lost at frame {self.k}")
        m = Measurement(np.full((9, 2), float(self.k)), np.zeros((9, 2)), np.ones(9))
        self.k += 1
        return m


def twin_indices(n: int, d: int, jitter: int, seed: int) -> list[int]:
    """The index served at each of n frames: max(k - d - j_k, previous, 0), j_k drawn from
    the same stream in the same order (the wrapped sensor draws nothing here)."""
    rng, used, out = np.random.default_rng(seed), 0, []
    for k in range(n):
        j = int(rng.integers(0, jitter + 1)) if jitter else 0
        used = max(k - d - j, used, 0)
        out.append(used)
    return out


def served(sensor: DelayedSensor, n: int, seed: int) -> list[int]:
    rng = np.random.default_rng(seed)
    sensor.start(np.zeros((9, 2)))
    return [int(sensor.measure(np.eye(4), rng).uv[0, 0]) for _ in range(n)]


@pytest.mark.parametrize("d", [0, 1, 3, 7])
def test_constant_delay_serves_frame_k_minus_d_and_the_first_before(d):
    got = served(DelayedSensor(CountingSensor(), d), 40, seed=0)
    assert got == [max(k - d, 0) for k in range(40)]


def test_delayed_point_sensor_matches_its_undelayed_twin_bit_for_bit():
    """With noise: the wrapped sensor makes the same draws, so the delayed stream is the
    undelayed one shifted by d frames (the first measurement repeated before)."""
    cfg = load_scenario("general_motion", {"measurement.pixel_noise_std": 0.7})
    scn = build_scenario(cfg)
    poses = [scn.w_T_i @ se3_exp(TWIST * scn.dt * k) for k in range(25)]
    plain = PointSensor(scn, 0.7, 0.0)
    rng = rng_for(cfg.seed, STREAM_SERVO)
    twin = [plain.measure(w, rng) for w in poses]
    d = 3
    delayed = DelayedSensor(PointSensor(scn, 0.7, 0.0), d)
    delayed.start(twin[0].uv)
    rng = rng_for(cfg.seed, STREAM_SERVO)
    for k, w in enumerate(poses):
        m = delayed.measure(w, rng)
        ref = twin[max(k - d, 0)]
        np.testing.assert_array_equal(m.uv, ref.uv)
        np.testing.assert_array_equal(m.Z, ref.Z)


@pytest.mark.parametrize("d,jitter", [(0, 2), (2, 3), (1, 5)])
def test_jitter_is_seeded_ordered_and_bounded(d, jitter):
    n = 200
    got = served(DelayedSensor(CountingSensor(), d, jitter), n, seed=11)
    assert got == twin_indices(n, d, jitter, seed=11)
    # reproducible, and another seed gives other delays
    assert served(DelayedSensor(CountingSensor(), d, jitter), n, seed=11) == got
    assert served(DelayedSensor(CountingSensor(), d, jitter), n, seed=12) != got
    # never older than a measurement already used; delay within [d, d + jitter] once filled
    assert all(b >= a for a, b in zip(got, got[1:], strict=False))
    delays = [k - i for k, i in enumerate(got)]
    assert all(d <= x <= d + jitter for x in delays[d + jitter:])
    assert len(set(delays[d + jitter:])) > 1  # the jitter does something


def test_a_lost_point_is_reported_when_its_frame_is_due():
    d, lose = 3, 10
    inner = CountingSensor(lose_at=lose)
    sensor = DelayedSensor(inner, d)
    sensor.start(np.zeros((9, 2)))
    rng = np.random.default_rng(0)
    got = [int(sensor.measure(np.eye(4), rng).uv[0, 0]) for _ in range(lose + d)]
    assert got == [max(k - d, 0) for k in range(lose + d)]
    with pytest.raises(FeatureLost, match="frame 10"):
        sensor.measure(np.eye(4), rng)
    assert inner.k == lose  # the wrapped sensor was not called again after the loss


def test_teach_and_start_pass_through():
    inner = CountingSensor()
    sensor = DelayedSensor(inner, 2)
    assert sensor.teach(np.eye(4), np.random.default_rng(0)).uv[0, 0] == -1.0
    sensor.start(np.ones((9, 2)))
    np.testing.assert_array_equal(inner.started, np.ones((9, 2)))


def test_a_jittered_run_is_not_seed_free():
    """Jitter draws from the servo stream, so a noise-free run with jitter depends on its
    seed: no copy from another seed (studies.spec.seed_free_key)."""
    from tfvs_cli.studies.spec import seed_free_key

    cfg = load_scenario("general_motion", {"measurement.latency_frames": 2})
    assert seed_free_key(cfg, "ibvs", None) is not None
    jit = with_overrides(cfg, {"measurement.latency_jitter_frames": 2})
    assert seed_free_key(jit, "ibvs", None) is None
    # and the seed does change such a run
    a = servo_run("general_motion", {"measurement.latency_jitter_frames": 3,
                                     "stop.max_iterations": 30, "seed": 1}, method="ibvs")[2]
    b = servo_run("general_motion", {"measurement.latency_jitter_frames": 3,
                                     "stop.max_iterations": 30, "seed": 2}, method="ibvs")[2]
    assert not np.array_equal(a.trajectory["twist"], b.trajectory["twist"])
    again = servo_run("general_motion", {"measurement.latency_jitter_frames": 3,
                                         "stop.max_iterations": 30, "seed": 1},
                      method="ibvs")[2]
    np.testing.assert_array_equal(a.trajectory["twist"], again.trajectory["twist"])


@pytest.mark.parametrize("d,jitter", [(-1, 0), (0, -2), (1.5, 0), (True, 0), (20, 11)])
def test_wrapper_refuses_bad_delays(d, jitter):
    with pytest.raises(ValueError):
        DelayedSensor(CountingSensor(), d, jitter)
    assert MAX_LATENCY_FRAMES == 30


def test_make_sensor_wraps_only_when_a_latency_is_set():
    cfg = load_scenario("general_motion")
    assert type(make_sensor(cfg, build_scenario(cfg))) is PointSensor
    cfg = load_scenario("general_motion", {"measurement.latency_frames": 2,
                                           "measurement.latency_jitter_frames": 1})
    s = make_sensor(cfg, build_scenario(cfg))
    assert type(s) is DelayedSensor and type(s.sensor) is PointSensor
    assert (s.latency_frames, s.jitter_frames) == (2, 1)


@pytest.mark.parametrize("overrides,key", [
    ({"measurement.latency_frames": -1}, "measurement.latency_frames"),
    ({"measurement.latency_frames": 31}, "measurement.latency_frames"),
    ({"measurement.latency_frames": 1.5}, "measurement.latency_frames"),
    ({"measurement.latency_frames": "two"}, "measurement.latency_frames"),
    ({"measurement.latency_jitter_frames": -3}, "measurement.latency_jitter_frames"),
    ({"measurement.latency_frames": 20, "measurement.latency_jitter_frames": 11},
     "measurement.latency_jitter_frames"),
    ({"controller.gain_scale": 0.0}, "controller.gain_scale"),
    ({"controller.gain_scale": -2.0}, "controller.gain_scale"),
    ({"controller.gain_scale": 1e4}, "controller.gain_scale"),
    ({"controller.gain_scale": "big"}, "controller.gain_scale"),
])
def test_bad_latency_and_gain_scale_name_file_and_key(overrides, key):
    cfg = load_scenario("general_motion")
    with pytest.raises(ConfigError) as err:
        with_overrides(cfg, overrides, source="my.yaml")
    assert str(err.value).startswith(f"my.yaml: {key}: "), str(err.value)


def test_closed_loop_command_uses_the_measurement_of_frame_k_minus_d():
    """Through tfvs servo: the logged measurement of frame k is the true view of frame
    k - d, and the twist is IBVS's (a memoryless law) on that view."""
    d = 2
    ds, ref, res = servo_run("general_motion", {"measurement.latency_frames": d,
                                                "stop.max_iterations": 40},
                             method="ibvs")
    tr = res.trajectory
    scn = ds.scenario
    from tfvs_cli.pipeline.servo import build_task

    ctl = make_controller("ibvs", build_task(ds, ref))
    K_inv = np.linalg.inv(scn.K_used)
    for k in (0, 1, 2, 5, 17, 39):
        j = max(k - d, 0)
        # the sensor's projection (world/batch.py, the lockstep engine's stage): bit for bit
        uv, Z = batch.project(tr["w_T_c"][j][None], scn.points_w[None], scn.camera.K[None])
        uv, Z = uv[0], Z[0]
        np.testing.assert_array_equal(tr["uv_meas"][k], uv)
        u = ctl.step(Observation(k, scn.dt, pixels_to_normalized(uv, K_inv), Z_c=Z))
        np.testing.assert_allclose(tr["twist"][k], u.twist, rtol=0, atol=1e-12)
    # the first d + 1 commands are the same (the first measurement)
    np.testing.assert_array_equal(tr["twist"][0], tr["twist"][d])
    assert np.abs(tr["twist"][d + 1] - tr["twist"][0]).max() > 1e-6


def test_closest_approach_is_read_off_the_camera_path_not_the_delayed_view():
    """min_border_distance_px describes where the camera went: the minimum over the true
    views of the frames run, frame k's own view (not the view of frame k - d the controller
    got); with d = 0 it is the same number."""
    d, n = 4, 14  # PBVS from 178 deg: the points approach the border over these frames
    runs = {lat: servo_run("pure_rotation_178", {"measurement.latency_frames": lat,
                                                 "stop.max_iterations": n}, method="pbvs")
            for lat in (0, d)}
    for lat, (ds, _, res) in runs.items():
        scn = ds.scenario
        uv, _ = batch.project(np.asarray(res.trajectory["w_T_c"]),
                              np.repeat(scn.points_w[None], n, axis=0),
                              np.repeat(scn.camera.K[None], n, axis=0))
        border = batch.border_distance(uv, scn.camera.width, scn.camera.height).min(axis=1)
        assert res.summary["min_border_distance_px"] == float(border.min()), lat
        if lat:
            # the delayed views miss the last d frames: here the camera was closest at the end
            assert float(border[:n - d].min()) > float(border.min()) + 1.0


# --- gain scale ---------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("seed", range(3))
def test_gain_scale_multiplies_every_loop_gain_and_the_initial_twist(method, seed):
    """The first twist of every method is linear in its loop gains, so it scales exactly."""
    sc, w_T_c = random_scene(np.random.default_rng(seed))
    base = load_scenario("general_motion")
    gains = {g: 0.1 + 0.05 * i for i, g in enumerate(LOOP_GAINS[method])}
    key = f"controller.params.{method}"
    twists = {}
    for s in (1.0, 2.5, 40.0):
        cfg = with_overrides(base, {key: gains, "controller.gain_scale": s})
        params = cfg.controller.of(method)
        for g, v in gains.items():
            assert params[g] == pytest.approx(s * v, rel=1e-15)
        ctl = make_controller(method, sc.task, params)
        for g, v in gains.items():
            assert getattr(ctl, g) == pytest.approx(s * v, rel=1e-15)
        twists[s] = ctl.step(sc.observe(w_T_c)).twist
    assert np.linalg.norm(twists[1.0]) > 1e-3
    for s in (2.5, 40.0):
        np.testing.assert_allclose(twists[s], s * twists[1.0], rtol=1e-12,
                                   atol=1e-12 * s * np.linalg.norm(twists[1.0]))


def test_gain_scale_fills_defaults_and_leaves_other_parameters():
    cfg = with_overrides(load_scenario("general_motion"), {"controller.gain_scale": 3.0})
    p = cfg.controller.of("proposed")
    assert (p["k1"], p["k2"], p["k3"]) == (pytest.approx(0.45), pytest.approx(0.9), 1.0)
    assert p["d_star_hat0"] == 0.4
    ib = cfg.controller.of("ibvs")  # no parameters set: the class defaults, scaled
    assert ib == {"k": pytest.approx(3.0 * method_parameters("ibvs")["k"])}
    # scale 1 changes nothing
    assert load_scenario("general_motion").controller.of("ibvs") == {}


# --- first-order bounds -------------------------------------------------------------------


def spectral_radius(g: float, d: int) -> float:
    """Largest |z| of z^{d+1} - z^d + g = 0, the loop x_{k+1} = x_k - g x_{k-d}."""
    coeffs = np.zeros(d + 2)
    coeffs[0], coeffs[1] = 1.0, -1.0
    coeffs[-1] += g  # d = 0: z - 1 + g
    return float(np.abs(np.roots(coeffs)).max())


@pytest.mark.parametrize("d", range(0, 9))
def test_discrete_bound_closed_form_against_the_roots(d):
    g = discrete_gain_bound(d)
    assert spectral_radius(g, d) == pytest.approx(1.0, abs=1e-9)
    assert spectral_radius(g * (1 - 1e-4), d) < 1.0 < spectral_radius(g * (1 + 1e-4), d)
    # the largest stable gain by bisection on the roots agrees with the closed form
    lo, hi = 1e-6, 2.5
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spectral_radius(mid, d) < 1.0 else (lo, mid)
    assert lo == pytest.approx(g, rel=1e-9)
    # below the continuous bound pi/(2d); 2 sin x <= 2x = pi/(2d+1) (the continuous bound
    # at tau = (d + 1/2) dt), within x^2/6 of it
    x = math.pi / (2 * (2 * d + 1))
    assert g < continuous_gain_bound(d)
    assert 2 * x * (1 - x * x / 6) <= g <= 2 * x


def test_discrete_bound_against_a_simulated_recursion():
    """The recursion itself decays just below the bound and grows just above it."""
    for d in (0, 1, 2, 4):
        g = discrete_gain_bound(d)
        for factor, decays in ((0.97, True), (1.03, False)):
            x = [1.0] * (d + 1)
            for _ in range(3000):
                x.append(x[-1] - factor * g * x[-1 - d])
            assert (abs(x[-1]) < 1e-3) is decays, (d, factor, x[-1])
    assert discrete_gain_bound(0) == pytest.approx(2.0)
    assert discrete_gain_bound(1) == pytest.approx(1.0)
    assert math.isinf(continuous_gain_bound(0))
    with pytest.raises(ValueError):
        discrete_gain_bound(-1)


# --- the study ----------------------------------------------------------------------------


def test_margins_take_the_contiguous_converging_range():
    runs = pd.DataFrame({
        "scenario": "s", "method": "pbvs", "delay_frames": 1,
        "gain_scale": [1.0, 2.0, 4.0, 8.0, 16.0],
        "converged": [True, True, False, True, False],
        "status": ["converged", "converged", "feature_loss", "converged", "feature_loss"],
        "err_T": [1e-9, 2e-9, 0.5, 3e-9, 0.9], "err_R": [1e-9] * 5, "iterations": [9, 8, 3, 7, 2],
    })
    m = margins(runs, {"pbvs": (0.3, 1 / 30)}).iloc[0]
    assert (m["s_max"], m["s_fail"], m["fail_status"], m["converged_above"]) == \
        (2.0, 4.0, "feature_loss", 1)
    assert (m["err_T"], m["iterations"]) == (2e-9, 8)
    assert m["s_discrete"] == pytest.approx(1.0 / 0.01)
    assert m["ratio"] == pytest.approx(2.0 / 100.0)


def test_method_gains_of_the_shipped_study():
    """λ of the prediction: each method's largest loop gain at scale 1 (scenario values,
    else the controller's defaults), whatever scale the first run has."""
    from tfvs_cli.config.study import load_study

    st = load_study(str(ROOT / "configs/studies/delay_margins.yaml"))
    assert method_gains(st) == {m: (pytest.approx(0.3), pytest.approx(1 / 30))
                                for m in ("proposed", "tensor-pose", "ibvs", "pbvs", "2.5d")}
    d = {"name": "g", "scenarios": [str(ROOT / "configs/scenarios/general_motion.yaml")],
         "methods": ["proposed", "homography"],
         "overrides": {"controller.params.proposed": {"k1": 0.7, "k2": 0.2}},
         "perturbation": {"type": "latency", "frames": [0], "gain_scales": [5.0, 1.0]}}
    assert method_gains(validate_study(d, "g.yaml")) == {
        "proposed": (0.7, pytest.approx(1 / 30)),
        "homography": (method_parameters("homography")["lambda_v"], pytest.approx(1 / 30))}


def test_loop_rates_match_the_closed_forms():
    """Linearised at the goal: IBVS and PBVS are first-order loops of rate k on all six
    axes; the proposed law has rate k2 in rotation and k1/d* in translation (e_T = T̄
    columns scale as 1/d*, (25), (28)); Method 3 k_w and k_v d̂*/d*."""
    from tfvs_cli.pipeline.record import teach
    from tfvs_cli.pipeline.reference import compute_reference, true_d_star

    cfg = load_scenario("general_motion", {"initial_error.translation_m": [-0.2, 0.18, 0.1],
                                           "initial_error.rotation_deg": [10, 8, 9]})
    ds, _ = teach(cfg)
    d_star = true_d_star(ds, compute_reference(ds))
    tol = 1e-6
    for method, params, expected in (
            ("ibvs", {"k": 0.4}, [0.4] * 6),
            ("pbvs", {"k": 0.25}, [0.25] * 6),
            ("proposed", {"k1": 0.15, "k2": 0.5}, [0.15 / d_star] * 3 + [0.5] * 3),
            ("tensor-pose", {"k_v": 0.2, "k_w": 0.35, "d_star_hat": 0.4},
             [0.2 * 0.4 / d_star] * 3 + [0.35] * 3)):
        c = with_overrides(cfg, {f"controller.params.{method}": params})
        mu = loop_rates(c, method)
        np.testing.assert_allclose(mu.imag, 0.0, atol=tol)
        np.testing.assert_allclose(mu.real, sorted(expected), rtol=tol, err_msg=method)


def test_tiny_latency_study_end_to_end(tmp_path, monkeypatch):
    """PBVS near the goal: at delay 1 the first-order bound is s < 100 (g = 0.01 s);
    the sweep 50, 80, 125 converges at 50 and 80 and fails at 125."""
    monkeypatch.chdir(tmp_path)
    d = {"name": "tiny_delay",
         "scenarios": [{"path": str(ROOT / "configs/scenarios/general_motion.yaml"),
                        "label": "near_goal",
                        "overrides": {"initial_error.translation_m": [-0.057, 0.053, 0.03],
                                      "initial_error.rotation_deg": [3.1, 2.4, 2.7]}}],
         "overrides": {"stop.max_iterations": 400},
         "methods": ["pbvs"],
         "perturbation": {"type": "latency", "frames": [1], "gain_scales": [50, 80, 125]},
         "output": "reports/tiny_delay", "executor": {"type": "serial"},
         "figures": {"keep": "none"}}
    st = validate_study(d, "tiny.yaml")
    assert st.kind == "latency" and st.n_runs == 3
    res = run_and_report(st)
    runs = pd.read_csv(res.output / "runs.csv")
    assert runs.set_index("gain_scale")["status"].to_dict() == \
        {50: "converged", 80: "converged", 125: "feature_loss"}
    md = (res.output / "table.md").read_text()
    assert "## Delay margins" in md and "## Protocol" in md
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in md.splitlines()
            if line.startswith("| pbvs")]
    full = next(r for r in rows if len(r) == 15)  # the margins table
    assert full[:5] == ["pbvs", "1", "80", "125", "feature_loss"]
    assert full[9] == "100"  # s_disc: 2 sin(pi/6) / (0.3 / 30)
    assert full[12:15] == ["0.3", "100", "0.8"]  # μ = k for PBVS, so s_lin = s_disc
    info: dict = {}
    png = stability_boundary(st, runs, tmp_path / "b.png", "t", info=info)
    assert png.exists() and (res.output / "stability_boundary.png").exists()
    assert info["drawn"][("near_goal", "pbvs")] == {"delay": [1], "s_max": [80.0],
                                                    "s_fail": [125.0],
                                                    "s_linear": [pytest.approx(100.0)]}
    assert info["drawn"][("first_order", 0.3)]["discrete"] == [pytest.approx(100.0)]
