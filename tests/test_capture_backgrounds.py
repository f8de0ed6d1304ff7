"""Background plates (Capture.backgrounds): validation, the capture folder and the bag round trip."""
from __future__ import annotations

import numpy as np
import pytest

from dytact_core.capture import load_capture, save_capture
from dytact_core.errors import BagError, CaptureError
from dytact_nodes.bag.capture import bag_to_capture_dir, capture_dir_to_bag
from dytact_nodes.bag.mcap import BagReader, BagWriter
from dytact_nodes.msg.convert import image_to_msg

from test_bag_support import files_of, make_capture


def with_plates(seed: int = 0, **kwargs):
    cap = make_capture(seed=seed, **kwargs)
    rng = np.random.default_rng(100 + seed)
    cap.backgrounds = [rng.integers(0, 256, (c.height, c.width, 3), dtype=np.uint8) for c in cap.cameras]
    return cap


def test_plates_round_trip_through_the_folder(tmp_path):
    cap = with_plates()
    save_capture(cap, tmp_path / "c")
    assert sorted(p.name for p in (tmp_path / "c" / "backgrounds").iterdir()) == ["cam0.png", "cam1.png"]
    back = load_capture(tmp_path / "c")
    assert len(back.backgrounds) == 2
    for a, b in zip(cap.backgrounds, back.backgrounds):
        assert b.dtype == np.uint8
        np.testing.assert_array_equal(a, b)
    # A subset keeps the plates of the cameras it keeps, in its order.
    sub = back.subset(cameras=["cam1"])
    np.testing.assert_array_equal(sub.backgrounds[0], cap.backgrounds[1])


def test_a_capture_without_plates_writes_no_folder(tmp_path):
    save_capture(make_capture(), tmp_path / "c")
    assert not (tmp_path / "c" / "backgrounds").exists()
    assert load_capture(tmp_path / "c").backgrounds is None


def test_plates_round_trip_through_a_bag(tmp_path):
    src = save_capture(with_plates(seed=3, T=4), tmp_path / "src")
    bag = capture_dir_to_bag(src, tmp_path / "c.mcap", chunk_size=10_000)
    with BagReader(bag) as reader:
        info = reader.topics["/capture/cam1/background"]
        assert info.type_name == "sensor_msgs/msg/Image" and info.count == 1
        assert "transient_local" in info.qos
        (m,) = list(reader.decoded(["/capture/cam1/background"]))
        assert m.msg.encoding == "rgb8" and m.msg.header.frame_id == "cam1_optical_frame"
    bag_to_capture_dir(bag, tmp_path / "back")
    assert files_of(src) == files_of(tmp_path / "back")
    back = load_capture(tmp_path / "back")
    np.testing.assert_array_equal(back.backgrounds[1], load_capture(src).backgrounds[1])


def test_a_bag_without_plates_gives_none(tmp_path):
    src = save_capture(make_capture(), tmp_path / "src")
    bag = capture_dir_to_bag(src, tmp_path / "c.mcap")
    with BagReader(bag) as reader:
        assert not any(t.endswith("/background") for t in reader.topics)
    assert bag_to_capture_dir(bag, tmp_path / "back").capture.backgrounds is None


def _rewrite_plates(src, dst, keep: set[str], plate_size=None):
    """Copy a bag, keeping the background topics of the cameras in `keep` (resized to `plate_size`)."""
    with BagReader(src) as reader, BagWriter(dst) as writer:
        for m in reader.messages():
            if m.topic == "/tf_static":
                continue
            cam = m.topic.split("/")[2] if m.topic.startswith("/capture/") else None
            if m.topic.endswith("/background"):
                if cam not in keep:
                    continue
                if plate_size is not None:
                    w, h = plate_size
                    writer.write(m.topic, image_to_msg(np.zeros((h, w, 3), np.uint8), m.log_time_ns,
                                                       f"{cam}_optical_frame"), m.log_time_ns)
                    continue
            writer.write(m.topic, reader.decode(m), m.log_time_ns)
        for name, meta in reader.metadata().items():
            if name != "rosbag2":
                writer.add_metadata(name, meta)
    return dst


def test_a_bag_with_plates_for_some_cameras_is_refused(tmp_path):
    src = save_capture(with_plates(), tmp_path / "src")
    bag = capture_dir_to_bag(src, tmp_path / "c.mcap")
    broken = _rewrite_plates(bag, tmp_path / "broken.mcap", keep={"cam0"})
    with pytest.raises(BagError, match=r"\['cam1'\] have no '/capture/cam1/background'"):
        bag_to_capture_dir(broken, tmp_path / "back")


def test_a_plate_of_the_wrong_size_in_a_bag_is_refused(tmp_path):
    src = save_capture(with_plates(), tmp_path / "src")
    bag = capture_dir_to_bag(src, tmp_path / "c.mcap")
    broken = _rewrite_plates(bag, tmp_path / "broken.mcap", keep={"cam0", "cam1"}, plate_size=(8, 8))
    with pytest.raises(BagError, match=r"field 'backgrounds' of camera 'cam0' has shape \(8, 8, 3\)"):
        bag_to_capture_dir(broken, tmp_path / "back")


def test_plate_count_shape_and_dtype_are_checked():
    cap = with_plates()
    cap.backgrounds = cap.backgrounds[:1]
    with pytest.raises(CaptureError, match=r"field 'backgrounds' has 1 images, expected 2 .*'cam0', 'cam1'"):
        cap.validate()
    cap = with_plates()
    cap.backgrounds[1] = cap.backgrounds[1][:, :, 0]
    with pytest.raises(CaptureError, match=r"backgrounds/cam1.png: field 'backgrounds' of camera 'cam1' has shape "
                                           r"\(16, 24\), expected \(16, 24, 3\)"):
        cap.validate()
    cap = with_plates()
    cap.backgrounds[0] = cap.backgrounds[0].astype(np.float32)
    with pytest.raises(CaptureError, match="field 'backgrounds' of camera 'cam0' must be uint8 RGB, got float32"):
        cap.validate()
    cap = with_plates()
    cap.backgrounds = cap.backgrounds[0]
    with pytest.raises(CaptureError, match="field 'backgrounds' must be a list of one .* per camera, got ndarray"):
        cap.validate()


def test_a_missing_plate_in_the_folder_is_named(tmp_path):
    root = save_capture(with_plates(), tmp_path / "c")
    (root / "backgrounds" / "cam1.png").unlink()
    with pytest.raises(CaptureError, match=r"backgrounds/cam1.png: file is missing"):
        load_capture(root)
