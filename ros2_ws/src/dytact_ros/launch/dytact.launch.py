"""Replay a bag through the DyTact nodes and record the contact topics.

    ros2 launch dytact_ros dytact.launch.py bag:=sample.mcap out:=/tmp/contacts.mcap \
        preset:=tiny window:=8 tau:=0.004

The launch arguments and every node's parameters come from
`dytact_nodes.nodes.wiring` (`ros2 launch ... --show-args` lists them), the same
place `dytact replay` and the tests read. Every node first loads the shipped
parameters file (`dytact_nodes/params.yaml`: all parameters at their
defaults, described), then the values the arguments give. With a bag, the fitting node is
given the bag's cameras, hands and masks, and the player waits until the
recorder, contact and fitting nodes say they are ready (`/dytact/ready`) or
`ready_timeout` runs out. Leave `bag` empty to fit a live graph (cameras and
hands are discovered from the topic names): the fitting and contact nodes then
fit one sequence after another and the recorder records until stopped
(docs/live_rig.md); with a bag they exit after it.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from dytact_nodes.nodes.wiring import ARGUMENTS, NODE_NAMES, PARAMS_FILE, node_parameters


def _nodes(context, *args, **kwargs):
    values = {a.name: LaunchConfiguration(a.name).perform(context) for a in ARGUMENTS}
    params = node_parameters(values)
    nodes = []
    if "record" in params:
        nodes.append(Node(package="dytact_ros", executable="recorder", name=NODE_NAMES["record"], output="screen",
                          parameters=[str(PARAMS_FILE), params["record"]]))
    nodes.append(Node(package="dytact_ros", executable="contact", name=NODE_NAMES["contact"], output="screen",
                      parameters=[str(PARAMS_FILE), params["contact"]]))
    nodes.append(Node(package="dytact_ros", executable="fit", name=NODE_NAMES["fit"], output="screen",
                      parameters=[str(PARAMS_FILE), params["fit"]]))
    if "play" in params:
        nodes.append(Node(package="dytact_ros", executable="player", name=NODE_NAMES["play"], output="screen",
                          parameters=[str(PARAMS_FILE), params["play"]]))
    return nodes


def generate_launch_description():
    args = [DeclareLaunchArgument(a.name, default_value=a.text, description=a.description) for a in ARGUMENTS]
    return LaunchDescription(args + [OpaqueFunction(function=_nodes)])
