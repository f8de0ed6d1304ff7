"""The nodes on a live rig: best-effort cameras, namespaces, parameter typos (docs/live_rig.md)."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dytact_nodes.bag.mcap import BagReader
from dytact_nodes.cli.demo import synthetic_bag
from dytact_nodes.msg.outputs import CONTACT_ACCUMULATED, CONTACT_INSTANT, SURFELS_HAND
from dytact_nodes.nodes.replay import node_command
from ros_isolation import ros_domain  # noqa: F401  (a ROS domain no other test run holds)

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parent.parent
TIMEOUT = 240.0  # seconds: a pipeline that has not ended by then has hung
FIT = {"preset": "tiny", "iterations": 2, "window": 3, "stride": 2, "threads": 1}


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """Two tiny captures that differ in length and content: 5 and 6 frames."""
    d = tmp_path_factory.mktemp("bags")
    return (synthetic_bag(d / "a.mcap", views=2, heldout_views=0, frames=5, width=32, height=32, seed=3),
            synthetic_bag(d / "b.mcap", views=2, heldout_views=0, frames=6, width=32, height=32, seed=7))


def frame_stamps(bag: Path) -> list[int]:
    with BagReader(bag) as r:
        return sorted({m.log_time_ns for m in r.messages(["/capture/cam0/image_raw"])})


def run_pipelines(rigs: list[tuple[str, dict[str, dict]]], timeout: float = TIMEOUT, inspect=None) -> list[dict]:
    """Run each rig's nodes (namespace, role -> parameters as wiring.node_parameters gives them) in one
    process and one executor until every rig's recorder has the end of stream; role -> node per rig.
    `inspect(rigs)` runs then, while the nodes are still up."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from dytact_nodes.nodes.base import shut_down, to_parameter
    from dytact_nodes.nodes.bridge import BridgeNode
    from dytact_nodes.nodes.contact import ContactNode
    from dytact_nodes.nodes.fit import FitNode
    from dytact_nodes.nodes.player import PlayerNode
    from dytact_nodes.nodes.recorder import RecorderNode

    classes = {"record": RecorderNode, "contact": ContactNode, "fit": FitNode, "play": PlayerNode,
               "bridge": BridgeNode}
    context = rclpy.Context()
    rclpy.init(context=context)
    made: list[dict] = []
    everything = []
    executor = MultiThreadedExecutor(num_threads=4, context=context)
    try:
        for namespace, params in rigs:
            # As `--ros-args -r __ns:=/rig1` on the command line does it.
            cli = ["--ros-args", "-r", f"__ns:={namespace}"] if namespace else []
            nodes = {}
            for role, values in params.items():
                extra = {"on_window": lambda text: None} if role == "fit" else {}
                nodes[role] = classes[role](context=context, cli_args=cli, **extra,
                                            parameter_overrides=[to_parameter(k, v) for k, v in values.items()])
                everything.append(nodes[role])
                executor.add_node(nodes[role])
            made.append(nodes)
        deadline = time.monotonic() + timeout
        while not all(n["record"].done.is_set() for n in made):
            assert time.monotonic() < deadline, "no end of stream: " + "; ".join(
                f"{n.get_fully_qualified_name()}: {n.failure or n.error}" for n in everything if n.failure or n.error)
            failed = [n for n in everything if n.error]
            assert not failed, f"{failed[0].get_fully_qualified_name()} failed: {failed[0].error}"
            executor.spin_once(timeout_sec=0.1)
        if inspect is not None:
            inspect(made)
        return made
    finally:
        shut_down(everything, executor)
        if context.ok():
            rclpy.shutdown(context=context)


def rig_params(bag: Path, out: Path, **changes: dict) -> dict[str, dict]:
    from dytact_nodes.nodes.wiring import node_parameters

    params = node_parameters({"bag": str(bag), "out": str(out), **FIT})
    for role, values in changes.items():
        params[role].update(values)
    return params


def outputs(out: Path) -> dict[str, list[int]]:
    """Topic -> the stamps recorded on it."""
    with BagReader(out, strict=True) as r:
        return {t: [m.log_time_ns for m in r.messages([t])] for t in r.topics}


