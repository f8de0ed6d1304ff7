"""Message conversions and the pipeline stages, without DDS."""
from __future__ import annotations

import numpy as np
import pytest

from dytact_core.contact import ContactAccumulator, InstantContact, instant_contacts
from dytact_core.errors import BagError, ConfigError
from dytact_core.evaluate import canonical_hand
from dytact_core.pipeline import object_surface
from dytact_nodes.bag.capture import camera_topics, mano_topic
from dytact_nodes.bag.mcap import BagReader, BagWriter
from dytact_nodes.msg.outputs import (
    accumulated_from_msg,
    accumulated_msg,
    diagnostics_msg,
    hand_mesh_msg,
    diagnostics_values,
    hand_surfels_from_msg,
    instant_from_msg,
    instant_msg,
    object_points_from_msg,
    poses_from_msg,
    poses_msg,
    surfel_msgs,
)
from dytact_nodes.stages.contact import ContactStage
from dytact_nodes.stages.frames import FrameAssembler
from dytact_nodes.stages.inputs import Inputs

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _group(rng, n, hand_faces=None):
    g = {
        "positions": (rng.normal(size=(n, 3)) * 0.01).astype(np.float32).astype(np.float64),
        "normals": rng.normal(size=(n, 3)),
        "scales": rng.uniform(0.001, 0.01, size=(n, 2)),
        "opacity": rng.uniform(size=n),
        "rgb": rng.uniform(size=(n, 3)),
    }
    g["normals"] /= np.linalg.norm(g["normals"], axis=1, keepdims=True)
    g["normals"] = g["normals"].astype(np.float32).astype(np.float64)
    if hand_faces is not None:
        g["face_id"] = rng.integers(0, hand_faces, size=n)
    return g


@pytest.fixture
def surfels():
    rng = np.random.default_rng(0)
    _, faces = canonical_hand("right")
    return {"hand_right": _group(rng, 400, len(faces)), "hand_left": _group(rng, 300, len(faces)),
            "object0": _group(rng, 200), "object1": _group(rng, 50)}


def test_surfel_clouds_round_trip(surfels):
    hand, obj = surfel_msgs(surfels, 5)
    back = hand_surfels_from_msg(hand)
    for side in ("left", "right"):
        src = surfels[f"hand_{side}"]
        # float32-exact inputs survive the float32 cloud bit for bit.
        np.testing.assert_array_equal(back[side]["positions"], src["positions"])
        np.testing.assert_array_equal(back[side]["normals"], src["normals"])
        np.testing.assert_array_equal(back[side]["face_id"], src["face_id"])
    pts = object_points_from_msg(obj)
    np.testing.assert_array_equal(pts, np.concatenate([surfels["object0"]["positions"],
                                                       surfels["object1"]["positions"]]))


def test_surfel_cloud_errors(surfels):
    with pytest.raises(BagError, match=r"unknown group\(s\) \['cloth'\]"):
        surfel_msgs({**surfels, "cloth": surfels["object0"]}, 0)
    _, obj = surfel_msgs(surfels, 0)
    with pytest.raises(BagError, match=r"lacks field\(s\) \['face_id', 'side'\]"):
        hand_surfels_from_msg(obj)


@pytest.mark.parametrize("hand_readout", ["mesh", "surfels"])
def test_contact_stage_from_messages_equals_the_library(tiny_capture, hand_readout):
    """Clouds of a model's frames through the contact stage give the contacts the
    library reads off the model itself (dytact_core.pipeline.model_contacts)."""
    from dytact_core.fit import init_state, preset
    from dytact_core.pipeline import model_contacts
    from dytact_core.stream import hand_meshes, surfel_arrays
    from dytact_nodes.msg.outputs import hand_mesh_msg

    values = "corners" if hand_readout == "mesh" else "faces"  # corners need the mesh's samples
    cfg = preset("tiny", hand_readout=hand_readout, vertex_values=values)
    model = init_state(tiny_capture, cfg).model
    frames = range(tiny_capture.num_frames)
    instant, acc = model_contacts(model, frames, tiny_capture.stamps_ns, cfg.tau, config=cfg)
    stage = ContactStage(cfg.tau, readout=cfg.readout, hand_readout=hand_readout, vertex_values=values,
                         readout_offset=cfg.readout_offset)
    assert stage.inputs[-1] == ("/dytact/hand/mesh" if hand_readout == "mesh" else "/dytact/surfels/object")
    for j in frames:
        stamp = int(tiny_capture.stamps_ns[j])
        hand, obj = surfel_msgs(surfel_arrays(model, j), stamp)
        _, contacts = stage.add(hand, obj, stamp, hand_mesh_msg(hand_meshes(model, j), stamp))
        for side, c in contacts.items():
            np.testing.assert_array_equal(c.surfel_index, instant[j][side].surfel_index)
            np.testing.assert_allclose(c.distance, instant[j][side].distance, rtol=0, atol=1e-7)
    assert sum(len(c) for f in instant for c in f.values()) > 0
    for side, a in acc.items():
        np.testing.assert_allclose(stage.accumulated[side].per_vertex, a.result().per_vertex, rtol=0, atol=1e-6)


