"""colcon (ament_python) package for the DyTact nodes.

The nodes live in the `dytact` Python package (repository root); install it
into the Python that ROS uses first (`pip install -e /path/to/dytact`, without
the `ros` extra, in a venv made with --system-site-packages; see the README), then
`colcon build --packages-select dytact_ros` and
`ros2 launch dytact_ros dytact.launch.py bag:=/path/to/bag.mcap out:=/tmp/out.mcap`.
"""
from setuptools import setup

PACKAGE = "dytact_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", ["launch/dytact.launch.py"]),
        (f"share/{PACKAGE}/config", ["config/dytact.rviz", "config/dytact_canonical.rviz",
                                     "config/dytact.foxglove.json"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="DyTact maintainers",
    maintainer_email="dytact@example.com",
    description="DyTact ROS 2 nodes: player, fitting, contact, recorder, tracker bridge",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "player = dytact_nodes.nodes.player:main",
            "fit = dytact_nodes.nodes.fit:main",
            "contact = dytact_nodes.nodes.contact:main",
            "recorder = dytact_nodes.nodes.recorder:main",
            "bridge = dytact_nodes.nodes.bridge:main",
        ],
    },
)
