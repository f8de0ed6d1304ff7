"""`replay` (nodes over DDS on loopback) and `process` (no DDS) give the same contacts."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dytact_core.fit import preset
from dytact_nodes.bag.capture import camera_topics
from dytact_nodes.bag.mcap import BagReader, BagWriter
from dytact_nodes.cli.demo import synthetic_bag
from dytact_nodes.msg.frames import TF_STATIC
from dytact_nodes.msg.outputs import (
    CONTACT_ACCUMULATED,
    CONTACT_CONFIG,
    CONTACT_INSTANT,
    CONTACT_MARKERS,
    FIT_CONFIG,
    OUTPUT_TOPICS,
    SURFELS_HAND,
    accumulated_from_msg,
    diagnostics_values,
    instant_from_msg,
)
from dytact_nodes.nodes.replay import node_command, replay
from dytact_nodes.stages.inputs import bag_inputs
from dytact_nodes.stages.process import process
from ros_isolation import ros_domain  # noqa: F401  (a ROS domain no other test run holds)

pytestmark = pytest.mark.ros
TIMEOUT = 240.0  # seconds: a replay that has not ended by then has hung


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "tiny.mcap"
    return synthetic_bag(path, views=2, heldout_views=0, frames=5, width=32, height=32, seed=3)


def _config():
    # Windows (0,3) (2,5): two fits, frames 0-1 final after the first, 2-4 at the end of stream.
    return preset("tiny", iterations=2, window=3, stride=2, threads=1)


def cut_bag(src, dst, drop=(), frames=None):
    """Copy a bag, leaving out the (topic, frame index) messages in `drop` and frames from `frames` on."""
    with BagReader(src) as r:
        stamps = sorted({m.log_time_ns for m in r.messages([t for t in r.topics if t.endswith("/image_raw")])})
        index = {s: j for j, s in enumerate(stamps)}
        with BagWriter(dst) as w:
            for t, info in r.topics.items():
                w.add_topic(t, info.type_name, qos=info.qos)
            for m in r.messages():
                j = index.get(m.log_time_ns, 0)
                if (m.topic, j) in drop or (frames is not None and j >= frames):
                    continue
                w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
    return dst


def reorder_bag(src, dst, order):
    """Copy a bag with whole frames played in the order of frame indices `order` (0, 3, 1, 4, 2): the
    per-frame messages of position k take the k-th frame's log time, their header stamps stay theirs."""
    with BagReader(src) as r:
        inputs = bag_inputs(r)
        frame_topics = set(inputs.frame_topics())
        stamps = sorted({m.log_time_ns for m in r.messages(frame_topics)})
        log_time = {stamps[j]: stamps[k] for k, j in enumerate(order)}
        with BagWriter(dst) as w:
            for t, info in r.topics.items():
                w.add_topic(t, info.type_name, qos=info.qos)
            for m in r.messages():
                at = log_time[m.log_time_ns] if m.topic in frame_topics else m.log_time_ns
                w.write_raw(m.topic, bytes(m.data), at)
    return dst


def _contacts(path):
    """Per frame: stamp and instant cloud; the last accumulated map; message counts per topic."""
    frames, last = [], None
    with BagReader(path) as r:
        counts = {t: i.count for t, i in r.topics.items()}
        for m in r.decoded([CONTACT_INSTANT, CONTACT_ACCUMULATED]):
            if m.topic == CONTACT_INSTANT:
                frames.append((m.log_time_ns, instant_from_msg(m.msg)))
            else:
                last = accumulated_from_msg(m.msg)
    return frames, last, counts


def _input_stamps(bag):
    with BagReader(bag) as r:
        return sorted({m.log_time_ns for m in r.messages([camera_topics("cam0")["image_raw"]])})


def assert_same_contacts(a, b, atol=1e-3):
    fa, la, ca = _contacts(a)
    fb, lb, cb = _contacts(b)
    assert ca == cb  # every output topic, same number of messages
    assert [s for s, _ in fa] == [s for s, _ in fb]
    for (_, x), (_, y) in zip(fa, fb):
        assert len(x) == len(y)
        np.testing.assert_array_equal(x["face_id"], y["face_id"])
    assert set(la) == set(lb)
    for side in la:
        np.testing.assert_allclose(la[side]["value"], lb[side]["value"], rtol=0, atol=atol)
    return fa, la


