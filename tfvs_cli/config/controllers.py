"""Each controller's parameters as a frozen model, checked when a config is loaded.

The defaults are the controllers' own (a test compares them with the constructors'
signatures), and the option vocabularies are imported from the controller modules, so that
they appear once. ``controller.params.<method>`` holds the parameters of any method, so one
scenario can carry the gains of every method a study compares.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

from pydantic import Field, NonNegativeInt, field_validator

from tfvs_cli.config.base import Frozen
from tfvs_cli.control import homography, ibvs, pbvs, proposed
from tfvs_cli.control.registry import METHODS, scale_gains

#: A gain (1/s or its method's unit): positive and bounded.
Gain = Annotated[float, Field(gt=0.0, le=1e3)]
#: A depth or distance estimate, m.
Depth = Annotated[float, Field(gt=0.0, le=1e3)]
#: A control point: the centroid of the plane points in the desired image, or a point index.
ControlPoint = Literal["centroid"] | NonNegativeInt
PointTriple = Annotated[list[NonNegativeInt], Field(min_length=3, max_length=3)]


class ProposedParams(Frozen):
    """The proposed law (35)-(36): gains k1 (translation), k2 (rotation), k3 (adaptation of
    d̂*), the initial d̂*, the tensor estimator and the degeneracy monitor."""

    k1: Gain = 0.15
    k2: Gain = 0.3
    k3: Gain = 1.0
    d_star_hat0: Depth = 0.4
    estimator: Literal[proposed.ESTIMATORS] = "linear"
    feature_filter: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    # the monitor's threshold on s2/s1 of the tensor estimate (>= 1; 0 = off)
    min_conditioning: Annotated[float, Field(ge=0.0, le=1e12)] = 0.0
    on_degenerate: Literal[proposed.MONITOR_ACTIONS] = "hold"
    # not the paper's: "geodesic" = w = -k2 θu read off Q_bar (docs/geodesic_rotation.md)
    rotation_feature: Literal[proposed.ROTATION_FEATURES] = "paper"
    OMITTED_AT: ClassVar[dict[str, Any]] = {"rotation_feature": "paper"}


class HomographyParams(Frozen):
    """Method 1: v = lambda_v e_v, w = lambda_w e_w."""

    lambda_v: Gain = 4.0
    lambda_w: Gain = 0.3
    estimator: Literal[homography.ESTIMATORS] = "virtual-plane"
    plane: PointTriple | None = None
    control_point: ControlPoint = "centroid"


class TensorAllParams(Frozen):
    """Method 2: all 27 elements of T̄, gain k, constant d̂*."""

    k: Gain = 0.3
    d_star_hat: Depth = 0.4


class TensorPoseParams(Frozen):
    """Method 3: PBVS on the pose from the tensor."""

    k_v: Gain = 0.3
    k_w: Gain = 0.3
    d_star_hat: Depth = 0.4


class TwoHalfDParams(Frozen):
    """Method 4: 2 1/2 D visual servoing."""

    k: Gain = 0.3
    d_hat: Depth = 1.5
    control_point: ControlPoint = "centroid"
    estimator: Literal[homography.ESTIMATORS] = "virtual-plane"
    plane: PointTriple | None = None
    n_ref: Annotated[list[Annotated[float, Field(ge=-1e3, le=1e3)]],
                     Field(min_length=3, max_length=3)] = [0.0, 0.0, 1.0]

    @field_validator("n_ref")
    @classmethod
    def _nonzero(cls, v):
        if not any(v):
            raise ValueError("must be a non-zero 3-vector")
        return v


class IBVSParams(Frozen):
    """Point IBVS."""

    k: Gain = 0.3
    depth: Literal[ibvs.DEPTH_OPTIONS] = "mean"


class PBVSParams(Frozen):
    """PBVS from the true or an estimated pose."""

    k: Gain = 0.3
    pose: Literal[pbvs.POSE_OPTIONS] = "estimated"


#: The parameter model of each method.
PARAMS: dict[str, type[Frozen]] = {
    "proposed": ProposedParams, "homography": HomographyParams,
    "tensor-all": TensorAllParams, "tensor-pose": TensorPoseParams,
    "2.5d": TwoHalfDParams, "ibvs": IBVSParams, "pbvs": PBVSParams,
}
assert tuple(PARAMS) == METHODS


class ControllerParams(Frozen):
    """``controller.params``: the parameters of any method (null: its defaults)."""

    proposed: ProposedParams | None = None
    homography: HomographyParams | None = None
    tensor_all: TensorAllParams | None = Field(None, alias="tensor-all")
    tensor_pose: TensorPoseParams | None = Field(None, alias="tensor-pose")
    two_half_d: TwoHalfDParams | None = Field(None, alias="2.5d")
    ibvs: IBVSParams | None = None
    pbvs: PBVSParams | None = None

    def of(self, method: str) -> dict:
        """The keyword parameters of ``method`` (empty: the controller's defaults)."""
        name = {"tensor-all": "tensor_all", "tensor-pose": "tensor_pose",
                "2.5d": "two_half_d"}.get(method, method)
        p = getattr(self, name)
        return {} if p is None else p.model_dump()


class ControllerConfig(Frozen):
    """``controller``: the method servoing uses by default and every method's parameters."""

    method: Literal[METHODS] = "proposed"
    params: ControllerParams = ControllerParams()
    # multiplies every loop gain of every method (control.registry.LOOP_GAINS), e.g. to find
    # the gain margin under latency (study delay_margins)
    gain_scale: Annotated[float, Field(gt=0.0, le=1e3)] = 1.0
    OMITTED_AT: ClassVar[dict[str, Any]] = {"gain_scale": 1.0}

    def of(self, method: str) -> dict:
        """The keyword parameters of ``method`` with its loop gains times ``gain_scale``
        (empty at scale 1 with no parameters set: the controller's defaults)."""
        return scale_gains(method, self.params.of(method), self.gain_scale)
