"""Capture format: exact save/load round trip, deterministic bytes, validation errors."""
from __future__ import annotations

import dataclasses
import json
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dytact_core.cameras import dome_rig, save_cameras
from dytact_core.capture import (
    Capture,
    Frame,
    GroundTruth,
    ManoSequence,
    load_capture,
    read_npz,
    read_ply,
    save_capture,
    write_npz,
    write_ply,
    write_png,
)
from dytact_core.errors import CaptureError, CaptureWarning

from folder_hash import tree_hash

T, C, W, H, V = 3, 2, 12, 10, 7


def _mano(side, rng, T=T):
    return ManoSequence(side, rng.normal(size=(T, 3)), rng.normal(size=(T, 45)), rng.normal(size=(T, 10)),
                        rng.normal(size=(T, 3)))


def make_capture(seed=0, with_gt=True) -> Capture:
    rng = np.random.default_rng(seed)
    cams = dome_rig(C, 0.5, width=W, height=H)
    frames = [Frame(stamp_ns=1_000_000_000 + 33_333_333 * t,
                    images=[rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(C)],
                    masks=[(rng.random((H, W)) > 0.5).astype(np.uint8) * 255 for _ in range(C)])
              for t in range(T)]
    gt = None
    if with_gt:
        held = dome_rig(1, 0.5, width=W, height=H, prefix="held", phase_deg=30)
        gt = GroundTruth(
            hand_vertices={"right": rng.normal(size=(T, V, 3))},
            hand_faces={"right": rng.integers(0, V, (5, 3))},
            object_vertices=rng.normal(size=(4, 3)),
            object_faces=np.array([[0, 1, 2], [0, 2, 3]]),
            object_poses=np.tile(np.eye(4), (T, 1, 1)),
            distance={"right": rng.random((T, V)) * 0.01},
            mano={"right": _mano("right", rng)},
            heldout_cameras=held,
            heldout_images=[[rng.integers(0, 256, (H, W, 3), dtype=np.uint8)] for _ in range(T)],
            heldout_masks=[[rng.integers(0, 2, (H, W), dtype=np.uint8) * 255] for _ in range(T)],
        )
    return Capture(
        cameras=cams, frames=frames, hands={"right": _mano("right", rng), "left": _mano("left", rng)},
        object_points=rng.normal(size=(20, 3)), object_colors=rng.integers(0, 256, (20, 3), dtype=np.uint8),
        gt=gt, meta={"scenario": "unit", "tau": 0.004},
    )


def _assert_same(a: Capture, b: Capture) -> None:
    assert a.camera_names == b.camera_names
    for ca, cb in zip(a.cameras, b.cameras):
        np.testing.assert_array_equal(ca.K, cb.K)
        np.testing.assert_array_equal(ca.R, cb.R)
        np.testing.assert_array_equal(ca.t, cb.t)
    np.testing.assert_array_equal(a.stamps_ns, b.stamps_ns)
    for fa, fb in zip(a.frames, b.frames):
        for x, y in zip(fa.images + fa.masks, fb.images + fb.masks):
            np.testing.assert_array_equal(x, y)
            assert x.dtype == y.dtype
    assert sorted(a.hands) == sorted(b.hands)
    for s in a.hands:
        for k in ("global_orient", "hand_pose", "betas", "transl"):
            np.testing.assert_array_equal(getattr(a.hands[s], k), getattr(b.hands[s], k))
    np.testing.assert_array_equal(a.object_points, b.object_points)
    np.testing.assert_array_equal(a.object_colors, b.object_colors)
    assert a.meta == b.meta
    ga, gb = a.gt, b.gt
    for k in ("object_vertices", "object_faces", "object_poses"):
        np.testing.assert_array_equal(getattr(ga, k), getattr(gb, k))
    for s in ga.hand_vertices:
        np.testing.assert_array_equal(ga.hand_vertices[s], gb.hand_vertices[s])
        np.testing.assert_array_equal(ga.hand_faces[s], gb.hand_faces[s])
        np.testing.assert_array_equal(ga.distance[s], gb.distance[s])
        np.testing.assert_array_equal(ga.mano[s].hand_pose, gb.mano[s].hand_pose)
    assert [c.name for c in ga.heldout_cameras] == [c.name for c in gb.heldout_cameras]
    for ia, ib in zip(ga.heldout_images, gb.heldout_images):
        np.testing.assert_array_equal(ia[0], ib[0])
    for ia, ib in zip(ga.heldout_masks, gb.heldout_masks):
        np.testing.assert_array_equal(ia[0], ib[0])
    assert ga.tau == gb.tau


