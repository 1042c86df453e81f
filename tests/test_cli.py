"""The command line beyond the pipeline: ``tfvs plot``, ``tfvs list``, ``evaluate --json``,
studies by name and paths relative to the study file, shell completion."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import servo_run
from typer.testing import CliRunner

from tfvs_cli.cli.app import app
from tfvs_cli.config.shipped import SHIPPED_CONFIGS, find_config, shipped
from tfvs_cli.errors import ConfigError
from tfvs_cli.reports.figures.run import read_run_series
from tfvs_cli.studies.manifest import MANIFEST

ROOT = Path(__file__).resolve().parents[1]
#: A short noise-free run: 40 frames of Table 1's general motion, free camera, points.
SHORT = {"camera.mode": "points", "plant.type": "free", "stop.max_iterations": 40}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def invoke(argv, **kw):
    return CliRunner().invoke(app, [str(a) for a in argv], **kw)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """(run log path, the run's kept trajectory) of the proposed method."""
    out = tmp_path_factory.mktemp("run") / "gm.proposed.mcap"
    _, _, res = servo_run("general_motion", SHORT, out=out)
    return out, res.trajectory


# --- tfvs plot -------------------------------------------------------------------------------


def test_run_series_are_the_logged_frames(short_run):
    log, tr = short_run
    s = read_run_series(log)
    assert s["method"] == "proposed" and not s["truncated"]
    assert len(s["t"]) == len(tr["error"]) == 40
    np.testing.assert_allclose(s["t"], tr["t"], rtol=0, atol=1e-9)  # integer ns in the log
    np.testing.assert_array_equal(s["w_T_c"], tr["w_T_c"])
    np.testing.assert_array_equal(s["twist"], tr["twist"])
    np.testing.assert_array_equal(s["uv"], tr["uv_meas"])
    np.testing.assert_array_equal(s["error"], tr["error"])
    # (31): e_T has 3 entries, e_Q 6; the adaptive law (36) moves d_star_hat from 0.4 m
    assert s["e_T"].shape == (40, 3) and s["e_Q"].shape == (40, 6)
    assert np.isfinite(s["e_T"]).all() and np.isfinite(s["e_Q"]).all()
    assert s["d_star_hat"][0] == pytest.approx(0.4, abs=0.05)
    assert s["d_star_hat"][-1] != s["d_star_hat"][0]
    assert np.all(np.diff(s["V"]) < 0)  # V decreases along a noise-free run (39)


def test_plot_writes_every_figure_and_never_overwrites_foreign_files(short_run, tmp_path):
    log = tmp_path / "gm.mcap"
    shutil.copy(short_run[0], log)
    res = invoke(["plot", log])
    assert res.exit_code == 0, res.output
    out = tmp_path / "gm_plots"
    assert "next to the log" in res.output and str(out) in res.output
    names = ["image", "path3d", "twist", "pose_errors", "features", "adaptive"]
    figs = [out / f"gm.{n}.png" for n in names]
    for f in figs:
        assert f.read_bytes()[:8] == PNG_MAGIC and f.stat().st_size > 5_000, f
    owned = set(json.loads((out / MANIFEST).read_text())["files"])
    assert owned == {f.name for f in figs}
    before = {f: f.stat().st_mtime_ns for f in figs}

    res = invoke(["plot", log])  # exists: refused without --force, nothing touched
    assert res.exit_code == 2 and "--force" in res.output
    assert {f: f.stat().st_mtime_ns for f in figs} == before
    res = invoke(["plot", log, "--force"])
    assert res.exit_code == 0, res.output

    figs[0].unlink()
    figs[0].write_bytes(b"somebody else's figure")
    (out / MANIFEST).write_text(json.dumps({"tool": "tfvs", "files": [f.name for f in figs[1:]]}))
    res = invoke(["plot", log, "--force"])
    assert res.exit_code == 2 and "not written by tfvs" in res.output
    assert figs[0].read_bytes() == b"somebody else's figure"

    other = tmp_path / "elsewhere"
    res = invoke(["plot", log, "--out", other])
    assert res.exit_code == 0 and sorted(p.name for p in other.glob("*.png")) == \
        sorted(f.name for f in figs)


def _damaged_copy(src: Path, dst: Path) -> Path:
    """A copy with one byte flipped in the middle of the data section (a chunk's CRC)."""
    data = bytearray(src.read_bytes())
    data[len(data) // 2] ^= 0xFF
    dst.write_bytes(bytes(data))
    return dst


@pytest.mark.parametrize("case, message", [
    ("text", "not an MCAP file"),
    ("dataset", "not a run log"),
    ("missing", "no such run log"),
    ("folder", "is a directory"),
    ("damaged", "damaged"),
    ("empty", "gm"),
])
def test_plot_refuses_what_is_not_a_tfvs_run_log(case, message, short_run, tmp_path):
    log = tmp_path / "gm.mcap"
    if case == "text":
        log.write_text("hello\n")
    elif case == "dataset":
        log = ROOT / "datasets" / "replay_demo.mcap"
    elif case == "folder":
        log = tmp_path
    elif case == "damaged":
        _damaged_copy(short_run[0], log)
    elif case == "empty":
        log.write_bytes(b"")
    out = tmp_path / "figs"
    res = invoke(["plot", log, "--out", out])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output
    assert not out.exists()  # refused before anything is written


def test_evaluate_replay_json(short_run):
    res = invoke(["evaluate", "--replay", short_run[0], "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["frames"] == 40 and out["method"] == "proposed"
    assert out["max_abs_diff"] == 0.0 and out["truncated"] is False  # bit for bit
    assert "replayed 40 frames" in res.stderr


# --- tfvs list, names, paths relative to the study file --------------------------------------


def test_list_shows_every_shipped_config_with_its_description():
    res = invoke(["list"])
    assert res.exit_code == 0, res.output
    for kind in ("scenarios", "studies"):
        files = sorted((ROOT / "configs" / kind).glob("*.yaml"))
        assert files and sorted(shipped(kind)) == [p.stem for p in files]
        for p in files:
            line = next(ln for ln in res.output.splitlines() if ln.split()[:1] == [p.stem])
            desc = " ".join(str(yaml.safe_load(p.read_text())["description"]).split())
            assert line.split(None, 1)[1].removesuffix(" ...") in desc


def test_the_package_reaches_the_repository_configs():
    # configs/ is the source of truth; the package data is a link to it, not a copy
    assert SHIPPED_CONFIGS.resolve() == (ROOT / "configs").resolve()


def test_names_resolve_to_shipped_files_and_bad_names_exit_2(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert find_config("noise", "studies") == SHIPPED_CONFIGS / "studies" / "noise.yaml"
    assert find_config("general_motion", "scenarios").name == "general_motion.yaml"
    (tmp_path / "noise").write_text("name: mine\n")  # a file here wins over the shipped name
    assert find_config("noise", "studies") == Path("noise")
    with pytest.raises(ConfigError, match="shipped: .*general_motion"):
        find_config("nope", "scenarios")
    res = invoke(["evaluate", "no_such_study"])
    assert res.exit_code == 2 and "no_such_study" in res.output and "tfvs list" in res.output
    res = invoke(["record", "no_such_scenario"])
    assert res.exit_code == 2 and "no_such_scenario" in res.output
    res = invoke(["demo", "--config", "no_such_scenario"])
    assert res.exit_code == 2
    assert not (tmp_path / "reports").exists() and not (tmp_path / "datasets").exists()


def test_record_by_name_from_another_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = invoke(["record", "general_motion", "--out", "gm.mcap"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "gm.mcap").stat().st_size > 1000


def _tiny_study(folder: Path) -> Path:
    """A 2-seed, 20-frame study whose scenario path is relative to the study file."""
    (folder / "scen").mkdir(parents=True)
    shutil.copy(ROOT / "configs/scenarios/general_motion.yaml", folder / "scen" / "gm.yaml")
    study = folder / "studies" / "tiny.yaml"
    study.parent.mkdir()
    study.write_text(yaml.safe_dump({
        "name": "tiny", "scenarios": ["../scen/gm.yaml"],
        "overrides": {"stop.max_iterations": 20, "stop.error_tol": 0.0},
        "methods": ["proposed"], "perturbation": {"type": "pixel_noise", "sigma_px": [0.5]},
        "seeds": 2, "executor": {"type": "serial"}, "figures": {"enabled": False}}))
    return study


def test_evaluate_json_prints_one_object_and_paths_follow_the_study_file(tmp_path,
                                                                         monkeypatch):
    study = _tiny_study(tmp_path / "elsewhere")
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)  # ../scen/gm.yaml does not exist from here
    res = invoke(["evaluate", study, "--json", "--no-progress"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)  # stdout is exactly one JSON object
    assert summary["study"] == "tiny" and summary["kind"] == "closed_loop"
    assert summary["runs"] == 2 and summary["ran"] == 2 and summary["resumed"] == 0
    assert summary["total_wall_s"] >= summary["runs_wall_s"] > 0
    runs = pd.read_csv(work / "reports" / "tiny" / "runs.csv")
    (row,) = summary["table"]
    assert row["n"] == 2
    assert row["err_T_mean"] == pytest.approx(runs["err_T"].mean(), rel=1e-12)
    assert "writing the tables and figures" in res.stderr and "tiny: 2 runs" in res.stderr

    res = invoke(["evaluate", study, "--json", "--no-progress"])  # all resumed
    again = json.loads(res.stdout)
    assert again["resumed"] == 2 and again["ran"] == 0 and again["table"] == summary["table"]
    assert again["total_wall_s"] > 0  # the reports phase is timed even with no run to do
    res = invoke(["evaluate", study, "--no-progress"])
    assert res.exit_code == 0 and "in all" in res.stdout


# --- shell completion --------------------------------------------------------------------------


def _tfvs(args, env):
    """``python -m tfvs_cli args`` in a fresh process (Typer reads the completion variables
    when the app is built)."""
    import os
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "tfvs_cli", *args], capture_output=True,
                          text=True, timeout=120, env={**os.environ, **env})


@pytest.mark.parametrize("shell, marker", [("bash", "complete -o default -F _tfvs_completion"),
                                           ("zsh", "#compdef tfvs")])
def test_show_completion_prints_the_shell_script(shell, marker):
    # the shell named explicitly (Typer's switch that turns off detecting the running shell)
    res = _tfvs(["--show-completion", shell],
                {"SHELL": f"/bin/{shell}", "_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION": "1"})
    assert res.returncode == 0, res.stderr
    assert marker in res.stdout and "_TFVS_COMPLETE" in res.stdout


def test_completion_completes_commands_and_options():
    res = _tfvs([], {"_TFVS_COMPLETE": "complete_bash", "COMP_WORDS": "tfvs pl",
                     "COMP_CWORD": "1"})
    assert res.returncode == 0 and res.stdout.split() == ["plot"]
    res = _tfvs([], {"_TFVS_COMPLETE": "complete_bash", "COMP_WORDS": "tfvs evaluate --js",
                     "COMP_CWORD": "2"})
    assert res.stdout.split() == ["--json"]


# --- the err_T rename --------------------------------------------------------------------------


def test_runs_resumed_from_before_the_rename_keep_their_final_errors():
    from tfvs_cli.config.study import load_study
    from tfvs_cli.reports.tables import runs_frame

    st = load_study(ROOT / "configs" / "studies" / "noise.yaml")
    ident = {"study": "noise", "scenario": "general_motion", "method": "proposed",
             "controller": "proposed", "seed": 0, "sigma_px": 1.0, "run_id": "a",
             "config_hash": "h"}
    old = {**ident, "e_T": 0.01, "e_R": 0.02, "e_I": 0.03}  # a runs.jsonl row before
    new = {**ident, "run_id": "b", "err_T": 0.04, "err_R": 0.05, "err_I": 0.06}
    for records, want in (([old], [[0.01, 0.02, 0.03]]),
                          ([old, new], [[0.01, 0.02, 0.03], [0.04, 0.05, 0.06]])):
        df = runs_frame(st, records)
        assert not {"e_T", "e_R", "e_I"} & set(df.columns)
        np.testing.assert_array_equal(df[["err_T", "err_R", "err_I"]].to_numpy(), want)


def test_a_shipped_study_by_name_is_read_from_the_checkout_and_finds_its_log(monkeypatch):
    """By name, a shipped study resolves through the package-data link to configs/ as the
    checkout names it, and ``..`` in its paths climbs from the link's target (the replay
    studies' log is datasets/, beside configs/)."""
    from tfvs_cli.config.replay_study import load_replay_study
    from tfvs_cli.config.shipped import find_config

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)
    path = find_config("replay_noise", "studies")
    assert path == Path("configs/studies/replay_noise.yaml")
    study = load_replay_study(path)
    assert [Path(lg.path) for lg in study.logs] == [Path("datasets/replay_demo.proposed.mcap")]
