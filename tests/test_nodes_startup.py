"""Node-by-node start-up never loses data: the launch wiring, the readiness handshake, exit codes.

The nodes are started as separate processes with exactly the parameters the
launch file gives them (``dytact_nodes.nodes.wiring.node_parameters``, which the
launch file is checked to read) and every frame has to come out.
"""
from __future__ import annotations

import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from dytact_nodes.bag.capture import camera_topics
from dytact_nodes.bag.mcap import BagReader, BagWriter
from dytact_nodes.cli.demo import SAMPLE, synthetic_bag
from dytact_nodes.msg.outputs import CONTACT_INSTANT
from dytact_nodes.nodes.replay import node_command
from dytact_nodes.nodes.wiring import (ARGUMENTS, EXECUTABLES, NODE_NAMES, PARAMS_FILE, START_ORDER,
                                        node_parameters, resolve_arguments)
from ros_isolation import ros_domain  # noqa: F401  (the fixture: a ROS domain of this test's own)

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "ros2_ws" / "src" / "dytact_ros" / "launch" / "dytact.launch.py"
RUN_TIMEOUT = 300  # seconds: a run that has not ended by then hangs
# A fit that takes seconds: what is under test is the start-up, not the method.
QUICK = {"preset": "tiny", "iterations": 1, "threads": 1,
         "overrides": '{"image_scale": 0.5, "density.enabled": false, "retrack": []}'}


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "tiny.mcap"
    return synthetic_bag(path, views=2, heldout_views=0, frames=5, width=32, height=32, seed=3)


def _stamps(bag, topic):
    with BagReader(bag) as r:
        return [m.log_time_ns for m in r.messages([topic])]


def _run_nodes(params: dict, order, logs: Path) -> dict[str, tuple[int, str]]:
    """Start each node of `params` in `order` as its own process; wait for all; role -> (exit code, log)."""
    logs.mkdir(parents=True, exist_ok=True)
    procs = {}
    try:
        for role in order:
            log = open(logs / f"{role}.log", "wb")
            procs[role] = subprocess.Popen(node_command(role, params[role]), stdout=log, stderr=subprocess.STDOUT,
                                           cwd=ROOT, env=dict(os.environ))
            log.close()
        codes = {role: p.wait(timeout=RUN_TIMEOUT) for role, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
    return {role: (codes[role], (logs / f"{role}.log").read_text()) for role in procs}


def _assert_every_frame(bag, out, results):
    for role, (code, log) in results.items():
        assert code == 0, f"{role} exited {code}:\n{log}"
        assert "ERROR" not in log, f"{role}:\n{log}"
    want = _stamps(bag, "/hand/right/mano")
    assert _stamps(out, CONTACT_INSTANT) == want
    fit_log = results["fit"][1]
    assert f"done: {len(want)} frames, 0 dropped" in fit_log, fit_log


# -- the launch file reads the shared wiring -----------------------------------------------------
class _Fake:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _load_launch_file(monkeypatch):
    """The launch file with stand-ins for `launch` and `launch_ros` (not installable from PyPI)."""
    class LaunchConfiguration:
        def __init__(self, name):
            self.name = name

        def perform(self, context):
            return context[self.name]

    fakes = {
        "launch": {"LaunchDescription": _Fake},
        "launch.actions": {"DeclareLaunchArgument": _Fake, "OpaqueFunction": _Fake},
        "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration},
        "launch_ros": {},
        "launch_ros.actions": {"Node": _Fake},
    }
    for name, attrs in fakes.items():
        module = types.ModuleType(name)
        module.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, module)
    namespace: dict = {}
    exec(compile(LAUNCH.read_text(), str(LAUNCH), "exec"), namespace)
    return namespace["generate_launch_description"]()


@pytest.mark.parametrize("given", [{}, {"bag": str(SAMPLE), "out": "/tmp/x.mcap", "rate": "2", "preset": "tiny"},
                                   {"bag": str(SAMPLE), "record": "false", "iterations": "5"}])
def test_launch_file_gives_the_nodes_the_shared_parameters(monkeypatch, given):
    description = _load_launch_file(monkeypatch)
    entities = description.args[0]
    declared = {e.args[0]: e.kwargs["default_value"] for e in entities if "default_value" in e.kwargs}
    assert declared == {a.name: a.text for a in ARGUMENTS}
    (opaque,) = [e for e in entities if "function" in e.kwargs]
    context = {**declared, **given}
    nodes = opaque.kwargs["function"](context)
    want = node_parameters(context)
    assert [(n.kwargs["executable"], n.kwargs["name"]) for n in nodes] == [(EXECUTABLES[r], NODE_NAMES[r])
                                                                           for r in want]
    for node, role in zip(nodes, want):
        # The shipped parameters file first (every default), then the arguments' values.
        assert node.kwargs["parameters"] == [str(PARAMS_FILE), want[role]], role
    assert ("play" in want) == bool(given.get("bag")) and ("record" in want) == (given.get("record") != "false")


