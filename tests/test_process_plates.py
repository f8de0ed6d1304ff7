"""Background plates through `dytact process` and the fitting node's stages, and the fit health on
`/diagnostics` and in the run summary."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dytact_core.errors import BagError, ConfigError
from dytact_core.fit import preset
from dytact_core.pipeline import estimate_contacts
from dytact_core.synth import SynthConfig, generate_capture
from dytact_nodes.bag.capture import camera_topics, write_capture
from dytact_nodes.bag.mcap import BagReader, BagWriter
from dytact_nodes.msg.convert import image_to_msg
from dytact_nodes.msg.outputs import (CONTACT_ACCUMULATED, CONTACT_INSTANT, DIAGNOSTICS, HEALTH_KEYS, WINDOW_KEYS,
                                      accumulated_from_msg, diagnostics_values, instant_from_msg, window_health)
from dytact_nodes.stages.frames import FrameAssembler
from dytact_nodes.stages.inputs import Inputs, bag_inputs
from dytact_nodes.stages.process import process
from ros_isolation import ros_domain  # noqa: F401  (a ROS domain no other test run holds)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

# A tiny capture with a textured background, a plate per camera and no masks (issue 28, "Without masks").
PLATES = dict(background="texture", background_plate=True, masks=False, frames=5, views=2, heldout_views=1,
              width=64, height=64, supersample=1, object_points=200)
NO_FOREGROUND = "the fit ran without foreground information"


@pytest.fixture(scope="module")
def plate_capture():
    return generate_capture(SynthConfig(**PLATES, seed=3))


def _config(**changes):
    # Windows (0,3) (2,5): two fits, as a stream and the library split them.
    return preset("tiny", iterations=4, window=3, stride=2, threads=1, **changes)


def _bag(path, capture, move_to_end=(), replace=None):
    """`capture` as a bag; messages on `move_to_end` topics are written after every other one, and
    `replace` maps a topic to the message written in place of its own."""
    full = path.with_name(path.stem + "_full.mcap")
    with BagWriter(full) as w:
        write_capture(w, capture)
    with BagReader(full) as r, BagWriter(path) as w:
        for t, info in r.topics.items():
            w.add_topic(t, info.type_name, qos=info.qos)
        last, late = 0, []
        for m in r.messages():
            last = m.log_time_ns
            if m.topic in move_to_end:
                late.append(m)
            elif replace and m.topic in replace:
                w.write(m.topic, replace[m.topic], m.log_time_ns)
            else:
                w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
        for m in late:
            w.write_raw(m.topic, bytes(m.data), last)
    return path


def _assemble(bag):
    """The assembler over a bag: its frames, and after each message (topic, frames out so far)."""
    with BagReader(bag) as r:
        a = FrameAssembler(bag_inputs(r))
        frames, trace = [], []
        for m in r.messages(a.inputs.all_topics()):
            got = a.add(m.topic, m.data)
            frames += got
            trace.append((m.topic, len(frames)))
        frames += a.finish()
    return a, frames, trace


def _windows(out):
    with BagReader(out) as r:
        return [(m.msg.status[0], v) for m in r.decoded([DIAGNOSTICS]) for v in diagnostics_values(m.msg)]


# -- inputs and frames -----------------------------------------------------------------
def test_inputs_use_plates_when_every_camera_has_one():
    topics = {"/capture/cam0/image_raw", "/capture/cam1/image_raw", "/hand/right/mano",
              "/capture/cam0/background"}
    assert not Inputs.from_topics(topics).backgrounds  # one camera lacks its plate
    assert Inputs.from_topics(topics, backgrounds="on").backgrounds
    inputs = Inputs.from_topics(topics | {"/capture/cam1/background"})
    assert inputs.backgrounds and not inputs.masks
    assert "/capture/cam1/background" in inputs.sequence_topics()
    assert not Inputs.from_topics(topics | {"/capture/cam1/background"}, backgrounds="off").backgrounds
    assert "/capture/cam0/background" not in Inputs.from_topics(topics).all_topics()
    with pytest.raises(ConfigError, match=r"inputs: backgrounds must be auto\|on\|off, got 'yes'"):
        Inputs.from_topics(topics, backgrounds="yes")


def test_bag_with_a_plate_for_one_camera_only_is_refused(tmp_path, plate_capture):
    full = _bag(tmp_path / "c.mcap", plate_capture)
    cut = tmp_path / "cut.mcap"
    with BagReader(full) as r, BagWriter(cut) as w:
        for t, info in r.topics.items():
            if t != "/capture/cam1/background":
                w.add_topic(t, info.type_name, qos=info.qos)
        for m in r.messages([t for t in r.topics if t != "/capture/cam1/background"]):
            w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
    with BagReader(cut) as r, pytest.raises(BagError, match=r"cut.mcap: cameras \['cam0'\] have a background plate "
                                                            r"topic, but \['cam1'\] have no '/capture/cam1/background'"):
        bag_inputs(r)


def test_assembler_holds_frames_until_the_plates_arrive(tmp_path, plate_capture):
    late = {camera_topics(c.name)["background"] for c in plate_capture.cameras}
    a, frames, trace = _assemble(_bag(tmp_path / "late.mcap", plate_capture, move_to_end=late))
    assert a.inputs.backgrounds
    last_plate = max(i for i, (topic, _) in enumerate(trace) if topic in late)
    assert trace[last_plate - 1][1] == 0  # every frame waited for the plates (held, or in the reorder buffer)
    assert [f.stamp_ns for f, _ in frames] == [int(s) for s in plate_capture.stamps_ns]
    assert a.dropped_frames == 0
    for got, want in zip(a.backgrounds, plate_capture.backgrounds):
        np.testing.assert_array_equal(got, want)


def test_assembler_refuses_grey_and_misfit_plates(tmp_path, plate_capture):
    stamp = int(plate_capture.stamps_ns[0])
    grey = image_to_msg(np.zeros((64, 64), np.uint8), stamp, "cam0_optical_frame", encoding="mono8")
    with pytest.raises(BagError, match=r"topic '/capture/cam0/background': field 'encoding' is 'mono8', expected "
                                       r"one of \['rgb8', 'bgr8'\]"):
        _assemble(_bag(tmp_path / "grey.mcap", plate_capture, replace={"/capture/cam0/background": grey}))
    small = image_to_msg(np.zeros((32, 48, 3), np.uint8), stamp, "cam1_optical_frame")
    with pytest.raises(BagError, match=r"topic '/capture/cam1/background': background plate 48x32, camera_info "
                                       r"says 64x64"):
        _assemble(_bag(tmp_path / "small.mcap", plate_capture, replace={"/capture/cam1/background": small}))


# -- process -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plate_bag(plate_capture, tmp_path_factory):
    return _bag(tmp_path_factory.mktemp("plates") / "plates.mcap", plate_capture)


@pytest.fixture(scope="module")
def plate_run(plate_bag, tmp_path_factory):
    """`process` of the plate bag with background_model images: (summary, output bag)."""
    out = tmp_path_factory.mktemp("plates_out") / "out.mcap"
    return process(plate_bag, out, _config(background_model="images"), log=lambda s: None), out


def _output_contacts(out):
    frames, last = [], None
    with BagReader(out) as r:
        for m in r.decoded([CONTACT_INSTANT, CONTACT_ACCUMULATED]):
            if m.topic == CONTACT_INSTANT:
                frames.append(instant_from_msg(m.msg))
            else:
                last = accumulated_from_msg(m.msg)
    return frames, last


def test_process_with_plates_gives_the_library_contacts(plate_capture, plate_run):
    """A bag with plates through `process` gives the contacts `estimate_contacts` gives on the capture."""
    summary, out = plate_run
    offline = estimate_contacts(plate_capture, _config(background_model="images"), progress=False)
    frames, accumulated = _output_contacts(out)
    assert len(frames) == plate_capture.num_frames
    assert sum(len(f) for f in frames) > 0
    for got, want in zip(frames, offline.instant):
        np.testing.assert_array_equal(got["face_id"], np.concatenate([want[s].face_id for s in sorted(want)]))
    for side, acc in offline.accumulated.items():
        np.testing.assert_allclose(accumulated[side]["value"], acc.per_vertex, rtol=0, atol=1e-5)
    # The plates reached the fitter: each window's health says where its background came from.
    assert [h["foreground"] for h in summary.health] == ["plate", "plate"]
    assert [h["background"] for h in summary.health] == ["plate", "plate"]
    assert offline.health["foreground"] == "plate"


def test_a_fit_with_plates_does_not_warn_about_foreground(plate_run):
    summary, out = plate_run
    assert not any(NO_FOREGROUND in w for w in summary.warnings)
    windows = _windows(out)
    assert len(windows) == 2
    for status, values in windows:
        # WARN exactly when the window's health has warnings (no frame was dropped).
        assert (status.level == bytes([0])) == (json.loads(values["warnings"]) == [])


@pytest.mark.ros
def test_replay_carries_the_plates_to_the_fitting_node(tmp_path, plate_bag, plate_run, ros_domain):
    """The player plays the latched plates, the fitting node waits for them and fits with them: the
    same contacts and health as `process`."""
    from dytact_nodes.nodes.replay import replay
    from dytact_nodes.nodes.wiring import node_parameters

    params = node_parameters({"bag": str(plate_bag), "out": str(tmp_path / "x.mcap")})
    assert params["fit"]["backgrounds"] == "on" and params["fit"]["masks"] == "off"
    assert {"/capture/cam0/background", "/capture/cam1/background"} <= set(params["play"]["topics"])
    summary, out = plate_run
    lines = []
    live = replay(plate_bag, tmp_path / "replay.mcap", _config(background_model="images"), rate=2.0, timeout=240.0,
                  log=lines.append)
    assert [h["foreground"] for h in live.health] == ["plate", "plate"]
    assert live.stamps_ns == summary.stamps_ns and live.dropped_frames == 0
    (a, acc_a), (b, acc_b) = _output_contacts(out), _output_contacts(tmp_path / "replay.mcap")
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["face_id"], y["face_id"])
    np.testing.assert_allclose(acc_a["right"]["value"], acc_b["right"]["value"], rtol=0, atol=1e-3)


def test_process_without_foreground_information_says_so(tmp_path, plate_bag, capsys):
    """Without masks, plates or a background model the output says that the fit ran without foreground
    information: a WARN status with the sentence on /diagnostics, WARNING lines on stderr."""
    from dytact_nodes.cli import main

    bare = tmp_path / "bare.mcap"  # the plate bag without its plates
    with BagReader(plate_bag) as r, BagWriter(bare) as w:
        keep = [t for t in r.topics if not t.endswith("/background")]
        for t in keep:
            w.add_topic(t, r.topics[t].type_name, qos=r.topics[t].qos)
        for m in r.messages(keep):
            w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
    out = tmp_path / "out.mcap"
    code = main(["process", str(bare), "--out", str(out), "--preset", "tiny", "--iterations", "4", "--window", "3",
                 "--stride", "2", "--threads", "1", "--set", "background_model=solid"])
    captured = capsys.readouterr()
    assert code == 0
    assert f"WARNING: windows 1, 2: {NO_FOREGROUND}" in captured.err
    assert NO_FOREGROUND not in captured.out
    assert "background plates off" in captured.out
    assert any(line.startswith("fit health: training-view PSNR") and "foreground from none" in line
               for line in captured.out.splitlines())
    windows = _windows(out)
    assert len(windows) == 2
    for status, values in windows:
        assert tuple(values) == WINDOW_KEYS and set(HEALTH_KEYS) <= set(values)
        health = window_health(values)
        assert health["foreground"] == "none" and health["background"] == "solid"
        assert np.isfinite(health["training_psnr"]) and set(health["hand_offset_mm"]) == {"right"}
        assert any(w.startswith(NO_FOREGROUND) for w in health["warnings"])
        assert status.level == bytes([1])
        assert f"\nWARNING: {NO_FOREGROUND}" in status.message


def test_fit_stage_hands_each_warning_to_its_caller(plate_capture, tmp_path):
    """What the fitting node logs as WARN: one line per health warning, naming the window."""
    from dytact_nodes.stages.fit import FitStage

    bag = _bag(tmp_path / "plates.mcap", plate_capture)
    a, frames, _ = _assemble(bag)
    warned = []
    stage = FitStage(preset("tiny", iterations=1, window=5, threads=1, background_model="solid"),
                     on_warning=warned.append)
    for frame, mano in frames:
        stage.add(frame, mano, a)
    stage.finish(a)
    # The plates went to the fitter (a solid background leaves them unused).
    for got, want in zip(stage.fitter.backgrounds, plate_capture.backgrounds, strict=True):
        np.testing.assert_array_equal(got, want)
    assert any(w.startswith(f"window 1 (frames 0-4): {NO_FOREGROUND}") for w in warned)


def test_window_health_refuses_malformed_values():
    values = {"training_psnr": "31.5", "hand_offset_mm": '{"right": 2.5}', "foreground": "masks",
              "background": "solid", "warnings": "[]"}
    assert window_health(values) == {"training_psnr": 31.5, "hand_offset_mm": {"right": 2.5}, "foreground": "masks",
                                     "background": "solid", "warnings": []}
    assert window_health({"window": "1"})["warnings"] == []  # a status from before health was reported
    with pytest.raises(BagError, match=r"/diagnostics: key 'warnings' must be a JSON list of strings, got '\{\}'"):
        window_health({**values, "warnings": "{}"})
    with pytest.raises(BagError, match=r"keys 'training_psnr' and 'hand_offset_mm' must hold numbers"):
        window_health({**values, "training_psnr": "high"})