def test_round_trip_is_exact(tmp_path):
    cap = make_capture()
    save_capture(cap, tmp_path / "c")
    back = load_capture(tmp_path / "c")
    _assert_same(cap, back)


def test_same_capture_gives_identical_bytes(tmp_path):
    save_capture(make_capture(), tmp_path / "a")
    save_capture(make_capture(), tmp_path / "b")
    assert tree_hash(tmp_path / "a") == tree_hash(tmp_path / "b")
    save_capture(make_capture(seed=1), tmp_path / "c")
    assert tree_hash(tmp_path / "a") != tree_hash(tmp_path / "c")


def test_gt_contact_is_derived_from_distance():
    gt = make_capture().gt
    d = gt.distance["right"]
    np.testing.assert_array_equal(gt.contact["right"], d < 0.004)
    # Slow reference for the accumulated contact value, one frame and vertex at a time.
    ref = np.zeros(V)
    for t in range(T):
        for v in range(V):
            ref[v] += 1 - min(d[t, v], 0.004) / 0.004
    np.testing.assert_allclose(gt.accumulated["right"], ref)
    np.testing.assert_array_equal(gt.contact_frames["right"], (d < 0.004).sum(0))


def test_helpers_for_fitters():
    cap = make_capture()
    assert cap.num_frames == T and cap.stamps_ns.dtype == np.int64
    arr = cap.images_array(1)
    assert arr.shape == (C, H, W, 3)
    np.testing.assert_array_equal(arr[1], cap.frames[1].images[1])
    assert cap.masks_array(0).shape == (C, H, W)
    sub = cap.subset(frames=[0, 2], cameras=["cam1"])
    assert sub.num_frames == 2 and sub.camera_names == ["cam1"]
    np.testing.assert_array_equal(sub.frames[1].images[0], cap.frames[2].images[1])
    np.testing.assert_array_equal(sub.hands["left"].transl, cap.hands["left"].transl[[0, 2]])
    np.testing.assert_array_equal(sub.gt.distance["right"], cap.gt.distance["right"][[0, 2]])
    sub.validate()
    with pytest.raises(CaptureError, match="field 'cameras' names unknown camera 'nope'"):
        cap.subset(cameras=["nope"])
    with pytest.raises(CaptureError, match="field 'frames' has index 9"):
        cap.subset(frames=[9])


def test_ply_reads_ascii_and_binary(tmp_path):
    pts = np.array([[0.1, -2.0, 3.5], [1e-3, 0.0, -7.25]])
    cols = np.array([[1, 2, 3], [250, 251, 252]], dtype=np.uint8)
    write_ply(tmp_path / "b.ply", pts, cols)
    p, c = read_ply(tmp_path / "b.ply")
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(c, cols)
    (tmp_path / "a.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n0.1 -2 3.5\n0.001 0 -7.25\n")
    p, c = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(p, pts, rtol=1e-6)
    assert c is None


def test_npz_is_readable_by_numpy(tmp_path):
    arrays = {"b": np.arange(5, dtype=np.int64), "a": np.eye(3, dtype=np.float32)}
    write_npz(tmp_path / "x.npz", arrays)
    with np.load(tmp_path / "x.npz") as data:
        assert sorted(data.files) == ["a", "b"]
        np.testing.assert_array_equal(data["a"], arrays["a"])
    assert read_npz(tmp_path / "x.npz")["b"].dtype == np.int64


