"""Studies at scale: a study file expands into closed-loop points, run on a Dask cluster.

- :mod:`~flexmpc_ros.studies.spec`: the study file (YAML) read and checked into a
  :class:`~flexmpc_ros.studies.spec.Study`;
- :mod:`~flexmpc_ros.studies.points`: the points of a study, each a full
  :class:`~flexmpc_ros.sim.closedloop.Scenario` with its hash key and derived seed;
- :mod:`~flexmpc_ros.studies.evaluate`: one point simulated in process, into one table row;
- :mod:`~flexmpc_ros.studies.store`: the rows stored as they complete, keyed by the hash;
- :mod:`~flexmpc_ros.studies.engine`: the missing points run on ``dask.distributed``;
- :mod:`~flexmpc_ros.studies.table`: the study's table as Parquet or CSV.

The shipped studies are in ``flexmpc_ros/studies/library/`` (:func:`shipped_studies`).
Nothing here imports rclpy or matplotlib; the plots are in :mod:`flexmpc_ros.analysis.maps`.
"""
from __future__ import annotations

from pathlib import Path

LIBRARY = Path(__file__).resolve().parent / "library"


def shipped_studies() -> dict[str, Path]:
    """Name -> path of the study files packaged with flexmpc_ros."""
    return {p.stem: p for p in sorted(LIBRARY.glob("*.yaml"))}
