"""Replay studies: recorded logs replayed open loop through any controller under a
perturbation (tfvs_cli.pipeline.replay_open_loop, tfvs_cli.config.replay_study,
tfvs_cli.reports.replay_study), on the shipped log datasets/replay_demo.proposed.mcap and on
the same run servoed again on this machine.

Bit-exactness holds on the machine (CPU and libraries) that wrote the log: numpy's OpenBLAS
picks its kernels by CPU, so LAPACK's rounding differs from one CPU to another. The shipped
log was written on another machine; it replays here to rounding (``CROSS_MACHINE_TOL``), and
the bit-for-bit tests run on ``log_here``, written in this session."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import typer
import yaml
from hostile_cases import rewrite_mcap

from tfvs_cli.cli.common import cli_errors
from tfvs_cli.config.io import read_yaml
from tfvs_cli.config.perturbations import coarse_K
from tfvs_cli.config.replay_study import is_replay_study, load_replay_study, validate_replay_study
from tfvs_cli.errors import ConfigError, LogFormatError
from tfvs_cli.geometry import rotation_angle, se3_exp
from tfvs_cli.logs import Topic
from tfvs_cli.pipeline.replay_open_loop import (
    OpenLoopPerturbation,
    cell_config,
    deviation_metrics,
    drift_pose,
    load_recorded_run,
    replay_open_loop,
)
from tfvs_cli.reports.replay_study import run_replay_study
from tfvs_cli.studies.manifest import MANIFEST

ROOT = Path(__file__).resolve().parent.parent
LOG = ROOT / "datasets" / "replay_demo.proposed.mcap"
NOISE_STUDY = ROOT / "configs" / "studies" / "replay_noise.yaml"
#: largest |twist difference| between a log written on another CPU and its replay here
CROSS_MACHINE_TOL = 1e-12


@pytest.fixture(scope="module")
def log_here(tmp_path_factory) -> Path:
    """The shipped run made again on this machine from the shipped dataset: its reference
    view (Algorithm 1) and the servo loop of the logged method (`tfvs demo --config
    replay_demo` after its recording step)."""
    from tfvs_cli.pipeline.record import load_dataset
    from tfvs_cli.pipeline.reference import compute_reference
    from tfvs_cli.pipeline.servo import run_servo

    ds = load_dataset(ROOT / "datasets" / "replay_demo.mcap")
    ref = compute_reference(ds)
    out = tmp_path_factory.mktemp("here") / "replay_demo.proposed.mcap"
    run_servo(ds, ref, method="proposed", out=out)
    return out


@pytest.fixture(scope="module")
def run(log_here):
    return load_recorded_run(log_here)


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # studies write reports/<name>/ under the working directory


def study(log, tmp_path, name="t", **extra):
    d = {"name": name, "replay": {"logs": [str(log)]}, **extra}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return load_replay_study(path)


def rows(name="t") -> pd.DataFrame:
    return pd.read_csv(Path("reports") / name / "runs.csv")


# --- the shipped log ------------------------------------------------------------------------


def test_shipped_files_are_small_and_complete():
    for f, limit in (("replay_demo.mcap", 100_000), ("replay_demo.reference.yaml", 20_000),
                     ("replay_demo.proposed.mcap", 3_000_000)):
        p = ROOT / "datasets" / f
        assert p.is_file() and p.stat().st_size < limit, f
    from tfvs_cli.logs import read_log

    log = read_log(LOG, topics=[])
    assert log.kind == "run" and not log.truncated
    assert log.channels[Topic.IMAGE].n_messages == log.channels[Topic.FEATURES].n_messages == 150


# --- bit-exactness ------------------------------------------------------------------------


def test_the_shipped_log_replays_to_rounding_on_any_machine():
    shipped = load_recorded_run(LOG)
    res = replay_open_loop(shipped)
    assert res.status == "ok" and res.frames == shipped.frames == 150
    assert float(np.max(np.abs(res.twist - shipped.twist))) <= CROSS_MACHINE_TOL
    # measured on the pixels: the images re-detected here give the logged pixels exactly
    again = load_recorded_run(LOG, measurements="images")
    assert float(np.max(np.abs(again.uv - shipped.uv))) == 0.0


def test_the_run_servoed_here_is_the_shipped_run_to_rounding(run):
    shipped = load_recorded_run(LOG)
    assert run.frames == shipped.frames and run.config_hash == shipped.config_hash
    assert float(np.max(np.abs(run.twist - shipped.twist))) <= CROSS_MACHINE_TOL


def test_no_perturbation_and_logged_method_is_bit_exact(run):
    res = replay_open_loop(run)
    assert res.status == "ok" and res.frames == run.frames == 150
    assert float(np.max(np.abs(res.twist - run.twist))) == 0.0
    assert float(np.max(np.abs(res.error - run.error))) == 0.0


def test_study_without_perturbation_reproduces_the_log(log_here, tmp_path):
    run_replay_study(study(log_here, tmp_path, seeds=2))  # methods default: the logged method
    df = rows()
    assert list(df["method"]) == ["proposed", "proposed"]
    assert (df["twist_vs_log_max"] == 0.0).all() and (df["twist_dev_max"] == 0.0).all()
    assert (df["error_vs_log_rms"] == 0.0).all() and (df["drift_translation_m"] == 0.0).all()
    assert "largest |Δu| = 0 (bit for bit)" in (Path("reports/t/table.md")).read_text()


def test_pixel_noise_sigma_zero_is_exact_through_the_pixels(run):
    pert = OpenLoopPerturbation(sigma_px=0.0, from_pixels=True)
    assert pert.uses_pixels and not pert.is_none  # re-normalised from the recorded uv
    res = replay_open_loop(run, perturbation=pert, seed=3)
    assert float(np.max(np.abs(res.twist - run.twist))) == 0.0


def test_coarse_K_with_zero_focal_error_equals_exact(run):
    cam = run.dataset.cfg.camera.dump()
    assert (cam["cx"], cam["cy"]) == (cam["width"] / 2, cam["height"] / 2)
    K = tuple(coarse_K(cam, ((0.0, 0.0), "centre"), 0))
    pert = OpenLoopPerturbation(K_used=K)
    res = replay_open_loop(run, cfg=cell_config(run, None, pert), perturbation=pert)
    # the reference was regenerated from the recorded views with the (exact) K: same twists
    assert res.reference_regenerated
    assert float(np.max(np.abs(res.twist - run.twist))) == 0.0


def test_coarse_K_study_with_zero_focal_error_is_exact(log_here, tmp_path):
    run_replay_study(study(log_here, tmp_path, perturbation={"type": "coarse_K", "focal_frac": 0.0,
                                                   "patterns": ["+-"]}))
    df = rows()
    assert list(df["K_error"]) == ["exact", "coarse"]
    assert df["reference_regenerated"].tolist() == [False, True]
    assert (df["twist_vs_log_max"] == 0.0).all() and (df["twist_dev_max"] == 0.0).all()


# --- sensitivity ------------------------------------------------------------------------


def test_pixel_noise_deviation_grows_with_sigma(log_here, tmp_path):
    run_replay_study(study(log_here, tmp_path, methods=["proposed", "ibvs"],
                           perturbation={"type": "pixel_noise", "sigma_px": [0.0, 0.5, 1.0]},
                           seeds=3, figures={"enabled": False}))
    df = rows()
    assert (df["status"] == "ok").all()
    means = df.groupby(["method", "sigma_px"])[["twist_dev_rms", "drift_translation_m",
                                                 "drift_rotation_rad"]].mean()
    for m in ("proposed", "ibvs"):
        for col in means.columns:
            v = means.loc[m][col].to_numpy()
            assert v[0] == 0.0 and v[0] < v[1] < v[2], (m, col, v)
    # measured: IBVS is far less sensitive than the tensor method (0.0077 vs 0.17 at 1 px)
    assert means.loc[("ibvs", 1.0), "twist_dev_rms"] < 0.2 * \
        means.loc[("proposed", 1.0), "twist_dev_rms"]


def test_same_seed_same_numbers_other_seed_other_numbers(run):
    a = replay_open_loop(run, "ibvs", perturbation=OpenLoopPerturbation(sigma_px=1.0), seed=4)
    b = replay_open_loop(run, "ibvs", perturbation=OpenLoopPerturbation(sigma_px=1.0), seed=4)
    c = replay_open_loop(run, "ibvs", perturbation=OpenLoopPerturbation(sigma_px=1.0), seed=5)
    assert np.array_equal(a.twist, b.twist) and not np.array_equal(a.twist, c.twist)


def test_coarse_pose_leaves_methods_without_F_star_unchanged(log_here, tmp_path):
    run_replay_study(study(log_here, tmp_path, methods=["proposed", "ibvs"],
                           perturbation={"type": "coarse_pose", "patterns": ["+-+-+-"]},
                           figures={"enabled": False}))
    df = rows().set_index(["method", "pose_error"])
    assert df.loc[("ibvs", "coarse"), "twist_dev_max"] == 0.0  # IBVS does not use F*
    assert df.loc[("proposed", "coarse"), "twist_dev_rms"] > 1e-3
    assert bool(df.loc[("proposed", "coarse"), "reference_regenerated"])


# --- drift --------------------------------------------------------------------------------


def test_constant_deviation_integrates_to_the_exponential():
    x = np.array([0.02, -0.01, 0.03, 0.1, -0.2, 0.05])
    N, dt = 150, 1 / 30
    D, trans, rot = drift_pose(np.tile(x, (N, 1)), dt)
    E = se3_exp(N * dt * x)
    assert np.max(np.abs(D - E)) < 1e-12
    assert trans[-1] == pytest.approx(np.linalg.norm(E[:3, 3]), abs=1e-12)
    assert rot[-1] == pytest.approx(rotation_angle(E[:3, :3]), abs=1e-12)
    # and through the metrics: a replay offset by x from its baseline
    base = np.random.default_rng(0).normal(size=(N, 6))
    m, s = deviation_metrics(base + x, base, dt)
    assert m["drift_translation_m"] == pytest.approx(np.linalg.norm(E[:3, 3]), abs=1e-12)
    assert m["drift_rotation_rad"] == pytest.approx(rotation_angle(E[:3, :3]), abs=1e-12)
    assert m["twist_dev_rms"] == pytest.approx(np.linalg.norm(x), rel=1e-12)
    assert m["twist_dev_wy_rms"] == pytest.approx(0.2, rel=1e-12)
    # the translation grows along this path: its maximum is at the end
    assert m["max_drift_translation_m"] == s["drift_translation_m"].max()
    assert m["max_drift_translation_m"] == pytest.approx(trans.max(), abs=1e-12)
    assert len(s["dev"]) == N


def test_pure_translation_drift_is_linear():
    v = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    _, trans, rot = drift_pose(np.tile(v, (30, 1)), 0.1)
    assert trans[-1] == pytest.approx(0.03, abs=1e-15) and rot.max() == 0.0


# --- refusals -----------------------------------------------------------------------------


@cli_errors
def _evaluate(path):
    """What ``tfvs evaluate`` does with a replay study (bad input -> exit 2)."""
    run_replay_study(load_replay_study(path))


def _exit_code(path, capsys) -> tuple[int, str]:
    with pytest.raises(typer.Exit) as e:
        _evaluate(path)
    return e.value.exit_code, capsys.readouterr().err


@pytest.mark.parametrize("strip, perturbation, needle", [
    ({"metadata": {"views": lambda md: None}}, {"type": "coarse_pose"}, "metadata 'views'"),
    ({"message": lambda topic, data: None if topic == Topic.FEATURES else data},
     {"type": "pixel_noise", "sigma_px": [1.0]}, Topic.FEATURES),
])
def test_a_log_without_the_needed_channel_is_refused(tmp_path, capsys, strip, perturbation,
                                                     needle):
    bad = tmp_path / "stripped.mcap"
    rewrite_mcap(LOG, bad, **strip)
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump({"name": "s", "replay": {"logs": [str(bad)]},
                                    "perturbation": perturbation}))
    with pytest.raises(LogFormatError, match=needle):
        run_replay_study(load_replay_study(path))
    code, err = _exit_code(path, capsys)
    assert code == 2 and str(bad) in err and needle in err
    assert not Path("reports/s").exists()  # refused before anything was written


def test_a_log_without_pixels_is_refused_for_pixel_noise(tmp_path, run):
    from dataclasses import replace

    no_uv = replace(run, uv=None)
    assert replay_open_loop(no_uv).status == "ok"  # the logged m suffice without noise
    with pytest.raises(LogFormatError, match=r"/servo/features: the frames hold no pixels"):
        replay_open_loop(no_uv, perturbation=OpenLoopPerturbation(sigma_px=0.5))


@pytest.mark.parametrize("change, key", [
    ({"replay": {"logs": [str(LOG)], "logz": []}}, "replay.logz: unknown key"),
    ({"replay": {"logs": ["nope.mcap"]}}, "replay.logs[0].path: no such run log"),
    ({"replay": {"logs": []}}, "replay.logs: expected at least 1 items"),
    ({"perturbation": {"type": "real_points"}}, "perturbation.type: must be one of"),
    ({"perturbation": {"type": "pixel_noise", "sigma_px": [-1.0]}},
     "perturbation.sigma_px[0]: must be >= 0"),
    ({"perturbation": [{"type": "coarse_K"}, {"type": "coarse_K"}]},
     "perturbation: type coarse_K appears twice"),
    ({"methods": ["nope"]}, "methods[0].method: must be one of"),
    ({"methods": [{"method": "ibvs", "overrides": {"measurement.pixel_noise_std": 1.0}}]},
     "methods[0].overrides.measurement.pixel_noise_std: cannot change a recorded run"),
    ({"methods": [{"method": "ibvs", "overrides": {"controller.params.ibvs.k": -1}}]},
     "methods[0].overrides.controller.params.ibvs.k: must be > 0"),
    ({"methods": ["ibvs", "ibvs"]}, "methods: label 'ibvs' appears twice"),
    ({"seeds": 0}, "seeds.count: must be >= 1"),
    ({"output": "/tmp/x"}, "output: must be a folder under reports/"),
])
def test_validation_errors_name_file_and_key(tmp_path, change, key):
    d = {"name": "v", "replay": {"logs": [str(LOG)]}, **change}
    path = tmp_path / "v.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError) as e:
        load_replay_study(path)
    assert str(e.value).startswith(f"{path}: {key}"), str(e.value)


def test_is_replay_study_tells_the_kinds_apart():
    assert is_replay_study({"replay": {"logs": []}})
    assert not is_replay_study(read_yaml(ROOT / "configs/studies/noise.yaml"))
    assert is_replay_study(read_yaml(NOISE_STUDY))
    assert not is_replay_study([1, 2])


def test_preset_keys_that_cannot_apply_are_left_out_and_said(log_here, tmp_path):
    st = study(log_here, tmp_path, methods=[{"method": "proposed", "preset": "recommended"}],
               figures={"enabled": False})
    m = st.methods[0]
    assert m.label == "proposed-recommended"
    assert m.dropped == ("measurement.teach_frames",)
    assert m.overrides == {"controller.params.proposed.estimator": "design-gn",
                           "reference.refine_pose": True}
    run_replay_study(st)
    df = rows()
    # reference.refine_pose changes Algorithm 1: the reference comes from the recorded views
    assert df["reference_regenerated"].tolist() == [True]
    assert "measurement.teach_frames left out" in Path("reports/t/table.md").read_text()


# --- outputs ------------------------------------------------------------------------------


def test_foreign_files_are_refused_and_own_files_rewritten(log_here, tmp_path):
    st = study(log_here, tmp_path, figures={"enabled": False})
    out = Path("reports/t")
    out.mkdir(parents=True)
    (out / "runs.csv").write_text("not ours\n")
    with pytest.raises(ConfigError, match="runs.csv: not written by tfvs"):
        run_replay_study(st)
    assert (out / "runs.csv").read_text() == "not ours\n"
    (out / "runs.csv").unlink()
    files = run_replay_study(st)
    first = (out / "table.md").read_text()
    assert run_replay_study(st) == files and (out / "table.md").read_text() == first
    owned = set(json.loads((out / MANIFEST).read_text())["files"])
    assert {"runs.csv", "table.csv", "table.md", "study.json", "study.yaml"} <= owned


# --- the shipped study, with no simulation at all -------------------------------------------


def test_shipped_noise_study_runs_without_simulation(tmp_path, monkeypatch):
    import tfvs_cli.pipeline.record as record
    import tfvs_cli.pipeline.servo as servo
    import tfvs_cli.vision.render as render
    import tfvs_cli.world.plants as plants
    import tfvs_cli.world.sensors as sensors

    def no_simulation(*a, **k):
        raise AssertionError("a replay study must not simulate")

    for mod, name in ((plants, "make_plant"), (sensors, "make_sensor"),
                      (servo, "make_plant"), (servo, "make_sensor"),
                      (record, "make_plant"), (record, "make_sensor"),
                      (servo, "run_servo"), (record, "teach")):
        monkeypatch.setattr(mod, name, no_simulation)
    for name in dir(render):
        if name.startswith("render"):
            monkeypatch.setattr(render, name, no_simulation)
    data = read_yaml(NOISE_STUDY)
    # the shipped study, smaller: its log (absolute path), methods and levels, 2 seeds
    data["replay"]["logs"] = [str((NOISE_STUDY.parent / p).resolve())
                              for p in data["replay"]["logs"]]
    data["seeds"] = 2
    st = validate_replay_study(data, str(NOISE_STUDY), name_default="replay_noise")
    assert [m.label for m in st.methods] == ["proposed", "tensor-pose", "2.5d", "ibvs"]
    files = run_replay_study(st)
    names = {f.name for f in files}
    assert {"runs.csv", "table.csv", "table.md", "drift_vs_level.png",
            "replay_demo_proposed_twist_deviation.png"} <= names
    df = rows("replay_noise")
    assert len(df) == 4 * 3 * 2 and (df["status"] == "ok").all()
    assert (df["config_hash"] == load_recorded_run(LOG).config_hash).all()
    exact = df[df["sigma_px"] == 0.0]
    assert (exact["twist_dev_max"] == 0.0).all()  # two replays on this machine
    # against the log written on another machine: to rounding (0.0 on the machine that wrote it)
    assert (exact[exact["method"] == "proposed"]["twist_vs_log_max"] <= CROSS_MACHINE_TOL).all()
    md = Path("reports/replay_noise/table.md").read_text()
    assert "## Protocol" in md and "150 frames" in md and "Seeds: 0, 1" in md


def test_pixels_re_measured_from_the_logged_images_reproduce_the_log(log_here, run):
    """The log's images, detected and tracked again with the servo's blob tracker, give the
    logged pixels exactly: the replayed twists equal the logged ones bit for bit."""
    again = load_recorded_run(log_here, measurements="images")
    assert again.frames == run.frames == 150
    assert float(np.max(np.abs(again.uv - run.uv))) == 0.0
    res = replay_open_loop(again)
    assert float(np.max(np.abs(res.twist - run.twist))) == 0.0


def test_another_tracker_on_the_same_images_moves_the_twists(run):
    """KLT instead of the blob tracker on the same frames: the measurement chain's own noise,
    seen through the controller."""
    klt = load_recorded_run(LOG, measurements="images", tracker="klt",
                            tracker_params={"win_size": 41})
    assert klt.frames > 10
    d_uv = np.abs(klt.uv - run.uv[: klt.frames])
    assert 1e-4 < float(d_uv.max()) < 1.0  # sub-pixel, and not identical
    res = replay_open_loop(klt)
    dev = np.abs(res.twist - run.twist[: klt.frames]).max()
    assert dev > 0.0


def test_image_measurements_in_a_study_file(log_here, tmp_path):
    run_replay_study(study(log_here, tmp_path,
                           replay={"logs": [str(log_here)], "measurements": "images"}))
    df = rows()
    assert (df["twist_vs_log_max"] == 0.0).all()


def test_open_loop_is_drawn_beside_the_closed_loop_study(log_here, tmp_path):
    """`report.closed_loop` names a closed-loop study folder: the figure matches each method
    and level present in both, leaves the unperturbed (zero-deviation) cells out, and says so
    in what it returns."""
    from tfvs_cli.reports.replay_report import open_vs_closed_figure

    st = study(log_here, tmp_path, methods=["proposed", "ibvs"],
               perturbation={"type": "pixel_noise", "sigma_px": [0.0, 0.5]})
    runs = pd.DataFrame({"method": ["proposed", "proposed", "ibvs", "ibvs", "ibvs"],
                         "sigma_px": [0.0, 0.5, 0.0, 0.5, 0.5],
                         "twist_dev_rms": [0.0, 0.1, 0.0, 0.004, 0.006]})
    closed = tmp_path / "cl" / "table.csv"
    closed.parent.mkdir()
    pd.DataFrame({"method": ["proposed", "proposed", "ibvs", "ibvs", "pbvs"],
                  "sigma_px": [0.0, 0.5, 0.0, 0.5, 0.5],
                  "e_T_mean": [1e-7, 0.016, 1e-7, 8e-4, 0.01],
                  "e_R_mean": [1e-7, 0.04, 1e-7, 6e-4, 0.01]}).to_csv(closed, index=False)
    info = {}
    path = open_vs_closed_figure(st, runs, closed, tmp_path / "f.png", info=info)
    assert path.is_file() and path.stat().st_size > 10_000
    assert info["points"] == 2 and info["methods"] == ["proposed", "ibvs"]  # pbvs: not replayed
    assert info["levels"] == ["0.5"]
