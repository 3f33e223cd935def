"""The error of the launcher."""
from __future__ import annotations


class LaunchError(RuntimeError):
    """The graph could not be started, connected, run or stopped as it should.

    ``plant_status``: the plant's last status values when the run itself went through (a
    recorder that failed during the run: the control loop ran to its end without it)."""

    plant_status: dict | None = None

