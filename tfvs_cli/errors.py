"""The outcome taxonomy: one base class, bad input, and run outcomes.

=====================  =========================================================================
``TfvsError``          base of every error the tool raises on purpose
``BadInput``           the user's input is wrong: the CLI prints one line and exits with 2
``ConfigError``        a configuration file or option; the message is ``file: dotted.key: msg``
``LogFormatError``     an MCAP file that is not a readable tfvs dataset or log
``RunOutcome``         a closed loop ended this way; a result, written as a status row
``FeatureLost``        a point left the image, passed behind the camera or was lost by tracking
``OutOfView``          the target is not in view at a taught pose (the start, not the method)
``Degenerate``         the geometry leaves the method undefined (planar scene, no parallax, ...)
``PlantLimit``         the plant cannot follow (unreachable pose, joint limits)
``TooFewPoints``       fewer points are visible than the method needs (partial visibility)
=====================  =========================================================================

Anything else raised inside a run is a bug: a study stops and saves the run id and the
traceback (``tfvs_cli.studies.runner``); it never becomes a row of statistics. The maths
layers raise ``Degenerate`` (a ``ValueError``) for degenerate geometry and plain
``ValueError`` for misuse such as a wrong shape.
"""

from __future__ import annotations


class TfvsError(Exception):
    """Base of the tool's own errors."""


class BadInput(TfvsError):
    """Bad usage or input: exit code 2."""


class ConfigError(BadInput, ValueError):
    """Invalid configuration; the message names the file and the key."""


class LogFormatError(BadInput, ValueError):
    """Not a tfvs MCAP file of the expected kind, or damaged beyond recovery."""


class RunOutcome(TfvsError):
    """How a closed loop ended when it did not finish normally; ``status`` names the row."""

    status = "failed"


class FeatureLost(RunOutcome):
    """A point left the image, passed behind the camera, or was lost by the tracker."""

    status = "feature_loss"


class OutOfView(FeatureLost):
    """A point is outside the image or behind the camera at a pose that must see it."""

    status = "out_of_view"


class Degenerate(RunOutcome, ValueError):
    """Degenerate geometry: the method's features or law are undefined here."""

    status = "degenerate"


class PlantLimit(RunOutcome):
    """The plant cannot reach or follow the commanded pose (reach, joint limits)."""

    status = "plant_limit"


class TooFewPoints(RunOutcome):
    """Under partial visibility, fewer usable points remain than the method needs.

    Parameters
    ----------
    k : int
        Points with a non-zero weight this frame.
    n : int
        The method's minimum.
    """

    status = "too_few_points"

    def __init__(self, k: int, n: int):
        super().__init__(f"{k} visible points, method needs {n}")
        self.k, self.n = int(k), int(n)

    def __reduce__(self):  # picklable across process-pool workers
        return type(self), (self.k, self.n)


#: Every status a run row may carry, with its meaning (the report legend).
STATUSES = {
    "converged": "the final pose is within the success thresholds, or the method's error "
                 "fell below the early-stop tolerance",
    "max_iterations": "the horizon ended outside the success thresholds",
    "stalled": "the error stopped decreasing (stop.stall_frames) outside the thresholds",
    FeatureLost.status: "a point left the image or was lost while servoing",
    OutOfView.status: "the target is not in view at a taught pose: not a test of the method",
    "teach_failed": "the taught views could not be measured (e.g. dots too close to tell "
                    "apart)",
    "reference_failed": "Algorithm 1 could not design the reference view",
    Degenerate.status: "degenerate geometry for the method",
    PlantLimit.status: "the plant could not reach or follow the pose",
    TooFewPoints.status: "under partial visibility, fewer points stayed visible than the "
                         "method needs (the message says how many)",
    "interrupted": "stopped by the user (never stored in a study)",
}
