"""Procedural hand: mesh validity, model data invariants, rest pose, mirror."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from dytact_core.errors import HandModelError
from dytact_core.hands import (
    JOINT_NAMES,
    PARENTS,
    build_procedural_hand,
    load_hand_model,
    mirror_pose,
)


@pytest.fixture(scope="module", params=["right", "left"])
def side(request):
    return request.param


def _mesh(side: str) -> trimesh.Trimesh:
    data = build_procedural_hand(side)
    return trimesh.Trimesh(data.v_template, data.faces, process=False)


def test_joint_names_and_tree_are_manos():
    assert JOINT_NAMES[0] == "wrist" and JOINT_NAMES[1:4] == ("index1", "index2", "index3")
    assert JOINT_NAMES[7:10] == ("pinky1", "pinky2", "pinky3") and JOINT_NAMES[13] == "thumb1"
    assert PARENTS == (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)


def test_mesh_is_closed_manifold_single_body(side):
    mesh = _mesh(side)
    assert 1000 <= len(mesh.faces) <= 3000
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.euler_number == 2
    assert len(mesh.split(only_watertight=False)) == 1
    # Outward winding: the enclosed volume is positive (about a hand's, 200-500 ml).
    assert 2e-4 < mesh.volume < 5e-4


def test_mesh_has_no_degenerate_triangles(side):
    mesh = _mesh(side)
    assert mesh.area_faces.min() > 1e-8  # 0.01 mm^2
    edges = mesh.edges_unique
    lengths = np.linalg.norm(mesh.vertices[edges[:, 0]] - mesh.vertices[edges[:, 1]], axis=1)
    assert lengths.min() > 2e-4


def test_model_data_invariants(side):
    data = build_procedural_hand(side)
    num_v = len(data.v_template)
    assert data.shapedirs.shape == (num_v, 3, 10)
    assert data.posedirs.shape == (num_v, 3, 135)
    assert data.weights.shape == (num_v, 16)
    np.testing.assert_allclose(data.weights.sum(axis=1), 1.0, atol=1e-12)
    assert data.weights.min() >= 0.0
    reg = data.J_regressor.toarray()
    assert reg.shape == (16, num_v) and reg.min() >= 0.0
    np.testing.assert_allclose(reg.sum(axis=1), 1.0, atol=1e-12)
    # Every joint is inside the mesh.
    joints = reg @ data.v_template
    mesh = trimesh.Trimesh(data.v_template, data.faces, process=False)
    assert mesh.contains(joints).all()


def test_rest_pose_returns_template(side):
    model = load_hand_model(side=side, dtype=torch.float64)
    zeros = torch.zeros(2, 3, dtype=torch.float64)
    out = model(zeros, torch.zeros(2, 45, dtype=torch.float64), torch.zeros(2, 10, dtype=torch.float64), zeros)
    assert out.vertices.shape == (2, model.num_vertices, 3) and out.joints.shape == (2, 16, 3)
    torch.testing.assert_close(out.vertices[1], model.v_template, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.joints[0], model.J_regressor @ model.v_template, rtol=0, atol=1e-12)


def test_left_is_mirror_of_right_for_mirrored_pose():
    right = load_hand_model(side="right", dtype=torch.float64)
    left = load_hand_model(side="left", dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    orient = 0.5 * torch.randn(3, 3, generator=gen, dtype=torch.float64)
    pose = 0.4 * torch.randn(3, 45, generator=gen, dtype=torch.float64)
    betas = torch.randn(3, 10, generator=gen, dtype=torch.float64)
    transl = 0.1 * torch.randn(3, 3, generator=gen, dtype=torch.float64)
    mirror = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    out_r = right(orient, pose, betas, transl)
    out_l = left(
        torch.as_tensor(mirror_pose(orient.numpy())),
        torch.as_tensor(mirror_pose(pose.numpy())),
        betas,
        transl * mirror,
    )
    torch.testing.assert_close(out_l.vertices, out_r.vertices * mirror, rtol=0, atol=1e-12)
    torch.testing.assert_close(out_l.joints, out_r.joints * mirror, rtol=0, atol=1e-12)


def test_bad_side_and_kind_are_rejected():
    with pytest.raises(HandModelError, match="side 'middle'"):
        load_hand_model(side="middle")
    with pytest.raises(HandModelError, match="kind 'smpl'"):
        load_hand_model(kind="smpl")


def test_shape_errors_name_the_argument():
    model = load_hand_model()
    zeros3 = torch.zeros(2, 3)
    with pytest.raises(HandModelError, match=r"hand_pose has shape \[2, 44\], expected \[2, 45\]"):
        model(zeros3, torch.zeros(2, 44), torch.zeros(2, 10), zeros3)
    with pytest.raises(HandModelError, match=r"betas has shape \[3, 10\], expected \[2, 10\]"):
        model(zeros3, torch.zeros(2, 45), torch.zeros(3, 10), zeros3)
    with pytest.raises(HandModelError, match=r"global_orient has shape \[2\], expected \[B, 3\]"):
        model(torch.zeros(2), torch.zeros(2, 45), torch.zeros(2, 10), zeros3)
    with pytest.raises(HandModelError, match=r"transl has shape \[2, 1, 3\]"):
        model(zeros3, torch.zeros(2, 45), torch.zeros(2, 10), torch.zeros(2, 1, 3))
    with pytest.raises(HandModelError, match="hand_pose must be a torch tensor"):
        model(zeros3, np.zeros((2, 45)), torch.zeros(2, 10), zeros3)


def test_build_is_deterministic():
    from dytact_core.hands import procedural

    first = procedural._right_hand.__wrapped__()
    second = procedural._right_hand.__wrapped__()
    for field in ("v_template", "faces", "shapedirs", "weights", "hands_components", "hands_mean"):
        np.testing.assert_array_equal(getattr(first, field), getattr(second, field), err_msg=field)
    np.testing.assert_array_equal(first.J_regressor.toarray(), second.J_regressor.toarray())


def _shaped(beta_index: int, value: float = 1.0):
    model = load_hand_model(dtype=torch.float64)
    betas = torch.zeros(1, 10, dtype=torch.float64)
    betas[0, beta_index] = value
    zeros = torch.zeros(1, 3, dtype=torch.float64)
    out = model(zeros, torch.zeros(1, 45, dtype=torch.float64), betas, zeros)
    return out.vertices[0].numpy(), out.joints[0].numpy()


def _axis_distance(vertices: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fraction along segment ab and distance to its line, per vertex."""
    axis = (b - a) / np.linalg.norm(b - a)
    rel = vertices - a
    along = rel @ axis
    return along / np.linalg.norm(b - a), np.linalg.norm(rel - along[:, None] * axis, axis=1)


