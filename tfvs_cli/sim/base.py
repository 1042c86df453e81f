"""The plant interface: something that carries the camera and obeys a camera twist."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Plant(Protocol):
    """A camera carrier driven by camera-frame twists.

    ``w_T_c`` is the (4, 4) pose of the camera frame in the world. ``step`` applies the
    commanded camera twist (v, w) (m/s, rad/s, camera frame) for ``dt`` seconds.
    """

    name: str

    def reset(self, w_T_c: np.ndarray) -> None: ...

    def step(self, twist: np.ndarray, dt: float) -> None: ...

    @property
    def w_T_c(self) -> np.ndarray: ...

    def state(self) -> dict: ...
