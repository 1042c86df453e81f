"""A study's runs: the typed :class:`RunSpec` and the expansion of a study into its runs.

Every run is a pure function of its spec (its random draws come from the seed), identified
by :func:`run_id`, a hash of the resolved scenario configuration with its seed, the
controller and any injected pose error.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

from tfvs_cli.config.perturbations import Draw, coarse_K
from tfvs_cli.config.scenario import ScenarioConfig, validate_config
from tfvs_cli.config.study import Study, apply_overrides
from tfvs_cli.errors import ConfigError

POSE_COLUMNS = ("drot_x_deg", "drot_y_deg", "drot_z_deg", "dt_x_frac", "dt_y_frac",
                "dt_z_frac")
K_COLUMNS = ("fx_used", "fy_used", "cx_used", "cy_used")


@dataclass(frozen=True, eq=False)
class RunSpec:
    """One closed loop of a study (picklable: it travels to pool and Dask workers).

    Attributes
    ----------
    run_id : str
        :func:`run_id` of the spec.
    study, scenario, method : str
        Study name, scenario label, method label.
    controller : str
        The controller's registry name.
    seed : int
    levels : dict
        Perturbation columns of the run (table groups and descriptive columns).
    cfg : ScenarioConfig
        The resolved, validated scenario (seed included).
    pose_delta : tuple of 6 float or None
        Error injected into ^dR_i (θu, deg) and the unit ^dt_i (fractions) before Algorithm 1.
    keep_trajectory : bool
        Keep the trajectory for figures.
    twin_key : str or None
        :func:`seed_free_key`.
    """

    run_id: str
    study: str
    scenario: str
    method: str
    controller: str
    seed: int
    levels: dict
    cfg: ScenarioConfig
    pose_delta: tuple | None
    keep_trajectory: bool
    twin_key: str | None

    def head(self) -> dict:
        """The identifying columns of the run's row."""
        return {"run_id": self.run_id, "study": self.study, "scenario": self.scenario,
                "method": self.method, "controller": self.controller, "seed": self.seed,
                **self.levels}


def run_id(cfg: ScenarioConfig, method: str, pose_delta) -> str:
    """Hash of (resolved scenario config incl. seed, controller, injected pose error)."""
    blob = json.dumps({"cfg": cfg.dump(), "method": method,
                       "pose_delta": None if pose_delta is None else list(pose_delta)},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def seed_free_key(cfg: ScenarioConfig, method: str, pose_delta) -> str | None:
    """For a run that draws no random number (points mode without pixel noise; the pose
    error, if any, fixed), the id it shares with the same run under any other seed; else
    None. Such runs give the same numbers whatever the seed (checked by the tests)."""
    m = cfg.measurement
    if cfg.camera.mode != "points" or m.pixel_noise_std != 0 or (m.desired_noise_std or 0) != 0:
        return None
    if m.latency_jitter_frames:  # the jitter is drawn from the servo stream
        return None
    return run_id(cfg.model_copy(update={"seed": 0}), method, pose_delta) + "-any-seed"


def _keep(study: Study, row: dict, seed_index: int) -> bool:
    fig = study.figures
    if not fig.enabled or fig.keep == "none":
        return False
    if fig.keep == "first_seed" and seed_index != 0:
        return False
    return all(row.get(k) == v for k, v in fig.match.items())


def expand_runs(study: Study) -> list[RunSpec]:
    """All runs of a study in a fixed order: scenarios x methods x levels x seeds.

    Raises
    ------
    ConfigError
        Two runs of the study are identical.
    """
    runs, seen = [], {}
    for sc in study.scenarios:
        for m in study.methods:
            base = validate_config(apply_overrides(sc.cfg, m.overrides, study.source,
                                                   "methods"), f"{study.source}: methods")
            for lv in study.levels:
                data = apply_overrides(base, lv.overrides, study.source, "perturbation")
                for i, seed in enumerate(study.seeds):
                    d = dict(data, seed=seed)
                    cols = {**lv.columns, **lv.extra}
                    pose = lv.pose_delta
                    if isinstance(pose, Draw):
                        pose = pose.sample(seed)
                    if pose is not None:
                        pose = tuple(pose)
                        cols.update(zip(POSE_COLUMNS, pose, strict=True))
                    if lv.K_draw is not None:
                        K = coarse_K(d["camera"], lv.K_draw, seed)
                        d["measurement"] = dict(d["measurement"], K_used=K)
                        cols.update(zip(K_COLUMNS, K, strict=True))
                    cfg = validate_config(d, f"{study.source}: run")
                    rid = run_id(cfg, m.method, pose)
                    row = {"scenario": sc.label, "method": m.label, "seed": seed, **cols}
                    if rid in seen:
                        raise ConfigError(f"{study.source}: methods/perturbation: runs {row} "
                                          f"and {seen[rid]} are identical")
                    seen[rid] = row
                    runs.append(RunSpec(rid, study.name, sc.label, m.label, m.method, seed,
                                        cols, cfg, pose, _keep(study, row, i),
                                        seed_free_key(cfg, m.method, pose)))
    return runs
