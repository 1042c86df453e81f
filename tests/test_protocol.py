"""The noise protocol, the recommended preset, out-of-view starts, overshoot and the gain rule
of the comparison study: what every reported number is measured under."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tfvs_cli.config.scenario import (
    ConfigError,
    load_config,
    noise_protocol,
    validate_config,
    with_overrides,
)
from tfvs_cli.config.study import apply_overrides, load_study, validate_study
from tfvs_cli.control.base import Observation
from tfvs_cli.control.registry import make_controller
from tfvs_cli.geometry import pixels_to_normalized, se3_inverse, so3_exp, so3_log
from tfvs_cli.pipeline.record import load_dataset, record_dataset, teach
from tfvs_cli.pipeline.reference import compute_reference
from tfvs_cli.pipeline.servo import build_task
from tfvs_cli.reports.protocol import protocol_lines
from tfvs_cli.reports.tables import summary_table
from tfvs_cli.studies import metrics as M
from tfvs_cli.studies.spec import expand_runs
from tfvs_cli.world.scenario import view_of

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "configs" / "scenarios" / "general_motion.yaml"


def _cfg(**measurement):
    return with_overrides(load_config(SCENARIO),
                          {f"measurement.{k}": v for k, v in measurement.items()})


# --- measurement.desired_noise_std ---------------------------------------------------------


def test_desired_noise_null_is_the_servo_noise_bit_for_bit():
    a, _ = teach(_cfg(pixel_noise_std=1.0))
    b, _ = teach(_cfg(pixel_noise_std=1.0, desired_noise_std=1.0))
    assert np.array_equal(a.desired.uv, b.desired.uv)
    assert np.array_equal(a.initial.uv, b.initial.uv)
    uv_true = view_of(a.scenario, a.desired.w_T_c)[0]
    assert 0.3 < np.std(a.desired.uv - uv_true) < 2.0  # it is noisy


def test_desired_noise_zero_gives_the_exact_desired_image():
    ds, _ = teach(_cfg(pixel_noise_std=1.0, desired_noise_std=0.0))
    scn = ds.scenario
    assert np.array_equal(ds.desired.uv, view_of(scn, scn.w_T_d)[0])
    err_i = ds.initial.uv - view_of(scn, scn.w_T_i)[0]
    assert 0.3 < np.std(err_i) < 2.0  # F_i keeps its noise


def test_desired_noise_combines_with_teach_frames():
    # 400 averaged frames of 2 px on m_d only: the mean error falls as 2/sqrt(400) = 0.1 px
    ds, _ = teach(_cfg(pixel_noise_std=0.0, desired_noise_std=2.0, teach_frames=400))
    scn = ds.scenario
    err_d = ds.desired.uv - view_of(scn, scn.w_T_d)[0]
    assert 0.05 < np.std(err_d) < 0.2
    # the mean of 400 exact copies: round-off only
    np.testing.assert_allclose(ds.initial.uv, view_of(scn, scn.w_T_i)[0], atol=1e-10)


def test_real_reference_points_follow_the_desired_protocol():
    # F* is a taught view: exact under the paper's protocol
    cfg = _cfg(pixel_noise_std=1.0, desired_noise_std=0.0)
    cfg = with_overrides(cfg, {"reference.real_points": True})
    ds, _ = teach(cfg)
    ref_exact = compute_reference(ds)
    cfg2 = _cfg(pixel_noise_std=1.0, desired_noise_std=0.0)
    cfg2 = with_overrides(cfg2, {"reference.real_points": True})
    cfg2 = with_overrides(cfg2, {"measurement.pixel_noise_std": 1.0})
    ref_again = compute_reference(teach(cfg2)[0])
    assert np.array_equal(ref_exact.m_s, ref_again.m_s)
    cfg3 = _cfg(pixel_noise_std=1.0, desired_noise_std=1.0)
    cfg3 = with_overrides(cfg3, {"reference.real_points": True})
    assert not np.allclose(compute_reference(teach(cfg3)[0]).m_s, ref_exact.m_s, atol=1e-6)


def test_desired_noise_is_refused_in_the_image_mode():
    data = {"camera": {"mode": "image"}, "measurement": {"desired_noise_std": 0.0}}
    with pytest.raises(ConfigError, match="f.yaml: measurement.desired_noise_std: applies"):
        validate_config(data, "f.yaml")


def test_noise_protocol_is_in_the_dataset_metadata(tmp_path):
    cfg = _cfg(pixel_noise_std=1.0, desired_noise_std=0.0)
    path = record_dataset(cfg, tmp_path / "d.mcap")
    prov = load_dataset(path).provenance
    assert prov["noise_protocol"] == noise_protocol(cfg)
    assert "1 px on the initial view" in prov["noise_protocol"]
    assert "0 px on the taught desired view" in prov["noise_protocol"]


def test_desired_noise_works_as_a_study_override():
    d = {"scenarios": [str(SCENARIO)], "methods": ["proposed"],
         "overrides": {"measurement.desired_noise_std": 0.0},
         "perturbation": {"type": "pixel_noise", "sigma_px": [1.0]}, "seeds": 2}
    runs = expand_runs(validate_study(d, "s.yaml"))
    assert all(r.cfg.measurement.desired_noise_std == 0.0 for r in runs)
    assert all(r.twin_key is None for r in runs)  # seeded: no seed-free reuse
    d["overrides"] = {"measurement.desired_noise_std": -1.0}
    with pytest.raises(ConfigError, match="desired_noise_std: must be >= 0"):
        validate_study(d, "s.yaml")


# --- the recommended preset ---------------------------------------------------------------


def test_recommended_preset_sets_its_keys_unless_given():
    cfg = validate_config({"preset": "recommended"}, "f.yaml")
    assert cfg.controller.params.proposed.estimator == "design-gn"
    assert cfg.measurement.teach_frames == 30 and cfg.reference.refine_pose
    cfg = validate_config({"preset": "recommended", "measurement": {"teach_frames": 5}}, "f")
    assert cfg.measurement.teach_frames == 5
    assert validate_config(cfg, "again") == cfg  # resolving twice changes nothing
    for bad in ("best", ["recommended"], 3):
        with pytest.raises(ConfigError, match="f.yaml: preset: must be one of recommended"):
            validate_config({"preset": bad}, "f.yaml")


def test_recommended_preset_as_a_study_method():
    d = {"scenarios": [str(SCENARIO)], "seeds": 1,
         "methods": [{"label": "rec", "method": "proposed", "preset": "recommended",
                      "overrides": {"measurement.teach_frames": 10}}]}
    cfg = expand_runs(validate_study(d, "s.yaml"))[0].cfg
    assert cfg.preset == "recommended"
    assert cfg.controller.params.proposed.estimator == "design-gn"
    assert cfg.reference.refine_pose is True
    assert cfg.measurement.teach_frames == 10  # the variant's own override wins


# --- controller keys ----------------------------------------------------------------------


@pytest.mark.parametrize("controller, key", [
    ({"method": "foo"}, "controller.method"),
    ({"params": {"foo": {}}}, "controller.params.foo"),
    ({"params": {"ibvs": {"gain": 1.0}}}, "controller.params.ibvs.gain"),
    ({"params": {"ibvs": 3}}, "controller.params.ibvs"),
])
def test_controller_keys_are_checked_at_load(controller, key):
    with pytest.raises(ConfigError, match=f"f.yaml: {key}: "):
        validate_config({"controller": controller}, "f.yaml")


def test_override_of_a_method_with_a_dot_in_its_name():
    cfg = apply_overrides(load_config(SCENARIO), {"controller.params.2.5d.k": 0.2}, "s", "o")
    assert cfg["controller"]["params"]["2.5d"] == {"k": 0.2}
    cfg = with_overrides(load_config(SCENARIO), {"controller.params.2.5d": {"k": 0.1}})
    assert cfg.controller.params.of("2.5d")["k"] == 0.1


# --- statuses and success rate ------------------------------------------------------------


def test_success_rate_leaves_out_of_view_starts_out():
    study = validate_study({"scenarios": [str(SCENARIO)], "methods": ["proposed"],
                            "seeds": 5}, "s.yaml")
    runs = pd.DataFrame({
        "scenario": ["general_motion"] * 5, "method": ["proposed"] * 5,
        "converged": [True, False, False, False, True],
        "status": ["converged", "feature_loss", "out_of_view", "out_of_view", "converged"],
        "err_T": [1e-3, np.nan, np.nan, np.nan, 3e-3]})
    row = summary_table(study, runs).iloc[0]
    assert row["n"] == 5 and row["n_out_of_view"] == 2
    assert row["success_rate"] == pytest.approx(2 / 3)
    assert row["err_T_mean"] == pytest.approx(2e-3)


def test_protocol_header_names_noise_horizon_and_thresholds():
    lines = "\n".join(protocol_lines(load_study(ROOT / "configs" / "studies" / "noise.yaml")))
    assert "at most 1500 frames (50 s at 30 Hz), no early stop" in lines
    assert "final err_T < 0.01 m and err_R < 1°" in lines
    assert "pixel noise 1 px on the initial view and every servo frame, 0 px on the taught " \
           "desired view" in lines
    real = "\n".join(protocol_lines(load_study(ROOT / "configs" / "studies" /
                                               "noise_realistic.yaml")))
    assert "1 px on the initial view and every servo frame, 1 px on the taught" in real
    assert "- Visibility: a point that leaves the image ends the run." in lines
    assert "- Latency: none (each command uses the frame exposed with it)." in lines


def test_protocol_header_names_visibility_latency_and_kernels():
    from tfvs_cli import jit

    studies = ROOT / "configs" / "studies"
    pv = "\n".join(protocol_lines(load_study(studies / "convergence_map_partial.yaml")))
    # the shipped study compares the method with and without it: both protocols are stated
    assert ("partial visibility: a point's weight is 0 within 5 px of the border and 1 beyond "
            "35 px (smoothstep between)") in pv
    dm = "\n".join(protocol_lines(load_study(studies / "delay_margins.yaml")))
    assert "- Latency (frames): none (each command uses the frame exposed with it); 1 frame; " \
           "2 frames; 3 frames; 4 frames." in dm
    with jit.suspended():
        assert "- Kernels: numpy (the reference twins) in the process" in "\n".join(
            protocol_lines(load_study(studies / "noise.yaml")))
    if jit.available():
        assert f"- Kernels: compiled, {jit.describe()} in the process" in dm


# --- overshoot ----------------------------------------------------------------------------


def test_rotation_error_vectors_match_so3_log():
    rng = np.random.default_rng(3)
    w_T_d = np.eye(4)
    w_T_d[:3, :3] = so3_exp(rng.normal(size=3))
    poses, truth = [], []
    for ang in (1e-9, 0.3, 1.5, 2.9, 3.05, 3.14):
        u = rng.normal(size=3)
        tu = ang * u / np.linalg.norm(u)
        T = np.eye(4)
        T[:3, :3] = w_T_d[:3, :3] @ so3_exp(tu)
        poses.append(T)
        truth.append(tu)
    got = M.rotation_error_vectors(np.array(poses), w_T_d)
    np.testing.assert_allclose(got, np.array(truth), atol=1e-8)
    np.testing.assert_allclose(got[2], so3_log(w_T_d[:3, :3].T @ poses[2][:3, :3]), atol=1e-12)


def test_rotation_overshoot_closed_form():
    t = np.linspace(0, 10, 201)
    # r_z decays from 30 deg, swings to -7.5 deg, then settles; r_x approaches zero from above
    rz = np.deg2rad(30.0) * np.exp(-0.5 * t) * np.cos(t)
    rx = np.deg2rad(5.0) * np.exp(-t)
    th = np.stack([rx, np.zeros_like(t), rz], axis=1)
    expected = np.rad2deg(-rz.min())
    assert M.rotation_overshoot(th, th[0]) == pytest.approx(expected, rel=1e-12)
    assert 4.0 < expected < 12.0
    assert M.rotation_overshoot(np.abs(th), th[0]) == 0.0
    assert np.isnan(M.rotation_overshoot(th, np.zeros(3)))
    # a negative start: overshoot is the swing above zero
    assert M.rotation_overshoot(-th, -th[0]) == pytest.approx(expected, rel=1e-12)


# --- the comparison gain rule --------------------------------------------------------------


def test_comparison_gains_follow_the_rule():
    """Every method starts general motion at the proposed method's translational speed (1 %),
    with one gain for all its error components."""
    study = load_study(ROOT / "configs" / "studies" / "comparison.yaml")
    spec = next(r for r in expand_runs(study) if r.scenario == "general_motion")
    ds, _ = teach(spec.cfg)
    ref = compute_reference(ds)
    scn = ds.scenario
    obs = Observation(0, scn.dt, pixels_to_normalized(ds.initial.uv, np.linalg.inv(scn.K_used)),
                      Z_c=ds.initial.Z, c_T_d=se3_inverse(ds.initial.w_T_c) @ scn.w_T_d)
    given = {k.removeprefix("controller.params."): v for k, v in study.raw["overrides"].items()
             if k.startswith("controller.params.")}
    speeds = {}
    for m in ("proposed",) + tuple(given):
        params = spec.cfg.controller.params.of(m)
        tw = make_controller(m, build_task(ds, ref), params).step(obs).twist
        speeds[m] = float(np.linalg.norm(tw[:3]))
        if m != "proposed":
            assert len(set(given[m].values())) == 1, m  # one gain
            assert all(params[k] == v for k, v in given[m].items())
    assert set(speeds) == {"proposed", "homography", "tensor-all", "tensor-pose", "2.5d",
                           "ibvs", "pbvs"}
    for m, v in speeds.items():
        assert v == pytest.approx(speeds["proposed"], rel=0.01), m


def test_parameter_models_mirror_the_controllers():
    """Each method's config model has the constructor's keyword parameters and defaults."""
    from tfvs_cli.config.controllers import PARAMS
    from tfvs_cli.control.registry import METHODS, method_parameters

    assert tuple(PARAMS) == METHODS
    for m in METHODS:
        ctor = method_parameters(m)
        model = PARAMS[m]()
        assert set(model.model_dump()) == set(ctor), m
        for name, default in ctor.items():
            got = model.model_dump()[name]
            want = list(default) if isinstance(default, tuple) else default
            assert got == want, (m, name)
