"""The nodes with real rclpy on loopback: parameters, missing topics, separate processes, stops and kills."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dytact_nodes.bag.mcap import BagReader
from dytact_nodes.cli.demo import synthetic_bag
from dytact_nodes.msg.outputs import CONTACT_INSTANT
from dytact_nodes.nodes.recorder import INTERRUPTED_METADATA
from dytact_nodes.nodes.replay import node_command
from ros_isolation import ros_domain  # noqa: F401  (a ROS domain no other test run holds)

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "tiny.mcap"
    return synthetic_bag(path, views=2, heldout_views=0, frames=5, width=32, height=32, seed=3)


def _as_from_a_terminal() -> None:
    # A shell starts background jobs with SIGINT ignored, and a child inherits
    # that: a test suite run in the background would start the processes below
    # deaf to the Ctrl-C the tests send. A terminal's child has the default.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(cmd, log: Path) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ),
                            preexec_fn=_as_from_a_terminal)


def _wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.2)


def _stop(proc: subprocess.Popen, sig=signal.SIGINT, timeout: float = 30.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)
        raise AssertionError(f"{proc.args[:6]} did not stop within {timeout:.0f} s") from None


# -- parameters ------------------------------------------------------------------------
@pytest.fixture
def context(ros_domain):
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.mark.parametrize("module, cls, name, value, reason", [
    ("fit", "FitNode", "window", 0, r"'window' must be >= 1, got 0"),
    ("fit", "FitNode", "preset", "huge", r"'preset' must be one of \['paper', 'cpu', 'tiny'\]"),
    ("contact", "ContactNode", "tau", -0.001, r"'tau' must be > 0, got -0.001"),
    ("player", "PlayerNode", "rate", 0.0, r"'rate' must be > 0, got 0.0"),
    ("recorder", "RecorderNode", "flush_period", 0.0, r"'flush_period' must be > 0"),
])
def test_out_of_range_parameter_is_refused_at_start(context, module, cls, name, value, reason):
    import importlib

    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.parameter import Parameter

    node_cls = getattr(importlib.import_module(f"dytact_nodes.nodes.{module}"), cls)
    with pytest.raises(InvalidParameterValueException, match=reason):
        node_cls(context=context, parameter_overrides=[Parameter(name, value=value)])


def test_out_of_range_parameter_is_refused_at_run_time(context):
    from rclpy.parameter import Parameter

    from dytact_nodes.nodes.fit import FitNode

    node = FitNode(context=context)
    try:
        bad = node.set_parameters([Parameter("stride", value=20)])[0]
        assert not bad.successful and "'stride' must be <= window (8), got 20" in bad.reason
        bad = node.set_parameters([Parameter("iterations", value=-5)])[0]
        assert not bad.successful and "'iterations' must be >= 0" in bad.reason
        assert node.param("iterations") == 0 and node.param("stride") == 0
        good = node.set_parameters([Parameter("window", value=4), Parameter("stride", value=2)])
        assert all(r.successful for r in good) and node.config().window == 4 and node.config().stride == 2
    finally:
        node.close()
        node.destroy_node()


SAMPLE_BAG = Path(__file__).resolve().parents[1] / "bags" / "sample.mcap"
NODES = [("recorder", "RecorderNode"), ("contact", "ContactNode"), ("fit", "FitNode"),
         ("player", "PlayerNode")]


def test_float_parameters_take_integers_and_refuse_text(context):
    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.parameter import Parameter

    from dytact_nodes.nodes.contact import ContactNode

    node = ContactNode(context=context, parameter_overrides=[Parameter("end_grace", value=3)])  # `-p end_grace:=3`
    try:
        assert node.param("end_grace") == 3.0 and isinstance(node.param("end_grace"), float)
        bad = node.set_parameters([Parameter("end_grace", value="long")])[0]
        assert not bad.successful and "'end_grace' must be a number, got 'long'" in bad.reason
        bad = node.set_parameters([Parameter("end_grace", value=-1)])[0]
        assert not bad.successful and "'end_grace' must be >= 0.0, got -1" in bad.reason
    finally:
        node.close()
        node.destroy_node()
    with pytest.raises(InvalidParameterValueException, match="must be a number"):
        ContactNode(context=context, parameter_overrides=[Parameter("tau", value=True)])


def test_parameters_file_is_the_nodes_defaults_and_loads(ros_domain, tmp_path):
    import importlib

    import rclpy
    import yaml
    from rclpy.parameter import Parameter

    from dytact_nodes.nodes.wiring import NODE_NAMES, PARAMS_FILE, START_ORDER, parameters_yaml

    assert PARAMS_FILE.read_text() == parameters_yaml(), "rerun dytact_nodes.nodes.wiring.parameters_yaml()"
    shipped = yaml.safe_load(PARAMS_FILE.read_text())
    assert list(shipped) == [NODE_NAMES[r] for r in START_ORDER]
    for (module, cls), role in zip(NODES, START_ORDER):
        mod = importlib.import_module(f"dytact_nodes.nodes.{module}")
        values = shipped[NODE_NAMES[role]]["ros__parameters"]
        assert values == {p.name: p.default for p in mod.PARAMS if p.default != []}
        # rclpy reads the file as a node would with --params-file, and the node starts with it.
        ctx = rclpy.Context()
        rclpy.init(context=ctx, args=["x", "--ros-args", "--params-file", str(PARAMS_FILE)])
        node = None
        # The player and the recorder need a bag to read or write; everything else is the file's.
        needed = {"player": {"bag": str(SAMPLE_BAG)}, "recorder": {"out": str(tmp_path / "out.mcap")}}.get(module, {})
        try:
            node = getattr(mod, cls)(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in needed.items()])
            for p in mod.PARAMS:
                assert node.param(p.name) == needed.get(p.name, p.default), (cls, p.name)
            descriptor = node.describe_parameters([mod.PARAMS[0].name])[0]
            assert descriptor.description == mod.PARAMS[0].description
        finally:
            if node is not None:
                node.close()
                node.destroy_node()
            rclpy.shutdown(context=ctx)


@pytest.mark.parametrize("node", ["fit", "contact", "play", "record"])
def test_node_help_lists_every_parameter(node, capsys):
    import importlib

    module = dict(zip(("record", "contact", "fit", "play"), (m for m, _ in NODES)))[node]
    mod = importlib.import_module(f"dytact_nodes.nodes.{module}")
    with pytest.raises(SystemExit) as exit_:
        mod.main(["x", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for p in mod.PARAMS:
        assert f"  {p.name} " in out and p.description in out, p.name


# -- a node waits for what is missing and says so ------------------------------------------
def test_fit_node_says_what_it_waits_for(tmp_path, ros_domain):
    log = tmp_path / "fit.log"
    proc = _start(node_command("fit", {"cameras": ["cam0"], "hands": ["right"], "wait_log_period": 0.2}), log)
    try:
        _wait_for(lambda: b"waiting for:" in log.read_bytes(), 90, "the 'waiting for' line")
    finally:
        code = _stop(proc)
    text = log.read_text()
    line = next(x for x in text.splitlines() if "waiting for:" in x)
    for topic in ("/capture/cam0/camera_info", "/capture/cam0/image_raw", "/capture/cam0/extrinsics",
                  "/hand/right/mano", "/object/init_cloud"):
        assert topic in line
    assert code == 0, text  # Ctrl-C is a clean exit


def test_fit_node_discovery_says_what_it_waits_for(tmp_path, ros_domain):
    log = tmp_path / "fit.log"
    proc = _start(node_command("fit", {"wait_log_period": 0.2}), log)
    try:
        _wait_for(lambda: b"waiting for:" in log.read_bytes(), 90, "the 'waiting for' line")
    finally:
        code = _stop(proc, signal.SIGTERM)
    assert "/capture/<cam>/image_raw, /hand/<side>/mano" in log.read_text()
    assert code == 0


# -- separate processes ----------------------------------------------------------------
def test_player_and_recorder_in_separate_processes(tmp_path, tiny_bag, ros_domain):
    """Every message the player sends reaches the recorder in another process, byte for byte."""
    topics = ["/hand/right/mano", "/capture/cam0/camera_info", "/capture/cam1/extrinsics"]
    types = ["/hand/right/mano=sensor_msgs/msg/JointState", "/capture/cam0/camera_info=sensor_msgs/msg/CameraInfo",
             "/capture/cam1/extrinsics=geometry_msgs/msg/TransformStamped"]
    out = tmp_path / "rec.mcap"
    rec = _start(node_command("record", {"out": str(out), "topics": topics, "types": types}), tmp_path / "rec.log")
    play = _start(node_command("play", {"bag": str(tiny_bag), "topics": topics, "wait_for_subscribers": 1,
                                        "rate": 5.0}), tmp_path / "play.log")
    try:
        assert play.wait(timeout=120) == 0, (tmp_path / "play.log").read_text()
        time.sleep(1.0)
    finally:
        _stop(play)
        code = _stop(rec)
    assert code == 0, (tmp_path / "rec.log").read_text()
    with BagReader(tiny_bag) as src, BagReader(out, strict=True) as got:
        for t in topics:
            want = [(m.log_time_ns, bytes(m.data)) for m in src.messages([t])]
            have = [(m.log_time_ns, bytes(m.data)) for m in got.messages([t])]
            assert have == want, t
        assert "transient_local" in got.topics["/capture/cam1/extrinsics"].qos


def test_recorder_bag_survives_sigkill(tmp_path, tiny_bag, ros_domain):
    out = tmp_path / "rec.mcap"
    rec = _start(node_command("record", {"out": str(out), "topics": ["/hand/right/mano"],
                                         "types": ["/hand/right/mano=sensor_msgs/msg/JointState"],
                                         "flush_period": 0.2}), tmp_path / "rec.log")
    play = _start(node_command("play", {"bag": str(tiny_bag), "topics": ["/hand/right/mano"], "loop": True,
                                        "wait_for_subscribers": 1}), tmp_path / "play.log")

    def recorded() -> int:
        try:
            with BagReader(out) as r:
                return sum(1 for _ in r.messages())
        except Exception:
            return 0

    try:
        _wait_for(lambda: recorded() >= 8, 90, "8 recorded messages")
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
    finally:
        _stop(play)
        if rec.poll() is None:
            rec.kill()
    from sensor_msgs.msg import JointState

    with BagReader(out) as r:  # no summary, no footer: the index is rebuilt by a linear scan
        msgs = list(r.decoded())
    assert len(msgs) >= 8
    assert all(isinstance(m.msg, JointState) and len(m.msg.position) == 61 for m in msgs)


def _staged_instants(out: Path) -> int:
    """Instant-contact messages replay's recorder has written so far: it records into a staging
    sibling of `out` (``.NAME.XXXX.partial/NAME``), renamed to `out` when the run ends."""
    live = list(out.parent.glob(f".{out.name}.*.partial/{out.name}"))
    if not live:
        return 0
    try:
        with BagReader(live[0]) as r:
            return sum(1 for _ in r.messages([CONTACT_INSTANT]))
    except Exception:
        return 0


def test_stop_in_the_middle_of_a_window_leaves_a_readable_bag(tmp_path, tiny_bag, ros_domain):
    """Ctrl-C while the second window fits: the output bag is complete up to there and has its summary."""
    out = tmp_path / "out.mcap"
    cmd = [sys.executable, "-m", "dytact_nodes.cli", "replay", str(tiny_bag), "--out", str(out), "--preset", "tiny",
           "--iterations", "30", "--window", "2", "--threads", "1", "--timeout", "300"]
    log = tmp_path / "replay.log"
    proc = _start(cmd, log)

    try:
        # Windows of 2 frames, 30 steps each: the stop lands while the second window fits.
        _wait_for(lambda: _staged_instants(out) >= 2 or proc.poll() is not None, 240, "the first window's contacts")
        assert proc.poll() is None, log.read_text()
    finally:
        code = _stop(proc, timeout=60)
    assert code == 130, log.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap", "replay.log"]  # kept, no staging left
    with BagReader(out, strict=True) as r:
        stamps = [m.log_time_ns for m in r.messages([CONTACT_INSTANT])]
        assert r.skipped == {} or not r.skipped
        mark = r.metadata()[INTERRUPTED_METADATA]
    assert 2 <= len(stamps) < 5 and stamps == sorted(stamps)
    assert np.all(np.diff(stamps) > 0)
    assert mark["reason"] == "stopped before the end of stream (SIGINT)" and int(mark["messages"]) > 0


QUIET_SHUTDOWN = ("Traceback", "never retrieved", "Failed to publish log message", "never awaited")


@pytest.mark.parametrize("processes", [False, pytest.param(True, marks=pytest.mark.slow)],
                         ids=["one-process", "processes"])
def test_terminated_replay_exits_143_and_marks_the_bag_it_keeps(tmp_path, tiny_bag, ros_domain, processes):
    """SIGTERM (what `timeout` and schedulers send): exit 143, a quiet shutdown, the partial bag readable and
    marked as cut short in its metadata, and a rerun into it refused with a line that says why."""
    out = tmp_path / "r_term.mcap"
    cmd = [sys.executable, "-m", "dytact_nodes.cli", "replay", str(tiny_bag), "--out", str(out), "--preset", "tiny",
           "--iterations", "30", "--window", "2", "--threads", "1", "--timeout", "300"]
    log = tmp_path / "replay.log"
    proc = _start(cmd + (["--processes"] if processes else []), log)

    try:
        _wait_for(lambda: _staged_instants(out) >= 1 or proc.poll() is not None, 240, "the first contacts")
        assert proc.poll() is None, log.read_text()
    finally:
        code = _stop(proc, signal.SIGTERM, timeout=60)
    text = log.read_text()
    assert code == 143, text
    assert "dytact replay: interrupted (SIGTERM)" in text
    assert not [m for m in QUIET_SHUTDOWN if m in text], text
    with BagReader(out, strict=True) as r:
        mark = r.metadata()[INTERRUPTED_METADATA]
        assert 1 <= r.topics[CONTACT_INSTANT].count < 5
    assert mark["reason"].startswith("stopped before the end of stream")
    if not processes:  # the nodes run in replay's process: it knows the signal
        assert mark["reason"] == "stopped before the end of stream (SIGTERM)"
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 2
    assert f"{out}: output exists already: the partial bag of an interrupted run" in rerun.stderr
    assert "remove it to rerun" in rerun.stderr


@pytest.mark.parametrize("args, message", [
    (["play", str(SAMPLE_BAG), "--ros-args", "-p", "rate:=fast"], "parameter 'rate' must be a number, got 'fast'"),
    (["fit", "--ros-args", "-p", "window:=abc"], "Trying to set parameter 'window' to 'abc'"),
    (["fit", "--ros-args", "-p", "stride:=20"], "parameter 'stride' must be <= window (8), got 20"),
    (["fit", "--ros-args", "-p", "overrides:={bad"], "bad ROS arguments"),
])
def test_bad_node_parameters_exit_2_with_one_line(args, message, ros_domain):
    res = subprocess.run([sys.executable, "-m", "dytact_nodes.cli", "node", *args], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_fit_node_keeps_the_presets_thread_count(context):
    from rclpy.parameter import Parameter

    from dytact_core.fit import preset
    from dytact_nodes.nodes.fit import FitNode

    node = FitNode(context=context, parameter_overrides=[Parameter("preset", value="tiny")])
    try:
        assert node.config().threads == preset("tiny").threads == 1  # threads 0: the preset's
        node.set_parameters([Parameter("threads", value=2)])
        assert node.config().threads == 2
    finally:
        node.close()
        node.destroy_node()
