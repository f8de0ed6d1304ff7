"""Which contract inputs a stream has: camera and hand topics, masks or not, and their message types."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

from dytact_core.errors import BagError, ConfigError

from ..bag.capture import (IMAGE_TOPIC, INIT_CLOUD, MANO_TOPIC, camera_topics, check_contract_topics, contract_type,
                           mano_topic, natural_key)
from ..bag.mcap import BagReader


@dataclass(frozen=True)
class Inputs:
    """Which contract inputs a stream has: camera names (in order), hand sides, masks or not."""

    cameras: tuple[str, ...]
    sides: tuple[str, ...]
    masks: bool

    @classmethod
    def from_topics(cls, topics: Iterable[str], masks: str = "auto") -> "Inputs":
        """Discover the inputs from topic names; `masks` is "auto" (use them if every camera has one), "on", "off"."""
        topics = set(topics)
        cams = tuple(sorted((m.group(1) for t in topics if (m := IMAGE_TOPIC.match(t))), key=natural_key))
        sides = tuple(sorted(m.group(1) for t in topics if (m := MANO_TOPIC.match(t))))
        if masks not in ("auto", "on", "off"):
            raise ConfigError(f"inputs: masks must be auto|on|off, got {masks!r}")
        use = masks == "on" or (masks == "auto" and bool(cams) and all(camera_topics(c)["mask"] in topics
                                                                          for c in cams))
        return cls(cams, sides, use)

    def frame_topics(self) -> list[str]:
        """The per-frame topics that one synchronized frame needs."""
        kinds = ("image_raw", "mask") if self.masks else ("image_raw",)
        return [camera_topics(c)[k] for c in self.cameras for k in kinds] + [mano_topic(s) for s in self.sides]

    def sequence_topics(self) -> list[str]:
        """The per-sequence inputs: each camera's calibration and extrinsics, the object cloud. One
        message of each is enough (a bag repeats ``camera_info`` with every frame; the first counts)."""
        return ([camera_topics(c)[k] for c in self.cameras for k in ("camera_info", "extrinsics")]
                + [INIT_CLOUD])

    def all_topics(self) -> list[str]:
        return self.frame_topics() + self.sequence_topics()


# The contract's message type of an input topic: the one table, in ..bag.capture.
input_type = contract_type


def bag_inputs(reader: BagReader, masks: str = "auto") -> Inputs:
    """The contract inputs present in a bag, or a BagError naming what is missing or breaks the contract
    (:func:`~dytact_nodes.bag.capture.check_contract_topics`, as ``bag to-capture`` checks)."""
    check_contract_topics(reader.topics, str(reader.path))
    inputs = Inputs.from_topics(reader.topics, masks)
    if not inputs.cameras:
        raise BagError(f"{reader.path}: no /capture/<cam>/image_raw topics (have {sorted(reader.topics)})")
    if not inputs.sides:
        raise BagError(f"{reader.path}: no /hand/<side>/mano topics (have {sorted(reader.topics)})")
    missing = [t for t in inputs.all_topics() if t not in reader.topics]
    if missing:
        raise BagError(f"{reader.path}: missing input topic(s) {missing}")
    return inputs