def test_contact_stage_mesh_readout_needs_the_mesh(surfels):
    hand, obj = surfel_msgs(surfels, 5)
    with pytest.raises(BagError, match=r"hand_readout 'mesh' needs /dytact/hand/mesh at 5 ns"):
        ContactStage(hand_readout="mesh").add(hand, obj, 5)
    from dytact_nodes.msg.outputs import hand_mesh_msg

    with pytest.raises(BagError, match=r"/dytact/hand/mesh: hand 'right' has 3 vertices, the procedural template"):
        ContactStage(hand_readout="mesh").add(hand, obj, 5, hand_mesh_msg({"right": np.zeros((3, 3))}, 5))
    with pytest.raises(ConfigError, match=r"hand_readout must be 'mesh' or 'surfels', got 'x'"):
        ContactStage(hand_readout="x")


@pytest.mark.parametrize("readout", ["centres", "disks"])
def test_contact_stage_matches_direct_computation(surfels, readout):
    """The contact node's contacts from clouds equal instant_contacts on the model's arrays."""
    rng = np.random.default_rng(1)
    stage = ContactStage(tau=0.004, readout=readout, hand_readout="surfels", vertex_values="faces", readout_offset=0.0)
    verts, faces = canonical_hand("right")
    acc = {s: ContactAccumulator(faces, len(verts), s) for s in ("left", "right")}
    objects = np.concatenate([surfels["object0"]["positions"], surfels["object1"]["positions"]])
    for frame in range(3):
        moved = {k: dict(v, positions=(v["positions"] + rng.normal(scale=0.002, size=v["positions"].shape)))
                 for k, v in surfels.items()}
        # The clouds carry float32: the direct computation starts from the same values.
        moved = {k: {f: (a.astype(np.float32).astype(np.float64) if a.dtype.kind == "f" else a)
                     for f, a in v.items()} for k, v in moved.items()}
        hand, obj = surfel_msgs(moved, 100 + frame)
        published, contacts = stage.add(hand, obj, 100 + frame)
        o = {f: np.concatenate([moved["object0"][f], moved["object1"][f]])
             for f in ("positions", "normals", "scales", "opacity")}
        kind, extent, min_opacity = stage.readout  # the stage's defaults: the library's
        surface = object_surface(o["positions"], o["normals"], o["scales"], o["opacity"], kind,
                                 extent=extent, min_opacity=min_opacity)
        for side in ("left", "right"):
            g = moved[f"hand_{side}"]
            want, values = instant_contacts(g["positions"], g["normals"], g["face_id"], surface.centres, side,
                                            100 + frame, object_normals=surface.normals, object_radii=surface.radii)
            acc[side].add(g["face_id"], values)
            np.testing.assert_array_equal(contacts[side].distance, want.distance)
            np.testing.assert_array_equal(contacts[side].surfel_index, want.surfel_index)
        assert [t for t, _, _ in published.messages] == ["/dytact/contact/instant", "/dytact/contact/accumulated",
                                                         "/dytact/contact/markers"]
    assert sum(len(c) for c in contacts.values()) > 0
    for side in ("left", "right"):
        np.testing.assert_array_equal(stage.accumulated[side].per_vertex, acc[side].result().per_vertex)
    maps = accumulated_from_msg(published.messages[1][1])
    np.testing.assert_array_equal(maps["right"]["value"], acc["right"].result().per_vertex)
    np.testing.assert_allclose(maps["right"]["vertices"], verts, atol=1e-6)  # float32 canonical positions
    cloud = instant_from_msg(published.messages[0][1])
    assert len(cloud) == sum(len(c) for c in contacts.values())


