"""`colcon build` of ros2_ws/ and its installed entry points (colcon from the test extra; docs/live_rig.md)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ros_isolation import ros_domain  # noqa: F401  (a ROS domain no other test run holds)

ROOT = Path(__file__).resolve().parent.parent
COLCON = Path(sys.executable).with_name("colcon")
SCRIPTS = ("player", "fit", "contact", "recorder", "bridge")

pytestmark = pytest.mark.skipif(not COLCON.is_file(), reason="colcon is not installed (pip install -e '.[test]')")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """ros2_ws/ built with `colcon build` into a fresh folder: its install/ prefix."""
    work = tmp_path_factory.mktemp("colcon")
    res = subprocess.run([str(COLCON), "--log-base", str(work / "log"), "build", "--base-paths",
                          str(ROOT / "ros2_ws" / "src"), "--build-base", str(work / "build"), "--install-base",
                          str(work / "install")], cwd=work, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 package finished" in res.stdout, res.stdout
    return work / "install"


def _env(install: Path) -> dict:
    """The environment `source install/setup.sh` gives, read from a shell that sourced it."""
    res = subprocess.run(["sh", "-c", f". {install / 'setup.sh'} && env -0"], capture_output=True, timeout=60,
                         env=dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}"))
    assert res.returncode == 0, res.stderr
    env = dict(item.split("=", 1) for item in res.stdout.decode().split("\0") if "=" in item)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (env.get("PYTHONPATH"), str(ROOT)) if p)
    return env


def test_colcon_installs_the_package_the_launch_file_and_every_entry_point(installed):
    share = installed / "dytact_ros" / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / "dytact_ros").is_file()
    assert (share / "dytact_ros" / "launch" / "dytact.launch.py").is_file()
    assert (share / "dytact_ros" / "package.xml").is_file()
    for name in SCRIPTS:
        assert (installed / "dytact_ros" / "lib" / "dytact_ros" / name).is_file(), name
    # What `ros2 launch dytact_ros ...` looks the package up with.
    env = _env(installed)
    res = subprocess.run([sys.executable, "-c", "from ament_index_python.packages import "
                          "get_package_share_directory as g, get_package_prefix as p; print(g('dytact_ros')); "
                          "print(p('dytact_ros'))"], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == [str(share / "dytact_ros"), str(installed / "dytact_ros")]


@pytest.mark.parametrize("name", SCRIPTS)
def test_installed_entry_point_runs(installed, name):
    """Each installed script is the node: --help lists its parameters; a typo'd parameter exits 2."""
    import importlib

    module = importlib.import_module(f"dytact_nodes.nodes.{name}")
    script = installed / "dytact_ros" / "lib" / "dytact_ros" / name
    env = _env(installed)
    res = subprocess.run([str(script), "--help"], capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 0, res.stderr
    for p in module.PARAMS:
        assert f"  {p.name} " in res.stdout, (name, p.name)
    res = subprocess.run([str(script), "--ros-args", "-p", "no_such_parameter:=1"], capture_output=True, text=True,
                         env=dict(env, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"), timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "unknown parameter 'no_such_parameter'" in res.stderr and "Traceback" not in res.stderr, res.stderr


@pytest.mark.slow
def test_installed_nodes_replay_a_bag_as_the_launch_file_starts_them(installed, tmp_path, ros_domain):
    """The installed player, fitting, contact and recorder scripts, one process each with the launch file's
    parameters (what `ros2 launch` would start; ros2 launch itself has no wheel here): every frame recorded."""
    from dytact_nodes.bag.mcap import BagReader
    from dytact_nodes.cli.demo import synthetic_bag
    from dytact_nodes.msg.outputs import CONTACT_INSTANT
    from dytact_nodes.nodes.replay import _ros_args
    from dytact_nodes.nodes.wiring import EXECUTABLES, PARAMS_FILE, START_ORDER, node_parameters

    bag = synthetic_bag(tmp_path / "in.mcap", views=2, heldout_views=0, frames=5, width=32, height=32, seed=3)
    out = tmp_path / "out.mcap"
    params = node_parameters({"bag": str(bag), "out": str(out), "preset": "tiny", "iterations": 2, "window": 3,
                              "stride": 2, "threads": 1})
    env = dict(_env(installed), ROS_DOMAIN_ID=os.environ["ROS_DOMAIN_ID"], ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    procs = {}
    try:
        for role in START_ORDER:
            script = installed / "dytact_ros" / "lib" / "dytact_ros" / EXECUTABLES[role]
            args = _ros_args(params[role])
            procs[role] = subprocess.Popen([str(script), args[0], "--params-file", str(PARAMS_FILE), *args[1:]],
                                           env=env, stdout=open(tmp_path / f"{role}.log", "wb"),
                                           stderr=subprocess.STDOUT)
        codes = {role: p.wait(timeout=300) for role, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    logs = {role: (tmp_path / f"{role}.log").read_text() for role in procs}
    assert codes == dict.fromkeys(START_ORDER, 0), logs
    with BagReader(bag) as a, BagReader(out) as b:
        want = sorted({m.log_time_ns for m in a.messages(["/capture/cam0/image_raw"])})
        assert [m.log_time_ns for m in b.messages([CONTACT_INSTANT])] == want
