"""Every perturbation kind of tfvs_cli/config/perturbations.py: a valid study with it
validates and expands into the expected runs, whose configurations carry each level's
change; an invalid value is refused naming ``perturbation.<key>``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tfvs_cli.config.perturbations import KINDS
from tfvs_cli.config.scenario import load_config
from tfvs_cli.config.study import validate_study
from tfvs_cli.errors import ConfigError
from tfvs_cli.studies.spec import RunSpec, expand_runs

SOURCE = "study-file"
GENERAL_MOTION = str(Path(__file__).resolve().parents[1]
                     / "configs/scenarios/general_motion.yaml")
METHODS = ["proposed", "ibvs"]
SEEDS = [0, 3]
BASE = load_config(GENERAL_MOTION)
FX, FY = BASE.camera.fx, BASE.camera.fy
W, H = BASE.camera.width, BASE.camera.height


def study(perturbation: dict) -> dict:
    return {"name": "t", "scenarios": [GENERAL_MOTION], "methods": list(METHODS),
            "seeds": list(SEEDS), "perturbation": perturbation}


def _unchanged(run: RunSpec) -> None:
    """The run's configuration is the scenario's, but for the seed."""
    assert run.cfg.dump() == {**BASE.dump(), "seed": run.seed}
    assert run.pose_delta is None


def check_none(run: RunSpec) -> None:
    assert run.levels == {}
    _unchanged(run)


def check_pixel_noise(run: RunSpec) -> None:
    assert run.cfg.measurement.pixel_noise_std == run.levels["sigma_px"]
    assert run.cfg.dump() == {**BASE.dump(), "seed": run.seed,
                              "measurement": {**BASE.dump()["measurement"],
                                              "pixel_noise_std": run.levels["sigma_px"]}}


def check_real_points(run: RunSpec) -> None:
    assert run.cfg.reference.real_points is run.levels["real_points"]


#: The rot_axis column of each swept axis and its unit vector ([0, 3, 4] is normalised).
AXES = {"z": [0.0, 0.0, 1.0], "x": [1.0, 0.0, 0.0], "[0,0.6,0.8]": [0.0, 0.6, 0.8]}


def check_initial_rotation(run: RunSpec) -> None:
    u = np.array(AXES[run.levels["rot_axis"]])
    np.testing.assert_allclose(run.cfg.initial_error.rotation_deg, run.levels["rot_deg"] * u,
                               rtol=0, atol=1e-12)
    # the translation is kept
    assert run.cfg.initial_error.translation_m == BASE.initial_error.translation_m


def check_coarse_pose(run: RunSpec) -> None:
    if run.levels["pose_error"] == "exact":
        _unchanged(run)
        return
    # the error is injected before Algorithm 1, not in the config: 5 deg and 5 % per axis
    assert run.cfg.dump() == {**BASE.dump(), "seed": run.seed}
    pattern = run.levels["pose_pattern"]
    signs = np.array([1.0 if c == "+" else -1.0 for c in pattern])
    np.testing.assert_array_equal(run.pose_delta, signs * [5.0, 5.0, 5.0, 0.05, 0.05, 0.05])


def check_coarse_K(run: RunSpec) -> None:
    if run.levels["K_error"] == "exact":
        _unchanged(run)
        assert run.cfg.measurement.K_used is None
        return
    fx, fy, cx, cy = run.cfg.measurement.K_used
    # uniform draw in [-0.2, 0.2] per focal length, per seed; principal point at the centre
    assert abs(fx / FX - 1.0) <= 0.2 and abs(fy / FY - 1.0) <= 0.2
    assert (fx, fy) != (FX, FY)
    assert (cx, cy) == (W / 2.0, H / 2.0)
    assert [run.levels[k] for k in ("fx_used", "fy_used", "cx_used", "cy_used")] == \
        [fx, fy, cx, cy]


def check_latency(run: RunSpec) -> None:
    m = run.cfg.measurement
    assert (m.latency_frames, m.latency_jitter_frames) == (run.levels["delay_frames"], 1)
    assert run.cfg.controller.gain_scale == run.levels["gain_scale"]
    # keys at their neutral value (no delay, scale 1) are left out of the dump
    meas = {**BASE.dump()["measurement"], "latency_jitter_frames": 1}
    if m.latency_frames:
        meas["latency_frames"] = m.latency_frames
    ctl = dict(BASE.dump()["controller"])
    if run.levels["gain_scale"] != 1.0:
        ctl["gain_scale"] = run.levels["gain_scale"]
    assert run.cfg.dump() == {**BASE.dump(), "seed": run.seed, "measurement": meas,
                              "controller": ctl}


@dataclass(frozen=True)
class Case:
    perturbation: dict
    n_levels: int  # from the kind's keys, computed by hand below
    check: Callable[[RunSpec], None]
    invalid: dict  # one bad value
    key: str  # the dotted key its error names


CASES = {
    "none": Case({"type": "none"}, 1, check_none,
                 {"type": "none", "sigma_px": [1.0]}, "perturbation.sigma_px"),
    "pixel_noise": Case({"type": "pixel_noise", "sigma_px": [0.0, 0.5, 2.0]}, 3,
                        check_pixel_noise,
                        {"type": "pixel_noise", "sigma_px": [0.5, -1.0]},
                        "perturbation.sigma_px[1]"),
    "real_points": Case({"type": "real_points"}, 2, check_real_points,  # default [false, true]
                        {"type": "real_points", "values": ["yes"]}, "perturbation.values[0]"),
    # z with the shared angles (3), x with its own (2), a tilted axis [0, 3, 4] (3): 8
    "initial_rotation": Case({"type": "initial_rotation",
                              "axes": ["z", {"axis": "x", "angles_deg": [10.0, 20.0]},
                                       [0.0, 3.0, 4.0]],
                              "angles_deg": [30.0, 90.0, 170.0]}, 8, check_initial_rotation,
                             {"type": "initial_rotation", "axes": ["w"]},
                             "perturbation.axes"),
    # the exact pose plus two of the 64 sign patterns: 3
    "coarse_pose": Case({"type": "coarse_pose", "rotation_deg": 5.0, "translation_frac": 0.05,
                         "patterns": ["+-+-+-", [-1, -1, 1, 1, -1, 1]]}, 3, check_coarse_pose,
                        {"type": "coarse_pose", "patterns": ["+-+"]},
                        "perturbation.patterns"),
    # the true K plus one per-seed uniform draw: 2
    "coarse_K": Case({"type": "coarse_K", "focal_frac": 0.2, "draw": "uniform"}, 2,
                     check_coarse_K,
                     {"type": "coarse_K", "focal_frac": 0.95}, "perturbation.focal_frac"),
    # 3 delays x 2 gain scales: 6
    "latency": Case({"type": "latency", "frames": [0, 2, 4], "jitter_frames": 1,
                     "gain_scales": [1.0, 8.0]}, 6, check_latency,
                    {"type": "latency", "frames": [25], "jitter_frames": 6},
                    "perturbation.jitter_frames"),
}


def test_every_perturbation_kind_has_a_case():
    assert set(CASES) == set(KINDS), "give the new perturbation kind a CASES entry"


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_perturbation_kind_is_validated_and_expanded(kind):
    case = CASES[kind]
    s = validate_study(study(case.perturbation), SOURCE)
    assert s.kind == kind
    assert len(s.levels) == case.n_levels
    runs = expand_runs(s)
    expected = case.n_levels * len(SEEDS) * len(METHODS)
    assert len(runs) == expected == s.n_runs
    assert len({r.run_id for r in runs}) == expected
    # every (method, level, seed) once; the level columns of the study on every run
    cells = {(r.method, tuple(sorted((k, str(v)) for k, v in r.levels.items())), r.seed)
             for r in runs}
    assert len(cells) == expected
    for r in runs:
        assert r.method in METHODS and r.seed in SEEDS and r.cfg.seed == r.seed
        assert set(s.level_columns) <= set(r.levels)
        case.check(r)

    with pytest.raises(ConfigError) as err:
        validate_study(study(case.invalid), SOURCE)
    assert str(err.value).startswith(f"{SOURCE}: {case.key}: "), str(err.value)


def test_coarse_draws_are_per_seed_and_reproducible():
    """A drawn pose error or K comes from the seed's perturbation stream: it changes with
    the seed and not between two expansions."""
    for p in ({"type": "coarse_pose", "draw": "random_signs"},
              {"type": "coarse_K", "draw": "uniform"}):
        runs = expand_runs(validate_study(study(p), SOURCE))
        again = expand_runs(validate_study(study(p), SOURCE))
        assert [r.run_id for r in runs] == [r.run_id for r in again]
        drawn = [r for r in runs if r.levels.get("pose_error", r.levels.get("K_error"))
                 == "coarse" and r.method == "proposed"]
        assert len(drawn) == len(SEEDS)
        a, b = (r.pose_delta or tuple(r.cfg.measurement.K_used) for r in drawn)
        assert a != b


def test_patterns_with_a_random_draw_name_the_key():
    with pytest.raises(ConfigError) as err:
        validate_study(study({"type": "coarse_K", "draw": "uniform", "patterns": ["++"]}),
                       SOURCE)
    assert str(err.value).startswith(f"{SOURCE}: perturbation.patterns: "), str(err.value)
