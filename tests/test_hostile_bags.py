"""Hostile bags (issue 29, "should fix"): topics that would be passed over, or read as the wrong type,
are refused with a BagError naming the topic, by `bag to-capture` and `process` alike."""
from __future__ import annotations

import logging

import pytest

from dytact_core.errors import BagError
from dytact_core.fit import preset
from dytact_nodes.bag.capture import bag_to_capture_dir, check_contract_topics
from dytact_nodes.stages.process import process

from test_bag_capture import keep, rewrite, source  # noqa: F401  (source is a fixture)


def _renamed(old: str, new: str):
    def edit(topic, msg, stamp):
        return [(topic.replace(old, new), msg, stamp)]
    return edit


@pytest.mark.parametrize("old, new, match", [
    ("/capture/cam1/", "/capture/../../evil/",
     r"topic '/capture/\.\./\.\./evil/image_raw' does not name one camera: expected /capture/<cam>/image_raw"),
    ("/capture/cam1/camera_info", "/capture/cam1/extra/camera_info",
     r"topic '/capture/cam1/extra/camera_info' does not name one camera: expected /capture/<cam>/camera_info"),
    ("/hand/right/", "/hand/../right/",
     r"topic '/hand/\.\./right/mano' does not name a hand: expected /hand/left/mano or /hand/right/mano"),
])
def test_topics_that_would_be_passed_over_are_refused(tmp_path, source, old, new, match):
    bag = rewrite(source[1], tmp_path / "evil.mcap", _renamed(old, new))
    with pytest.raises(BagError, match=rf"evil\.mcap: {match}"):
        bag_to_capture_dir(bag, tmp_path / "out")
    with pytest.raises(BagError, match=rf"evil\.mcap: {match}"):
        process(bag, tmp_path / "out.mcap", preset("tiny", iterations=1, window=3, threads=1), log=lambda s: None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evil.mcap"]


def test_process_refuses_image_topics_of_another_type_as_to_capture_does(tmp_path, source):
    from std_msgs.msg import String

    def edit(topic, msg, stamp):
        return [(topic, String(data="not an image") if topic == "/capture/cam0/image_raw" else msg, stamp)]

    bag = rewrite(source[1], tmp_path / "strings.mcap", edit)
    match = r"strings\.mcap: topic '/capture/cam0/image_raw' has type 'std_msgs/msg/String', expected " \
            r"'sensor_msgs/msg/Image'"
    with pytest.raises(BagError, match=match):
        bag_to_capture_dir(bag, tmp_path / "out")
    lines = []
    with pytest.raises(BagError, match=match):
        process(bag, tmp_path / "out.mcap", preset("tiny", iterations=1, window=3, threads=1), log=lines.append)
    assert lines == []  # refused before the run began
    assert not (tmp_path / "out.mcap").exists()


def test_a_camera_missing_from_the_topics_is_logged(tmp_path, source, caplog):
    bag = rewrite(source[1], tmp_path / "two.mcap", lambda t, m, s: [] if "/cam1/" in t else [(t, m, s)])
    with caplog.at_level(logging.WARNING, logger="dytact_nodes.bag.capture"):
        result = bag_to_capture_dir(bag, tmp_path / "out")
    assert result.capture.camera_names == ["cam0"]
    assert "metadata 'dytact/capture' names cameras ['cam0', 'cam1'], the topics have ['cam0']" in caplog.text


class _Info:
    def __init__(self, type_name: str) -> None:
        self.type_name = type_name


def test_unrelated_topics_pass_the_check():
    topics = {"/capture/cam0/image_raw": _Info("sensor_msgs/msg/Image"),
              "/capture/cam0/image_raw/compressed": _Info("sensor_msgs/msg/CompressedImage"),
              "/evil/../image_raw": _Info("std_msgs/msg/String"), "/chatter": _Info("std_msgs/msg/String")}
    check_contract_topics(topics, "b.mcap")
    topics["/object/init_cloud"] = _Info("std_msgs/msg/String")
    with pytest.raises(BagError, match=r"b\.mcap: topic '/object/init_cloud' has type 'std_msgs/msg/String'"):
        check_contract_topics(topics, "b.mcap")