def test_replay_matches_process(tmp_path, tiny_bag, ros_domain):
    offline = process(tiny_bag, tmp_path / "process.mcap", _config(), log=lambda s: None)
    lines = []
    live = replay(tiny_bag, tmp_path / "replay.mcap", _config(), rate=2.0, timeout=TIMEOUT, log=lines.append)
    frames, last = assert_same_contacts(tmp_path / "process.mcap", tmp_path / "replay.mcap")
    # Every frame came through, with its capture stamp, on every contact topic.
    stamps = _input_stamps(tiny_bag)
    assert [s for s, _ in frames] == stamps == live.stamps_ns == offline.stamps_ns
    _, _, counts = _contacts(tmp_path / "replay.mcap")
    assert counts[CONTACT_INSTANT] == counts[CONTACT_ACCUMULATED] == counts[CONTACT_MARKERS] == len(stamps)
    assert set(OUTPUT_TOPICS) <= set(counts)
    assert last["right"]["value"].shape == (last["right"]["vertices"].shape[0],)
    # A progress line per window.
    assert sum(line.startswith("window ") for line in lines) == len(live.windows) == 2
    # Both record the settings as metadata: the same readout, the same fit.
    with BagReader(tmp_path / "process.mcap") as a, BagReader(tmp_path / "replay.mcap") as b:
        ma, mb = a.metadata(), b.metadata()
    assert ma["dytact_contact_config"] == mb["dytact_contact_config"]
    fa, fb = (json.loads(m["dytact_fit_config"]["json"]) for m in (ma, mb))
    assert (fa["iterations"], fa["window"], fa["seed"]) == (fb["iterations"], fb["window"], fb["seed"])
    # The recorder writes the same /tf_static as process: the cameras and world -> hand_canonical.
    with BagReader(tmp_path / "process.mcap") as a, BagReader(tmp_path / "replay.mcap") as b:
        (ta,), (tb,) = (list(r.messages([TF_STATIC])) for r in (a, b))
    assert bytes(ta.data) == bytes(tb.data) and ta.log_time_ns == tb.log_time_ns
    # Both span the capture: the latched settings are logged at its first stamp, not at the wall clock
    # (the recorder logged them 374 days after a capture made that long ago).
    with BagReader(tiny_bag) as src, BagReader(tmp_path / "process.mcap") as a, \
            BagReader(tmp_path / "replay.mcap") as b:
        span = src.time_range()
        assert a.time_range() == b.time_range() == span == (stamps[0], stamps[-1])
        for r in (a, b):
            assert [m.log_time_ns for m in r.messages([FIT_CONFIG, CONTACT_CONFIG])] == [stamps[0]] * 2


def test_dropped_camera_frames_are_counted(tmp_path, tiny_bag, ros_domain):
    """cam1 loses frame 2: diagnostics count it, the other frames still get contacts."""
    bag = cut_bag(tiny_bag, tmp_path / "drop.mcap", drop={(camera_topics("cam1")["image_raw"], 2)})
    out = tmp_path / "out.mcap"
    summary = replay(bag, out, _config(), rate=2.0, timeout=TIMEOUT, log=lambda s: None)
    stamps = _input_stamps(tiny_bag)
    assert summary.stamps_ns == stamps[:2] + stamps[3:]
    assert summary.dropped_frames == 1
    with BagReader(out) as r:
        windows = [v for m in r.decoded(["/diagnostics"]) for v in diagnostics_values(m.msg)]
    assert int(windows[-1]["dropped_frames"]) == 1 and int(windows[-1]["dropped_messages"]) >= 1
    frames, last, _ = _contacts(out)
    assert len(frames) == 4 and last["right"]["frames_in_contact"].max() <= 4


def test_frames_published_out_of_order_all_reach_the_output(tmp_path, tiny_bag, ros_domain):
    """Frames published 0, 3, 1, 4, 2: the fitting node's reorder buffer fits all 5, in stamp order."""
    bag = reorder_bag(tiny_bag, tmp_path / "shuffled.mcap", [0, 3, 1, 4, 2])
    out = tmp_path / "out.mcap"
    summary = replay(bag, out, _config(), rate=2.0, timeout=TIMEOUT, log=lambda s: None)
    stamps = _input_stamps(tiny_bag)
    assert summary.stamps_ns == stamps and summary.dropped_frames == 0 and not summary.node_reports
    with BagReader(out) as r:
        assert [m.log_time_ns for m in r.messages([SURFELS_HAND])] == stamps


