"""Names of the servoing methods and a factory: the section 6.1 comparison in one place.

==============  ===========================================================================
``proposed``    trifocal-tensor features with the adaptive law (35)-(36)
``homography``  Method 1: homography elements + one point (Silveira & Malis 2012)
``tensor-all``  Method 2: all 27 elements of T_bar, law (10)
``tensor-pose`` Method 3: SVD pose from the tensor, PBVS
``2.5d``        Method 4: 2 1/2 D VS (Malis & Chaumette 2000)
``ibvs``        point-feature IBVS, depth current / desired / mean
``pbvs``        PBVS from the true or an estimated pose
==============  ===========================================================================
"""

from __future__ import annotations

import inspect

from tfvs_cli.control.base import Controller, Task
from tfvs_cli.control.homography import HomographyController
from tfvs_cli.control.ibvs import IBVSController
from tfvs_cli.control.pbvs import PBVSController
from tfvs_cli.control.proposed import ProposedController
from tfvs_cli.control.tensor_all import TensorAllController
from tfvs_cli.control.tensor_pose import TensorPoseController
from tfvs_cli.control.two_half_d import TwoHalfDController

METHODS = ("proposed", "homography", "tensor-all", "tensor-pose", "2.5d", "ibvs", "pbvs")

_CLASSES = {
    "proposed": ProposedController,
    "homography": HomographyController,
    "tensor-all": TensorAllController,
    "tensor-pose": TensorPoseController,
    "2.5d": TwoHalfDController,
    "ibvs": IBVSController,
    "pbvs": PBVSController,
}

#: The loop gains of each method: what ``controller.gain_scale`` multiplies. Scaling all of
#: them by s is a rescaling of time of the continuous closed loop (the error follows the same
#: path s times faster), so s is the loop's gain-times-delay knob. The proposed law's k3 is
#: not one: (36) integrates k3 e_T^T [T_bar_(1l)]x w, already s times faster through w, so
#: scaling k1, k2 alone is the time rescaling of (35)-(36) (k3 is a weight of V (39)).
LOOP_GAINS = {
    "proposed": ("k1", "k2"),
    "homography": ("lambda_v", "lambda_w"),
    "tensor-all": ("k",),
    "tensor-pose": ("k_v", "k_w"),
    "2.5d": ("k",),
    "ibvs": ("k",),
    "pbvs": ("k",),
}
assert tuple(LOOP_GAINS) == METHODS


def scale_gains(method: str, params: dict | None, gain_scale: float) -> dict:
    """``params`` with every loop gain of ``method`` (:data:`LOOP_GAINS`, defaults filled
    in) multiplied by ``gain_scale`` (> 0, dimensionless); the other parameters unchanged."""
    if not gain_scale > 0:
        raise ValueError(f"gain_scale: expected a number > 0, got {gain_scale!r}")
    params = {} if params is None else dict(params)
    if gain_scale == 1.0:
        return params
    defaults = method_parameters(method)
    for name in LOOP_GAINS[method]:
        params[name] = float(gain_scale) * float(params.get(name, defaults[name]))
    return params


def method_parameters(method: str) -> dict:
    """The keyword parameters of a method and their defaults, ``{name: default}``."""
    cls = _lookup(method)
    sig = inspect.signature(cls.__init__)
    return {p.name: p.default for p in sig.parameters.values()
            if p.kind is inspect.Parameter.KEYWORD_ONLY}


def _lookup(method: str):
    try:
        return _CLASSES[method]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {method!r}; known methods: {', '.join(METHODS)}") \
            from None


def make_controller(method: str, task: Task, params: dict | None = None) -> Controller:
    """Build the controller of ``method`` for ``task`` with keyword ``params``.

    Parameters
    ----------
    method : str
        One of :data:`METHODS`.
    task : Task
    params : dict, optional
        Gains and options of the method (see each class); missing ones take their defaults.

    Raises
    ------
    ValueError
        For an unknown method, an unknown parameter name (the accepted ones are listed) or an
        invalid parameter value.
    """
    cls = _lookup(method)
    params = {} if params is None else dict(params)
    accepted = method_parameters(method)
    for name in params:
        if name not in accepted:
            raise ValueError(f"unknown parameter {name!r} for method {method!r}; accepted: "
                             f"{', '.join(accepted) or 'none'}")
    try:
        return cls(task, **params)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"method {method!r}: {exc}") from exc
