"""The colcon package: a valid package.xml (format 3), entry points that import, a launch file that parses."""
from __future__ import annotations

import ast
import importlib
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "ros2_ws" / "src" / "dytact_ros"


def _setup_call() -> ast.Call:
    tree = ast.parse((PKG / "setup.py").read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup"]
    assert len(calls) == 1
    return calls[0]


def _setup_kwargs() -> dict:
    names = {}
    tree = ast.parse((PKG / "setup.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant):
            names[node.targets[0].id] = node.value.value
    out = {}
    for kw in _setup_call().keywords:
        if kw.arg in ("name", "version", "entry_points"):
            out[kw.arg] = names[kw.value.id] if isinstance(kw.value, ast.Name) else ast.literal_eval(kw.value)
    return out


def test_package_xml_is_format_3_with_the_required_tags():
    root = ET.parse(PKG / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    for tag in ("name", "version", "description", "maintainer", "license"):
        el = root.find(tag)
        assert el is not None and (el.text or "").strip(), tag
    assert root.find("maintainer").get("email")
    assert root.find("name").text == "dytact_ros" == _setup_kwargs()["name"]
    assert root.find("version").text == _setup_kwargs()["version"]
    assert root.find("export/build_type").text == "ament_python"
    deps = {d.text for d in root.iter("exec_depend")}
    assert {"rclpy", "sensor_msgs", "diagnostic_msgs", "visualization_msgs", "launch_ros"} <= deps
    assert (PKG / "resource" / "dytact_ros").is_file() and (PKG / "setup.cfg").is_file()


def _ros_packages_used() -> dict[str, str]:
    """ROS package -> a file that needs it: Python imports in the nodes and the launch file, and the
    ``pkg/msg/Type`` names the bags and the recorder write."""
    import re

    root = PKG.parents[2]
    used: dict[str, str] = {}
    files = sorted((root / "dytact_nodes").rglob("*.py")) + [PKG / "launch" / "dytact.launch.py"]
    for path in files:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            for name in names:
                top = name.split(".")[0]
                if top in ("rclpy", "launch", "launch_ros") or top.endswith(("_msgs", "_interfaces")):
                    used.setdefault(top, path.name)
        for pkg in re.findall(r"\b([a-z][a-z0-9_]*_(?:msgs|interfaces))/msg/[A-Z]", path.read_text()):
            used.setdefault(pkg, path.name)
    return used


def test_every_ros_package_the_nodes_use_is_declared():
    root = ET.parse(PKG / "package.xml").getroot()
    declared = {d.text for tag in ("depend", "exec_depend") for d in root.iter(tag)}
    used = _ros_packages_used()
    assert {"rclpy", "std_msgs", "tf2_msgs", "rcl_interfaces"} <= set(used)  # the scan sees them
    missing = {pkg: where for pkg, where in used.items() if pkg not in declared}
    assert not missing, f"package.xml lacks exec_depend for {missing}"


@pytest.mark.parametrize("spec", _setup_kwargs()["entry_points"]["console_scripts"])
def test_entry_point_imports(spec):
    name, target = (s.strip() for s in spec.split("="))
    module, func = target.split(":")
    assert callable(getattr(importlib.import_module(module), func)), spec


def test_entry_points_cover_every_node():
    scripts = {s.split("=")[0].strip() for s in _setup_kwargs()["entry_points"]["console_scripts"]}
    assert scripts == {"player", "fit", "contact", "recorder", "bridge"}


def test_launch_file_parses_and_starts_every_node():
    text = (PKG / "launch" / "dytact.launch.py").read_text()
    tree = ast.parse(text)
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    executables = {kw.value.value for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "")
                   == "Node" for kw in n.keywords if kw.arg == "executable"}
    assert executables == {"player", "fit", "contact", "recorder"}


def test_every_installed_data_file_exists_and_every_config_is_installed():
    data = next(kw.value for kw in _setup_call().keywords if kw.arg == "data_files")
    package = _setup_kwargs()["name"]
    files = [ast.unparse(elt).strip("f'\"").replace("{PACKAGE}", package)
             for entry in data.elts for elt in entry.elts[1].elts]
    missing = [f for f in files if not (PKG / f).is_file()]
    assert not missing, f"setup.py installs files that do not exist: {missing}"
    configs = sorted(p.relative_to(PKG).as_posix() for p in (PKG / "config").iterdir())
    assert configs and set(configs) <= set(files), f"configs not installed: {sorted(set(configs) - set(files))}"