def test_fit_node_counts_a_frame_later_than_its_reorder_buffer_and_exits_1(tmp_path, tiny_bag, ros_domain):
    """With room for 1 frame, frame 2 (published after 3 and 4) is dropped: an ERROR naming it, exit 1."""
    import subprocess

    bag = reorder_bag(tiny_bag, tmp_path / "shuffled.mcap", [0, 3, 1, 4, 2])
    with BagReader(bag) as r:
        inputs = bag_inputs(r)
    fit_params = {"one_shot": True, "preset": "tiny", "iterations": 2, "window": 2, "threads": 1, "reorder_frames": 1,
                  "cameras": list(inputs.cameras), "hands": list(inputs.sides),
                  "masks": "on" if inputs.masks else "off"}
    fit = subprocess.Popen(node_command("fit", fit_params), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
    play = subprocess.Popen(node_command("play", {"bag": str(bag), "rate": 2.0, "wait_for_nodes": ["dytact_fit"]}),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        text, _ = fit.communicate(timeout=TIMEOUT)
        assert play.wait(timeout=60) == 0
    finally:
        for proc in (fit, play):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    stamps = _input_stamps(tiny_bag)
    assert fit.returncode == 1, text
    assert "done: 4 frames, 1 dropped" in text, text
    # Over DDS, frame 2 either completes after frames 3 and 4 (a late frame, named), or some of its
    # messages arrive once the synchronizer has moved past its stamp (late messages, counted).
    late_frame = (f"dropped the frame at {stamps[2]} ns: it completed after the frame at {stamps[3]} ns" in text
                  and "1 frame(s) completed more than reorder_frames (1)" in text)
    late_messages = "could not be synchronized" in text and "'late':" in text
    assert late_frame or late_messages, text


def test_process_refuses_to_overwrite(tmp_path, tiny_bag):
    from dytact_core.errors import BagError

    (tmp_path / "x.mcap").write_bytes(b"")
    with pytest.raises(BagError, match=r"output exists already"):
        process(tiny_bag, tmp_path / "x.mcap", _config())


def test_process_needs_the_contract_inputs(tmp_path, tiny_bag):
    from dytact_core.errors import BagError

    bag = tmp_path / "no_cloud.mcap"
    with BagReader(tiny_bag) as r, BagWriter(bag) as w:
        for m in r.messages():
            if m.topic != "/object/init_cloud":
                if m.topic not in w._topics:
                    w.add_topic(m.topic, m.type_name)
                w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
    with pytest.raises(BagError, match=r"missing input topic\(s\) \['/object/init_cloud'\]"):
        process(bag, tmp_path / "out.mcap", _config())


def test_failed_process_leaves_no_output(tmp_path, tiny_bag):
    from dytact_core.errors import BagError

    bag = cut_bag(tiny_bag, tmp_path / "one_frame.mcap", frames=0)
    for _ in range(2):  # the rerun fails the same way, not on a partial output
        with pytest.raises(BagError, match=r"one_frame\.mcap: no complete frame"):
            process(bag, tmp_path / "out.mcap", _config(), log=lambda s: None)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["one_frame.mcap"]


def test_terminated_process_leaves_no_output(tmp_path, tiny_bag):
    """SIGTERM (what `timeout`, systemd and batch schedulers send) cleans up like Ctrl-C."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out" / "contacts.mcap"
    out.parent.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "dytact_nodes.cli", "process", str(tiny_bag), "--out", str(out),
                             "--preset", "tiny", "--iterations", "100000"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while not any(out.parent.iterdir()) and time.monotonic() < deadline:  # the staged output exists: it is fitting
        time.sleep(0.2)
    assert any(out.parent.iterdir()), "process never started writing"
    proc.send_signal(signal.SIGTERM)
    text, _ = proc.communicate(timeout=60)
    assert proc.returncode == 143, text  # 128 + SIGTERM, as a shell reports it
    assert "interrupted (SIGTERM)" in text and "Traceback" not in text
    assert list(out.parent.iterdir()) == []


@pytest.mark.parametrize("option, value", [("--rate", "0"), ("--rate", "-1"), ("--rate", "nan"), ("--rate", "inf"),
                                           ("--timeout", "-1"), ("--timeout", "0"), ("--timeout", "nan")])
def test_replay_refuses_bad_rate_and_timeout_before_starting(tmp_path, tiny_bag, option, value, capsys):
    from dytact_nodes import cli

    code = cli.main(["replay", str(tiny_bag), "--out", str(tmp_path / "out.mcap"), "--preset", "tiny",
                     option, value])
    assert code == 2
    shown = repr(float(value))
    assert capsys.readouterr().err == f"dytact replay: error: replay: {option} {shown} must be a finite number > 0\n"
    assert list(tmp_path.iterdir()) == []


def test_timed_out_replay_leaves_no_output(tmp_path, tiny_bag, ros_domain):
    from dytact_core.errors import BagError

    for _ in range(2):  # the rerun times out the same way, not on a partial output
        with pytest.raises(BagError, match=r"replay: no end of stream after 0 s"):
            replay(tiny_bag, tmp_path / "out.mcap", _config(), timeout=0.01, log=lambda s: None)
        assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_replay_processes_matches_process(tmp_path, tiny_bag, ros_domain, capfd):
    process(tiny_bag, tmp_path / "process.mcap", _config(), log=lambda s: None)
    capfd.readouterr()
    replay(tiny_bag, tmp_path / "replay.mcap", _config(), processes=True, timeout=TIMEOUT, log=lambda s: None)
    assert_same_contacts(tmp_path / "process.mcap", tmp_path / "replay.mcap")
    # The node processes shut down quietly: the recorder's rclpy executor printed "The following exception
    # was never retrieved: cannot use Destroyable because destruction was requested" at the end of most runs.
    err = capfd.readouterr().err
    assert not [m for m in ("Traceback", "never retrieved", "Failed to publish log message", "never awaited")
                if m in err], err


@pytest.mark.slow
def test_sample_bag_replay_matches_process(tmp_path, ros_domain):
    """The committed sample bag (first 6 frames), through the nodes and offline."""
    from dytact_nodes.cli.demo import SAMPLE

    bag = cut_bag(SAMPLE, tmp_path / "sample6.mcap", frames=6)
    cfg = preset("tiny", iterations=3, window=4, stride=2, threads=2, image_scale=0.5,
                 **{"density.enabled": False})
    process(bag, tmp_path / "process.mcap", cfg, log=lambda s: None)
    replay(bag, tmp_path / "replay.mcap", cfg, timeout=600, log=lambda s: None)
    frames, _ = assert_same_contacts(tmp_path / "process.mcap", tmp_path / "replay.mcap")
    assert len(frames) == 6


def test_process_with_dropped_frames_fails_unless_allowed(tmp_path, tiny_bag, capsys):
    """A run that loses a frame exits 1 and says how many; --allow-drops accepts it."""
    from dytact_nodes import cli

    bag = cut_bag(tiny_bag, tmp_path / "drop.mcap", drop={(camera_topics("cam1")["image_raw"], 2)})
    args = ["process", str(bag), "--preset", "tiny", "--iterations", "4", "--threads", "1"]
    assert cli.main(args + ["--out", str(tmp_path / "a.mcap")]) == 1
    assert f"error: 1 input frame(s) of {bag} never reached" in capsys.readouterr().err
    assert cli.main(args + ["--out", str(tmp_path / "b.mcap"), "--allow-drops"]) == 0


def test_summary_counts_input_frames_that_never_arrived(tmp_path, tiny_bag):
    """A fitting node that never completes a frame reports no window: the input count says what was lost."""
    from dytact_nodes.stages.summary import input_frames, summarize

    out = tmp_path / "out.mcap"
    summary = process(tiny_bag, out, _config(), log=lambda s: None)
    assert summary.dropped_frames == 0 and summary.frames == input_frames(tiny_bag)
    assert summarize(out, 0.0, expected_frames=summary.frames + 3).dropped_frames == 3
