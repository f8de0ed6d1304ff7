from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from dytact_core.errors import ConfigError, HandModelError
from dytact_core.surfels import (
    HandSurfels,
    bind_to_world,
    face_frames,
    matrix_to_quat,
    quat_multiply,
    quat_to_matrix,
)


def _random_rotation(gen: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _sphere() -> tuple[torch.Tensor, torch.Tensor]:
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    return torch.tensor(mesh.vertices, dtype=torch.float64), torch.tensor(mesh.faces, dtype=torch.long)


def test_face_frames_single_triangle_by_hand():
    # v0 at origin, v1 on x (length 2), v2 at (0.5, 3, 0): e = x, n = z, n x e = y, height 3.
    verts = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.5, 3.0, 0.0]], dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2]])
    origin, rot, scale = face_frames(verts, faces)
    torch.testing.assert_close(origin, torch.tensor([[2.5 / 3, 1.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(rot, torch.eye(3, dtype=torch.float64)[None])
    torch.testing.assert_close(scale, torch.tensor([2.5], dtype=torch.float64))


def test_face_frames_tilted_triangle_by_hand():
    # Edge along y, third vertex along -x: e = y, n = y x (-x) = z, n x e = z x y = -x.
    verts = torch.tensor([[1.0, 1.0, 1.0], [1.0, 2.0, 1.0], [0.0, 1.0, 1.0]], dtype=torch.float64)
    _, rot, scale = face_frames(verts, torch.tensor([[0, 1, 2]]))
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(rot[0], expected)
    torch.testing.assert_close(scale, torch.tensor([1.0], dtype=torch.float64))


def test_face_frames_batched_matches_unbatched_and_are_rotations():
    verts, faces = _sphere()
    batch = torch.stack([verts, 2 * verts + 1])
    o, r, k = face_frames(batch, faces)
    for b in range(2):
        ob, rb, kb = face_frames(batch[b], faces)
        torch.testing.assert_close(o[b], ob)
        torch.testing.assert_close(r[b], rb)
        torch.testing.assert_close(k[b], kb)
    eye = torch.eye(3, dtype=torch.float64).expand_as(r)
    torch.testing.assert_close(r @ r.transpose(-1, -2), eye)
    torch.testing.assert_close(torch.det(r), torch.ones_like(k))
    torch.testing.assert_close(k[1], 2 * k[0])  # scale is linear in the mesh size


def test_face_frames_rejects_bad_shapes():
    with pytest.raises(HandModelError, match=r"vertices must be \[V, 3\]"):
        face_frames(torch.zeros(4, 2), torch.tensor([[0, 1, 2]]))
    with pytest.raises(HandModelError, match=r"faces must be \[F, 3\]"):
        face_frames(torch.zeros(4, 3), torch.tensor([0, 1, 2]))
    with pytest.raises(HandModelError, match="outside the 3 vertices"):
        face_frames(torch.zeros(3, 3), torch.tensor([[0, 1, 3]]))


def test_quaternion_round_trip_and_product():
    gen = torch.Generator().manual_seed(0)
    mats = torch.stack([_random_rotation(gen) for _ in range(50)])
    # 180 degree turns are the case the trace-only formula gets wrong.
    mats = torch.cat([mats, torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))[None]])
    q = matrix_to_quat(mats)
    torch.testing.assert_close(quat_to_matrix(q), mats)
    a, b = q[:25], q[25:50]
    torch.testing.assert_close(quat_to_matrix(quat_multiply(a, b)), mats[:25] @ mats[25:50])


def test_world_transform_matches_hand_computation():
    verts = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.5, 3.0, 0.0]])
    surfels = HandSurfels(torch.tensor([[0, 1, 2]]), num_vertices=3, per_face=1)
    with torch.no_grad():
        surfels.params["means"][:] = torch.tensor([[0.1, -0.2, 0.3]])
        surfels.params["scales"][:] = torch.log(torch.tensor([[0.5, 0.25]]))
        half = math.sqrt(0.5)
        surfels.params["quats"][:] = torch.tensor([[half, 0.0, 0.0, half]])  # 90 degrees about z
    means, quats, scales = surfels.world(verts)
    # k = 2.5, R = I, T = (2.5/3, 1, 0): x' = 2.5 * x + T.
    torch.testing.assert_close(means, torch.tensor([[0.25 + 2.5 / 3, 0.5, 0.75]]))
    torch.testing.assert_close(scales, torch.tensor([[1.25, 0.625]]))
    torch.testing.assert_close(quats, torch.tensor([[half, 0.0, 0.0, half]]))


