"""Studies: validation, execution (serial, process pool, Dask), resume, metrics, reports, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from tfvs_cli.cli.app import app
from tfvs_cli.config.scenario import ConfigError, load_config, with_overrides
from tfvs_cli.config.study import load_study, validate_study
from tfvs_cli.geometry import make_T, so3_exp
from tfvs_cli.reports.study import run_and_report
from tfvs_cli.studies import metrics as M
from tfvs_cli.studies.runner import RUNS_JSONL, perturb_pose, read_records, run_study
from tfvs_cli.studies.spec import expand_runs
from tfvs_cli.tensor import RelativePose
from tfvs_cli.world.scenario import build_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = str(ROOT / "configs" / "scenarios" / "general_motion.yaml")
#: Columns that legitimately differ between two executions of the same run.
NONDETERMINISTIC = ("wall_s",)


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    """Study outputs go under reports/ of the working directory: a tmp one here."""
    monkeypatch.chdir(tmp_path)


def tiny(tmp_path, **extra) -> dict:
    """2 methods x 2 seeds x 30 frames with pixel noise (so that the seed matters)."""
    d = {
        "name": "tiny",
        "scenarios": [SCENARIO],
        "overrides": {"stop.max_iterations": 30, "stop.error_tol": 0.0},
        "methods": ["proposed", "ibvs"],
        "perturbation": {"type": "pixel_noise", "sigma_px": [0.5]},
        "seeds": 2,
        "output": "reports/tiny",
        "executor": {"type": "serial"},
        "figures": {"enabled": False},
    }
    d.update(extra)
    return d


def write_study(tmp_path, d, name="tiny.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d))
    return p


def numbers(path: Path) -> pd.DataFrame:
    df = pd.read_csv(path)
    return df.drop(columns=list(NONDETERMINISTIC)).sort_values("run_id").reset_index(drop=True)


# --- validation ----------------------------------------------------------------------------


@pytest.mark.parametrize("change, key", [
    ({"colour": "red"}, "colour"),
    ({"seeds": "many"}, "seeds"),
    ({"seeds": 0}, "seeds"),
    ({"methods": ["proposed", "nope"]}, "methods[1]"),
    ({"methods": []}, "methods"),
    ({"overrides": {"measurement.pixel_noise": 1.0}}, "overrides.measurement.pixel_noise"),
    ({"overrides": {"measurement.pixel_noise_std": "loud"}}, "measurement.pixel_noise_std"),
    ({"perturbation": {"type": "pixel_noise", "sigma": [1.0]}}, "perturbation.sigma"),
    ({"perturbation": {"type": "pixel_noise", "sigma_px": [-1.0]}}, "perturbation.sigma_px"),
    ({"perturbation": {"type": "wind"}}, "perturbation.type"),
    ({"executor": {"type": "gpu"}}, "executor.type"),
    ({"executor": {"workers": 0}}, "executor.workers"),
    ({"scenarios": ["configs/scenarios/missing.yaml"]}, "scenarios[0].path"),
    ({"overrides": {"controller.params.ibvs": {"gain": 1.0}}}, "controller.params.ibvs.gain"),
    ({"report": {"metrics": ["err_T", "speed"]}}, "report.metrics[1]"),
    ({"report": {"paper": {"values": {"pbvs": {"err_T": 1.0}}}}}, "report.paper.values.pbvs"),
    ({"figures": {"match": {"sigma": 1.0}}}, "figures.match.sigma"),
])
def test_validation_errors_name_file_and_key(tmp_path, change, key):
    d = tiny(tmp_path, **change)
    with pytest.raises(ConfigError) as exc:
        validate_study(d, "studies/bad.yaml")
    msg = str(exc.value)
    assert msg.startswith("studies/bad.yaml"), msg
    assert key in msg, msg
    assert "\n" not in msg


def test_load_study_reports_yaml_errors(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="broken.yaml: not valid YAML"):
        load_study(p)
    with pytest.raises(ConfigError, match="no such study file"):
        load_study(tmp_path / "absent.yaml")


def test_expansion_orders_and_perturbs(tmp_path):
    st = validate_study(tiny(tmp_path, perturbation=[
        {"type": "pixel_noise", "sigma_px": [0.0, 1.0]},
        {"type": "real_points"}]), "s.yaml")
    runs = expand_runs(st)
    assert len(runs) == st.n_runs == 2 * 4 * 2
    assert len({r.run_id for r in runs}) == len(runs)
    assert [r.seed for r in runs[:2]] == [0, 1]
    r = runs[2]
    assert r.cfg.measurement.pixel_noise_std == 0.0 and r.levels["real_points"]

    st = validate_study(tiny(tmp_path, perturbation={"type": "coarse_pose"}, seeds=1), "s.yaml")
    runs = expand_runs(st)
    assert len(runs) == 2 * 65  # exact + 2^6 sign patterns
    assert runs[0].pose_delta is None
    assert runs[1].pose_delta == (5.0, 5.0, 5.0, 0.05, 0.05, 0.05)

    st = validate_study(tiny(tmp_path, perturbation={"type": "coarse_K", "patterns": ["+-"]},
                             seeds=1), "s.yaml")
    runs = expand_runs(st)
    cam = runs[1].cfg.camera
    assert runs[1].cfg.measurement.K_used == pytest.approx(
        [cam.fx * 1.1, cam.fy * 0.9, cam.width / 2, cam.height / 2])

    st = validate_study(tiny(tmp_path, perturbation={"type": "coarse_pose",
                                                     "draw": "random_signs"}), "s.yaml")
    d0, d1 = (r.pose_delta for r in expand_runs(st)[2:4])
    assert np.allclose(np.abs(d0), [5, 5, 5, 0.05, 0.05, 0.05]) and d0 != d1

    st = validate_study(tiny(tmp_path, perturbation={"type": "initial_rotation",
                                                     "axes": ["z"], "angles_deg": [170.0]}),
                        "s.yaml")
    assert expand_runs(st)[0].cfg.initial_error.rotation_deg == [0.0, 0.0, 170.0]


def test_perturb_pose_keeps_unit_translation():
    pose = RelativePose(np.eye(3), np.array([0.6, 0.8, 0.0]), "general", 0.1, 9, 0,
                        np.zeros((3, 3, 3)))
    p = perturb_pose(pose, [0.0, 0.0, 5.0, 0.05, -0.05, 0.05])
    assert np.allclose(p.d_R_i, so3_exp(np.deg2rad([0, 0, 5.0])))
    assert np.linalg.norm(p.d_t_i) == pytest.approx(1.0)
    expected = np.array([0.65, 0.75, 0.05])
    assert np.allclose(p.d_t_i, expected / np.linalg.norm(expected))


# --- metrics on a synthetic trajectory ------------------------------------------------------


def test_path_metrics_by_hand():
    P = np.array([[0, 0, 0], [3, 0, 0], [3, 4, 0]], float)  # 3 + 4 = 7 m, straight 5 m
    assert M.path_length(P) == pytest.approx(7.0)
    assert M.straight_line(P[0], P[-1]) == pytest.approx(5.0)
    assert M.path_ratio(7.0, 5.0) == pytest.approx(1.4)
    assert np.isnan(M.path_ratio(1.0, 0.0))
    # (3, 0, 0) is 2.4 m from the segment (0,0,0)-(3,4,0): |3*4 - 0*3| / 5
    assert M.line_deviation(P, P[0], P[-1]) == pytest.approx(2.4)
    Q = np.array([[0, 0, 0], [1.2, 0, 0], [1, 0, 0]], float)  # passes 0.2 beyond the goal
    assert M.translation_overshoot(Q, Q[0], Q[-1]) == pytest.approx(0.2)


def test_rotation_and_border_metrics_by_hand():
    dt = 0.1
    twist = np.zeros((4, 6))
    twist[:, 3] = [0.1, -0.2, 0.3, 0.0]  # w_x: |.| sums to 0.6 -> 0.06 rad
    twist[:, 5] = 1.0  # w_z, needed
    axes = M.unneeded_axes(np.deg2rad([0.0, 0.0, -120.0]))
    assert axes == (0, 1)
    assert M.rotation_about_axes(twist, dt, axes) == pytest.approx(0.06)
    assert M.rotation_about_axes(twist, dt, ()) == 0.0
    assert M.unneeded_axes(np.zeros(3)) == (0, 1, 2)
    assert M.rotation_path(twist, dt) == pytest.approx(
        dt * sum(np.hypot(a, 1.0) for a in [0.1, -0.2, 0.3, 0.0]))
    uv = np.array([[[100.0, 50.0], [600.0, 400.0]],
                   [[10.0, 200.0], [630.0, 470.0]]])  # 640 x 480: 630 is 9 px from 639
    assert M.min_border_distance(uv, 640, 480) == pytest.approx(9.0)
    t = np.arange(5) * 1.0
    assert M.settle_time(t, [1, 0, 1, 0, 0], [0] * 5, 0.5, 1.0) == 3.0
    assert np.isnan(M.settle_time(t, [0, 0, 0, 0, 1], [0] * 5, 0.5, 1.0))


def test_run_metrics_on_a_synthetic_straight_trajectory():
    cfg = load_config(SCENARIO)
    cfg = with_overrides(cfg, {"initial_error.rotation_deg": [0.0, 0.0, 0.0]})
    scn = build_scenario(cfg)
    K = 11
    s = np.linspace(0.0, 1.0, K)
    p_i, p_d = scn.w_T_i[:3, 3], scn.w_T_d[:3, 3]
    poses = np.array([make_T(scn.w_T_d[:3, :3], p_i + si * (p_d - p_i)) for si in s])
    twist = np.zeros((K - 1, 6))
    twist[:, 4] = 0.3  # rotation about y that the task does not need
    traj = {"w_T_c": poses[:-1], "w_T_c_final": poses[-1], "twist": twist,
            "uv": np.full((K - 1, 9, 2), 100.0), "error": np.zeros(K - 1)}
    summary = {"converged": True, "status": "converged", "message": "", "iterations": K - 1,
               "time_s": (K - 1) * scn.dt, "min_border_distance_px": 0.0,
               "final_feature_error": {"err_T": 0.0, "err_R": 0.0, "err_I": 0.0},
               "final_feature_error_px": 0.0, "final_translation_error_m": 0.0,
               "final_rotation_error_rad": 0.0, "wall_s": 0.0}
    row = M.run_metrics(summary, traj, scn, cfg.stop)
    dist = np.linalg.norm(p_d - p_i)
    assert row["path_length_m"] == pytest.approx(dist)
    assert row["path_ratio"] == pytest.approx(1.0)
    assert row["unneeded_axes"] == "xyz"
    assert row["unneeded_rotation_rad"] == pytest.approx(0.3 * scn.dt * (K - 1))
    assert row["min_border_distance_px"] == pytest.approx(100.0)
    assert row["translation_overshoot"] == pytest.approx(0.0, abs=1e-12)
    assert row["final_dx_m"] == pytest.approx(0.0, abs=1e-12)


# --- execution -------------------------------------------------------------------------------


def test_serial_and_process_pool_give_identical_numbers(tmp_path):
    d = tiny(tmp_path)
    a = run_and_report(validate_study(d, "a.yaml"), executor="serial")
    d["output"] = "reports/pool"
    b = run_and_report(validate_study(d, "b.yaml"), executor="processes", workers=2)
    assert a.ran == b.ran == 4 and b.workers == 2
    ra, rb = numbers(a.output / "runs.csv"), numbers(b.output / "runs.csv")
    pd.testing.assert_frame_equal(ra.drop(columns="study"), rb.drop(columns="study"),
                                  check_exact=True)
    # the seed matters under noise: the two seeds of a method differ
    prop = ra[ra["method"] == "proposed"]
    assert prop["err_T"].nunique() == 2


def test_dask_gives_identical_numbers(tmp_path):
    pytest.importorskip("dask.distributed")
    d = tiny(tmp_path, methods=["ibvs"])
    a = run_and_report(validate_study(d, "a.yaml"), executor="serial")
    d["output"] = "reports/dask"
    b = run_and_report(validate_study(d, "b.yaml"), executor="dask", workers=1)
    pd.testing.assert_frame_equal(numbers(a.output / "runs.csv"),
                                  numbers(b.output / "runs.csv"), check_exact=True)


def test_seed_free_runs_are_run_once_and_match_real_runs(tmp_path):
    d = tiny(tmp_path, perturbation={"type": "pixel_noise", "sigma_px": [0.0]}, seeds=3)
    a = run_and_report(validate_study(d, "a.yaml"))
    assert (a.ran, a.reused) == (2, 4)  # one run per method, two copies each
    d["output"] = "reports/all"
    d["executor"] = {"type": "serial", "reuse_seed_free": False}
    b = run_and_report(validate_study(d, "b.yaml"))
    assert (b.ran, b.reused) == (6, 0)
    ra, rb = numbers(a.output / "runs.csv"), numbers(b.output / "runs.csv")
    assert (ra["reused_from"].fillna("") != "").sum() == 4
    cols = [c for c in ra.columns if c not in ("study", "reused_from", "twin_key")]
    pd.testing.assert_frame_equal(ra[cols], rb[cols], check_exact=True)


def test_resume_skips_finished_runs(tmp_path):
    d = tiny(tmp_path)
    st = validate_study(d, "s.yaml")
    first = run_study(st)
    assert (first.skipped, first.ran) == (0, 4)
    # an interrupted study: the last line was torn by a kill
    jl = st.output / RUNS_JSONL
    lines = jl.read_text().splitlines()
    jl.write_text("\n".join(lines[:3]) + "\n" + lines[3][:40])
    assert len(read_records(jl)) == 3
    again = run_study(st)
    assert (again.skipped, again.ran) == (3, 1)
    # one more seed: only its runs are new
    more = run_and_report(validate_study({**d, "seeds": 3}, "s.yaml"))
    assert (more.skipped, more.ran) == (4, 2)
    assert len(pd.read_csv(st.output / "runs.csv")) == 6
    assert len(read_records(jl)) == 6
    # a fresh start forgets them
    fresh = run_study(st, fresh=True)
    assert (fresh.skipped, fresh.ran) == (0, 4)


def test_reports_tables_figures_and_index(tmp_path):
    d = tiny(tmp_path, figures={"keep": "first_seed"},
             report={"paper": {"match": {"sigma_px": 0.5}, "ratio_to": "proposed",
                               "values": {"proposed": {"err_T": 0.02}}}})
    st = validate_study(d, "s.yaml")
    res = run_and_report(st)
    out = st.output
    runs = pd.read_csv(out / "runs.csv")
    for col in ("study", "scenario", "method", "sigma_px", "seed", "config_hash", "err_T",
                "path_ratio", "min_border_distance_px"):
        assert col in runs.columns
    table = pd.read_csv(out / "table.csv")
    assert list(table["n"]) == [2, 2]
    assert {"err_T_mean", "err_T_std", "err_T_median", "success_rate"} <= set(table.columns)
    md = (out / "table.md").read_text()
    assert "Beside the paper" in md and "0.02" in md
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert "errors_vs_sigma.png" in pngs and any(p.endswith("_image.png") for p in pngs)
    assert set(res.files) >= {out / "runs.csv", out / "table.md"}
    index = (out.parent / "README.md").read_text()
    assert "[tiny](tiny/table.md)" in index and "tiny/errors_vs_sigma.png" in index
    rec = json.loads((out / RUNS_JSONL).read_text().splitlines()[0])
    assert rec["config"]["seed"] == rec["seed"]  # every number traces to a config and seed


def test_unreachable_teach_view_is_a_result(tmp_path):
    # 170 deg about x turns the camera away from the target (Omega_4 side)
    d = tiny(tmp_path, methods=["proposed"], seeds=1,
             perturbation={"type": "initial_rotation", "axes": ["x"], "angles_deg": [170.0]})
    res = run_study(validate_study(d, "s.yaml"))
    rec = next(iter(read_records(res.output / RUNS_JSONL).values()))
    assert rec["status"] == "out_of_view" and not rec["converged"]


# --- CLI -------------------------------------------------------------------------------------


def test_cli_exit_codes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    bad = tiny(tmp_path, seeds="many")
    res = runner.invoke(app, ["evaluate", str(write_study(tmp_path, bad, "bad.yaml"))])
    assert res.exit_code == 2
    assert "bad.yaml" in res.output and "seeds" in res.output
    assert not (tmp_path / "reports").exists()  # nothing written
    res = runner.invoke(app, ["evaluate", str(tmp_path / "absent.yaml")])
    assert res.exit_code == 2
    good = write_study(tmp_path, tiny(tmp_path))
    res = runner.invoke(app, ["evaluate", str(good), "--no-progress", "--executor", "serial"])
    assert res.exit_code == 0, res.output
    assert "4 runs" in res.output
    assert (tmp_path / "reports" / "README.md").exists()
    res = runner.invoke(app, ["evaluate", str(good), "--no-progress"])
    assert res.exit_code == 0 and "4 already done" in res.output
    res = runner.invoke(app, ["evaluate", str(good), "--executor", "gpu"])
    assert res.exit_code == 2


def test_shipped_studies_validate(monkeypatch):
    from tfvs_cli.config.io import read_yaml
    from tfvs_cli.config.replay_study import is_replay_study, load_replay_study

    monkeypatch.chdir(ROOT)  # scenario and log paths are relative to the repository
    for path in sorted((ROOT / "configs" / "studies").glob("*.yaml")):
        if is_replay_study(read_yaml(path)):
            assert load_replay_study(path).n_cells > 0
            continue
        st = load_study(path)
        assert st.n_runs == len(expand_runs(st)) > 0


def test_a_broken_controller_fails_the_study_instead_of_becoming_a_result(tmp_path,
                                                                          monkeypatch):
    """A shape slip inside a controller (numpy raises ValueError) is a bug: the study stops
    with the run id and the traceback saved, and no 'degenerate' row is written."""
    from tfvs_cli.control.ibvs import IBVSController
    from tfvs_cli.studies.runner import StudyRunError

    def broken_step(self, obs):
        return np.zeros(6) @ np.zeros(5)  # ValueError: shapes (6,) and (5,) not aligned

    monkeypatch.setattr(IBVSController, "step", broken_step)
    d = tiny(tmp_path, methods=["ibvs"], seeds=1)
    with pytest.raises(StudyRunError, match=r"run [0-9a-f]{16} \(general_motion, ibvs, seed 0\)"
                       r": ValueError") as exc:
        run_study(validate_study(d, "s.yaml"))
    out = Path(d["output"])
    saved = list((out / "errors").glob("*.txt"))
    assert len(saved) == 1 and "broken_step" in saved[0].read_text()
    assert str(saved[0]) in str(exc.value)
    assert read_records(out / RUNS_JSONL) == {}  # nothing became a row


def test_degenerate_geometry_is_a_result_not_a_bug(tmp_path, monkeypatch):
    """The same place raising the taxonomy's Degenerate gives a 'degenerate' row."""
    from tfvs_cli.control.ibvs import IBVSController
    from tfvs_cli.errors import Degenerate

    def degenerate_step(self, obs):
        raise Degenerate("interaction matrix of rank 2")

    monkeypatch.setattr(IBVSController, "step", degenerate_step)
    d = tiny(tmp_path, methods=["ibvs"], seeds=1)
    res = run_study(validate_study(d, "s.yaml"))
    rec = next(iter(read_records(res.output / RUNS_JSONL).values()))
    assert rec["status"] == "degenerate" and "rank 2" in rec["message"]
    assert rec["iterations"] == 0  # the failing frame's command was never computed


