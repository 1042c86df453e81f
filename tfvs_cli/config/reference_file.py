"""The reference YAML written by ``tfvs generate-reference``, as a frozen model.

Every entry is checked on reading: shapes, finiteness, rotations that are rotations, indices
in range, and a non-zero designed ^dt_*. A damaged file is a :class:`~tfvs_cli.errors.
ConfigError` naming the file and the key, never a run that starts with NaN.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import Field, NonNegativeInt, model_validator

from tfvs_cli.config.base import Frozen, at_least, exactly

#: Format version of the reference YAML.
REFERENCE_FORMAT = 1

Vec3 = Annotated[list[float], exactly(3)]
Mat3 = Annotated[list[Vec3], exactly(3, "rows")]
Tensor3 = Annotated[list[Mat3], exactly(3, "slices")]
Index = Annotated[int, Field(ge=0, le=2)]


class Cheirality(Frozen):
    """Points in front of both cameras: the chosen essential candidate and the runner-up."""

    chosen: NonNegativeInt = 0
    runner_up: NonNegativeInt = 0


class Elements(Frozen):
    """Algorithm 2's choice: columns ``l`` (e_T), ``l1``, ``l2`` (e_Q), ``r`` = ^dR_*(l1)."""

    l: Index
    l1: Index
    l2: Index
    r: float
    a1: Annotated[float, Field(ge=0.0)]
    a2: Annotated[float, Field(ge=0.0)]

    @model_validator(mode="after")
    def _usable(self):
        if not abs(self.r) > 0:
            raise ValueError("r: must be non-zero (the law (35) divides by it)")
        return self


def _rotation(R, key: str) -> None:
    R = np.asarray(R, float)
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise ValueError(f"{key}: not a rotation matrix")


class ReferenceFile(Frozen):
    """A reference YAML (see :func:`tfvs_cli.pipeline.reference.reference_to_text`)."""

    format: Literal[REFERENCE_FORMAT]
    dataset: str = ""
    provenance: dict[str, str] = {}
    case: Literal["general", "pure_rotation"]
    virtual_points: bool = True
    d_R_i: Mat3
    d_t_i_unit: Vec3
    parallax_rad: Annotated[float, Field(ge=0.0)] = 0.0
    cheirality: Cheirality = Cheirality()
    T_i: Tensor3
    d_R_s: Mat3
    d_t_s: Vec3
    i_R_s: Mat3
    i_t_s: Vec3
    T_star: Tensor3
    m_s: Annotated[list[Vec3], at_least(7, "points")]
    T_bar_d: Tensor3
    Q_bar_d: Tensor3
    elements: Elements

    @model_validator(mode="after")
    def _geometry(self):
        for key in ("d_R_i", "d_R_s", "i_R_s"):
            _rotation(getattr(self, key), key)
        if not np.linalg.norm(self.d_t_s) > 0:
            raise ValueError("d_t_s: must be non-zero (F* would coincide with F_d)")
        for key in ("T_star", "T_bar_d", "Q_bar_d") + (("T_i",) if self.case == "general"
                                                       else ()):
            if not np.linalg.norm(getattr(self, key)) > 0:
                raise ValueError(f"{key}: an all-zero tensor")
        t = float(np.linalg.norm(self.d_t_i_unit))
        if self.case == "general" and abs(t - 1.0) > 1e-6:
            raise ValueError(f"d_t_i_unit: must have unit norm in the general case, got {t:.6g}")
        if any(abs(p[2]) < 1e-12 for p in self.m_s):
            raise ValueError("m_s: points at infinity (third coordinate 0)")
        return self