def test_world_is_rigidly_equivariant():
    verts, faces = _sphere()
    gen = torch.Generator().manual_seed(1)
    surfels = HandSurfels(faces, verts.shape[0], generator=gen).double()
    with torch.no_grad():
        surfels.params["quats"].copy_(torch.randn(surfels.num_surfels, 4, generator=gen, dtype=torch.float64))
        surfels.params["means"].copy_(torch.randn(surfels.num_surfels, 3, generator=gen, dtype=torch.float64))
    rot = _random_rotation(gen)
    shift = torch.tensor([0.3, -0.1, 0.7], dtype=torch.float64)
    m0, q0, s0 = surfels.world(verts)
    m1, q1, s1 = surfels.world(verts @ rot.T + shift)
    torch.testing.assert_close(m1, m0 @ rot.T + shift)
    torch.testing.assert_close(quat_to_matrix(q1), rot @ quat_to_matrix(q0))
    torch.testing.assert_close(s1, s0)


def test_init_and_gradients_reach_locals_and_vertices():
    verts, faces = _sphere()
    surfels = HandSurfels(faces, verts.shape[0], per_face=5, generator=torch.Generator().manual_seed(2))
    assert surfels.num_surfels == 5 * faces.shape[0]
    fid = surfels.params["face_ids"]
    assert fid.dtype == torch.long and not fid.requires_grad
    assert torch.equal(torch.bincount(fid), torch.full((faces.shape[0],), 5))
    local = surfels.params["means"].detach()
    assert torch.all(local[:, 2] == 0)
    # Std sqrt(0.5) for variance v = 0.5; 800 samples give a std error of about 2.5%.
    assert abs(float(local[:, :2].std()) - math.sqrt(0.5)) < 0.07
    v = verts.float().requires_grad_(True)
    means, quats, scales = surfels.world(v)
    (means.sum() + quats[:, 1].sum() + scales.sum()).backward()
    for key in ("means", "quats", "scales"):
        assert surfels.params[key].grad is not None and surfels.params[key].grad.abs().sum() > 0
    assert v.grad is not None and v.grad.abs().sum() > 0


def test_hand_surfels_errors():
    faces = torch.tensor([[0, 1, 2]])
    with pytest.raises(ConfigError, match="per_face"):
        HandSurfels(faces, 3, per_face=0)
    with pytest.raises(ConfigError, match="side"):
        HandSurfels(faces, 3, side="middle")
    with pytest.raises(ConfigError, match="init_opacity"):
        HandSurfels(faces, 3, init_opacity=1.0)
    with pytest.raises(ConfigError, match="position_var"):
        HandSurfels(faces, 3, position_var=-1.0)
    with pytest.raises(HandModelError, match=r"non-empty \[F, 3\]"):
        HandSurfels(torch.zeros(0, 3, dtype=torch.long), 3)
    with pytest.raises(HandModelError, match=r"vertices must be \[3, 3\]"):
        HandSurfels(faces, 3).world(torch.zeros(4, 3))


def test_face_frames_are_permutation_equivariant_in_faces():
    verts, faces = _sphere()
    perm = torch.from_numpy(np.random.default_rng(3).permutation(faces.shape[0]))
    o, r, k = face_frames(verts, faces)
    op, rp, kp = face_frames(verts, faces[perm])
    torch.testing.assert_close(op, o[perm])
    torch.testing.assert_close(rp, r[perm])
    torch.testing.assert_close(kp, k[perm])


def test_world_gradcheck_float64():
    verts, faces = _sphere()
    faces = faces[:6]
    used = torch.unique(faces)
    verts = verts[used]
    faces = torch.searchsorted(used, faces)
    gen = torch.Generator().manual_seed(4)
    surfels = HandSurfels(faces, verts.shape[0], per_face=2, generator=gen).double()
    local = {k: surfels.params[k].detach().clone() for k in ("means", "quats", "scales")}
    local["quats"] = torch.randn(local["quats"].shape, generator=gen, dtype=torch.float64)

    def fn(v, x, r, s):
        origin, rot, k = face_frames(v, faces)
        fid = surfels.params["face_ids"]
        return bind_to_world(origin[fid], rot[fid], k[fid], x, r, s)

    inputs = (verts.clone().requires_grad_(True), *(local[k].requires_grad_(True) for k in ("means", "quats", "scales")))
    assert torch.autograd.gradcheck(fn, inputs)


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: quat_multiply(torch.zeros(2, 3), torch.zeros(2, 4)), r"quat_multiply\(a\): expected last dimension 4"),
        (lambda: quat_to_matrix(torch.zeros(5)), "expected last dimension 4, got shape"),
        (lambda: matrix_to_quat(torch.zeros(2, 3, 4)), r"expected \[\.\.\., 3, 3\]"),
    ],
)
def test_rotation_errors(call, match):
    with pytest.raises(ConfigError, match=match):
        call()