def test_instant_and_poses_round_trip():
    c = InstantContact(positions=np.array([[0.1, 0.2, 0.3]]), normals=np.array([[0.0, 0.0, 1.0]]),
                       distance=np.array([0.001]), value=np.array([0.75]), side="left",
                       face_id=np.array([7]), stamp_ns=3)
    cloud = instant_from_msg(instant_msg({"left": c}, 3))
    assert cloud["side"].tolist() == [0] and cloud["face_id"].tolist() == [7]
    np.testing.assert_allclose(cloud["value"], 0.75)
    angle = 0.3
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    T[:3, 3] = [0.1, -0.2, 0.3]
    np.testing.assert_allclose(poses_from_msg(poses_msg(T[None], 9)), T[None], atol=1e-12)
    with pytest.raises(BagError, match=r"poses must be \[K, 4, 4\]"):
        poses_msg(T, 9)


def test_output_clouds_have_pcl_names_and_aligned_fields(surfels):
    from dytact_core.contact import AccumulatedContact

    c = InstantContact(positions=np.zeros((3, 3)), normals=np.zeros((3, 3)), distance=np.zeros(3),
                       value=np.ones(3), side="right", face_id=np.arange(3), stamp_ns=0)
    verts, _ = canonical_hand("right")
    acc = AccumulatedContact("right", np.zeros(2), np.ones(len(verts)), np.ones(len(verts), dtype=np.int64), 1)
    msgs = {"hand surfels": surfel_msgs(surfels, 0)[0], "object surfels": surfel_msgs(surfels, 0)[1],
            "instant": instant_msg({"right": c}, 0), "accumulated": accumulated_msg({"right": acc}, {"right": verts}, 0),
            "mesh": hand_mesh_msg({"right": verts}, 0)}
    sizes = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}  # PointField datatype -> bytes
    for name, msg in msgs.items():
        names = [f.name for f in msg.fields]
        assert names[:3] == ["x", "y", "z"], name
        if "normal_x" in names:
            assert names[3:6] == ["normal_x", "normal_y", "normal_z"], name
        for f in msg.fields:
            assert f.offset % sizes[f.datatype] == 0, (name, f.name, f.offset)
        assert msg.point_step % 4 == 0, (name, msg.point_step)
        last = max(f.offset + sizes[f.datatype] * f.count for f in msg.fields)
        assert last <= msg.point_step and len(msg.data) == msg.point_step * msg.width, name
    # The instant cloud's order after the normals: value, distance, face id.
    assert [f.name for f in msgs["instant"].fields][6:9] == ["value", "distance", "face_id"]


def test_accumulated_checks_vertex_count():
    from dytact_core.contact import AccumulatedContact

    acc = AccumulatedContact("right", np.zeros(2), np.zeros(5), np.zeros(5, dtype=np.int64), 1)
    with pytest.raises(BagError, match=r"hand 'right' has 5 vertices"):
        accumulated_msg({"right": acc}, {"right": np.zeros((4, 3))}, 0)


def test_diagnostics_round_trip():
    msg = diagnostics_msg({"window": "1", "dropped_frames": "2"}, 5, "window 1")
    assert diagnostics_values(msg) == [{"window": "1", "dropped_frames": "2"}]


def test_contact_stage_rejects_bad_tau():
    with pytest.raises(ConfigError, match=r"tau must be positive, got 0"):
        ContactStage(tau=0)


# -- frames ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_capture():
    from dytact_core.synth import SynthConfig, generate_capture

    return generate_capture(SynthConfig(views=2, heldout_views=0, frames=5, width=32, height=32, seed=3))


def _bag(tmp_path, capture, skip=()):
    """The capture as a bag, minus the (topic, frame) messages in `skip`."""
    from dytact_nodes.bag.capture import write_capture

    full = tmp_path / "full.mcap"
    with BagWriter(full) as w:
        write_capture(w, capture)
    stamps = {int(s): j for j, s in enumerate(capture.stamps_ns)}
    out = tmp_path / "cut.mcap"
    with BagReader(full) as r, BagWriter(out) as w:
        for t, info in r.topics.items():
            w.add_topic(t, info.type_name, qos=info.qos)
        for m in r.messages():
            if (m.topic, stamps.get(m.log_time_ns)) not in skip:
                w.write_raw(m.topic, bytes(m.data), m.log_time_ns)
    return out


