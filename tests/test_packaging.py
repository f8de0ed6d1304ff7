"""The core must import and work where ROS is absent."""
from __future__ import annotations

import subprocess
import sys
import textwrap


def test_core_imports_without_rclpy():
    # A meta-path finder that refuses rclpy and every ROS message package, so the
    # import fails exactly as on a machine without ROS installed.
    code = textwrap.dedent(
        """
        import sys, importlib.abc
        BLOCKED = ("rclpy", "rosidl_runtime_py", "sensor_msgs", "std_msgs", "geometry_msgs",
                   "builtin_interfaces", "visualization_msgs", "diagnostic_msgs", "dytact_nodes")
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"blocked {name}")
                return None
        sys.meta_path.insert(0, Block())
        import pkgutil, importlib, dytact_core
        for mod in pkgutil.walk_packages(dytact_core.__path__, "dytact_core."):
            importlib.import_module(mod.name)
        assert not any(m.split(".")[0] in BLOCKED for m in sys.modules), sorted(sys.modules)
        print("ok", len(list(pkgutil.walk_packages(dytact_core.__path__))))
        """
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("ok")


def test_cli_help_lists_commands():
    res = subprocess.run([sys.executable, "-m", "dytact_nodes.cli", "--help"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "synth" in res.stdout


def test_node_commands_without_ros_say_how_to_get_it():
    # As on a machine without the `ros` extra and without a sourced ROS install.
    code = textwrap.dedent(
        """
        import sys, importlib.abc
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("rclpy", "rcl_interfaces", "std_msgs", "sensor_msgs"):
                    raise ModuleNotFoundError(f"No module named {name!r}", name=name)
                return None
        sys.meta_path.insert(0, Block())
        from dytact_nodes.cli import main
        sys.exit(main(["node", "fit"]))
        """
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert "ROS 2 is not available here (no module 'rclpy')" in res.stderr and "dytact[ros]" in res.stderr
    assert "Traceback" not in res.stderr
