"""DyTact ROS 2 layer: bag I/O, message conversions and nodes over `dytact_core`.

ROS types appear only here, at the edge where messages are built.
"""
from __future__ import annotations