def _assemble(bag):
    with BagReader(bag) as r:
        inputs = Inputs.from_topics(r.topics)
        a = FrameAssembler(inputs)
        frames = []
        for m in r.messages(inputs.all_topics()):
            frames += a.add(m.topic, m.data)
        frames += a.finish()
    return a, frames


def test_assembler_rebuilds_the_frames(tmp_path, tiny_capture):
    a, frames = _assemble(_bag(tmp_path, tiny_capture))
    assert [f.stamp_ns for f, _ in frames] == [int(s) for s in tiny_capture.stamps_ns]
    for (f, mano), j in zip(frames, range(tiny_capture.num_frames)):
        for c in range(tiny_capture.num_cameras):
            np.testing.assert_array_equal(f.images[c], tiny_capture.frames[j].images[c])
        np.testing.assert_array_equal(mano["right"]["transl"], tiny_capture.hands["right"].transl[j])
    assert a.dropped_frames == 0 and a.waiting_for() == []
    for got, want in zip(a.cameras, tiny_capture.cameras):
        np.testing.assert_allclose(got.R, want.R, atol=1e-9)


@pytest.mark.parametrize("missing", [[1], [1, 2], [4], [0, 4]])
def test_assembler_counts_dropped_frames(tmp_path, tiny_capture, missing):
    skip = {(camera_topics("cam1")["image_raw"], j) for j in missing}
    a, frames = _assemble(_bag(tmp_path, tiny_capture, skip))
    kept = [int(s) for j, s in enumerate(tiny_capture.stamps_ns) if j not in missing]
    assert [f.stamp_ns for f, _ in frames] == kept
    assert a.dropped_frames == len(missing)
    assert a.dropped_messages > 0


def test_assembler_waits_for_calibration(tmp_path, tiny_capture):
    bag = _bag(tmp_path, tiny_capture, {(camera_topics("cam0")["extrinsics"], 0)})
    a, frames = _assemble(bag)
    assert frames == [] and a.waiting_for() == [camera_topics("cam0")["extrinsics"]]


def _messages_sequence_inputs_last(bag, inputs):
    """The bag's messages with every per-sequence input moved after all the frames (a late publisher)."""
    with BagReader(bag) as r:
        messages = [(m.topic, bytes(m.data)) for m in r.messages(inputs.all_topics())]
    late = set(inputs.sequence_topics())
    return [m for m in messages if m[0] not in late] + [m for m in messages if m[0] in late]


def test_assembler_holds_frames_until_calibration_arrives(tmp_path, tiny_capture):
    """camera_info, extrinsics and the object cloud after every image: no frame is lost."""
    bag = _bag(tmp_path, tiny_capture)
    with BagReader(bag) as r:
        inputs = Inputs.from_topics(r.topics)
    assert camera_topics("cam0")["camera_info"] in inputs.sequence_topics()
    assert camera_topics("cam0")["camera_info"] not in inputs.frame_topics()
    a = FrameAssembler(inputs)
    frames = []
    for topic, data in _messages_sequence_inputs_last(bag, inputs):
        got = a.add(topic, data)
        assert got == [] or a.missing_sequence_inputs() == []
        frames += got
    frames += a.finish()
    assert [f.stamp_ns for f, _ in frames] == [int(s) for s in tiny_capture.stamps_ns]
    assert a.dropped_frames == 0 and a.held_frames == 0


def test_assembler_buffer_is_bounded_and_says_what_frames_wait_for(tmp_path, tiny_capture):
    bag = _bag(tmp_path, tiny_capture)
    with BagReader(bag) as r:
        inputs = Inputs.from_topics(r.topics)
    warnings = []
    # No reorder buffer: it would hold the 5 frames back itself until the calibration had arrived.
    a = FrameAssembler(inputs, buffer_frames=2, reorder_frames=0, warn=warnings.append)
    frames = []
    for topic, data in _messages_sequence_inputs_last(bag, inputs):
        frames += a.add(topic, data)
    frames += a.finish()
    # 5 frames, 2 held: the 3 oldest were pushed out, each with a line naming the missing inputs.
    assert [f.stamp_ns for f, _ in frames] == [int(s) for s in tiny_capture.stamps_ns[3:]]
    assert a.dropped_frames == 3 and a.buffer_dropped == 3 and len(warnings) == 3
    assert warnings[0].startswith("frame buffer full (2 frames wait for /capture/cam0/camera_info, "
                                  "/capture/cam0/extrinsics, /capture/cam1/camera_info")
    assert "/object/init_cloud): dropped the frame at" in warnings[0] and "buffer_frames" in warnings[0]
    with pytest.raises(ConfigError, match=r"buffer_frames must be >= 1, got 0"):
        FrameAssembler(inputs, buffer_frames=0)


