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