# -- 1. best-effort cameras ------------------------------------------------------------------
def test_auto_reliability_follows_the_publishers(ros_domain):
    """auto: best effort for a sensor-data publisher, reliable for a reliable one; the fixed modes as named."""
    import rclpy
    from rclpy.qos import ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import Image

    from dytact_nodes.nodes.fit import FitNode
    from dytact_nodes.nodes.qos import stream_qos, with_reliability

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    driver = rclpy.create_node("driver", context=ctx)
    node = FitNode(context=ctx)
    try:
        driver.create_publisher(Image, "/capture/cam0/image_raw", qos_profile_sensor_data)
        driver.create_publisher(Image, "/capture/cam1/image_raw", stream_qos())
        deadline = time.monotonic() + 30
        while node.count_publishers("/capture/cam1/image_raw") < 1 or node.count_publishers(
                "/capture/cam0/image_raw") < 1:
            assert time.monotonic() < deadline, "the publishers never showed up in the graph"
            time.sleep(0.1)
        got = {(t, mode): with_reliability(node, t, stream_qos(), mode).reliability
               for t in ("/capture/cam0/image_raw", "/capture/cam1/image_raw")
               for mode in ("auto", "reliable", "best_effort")}
    finally:
        node.close()
        node.destroy_node()
        driver.destroy_node()
        rclpy.shutdown(context=ctx)
    best, rel = ReliabilityPolicy.BEST_EFFORT, ReliabilityPolicy.RELIABLE
    assert got == {("/capture/cam0/image_raw", "auto"): best, ("/capture/cam1/image_raw", "auto"): rel,
                   ("/capture/cam0/image_raw", "reliable"): rel, ("/capture/cam1/image_raw", "reliable"): rel,
                   ("/capture/cam0/image_raw", "best_effort"): best, ("/capture/cam1/image_raw", "best_effort"): best}


def test_best_effort_and_reliable_cameras_are_both_fitted(tmp_path, bags, ros_domain):
    """cam0 published as a camera driver with the sensor-data profile does (best effort), cam1 reliable:
    the fitting node (reliability auto) matches both and fits every frame."""
    bag = bags[0]
    out = tmp_path / "out.mcap"
    sensor = ["/capture/cam0/image_raw", "/capture/cam0/camera_info"]
    subs = {}

    def inspect(rigs):
        for t in ("/capture/cam0/image_raw", "/capture/cam1/image_raw"):
            subs[t] = [i for i in rigs[0]["fit"].get_subscriptions_info_by_topic(t) if i.node_name == "dytact_fit"]

    (rig,) = run_pipelines([("", rig_params(bag, out, play={"best_effort": sensor}))], inspect=inspect)
    assert rig["fit"].failure is None and rig["contact"].failure is None
    assert rig["fit"].stage.frames_published == 5
    from rclpy.qos import ReliabilityPolicy

    assert [i.qos_profile.reliability for i in subs["/capture/cam0/image_raw"]] == [ReliabilityPolicy.BEST_EFFORT]
    assert [i.qos_profile.reliability for i in subs["/capture/cam1/image_raw"]] == [ReliabilityPolicy.RELIABLE]
    got = outputs(out)
    assert got[SURFELS_HAND] == got[CONTACT_INSTANT] == frame_stamps(bag)


# -- 2. namespaces ---------------------------------------------------------------------------
def test_two_rigs_in_two_namespaces_on_one_domain(tmp_path, bags, ros_domain):
    """Two complete pipelines (player, fitting, contact, recorder), /rig1 and /rig2, side by side: each
    output has exactly its own capture's frames, and every topic is under its rig's namespace."""
    outs = tmp_path / "rig1.mcap", tmp_path / "rig2.mcap"
    seen = {}

    def inspect(rigs):
        for nodes in rigs:
            fit = nodes["fit"]
            seen[fit.get_namespace()] = ({n.get_fully_qualified_name() for n in nodes.values()},
                                         fit.resolved(SURFELS_HAND),
                                         {n for n, _ in fit.get_topic_names_and_types() if "/dytact/" in n})

    rigs = run_pipelines([("/rig1", rig_params(bags[0], outs[0])), ("/rig2", rig_params(bags[1], outs[1]))],
                         inspect=inspect)
    for nodes, bag, out, ns in zip(rigs, bags, outs, ("/rig1", "/rig2")):
        names, surfels, graph = seen[ns]
        assert names == {f"{ns}/dytact_{r}" for r in ("recorder", "contact", "fit", "player")}
        assert surfels == f"{ns}/dytact/surfels/hand"
        assert not [n for n in nodes.values() if n.failure], [n.failure for n in nodes.values()]
        got = outputs(out)
        want = frame_stamps(bag)
        assert got[SURFELS_HAND] == got[CONTACT_INSTANT] == want, out
        assert len(got[CONTACT_ACCUMULATED]) == len(want)
        assert nodes["fit"].stage.frames_published == len(want)
    # Nothing of either rig outside the namespaces: no /dytact/... topic at the root.
    graph = seen["/rig1"][2]
    assert graph and all(n.startswith(("/rig1/", "/rig2/")) for n in graph), sorted(graph)
    assert "/rig2/dytact/surfels/hand" in graph