def test_wiring_with_a_bag_names_every_input_and_waits_for_every_node():
    params = node_parameters({"bag": str(SAMPLE), "out": "/tmp/x.mcap"})
    assert list(params) == list(START_ORDER)
    assert params["fit"]["cameras"] == [f"cam{j}" for j in range(8)] and params["fit"]["hands"] == ["right"]
    assert params["fit"]["masks"] == "on"
    assert params["play"]["wait_for_nodes"] == ["dytact_recorder", "dytact_contact", "dytact_fit"]
    assert "/hand/right/mano" in params["record"]["topics"]
    # Without a bag: a live graph, the fitting node discovers its inputs; no empty lists (launch cannot type them).
    live = node_parameters({})
    assert list(live) == ["record", "contact", "fit"] and "cameras" not in live["fit"]
    assert all(v != [] for p in live.values() for v in p.values())


@pytest.mark.parametrize("given, message", [
    ({"rate": "fast"}, r"launch argument 'rate' must be a number, got 'fast'"),
    ({"record": "maybe"}, r"launch argument 'record' must be true or false, got 'maybe'"),
    ({"window": "2.5"}, r"launch argument 'window' must be an integer, got '2.5'"),
    ({"speed": "2"}, r"unknown launch argument\(s\) \['speed'\]"),
])
def test_bad_launch_arguments_are_refused_by_name(given, message):
    from dytact_core.errors import ConfigError

    with pytest.raises(ConfigError, match=message):
        resolve_arguments(given)


def test_launch_arguments_are_typed():
    values = resolve_arguments({"rate": "2", "record": "false", "window": "4", "tau": "0.005"})
    assert values["rate"] == 2.0 and isinstance(values["rate"], float)
    assert values["record"] is False and values["window"] == 4 and values["tau"] == 0.005


def test_wiring_refuses_a_bag_that_is_missing(tmp_path):
    from dytact_core.errors import BagError

    with pytest.raises(BagError, match=r"nope\.mcap"):
        node_parameters({"bag": str(tmp_path / "nope.mcap")})


def test_readiness_message_round_trip_and_malformed_ones():
    from dytact_nodes.nodes.ready import parse_ready, ready_message

    msg = ready_message("dytact_fit", ["/b", "/a", "/b"])
    assert parse_ready(msg.data) == ("dytact_fit", frozenset({"/a", "/b"}))
    assert msg.data == '{"node": "dytact_fit", "topics": ["/a", "/b"]}'
    for bad in ("", "ready", "[]", '{"topics": []}', '{"node": ""}', '{"node": "x", "topics": "/a"}',
                '{"node": "x", "topics": [1]}'):
        assert parse_ready(bad) is None, bad


def test_a_crashed_worker_ends_the_node_with_an_error_instead_of_hanging(ros_domain):
    import rclpy

    from dytact_nodes.nodes.contact import ContactNode

    context = rclpy.Context()
    rclpy.init(context=context)
    node = ContactNode(context=context)
    try:
        node._work.put(("not", "a frame"))  # what a bug would hand the worker
        assert node.finished.wait(30)
        assert node.error.startswith("the contact worker crashed: ValueError")
    finally:
        node.close()
        node.destroy_node()
        rclpy.shutdown(context=context)


# -- separate processes --------------------------------------------------------------------------
def test_nodes_started_as_the_launch_file_does_get_every_frame(tmp_path, tiny_bag, ros_domain):
    out = tmp_path / "out.mcap"
    params = node_parameters({"bag": str(tiny_bag), "out": str(out), "window": 3, "stride": 2, **QUICK})
    results = _run_nodes(params, START_ORDER, tmp_path / "logs")
    _assert_every_frame(tiny_bag, out, results)
    assert "dytact_recorder, dytact_contact, dytact_fit ready after" in results["play"][1]


def test_player_names_the_node_that_never_got_ready(tmp_path, tiny_bag, ros_domain):
    params = {"play": {"bag": str(tiny_bag), "wait_for_nodes": ["dytact_fit"], "ready_timeout": 1.0}}
    (code, log), = _run_nodes(params, ["play"], tmp_path / "logs").values()
    assert code == 1, log
    line = next(x for x in log.splitlines() if "ERROR" in x)
    assert "not ready after 1 s (ready_timeout)" in line and "dytact_fit to say ready on /dytact/ready" in line
    assert "nothing was played" in line