# ---------------------------------------------------------------------------
# Validation: one test per error
# ---------------------------------------------------------------------------
def _saved(tmp_path) -> Path:
    return save_capture(make_capture(), tmp_path / "cap")


@pytest.mark.parametrize("rel", ["capture.json", "cameras.json", "mano.npz", "object_init.ply", "gt.npz",
                                 "images/cam1/000002.png", "masks/cam0/000000.png",
                                 "gt/heldout/held0/000001.png", "gt/heldout_cameras.json"])
def test_missing_file_is_named(tmp_path, rel):
    root = _saved(tmp_path)
    (root / rel).unlink()
    with pytest.raises(CaptureError, match=rel.replace(".", r"\.") + ".*(missing|does not exist)"):
        load_capture(root)


def test_missing_camera_folder_is_named(tmp_path):
    root = _saved(tmp_path)
    for p in (root / "images" / "cam0").iterdir():
        p.unlink()
    (root / "images" / "cam0").rmdir()
    with pytest.raises(CaptureError, match=r"images/cam0: folder is missing \(camera 'cam0'\)"):
        load_capture(root)


def test_image_size_disagreeing_with_calibration(tmp_path):
    root = _saved(tmp_path)
    write_png(root / "images" / "cam1" / "000001.png", np.zeros((H + 1, W, 3), dtype=np.uint8))
    with pytest.raises(CaptureError, match=rf"images/cam1/000001\.png: field 'image' has shape \({H + 1}, {W}, 3\)"
                                           rf".*camera 'cam1' in cameras.json is {W}x{H}"):
        load_capture(root)


def test_calibration_size_change_is_caught(tmp_path):
    root = _saved(tmp_path)
    cams = make_capture().cameras
    import dataclasses

    cams[0] = dataclasses.replace(cams[0], width=W * 2)
    save_cameras(cams, root / "cameras.json")
    with pytest.raises(CaptureError, match=rf"images/cam0/000000\.png: field 'image' has shape .*is {2 * W}x{H}"):
        load_capture(root)


def test_camera_count_differs_between_frames():
    cap = make_capture()
    cap.frames[2].images.pop()
    with pytest.raises(CaptureError, match=r"frame 2 has 1 camera images, expected 2"):
        cap.validate()


def test_mask_count_differs():
    cap = make_capture()
    cap.frames[1].masks = cap.frames[1].masks[:1]
    with pytest.raises(CaptureError, match=r"masks: frame 1 has 1 masks, expected 2"):
        cap.validate()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_mano_in_file(tmp_path, bad):
    root = _saved(tmp_path)
    arrays = read_npz(root / "mano.npz")
    arrays["left_hand_pose"][1, 7] = bad
    write_npz(root / "mano.npz", arrays)
    with pytest.raises(CaptureError, match=rf"mano\.npz: field 'left_hand_pose' has a non-finite value {bad} "
                                           r"at frame 1, index 7"):
        load_capture(root)


def test_non_finite_object_points():
    cap = make_capture()
    cap.object_points[3, 1] = np.nan
    with pytest.raises(CaptureError, match=r"object_init\.ply: field 'points' has a non-finite value nan at point 3"):
        cap.validate()


def test_non_finite_ground_truth():
    cap = make_capture()
    cap.gt.distance["right"][0, 0] = np.inf
    with pytest.raises(CaptureError, match=r"gt\.npz: field 'right_distance' has non-finite values"):
        cap.validate()


def test_mano_shape_mismatch():
    cap = make_capture()
    cap.hands["right"].betas = cap.hands["right"].betas[:, :5]
    with pytest.raises(CaptureError, match=r"field 'right_betas' has shape \(3, 5\), expected \(3, 10\)"):
        cap.validate()


@pytest.mark.parametrize("stamps", [[5, 5, 9], [5, 9, 7]])
def test_stamps_must_increase(tmp_path, stamps):
    root = _saved(tmp_path)
    header = json.loads((root / "capture.json").read_text())
    header["stamps_ns"] = stamps
    (root / "capture.json").write_text(json.dumps(header))
    with pytest.raises(CaptureError, match=r"capture\.json: field 'stamps_ns' does not increase at frame"):
        load_capture(root)