def test_namespaced_fit_node_logs_the_resolved_names(tmp_path, ros_domain):
    log = tmp_path / "fit.log"
    cmd = node_command("fit", {"cameras": ["cam0"], "hands": ["right"], "wait_log_period": 0.2})
    proc = subprocess.Popen(cmd + ["-r", "__ns:=/rig1", "-r", "hand/right/mano:=/tracker/right"],
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        deadline = time.monotonic() + 90
        while b"waiting for:" not in log.read_bytes():
            assert time.monotonic() < deadline and proc.poll() is None, log.read_text()
            time.sleep(0.2)
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0
    line = next(x for x in log.read_text().splitlines() if "waiting for:" in x)
    assert "[rig1.dytact_fit]" in line
    for topic in ("/rig1/capture/cam0/camera_info", "/rig1/capture/cam0/image_raw", "/rig1/object/init_cloud",
                  "/tracker/right"):
        assert topic in line, line
    assert "/hand/right/mano" not in line and " /capture/" not in line, line


# -- 3. parameters ---------------------------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["fit", "--ros-args", "-p", "presset:=tiny"], "unknown parameter 'presset' (did you mean 'preset'?)"),
    (["contact", "--ros-args", "-p", "nosuch:=1"], "unknown parameter 'nosuch'; declared: "),
    (["fit", "--ros-args", "-p", "masks:=maybe"], "parameter 'masks' must be one of ['auto', 'on', 'off']"),
])
def test_undeclared_or_bad_parameter_exits_2_with_one_line(args, message, ros_domain):
    res = subprocess.run([sys.executable, "-m", "dytact_nodes.cli", "node", *args], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert res.returncode == 2, res.stderr
    errors = [x for x in res.stderr.splitlines() if x.startswith("dytact node ")]
    assert len(errors) == 1 and "error: " in errors[0] and message in errors[0], res.stderr
    assert "Traceback" not in res.stderr, res.stderr


def test_on_off_parameters_take_what_yaml_makes_of_on_and_off(ros_domain):
    """`-p masks:=off` arrives as a boolean (YAML); it means "off", at start-up and at run time."""
    import rclpy
    from rclpy.parameter import Parameter

    from dytact_nodes.nodes.fit import FitNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = FitNode(context=ctx, cli_args=["--ros-args", "-p", "masks:=off", "-p", "backgrounds:=on",
                                          "-p", "use_sim_time:=false"])
    try:
        assert node.param("masks") == "off" and node.param("backgrounds") == "on"
        assert node.set_parameters([Parameter("masks", value=True)])[0].successful and node.param("masks") == "on"
        bad = node.set_parameters([Parameter("masks", value=3)])[0]
        assert not bad.successful and "'masks' must be a string, got 3" in bad.reason
        assert node.param("masks") == "on"
        bad = node.set_parameters([Parameter("preset", value=True)])[0]  # no on/off choice: still refused
        assert not bad.successful and node.param("preset") == "cpu"
    finally:
        node.close()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


# -- 4. one service, many sequences ----------------------------------------------------------
@pytest.mark.parametrize("carried", [False, True], ids=["two-captures", "inputs-carried-over"])
def test_fit_and_contact_nodes_run_sequences_in_a_row(tmp_path, bags, ros_domain, carried):
    """One fitting and one contact node (not one-shot) stay up while two players play one capture each, one
    after the other: A then B, or A then A again without its extrinsics and object cloud (stamps going
    back; the second sequence takes the first one's). Each sequence's outputs carry its id (the accumulated
    map's `sequence` field, the diagnostics), each has its own end of stream, and each accumulated map starts
    afresh: the last map of a sequence is the one `dytact process` makes of that capture alone."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import MultiThreadedExecutor
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from dytact_core.fit import preset
    from dytact_nodes.msg.convert import stamp_to_ns
    from dytact_nodes.msg.outputs import DIAGNOSTICS, accumulated_from_msg, accumulated_sequence, diagnostics_values
    from dytact_nodes.nodes.base import shut_down, to_parameter
    from dytact_nodes.nodes.contact import ContactNode
    from dytact_nodes.nodes.fit import FitNode
    from dytact_nodes.nodes.player import PlayerNode
    from dytact_nodes.nodes.qos import CONTACT_END_OF_STREAM, FIT_END_OF_STREAM, SEQUENCE, topic_qos
    from dytact_nodes.nodes.wiring import node_parameters
    from dytact_nodes.stages.process import process

    captures = [bags[0], bags[0]] if carried else list(bags)
    params = [node_parameters({"bag": str(b), "out": "unused.mcap", **FIT}) for b in captures]
    if carried:
        params[1]["play"]["topics"] = [t for t in params[1]["play"]["topics"]
                                       if not t.endswith("/extrinsics") and t != "/object/init_cloud"]
    fit_params = {**params[0]["fit"], "one_shot": False}
    contact_params = {**params[0]["contact"], "one_shot": False}
    assert params[0]["fit"]["one_shot"] and params[0]["contact"]["one_shot"]  # what replay runs
    got: dict[str, list] = {"acc": [], "fit_end": [], "contact_end": [], "diag": [], "seq": []}
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    executor = MultiThreadedExecutor(num_threads=4, context=ctx)
    listener = rclpy.create_node("listener", context=ctx)
    nodes = []
    try:
        listener.create_subscription(PointCloud2, CONTACT_ACCUMULATED, got["acc"].append,
                                     topic_qos(CONTACT_ACCUMULATED))
        listener.create_subscription(Header, FIT_END_OF_STREAM, got["fit_end"].append, topic_qos(FIT_END_OF_STREAM))
        listener.create_subscription(Header, CONTACT_END_OF_STREAM, got["contact_end"].append,
                                     topic_qos(CONTACT_END_OF_STREAM))
        listener.create_subscription(DiagnosticArray, DIAGNOSTICS, got["diag"].append, topic_qos(DIAGNOSTICS))
        listener.create_subscription(Header, SEQUENCE, got["seq"].append, topic_qos(SEQUENCE))
        executor.add_node(listener)
        fit = FitNode(context=ctx, on_window=lambda text: None,
                      parameter_overrides=[to_parameter(k, v) for k, v in fit_params.items()])
        contact = ContactNode(context=ctx, parameter_overrides=[to_parameter(k, v) for k, v in contact_params.items()])
        nodes += [contact, fit]
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + TIMEOUT
        for k, p in enumerate(params):
            play = {**p["play"], "wait_for_nodes": ["dytact_contact", "dytact_fit"]}
            player = PlayerNode(context=ctx, parameter_overrides=[to_parameter(k2, v) for k2, v in play.items()])
            executor.add_node(player)
            nodes.append(player)
            while len(got["contact_end"]) < k + 1:
                assert time.monotonic() < deadline, f"sequence {k}: no end of stream from the contact node"
                assert not fit.error and not contact.error and not player.failure, (fit.error, contact.error,
                                                                                    player.failure)
                executor.spin_once(timeout_sec=0.1)
            assert player.finished.is_set()
        assert not fit.finished.is_set() and not contact.finished.is_set()  # still serving
        assert fit.sequence == 2 and contact.stage.frames == 0  # waiting for a third
    finally:
        shut_down(nodes, executor)
        listener.destroy_node()
        if ctx.ok():
            rclpy.shutdown(context=ctx)
    cfg = preset("tiny", iterations=2, window=3, stride=2, threads=1)
    assert [m.frame_id for m in got["seq"]] == ["0", "1", "2"]
    assert [m.frame_id for m in got["fit_end"]] == ["fit"] * 2
    maps = [(accumulated_sequence(m), stamp_to_ns(m.header.stamp), m) for m in got["acc"]]
    windows = [v for m in got["diag"] for v in diagnostics_values(m)]
    for k, bag in enumerate(captures):
        stamps = frame_stamps(bag)
        mine = [(s, m) for seq, s, m in maps if seq == k]
        assert [s for s, _ in mine] == stamps, k
        assert stamp_to_ns(got["fit_end"][k].stamp) == stamps[-1] == stamp_to_ns(got["contact_end"][k].stamp)
        process(bag, tmp_path / f"process{k}.mcap", cfg, log=lambda s: None)
        with BagReader(tmp_path / f"process{k}.mcap") as r:
            offline = [m.msg for m in r.decoded([CONTACT_ACCUMULATED])]
            offline_windows = [v for m in r.decoded([DIAGNOSTICS]) for v in diagnostics_values(m.msg)]
        assert "sequence" not in offline_windows[0]
        assert [w["sequence"] for w in windows].count(str(k)) == len(offline_windows)
        assert accumulated_sequence(offline[-1]) is None  # process and replay keep the map as it was
        want, have = accumulated_from_msg(offline[-1]), accumulated_from_msg(mine[-1][1])
        assert set(want) == set(have)
        for side in want:
            assert have[side]["frames_in_contact"].max() <= len(stamps)
            np.testing.assert_allclose(have[side]["value"], want[side]["value"], rtol=0, atol=1e-5)
            np.testing.assert_array_equal(have[side]["frames_in_contact"], want[side]["frames_in_contact"])


# -- 5. the tracker bridge -------------------------------------------------------------------
def cameras_only(src: Path, dst: Path) -> Path:
    """A copy of bag `src` without the tracker's and the object source's topics: what a rig's cameras give."""
    from dytact_nodes.bag.mcap import BagWriter

    with BagReader(src) as r, BagWriter(dst) as w:
        keep = [t for t in r.topics if t.startswith("/capture/")]
        for t in keep:
            w.add_topic(t, r.topics[t].type_name, qos=r.topics[t].qos)
        for m in r.messages(keep):
            w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
    return dst


def test_bridge_example_feeds_the_pipeline_end_to_end(tmp_path, bags, ros_domain):
    """The cameras from a bag that has no hands and no object cloud; the bridge publishes those from the
    capture folder (the format `dytact import` writes) for each cam0 image: the pipeline fits every frame,
    and the contacts are those `dytact process` gets from the complete bag."""
    from dytact_core.fit import preset
    from dytact_nodes.bag.capture import bag_to_capture_dir
    from dytact_nodes.msg.outputs import accumulated_from_msg
    from dytact_nodes.stages.process import process

    bag = bags[0]
    folder = tmp_path / "capture"
    bag_to_capture_dir(bag, folder)
    cams = cameras_only(bag, tmp_path / "cameras.mcap")
    with BagReader(cams) as r:
        assert not [t for t in r.topics if t.startswith(("/hand/", "/object/"))]
    out = tmp_path / "out.mcap"
    params = rig_params(bag, out)  # the full bag names the inputs; the player plays the cameras only
    params["play"].update(bag=str(cams), topics=[t for t in params["play"]["topics"] if t.startswith("/capture/")],
                          wait_for_nodes=params["play"]["wait_for_nodes"] + ["dytact_bridge"])
    params = {"bridge": {"capture": str(folder), "camera": "cam1"}, **params}
    (rig,) = run_pipelines([("", params)])
    assert rig["fit"].failure is None and rig["contact"].failure is None
    assert rig["bridge"].published == 5 and rig["bridge"].images == 5
    got = outputs(out)
    assert got[SURFELS_HAND] == got[CONTACT_INSTANT] == frame_stamps(bag)
    cfg = preset("tiny", iterations=2, window=3, stride=2, threads=1)
    process(bag, tmp_path / "process.mcap", cfg, log=lambda s: None)
    with BagReader(tmp_path / "process.mcap") as a, BagReader(out) as b:
        want = accumulated_from_msg(list(a.decoded([CONTACT_ACCUMULATED]))[-1].msg)
        have = accumulated_from_msg(list(b.decoded([CONTACT_ACCUMULATED]))[-1].msg)
    assert set(want) == set(have) == {"right"}
    np.testing.assert_allclose(have["right"]["value"], want["right"]["value"], rtol=0, atol=1e-5)
    np.testing.assert_array_equal(have["right"]["frames_in_contact"], want["right"]["frames_in_contact"])


def test_bridge_refuses_a_missing_capture_with_one_line(tmp_path, ros_domain):
    res = subprocess.run([sys.executable, "-m", "dytact_nodes.cli", "node", "bridge", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 2, res.stderr
    assert f"{tmp_path / 'nope'}: capture folder does not exist" in res.stderr and "Traceback" not in res.stderr