def test_masks_auto_with_named_cameras_waits_for_the_mask_topics(tmp_path, tiny_bag, ros_domain):
    """The fitting node, cameras and hands named, starts before the player: it uses the masks, nothing hangs."""
    fit = {"one_shot": True, "cameras": ["cam0", "cam1"], "hands": ["right"], "masks": "auto", "window": 5, **QUICK}
    play = {"bag": str(tiny_bag), "wait_for_nodes": ["dytact_fit"], "ready_timeout": 120.0}
    results = _run_nodes({"fit": fit, "play": play}, ["fit", "play"], tmp_path / "logs")
    for role, (code, log) in results.items():
        assert code == 0, f"{role}:\n{log}"
    fit_log = results["fit"][1]
    assert "masks on" in fit_log and "done: 5 frames, 0 dropped" in fit_log, fit_log


def _without(src, dst, topic):
    """Copy a bag without the messages of `topic` (the topic itself stays, empty)."""
    with BagReader(src) as r, BagWriter(dst) as w:
        for t, info in r.topics.items():
            w.add_topic(t, info.type_name, qos=info.qos)
        for m in r.messages():
            if m.topic != topic:
                w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
    return dst


def test_fit_node_without_a_frame_logs_an_error_and_exits_1(tmp_path, tiny_bag, ros_domain):
    bag = _without(tiny_bag, tmp_path / "no_cam1.mcap", camera_topics("cam1")["image_raw"])
    fit = {"one_shot": True, "cameras": ["cam0", "cam1"], "hands": ["right"], "masks": "on", "window": 5, **QUICK}
    play = {"bag": str(bag), "wait_for_nodes": ["dytact_fit"]}
    results = _run_nodes({"fit": fit, "play": play}, ["fit", "play"], tmp_path / "logs")
    code, log = results["fit"]
    assert code == 1, log
    line = next(x for x in log.splitlines() if "ERROR" in x)
    assert "done: 0 frames, 5 dropped" in line and "nothing arrived on /capture/cam1/image_raw" in line
    assert results["play"][0] == 0, results["play"][1]


# -- the same, repeated, on the sample bag (make test-slow) -------------------------------------------
ORDERS = [START_ORDER, tuple(reversed(START_ORDER)), ("play", "record", "contact", "fit"),
          ("fit", "play", "contact", "record"), ("contact", "play", "fit", "record")]


@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS, ids=["-".join(o) for o in ORDERS])
def test_sample_bag_node_by_node_16_of_16(tmp_path, ros_domain, order):
    """8 cameras with masks, 16 frames; launch wiring; every start order, the player first included."""
    out = tmp_path / "out.mcap"
    params = node_parameters({"bag": str(SAMPLE), "out": str(out), "window": 16, **QUICK})
    results = _run_nodes(params, order, tmp_path / "logs")
    _assert_every_frame(SAMPLE, out, results)
    assert len(_stamps(out, CONTACT_INSTANT)) == 16


@pytest.mark.slow
@pytest.mark.parametrize("run", range(5))
def test_sample_bag_replay_processes_16_of_16(tmp_path, ros_domain, run, capfd):
    from dytact_nodes import cli

    out = tmp_path / "out.mcap"
    code = cli.main(["replay", str(SAMPLE), "--out", str(out), "--processes", "--preset", "tiny",
                     "--iterations", "1", "--window", "16", "--threads", "1", "--set", "image_scale=0.5",
                     "--set", "density.enabled=false", "--set", "retrack=[]", "--timeout", str(RUN_TIMEOUT)])
    printed = capfd.readouterr()
    assert code == 0, printed.out + printed.err
    assert "16 frames, 1 windows" in printed.out and "0 frames dropped" in printed.out
    assert "ERROR" not in printed.err
    assert _stamps(out, CONTACT_INSTANT) == _stamps(SAMPLE, "/hand/right/mano")


def test_node_readout_defaults_are_the_library_defaults():
    # The contact node, the launch arguments and the offline stage read contacts
    # like the library does unless told otherwise.
    import inspect

    from dytact_core.fit import FitConfig
    from dytact_nodes.nodes.contact import PARAMS
    from dytact_nodes.stages.contact import ContactStage

    lib = FitConfig()
    names = ("tau", "readout", "readout_extent", "readout_min_opacity", "hand_readout")
    params = {p.name: p.default for p in PARAMS}
    launch = {a.name: a.default for a in ARGUMENTS}
    stage = inspect.signature(ContactStage).parameters
    for name in names:
        want = getattr(lib, name)
        assert params[name] == want and launch[name] == want and stage[name].default == want, name
