"""One contacts schema: `dytact fit` and bag -> `dytact process` -> `dytact export` write the same layout."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dytact_core.errors import CaptureError
from dytact_core.export import (
    CONTACTS_VERSION,
    OPTIONAL_SIDE,
    OPTIONAL_TOP,
    SIDE_FIELDS,
    TOP_FIELDS,
    check_contacts,
    load_contacts,
    template_faces,
)
from dytact_core.fit import preset
from dytact_nodes.bag.capture import capture_dir_to_bag
from dytact_nodes.bag.export import export_bag
from dytact_nodes.stages.process import process


@pytest.fixture(scope="module")
def both(fit_output, tmp_path_factory):
    """The same capture's contacts.npz from `dytact fit` and from its bag through process and export."""
    capture, fit = fit_output
    d = tmp_path_factory.mktemp("schema")
    bag = capture_dir_to_bag(capture, d / "in.mcap")
    process(bag, d / "out.mcap", preset("tiny", iterations=2, window=5, threads=1), log=lambda s: None)
    export_bag(d / "out.mcap", d / "export.npz")
    return load_contacts(fit / "contacts.npz"), load_contacts(d / "export.npz")


def _required(arrays):
    return {k for k in arrays if k in TOP_FIELDS or k.split("/", 1)[-1] in SIDE_FIELDS}


def test_fit_and_export_write_the_same_keys_dtypes_and_shapes(both):
    fit, export = both
    assert _required(fit) == _required(export)
    # The bag's map is per vertex only; both have each frame's vertex contact.
    assert set(fit) - _required(fit) == {"right/accumulated_face", "right/vertex_contact"}
    np.testing.assert_allclose(fit["right/vertex_contact"].sum(axis=0), fit["right/accumulated_vertex"], atol=1e-12)
    assert {k.split("/", 1)[-1] for k in set(export) - _required(export)} <= set(OPTIONAL_SIDE) | set(OPTIONAL_TOP)
    for key in _required(fit):
        a, b = fit[key].dtype, export[key].dtype
        assert (a.kind == b.kind == "U") or a == b, key  # strings: any length
        if not key.startswith("right/contact_") or key == "right/contact_offsets":
            assert fit[key].shape == export[key].shape, key
        else:  # the contact point count P may differ between the two fits
            assert fit[key].shape[1:] == export[key].shape[1:], key


def test_what_must_match_does(both):
    fit, export = both
    for key in ("version", "sides", "stamps_ns", "right/faces", "right/canonical_vertices"):
        np.testing.assert_array_equal(fit[key], export[key], err_msg=key)
    assert int(fit["version"]) == CONTACTS_VERSION == 2
    assert float(fit["tau"]) == float(export["tau"]) == 0.004
    assert json.loads(str(fit["config"]))["contact"]["tau"] == json.loads(str(export["config"]))["contact"]["tau"]
    fit_config, export_config = (json.loads(str(a["config"]))["fit"] for a in (fit, export))
    assert fit_config["hand_model"] == export_config["hand_model"] == "procedural"
    assert fit_config["preset"] == export_config["preset"]
    verts, faces = template_faces(["right"])["right"]
    np.testing.assert_array_equal(fit["right/faces"], faces)
    for arrays in both:
        ids = arrays["right/contact_face_id"]
        assert len(ids) and ids.min() >= 0 and ids.max() < len(arrays["right/faces"])
        assert arrays["right/faces"].max() < len(arrays["right/canonical_vertices"])
        assert arrays["right/contact_offsets"][-1] == len(ids)


def test_version_1_files_are_refused_with_a_way_out(tmp_path):
    old = tmp_path / "old.npz"
    np.savez(old, version=np.array(1), tau=np.array(0.004), stamps_ns=np.zeros(1, np.int64),
             sides=np.array(["right"]), **{"right/positions": np.zeros((0, 3))})
    with pytest.raises(CaptureError, match=r"old.npz: contacts schema version 1 .*rerun `dytact fit`"):
        load_contacts(old)


@pytest.mark.parametrize("change, message", [
    (lambda a: a.pop("right/faces"), r"field 'right/faces' is missing"),
    (lambda a: a.update({"right/contact_face_id": a["right/contact_face_id"] + 10**6}),
     r"field 'right/contact_face_id' spans .* outside the \d+ faces"),
    (lambda a: a.update({"right/faces": a["right/faces"].astype(np.int32)}),
     r"field 'right/faces' is int32 .*expected int64"),
    (lambda a: a.update({"right/bogus": np.zeros(1)}), r"\['right/bogus'\] are not in the contacts schema"),
])
def test_schema_errors(both, change, message):
    arrays = dict(both[0])
    change(arrays)
    with pytest.raises(CaptureError, match=message):
        check_contacts(arrays, "x.npz")