def _messages_in_frame_order(bag, order):
    """The bag's per-sequence inputs, then each frame's messages, whole frames in `order` (frame indices)."""
    with BagReader(bag) as r:
        inputs = Inputs.from_topics(r.topics)
        frame_topics = set(inputs.frame_topics())
        messages = [(m.topic, bytes(m.data), m.log_time_ns) for m in r.messages(inputs.all_topics())]
    stamps = sorted({t for topic, _, t in messages if topic in frame_topics})
    frames = {j: [(topic, data) for topic, data, t in messages if topic in frame_topics and t == stamps[j]]
              for j in range(len(stamps))}
    first = [(topic, data) for topic, data, _ in messages if topic not in frame_topics]
    return inputs, first + [m for j in order for m in frames[j]]


def _assemble_messages(inputs, messages, **kwargs):
    a = FrameAssembler(inputs, **kwargs)
    frames = []
    for topic, data in messages:
        frames += a.add(topic, data)
    frames += a.finish()
    return a, [f.stamp_ns for f, _ in frames]


def test_assembler_puts_out_of_order_frames_back_in_order(tmp_path, tiny_capture):
    """Frames published 0, 3, 1, 4, 2 all reach the fitter, in stamp order (the reorder buffer)."""
    inputs, messages = _messages_in_frame_order(_bag(tmp_path, tiny_capture), [0, 3, 1, 4, 2])
    a, stamps = _assemble_messages(inputs, messages)
    assert a.reorder_frames == 4
    assert stamps == [int(s) for s in tiny_capture.stamps_ns]
    assert a.dropped_frames == a.late_frames == a.dropped_messages == 0


def test_assembler_counts_and_names_frames_later_than_the_reorder_buffer(tmp_path, tiny_capture):
    """With room for 1 frame, frame 2 (after 3 and 4) is too late: dropped, counted, and said."""
    inputs, messages = _messages_in_frame_order(_bag(tmp_path, tiny_capture), [0, 3, 1, 4, 2])
    warnings = []
    a, stamps = _assemble_messages(inputs, messages, reorder_frames=1, warn=warnings.append)
    want = [int(s) for s in tiny_capture.stamps_ns]
    assert stamps == want[:2] + want[3:]
    assert a.dropped_frames == a.late_frames == 1 and a.sync.drops["late"] == len(inputs.frame_topics())
    assert len(warnings) == 1
    assert warnings[0].startswith(f"dropped the frame at {want[2]} ns: it completed after the frame at {want[3]} ns")
    assert "more than 1 frames late" in warnings[0] and "reorder_frames" in warnings[0]
    with pytest.raises(ConfigError, match=r"reorder_frames must be >= 0, got -1"):
        FrameAssembler(inputs, reorder_frames=-1)
    with pytest.raises(ConfigError, match=r"reorder_frames must be < queue_size \(64\) with epsilon_ns, got 64"):
        FrameAssembler(inputs, epsilon_ns=1000, reorder_frames=64)


def test_assembler_does_not_count_a_repeated_frame_as_lost(tmp_path, tiny_capture):
    """Frame 1 published again after frame 2: its messages are duplicates, no frame is lost."""
    inputs, messages = _messages_in_frame_order(_bag(tmp_path, tiny_capture), [0, 1, 2, 1, 3, 4])
    a, stamps = _assemble_messages(inputs, messages, reorder_frames=0)
    assert stamps == [int(s) for s in tiny_capture.stamps_ns]
    assert a.dropped_frames == a.late_frames == 0 and a.sync.drops["late"] == len(inputs.frame_topics())


def test_inputs_from_topics():
    topics = ["/capture/cam10/image_raw", "/capture/cam2/image_raw", "/capture/cam2/mask", mano_topic("left")]
    inputs = Inputs.from_topics(topics)
    assert inputs.cameras == ("cam2", "cam10") and inputs.sides == ("left",) and not inputs.masks
    assert Inputs.from_topics(topics, "on").masks
    with pytest.raises(ConfigError, match=r"masks must be auto\|on\|off, got 'yes'"):
        Inputs.from_topics(topics, "yes")
    with pytest.raises(ConfigError, match=r"no cameras"):
        FrameAssembler(Inputs((), ("left",), False))
    with pytest.raises(ConfigError, match=r"no tracked hand"):
        FrameAssembler(Inputs(("cam0",), (), False))