def test_non_integer_stamp():
    cap = make_capture()
    cap.frames[0].stamp_ns = 1.5
    with pytest.raises(CaptureError, match=r"field 'stamps_ns' has non-integer value 1\.5 at frame 0"):
        cap.validate()


def test_negative_stamp():
    cap = make_capture()
    cap.frames[0].stamp_ns = -5
    with pytest.raises(CaptureError, match=r"field 'stamps_ns' has negative value -5 at frame 0"):
        cap.validate()


@pytest.mark.parametrize("key,value,match", [
    ("stamps_ns", "123", r"field 'stamps_ns' is '123', expected a list of integer nanoseconds >= 0"),
    ("stamps_ns", [-1, 5, 9], r"field 'stamps_ns' is '\[-1, 5, 9\]', expected a list of integer nanoseconds"),
    ("hands", "right", r"field 'hands' is 'right', expected a list of sides from \['left', 'right'\]"),
    ("num_frames", "3", r"field 'num_frames' is '3', expected an integer >= 0"),
    ("camera_names", [1, 2], r"field 'camera_names' is '\[1, 2\]', expected a list of names"),
    ("has_masks", "yes", r"field 'has_masks' is 'yes', expected true or false"),
    ("meta", [], r"field 'meta' is '\[\]', expected an object"),
])
def test_header_fields_of_the_wrong_form(tmp_path, key, value, match):
    root = _saved(tmp_path)
    header = json.loads((root / "capture.json").read_text())
    header[key] = value
    (root / "capture.json").write_text(json.dumps(header))
    with pytest.raises(CaptureError, match=r"capture\.json: " + match):
        load_capture(root)


def test_camera_entry_that_is_not_an_object(tmp_path):
    root = _saved(tmp_path)
    data = json.loads((root / "cameras.json").read_text())
    data["cameras"][1] = 7
    (root / "cameras.json").write_text(json.dumps(data))
    with pytest.raises(CaptureError, match=r"cameras\.json: cameras\[1\]: camera entry must be an object, got '7'"):
        load_capture(root)


@pytest.mark.parametrize("header,match", [
    ("element vertex abc", r"header line 'element vertex abc': the vertex count must be an integer >= 0"),
    ("element vertex -2", r"header line 'element vertex -2': the vertex count must be an integer"),
    ("element vertex 1\nproperty float", r"header line 'property float': expected 'property TYPE NAME'"),
])
def test_ply_header_damage(tmp_path, header, match):
    (tmp_path / "o.ply").write_text(f"ply\nformat ascii 1.0\n{header}\nproperty float x\nend_header\n0\n")
    with pytest.raises(CaptureError, match=r"o\.ply: " + match):
        read_ply(tmp_path / "o.ply")


@pytest.mark.parametrize("tau", [np.array([0.004, 0.005]), np.array(np.nan), np.array("x")])
def test_ground_truth_tau_must_be_one_number(tmp_path, tau):
    root = _saved(tmp_path)
    arrays = read_npz(root / "gt.npz")
    arrays["tau"] = tau
    write_npz(root / "gt.npz", arrays)
    with pytest.raises(CaptureError, match=r"gt\.npz: field 'tau' must be one finite number"):
        load_capture(root)