def _measures(vertices: np.ndarray, joints: np.ndarray) -> dict[str, float]:
    tip = vertices[np.argmax(vertices[:, 0])]  # the middle fingertip is the most distal point
    frac, radial = _axis_distance(vertices, joints[4], joints[5])
    # Vertices around the middle proximal phalanx: nearer its axis than any other proximal phalanx.
    others = np.min([_axis_distance(vertices, joints[j], joints[j + 1])[1] for j in (1, 7, 10)], axis=0)
    ring = (frac > 0.3) & (frac < 0.7) & (radial < others) & (radial < 0.015)
    return {
        "finger_length": float(np.linalg.norm(tip - joints[4])),
        "palm_length": float(np.linalg.norm(joints[4] - joints[0])),
        "palm_width": float(np.linalg.norm(joints[1] - joints[7])),
        "finger_radius": float(radial[ring].mean()),
    }


@pytest.mark.parametrize(
    "beta, grows, ratio",
    [
        (0, "finger_length", 1.04),
        (1, "finger_length", 1.05),
        (2, "finger_radius", 1.08),
        (3, "palm_width", 1.06),
        (4, "palm_length", 1.05),
    ],
)
def test_shape_directions_change_what_they_say(beta, grows, ratio):
    rest = _measures(*_shaped(beta, 0.0))
    shaped = _measures(*_shaped(beta, 1.0))
    change = {k: shaped[k] / rest[k] for k in rest}
    # 1 % slack: the measures are taken on the regressed joints and the surface.
    assert abs(change[grows] - ratio) < 0.01, change
    if beta == 0:
        assert all(abs(c - 1.04) < 0.01 for c in change.values()), change
    else:
        others = [k for k in change if k != grows and not (beta == 3 and k == "finger_radius")]
        assert all(abs(change[k] - 1.0) < 0.01 for k in others), change


def test_overall_size_is_an_exact_scale_about_the_wrist():
    rest_v, rest_j = _shaped(0, 0.0)
    v, _ = _shaped(0, 2.0)
    np.testing.assert_allclose(v, rest_j[0] + 1.08 * (rest_v - rest_j[0]), atol=1e-6)


def test_all_ten_shape_directions_are_distinct():
    shapedirs = build_procedural_hand("right").shapedirs.reshape(-1, 10)
    norms = np.linalg.norm(shapedirs, axis=0)
    assert (norms > 1e-3).all()
    cosines = (shapedirs / norms).T @ (shapedirs / norms)
    assert np.abs(cosines - np.eye(10)).max() < 0.95


def test_pose_correctives_reduce_the_skinning_volume_loss():
    import dataclasses

    from dytact_core.hands import hand_model_from_data
    from dytact_core.hands.preview import grasp_pose_right

    data = build_procedural_hand("right")
    rest_volume = trimesh.Trimesh(data.v_template, data.faces, process=False).volume
    pose = torch.as_tensor(grasp_pose_right())[None]
    zeros = torch.zeros(1, 3, dtype=torch.float64)
    loss = {}
    for name, posedirs in (("with", data.posedirs), ("without", np.zeros_like(data.posedirs))):
        model = hand_model_from_data(dataclasses.replace(data, posedirs=posedirs), "procedural", dtype=torch.float64)
        volume = trimesh.Trimesh(model(zeros, pose).vertices[0].numpy(), data.faces, process=False).volume
        loss[name] = abs(volume - rest_volume) / rest_volume
    assert loss["without"] > 0.03 and loss["with"] < 0.5 * loss["without"], loss


def test_skinning_weights_blend_at_every_joint_without_seams():
    data = build_procedural_hand("right")
    mesh = trimesh.Trimesh(data.v_template, data.faces, process=False)
    edges = mesh.edges_unique
    # A rigid segmentation would jump by 1 across the part boundaries.
    assert np.abs(data.weights[edges[:, 0]] - data.weights[edges[:, 1]]).max() < 0.5
    for joint in range(1, 16):
        parent = PARENTS[joint]
        both = (data.weights[:, joint] > 0.2) & (data.weights[:, parent] > 0.2)
        assert both.sum() >= 12, (JOINT_NAMES[joint], int(both.sum()))
