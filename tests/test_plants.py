"""Every plant type follows a camera-frame twist: the reached pose against exact SE(3)
integration.

The twist convention (tfvs_cli/geometry.py ``se3_exp``, tfvs_cli/sim/free.py): ``(v, w)`` in
m/s and rad/s, expressed in the current camera frame and held over each frame period, so
after N frames of a constant twist ``xi`` the camera is at ``w_T_c @ se3_exp(xi * N * dt)``.
"""

from __future__ import annotations

import json
import typing
from pathlib import Path

import numpy as np
import pytest

from tfvs_cli.config.scenario import PlantConfig, load_config, with_overrides
from tfvs_cli.errors import PlantLimit
from tfvs_cli.geometry import se3_exp, se3_inverse, so3_log
from tfvs_cli.world.plants import make_plant
from tfvs_cli.world.scenario import build_scenario

GENERAL_MOTION = Path(__file__).resolve().parents[1] / "configs/scenarios/general_motion.yaml"
#: A small twist with all six components: 2.3 cm/s and 0.045 rad/s (2.6 deg/s).
TWIST = np.array([0.02, -0.01, 0.015, 0.03, -0.02, 0.025])
N_FRAMES = 30  # 1 s at the scenario's 30 Hz

#: Largest translation (m) and rotation (rad) error of the reached pose after N_FRAMES, per
#: plant type. free: exact integration, measured 2.3e-16 m and 1.4e-16 rad. arm: the UR5
#: resolves the twist by damped least squares once per frame (joint velocity held over the
#: period, so the camera twist drifts as the Jacobian changes), and DART's velocity servos
#: start from rest under gravity at 1 kHz physics; measured on general_motion's F_i with this
#: twist: 3.8e-5 m and 7.0e-5 rad after 30 frames (2.7 cm and 0.045 rad of motion, i.e. about
#: 0.15 % of it), growing linearly with N (1.3e-5 m, 2.3e-5 rad after 10 frames). The bounds
#: leave a factor of about 3.
TOLERANCE = {
    "free": (1e-12, 1e-12),
    "arm": (1.5e-4, 2e-4),
}


def plant_types() -> tuple[str, ...]:
    """The ``plant.type`` choices of the scenario model."""
    return typing.get_args(PlantConfig.model_fields["type"].annotation)


def test_every_plant_type_has_a_tolerance():
    assert set(plant_types()) == set(TOLERANCE), "give the new plant type a TOLERANCE entry"


def pose_distance(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (rad) of ``A^-1 B``."""
    E = se3_inverse(A) @ B
    return float(np.linalg.norm(E[:3, 3])), float(np.linalg.norm(so3_log(E[:3, :3])))


@pytest.mark.parametrize("plant_type", plant_types())
def test_every_plant_type_tracks_a_constant_twist(plant_type):
    cfg = with_overrides(load_config(GENERAL_MOTION), {"plant.type": plant_type})
    scn = build_scenario(cfg)
    plant = make_plant(cfg, scn)
    assert plant.name == plant_type
    # the plant starts at the initial pose (arm: IK polished to ~1e-15, measured 1.4e-15)
    start = plant.w_T_c
    np.testing.assert_allclose(start, scn.w_T_i, rtol=0, atol=1e-12)
    for _ in range(N_FRAMES):
        plant.step(TWIST, scn.dt)
    expected = scn.w_T_i @ se3_exp(TWIST * N_FRAMES * scn.dt)
    reached = plant.w_T_c
    d_t, d_r = pose_distance(expected, reached)
    tol_t, tol_r = TOLERANCE[plant_type]
    assert d_t <= tol_t and d_r <= tol_r, (plant_type, d_t, d_r)
    # the twist did move the camera well beyond the tolerance (the check is not vacuous)
    moved_t, moved_r = pose_distance(scn.w_T_i, expected)
    assert moved_t > 100 * tol_t and moved_r > 100 * tol_r
    # the pose is a rigid transform and state() is JSON-able
    np.testing.assert_allclose(reached[:3, :3].T @ reached[:3, :3], np.eye(3), atol=1e-12)
    json.dumps(plant.state())


def test_arm_refuses_an_unreachable_pose_with_plant_limit():
    """A pose 5 m away from the arm's working volume: a run outcome (status plant_limit), not
    a bug (CONTRIBUTING.md, "A plant"; measured 0.2 s for IK's 33 seeds)."""
    cfg = with_overrides(load_config(GENERAL_MOTION), {"plant.type": "arm"})
    scn = build_scenario(cfg)
    plant = make_plant(cfg, scn)
    far = scn.w_T_i.copy()
    far[:3, 3] += [5.0, 0.0, 0.0]
    with pytest.raises(PlantLimit, match="out of the UR5's reach"):
        plant.reset(far)
