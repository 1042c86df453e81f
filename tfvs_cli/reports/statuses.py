"""Which run statuses count as what in the tables (the statuses themselves and their
meanings are :data:`tfvs_cli.errors.STATUSES`)."""

from __future__ import annotations

from tfvs_cli.errors import STATUSES, OutOfView

#: Statuses of runs that reached the stop rule: their final errors are measurements.
COMPLETED = ("converged", "max_iterations")
#: A start whose target is out of view: not a test of the method, outside the success rate.
OUT_OF_VIEW = OutOfView.status

__all__ = ["COMPLETED", "OUT_OF_VIEW", "STATUSES"]