def test_streaming_fit_can_be_cancelled(tiny_capture):
    """What the fitting node calls on shutdown: the fit stops at the next slice of steps."""
    import threading

    from dytact_core.capture import MANO_FIELDS
    from dytact_core.errors import FitError
    from dytact_core.fit import preset
    from dytact_core.stream import StreamingFitter

    cap = tiny_capture
    fitter = StreamingFitter(cap.cameras, cap.object_points, cap.object_colors,
                             preset("tiny", iterations=10_000, window=2, threads=1))
    mano = [{s: {k: getattr(m, k)[j] for k in MANO_FIELDS} for s, m in cap.hands.items()} for j in range(2)]
    fitter.add_frame(cap.frames[0], mano[0])
    timer = threading.Timer(1.0, fitter.cancel)
    timer.start()
    with pytest.raises(FitError, match=r"fit of frames 0-1 cancelled"):
        fitter.add_frame(cap.frames[1], mano[1])
    timer.join()
    assert fitter.state.window_step < 10_000  # stopped long before the window was done


def test_streaming_fit_reports_progress_with_an_eta(tiny_capture):
    from dytact_core.capture import MANO_FIELDS
    from dytact_core.fit import preset
    from dytact_core.stream import StreamingFitter

    cap = tiny_capture
    seen = []
    fitter = StreamingFitter(cap.cameras, cap.object_points, cap.object_colors,
                             preset("tiny", iterations=10, log_every=5, window=2, threads=1), on_progress=seen.append)
    for j in range(2):
        fitter.add_frame(cap.frames[j], {s: {k: getattr(m, k)[j] for k in MANO_FIELDS} for s, m in cap.hands.items()})
    assert [(v["start"], v["stop"], v["step"], v["iterations"]) for v in seen] == [(0, 2, 5, 10), (0, 2, 10, 10)]
    first, last = seen
    assert first["eta_s"] > 0 and last["eta_s"] == 0 and 0 < first["seconds"] <= last["seconds"]
    assert np.isfinite(last["loss"]) and last["psnr"] > 0 and last["surfels"] == fitter.state.model.num_surfels()
    # What the fitting node logs and publishes on /diagnostics.
    from dytact_nodes.msg.outputs import is_progress, progress_msg, progress_text

    values = {**last, "window": 1}
    assert progress_text(values).startswith("window 1 (frames 0-1): step 10/10, loss ")
    msg = progress_msg(values, 7)
    assert is_progress(msg) and not is_progress(diagnostics_msg({"window": "1"}, 7, "w"))
    status = msg.status[0]
    assert status.name == "dytact/fit/progress" and {kv.key for kv in status.values} >= {"step", "eta_s", "psnr"}
    assert diagnostics_values(msg) == []  # the per-window reports stay apart


def test_format_seconds():
    from dytact_core.fit.progress import format_seconds

    assert [format_seconds(x) for x in (4.4, 65, 3725, float("nan"))] == ["4 s", "1 min 05 s", "1 h 02 min", "?"]


def test_the_recorder_knows_the_type_of_every_output_topic():
    from dytact_nodes.msg.outputs import OUTPUT_TOPICS
    from dytact_nodes.nodes.recorder import OUTPUT_TYPES

    assert "/dytact/hand/mesh" in OUTPUT_TOPICS
    assert set(OUTPUT_TOPICS) <= set(OUTPUT_TYPES)


def test_contact_stage_defaults_are_the_fit_config_readout():
    """A contact node started with its defaults reads contacts the way the library does."""
    from dytact_core.fit import FitConfig
    from dytact_nodes.nodes.contact import PARAMS
    from dytact_nodes.nodes.wiring import ARGUMENTS

    cfg, settings = FitConfig(), ContactStage().settings()
    node = {p.name: p.default for p in PARAMS}
    launch = {a.name: a.default for a in ARGUMENTS}
    for key in ("tau", "readout", "readout_extent", "readout_min_opacity", "hand_readout", "vertex_values",
                "readout_offset"):
        assert settings[key] == getattr(cfg, key) == node[key] == launch[key], key