@pytest.mark.parametrize("rel", ["mano.npz", "images/cam0/000000.png"])
def test_empty_and_truncated_files(tmp_path, rel):
    root = _saved(tmp_path)
    data = (root / rel).read_bytes()
    for cut in (b"", data[:len(data) // 2]):
        (root / rel).write_bytes(cut)
        with pytest.raises(CaptureError, match=re.escape(rel) + r": not a readable"):
            load_capture(root)


def test_npz_with_an_unknown_compression_method(tmp_path):
    root = _saved(tmp_path)
    data = bytearray((root / "mano.npz").read_bytes())
    entry = data.rfind(b"PK\x01\x02")  # the last central-directory entry; its method is at +10
    data[entry + 10] = 99
    (root / "mano.npz").write_bytes(bytes(data))
    with pytest.raises(CaptureError, match=r"mano\.npz: not a readable npz file \(NotImplementedError"):
        load_capture(root)


def test_unknown_version(tmp_path):
    root = _saved(tmp_path)
    header = json.loads((root / "capture.json").read_text())
    header["version"] = 99
    (root / "capture.json").write_text(json.dumps(header))
    with pytest.raises(CaptureError, match=r"capture\.json: field 'version' is 99; this reader knows version 1"):
        load_capture(root)


def test_unknown_format_and_bad_json(tmp_path):
    root = _saved(tmp_path)
    header = json.loads((root / "capture.json").read_text())
    header["format"] = "other"
    (root / "capture.json").write_text(json.dumps(header))
    with pytest.raises(CaptureError, match=r"field 'format' is 'other', expected 'dytact-capture'"):
        load_capture(root)
    (root / "capture.json").write_text("{oops")
    with pytest.raises(CaptureError, match=r"capture\.json: not valid JSON"):
        load_capture(root)


def test_stamp_count_disagrees_with_frames(tmp_path):
    root = _saved(tmp_path)
    header = json.loads((root / "capture.json").read_text())
    header["stamps_ns"] = header["stamps_ns"][:2]
    (root / "capture.json").write_text(json.dumps(header))
    with pytest.raises(CaptureError, match=r"field 'stamps_ns' has 2 entries, field 'num_frames' is 3"):
        load_capture(root)


def test_camera_names_disagree(tmp_path):
    root = _saved(tmp_path)
    header = json.loads((root / "capture.json").read_text())
    header["camera_names"] = ["x", "y"]
    (root / "capture.json").write_text(json.dumps(header))
    with pytest.raises(CaptureError, match=r"field 'camera_names' is \['x', 'y'\], but cameras.json has"):
        load_capture(root)


@pytest.mark.parametrize("name", ["../../other/images/cam0", "..", ".", "", "/etc", "a\\b", "sub/cam0"])
@pytest.mark.parametrize("which", ["cameras.json", "gt/heldout_cameras.json"])
def test_camera_names_that_would_leave_the_capture_are_refused(tmp_path, name, which):
    root = _saved(tmp_path)
    # A real folder the escaping name would reach, so a missing check shows as a successful read.
    outside = tmp_path / "other" / "images" / "cam0"
    outside.mkdir(parents=True)
    data = json.loads((root / which).read_text())
    data["cameras"][0]["name"] = name
    (root / which).write_text(json.dumps(data))
    if which == "cameras.json":
        header = json.loads((root / "capture.json").read_text())
        header["camera_names"][0] = name
        (root / "capture.json").write_text(json.dumps(header))
    with pytest.raises(CaptureError, match=rf"{which}: field 'cameras\[0\]\.name' is {re.escape(repr(name))}, "
                                           r"expected a plain name"):
        load_capture(root)


def test_in_memory_camera_name_with_a_separator_is_refused(tmp_path):
    cap = make_capture()
    cap.cameras[1] = dataclasses.replace(cap.cameras[1], name="../cam1")
    with pytest.raises(CaptureError, match=r"cameras.json: field 'cameras\[1\]\.name' is '\.\./cam1'"):
        save_capture(cap, tmp_path / "cap")
    assert not (tmp_path / "cap").exists()


def test_bad_calibration_becomes_capture_error(tmp_path):
    root = _saved(tmp_path)
    data = json.loads((root / "cameras.json").read_text())
    data["cameras"][0]["K"][0][0] = -5.0
    (root / "cameras.json").write_text(json.dumps(data))
    with pytest.raises(CaptureError, match=r"cameras\.json: cameras\[0\].*non-positive focal length"):
        load_capture(root)


def test_unreadable_files(tmp_path):
    root = _saved(tmp_path)
    (root / "images" / "cam0" / "000000.png").write_bytes(b"not a png")
    with pytest.raises(CaptureError, match=r"images/cam0/000000\.png: not a readable PNG image"):
        load_capture(root)
    root = save_capture(make_capture(), tmp_path / "c2")
    (root / "mano.npz").write_bytes(b"junk")
    with pytest.raises(CaptureError, match=r"mano\.npz: not a readable npz file"):
        load_capture(root)
    (tmp_path / "x.ply").write_bytes(b"junk")
    with pytest.raises(CaptureError, match=r"x\.ply: not a PLY file"):
        read_ply(tmp_path / "x.ply")


def test_missing_mano_field(tmp_path):
    root = _saved(tmp_path)
    arrays = read_npz(root / "mano.npz")
    del arrays["right_transl"]
    write_npz(root / "mano.npz", arrays)
    with pytest.raises(CaptureError, match=r"mano\.npz: field 'right_transl' is missing"):
        load_capture(root)


def test_truncated_ply(tmp_path):
    root = _saved(tmp_path)
    raw = (root / "object_init.ply").read_bytes()
    (root / "object_init.ply").write_bytes(raw[:-10])
    with pytest.raises(CaptureError, match=r"object_init\.ply: field 'vertex' is truncated: 20 vertices declared"):
        load_capture(root)


def test_missing_folder_and_empty_parts(tmp_path):
    with pytest.raises(CaptureError, match=r"nowhere: capture folder does not exist"):
        load_capture(tmp_path / "nowhere")
    cap = make_capture()
    cap.hands = {}
    with pytest.raises(CaptureError, match=r"mano\.npz: field 'hands' is empty"):
        cap.validate()
    cap = make_capture()
    cap.frames = []
    with pytest.raises(CaptureError, match=r"field 'num_frames' is 0"):
        cap.validate()


def test_wrong_image_dtype_and_unserializable_meta():
    cap = make_capture()
    cap.frames[0].images[0] = cap.frames[0].images[0].astype(np.float32)
    with pytest.raises(CaptureError, match=r"images/cam0/000000\.png: field 'image' must be uint8, got float32"):
        cap.validate()
    cap = make_capture()
    cap.meta["x"] = object()
    with pytest.raises(CaptureError, match=r"field 'meta' is not JSON-serializable"):
        cap.validate()


def test_images_array_needs_equal_sizes():
    import dataclasses

    cap = make_capture(with_gt=False)
    cap.cameras[1] = dataclasses.replace(cap.cameras[1], width=W + 2)
    with pytest.raises(CaptureError, match=r"frame 0 cannot be stacked, camera sizes differ"):
        cap.images_array(0)
    cap = make_capture(with_gt=False)
    for f in cap.frames:
        f.masks = None
    with pytest.raises(CaptureError, match=r"field 'masks' of frame 0 is None"):
        cap.masks_array(0)


# ---------------------------------------------------------------------------
# Fuzz: a mutated capture folder gives a CaptureError or a valid capture, never another exception
# ---------------------------------------------------------------------------
_JSON_FILES = ("capture.json", "cameras.json", "gt/heldout_cameras.json")
_JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() | st.text(max_size=8),
                     lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                                  max_size=3), max_leaves=6)


