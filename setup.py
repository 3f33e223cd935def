"""setup.py: the parts of the package's metadata that pyproject.toml cannot give every builder.

``pip install .`` and colcon (``colcon build``, ament_python) both run this file.

- Data files (``flexmpc_ros/ros/ament.py``): the ament index marker, ``share/flexmpc_ros``
  (package.xml, params.yaml) and the ``lib/flexmpc_ros`` launchers, so that ``ros2 run
  flexmpc_ros <exe>`` finds every executable of an install.
- ``license`` and ``requires-python`` are ``dynamic`` in pyproject.toml and given here: the SPDX
  form (``license = "Apache-2.0"``) needs setuptools >= 77, older setuptools (Ubuntu Noble's
  68, which colcon uses) only know the free-text ``license``; and colcon-python-setup-py reads
  the distribution back with ``ast.literal_eval``, which a ``requires-python`` from
  pyproject.toml (a ``SpecifierSet`` object) breaks while a string from here does not.
"""
import importlib.util
from pathlib import Path

import setuptools
from setuptools import setup

ROOT = Path(__file__).resolve().parent
LICENSE = "Apache-2.0"


def _ament_module():
    # loaded by path: importing the package would need its dependencies at build time
    spec = importlib.util.spec_from_file_location(
        "_flexmpc_ament", ROOT / "flexmpc_ros" / "ros" / "ament.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _license_kwargs() -> dict:
    if int(setuptools.__version__.split(".")[0]) >= 77:
        return {"license_expression": LICENSE}
    return {"license": LICENSE}


setup(
    python_requires=">=3.10",
    data_files=_ament_module().data_files(),
    **_license_kwargs(),
)