def test_a_study_never_touches_files_it_did_not_write(tmp_path):
    """A foreign figure in the study folder stops the study before anything is written; a
    foreign index one level up is left alone; --fresh forgets only tfvs's own runs."""
    from tfvs_cli.studies.manifest import MANIFEST

    d = tiny(tmp_path, methods=["proposed"], seeds=1)
    out = Path(d["output"])
    out.mkdir(parents=True)
    (out / "mine.png").write_text("a user's figure")
    (out.parent / "README.md").write_text("my notes")
    with pytest.raises(ConfigError, match="mine.png: not written by tfvs"):
        run_and_report(validate_study(d, "s.yaml"))
    assert sorted(p.name for p in out.iterdir()) == ["mine.png"]  # nothing written
    run_and_report(validate_study(d, "s.yaml"), force=True)
    assert (out / "mine.png").read_text() == "a user's figure"  # kept, never deleted
    assert (out.parent / "README.md").read_text() == "my notes"  # not ours: left alone
    owned = json.loads((out / MANIFEST).read_text())["files"]
    assert "runs.jsonl" in owned and "table.md" in owned and "mine.png" not in owned
    (out / "notes.txt").write_text("keep")
    run_and_report(validate_study(d, "s.yaml"), fresh=True, force=True)
    assert (out / "notes.txt").read_text() == "keep" and (out / "mine.png").exists()


def test_study_output_outside_reports_needs_the_command_line(tmp_path):
    for bad in ("../x", "/abs/x", "", "mystudy", "reports/../x"):
        with pytest.raises(ConfigError, match="s.yaml: output: must be a folder under "
                                              "reports/"):
            validate_study(tiny(tmp_path, output=bad), "s.yaml")


@pytest.mark.parametrize("name", ["noise", "comparison", "convergence_map", "coarse_K",
                                  "equilibria", "delay_margins"])
def test_shipped_runs_resume_under_the_current_code(name, monkeypatch):
    """Every run of a shipped study is listed, by run id, in its shipped runs.csv: keys added
    to the configuration since (held at their neutral value) leave run ids unchanged, so the
    shipped tables describe the runs the current code would run, and ``tfvs evaluate``
    resumes from a local runs.jsonl instead of running the study again."""
    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)
    study = load_study(root / "configs" / "studies" / f"{name}.yaml")
    stored = set(pd.read_csv(root / "reports" / name / "runs.csv")["run_id"])
    missing = [s.run_id for s in expand_runs(study) if s.run_id not in stored]
    assert missing == []
