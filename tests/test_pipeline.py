"""record -> generate-reference -> servo on the free camera, end to end, with numbers."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from tfvs_cli.cli.app import app
from tfvs_cli.config.scenario import ConfigError, load_config, validate_config, with_overrides
from tfvs_cli.control.base import Observation, Task
from tfvs_cli.control.proposed import ProposedController
from tfvs_cli.geometry import add_pixel_noise, skew
from tfvs_cli.logs import read_log
from tfvs_cli.pipeline.record import teach
from tfvs_cli.pipeline.reference import compute_reference
from tfvs_cli.pipeline.servo import run_servo
from tfvs_cli.reference import generate_reference
from tfvs_cli.tensor import error_features, estimate_tensor, normalize_tensors
from tfvs_cli.world.scenario import build_scenario, view_of

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "configs" / "scenarios"
runner = CliRunner()


@pytest.fixture(scope="module")
def pure_translation_run(tmp_path_factory):
    """The CLI end to end on Table 1's pure translation case (281 frames)."""
    d = tmp_path_factory.mktemp("e2e")
    ds, ref, log = d / "pt.mcap", d / "pt.reference.yaml", d / "run.mcap"
    r = runner.invoke(app, ["record", str(SCENARIOS / "pure_translation.yaml"), "--out", str(ds)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["generate-reference", str(ds), "--out", str(ref)])
    assert r.exit_code == 0, r.output
    assert "Algorithm 2" in r.output
    r = runner.invoke(app, ["servo", str(ds), "--reference", str(ref), "--out", str(log),
                            "--json", "--no-progress"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.splitlines()[0])
    return ds, ref, log, summary


def test_cli_end_to_end_converges_and_log_agrees(pure_translation_run):
    _, _, log_path, s = pure_translation_run
    for key in ("converged", "iterations", "final_translation_error_m",
                "final_rotation_error_rad", "final_feature_error", "final_feature_error_px",
                "log_path"):
        assert key in s
    assert s["converged"] and s["status"] == "converged"
    assert s["final_translation_error_m"] < 1e-6
    assert s["final_rotation_error_rad"] < 1e-6
    assert set(s["final_feature_error"]) == {"err_T", "err_R", "err_I"}
    log = read_log(log_path)
    assert not log.truncated
    (_, summary), = log.messages("/run/summary")
    assert summary["iterations"] == s["iterations"]
    errors = log.messages("/servo/errors")
    assert len(errors) == s["iterations"]
    assert errors[-1][1]["translation_error_m"] < 1e-6
    # V (39) never increases beyond rounding
    V = np.array([m["V"] for _, m in log.messages("/servo/lyapunov")])
    assert np.max(np.diff(V)) <= 1e-12 * V[0]
    # ... and tends to the d~* term alone: d^* need not converge to d* (section 5.1)
    lyap = log.messages("/servo/lyapunov")[-1][1]
    d_hat = log.messages("/servo/adaptive")[-1][1]["d_star_hat"]
    assert V[-1] == pytest.approx((lyap["d_star_true"] - d_hat) ** 2 / 2.0, abs=1e-9 * V[0])
    # pure translation: no rotation commanded, straight camera path
    w = np.array([m["w"] for _, m in log.messages("/servo/twist")])
    assert np.abs(w).max() < 1e-9
    p = np.array([np.array(m["w_T_c"])[:3, 3] for _, m in log.messages("/truth/pose")])
    seg = p[-1] - p[0]
    dev = np.linalg.norm(np.cross(p - p[0], seg / np.linalg.norm(seg)), axis=1).max()
    assert dev < 0.01 * np.linalg.norm(seg)
    # the 27 tensor values, the Q columns and the twist are all in the log
    (_, t0), = log.messages("/servo/tensor")[:1]
    assert np.array(t0["T_bar"]).shape == (3, 3, 3) and len(t0["Q_cols"]) == 6
    assert {"/tf", "/camera/points", "/camera/calibration", "/servo/adaptive"} <= set(log.topics)


def test_replay_reproduces_every_twist(pure_translation_run):
    _, _, log_path, _ = pure_translation_run
    r = runner.invoke(app, ["evaluate", "--replay", str(log_path)])
    assert r.exit_code == 0, r.output
    assert "largest twist difference 0.000e+00" in r.output


def test_truncated_log_reads_up_to_last_complete_record(pure_translation_run, tmp_path):
    _, _, log_path, _ = pure_translation_run
    full = read_log(log_path)
    data = log_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    part = read_log(cut)
    assert part.truncated and not full.truncated
    n_full = len(full.messages("/servo/twist"))
    n_part = len(part.messages("/servo/twist"))
    assert 0 < n_part < n_full
    # what was recovered is a prefix of the complete log, bit for bit
    assert [m for _, m in part.messages("/servo/twist")] == \
        [m for _, m in full.messages("/servo/twist")][:n_part]


def test_large_rotation_turns_about_the_optical_axis_only():
    cfg = load_config(SCENARIOS / "large_rotation.yaml")
    ds, _ = teach(cfg)
    res = run_servo(ds, compute_reference(ds), keep_trajectory=True)
    assert res.converged
    w = res.trajectory["twist"][:, 3:]
    moving = np.abs(w[:, 2]) > 1e-6
    assert np.all(np.abs(w[moving, :2]).max(axis=1) < 0.01 * np.abs(w[moving, 2]))
    assert res.summary["final_rotation_error_rad"] < 1e-6


def test_proposed_law_against_explicit_twin():
    """(35)-(36) written out again, independently of tfvs_cli.control."""
    cfg = validate_config({"initial_error": {"translation_m": [-0.2, 0.1, 0.2],
                                             "rotation_deg": [10, -5, 30]}})
    scn = build_scenario(cfg)
    rng = np.random.default_rng(3)
    norm = scn.camera.pixels_to_normalized
    m_d = norm(view_of(scn, scn.w_T_d)[0])
    m_i = norm(view_of(scn, scn.w_T_i)[0])
    ref = generate_reference(m_i, m_d)
    k1, k2, k3, d0, dt = 0.7, 0.4, 2.0, 0.3, 1 / 30
    ctl = ProposedController(Task(ref, m_d, m_i), k1=k1, k2=k2, k3=k3, d_star_hat0=d0)
    d_hat = d0
    for k in range(5):
        m_c = norm(add_pixel_noise(view_of(scn, scn.w_T_i)[0], 0.5, rng))
        out = ctl.step(Observation(k, dt, m_c))
        # twin
        T_bar, Q_bar = normalize_tensors(estimate_tensor(ref.m_s, m_c, m_d), ref.d_R_s,
                                         ref.d_t_s)
        sel = ref.elements
        e_T, e_Q, _ = error_features(T_bar, Q_bar, ref.T_bar_d, ref.Q_bar_d, sel)
        L = np.vstack([skew(Q_bar[0][:, sel.l1]), skew(Q_bar[1][:, sel.l2])])
        w = -k2 * np.linalg.pinv(L) @ e_Q
        S = skew(T_bar[0][:, sel.l])
        v = (-k1 * e_T - d_hat * S @ w) / ref.d_R_s[sel.l, 0]
        np.testing.assert_allclose(out.twist, np.concatenate([v, w]), atol=1e-10)
        assert out.diag.d_star_hat == pytest.approx(d_hat, abs=1e-14)
        d_hat = d_hat + dt * k3 * e_T @ S @ w
    assert ctl.d_star_hat == pytest.approx(d_hat, abs=1e-12)


@pytest.mark.parametrize("patch, key", [
    ({"camera": {"fxx": 1}}, "camera.fxx: unknown key"),
    ({"camera": {"fx": "big"}}, "camera.fx: expected a number"),
    ({"camera": {"rate_hz": -3}}, "camera.rate_hz: must be >= 1.0"),
    ({"initial_error": {"translation_m": [0, 1]}}, "initial_error.translation_m: expected 3"),
    ({"plant": {"type": "hexapod"}}, "plant.type: must be one of free, arm"),
    ({"scene": {"points": [[0, 0, i] for i in range(3)]}}, "scene.points: at least 8 points"),
    ({"seed": True}, "seed: expected an integer"),
])
def test_config_validation_names_file_and_key(tmp_path, patch, key):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(patch))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert str(path) in str(exc.value) and key in str(exc.value)
    out = tmp_path / "never.mcap"
    r = runner.invoke(app, ["record", str(path), "--out", str(out)])
    assert r.exit_code == 2
    assert key in r.output and len(r.output.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob("*.part"))


def test_bad_inputs_exit_2(tmp_path):
    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_text("hello")
    for args in (["servo", str(not_mcap)], ["generate-reference", str(tmp_path / "none.mcap")],
                 ["evaluate", "--replay", str(not_mcap)], ["record", str(tmp_path / "no.yaml")]):
        r = runner.invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert "error" in r.output and "Traceback" not in r.output


def test_pure_rotation_requires_real_reference_points(tmp_path):
    cfg = load_config(SCENARIOS / "pure_rotation_178.yaml")
    assert cfg.reference.real_points
    cfg = with_overrides(cfg, {"reference.real_points": False})
    ds, _ = teach(cfg)
    with pytest.raises(ValueError, match="pure rotation"):
        compute_reference(ds)
    cfg = with_overrides(cfg, {"reference.real_points": True})
    ref = compute_reference(teach(cfg)[0])
    assert ref.pose.case == "pure_rotation" and not ref.virtual


def test_same_seed_same_numbers_bit_for_bit():
    cfg = load_config(SCENARIOS / "general_motion.yaml")
    cfg = with_overrides(cfg, {"measurement.pixel_noise_std": 1.0})
    cfg = with_overrides(cfg, {"stop.max_iterations": 60})
    runs = []
    for _ in range(2):
        ds, _ = teach(cfg)
        runs.append(run_servo(ds, compute_reference(ds), keep_trajectory=True).trajectory)
    np.testing.assert_array_equal(runs[0]["twist"], runs[1]["twist"])
    cfg = with_overrides(cfg, {"seed": 1})
    ds, _ = teach(cfg)
    other = run_servo(ds, compute_reference(ds), keep_trajectory=True).trajectory
    assert not np.array_equal(other["twist"], runs[0]["twist"])


def test_sigterm_leaves_a_readable_log(pure_translation_run, tmp_path):
    ds, ref, _, _ = pure_translation_run
    cfg = load_config(SCENARIOS / "general_motion.yaml")
    cfg = with_overrides(cfg, {"stop.max_iterations": 100000})
    cfg = with_overrides(cfg, {"stop.error_tol": 0.0})
    cfg_path = tmp_path / "long.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg.dump()))
    long_ds = tmp_path / "long.mcap"
    assert runner.invoke(app, ["record", str(cfg_path), "--out", str(long_ds)]).exit_code == 0
    log = tmp_path / "killed.mcap"
    tfvs = shutil.which("tfvs", path=os.path.dirname(sys.executable))
    cmd = [tfvs] if tfvs else [sys.executable, "-m", "tfvs_cli"]
    proc = subprocess.Popen(cmd + ["servo", str(long_ds), "--out", str(log), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    time.sleep(3.0)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 130  # interrupted, as every command
    assert b"interrupted" in out
    contents = read_log(log)
    assert not contents.truncated
    (_, summary), = contents.messages("/run/summary")
    assert summary["status"] == "interrupted"
    n_twists = len(contents.messages("/servo/twist"))
    assert n_twists > 10
    assert summary["iterations"] - n_twists in (0, 1)  # the interrupted frame may be unlogged


def test_servo_refuses_a_reference_of_another_dataset(pure_translation_run, tmp_path):
    ds, ref, _, _ = pure_translation_run
    other = tmp_path / "lr.mcap"
    assert runner.invoke(app, ["record", str(SCENARIOS / "large_rotation.yaml"),
                               "--out", str(other)]).exit_code == 0
    r = runner.invoke(app, ["servo", str(other), "--reference", str(ref), "--no-progress"])
    assert r.exit_code == 2
    assert "generated from another dataset" in r.output


@pytest.mark.parametrize("edit, key", [
    (lambda d: d.update(cheirality="abc"), "cheirality"),
    (lambda d: d.update(provenance=[1]), "provenance"),
    (lambda d: d["elements"].update(l=7), "elements.l"),
    (lambda d: d.update(d_t_s=[0.0, 0.0, 0.0]), "d_t_s"),
    (lambda d: d["d_R_s"][0].__setitem__(0, float("nan")), "d_R_s[0][0]"),
    (lambda d: d.update(d_R_s=[[2.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]), "d_R_s"),
    (lambda d: d.update(T_bar_d=[[[0.0] * 3] * 3] * 2), "T_bar_d"),
    (lambda d: d.pop("m_s"), "m_s"),
    (lambda d: d.update(format=2), "format"),
])
def test_a_damaged_reference_file_is_refused_naming_the_key(pure_translation_run, tmp_path,
                                                           edit, key):
    """Every entry of a reference YAML is checked on reading: exit 2, file and key named."""
    ds_path, ref_path, _, _ = pure_translation_run
    doc = yaml.safe_load(Path(ref_path).read_text())
    edit(doc)
    bad = tmp_path / "bad.reference.yaml"
    bad.write_text(yaml.safe_dump(json.loads(json.dumps(doc))))  # no shared lists: no aliases
    r = runner.invoke(app, ["servo", str(ds_path), "--reference", str(bad), "--out",
                            str(tmp_path / "never.mcap")])
    assert r.exit_code == 2, r.output
    assert f"{bad}: {key}" in r.output, r.output
    assert not (tmp_path / "never.mcap").exists()


def test_a_point_leaving_the_image_while_servoing_is_a_feature_loss():
    """OutOfView at a taught pose is the start's failure; while servoing it is the method's:
    status feature_loss, counted in the success rate."""
    cfg = with_overrides(load_config(SCENARIOS / "near_omega2.yaml"),
                         {"initial_error.rotation_deg": [0.0, 0.0, 174.0],
                          "controller.method": "tensor-all", "stop.max_iterations": 400})
    ds, _ = teach(cfg)
    res = run_servo(ds, compute_reference(ds))
    assert res.summary["status"] == "feature_loss", res.summary["message"]
    assert "left the image" in res.summary["message"]
    assert 100 < res.summary["iterations"] < 400


@pytest.mark.slow
def test_a_signal_at_any_moment_of_start_up_leaves_no_log_or_a_whole_one(pure_translation_run,
                                                                        tmp_path):
    """SIGTERM from 0 s to shortly after the moment `tfvs servo` creates its log: either no
    log was created yet, or the log is whole (not truncated) and ends with a summary; never a
    0-byte log. The window is measured first (start-up time depends on the machine's load)."""
    ds, ref, _, _ = pure_translation_run
    tfvs = shutil.which("tfvs", path=os.path.dirname(sys.executable))
    cmd = [tfvs] if tfvs else [sys.executable, "-m", "tfvs_cli"]

    def start(log):
        return subprocess.Popen(cmd + ["servo", str(ds), "--reference", str(ref), "--out",
                                       str(log), "--no-progress"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    probe = start(tmp_path / "probe.mcap")
    t0 = time.monotonic()
    while not (tmp_path / "probe.mcap").exists() and probe.poll() is None:
        time.sleep(0.005)
    t_log = time.monotonic() - t0
    probe.send_signal(signal.SIGTERM)
    probe.communicate(timeout=60)
    (tmp_path / "probe.mcap").unlink(missing_ok=True)
    outcomes = []
    for i, delay in enumerate(np.linspace(0.0, t_log + 0.4, 9)):
        log = tmp_path / f"r{i}.mcap"
        proc = start(log)
        time.sleep(delay)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        assert b"Traceback" not in err, err.decode()
        # -SIGTERM: the signal landed while no Python handler was installed: at interpreter
        # start-up, with nothing written yet, or at its exit after the run had finished
        # (the interpreter restores the default actions), with the log whole and converged
        assert proc.returncode in (0, 130, -signal.SIGTERM), (delay, proc.returncode)
        assert not list(tmp_path.glob("*.part"))
        if proc.returncode == -signal.SIGTERM and log.exists():
            (_, summary), = read_log(log).messages("/run/summary")
            assert summary["status"] == "converged"
        if not log.exists():
            outcomes.append("no log")
            continue
        assert log.stat().st_size > 0
        contents = read_log(log)
        assert not contents.truncated
        (_, summary), = contents.messages("/run/summary")
        assert summary["status"] in ("interrupted", "converged")
        # a run interrupted before its first frame has no frame channel, hence no twists
        twists = contents.messages("/servo/twist") if "/servo/twist" in contents.channels \
            else []
        assert summary["iterations"] == len(twists)
        outcomes.append(summary["status"])
    assert "interrupted" in outcomes, (t_log, outcomes)  # the signals did land during the run


def test_progress_is_a_bar_on_a_terminal_and_a_few_lines_elsewhere(monkeypatch, capsys):
    from tfvs_cli.pipeline import progress

    monkeypatch.setattr(progress.sys.stderr, "isatty", lambda: False, raising=False)
    now = [0.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    bar = progress.progress_bar(100, "servo proposed", "frame")
    for t in (1.0, 2.0, 11.0, 12.0, 13.0, 25.0):  # one update per moment, 10 frames each
        now[0] = t
        bar.update(10)
    bar.set_postfix(error="1.0e-03")
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    # a line once 10 s have passed since the last one, and one at the end; not one per update
    assert lines == ["servo proposed: 30/100 frames", "servo proposed: 60/100 frames",
                     "servo proposed: 60/100 frames (error=1.0e-03)"]


def test_the_reference_text_is_safe_dumps_text(monkeypatch):
    """The reference YAML goes through libyaml's emitter (a run log's header carries it):
    the same text as PyYAML's pure-Python ``safe_dump``, for a fresh reference and for the
    shipped ones."""
    from conftest import load_scenario

    from tfvs_cli.pipeline import reference as reference_module
    from tfvs_cli.pipeline.record import teach
    from tfvs_cli.pipeline.reference import compute_reference, reference_to_text

    ds, _ = teach(load_scenario("general_motion"))
    ref = compute_reference(ds)
    fast = reference_to_text(ref, dataset=ds.path, provenance=ds.provenance)
    monkeypatch.setattr(reference_module, "_DUMPER", yaml.SafeDumper)
    assert fast == reference_to_text(ref, dataset=ds.path, provenance=ds.provenance)
    shipped = sorted((Path(__file__).resolve().parents[1] / "datasets").glob("*.reference.yaml"))
    assert shipped
    for path in shipped:
        doc = yaml.safe_load(path.read_text())
        assert yaml.dump(doc, Dumper=yaml.CSafeDumper, sort_keys=False, width=100) == \
            yaml.safe_dump(doc, sort_keys=False, width=100)
