"""A frame's hand and object surfel clouds -> instant contacts, the accumulated map and markers."""
from __future__ import annotations

from typing import Any

import numpy as np

from dytact_core.errors import BagError, ConfigError

from ..msg.convert import contact_markers
from ..msg.outputs import (
    CONTACT_ACCUMULATED,
    CONTACT_INSTANT,
    CONTACT_MARKERS,
    HAND_MESH,
    SURFELS_HAND,
    SURFELS_OBJECT,
    accumulated_msg,
    hand_meshes_from_msg,
    hand_surfels_from_msg,
    instant_msg,
    object_surfels_from_msg,
)
from .published import Published


class ContactStage:
    """A frame's surfel clouds -> instant contacts, the accumulated map and markers.

    The hand cloud carries each surfel's side and face, so the accumulated
    map attaches to the template through the same binding as in the model.

    Parameters
    ----------
    tau : contact threshold, metres
    hand_model, mano_dir : which template the fitting node bound the surfels to
    readout, readout_extent, readout_min_opacity, hand_readout, vertex_values, readout_offset :
        as in FitConfig; hand_readout "mesh" reads the hand side from ``/dytact/hand/mesh``
        (six samples per template face), "surfels" from the hand surfel cloud
    """

    def __init__(self, tau: float = 0.004, hand_model: str = "procedural", mano_dir: str | None = None,
                 readout: str = "disks", readout_extent: float = 1.0, readout_min_opacity: float = 0.1,
                 hand_readout: str = "mesh", vertex_values: str = "corners", readout_offset: float = 0.001) -> None:
        if not tau > 0:
            raise ConfigError(f"contact stage: tau must be positive, got {tau}")
        if readout not in ("centres", "disks"):
            raise ConfigError(f"contact stage: readout must be 'centres' or 'disks', got {readout!r}")
        if hand_readout not in ("mesh", "surfels"):
            raise ConfigError(f"contact stage: hand_readout must be 'mesh' or 'surfels', got {hand_readout!r}")
        if vertex_values not in ("faces", "corners") or (vertex_values == "corners" and hand_readout != "mesh"):
            raise ConfigError(f"contact stage: vertex_values must be 'faces' or (with hand_readout 'mesh') "
                              f"'corners', got {vertex_values!r} with hand_readout {hand_readout!r}")
        if not 0.0 <= readout_offset < tau:
            raise ConfigError(f"contact stage: readout_offset must be in [0, tau={tau}), got {readout_offset!r}")
        self.hand_readout = hand_readout
        self.vertex_values = vertex_values
        self.readout_offset = float(readout_offset)
        self.tau = float(tau)
        self.readout = (readout, float(readout_extent), float(readout_min_opacity))
        self.hand_model = hand_model
        self.mano_dir = mano_dir
        self.accumulators: dict = {}
        self.canonical: dict[str, np.ndarray] = {}
        self.frames = 0
        self.last_stamp = 0
        self.sequence: int | None = None  # a live rig's sequence id, into the accumulated map when set

    def reset(self, sequence: int | None) -> None:
        """Start sequence `sequence`: an empty accumulated map (the templates stay loaded)."""
        self.accumulators = {}
        self.frames = 0
        self.last_stamp = 0
        self.sequence = sequence

    def settings(self) -> dict[str, Any]:
        """What the contacts depend on, for ``/dytact/contact/config``."""
        readout, extent, min_opacity = self.readout
        return {"tau": self.tau, "hand_model": self.hand_model, "readout": readout, "readout_extent": extent,
                "readout_min_opacity": min_opacity, "hand_readout": self.hand_readout,
                "vertex_values": self.vertex_values, "readout_offset": self.readout_offset}

    def _accumulator(self, side: str):
        from dytact_core.contact import ContactAccumulator, vertex_rule
        from dytact_core.evaluate import canonical_hand

        if side not in self.accumulators:
            verts, faces = canonical_hand(side, self.hand_model, self.mano_dir)
            self.canonical[side] = verts
            self.accumulators[side] = ContactAccumulator(faces, verts.shape[0], side, vertex_rule(self.vertex_values))
        return self.accumulators[side]

    @property
    def inputs(self) -> tuple[str, ...]:
        """The topics one frame's contacts need."""
        return (SURFELS_HAND, SURFELS_OBJECT) + ((HAND_MESH,) if self.hand_readout == "mesh" else ())

    def _mesh_points(self, meshes: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        from dytact_core.contact import face_samples

        out = {}
        for side, verts in meshes.items():
            faces = self._accumulator(side).faces
            if len(verts) != self.canonical[side].shape[0]:
                raise BagError(f"{HAND_MESH}: hand {side!r} has {len(verts)} vertices, the {self.hand_model} "
                               f"template {self.canonical[side].shape[0]}")
            pts, normals, fid = face_samples(verts, faces)
            out[side] = {"positions": pts, "normals": normals, "face_id": fid}
        return out

    def add(self, hand_msg: Any, object_msg: Any, stamp_ns: int, mesh_msg: Any = None) -> tuple[Published, dict]:
        """One frame; returns the messages to publish and side -> InstantContact.
        `mesh_msg` (``/dytact/hand/mesh``) is needed with hand_readout "mesh"."""
        from dytact_core.contact import instant_contacts
        from dytact_core.pipeline import object_surface

        if self.hand_readout == "mesh":
            if mesh_msg is None:
                raise BagError(f"contact stage: hand_readout 'mesh' needs {HAND_MESH} at {stamp_ns} ns")
            hands = self._mesh_points(hand_meshes_from_msg(mesh_msg))
        else:
            hands = hand_surfels_from_msg(hand_msg)
        o = object_surfels_from_msg(object_msg)
        readout, extent, min_opacity = self.readout
        surface = object_surface(o["positions"], o["normals"], o["scales"], o["opacity"], readout, extent, min_opacity,
                                 self.readout_offset)
        contacts = {}
        for side, h in hands.items():
            contact, values = instant_contacts(h["positions"], h["normals"], h["face_id"], surface.centres, side=side,
                                               stamp_ns=stamp_ns, tau=self.tau, object_normals=surface.normals,
                                               object_radii=surface.radii, offset=surface.offset)
            self._accumulator(side).add(h["face_id"], values)
            contacts[side] = contact
        self.frames += 1
        self.last_stamp = int(stamp_ns)
        out = Published()
        out.add(CONTACT_INSTANT, instant_msg(contacts, stamp_ns), stamp_ns)
        out.add(CONTACT_ACCUMULATED, accumulated_msg(self.accumulated, self.canonical, stamp_ns, self.sequence), stamp_ns)
        points = np.concatenate([c.positions for c in contacts.values()] or [np.zeros((0, 3))])
        values = np.concatenate([c.value for c in contacts.values()] or [np.zeros(0)])
        out.add(CONTACT_MARKERS, contact_markers(points, values, stamp_ns), stamp_ns)
        return out, contacts

    @property
    def accumulated(self) -> dict:
        return {side: acc.result() for side, acc in self.accumulators.items()}
