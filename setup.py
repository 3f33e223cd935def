"""colcon / ament_python entry point.

``pip install .`` reads everything from ``pyproject.toml``; this file only adds the
data files that make the package visible to ``ros2 run flexmpc_ros <executable>``
in a ROS 2 install (the ament index marker and package.xml).
"""
from setuptools import setup

setup(
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/flexmpc_ros"]),
        ("share/flexmpc_ros", ["package.xml"]),
    ],
)
