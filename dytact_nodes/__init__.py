"""DyTact ROS 2 layer over `dytact_core`: bags, message conversions, the pipeline's stages and the nodes.

Subpackages, each importing only those before it in this list:

- ``msg``: ROS 2 message definitions and CDR, conversions, the output messages, stamp synchronization;
- ``bag``: the MCAP bag reader and writer, capture folders <-> bags, export to arrays;
- ``stages``: frames -> fit -> contacts, with no node in them; ``dytact process``;
- ``nodes``: the ROS nodes, their wiring and start-up handshake; ``dytact replay``;
- ``cli``: the ``dytact`` command; ``batch`` (many captures or bags fitted at once, with ``watchdog``, which
  stops its local Ray cluster when the driver is killed) sits below it.

ROS types appear only here, at the edge where messages are built.
"""
from __future__ import annotations