def _json_paths(node, prefix=()):
    """Every (key/index path) into a JSON document, the root included."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _json_paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _json_paths(v, prefix + (i,))


def _mutate(root: Path, files: list[str], mutation: tuple) -> None:
    kind, which, where, value, byte = mutation
    if kind == "json":
        path = root / _JSON_FILES[which % len(_JSON_FILES)]
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError):  # already deleted or broken by an earlier mutation
            return
        paths = list(_json_paths(doc))
        target = paths[int(where * (len(paths) - 1))]
        if not target:
            doc = value
        else:
            node = doc
            for k in target[:-1]:
                node = node[k]
            node[target[-1]] = value
        path.write_text(json.dumps(doc))
        return
    path = root / files[which % len(files)]
    if not path.exists():
        return
    data = bytearray(path.read_bytes())
    if kind == "delete":
        path.unlink()
    elif kind == "truncate":
        path.write_bytes(bytes(data[:int(where * len(data))]))
    elif data:  # overwrite one byte
        data[min(int(where * len(data)), len(data) - 1)] = byte
        path.write_bytes(bytes(data))


_MUTATION = st.tuples(st.sampled_from(["json", "json", "delete", "truncate", "byte", "byte"]),
                      st.integers(0, 10**6), st.floats(0, 1), _JSON, st.integers(0, 255))


@pytest.fixture(scope="module")
def fuzz_source(tmp_path_factory) -> Path:
    return save_capture(make_capture(), tmp_path_factory.mktemp("fuzz") / "cap")


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutations=st.lists(_MUTATION, min_size=1, max_size=3))
def test_fuzzed_capture_folders_give_capture_errors_only(fuzz_source, tmp_path, mutations):
    root = tmp_path / "cap"
    if root.exists():
        shutil.rmtree(root)
    shutil.copytree(fuzz_source, root)
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    for m in mutations:
        _mutate(root, files, m)
    try:
        load_capture(root)
    except CaptureError:
        pass


def _write_raw_png(path: Path, pixels: np.ndarray) -> None:
    """Pixels as cv2 takes them (BGR, BGRA, grey; uint8 or uint16), written as a PNG."""
    import cv2

    ok, buf = cv2.imencode(".png", pixels)
    assert ok
    path.write_bytes(buf.tobytes())


@pytest.mark.parametrize("form, converted", [
    ("grey", r"grey copied to R, G and B"),
    ("grey16", r"16-bit values scaled to 8 bits; grey copied to R, G and B"),
    ("rgb16", r"16-bit values scaled to 8 bits\)"),
    ("rgba", r"alpha channel dropped\)"),
    ("rgba16", r"16-bit values scaled to 8 bits; alpha channel dropped\)"),
])
def test_other_png_forms_are_converted_with_a_warning(tmp_path, form, converted):
    root = _saved(tmp_path)
    want = make_capture().frames[1].images[0]  # RGB uint8
    bgr = want[..., ::-1]
    grey = want[..., 0]
    pixels = {
        "grey": grey, "grey16": grey.astype(np.uint16) * 257, "rgb16": bgr.astype(np.uint16) * 257,
        "rgba": np.dstack([bgr, np.full((H, W), 7, np.uint8)]),
        "rgba16": np.dstack([bgr, np.full((H, W), 7, np.uint8)]).astype(np.uint16) * 257,
    }[form]
    _write_raw_png(root / "images" / "cam0" / "000001.png", pixels)
    with pytest.warns(CaptureWarning, match=r"images/cam0/000001\.png: image converted on load \(" + converted):
        capture = load_capture(root)
    got = capture.frames[1].images[0]
    assert got.dtype == np.uint8 and got.shape == (H, W, 3)
    np.testing.assert_array_equal(got, np.repeat(grey[..., None], 3, axis=2) if form.startswith("grey") else want)


@pytest.mark.parametrize("form, converted", [
    ("colour", r"colour converted to grey\)"),
    ("grey16", r"16-bit values scaled to 8 bits\)"),
    ("rgba", r"alpha channel dropped; colour converted to grey\)"),
])
def test_other_mask_forms_are_converted_with_a_warning(tmp_path, form, converted):
    root = _saved(tmp_path)
    want = make_capture().frames[0].masks[1]  # 0 / 255
    pixels = {"colour": np.dstack([want] * 3), "grey16": want.astype(np.uint16) * 257,
              "rgba": np.dstack([want] * 3 + [np.zeros_like(want)])}[form]
    _write_raw_png(root / "masks" / "cam1" / "000000.png", pixels)
    with pytest.warns(CaptureWarning, match=r"masks/cam1/000000\.png: mask converted on load \(" + converted):
        capture = load_capture(root)
    np.testing.assert_array_equal(capture.frames[0].masks[1], want)


def test_capture_in_its_own_png_forms_loads_without_warnings(tmp_path):
    root = _saved(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CaptureWarning)
        capture = load_capture(root)
    assert capture.frames[0].images[0].shape == (H, W, 3)
