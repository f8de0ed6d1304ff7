"""Replay a bag through the DyTact nodes and record the contact topics.

    ros2 launch dytact_ros dytact.launch.py bag:=sample.mcap out:=/tmp/contacts.mcap \
        preset:=tiny window:=8 tau:=0.004

Leave `bag` empty to fit a live graph (cameras and hands are discovered from
the topic names); the recorder stops after the end-of-stream signal.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, LaunchConfigurationNotEquals
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    arg = LaunchConfiguration
    args = [
        DeclareLaunchArgument("bag", default_value="", description="bag to play ('' : no player)"),
        DeclareLaunchArgument("out", default_value="dytact_contacts.mcap", description="output bag"),
        DeclareLaunchArgument("record", default_value="true", description="run the recorder"),
        DeclareLaunchArgument("rate", default_value="1.0"),
        DeclareLaunchArgument("preset", default_value="cpu", description="paper | cpu | tiny"),
        DeclareLaunchArgument("iterations", default_value="0", description="0: the preset's"),
        DeclareLaunchArgument("window", default_value="8"),
        DeclareLaunchArgument("stride", default_value="0"),
        DeclareLaunchArgument("device", default_value="cpu"),
        DeclareLaunchArgument("mano_dir", default_value=""),
        DeclareLaunchArgument("tau", default_value="0.004"),
    ]
    nodes = [
        Node(package="dytact_ros", executable="recorder", name="dytact_recorder", output="screen",
             condition=IfCondition(arg("record")),
             parameters=[{"out": arg("out"), "stop_on_end": True}]),
        Node(package="dytact_ros", executable="contact", name="dytact_contact", output="screen",
             parameters=[{"tau": arg("tau")}]),
        Node(package="dytact_ros", executable="fit", name="dytact_fit", output="screen",
             parameters=[{"preset": arg("preset"), "iterations": arg("iterations"), "window": arg("window"),
                          "stride": arg("stride"), "device": arg("device"), "mano_dir": arg("mano_dir")}]),
        Node(package="dytact_ros", executable="player", name="dytact_player", output="screen",
             condition=LaunchConfigurationNotEquals("bag", ""),
             parameters=[{"bag": arg("bag"), "rate": arg("rate"), "wait_for_subscribers": 1}]),
    ]
    return LaunchDescription(args + nodes)
