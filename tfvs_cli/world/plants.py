"""Plant construction from a configuration: the free-flying camera or the DART arm."""

from __future__ import annotations

import numpy as np

from tfvs_cli.config.scenario import PLANT_TYPES, ScenarioConfig
from tfvs_cli.geometry import make_T, se3_inverse, so3_exp
from tfvs_cli.sim.free import FreeFlyingCamera
from tfvs_cli.world import batch
from tfvs_cli.world.scenario import Scenario

#: The DART world has z up; the scenario world (= target frame) has y down and the desired
#: camera looking along +z. Columns: the DART axes in scenario-world coordinates.
W_R_DART = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: Camera on the flange, 6 cm out, its optical axis tilted 60 deg from the tool axis about the
#: flange x axis. Measured: with the optical axis along the tool axis the shipped scenarios put
#: the wrist near its q5 = 0 singularity (smallest singular value of the camera Jacobian 0.02,
#: DLS damping active); the tilt keeps it at 0.08 or more at every desired and initial pose.
FLANGE_T_CAMERA = make_T(so3_exp(np.deg2rad([60.0, 0.0, 0.0])), [0.0, 0.0, 0.06])


class FreeCamera(FreeFlyingCamera):
    """The free-flying camera, integrated by the lockstep engine's stage with one loop
    (:func:`tfvs_cli.world.batch.integrate_free`), so that a single run and a batched one
    move the camera by the same bits."""

    def step(self, twist: np.ndarray, dt: float) -> None:
        twist = np.asarray(twist, dtype=float)
        if twist.shape != (6,):
            raise ValueError(f"twist must have shape (6,), got {twist.shape}")
        self._w_T_c = batch.integrate_free(self._w_T_c[None], twist[None], np.array([dt]))[0]


class ArmCamera:
    """The DART UR5 seen from the scenario world: poses converted, twists unchanged.

    The base sits behind, below and to the side of the camera's working volume: 0.4 m behind,
    0.2 m below and 0.25 m to the right of the midpoint of the desired and initial camera
    positions. Measured: the desired, initial and midway poses of all shipped scenarios are
    then reachable with the camera looking at the target (closer or centred bases are not).
    """

    name = "arm"

    def __init__(self, scn: Scenario, *, physics_rate_hz: float, gravity: bool):
        from tfvs_cli.sim.arm import ArmPlant

        self.w_T_D = make_T(W_R_DART, np.zeros(3))
        self.D_T_w = se3_inverse(self.w_T_D)
        mid = 0.5 * (scn.w_T_d[:3, 3] + scn.w_T_i[:3, 3])
        back = -scn.w_T_d[:3, 2]  # away from the target along the desired optical axis
        down = -W_R_DART[:, 2]  # world direction of DART's -z
        base_w = mid + 0.4 * back + 0.2 * down + 0.25 * W_R_DART[:, 0]
        D_T_base = make_T(np.eye(3), W_R_DART.T @ base_w)
        self.arm = ArmPlant(FLANGE_T_CAMERA, D_T_base, physics_rate_hz=physics_rate_hz,
                            gravity=gravity, w_T_target=self.D_T_w)

    def reset(self, w_T_c: np.ndarray) -> None:
        self.arm.reset(self.D_T_w @ w_T_c)

    def step(self, twist: np.ndarray, dt: float) -> None:
        self.arm.step(twist, dt)

    @property
    def w_T_c(self) -> np.ndarray:
        return self.w_T_D @ self.arm.w_T_c

    def state(self) -> dict:
        s = self.arm.state()
        s["w_T_c"] = self.w_T_c.tolist()
        s["link_transforms"] = {name: (self.w_T_D @ np.asarray(T)).tolist()
                                for name, T in s["link_transforms"].items()}
        return s


def _arm(cfg: ScenarioConfig, scn: Scenario):
    plant = ArmCamera(scn, physics_rate_hz=cfg.plant.physics_rate_hz, gravity=cfg.plant.gravity)
    plant.reset(scn.w_T_i)
    return plant


#: The plant of each ``plant.type`` (the vocabulary is :data:`PLANT_TYPES`).
PLANTS = {"free": lambda cfg, scn: FreeCamera(scn.w_T_i), "arm": _arm}
assert tuple(PLANTS) == PLANT_TYPES


def make_plant(cfg: ScenarioConfig, scn: Scenario):
    """The configured plant, with the camera at the initial pose."""
    return PLANTS[cfg.plant.type](cfg, scn)
