"""Which contract inputs a stream has: camera and hand topics, masks and background plates or not, and their
message types."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

from dytact_core.errors import BagError, ConfigError

from ..bag.capture import (IMAGE_TOPIC, INIT_CLOUD, MANO_TOPIC, camera_topics, check_contract_topics, contract_type,
                           mano_topic, natural_key)
from ..bag.mcap import BagReader


@dataclass(frozen=True)
class Inputs:
    """Which contract inputs a stream has: camera names (in order), hand sides, masks or not, and
    background plates (the latched ``/capture/<cam>/background``) or not."""

    cameras: tuple[str, ...]
    sides: tuple[str, ...]
    masks: bool
    backgrounds: bool = False

    @classmethod
    def from_topics(cls, topics: Iterable[str], masks: str = "auto", backgrounds: str = "auto") -> "Inputs":
        """Discover the inputs from topic names; `masks` and `backgrounds` are each "auto" (use them if
        every camera has the topic), "on" or "off"."""
        topics = set(topics)
        cams = tuple(sorted((m.group(1) for t in topics if (m := IMAGE_TOPIC.match(t))), key=natural_key))
        sides = tuple(sorted(m.group(1) for t in topics if (m := MANO_TOPIC.match(t))))
        return cls(cams, sides, uses(masks, "mask", cams, topics, "masks"),
                   uses(backgrounds, "background", cams, topics, "backgrounds"))

    def frame_topics(self) -> list[str]:
        """The per-frame topics that one synchronized frame needs."""
        kinds = ("image_raw", "mask") if self.masks else ("image_raw",)
        return [camera_topics(c)[k] for c in self.cameras for k in kinds] + [mano_topic(s) for s in self.sides]

    def sequence_topics(self) -> list[str]:
        """The per-sequence inputs: each camera's calibration and extrinsics (and background plate, with
        `backgrounds`), the object cloud. One message of each is enough (a bag repeats ``camera_info``
        with every frame; the first counts)."""
        kinds = ("camera_info", "extrinsics", "background") if self.backgrounds else ("camera_info", "extrinsics")
        return [camera_topics(c)[k] for c in self.cameras for k in kinds] + [INIT_CLOUD]

    def all_topics(self) -> list[str]:
        return self.frame_topics() + self.sequence_topics()


def uses(choice: str, kind: str, cameras: Iterable[str], topics: set[str], name: str) -> bool:
    """Whether an optional per-camera input (`kind`: ``mask``, ``background``) is used: `choice` "on",
    or "auto" and every one of `cameras` has the topic; `name` is the setting, for the error."""
    if choice not in ("auto", "on", "off"):
        raise ConfigError(f"inputs: {name} must be auto|on|off, got {choice!r}")
    cameras = list(cameras)
    return choice == "on" or (choice == "auto" and bool(cameras)
                              and all(camera_topics(c)[kind] in topics for c in cameras))


# The contract's message type of an input topic: the one table, in ..bag.capture.
input_type = contract_type


def bag_inputs(reader: BagReader, masks: str = "auto", backgrounds: str = "auto") -> Inputs:
    """The contract inputs present in a bag, or a BagError naming what is missing or breaks the contract
    (:func:`~dytact_nodes.bag.capture.check_contract_topics`, as ``bag to-capture`` checks). Background
    plates are used when the bag has them (a plate for every camera or none, as ``bag to-capture`` reads)."""
    check_contract_topics(reader.topics, str(reader.path))
    inputs = Inputs.from_topics(reader.topics, masks, backgrounds)
    if not inputs.cameras:
        raise BagError(f"{reader.path}: no /capture/<cam>/image_raw topics (have {sorted(reader.topics)})")
    with_plate = [c for c in inputs.cameras if camera_topics(c)["background"] in reader.topics]
    if with_plate and len(with_plate) != len(inputs.cameras):
        missing = [c for c in inputs.cameras if c not in with_plate]
        raise BagError(f"{reader.path}: cameras {with_plate} have a background plate topic, but {missing} have no "
                       f"{camera_topics(missing[0])['background']!r} (a capture has a plate for every camera or none)")
    if not inputs.sides:
        raise BagError(f"{reader.path}: no /hand/<side>/mano topics (have {sorted(reader.topics)})")
    missing = [t for t in inputs.all_topics() if t not in reader.topics]
    if missing:
        raise BagError(f"{reader.path}: missing input topic(s) {missing}")
    return inputs
